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


def run(main):
  """absl's `app.run(main)`, with a flag error (an unknown or misspelled flag, a bad value) as
  one `error:` line that names the flagfile and line it came from, and exit status 1."""
  from absl import app
  app.run(main, flags_parser=_parse_flags)


def _parse_flags(argv):
  from absl import flags
  try:
    return flags.FLAGS(argv)
  except flags.Error as e:
    import re
    msg, notes = str(e), []
    name = getattr(e, "flagname", None)
    where = _flagfile_line(argv, name) if name else None
    if where:
      notes.append(f"in {where}")
    guess = re.search(r"\. Did you mean: (.+?) \?$", msg)
    if guess:
      msg = msg[:guess.start()]
      notes.append(f"did you mean --{guess.group(1)}?")
    print(f"error: {msg}" + (f" ({'; '.join(notes)})" if notes else "")
          + ". Pass --helpfull to list the flags", file=sys.stderr)
    sys.exit(1)


def _flagfile_line(argv, name: str, seen=None) -> str | None:
  """'FILE line N' of the first flagfile line (nested flagfiles too) that sets --name."""
  seen = set() if seen is None else seen
  files = [a.split("=", 1)[1] for a in argv if a.startswith("--flagfile=")]
  for path in files:
    if path in seen:
      continue
    seen.add(path)
    try:
      with open(path) as f:
        lines = f.read().splitlines()
    except OSError:
      continue
    for i, line in enumerate(lines, 1):
      flag = line.strip().split("=", 1)[0]
      if flag in (f"--{name}", f"--no{name}", f"-{name}"):
        return f"{path} line {i}"
    nested = _flagfile_line([l.strip() for l in lines], name, seen)
    if nested:
      return nested
  return None

