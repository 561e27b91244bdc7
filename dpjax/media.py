"""Pictures of rollouts: image strips as PNG, written with zlib alone (no imaging dependency),
and videos, encoded with PyAV (the optional `dpjax[video]` extra; LeRobot's video features use
the same encoder)."""
from __future__ import annotations

import fractions
import struct
import zlib

import numpy as np


class MissingDependencyError(ImportError):
  """An optional dependency (pyarrow, PyAV) needed for this operation is absent."""


def require_av(what: str):
  """The PyAV module, or an error saying that `what` needs it and how to install it."""
  try:
    import av
  except ImportError as e:
    raise MissingDependencyError(f"{what} needs PyAV: pip install 'dpjax[video]'") from e
  return av


def encode_video(path: str, frames: np.ndarray, fps: float, codec: str = "libx264",
                 pix_fmt: str = "yuv420p", options: dict[str, str] | None = None) -> None:
  """Encode uint8 [T, H, W, 3] RGB frames into a standalone video file, pts = frame number.
  (yuv420p, the default that every player shows, needs an even width and height.)"""
  av = require_av(f"writing video {path}")
  frames = np.asarray(frames)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
    raise ValueError(f"expected uint8 [T, H, W, 3] frames, got {frames.dtype} {frames.shape}")
  container = av.open(path, "w")
  try:
    stream = container.add_stream(codec, rate=fractions.Fraction(fps).limit_denominator(100000))
    stream.width, stream.height, stream.pix_fmt = int(frames.shape[2]), int(frames.shape[1]), pix_fmt
    stream.options = dict(options or {})
    for i, img in enumerate(frames):
      frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
      frame.pts = i
      for packet in stream.encode(frame):
        container.mux(packet)
    for packet in stream.encode():
      container.mux(packet)
  finally:
    container.close()


def write_png(path: str, image: np.ndarray) -> None:
  """Write an [H, W, 3] uint8 image as an RGB PNG."""
  image = np.ascontiguousarray(image, np.uint8)
  if image.ndim != 3 or image.shape[2] != 3:
    raise ValueError(f"expected an [H, W, 3] image, got shape {image.shape}")
  h, w, _ = image.shape
  raw = b"".join(b"\x00" + image[y].tobytes() for y in range(h))

  def chunk(tag, data):
    return (struct.pack(">I", len(data)) + tag + data
            + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

  with open(path, "wb") as f:
    f.write(b"\x89PNG\r\n\x1a\n")
    f.write(chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)))
    f.write(chunk(b"IDAT", zlib.compress(raw, 6)))
    f.write(chunk(b"IEND", b""))


def tile(frames: np.ndarray, pad: int = 2) -> np.ndarray:
  """[rows, cols, H, W, 3] frames -> one image with `pad` white pixels between tiles."""
  rows, cols, h, w, c = frames.shape
  out = np.full((rows * (h + pad) - pad, cols * (w + pad) - pad, c), 255, np.uint8)
  for r in range(rows):
    for k in range(cols):
      out[r * (h + pad):r * (h + pad) + h, k * (w + pad):k * (w + pad) + w] = frames[r, k]
  return out
