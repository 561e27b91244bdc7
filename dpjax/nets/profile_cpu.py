"""Time the U-Net denoiser: forward and forward+backward (loss gradient).

Example::

  python -m dpjax.nets.profile_cpu --batch 256 --horizon 16 --dtype float32 bfloat16
  python -m dpjax.nets.profile_cpu --batch 1 --modes fwd --ddim_steps 10

Each case is jitted, run once to compile, then timed ``--repeats`` times with
``block_until_ready``; the table shows the median and the min. ``GFLOP/s``
uses XLA's own flop count of the compiled program. ``--ddim_steps N`` also
times N sequential batch-``B`` forwards inside one jitted ``fori_loop`` (the
shape of a DDIM action-chunk sampler, without the scheduler arithmetic).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp

from dpjax.nets import make_denoiser

CONFIGS = {
    # The diffusion_policy Push-T low-dim U-Net (65,783,298 parameters).
    "pusht": dict(action_dim=2, global_cond_dim=40, diffusion_step_embed_dim=256,
                  down_dims=(256, 512, 1024), kernel_size=5, n_groups=8, cond_predict_scale=True),
    "small": dict(action_dim=2, global_cond_dim=40, diffusion_step_embed_dim=64,
                  down_dims=(64, 128, 256), kernel_size=5, n_groups=8, cond_predict_scale=True),
}


def _time(fn, args, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, statistics.median(times), min(times)


def _flops(fn, args):
    try:
        cost = fn.lower(*args).compile().cost_analysis()
        if isinstance(cost, (list, tuple)):
            cost = cost[0]
        return float(cost.get("flops", float("nan")))
    except Exception:  # cost analysis is best-effort; timing is what matters
        return float("nan")


def profile(config: str, batch: int, horizon: int, dtype: str, conv_impl: str, modes, repeats: int,
            ddim_steps: int):
    """Yield table rows ``(label, compile_s, median_ms, min_ms, gflops)`` for one setting."""
    cfg = dict(CONFIGS[config])
    action_dim = cfg.pop("action_dim")
    cond_dim = cfg.pop("global_cond_dim")
    model = make_denoiser("unet1d", action_dim, cond_dim, horizon,
                          dtype=None if dtype == "float32" else jnp.dtype(dtype), conv_impl=conv_impl, **cfg)
    key = jax.random.key(0)
    kx, kc, kn, kp = jax.random.split(key, 4)
    x = jax.random.normal(kx, (batch, horizon, action_dim))
    t = jnp.arange(batch, dtype=jnp.int32) % 100
    gc = jax.random.normal(kc, (batch, cond_dim))
    noise = jax.random.normal(kn, x.shape)
    params = jax.jit(model.init)(kp, x, t, gc)["params"]

    fwd = jax.jit(lambda p, x, t, c: model.apply({"params": p}, x, t, c))

    def loss(p, x, t, c, n):
        return jnp.mean(jnp.square(model.apply({"params": p}, x, t, c, train=True) - n))

    grad = jax.jit(jax.value_and_grad(loss))

    def chunk(p, x, c):
        def body(i, xi):
            ti = jnp.full((x.shape[0],), 90 - 10 * i, jnp.int32)
            return xi - 0.1 * model.apply({"params": p}, xi, ti, c)
        return jax.lax.fori_loop(0, ddim_steps, body, x)

    cases = {
        "fwd": (fwd, (params, x, t, gc)),
        "fwd+bwd": (grad, (params, x, t, gc, noise)),
    }
    if ddim_steps:
        cases[f"{ddim_steps}x fwd loop"] = (jax.jit(chunk), (params, x, gc))
    for name, (fn, args) in cases.items():
        if name.split()[0] not in modes and not (name.endswith("loop") and ddim_steps):
            continue
        c, med, mn = _time(fn, args, repeats)
        fl = _flops(fn, args)
        label = f"{config} B={batch} T={horizon} {dtype} {conv_impl} {name}"
        yield label, c, med * 1e3, mn * 1e3, fl / med / 1e9


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", choices=sorted(CONFIGS), default="pusht")
    ap.add_argument("--batch", type=int, nargs="+", default=[256])
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--dtype", nargs="+", choices=["float32", "bfloat16"], default=["float32"])
    ap.add_argument("--conv_impl", nargs="+", choices=["im2col", "xla"], default=["im2col"])
    ap.add_argument("--modes", nargs="+", choices=["fwd", "fwd+bwd"], default=["fwd", "fwd+bwd"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--ddim_steps", type=int, default=0)
    args = ap.parse_args(argv)

    print(f"jax {jax.__version__} on {jax.devices()[0].platform} ({jax.device_count()} device(s))")
    header = f"{'case':<58} {'compile s':>9} {'median ms':>10} {'min ms':>9} {'GFLOP/s':>8}"
    print(header)
    print("-" * len(header))
    for b in args.batch:
        for dt in args.dtype:
            for impl in args.conv_impl:
                for row in profile(args.config, b, args.horizon, dt, impl, args.modes, args.repeats,
                                   args.ddim_steps):
                    print(f"{row[0]:<58} {row[1]:>9.1f} {row[2]:>10.1f} {row[3]:>9.1f} {row[4]:>8.1f}",
                          flush=True)


if __name__ == "__main__":
    main()
