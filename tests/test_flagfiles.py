"""Every training flagfile in experiments/ is valid as shipped: it parses with dpjax.train's own
flags, the trainer's structural checks accept it, and the env it evaluates in exists and gives
every observation key it conditions on, at the image size it trains at."""
import glob
import os

import pytest

import envs
from dpjax import eval as eval_lib
from launch import grid

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAIN_FLAGFILES = sorted(p for p in glob.glob(os.path.join(ROOT, "experiments", "*.flags"))
                         if "python -m dpjax.main" not in open(p).read())


def test_found_the_flagfiles():
  names = {os.path.basename(p) for p in TRAIN_FLAGFILES}
  assert {"pusht_state.flags", "pusht_image.flags", "arm_block_push_state.flags",
          "arm_block_push_image.flags", "hand_relocate_state_bc.flags",
          "robomimic_lift_lowdim.flags"} <= names
  assert "pusht_quickstart.flags" not in names            # a dpjax.main flagfile


@pytest.mark.parametrize("path", TRAIN_FLAGFILES, ids=os.path.basename)
def test_flagfile_is_a_valid_training_config(path, monkeypatch):
  monkeypatch.chdir(ROOT)                                  # nested --flagfile paths are relative
  cfg = grid._train_flag_values([f"--flagfile={path}"], os.path.basename(path))
  assert grid._trainer_rejects(cfg) is None
  if not cfg.eval_env:  # offline training on another simulator's data (robomimic): no env here
    assert os.path.basename(path).startswith("robomimic_") and cfg.dataset.endswith(".hdf5")
    assert cfg.val_ratio > 0  # validation loss is what picks its best checkpoint
    return
  assert cfg.eval_env in envs.registered()
  image_keys = [k for k in cfg.obs_keys if k.startswith("image")]
  overrides = eval_lib.image_env_config(image_keys, cfg.render_size) if image_keys else {}
  shapes = envs.make(cfg.eval_env, **overrides).observation_shapes
  for k in cfg.obs_keys:
    assert k in shapes, (k, sorted(shapes))
  for k in image_keys:
    assert shapes[k] == (cfg.render_size, cfg.render_size, 3)
