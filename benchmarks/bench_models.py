"""Benchmark of the Flax IF U-Net against diffusers' ``UNet2DConditionModel`` on this CPU, in one run.

For each config (IF-I-XL's topology — 4 levels, 3 layers per block, scale-shift resnets, text projection, text
pooling, added-KV attention — at small widths), builds a random diffusers model, loads the same weights into our
U-Net and times, on the same inputs:

- diffusers' forward (torch CPU, ``inference_mode``, its default ``AttnAddedKVProcessor2_0``),
- our jitted forward (compile reported separately),
- our two-branch forward (target + reference with shared attention in every attention layer) vs our single one:
  the call Stage II makes, returning the target's output only (the reference half stops after the last attention
  layer that shares), and beside it the same call with ``return_reference=True`` (both halves to the end).

Correctness first: the parity of our output with diffusers' is printed with the times. Medians of interleaved
runs after a warm-up; torch uses ``torch.set_num_threads(<cores this process may use>)``, XLA:CPU its default one-thread-per-core
pool. Prints a markdown table and the two target ratios (ours/diffusers ≤ 1.0, shared/single ≤ 2.2).

    .venv/bin/python benchmarks/bench_models.py                    # configs "prior32" and "prior64"
    .venv/bin/python benchmarks/bench_models.py --config prior32 --repeats 5
    .venv/bin/python benchmarks/bench_models.py --config xl_narrow64 --repeats 3 --winograd-weights
        # also our forwards with the Winograd weights transformed once (``UNet.with_winograd_weights``), same loop
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import torch
from diffusers import UNet2DConditionModel

from _timing import median_interleaved
from posealign_jax.models import Reference, Sharing, unet_from_state_dict


def if_topology(width: int, *, text_dim: int = 64, head_dim: int = 32, groups: int = 16) -> dict:
    """IF-I-XL's U-Net config with block widths ``width × (1, 2, 3, 4)`` and a ``text_dim``-wide text encoder."""
    return {
        "in_channels": 3,
        "out_channels": 6,
        "block_out_channels": [width, 2 * width, 3 * width, 4 * width],
        "layers_per_block": 3,
        "down_block_types": ["ResnetDownsampleBlock2D"] + ["SimpleCrossAttnDownBlock2D"] * 3,
        "mid_block_type": "UNetMidBlock2DSimpleCrossAttn",
        "up_block_types": ["SimpleCrossAttnUpBlock2D"] * 3 + ["ResnetUpsampleBlock2D"],
        "norm_num_groups": groups,
        "attention_head_dim": head_dim,
        "cross_attention_dim": 4 * width,
        "encoder_hid_dim": text_dim,
        "encoder_hid_dim_type": "text_proj",
        "addition_embed_type": "text",
        "addition_embed_type_num_heads": 4,
        "cross_attention_norm": "group_norm",
        "resnet_time_scale_shift": "scale_shift",
        "act_fn": "gelu",
    }


# name: (config, image size, batch, text length)
CONFIGS = {
    "prior32": (if_topology(32), 32, 8, 16),
    "prior64": (if_topology(32), 64, 4, 16),
    "wide64": (if_topology(64), 64, 2, 16),
    # IF-I-XL's head size 64, 32 groups and 77 text tokens at 192·(1,2,3,4) and 320·(1,2,3,4) channels (multiples of the head size) (IF-I-XL:
    # 704·(1,2,3,4)), one image at 64²: how the ratios behave as the widths approach the real model's, where
    # convolutions dominate.
    "xl_narrow64": (if_topology(192, head_dim=64, groups=32), 64, 1, 77),
    "xl_320_64": (if_topology(320, head_dim=64, groups=32), 64, 1, 77),
}


def _shipped_config() -> dict:
    """The shipped tiny IF's U-Net config (``priors/weights/tiny/unet``) as diffusers' constructor takes it."""
    import json
    from importlib.resources import files

    raw = json.loads((files("posealign_jax.priors") / "weights" / "tiny" / "unet" / "config.json").read_text())
    return {k: v for k, v in raw.items() if not k.startswith("_")}


# the embedded default's own U-Net as Stage II calls it: 8 views × (conditional, unconditional), 32 text tokens
CONFIGS["shipped32"] = (_shipped_config(), 32, 16, 32)


def bench_unet(name: str, *, repeats: int, winograd_weights: bool = False) -> dict:
    """Time diffusers vs ours, and shared vs single, for config ``name``."""
    config, size, batch, text_len = CONFIGS[name]
    torch.manual_seed(0)
    model = UNet2DConditionModel(**config).eval()
    n_params = sum(p.numel() for p in model.parameters())
    unet = unet_from_state_dict(dict(model.config), model.state_dict())

    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (batch, size, size, 3)).astype(np.float32)
    t = rng.integers(20, 980, batch).astype(np.float32)
    text = rng.standard_normal((batch, text_len, config["encoder_hid_dim"])).astype(np.float32)
    ref = Reference(rng.uniform(-1, 1, x.shape).astype(np.float32), (t / 2).astype(np.float32), text)
    x_t = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))
    t_t, text_t = torch.from_numpy(t), torch.from_numpy(text)
    args = tuple(jnp.asarray(a) for a in (x, t, text))
    ref = jax.tree.map(jnp.asarray, ref)

    single = jax.jit(lambda u, x, t, s: u(x, t, s))
    shared = jax.jit(lambda u, x, t, s, r: u(x, t, s, reference=r, sharing=Sharing()))
    # the same two-branch call returning the reference's output too (the reference then runs to the end)
    shared_both = jax.jit(lambda u, x, t, s, r: u(x, t, s, reference=r, sharing=Sharing(), return_reference=True))

    t0 = time.perf_counter()
    ours = np.asarray(single(unet, *args))
    compile_single = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(shared(unet, *args, ref))
    compile_shared = time.perf_counter() - t0
    jax.block_until_ready(shared_both(unet, *args, ref))

    def torch_forward():
        with torch.inference_mode():
            return model(x_t, t_t, text_t).sample

    theirs = torch_forward().numpy().transpose(0, 2, 3, 1)
    parity = float(np.abs(ours - theirs).max() / np.abs(theirs).max())

    fns = {
        "diffusers": torch_forward,
        "ours": lambda: jax.block_until_ready(single(unet, *args)),
        "ours_shared": lambda: jax.block_until_ready(shared(unet, *args, ref)),
        "ours_shared_both": lambda: jax.block_until_ready(shared_both(unet, *args, ref)),
    }
    extra = {}
    if winograd_weights:
        cached = unet.with_winograd_weights()
        extra["n_cached"] = len(jax.tree.leaves(cached.winograd))
        extra["parity_cached"] = float(np.abs(np.asarray(single(cached, *args)) - theirs).max() / np.abs(theirs).max())
        fns["ours_cached"] = lambda: jax.block_until_ready(single(cached, *args))
        fns["ours_shared_cached"] = lambda: jax.block_until_ready(shared(cached, *args, ref))
    times = median_interleaved(fns, repeats=repeats)
    return {
        "name": name,
        "params_m": n_params / 1e6,
        "size": size,
        "batch": batch,
        "parity": parity,
        "compile_single": compile_single,
        "compile_shared": compile_shared,
        **extra,
        **times,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", choices=sorted(CONFIGS), action="append", help="repeatable; default prior32, prior64")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--winograd-weights", action="store_true",
                        help="also time our forwards with the Winograd weights transformed once (with_winograd_weights)")
    args = parser.parse_args()
    threads = len(os.sched_getaffinity(0))  # the cores this process may use (taskset), not the machine's
    torch.set_num_threads(threads)
    print(f"# jax {jax.__version__} ({jax.devices()[0].platform}), torch {torch.__version__} ({threads} threads)")
    try:
        print(f"# load average before: {os.getloadavg()[0]:.1f}")
    except OSError:
        pass
    print("| config | params | input | diffusers | ours (jit) | ours/diffusers | shared 2-branch | shared/single "
          "| with reference output / single | parity | compile single / shared |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|", flush=True)
    rows = []
    for name in args.config or ["prior32", "prior64"]:  # each row as soon as it is measured
        r = bench_unet(name, repeats=args.repeats, winograd_weights=args.winograd_weights)
        rows.append(r)
        print(
            f"| {r['name']} | {r['params_m']:.1f} M | {r['batch']}×{r['size']}² | {1e3 * r['diffusers']:.0f} ms "
            f"| {1e3 * r['ours']:.0f} ms | {r['ours'] / r['diffusers']:.2f} | {1e3 * r['ours_shared']:.0f} ms "
            f"| {r['ours_shared'] / r['ours']:.2f} | {r['ours_shared_both'] / r['ours']:.2f} | {r['parity']:.1e} | {r['compile_single']:.1f} s / "
            f"{r['compile_shared']:.1f} s |", flush=True
        )
    if args.winograd_weights:
        print("\n| config | cached layers | ours (jit) | ours, weights transformed once | ratio | ours/diffusers → "
              "| shared/single → | parity (cached) |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['name']} | {r['n_cached']} | {1e3 * r['ours']:.0f} ms | {1e3 * r['ours_cached']:.0f} ms "
                  f"| {r['ours_cached'] / r['ours']:.3f} | {r['ours'] / r['diffusers']:.2f} → "
                  f"{r['ours_cached'] / r['diffusers']:.2f} | {r['ours_shared'] / r['ours']:.2f} → "
                  f"{r['ours_shared_cached'] / r['ours_cached']:.2f} | {r['parity_cached']:.1e} |")
    try:
        print(f"\n# load average after: {os.getloadavg()[0]:.1f}")
    except OSError:
        pass
    ok_speed = all(r["ours"] <= r["diffusers"] for r in rows)
    ok_shared = all(r["ours_shared"] <= 2.2 * r["ours"] for r in rows)
    print(f"# target ours/diffusers <= 1.0: {'met' if ok_speed else 'NOT met'}; "
          f"shared/single <= 2.2: {'met' if ok_shared else 'NOT met'}")


if __name__ == "__main__":
    main()
