"""The U-Net's 3×3 convolution on CPU: XLA's direct convolution vs the Winograd F(2×2, 3×3) path, same run.

For each layer shape (the convolutions of the ``xl_narrow64`` benchmark U-Net, 192·(1, 2, 3, 4) channels at 64², and
a few of IF-I-XL's at 704·(1, 2, 3, 4), batch 1) it prints the plan ``conv2d`` picks (``-`` = XLA's), both times
(jitted, medians of interleaved repeats after a warm-up), their ratio and the Winograd result's error relative to
the largest output. Shapes where the plan is ``-`` are timed too, with the Winograd path forced into one band, to
show why they are left to XLA.

    .venv/bin/python benchmarks/bench_conv.py
    taskset -c 0 .venv/bin/python benchmarks/bench_conv.py --repeats 9 --only xl
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from posealign_jax.models import WinogradPlan, winograd_conv3x3, winograd_plan

# (name, batch, size, in channels, out channels)
SHAPES = [
    ("xl", 1, 64, 192, 192), ("xl", 1, 64, 384, 192), ("xl", 1, 64, 576, 192), ("xl", 1, 64, 384, 384), ("xl", 1, 32, 192, 384),
    ("xl", 1, 32, 384, 384), ("xl", 1, 32, 576, 384), ("xl", 1, 32, 768, 384), ("xl", 1, 32, 576, 576), ("xl", 1, 16, 576, 576),
    ("xl", 1, 16, 768, 768),
    ("xl", 1, 16, 1152, 576), ("xl", 1, 8, 768, 768),
    ("if", 1, 64, 704, 704), ("if", 1, 32, 1408, 1408), ("if", 1, 16, 2112, 2112),
    ("small", 4, 64, 32, 32), ("small", 4, 32, 64, 64), ("small", 4, 16, 128, 128), ("small", 4, 8, 128, 128),
    ("small", 8, 8, 128, 128), ("small", 4, 8, 256, 128), ("small", 2, 16, 128, 128), ("small", 2, 8, 256, 256),
]


def _xla(x, k):
    return jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--only", choices=["xl", "if", "small"], action="append", help="shape groups (default: all)")
    args = ap.parse_args()
    print(f"# jax {jax.__version__} ({jax.default_backend()}), {len(os.sched_getaffinity(0))} cores; "
          f"load average before: {os.getloadavg()[0]:.1f}")
    print("| layer | plan | XLA ms | Winograd ms | XLA / Winograd | error |")
    print("|---|---|---:|---:|---:|---:|")
    xla = jax.jit(_xla)
    for group, b, s, c, o in SHAPES:
        if args.only and group not in args.only:
            continue
        kx, kw = jax.random.split(jax.random.PRNGKey(0))
        x = jax.random.normal(kx, (b, s, s, c), jnp.float32)
        k = jax.random.normal(kw, (3, 3, c, o), jnp.float32) / np.sqrt(9 * c)
        plan = winograd_plan(x.shape, o, (3, 3), jnp.float32)
        run_plan = plan or WinogradPlan(bands=1, band_rows=s // 2)
        wino = jax.jit(lambda x, k, p=run_plan: winograd_conv3x3(x, k, p))
        ref = xla(x, k).block_until_ready()
        err = float(jnp.max(jnp.abs(wino(x, k) - ref)) / jnp.max(jnp.abs(ref)))
        times = {"xla": [], "wino": []}
        for _ in range(args.repeats):
            for name, f in (("xla", xla), ("wino", wino)):
                t = time.perf_counter()
                f(x, k).block_until_ready()
                times[name].append(time.perf_counter() - t)
        tx, tw = (1e3 * float(np.median(times[n])) for n in ("xla", "wino"))
        label = "-" if plan is None else f"{plan.bands}×{plan.band_rows} rows"
        print(f"| {b}×{s}²×{c}→{o} | {label} | {tx:.1f} | {tw:.1f} | {tx / tw:.2f} | {err:.1e} |", flush=True)
    print(f"# load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
