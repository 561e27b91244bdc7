"""Where the test suite's time goes: XLA compiles and compilation-cache traffic, per test.

The suite is bound by XLA compile time on 2 CPU cores (README), so CI time is cut by compiling
less, not by running less. This opt-in pytest plugin logs every compile (program name and
seconds, from jax's own `jax_log_compiles` messages) and every persistent-cache hit, miss and
write (with its cache key: the same program missing twice under two keys was compiled from
different HLO or options) and the hash of each part of that key (computation, compile options,
XLA flags, ...), stamped with the running test, one JSON line each, per xdist worker:

  PYTHONPATH=tests JAX_PLATFORMS=cpu python -m pytest -n 2 --dist loadfile -p compile_profile \\
      --durations=0 --durations-min=3 > /tmp/durations.log
  python tests/compile_profile.py /tmp/dpjax_compile_profile --durations=/tmp/durations.log

The second command prints, per test (slowest first), its wall time from pytest's durations
report, its compile seconds and its cache writes and hits, then the programs that took the most
compile time over the suite, then the programs compiled under more than one key, with how many
distinct computations and compile options those keys hold. Programs compiled inside
subprocesses (the CLI, grid and multi-process tests) are not seen. DPJAX_COMPILE_PROFILE names
another output directory.
"""
from __future__ import annotations

import collections
import glob
import json
import logging
import os
import re
import sys
import time

_DIR = os.environ.get("DPJAX_COMPILE_PROFILE", "/tmp/dpjax_compile_profile")
_COMPILE = re.compile(r"Finished XLA compilation of (.*?) in ([\d.]+) sec")
_CACHE = (("miss", "Cache miss for key"), ("hit", "Persistent compilation cache hit"),
          ("write", "Writing "))
_PART = re.compile(r"get_cache_key hash of serialized (.*): (\w+)$")
_state = {"test": "(collection)", "out": None}


class _Handler(logging.Handler):
  def emit(self, record):
    msg = record.getMessage()
    row = None
    m = _COMPILE.search(msg)
    if m:
      row = {"kind": "compile", "program": m.group(1), "s": float(m.group(2))}
    elif m := _PART.match(msg):  # one part of the next cache key: which part made two differ
      row = {"kind": "part", "part": m.group(1), "hash": m.group(2)}
    else:
      for kind, prefix in _CACHE:
        if msg.startswith(prefix):
          key = re.search(r"'([^']+)'", msg)
          key = key.group(1) if key else ""
          row = {"kind": kind, "program": key.split("-")[0], "key": key}
          break
    if row is not None:
      row.update(test=_state["test"], t=round(time.time(), 2))
      _state["out"].write(json.dumps(row) + "\n")


def pytest_configure(config):
  import jax
  os.makedirs(_DIR, exist_ok=True)
  worker = os.environ.get("PYTEST_XDIST_WORKER")
  if worker is None:  # the xdist controller (configured before its workers) or a plain run:
    for old in glob.glob(os.path.join(_DIR, "*.jsonl")):  # one run per profile, not a mix
      os.remove(old)
  _state["out"] = open(os.path.join(_DIR, f"{worker or 'main'}.jsonl"), "w", buffering=1)
  jax.config.update("jax_log_compiles", True)
  logger = logging.getLogger("jax")  # one handler on the parent: children propagate to it
  logger.addHandler(_Handler())
  logger.setLevel(logging.DEBUG)     # cache hits and misses are logged at DEBUG


def pytest_unconfigure(config):
  if _state["out"] is not None:
    _state["out"].close()


def pytest_runtest_setup(item):
  _state["test"] = item.nodeid


def summarize(directory, durations_log=None, top=40):
  rows = []
  for path in sorted(glob.glob(os.path.join(directory, "*.jsonl"))):
    with open(path) as f:
      rows += [json.loads(line) for line in f if line.strip()]
  wall = collections.Counter()
  if durations_log:
    with open(durations_log) as f:
      for line in f:
        m = re.match(r"\s*([\d.]+)s (call|setup|teardown)\s+(\S+)", line)
        if m:
          wall[m.group(3)] += float(m.group(1))
  comp, n_comp = collections.Counter(), collections.Counter()
  by_prog, n_prog = collections.Counter(), collections.Counter()
  cache = collections.defaultdict(collections.Counter)
  parts, keys = {}, collections.defaultdict(dict)  # program -> key -> its parts' hashes
  for r in rows:
    if r["kind"] == "part":  # logged just before the miss or hit whose key they make up
      parts[r["part"]] = r["hash"]
      continue
    if r["kind"] in ("miss", "hit") and r["key"]:
      keys[r["program"]].setdefault(r["key"], dict(parts))
      parts = {}
    if r["kind"] == "compile":
      comp[r["test"]] += r["s"]
      n_comp[r["test"]] += 1
      by_prog[r["program"]] += r["s"]
      n_prog[r["program"]] += 1
    else:
      cache[r["test"]][r["kind"]] += 1
  tests = [t for t, _ in (wall or comp).most_common(top)]
  print(f"compile seconds in the suite's own processes: {sum(comp.values()):.0f} "
        f"({sum(n_comp.values())} compiles); test wall time listed: {sum(wall.values()):.0f} s")
  print("\n| test | wall s | compile s | compiles | cache writes | cache hits |")
  print("|---|---|---|---|---|---|")
  for t in tests:
    print(f"| {t} | {wall.get(t, 0):.0f} | {comp.get(t, 0):.0f} | {n_comp.get(t, 0)} | "
          f"{cache[t]['write']} | {cache[t]['hit']} |")
  print("\n| program | compile s | compiles |")
  print("|---|---|---|")
  for p, s in by_prog.most_common(15):
    print(f"| {p} | {s:.0f} | {n_prog[p]} |")
  # The same program name under several keys: which part of the key differed (a different
  # computation is a different program, or the same one traced differently; different compile
  # options with one computation are the same program compiled twice).
  print("\n| program | keys | computations | compile options |")
  print("|---|---|---|---|")
  for p, ks in sorted(keys.items(), key=lambda kv: -len(kv[1])):
    if len(ks) > 1:
      n = lambda part: len({v.get(part) for v in ks.values()})
      print(f"| {p} | {len(ks)} | {n('computation')} | {n('compile_options')} |")


if __name__ == "__main__":
  import argparse
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("directory", nargs="?", default=_DIR)
  ap.add_argument("--durations", help="a pytest log with --durations=0 output")
  ap.add_argument("--top", type=int, default=40)
  a = ap.parse_args()
  if not glob.glob(os.path.join(a.directory, "*.jsonl")):
    sys.exit(f"error: no profile in {a.directory}: run pytest with -p compile_profile first")
  summarize(a.directory, a.durations, a.top)
