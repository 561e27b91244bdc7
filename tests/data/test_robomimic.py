"""robomimic HDF5 datasets: read as robomimic lays them out, filter keys, the writer, bad input.

The fixture file is written here with h5py directly, following robomimic's documented layout
(data/demo_<n>/{actions, obs/*, next_obs/*, states, rewards, dones}, num_samples, env_args,
mask/<filter key>), not with dpjax's writer, so reader and writer are checked independently.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, tiny_config

h5py = pytest.importorskip("h5py")

# demo number -> frames; written out of order, and HDF5 lists groups by name (demo_10 before
# demo_2), while robomimic orders demos by number
LENGTHS = {10: 4, 0: 6, 2: 5}
ENV_ARGS = {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}}


def _demo_arrays(n: int, t: int) -> dict[str, np.ndarray]:
  rng = np.random.default_rng(n)
  return {
      "actions": rng.uniform(-1, 1, (t, 7)).astype(np.float32),
      "obs/object": rng.normal(size=(t, 10)).astype(np.float64),
      "obs/robot0_eef_pos": rng.normal(size=(t, 3)).astype(np.float64),
      "obs/agentview_image": rng.integers(0, 256, (t, 8, 8, 3), dtype=np.uint8),
      "next_obs/object": rng.normal(size=(t, 10)),
      "states": rng.normal(size=(t, 5)),
      "rewards": (np.arange(t) == t - 1).astype(np.float64),
      "dones": (np.arange(t) == t - 1).astype(np.int64),
  }


def _write(path, lengths=LENGTHS, masks=None, edit=None):
  """A robomimic-layout file; ``edit(f)`` damages it before it is closed."""
  with h5py.File(path, "w") as f:
    data = f.create_group("data")
    for n, t in lengths.items():
      g = data.create_group(f"demo_{n}")
      g.attrs["num_samples"] = t
      for name, arr in _demo_arrays(n, t).items():
        g.create_dataset(name, data=arr)
    data.attrs["total"] = sum(lengths.values())
    data.attrs["env_args"] = json.dumps(ENV_ARGS)
    masks = {"train": ["demo_0", "demo_10"], "valid": ["demo_2"]} if masks is None else masks
    for name, demos in masks.items():
      f.create_dataset(f"mask/{name}", data=np.array([d.encode() for d in demos], dtype="S8"))
    if edit:
      edit(f)
  return str(path)


def _concat(key: str, demos) -> np.ndarray:
  return np.concatenate([_demo_arrays(n, LENGTHS[n])[key] for n in demos], 0)


def test_reads_the_layout_in_demo_order_with_dpjax_key_names(tmp_path):
  from dpjax.data import detect_format, open_dataset
  path = _write(tmp_path / "low_dim.hdf5")
  assert detect_format(path) == "robomimic"
  store = open_dataset(path)
  assert set(store.data) == {"action", "obs/object", "obs/robot0_eef_pos", "obs/image_agentview",
                             "sim_state", "reward", "done"}  # next_obs is not read by default
  order = [0, 2, 10]
  np.testing.assert_array_equal(store.episode_lengths(), [LENGTHS[n] for n in order])
  for src, key in [("actions", "action"), ("obs/object", "obs/object"),
                   ("obs/agentview_image", "obs/image_agentview"), ("states", "sim_state"),
                   ("dones", "done")]:
    np.testing.assert_array_equal(store.data[key], _concat(src, order), err_msg=key)
    assert store.data[key].dtype == _concat(src, order).dtype, key
  assert store.meta["per_episode"]["demo"] == ["demo_0", "demo_2", "demo_10"]
  assert store.meta["robomimic"]["env_args"] == ENV_ARGS
  assert store.meta["robomimic"]["filter_keys"] == {"train": 2, "valid": 1}
  assert store.meta["fps"] == 20.0  # robosuite's control_freq
  # an HDF5 file is recognised by its signature whatever its name
  os.rename(path, tmp_path / "demos.bin")
  assert detect_format(tmp_path / "demos.bin") == "robomimic"


def test_filter_keys_and_key_maps_select_demos_and_datasets(tmp_path):
  from dpjax.data import DatasetError, open_dataset
  path = _write(tmp_path / "low_dim.hdf5")
  train = open_dataset(path, filter_key="train")
  assert train.meta["per_episode"]["demo"] == ["demo_0", "demo_10"]
  np.testing.assert_array_equal(train.data["action"], _concat("actions", [0, 10]))
  assert train.meta["robomimic"]["filter_key"] == "train"
  picked = open_dataset(path, key_map="actions=action,next_obs/object=obs/next_object",
                        filter_key="valid")
  assert set(picked.data) == {"action", "obs/next_object"}
  np.testing.assert_array_equal(picked.data["obs/next_object"], _concat("next_obs/object", [2]))
  with pytest.raises(DatasetError, match=r"no filter key 'better'.*\['train', 'valid'\]"):
    open_dataset(path, filter_key="better")
  with pytest.raises(DatasetError, match=r"demo_0: has no \['obs/absent'\]"):
    open_dataset(path, key_map="obs/absent=obs/x")


def test_training_data_concatenates_low_dim_keys_of_the_filtered_demos(tmp_path):
  """--dataset=FILE.hdf5 --dataset_filter=train --obs_keys=object,robot0_eef_pos: the policy's
  input is the two keys side by side, in --obs_keys order, over the train demos only."""
  from dpjax import train
  path = _write(tmp_path / "low_dim.hdf5")
  cfg = tiny_config(dataset=path, dataset_filter="train", obs_keys=("robot0_eef_pos", "object"),
                    val_ratio=0.0, workdir=str(tmp_path / "run"))
  data = train.load_training_data(cfg, log=lambda *a: None)
  want = np.concatenate([_concat("obs/robot0_eef_pos", [0, 10]), _concat("obs/object", [0, 10])], -1)
  np.testing.assert_array_equal(data.obs_all, want.astype(np.float32))
  np.testing.assert_array_equal(data.act_all, _concat("actions", [0, 10]))
  assert len(data.train_eps) == 2


def test_writer_round_trips_a_store_exactly(tmp_path):
  from dpjax.data import EpisodeStore, open_dataset, save_dataset
  rng = np.random.default_rng(0)
  ends = np.array([3, 7, 12])
  store = EpisodeStore(
      data={"action": rng.normal(size=(12, 2)).astype(np.float32),
            "obs/keypoints": rng.normal(size=(12, 4)).astype(np.float32),
            "obs/image_top": rng.integers(0, 256, (12, 4, 4, 3), dtype=np.uint8),
            "state": rng.normal(size=(12, 5))},
      episode_ends=ends, meta={"env": "pusht", "per_episode": {"success": [True, False, True]}})
  out = tmp_path / "export.hdf5"
  save_dataset(store, out, fmt="robomimic")
  # robomimic's names, as robomimic's own loaders look for them
  with h5py.File(out, "r") as f:
    assert sorted(f["data"]) == ["demo_0", "demo_1", "demo_2"]
    g = f["data/demo_1"]
    assert g.attrs["num_samples"] == 4
    np.testing.assert_array_equal(g["actions"][()], store.data["action"][3:7])
    np.testing.assert_array_equal(g["obs/top_image"][()], store.data["obs/image_top"][3:7])
    assert f["data"].attrs["total"] == 12
  back = open_dataset(out)
  assert back.meta == store.meta
  np.testing.assert_array_equal(back.episode_ends, ends)
  assert set(back.data) == set(store.data)
  for k, v in store.data.items():
    np.testing.assert_array_equal(back.data[k], v, err_msg=k)
    assert back.data[k].dtype == v.dtype, k
  # an existing file is never overwritten without overwrite=True
  before = out.read_bytes()
  with pytest.raises(FileExistsError):
    save_dataset(store, out, fmt="robomimic")
  assert out.read_bytes() == before
  assert [p.name for p in tmp_path.iterdir()] == ["export.hdf5"]  # no temporary left behind
  # a filter key added to such a file (robomimic's split tools do) keeps the dpjax names and meta
  with h5py.File(out, "a") as f:
    f.create_dataset("mask/ends", data=np.array([b"demo_0", b"demo_2"]))
  ends_only = open_dataset(out, filter_key="ends")
  assert ends_only.meta == {"env": "pusht", "per_episode": {"success": [True, True]}}
  np.testing.assert_array_equal(ends_only.episode_lengths(), [3, 5])
  np.testing.assert_array_equal(ends_only.data["obs/image_top"], store.data["obs/image_top"][
      np.r_[0:3, 7:12]])


def _nan(f):
  f["data/demo_2/actions"][1, 3] = np.nan


@pytest.mark.parametrize("edit, match", [
    (lambda f: f["data/demo_2"].pop("actions"), r"demo_2: has no actions"),
    (lambda f: (f["data/demo_0"].pop("states"),
                f["data/demo_0"].create_dataset("states", data=np.zeros((2, 5)))),
     r"demo_0: states has 2 frames but actions has 6"),
    (lambda f: f["data/demo_10"].attrs.__setitem__("num_samples", 9),
     r"demo_10: num_samples is 9 but it holds 4 frames"),
    (lambda f: f["data/demo_2"].create_dataset("obs/extra", data=np.zeros((5, 1))),
     r"demo_2: holds \['obs/extra'\] where the first demo \(demo_0\)"),
    (_nan, r"key 'action'.*episode 1"),
    (lambda f: f.create_dataset("mask/broken", data=np.array([b"demo_7"])), None),
])
def test_malformed_files_are_refused_with_the_place_named(tmp_path, edit, match):
  from dpjax.data import DatasetError, open_dataset
  path = _write(tmp_path / "bad.hdf5", edit=edit)
  if match is None:  # a filter key naming a demo that is not there
    with pytest.raises(DatasetError, match=r"mask/broken names demos not in data/: \['demo_7'\]"):
      open_dataset(path, filter_key="broken")
    assert open_dataset(path).n_episodes == 3
    return
  with pytest.raises(DatasetError, match=match):
    open_dataset(path)


def test_unreadable_files_and_misplaced_filter_keys(tmp_path):
  from dpjax.data import DatasetError, open_dataset, save_dataset
  junk = tmp_path / "junk.hdf5"
  junk.write_bytes(b"not an hdf5 file at all" * 10)
  with pytest.raises(DatasetError, match="not a readable HDF5 file"):
    open_dataset(junk)
  with h5py.File(tmp_path / "nodata.hdf5", "w") as f:
    f.create_group("demos")
  with pytest.raises(DatasetError, match=r"needs a data/ group, found \['demos'\]"):
    open_dataset(tmp_path / "nodata.hdf5")
  with h5py.File(tmp_path / "nodemos.hdf5", "w") as f:
    f.create_group("data/episode_0")
  with pytest.raises(DatasetError, match="no demo_<n> groups"):
    open_dataset(tmp_path / "nodemos.hdf5")
  store = open_dataset(_write(tmp_path / "ok.hdf5"), key_map="actions=action")
  save_dataset(store, tmp_path / "native")
  with pytest.raises(DatasetError, match="dpjax dataset; filter keys .* robomimic"):
    open_dataset(tmp_path / "native", filter_key="train")
  # --dataset_filter on such a dataset: refused before the run writes anything
  from dpjax import train
  cfg = tiny_config(dataset=str(tmp_path / "native"), dataset_filter="train", obs_keys=(),
                    workdir=str(tmp_path / "run"))
  with pytest.raises(DatasetError, match="the filter key 'train' does not apply"):
    train.train(cfg, log=lambda *a: None)
  assert not (tmp_path / "run").exists()


def test_cli_converts_a_subset_and_refuses_a_missing_filter_key(tmp_path):
  env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
  path = _write(tmp_path / "image.hdf5")

  def cli(*args):
    return subprocess.run([sys.executable, "-m", "dpjax.data", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=240)

  r = cli("convert", path, str(tmp_path / "valid"), "--filter_key=valid")
  assert r.returncode == 0, r.stderr
  from dpjax.data import open_dataset
  out = open_dataset(tmp_path / "valid")
  assert out.meta["per_episode"]["demo"] == ["demo_2"]
  np.testing.assert_array_equal(out.data["obs/image_agentview"], _concat("obs/agentview_image", [2]))
  r = cli("convert", path, str(tmp_path / "nope"), "--filter_key=better")
  assert r.returncode == 1 and not (tmp_path / "nope").exists()
  assert r.stderr.strip().splitlines()[-1].startswith("error: ") and "'better'" in r.stderr
  # diffusion_policy's abs-action representation: the axis-angle at dims 3:6 as 6-D, written back
  # as robomimic HDF5 (its 7-D actions become 10-D; from_6d gives them back)
  r = cli("convert", path, str(tmp_path / "abs6d.hdf5"), "--to=robomimic", "--action_rotation_6d=3")
  assert r.returncode == 0, r.stderr
  from dpjax.data import rotation
  six = open_dataset(tmp_path / "abs6d.hdf5")
  assert six.data["action"].shape == (15, 10) and six.meta["action_rotation_6d"] == [3]
  np.testing.assert_allclose(rotation.from_6d(six.data["action"], [3]),
                             _concat("actions", [0, 2, 10]), atol=1e-5)
  r = cli("convert", path, str(tmp_path / "bad6d"), "--action_rotation_6d=three")
  assert r.returncode == 1 and not (tmp_path / "bad6d").exists()
  assert "'three' is not an action dimension" in r.stderr.strip().splitlines()[-1]
