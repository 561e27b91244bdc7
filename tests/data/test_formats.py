"""One dataset entry point over the formats, the dataset CLI, and training from converted data."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, tiny_config

pytest.importorskip("pyarrow")
pytest.importorskip("zarr")
pytest.importorskip("h5py")


def _quiet(*a, **k):
  pass


def _cli(*args, timeout=240):
  env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
  return subprocess.run([sys.executable, "-m", "dpjax.data", *args], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def pusht_demos(tmp_path_factory):
  from dpjax import collect
  store = collect.collect("pusht", 8, seed=0, batch=8, log=_quiet)
  path = str(tmp_path_factory.mktemp("demos") / "pusht")
  store.save(path)
  return path


def test_detect_format_and_key_maps(tmp_path, pusht_demos):
  from dpjax.data import DatasetError, detect_format, parse_key_map
  assert detect_format(pusht_demos) == "dpjax"
  (tmp_path / "empty").mkdir()
  with pytest.raises(DatasetError, match="not a dataset dpjax can read"):
    detect_format(tmp_path / "empty")
  with pytest.raises(FileNotFoundError):
    detect_format(tmp_path / "absent")
  assert parse_key_map("observation.state=obs/agent_pos, action=action") == {
      "observation.state": "obs/agent_pos", "action": "action"}
  for bad in ("observation.state", "a=x,a=y", "a=x,b=x", "=x"):
    with pytest.raises(ValueError):
      parse_key_map(bad)


def test_training_from_lerobot_zarr_and_robomimic_exports_reproduces_native(tmp_path, pusht_demos):
  """Same seed, same numbers: the formats carry the data bit for bit, so training cannot tell."""
  import jax
  from dpjax import policy as policy_lib, train
  # The CLI writes LeRobot v3.0; the zarr copy goes through the library.
  r = _cli("convert", pusht_demos, str(tmp_path / "lerobot"), "--to=lerobot", "--task=push the T")
  assert r.returncode == 0, r.stderr
  info = json.load(open(tmp_path / "lerobot" / "meta" / "info.json"))
  assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 8
  assert {"observation.keypoints", "action"} <= set(info["features"])
  from dpjax.data import open_dataset, save_dataset
  save_dataset(open_dataset(pusht_demos), tmp_path / "buffer.zarr", fmt="zarr")
  # robomimic HDF5 through the CLI (one demo_<i> group per episode)
  r = _cli("convert", pusht_demos, str(tmp_path / "demos.hdf5"), "--to=robomimic")
  assert r.returncode == 0, r.stderr

  results = {}
  for name, path in [("native", pusht_demos), ("lerobot", str(tmp_path / "lerobot")),
                     ("zarr", str(tmp_path / "buffer.zarr")),
                     ("robomimic", str(tmp_path / "demos.hdf5"))]:
    cfg = tiny_config(workdir=str(tmp_path / f"run_{name}"), dataset=path, obs_keys=("keypoints",),
                      num_steps=4, ckpt_every=4, log_every=4, val_ratio=0.25)
    results[name] = train.train(cfg, log=_quiet)
    _, params, meta = policy_lib.load(cfg.workdir)
    results[name] = (jax.tree.leaves(jax.device_get(params)), meta["normalizer"])
  native_params, native_norm = results["native"]
  for name in ("lerobot", "zarr", "robomimic"):
    params, norm = results[name]
    assert norm == native_norm, name
    for a, b in zip(native_params, params):
      np.testing.assert_array_equal(a, b, err_msg=name)


def test_lerobot_style_feature_names_map_onto_obs_keys(tmp_path, pusht_demos):
  """A user's LeRobot dataset names keypoints observation.environment_state (as lerobot/pusht)."""
  from dpjax.data import open_dataset, save_dataset
  from dpjax import train
  store = open_dataset(pusht_demos, key_map={"obs/keypoints": "obs/environment_state",
                                             "action": "action"})
  save_dataset(store, tmp_path / "lr", fmt="lerobot")
  cfg = tiny_config(workdir=str(tmp_path / "run"), dataset=str(tmp_path / "lr"),
                    obs_keys=("keypoints",), num_steps=2, ckpt_every=2, log_every=2,
                    dataset_keys="observation.environment_state=obs/keypoints,action=action")
  out = train.train(cfg, log=_quiet)
  assert out["step"] == 2 and np.isfinite(out["loss"])


def test_cli_inspect_filter_and_bad_input(tmp_path, pusht_demos):
  r = _cli("inspect", pusht_demos, f"--json={tmp_path / 'report.json'}")
  assert r.returncode == 0, r.stderr
  assert "episodes" in r.stdout.lower()
  report = json.load(open(tmp_path / "report.json"))
  assert report  # a structured report, checked in detail by test_quality.py

  r = _cli("filter", pusht_demos, f"--out={tmp_path / 'smooth'}", "--max_jerk_percentile=50")
  assert r.returncode == 0, r.stderr
  from dpjax.data import open_dataset
  kept = open_dataset(tmp_path / "smooth")
  assert 0 < kept.n_episodes < 8

  # Bad input: unknown command, missing dataset, existing output (left untouched).
  assert _cli("frobnicate", pusht_demos).returncode != 0
  r = _cli("inspect", str(tmp_path / "absent"))
  assert r.returncode == 1 and "no dataset at" in r.stderr
  before = open(tmp_path / "smooth" / "meta.json").read()
  r = _cli("convert", pusht_demos, str(tmp_path / "smooth"), "--to=dpjax")
  assert r.returncode == 1 and "exists" in r.stderr
  assert open(tmp_path / "smooth" / "meta.json").read() == before
  r = _cli("convert", pusht_demos, str(tmp_path / "x"), "--to=lerobot", "--keys=nope=obs/x")
  assert r.returncode == 1 and "nope" in r.stderr and not os.path.exists(tmp_path / "x")
