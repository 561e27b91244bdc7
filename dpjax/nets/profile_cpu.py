"""CPU profile of the U-Net denoiser: which lowering is fastest on XLA:CPU.

Run ``python -m dpjax.nets.profile_cpu`` (prints the table recorded below,
then measures this machine; ``--recorded`` only prints). Cases:

* ``train``: one training step of the Push-T U-Net (65.8M parameters) at
  batch 256, horizon 16: ``jax.value_and_grad`` of MSE(eps_pred, eps) plus
  ``optax.adamw``, jitted with the params and optimizer state donated;
* ``ddim10``: one DDIM-10 action chunk at batch 1 (``dpjax.diffusion.sample``,
  10 forwards in one ``lax.scan``).

Variants are built once, compiled, then timed in interleaved rounds
(``block_until_ready``); the table gives the min and the median over rounds
and the process CPU time (user + sys) of a train step. The min is the
figure to compare on a shared machine: other processes inflate the median.
``--components`` adds layer-level timings (fwd + bwd, batch 256) of the
alternatives that lost: lax.conv, transposed convolution, GroupNorm forms.

Recorded table
--------------
2-core Xeon @ 2.6 GHz (Ice Lake: AVX-512 + VNNI; this VM exposes no AMX and
no avx512_bf16), jax 0.10.2, float32 unless noted, shared with other jobs
(the medians are inflated by them; compare the mins). Reference: PyTorch
ConditionalUnet1D on the same 2 cores, 2860 ms / train step, 246 ms / DDIM-10.

  variant      train min train med train cpu ddim10 min ddim10 med
  auto              1838      3927      3820      160.6      302.7
  im2col            2039      4441      4190      154.6      296.2
  taps              2140      4530      4400      336.7      638.6
  xla                  -         -         -     4648.6     9557.5
  auto-bf16         2230      4499      4300      219.1      440.6
  (ms; train cpu = process user+sys CPU time per step. An earlier, quieter
  run: train min auto 1725, im2col 1951, taps 1894, auto-bf16 1967 ms;
  ddim10 min 153 / 144 / 328 / 214 ms. At batch 1 "auto" is im2col.)

  "xla" (lax.conv for every stride-1 conv): the first train step (compile
  included) took 433 s; its T=4, k=5 convs take seconds each.

  layer (fwd+bwd, B=256)       lowering               min ms
  conv k5 T=16 256->256        im2col / taps / xla    48.5 / 49.3 / 37.3
  conv k5 T=8 512->512         im2col / taps / xla    58.7 / 74.7 / 71.1 (auto 52.4)
  conv k5 T=4 1024->1024       im2col / taps / xla    142.1 / 114.1 / seconds
  upsample T=4 512             polyphase / lax conv_transpose   38.9 / 1247.4
  upsample T=8 256             polyphase / lax conv_transpose   23.0 / 1028.8
  groupnorm+mish T=16 256      two-pass / one-pass    7.1 / 5.8
  groupnorm+mish T=4 1024      two-pass / one-pass    9.6 / 10.2
  (layer timings vary by ~30% run to run on the shared cores.)

Conclusions: "auto" is the default (lax.conv where the kernel fits in the
input, per-tap matmuls at the deepest level, im2col at small batch): 1.6x
faster than the reference per train step and 1.5x per DDIM-10 chunk. Batch-1
sampling is bound by streaming the 263 MB of float32 weights per forward.
bfloat16 does not help on this CPU (no bf16 matmul units: its matmuls run
at a half to a third of the float32 rate). The transposed conv stays polyphase
matmuls (30-45x faster than lax's). GroupNorm stays two-pass: the one-pass
form is no faster within the noise and loses precision when |mean| >> std.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dpjax.nets import layers, make_denoiser

_DOC = __doc__ or ""  # empty under python -OO
RECORDED = _DOC[_DOC.find("Recorded table"):]

PUSH_T = dict(action_dim=2, global_cond_dim=40, diffusion_step_embed_dim=256, down_dims=(256, 512, 1024),
              kernel_size=5, n_groups=8, cond_predict_scale=True)

# name -> (make_denoiser overrides, time the train step?)
VARIANTS = {
    "auto": (dict(conv_impl="auto"), True),
    "im2col": (dict(conv_impl="im2col"), True),
    "taps": (dict(conv_impl="taps"), True),
    # lax.conv everywhere: its T=4/k=5 convs take seconds each (the first
    # train step did not finish in 400 s), so only the chunk is timed.
    "xla": (dict(conv_impl="xla"), False),
    "auto-bf16": (dict(conv_impl="auto", dtype=jnp.bfloat16), True),
}


def _cpu_seconds():
    t = os.times()
    return t.user + t.system


def build(name, batch=256, horizon=16, ddim_steps=10, seed=0):
    """Compile one variant; returns a dict with ``train()`` / ``ddim()`` callables."""
    import optax

    from dpjax.diffusion import make_schedule, sample

    overrides, do_train = VARIANTS[name]
    cfg = dict(PUSH_T)
    da, dc = cfg.pop("action_dim"), cfg.pop("global_cond_dim")
    model = make_denoiser("unet1d", da, dc, horizon, **cfg, **overrides)
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.standard_normal((batch, horizon, da)), jnp.float32)
    eps = jnp.asarray(rng.standard_normal((batch, horizon, da)), jnp.float32)
    cond = jnp.asarray(rng.standard_normal((batch, dc)), jnp.float32)
    t = jnp.asarray(rng.integers(0, 100, batch), jnp.int32)
    # Parameters from numpy: model.init compiles one threefry per leaf (slow on CPU).
    shapes = jax.eval_shape(model.init, jax.random.key(0), x[:1], t[:1], cond[:1])["params"]
    params = jax.tree.map(lambda s: jnp.asarray(0.02 * rng.standard_normal(s.shape), jnp.float32), shapes)
    tx = optax.adamw(1e-4, weight_decay=1e-6)

    def step(p, o, x, t, c, eps):
        loss, g = jax.value_and_grad(lambda p: jnp.mean(jnp.square(model.apply({"params": p}, x, t, c) - eps)))(p)
        updates, o = tx.update(g, o, p)
        return optax.apply_updates(p, updates), o, loss

    schedule = make_schedule("squaredcos_cap_v2", 100, prediction_type="epsilon")

    def chunk(p, x_T, c):
        denoise = lambda xt, tt: model.apply({"params": p}, xt, tt, c)
        return sample(denoise, schedule, jax.random.key(1), x_T, num_inference_steps=ddim_steps, method="ddim")

    v = dict(name=name, train_s=[], train_cpu=[], ddim_s=[])
    t0 = time.perf_counter()
    ddim = jax.jit(chunk)
    state = [params, None]  # the train step donates (replaces) the params
    jax.block_until_ready(ddim(params, x[:1], cond[:1]))
    v["ddim"] = lambda: jax.block_until_ready(ddim(state[0], x[:1], cond[:1]))
    if do_train:
        train = jax.jit(step, donate_argnums=(0, 1))
        state[:] = train(params, tx.init(params), x, t, cond, eps)[:2]
        jax.block_until_ready(state)

        def run_train():
            state[:] = train(state[0], state[1], x, t, cond, eps)[:2]
            jax.block_until_ready(state)

        v["train"] = run_train
    v["compile_s"] = time.perf_counter() - t0
    return v


def measure(names, rounds=4, ddim_reps=5, **kw):
    """Interleaved timing of the named variants; returns table rows."""
    built = []
    for name in names:
        built.append(build(name, **kw))
        print(f"  built {name} (compile + first call {built[-1]['compile_s']:.0f} s)", flush=True)
    for _ in range(rounds):
        for v in built:
            if "train" in v:
                c0, t0 = _cpu_seconds(), time.perf_counter()
                v["train"]()
                v["train_s"].append(time.perf_counter() - t0)
                v["train_cpu"].append(_cpu_seconds() - c0)
            for _ in range(ddim_reps if "train" in v else 1):
                t0 = time.perf_counter()
                v["ddim"]()
                v["ddim_s"].append(time.perf_counter() - t0)
    rows = []
    for v in built:
        tr = v["train_s"]
        rows.append((v["name"],
                     min(tr) * 1e3 if tr else float("nan"),
                     statistics.median(tr) * 1e3 if tr else float("nan"),
                     statistics.median(v["train_cpu"]) * 1e3 if tr else float("nan"),
                     min(v["ddim_s"]) * 1e3, statistics.median(v["ddim_s"]) * 1e3))
    return rows


def format_rows(rows):
    lines = [f"{'variant':<12} {'train min':>9} {'train med':>9} {'train cpu':>9} {'ddim10 min':>10} {'ddim10 med':>10}"]
    for r in rows:
        lines.append(f"{r[0]:<12} {r[1]:>9.0f} {r[2]:>9.0f} {r[3]:>9.0f} {r[4]:>10.1f} {r[5]:>10.1f}")
    lines.append("(ms; train cpu = process user+sys CPU time per step, 2 cores)")
    return "\n".join(lines)


# ---------------------------------------------------------------- layer-level alternatives
def _conv_transpose_xla(x, kernel):
    """torch ConvTranspose1d(k4, s2, p1) as lax.conv on the 2x-dilated input (flipped taps)."""
    return lax.conv_general_dilated(x, kernel[::-1], (1,), [(2, 2)], lhs_dilation=(2,),
                                    dimension_numbers=("NWC", "WIO", "NWC"))


def _group_norm_one_pass(x, groups, scale, bias, eps=1e-5):
    B, T, C = x.shape
    g = x.reshape(B, T, groups, C // groups)
    m = jnp.mean(g, axis=(1, 3), keepdims=True)
    m2 = jnp.mean(g * g, axis=(1, 3), keepdims=True)
    return ((g - m) * lax.rsqrt(m2 - m * m + eps)).reshape(B, T, C) * scale + bias


def _best_ms(fn, args, reps):
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def components(reps=5, batch=256):
    """Layer-level fwd+bwd timings (min ms) of the lowering alternatives."""
    key = jax.random.key(0)
    out = []

    def fwd_bwd(f, x, w):
        g = jax.random.normal(key, jax.eval_shape(f, x, w).shape)
        return jax.jit(jax.grad(lambda x, w: jnp.sum(f(x, w) * g), argnums=(0, 1)))

    for T, ci, co in [(16, 256, 256), (8, 512, 512), (4, 1024, 1024)]:
        x = jax.random.normal(key, (batch, T, ci))
        w = 0.01 * jax.random.normal(key, (5, ci, co))
        for impl in layers.CONV_IMPLS:
            if impl == "xla" and T < 5:
                out.append((f"conv k5 T={T} {ci}->{co}", impl, float("nan"), "seconds: kernel longer than input"))
                continue
            f = lambda x, w, impl=impl: layers.conv1d_same(x, w, None, impl)
            out.append((f"conv k5 T={T} {ci}->{co}", impl, _best_ms(fwd_bwd(f, x, w), (x, w), reps), ""))
    for T, c in [(4, 512), (8, 256)]:
        x = jax.random.normal(key, (batch, T, c))
        w = 0.02 * jax.random.normal(key, (4, c, c))
        for name, f in [("polyphase", layers.upsample_polyphase), ("lax conv_transpose", _conv_transpose_xla)]:
            out.append((f"upsample T={T} {c}", name, _best_ms(fwd_bwd(f, x, w), (x, w), reps), ""))
    for T, c in [(16, 256), (4, 1024)]:
        x = jax.random.normal(key, (batch, T, c)) + 0.5
        s, b = jnp.ones(c), jnp.zeros(c)
        g = jax.random.normal(key, x.shape)
        for name, f in [("two-pass", layers.group_norm), ("one-pass", _group_norm_one_pass)]:
            fn = jax.jit(jax.grad(lambda x, f=f: jnp.sum(layers.mish(f(x, 8, s, b)) * g)))
            out.append((f"groupnorm+mish T={T} {c}", name, _best_ms(fn, (x,), reps), ""))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=_DOC[:_DOC.find("Recorded table")],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recorded", action="store_true", help="only print the recorded table")
    ap.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=list(VARIANTS))
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--components", action="store_true", help="also time layer-level alternatives")
    args = ap.parse_args(argv)

    print(RECORDED)
    if args.recorded:
        return
    print(f"Measuring: jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}", flush=True)
    rows = measure(args.variants, rounds=args.rounds, batch=args.batch, horizon=args.horizon)
    print(format_rows(rows))
    if args.components:
        print(f"\n{'layer (fwd+bwd, B=' + str(args.batch) + ')':<28} {'lowering':<20} {'min ms':>8}")
        for case, name, ms, note in components(batch=args.batch):
            print(f"{case:<28} {name:<20} {ms:>8.1f} {note}", flush=True)


if __name__ == "__main__":
    main()
