"""Learning-rate schedule and EMA against the reference formulas, re-derived here in float64."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpjax import optim


def test_warmup_cosine_matches_closed_form():
  cfg = optim.OptimConfig(lr=1e-4, warmup_steps=500, total_steps=10_000)
  fn = optim.lr_schedule(cfg)
  for step in [0, 1, 250, 499, 500, 501, 5250, 9999, 10_000, 12_000]:
    if step < 500:
      want = 1e-4 * step / 500
    else:
      progress = min((step - 500) / 9500, 1.0)
      want = 1e-4 * 0.5 * (1 + math.cos(math.pi * progress))
    assert float(fn(step)) == pytest.approx(want, rel=1e-5, abs=1e-12), step


def test_reference_ema_decay_schedule():
  cfg = optim.EMAConfig()
  for step in [0, 1, 2, 3, 10, 1000, 10**6, 10**8]:
    s = max(0, step - 1)
    want = 0.0 if s <= 0 else min(max(1 - (1 + s) ** -0.75, 0.0), 0.9999)
    assert float(optim.ema_decay(cfg, step)) == pytest.approx(want, rel=1e-6, abs=1e-7), step
  assert float(optim.ema_decay(optim.EMAConfig(mode="fixed", decay=0.995), 7)) == \
      pytest.approx(0.995)
  with pytest.raises(ValueError):
    optim.ema_decay(optim.EMAConfig(mode="bogus"), 1)


def test_ema_update_is_the_convex_combination():
  rng = np.random.default_rng(0)
  e = {"w": rng.standard_normal((3, 4)).astype(np.float32)}
  p = {"w": rng.standard_normal((3, 4)).astype(np.float32)}
  out = optim.ema_update(jax.tree.map(jnp.asarray, e), jax.tree.map(jnp.asarray, p), 0.9)
  np.testing.assert_allclose(out["w"], 0.9 * e["w"].astype(np.float64) + 0.1 * p["w"], rtol=1e-6)


def test_adamw_first_step():
  # First AdamW step with bias correction moves each weight by lr * sign(g) (|g| >> eps),
  # plus decoupled weight decay lr * wd * w.
  cfg = optim.OptimConfig(lr=1e-2, warmup_steps=0, total_steps=100, weight_decay=0.1,
                          grad_clip_norm=0.0, schedule="constant")
  tx = optim.make_optimizer(cfg)
  w = jnp.array([1.0, -2.0, 3.0])
  g = jnp.array([0.5, -0.1, 2.0])
  upd, _ = tx.update(g, tx.init(w), w)
  np.testing.assert_allclose(upd, -1e-2 * (np.sign(g) + 0.1 * np.asarray(w)), rtol=1e-4)


def _adam_two_steps_f64(g1, g2, lr, b1, b2, eps):
  """Float64 Adam (bias-corrected, no weight decay): the second step's update."""
  m = (1 - b1) * g1
  v = (1 - b2) * g1 ** 2
  m = b1 * m + (1 - b1) * g2
  v = b2 * v + (1 - b2) * g2 ** 2
  return -lr * (m / (1 - b1 ** 2)) / (np.sqrt(v / (1 - b2 ** 2)) + eps)


def test_global_norm_clipping_before_adam():
  # Adam's first step is sign(g) whatever g's scale, so clipping shows in the second step: a
  # first gradient of norm 100 clipped to norm 1, then a small one (norm 0.05, unclipped),
  # against float64 Adam fed the clipped and the raw gradients. The default clip (1.0) is what
  # every training run uses.
  w = jnp.array([1.0, -2.0, 3.0])
  g1 = np.array([50.0, -10.0, 85.0]); g1 *= 100 / np.linalg.norm(g1)
  g2 = np.array([0.03, 0.04, -0.0])
  cfg = optim.OptimConfig(lr=1.0, warmup_steps=0, schedule="constant", weight_decay=0.0)
  assert cfg.grad_clip_norm == 1.0
  want_clipped = _adam_two_steps_f64(g1 / np.linalg.norm(g1), g2, 1.0, cfg.b1, cfg.b2, cfg.eps)
  want_raw = _adam_two_steps_f64(g1, g2, 1.0, cfg.b1, cfg.b2, cfg.eps)
  assert np.max(np.abs(want_clipped - want_raw)) > 0.1   # the two references are far apart
  for clip, want in ((1.0, want_clipped), (0.0, want_raw)):
    tx = optim.make_optimizer(dataclasses.replace(cfg, grad_clip_norm=clip))
    st = tx.init(w)
    _, st = tx.update(jnp.asarray(g1, jnp.float32), st, w)
    upd, _ = tx.update(jnp.asarray(g2, jnp.float32), st, w)
    np.testing.assert_allclose(upd, want, rtol=1e-4, atol=1e-6, err_msg=f"clip {clip}")
