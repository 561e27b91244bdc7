"""Profiler traces of training steps, and where a step's time goes.

    python -m dpjax.train ... --profile_steps=20 --profile_start=500   # writes WORKDIR/profile
    python -m dpjax.profiling WORKDIR/profile                           # the summary table
    tensorboard --logdir WORKDIR/profile  (or ui.perfetto.dev on its perfetto_trace.json.gz)

The trace is jax's (XProf's xplane.pb and a Perfetto JSON). The summary reads the JSON alone, so
it needs no TensorBoard: for the profiled steps it gives the period of a step, how much of it the
device spent running ops, how much it sat idle (split into short gaps between kernels, the cost of
launching many small kernels, and longer stalls, where the device waited on the host), how long
the host took to dispatch a step, and the ops that take the most time. On the CPU backend there
is no device timeline: the XLA ops run on host threads, and those are what it measures.
"""
from __future__ import annotations

import contextlib
import glob
import gzip
import json
import os
from typing import Any, Iterable

STEP_NAME = "train"      # the StepTraceAnnotation of every traced training step
SHORT_GAP_US = 20.0      # an idle gap up to this long between two device ops: launch overhead


class StepProfiler:
  """Traces the training steps [start, start + n_steps) (0-based step indices) into `logdir`.

  The loop calls `before(step, state)` and `after(step + 1, state)` around each step and runs
  the step inside `annotate(step)`; `close()` in its `finally`. The device is synchronised once
  when the trace starts and once when it stops, so the trace holds exactly those steps' work."""

  def __init__(self, start: int, n_steps: int, logdir: str, log=print, enabled: bool = True):
    self.start, self.stop_at, self.logdir, self.log = start, start + n_steps, logdir, log
    self.enabled = enabled and n_steps > 0
    self.active = False

  def before(self, step: int, state) -> None:
    if self.enabled and step == self.start:
      import jax
      jax.block_until_ready(state)
      os.makedirs(self.logdir, exist_ok=True)
      jax.profiler.start_trace(self.logdir, create_perfetto_trace=True)
      self.active = True

  def annotate(self, step: int):
    if not self.active:
      return contextlib.nullcontext()
    import jax
    return jax.profiler.StepTraceAnnotation(STEP_NAME, step_num=step)

  def after(self, done: int, state) -> None:
    if self.active and done >= self.stop_at:
      import jax
      jax.block_until_ready(state)
      self._stop()
      trace = latest_trace(self.logdir)
      self.log(f"profiled steps {self.start + 1}-{done}: {trace}")
      try:
        self.log(format_summary(summarize(load_events(trace))))
      except ValueError as e:  # an unreadable trace must not stop the training run
        self.log(f"note: the trace could not be summarised: {e}")

  def close(self) -> None:
    if self.active:
      self._stop()

  def _stop(self) -> None:
    import jax
    jax.profiler.stop_trace()
    self.active = False


# ============================================================================ reading a trace
def latest_trace(logdir: str) -> str:
  """The newest perfetto_trace.json.gz under `logdir` (jax writes plugins/profile/<time>/)."""
  found = glob.glob(os.path.join(logdir, "**", "perfetto_trace.json.gz"), recursive=True)
  if not found:
    raise ValueError(f"no perfetto_trace.json.gz under {logdir} (is it a --profile_steps "
                     f"directory, WORKDIR/profile?)")
  return max(found, key=os.path.getmtime)


def load_events(path: str) -> list[dict]:
  """The trace's events, from a perfetto_trace.json.gz or a directory holding one."""
  if not os.path.exists(path):
    raise ValueError(f"{path} does not exist")
  if os.path.isdir(path):
    path = latest_trace(path)
  try:
    with gzip.open(path, "rt") as f:
      data = json.load(f)
  except (OSError, EOFError, json.JSONDecodeError) as e:
    raise ValueError(f"{path}: not a readable gzipped JSON trace ({e})") from e
  events = data.get("traceEvents") if isinstance(data, dict) else data
  if not isinstance(events, list):
    raise ValueError(f"{path}: no traceEvents list")
  return events


def _names(events: Iterable[dict]) -> tuple[dict, dict]:
  procs, threads = {}, {}
  for e in events:
    if e.get("ph") != "M":
      continue
    name = (e.get("args") or {}).get("name", "")
    if e.get("name") == "process_name":
      procs[e.get("pid")] = name
    elif e.get("name") == "thread_name":
      threads[(e.get("pid"), e.get("tid"))] = name
  return procs, threads


def device_ops(events: list[dict]) -> tuple[list[dict], str]:
  """The events that are device work, and which timeline they came from.

  GPU: the kernels and copies on the device's "Stream" lines (its derived "XLA Ops"/"XLA
  Modules" lines repeat them, so they are left out). TPU-like traces without streams: "XLA
  Ops". The CPU backend: the XLA ops (events with an hlo_op) on host threads."""
  procs, threads = _names(events)
  complete = [e for e in events if e.get("ph") == "X" and float(e.get("dur", 0)) > 0]
  dev_pids = {p for p, n in procs.items() if n.startswith("/device:")}
  on_dev = [e for e in complete if e.get("pid") in dev_pids]
  for prefix, what in (("Stream", "device streams"), ("XLA Ops", "device XLA ops")):
    chosen = [e for e in on_dev
              if threads.get((e.get("pid"), e.get("tid")), "").startswith(prefix)]
    if chosen:
      return chosen, what
  host = [e for e in complete if e.get("pid") not in dev_pids
          and "hlo_op" in (e.get("args") or {}) and not e.get("name", "").startswith("end: ")]
  return host, "XLA ops on host threads (CPU backend)"


def _union_us(intervals: list[tuple[float, float]]) -> tuple[float, list[float]]:
  """Covered length of the intervals, and the idle gaps between the covered stretches."""
  busy, gaps, end = 0.0, [], None
  for a, b in sorted(intervals):
    if end is None or a > end:
      if end is not None:
        gaps.append(a - end)
      busy += b - a
      end = b
    elif b > end:
      busy += b - end
      end = b
  return busy, gaps


def summarize(events: list[dict], top: int = 8) -> dict[str, Any]:
  """Per-step figures of the traced training steps (ms), from the trace's events.

  The period is the span of the device work of the traced steps divided by their number: with
  steps dispatched back to back it is the step time the loop sees. busy + idle = period."""
  steps = [e for e in events if e.get("ph") == "X" and e.get("name") == STEP_NAME]
  if not steps:
    raise ValueError(f"no '{STEP_NAME}' step annotations in the trace (traced with "
                     f"dpjax.profiling.StepProfiler?)")
  n = len(steps)
  ops, timeline = device_ops(events)
  t0 = min(float(e["ts"]) for e in steps)
  ops = [e for e in ops if float(e["ts"]) >= t0]  # device work of the traced steps only
  if not ops:
    raise ValueError(f"{n} traced steps but no device ops in the trace ({timeline})")
  iv = [(float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in ops]
  span = max(b for _, b in iv) - min(a for a, _ in iv)
  busy, gaps = _union_us(iv)
  short = sum(g for g in gaps if g <= SHORT_GAP_US)
  by_op: dict[str, float] = {}
  for e in ops:
    name = (e.get("args") or {}).get("hlo_op") or e.get("name", "?")
    by_op[name] = by_op.get(name, 0.0) + float(e["dur"])
  ms = lambda us: us / 1e3 / n
  return {
      "steps": n, "timeline": timeline, "ops_per_step": len(ops) / n,
      "period_ms": ms(span), "busy_ms": ms(busy), "idle_ms": ms(span - busy),
      "idle_short_gaps_ms": ms(short), "idle_stalls_ms": ms(span - busy - short),
      "longest_gap_ms": max(gaps, default=0.0) / 1e3,
      "host_dispatch_ms": ms(sum(float(e["dur"]) for e in steps)),
      "top_ops": [(k, ms(v), v / max(sum(by_op.values()), 1e-12))
                  for k, v in sorted(by_op.items(), key=lambda kv: -kv[1])[:top]],
  }


def format_summary(s: dict[str, Any]) -> str:
  rows = [("steps traced", f"{s['steps']}"), ("device timeline", s["timeline"]),
          ("period (ms/step)", f"{s['period_ms']:.3f}"),
          ("device busy (ms/step)", f"{s['busy_ms']:.3f}"),
          ("device idle (ms/step)", f"{s['idle_ms']:.3f}"),
          (f"  in gaps <= {SHORT_GAP_US:g} us between ops", f"{s['idle_short_gaps_ms']:.3f}"),
          ("  in longer stalls", f"{s['idle_stalls_ms']:.3f}"),
          ("longest gap (ms)", f"{s['longest_gap_ms']:.3f}"),
          ("device ops per step", f"{s['ops_per_step']:.1f}"),
          ("host dispatch (ms/step)", f"{s['host_dispatch_ms']:.3f}")]
  rows += [(f"op {name[:48]}", f"{t:.3f} ms ({share:.1%})") for name, t, share in s["top_ops"]]
  return "\n".join(["| figure | value |", "|---|---|"] + [f"| {a} | {b} |" for a, b in rows])


def main(argv):
  import sys
  if len(argv) != 2:
    sys.exit("usage: python -m dpjax.profiling WORKDIR/profile (or a perfetto_trace.json.gz)")
  try:
    print(format_summary(summarize(load_events(argv[1]))))
  except ValueError as e:
    sys.exit(f"error: {e}")


if __name__ == "__main__":
  import sys
  main(sys.argv)
