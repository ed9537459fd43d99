"""Row bands of the Winograd 3×3 convolution: XLA's convolution vs ``conv2d``'s plan vs one band vs bands of ≤ 64 /
128 MiB, for IF-I-XL-sized layers, same run (jitted, medians of interleaved repeats after a warm-up; ms).

The band rule (``models/_conv.py``) depends on the CPU; this prints what this machine prefers.

    taskset -c 0 .venv/bin/python benchmarks/bench_conv_bands.py
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from bench_models import median_interleaved

from posealign_jax.models import WinogradPlan, banded_plan, winograd_conv3x3, winograd_plan

# (batch, size, in channels, out channels)
SHAPES = [(1, 64, 704, 704), (4, 64, 704, 704), (4, 64, 384, 192), (2, 64, 640, 640)]


def _xla(x, k):
    return jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print("| layer | tiles + products | bands (plan / 64 MiB / 128 MiB) | XLA | plan | one band | ≤ 64 MiB | ≤ 128 MiB |")
    print("|---|---:|---|---:|---:|---:|---:|---:|")
    for b, s, c, o in SHAPES:
        rng = np.random.default_rng(0)
        x = jnp.asarray(rng.standard_normal((b, s, s, c)), jnp.float32)
        k = jnp.asarray(rng.standard_normal((3, 3, c, o)) * 0.05, jnp.float32)
        rows, row_bytes = s // 2, 16 * b * (s // 2) * (c + o) * 4
        plans = {"plan": winograd_plan(x.shape, o, (3, 3), jnp.float32) or WinogradPlan(1, rows), "one": WinogradPlan(1, rows)}
        for mb in (64, 128):
            plans[mb] = banded_plan(rows, row_bytes, mb << 20)
        fns = {"xla": jax.jit(_xla)} | {n: jax.jit(lambda x, k, p=p: winograd_conv3x3(x, k, p)) for n, p in plans.items()}
        med = median_interleaved({n: (lambda f=f: jax.block_until_ready(f(x, k))) for n, f in fns.items()}, repeats=args.repeats)
        ms = " | ".join(f"{1000 * med[n]:.0f}" for n in ("xla", "plan", "one", 64, 128))
        print(f"| {b}×{s}²×{c}→{o} | {rows * row_bytes / 2**20:.0f} MiB | {plans['plan'].bands} / {plans[64].bands} / {plans[128].bands} | {ms} |", flush=True)


if __name__ == "__main__":
    main()
