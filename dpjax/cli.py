"""What every dpjax command line does with a user's mistake: one line naming it, exit status 1.

A user error is a ValueError (the project's DatasetError, CheckpointError, SweepError and
ReportError are ValueErrors, and so are JSON and Unicode decoding errors of a damaged file), an
OSError (a missing path, a file where a directory belongs, no permission), an ImportError (an
optional extra that is not installed), or one of the command's own error classes. Anything else
is a bug and keeps its traceback. DPJAX_TRACEBACK=1 shows the traceback of a user error too.
"""
from __future__ import annotations

import os
import sys

USER_ERRORS = (ValueError, OSError, ImportError)


def exit_on_user_error(fn, *args, errors: tuple = (), **kw):
  """`fn(*args, **kw)`; a user error (above, or one of `errors`) prints `error: ...` to stderr
  and exits with status 1."""
  try:
    return fn(*args, **kw)
  except USER_ERRORS + tuple(errors) as e:
    if os.environ.get("DPJAX_TRACEBACK"):
      raise
    print(f"error: {e}", file=sys.stderr)
    sys.exit(1)


def ensure_dir(path: str, flag: str) -> str:
  """Create directory `path` (the value of `flag`) if needed, or say why it cannot be one; checked
  before a command does any work, so a bad output path costs nothing."""
  if os.path.exists(path) and not os.path.isdir(path):
    raise ValueError(f"{flag}={path} is a file, not a directory")
  try:
    os.makedirs(path, exist_ok=True)
  except OSError as e:
    raise ValueError(f"{flag}={path}: cannot create the directory ({e.strerror})") from e
  return path


def ints(text, flag: str) -> list[int]:
  """A comma-separated list of integers (an absl list flag's value or a string), or an error
  naming the flag and the entry that is not an integer."""
  items = text.split(",") if isinstance(text, str) else list(text)
  out = []
  for item in items:
    item = str(item).strip()
    if not item:
      continue
    try:
      out.append(int(item))
    except ValueError:
      raise ValueError(f"{flag}: {item!r} is not an integer (got {','.join(map(str, items))})")
  return out
