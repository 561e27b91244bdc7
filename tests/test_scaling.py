"""launch.scaling on fake CPU devices: the rows, the loss-curve check, reuse, and bad input."""
from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import ROOT, write_random
from test_grid import TINY_FLAGS

# test_grid's tiny U-Net; launch.scaling sets batch, steps and checkpoints.
TINY = TINY_FLAGS


def _run(args, **env):
  e = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu",
           XLA_FLAGS="--xla_force_host_platform_device_count=2 --xla_cpu_multi_thread_eigen=false")
  e.update(env)
  return subprocess.run([sys.executable, "-m", "launch.scaling", *args], cwd=ROOT, env=e,
                        capture_output=True, text=True, timeout=600)


def test_rows_loss_curves_reuse_and_skipped_counts(tmp_path):
  data = write_random(tmp_path / "data", obs_dim=5, act_dim=2)
  (tmp_path / "tiny.flags").write_text(TINY + f"--dataset={data}\n")
  out = tmp_path / "scaling"
  args = [f"--flagfile={tmp_path / 'tiny.flags'}", "--devices=1,2,4",
          "--per_device_batch=8", "--scaling_steps=6", "--log_every=2", f"--out={out}"]
  r = _run(args)
  assert r.returncode == 0, r.stdout + r.stderr
  assert "4 devices: skipped, only 2 available" in r.stdout
  rows = json.load(open(out / "scaling.json"))["rows"]
  assert [(row["devices"], row["global_batch"]) for row in rows] == [(1, 8), (2, 16)]
  assert rows[0]["efficiency"] == 1.0 and rows[1]["efficiency"] > 0
  # 2 devices and 1 device at global batch 16 draw the same batches: the same loss curve.
  assert rows[1]["loss_gap"] < 1e-4, rows[1]
  metrics = [json.loads(line) for line in open(out / "dev2_batch16" / "metrics.jsonl")]
  assert [m["step"] for m in metrics] == [2, 4, 6]
  for row in rows:
    assert row["samples_per_s"] == row["steps_per_s"] * row["global_batch"]
  assert "| 2 | 16 |" in open(out / "scaling.md").read()
  # Repeating the command reuses the finished runs (a call cut short continues).
  r = _run(args)
  assert r.returncode == 0 and r.stdout.count("finished before, reused") == 3, r.stdout
  assert json.load(open(out / "scaling.json"))["rows"] == rows


def test_bad_input_is_named(tmp_path):
  (tmp_path / "tiny.flags").write_text(TINY)
  r = _run([f"--flagfile={tmp_path / 'tiny.flags'}", f"--out={tmp_path / 's'}"])
  assert r.returncode == 1 and "--dataset is required" in r.stderr, r.stderr
  r = _run([f"--flagfile={tmp_path / 'tiny.flags'}", "--dataset=x", "--devices=0"])
  assert r.returncode == 1 and "device counts must be >= 1" in r.stderr, r.stderr
  r = _run([f"--flagfile={tmp_path / 'tiny.flags'}", "--dataset=/no/such/dataset", "--devices=1",
            "--scaling_steps=4", "--log_every=2", f"--out={tmp_path / 's'}"])
  assert r.returncode == 1 and "dpjax.train failed" in r.stderr and "/no/such/dataset" in r.stderr
  assert "Traceback" not in r.stderr, r.stderr
