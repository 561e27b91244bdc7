"""dpjax.profiling: a step trace's period, busy and idle time against hand-computed timelines."""
from __future__ import annotations

import gzip
import json
import os
import subprocess
import sys

import pytest

from conftest import ROOT


def _meta(pid, tid=None, process=None, thread=None):
  if process is not None:
    return {"ph": "M", "pid": pid, "name": "process_name", "args": {"name": process}}
  return {"ph": "M", "pid": pid, "tid": tid, "name": "thread_name", "args": {"name": thread}}


def _x(pid, tid, ts, dur, name, **args):
  return {"ph": "X", "pid": pid, "tid": tid, "ts": ts, "dur": dur, "name": name, "args": args}


def gpu_trace():
  """Two steps on a GPU timeline (us). Step i's host annotation is at 100 * i; its kernels:
     step 0: gemm [1000, 1600), add [1605, 1700)      (a 5 us launch gap)
     step 1: gemm [1750, 2350), add [2352, 2400)      (a 50 us stall before it, then 2 us)
  plus an overlapping copy on a second stream [1100, 1200) (inside the gemm: no extra busy
  time), the device's derived "XLA Ops" line repeating the kernels (must not count twice), and
  a kernel before the first step (another program's: must not count)."""
  host, dev = 1, 2
  ev = [_meta(host, process="/host:CPU"), _meta(host, 10, thread="python"),
        _meta(dev, process="/device:GPU:0"), _meta(dev, 20, thread="Stream #20(Compute)"),
        _meta(dev, 21, thread="Stream #21(MemcpyD2D)"), _meta(dev, 30, thread="XLA Ops")]
  ev += [_x(host, 10, 100.0, 30.0, "train"), _x(host, 10, 200.0, 10.0, "train")]
  ev += [_x(dev, 20, 50.0, 10.0, "earlier_kernel", hlo_op="fusion.9", hlo_module="jit_init")]
  kernels = [(1000.0, 600.0, "gemm"), (1605.0, 95.0, "add"), (1750.0, 600.0, "gemm"),
             (2352.0, 48.0, "add")]
  for ts, dur, op in kernels:
    ev.append(_x(dev, 20, ts, dur, f"{op}_kernel", hlo_op=op, hlo_module="jit_train_step"))
    ev.append(_x(dev, 30, ts, dur, op))
  ev.append(_x(dev, 21, 1100.0, 100.0, "memcpy", hlo_op="copy.1"))
  return ev


def test_gpu_timeline_period_busy_idle_and_ops():
  from dpjax import profiling
  s = profiling.summarize(gpu_trace())
  assert s["steps"] == 2 and s["timeline"] == "device streams"
  # span [1000, 2400) = 1400 us over 2 steps; busy = 600 + 95 + 600 + 48 = 1343 us (the copy lies
  # inside a gemm); idle = the gaps 5 + 50 + 2 us, of which 7 are launch gaps and 50 a stall.
  assert s["period_ms"] == pytest.approx(1400 / 2 / 1e3)
  assert s["busy_ms"] == pytest.approx(1343 / 2 / 1e3)
  assert s["idle_ms"] == pytest.approx(57 / 2 / 1e3)
  assert s["idle_short_gaps_ms"] == pytest.approx(7 / 2 / 1e3)
  assert s["idle_stalls_ms"] == pytest.approx(50 / 2 / 1e3)
  assert s["longest_gap_ms"] == pytest.approx(0.050)
  assert s["ops_per_step"] == pytest.approx(5 / 2)
  assert s["host_dispatch_ms"] == pytest.approx(40 / 2 / 1e3)
  names = [n for n, _, _ in s["top_ops"]]
  assert names[:3] == ["gemm", "add", "copy.1"] and "fusion.9" not in names
  assert s["top_ops"][0][1] == pytest.approx(1200 / 2 / 1e3)
  assert sum(share for _, _, share in s["top_ops"]) == pytest.approx(1.0)


def test_cpu_backend_uses_the_xla_ops_on_host_threads():
  from dpjax import profiling
  host = 1
  ev = [_meta(host, process="/host:CPU"), _meta(host, 10, thread="python"),
        _meta(host, 11, thread="XLAEigen"), _x(host, 10, 0.0, 5.0, "train"),
        _x(host, 11, 10.0, 20.0, "dot.1", hlo_op="dot.1"),
        _x(host, 11, 10.0, 1e-6, "end: dot.1", hlo_op="dot.1"),      # a marker, not work
        _x(host, 11, 40.0, 10.0, "fusion.2", hlo_op="fusion.2"),
        _x(host, 10, 1.0, 3.0, "PjitFunction(step)")]                 # host work, not an op
  s = profiling.summarize(ev)
  assert s["timeline"].startswith("XLA ops on host threads")
  assert (s["steps"], s["ops_per_step"]) == (1, 2)
  assert s["period_ms"] == pytest.approx(0.040) and s["busy_ms"] == pytest.approx(0.030)
  assert s["idle_ms"] == pytest.approx(0.010)


def test_bad_traces_are_named(tmp_path):
  from dpjax import profiling
  with pytest.raises(ValueError, match="no 'train' step annotations"):
    profiling.summarize([e for e in gpu_trace() if e.get("name") != "train"])
  with pytest.raises(ValueError, match="no device ops"):
    profiling.summarize([e for e in gpu_trace() if e.get("ph") != "X" or e["name"] == "train"])
  with pytest.raises(ValueError, match="no perfetto_trace.json.gz under"):
    profiling.load_events(str(tmp_path))
  bad = tmp_path / "plugins" / "profile" / "t" / "perfetto_trace.json.gz"
  bad.parent.mkdir(parents=True)
  bad.write_bytes(b"\x1f\x8b not really gzip")
  with pytest.raises(ValueError, match="not a readable gzipped JSON trace"):
    profiling.load_events(str(tmp_path))


def test_cli_prints_the_table_or_names_the_problem(tmp_path):
  path = tmp_path / "perfetto_trace.json.gz"
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": gpu_trace()}, f)
  env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
  run = lambda arg: subprocess.run([sys.executable, "-m", "dpjax.profiling", arg], cwd=ROOT,
                                   env=env, capture_output=True, text=True, timeout=120)
  r = run(str(path))
  assert r.returncode == 0, r.stderr
  assert "| period (ms/step) | 0.700 |" in r.stdout and "| op gemm | 0.600 ms (" in r.stdout
  r = run(str(tmp_path / "missing"))
  assert r.returncode == 1 and "missing does not exist" in r.stderr, r.stderr


def test_the_trace_starts_after_the_process_first_steps_and_ends_with_the_run():
  from conftest import tiny_config
  from dpjax import train
  lines = []
  # resumed at step 3: the trace starts at step index 3 + 1 and is cut at --num_steps
  p = train.make_profiler(tiny_config(num_steps=6, profile_start=1, profile_steps=5), 3,
                          lines.append)
  assert p.enabled and (p.start, p.stop_at) == (4, 6) and not lines
  p = train.make_profiler(tiny_config(num_steps=6, profile_start=3, profile_steps=2), 3,
                          lines.append)
  assert not p.enabled and "nothing traced" in lines[0]
  assert not train.make_profiler(tiny_config(num_steps=6), 0).enabled   # off by default
