"""Image strips of rollouts as PNG, written with zlib alone (no imaging dependency)."""
from __future__ import annotations

import struct
import zlib

import numpy as np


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
