"""Renderer speed and memory: tile-binned soft rasteriser vs the naive all-faces one, same run.

For 8 views at each resolution and mesh size it prints compile time, forward and forward+backward
times (median of repeats after a warm-up, ``block_until_ready``), face-pixel pairs per second
(``F · N · H · W / time``, the naive renderer's work, so that the numbers compare), XLA's temporary
memory for the fwd+bwd program, and the naive/binned ratios. The naive renderer runs only where its
``F · N · H · W`` is at most ``--naive-max-pairs``.

    .venv/bin/python benchmarks/bench_render.py                 # 64² and 224², ~5k / ~20k / ~100k faces
    .venv/bin/python benchmarks/bench_render.py --res 64 --meshes 20k --repeats 3
    .venv/bin/python benchmarks/bench_render.py --res 64 --meshes 20k --naive-limit 240   # one naive call, capped
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from posealign_jax import render as R
from posealign_jax.geometry import load_mesh

MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


def mesh(name: str):
    """~5k: spot (5,856 faces); ~20k: bird (18,026); ~100k: spot subdivided twice (93,696)."""
    if name == "5k":
        m = load_mesh(MESHES / "spot.obj")
        return m.vertices, m.faces
    if name == "20k":
        m = load_mesh(MESHES / "bird.obj")
        return m.vertices, m.faces
    if name == "100k":
        m = load_mesh(MESHES / "spot.obj")
        V, F = trimesh.remesh.subdivide(m.vertices, m.faces)
        V, F = trimesh.remesh.subdivide(V, F)
        return V, F
    raise ValueError(f"unknown mesh size {name!r}; use 5k, 20k or 100k")


def timed(fn, *args, repeats: int):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return first, statistics.median(ts)


def temp_bytes(fn, *args) -> float:
    try:
        ma = jax.jit(fn).lower(*args).compile().memory_analysis()
        return float(ma.temp_size_in_bytes + ma.output_size_in_bytes + ma.argument_size_in_bytes)
    except Exception:  # memory analysis is optional on some backends
        return float("nan")


def bench(V, F, cams, lights, res, renderer, settings, repeats):
    wr = jax.random.normal(jax.random.PRNGKey(1), (cams.eye.shape[0], res, res, 3))

    def loss(V):
        return jnp.sum(renderer(V, F, cams, resolution=res, lights=lights, settings=settings).rgb * wr)

    fwd = jax.jit(lambda V: renderer(V, F, cams, resolution=res, lights=lights, settings=settings).rgb)
    bwd = jax.jit(jax.value_and_grad(loss))
    t_c0 = time.perf_counter()
    bwd.lower(V).compile()
    compile_s = time.perf_counter() - t_c0
    _, t_fwd = timed(fwd, V, repeats=repeats)
    _, t_bwd = timed(bwd, V, repeats=repeats)
    return compile_s, t_fwd, t_bwd, temp_bytes(jax.value_and_grad(loss), V)


def naive_once(V, F, cams, lights, res, settings, *, limit: float) -> tuple[float, float, bool]:
    """(compile s, seconds of one naive fwd+bwd call or the limit, finished?) — the call runs in a thread."""
    import threading

    wr = jax.random.normal(jax.random.PRNGKey(1), (cams.eye.shape[0], res, res, 3))

    def loss(V):
        return jnp.sum(R.render_all_faces(V, F, cams, resolution=res, lights=lights, settings=settings).rgb * wr)

    t0 = time.perf_counter()
    compiled = jax.jit(jax.value_and_grad(loss)).lower(V).compile()
    compile_s = time.perf_counter() - t0
    done = threading.Event()
    threading.Thread(target=lambda: (jax.block_until_ready(compiled(V)), done.set()), daemon=True).start()
    t0 = time.perf_counter()
    finished = done.wait(limit)
    return compile_s, (time.perf_counter() - t0) if finished else limit, finished


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", type=int, nargs="+", default=[64, 224])
    ap.add_argument("--meshes", nargs="+", default=["5k", "20k", "100k"])
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--naive-max-pairs", type=float, default=1.5e9)
    ap.add_argument("--naive-limit", type=float, default=None,
                    help="time ONE naive fwd+bwd call (after compiling it) and give up after this many seconds, "
                         "printing the lower bound (> limit) and the ratio's lower bound; skips the naive forward")
    ap.add_argument("--no-naive", action="store_true", help="time the binned renderer only")
    ap.add_argument("--json", type=Path, default=None, help="also write the binned rows to this JSON file (benchmarks/ab.py)")
    args = ap.parse_args(argv)
    rows = []
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; {args.views} views; median of {args.repeats} after warm-up")
    cams, lights = R.sample_cameras(jax.random.PRNGKey(0), args.views)
    header = f"{'mesh':>6} {'faces':>7} {'res':>4} | {'renderer':>8} {'compile s':>9} {'fwd s':>8} {'fwd+bwd s':>9} {'Mpairs/s':>9} {'temp MB':>8} | {'fwd x':>6} {'bwd x':>6}"
    print(header)
    print("-" * len(header))
    for name in args.meshes:
        Vn, Fn = mesh(name)
        V, F = jnp.asarray(Vn, jnp.float32), jnp.asarray(Fn, jnp.int32)
        for res in args.res:
            settings = R.plan_capacity(V, F, cams, resolution=res, headroom=1.25)
            pairs = F.shape[0] * args.views * res * res
            with warnings.catch_warnings():
                warnings.simplefilter("error", R.RenderCapacityWarning)
                c, f, b, mem = bench(V, F, cams, lights, res, R.render, settings, args.repeats)
            row = f"{name:>6} {F.shape[0]:>7} {res:>4} | {'binned':>8} {c:>9.1f} {f:>8.3f} {b:>9.3f} {pairs / b / 1e6:>9.0f} {mem / 2**20:>8.0f} |"
            print(row + f"   (pair_capacity={settings.pair_capacity})", flush=True)
            rows.append({"mesh": name, "faces": int(F.shape[0]), "res": res, "compile_s": c, "fwd_s": f, "fwd_bwd_s": b})
            if args.no_naive:
                continue
            if pairs <= args.naive_max_pairs and args.naive_limit is not None:
                cn, bn, done = naive_once(V, F, cams, lights, res, settings, limit=args.naive_limit)
                shown = f"{bn:.1f}" if done else f">{bn:.0f}"
                print(f"{name:>6} {F.shape[0]:>7} {res:>4} | {'naive':>8} {cn:>9.1f} {'–':>8} {shown:>9} "
                      f"{'':>9} {'':>8} | {'':>6} {('' if done else '>') + f'{bn / b:.0f}':>6}", flush=True)
            elif pairs <= args.naive_max_pairs:
                cn, fn_, bn, memn = bench(V, F, cams, lights, res, R.render_all_faces, settings, max(1, args.repeats // 3))
                print(
                    f"{name:>6} {F.shape[0]:>7} {res:>4} | {'naive':>8} {cn:>9.1f} {fn_:>8.3f} {bn:>9.3f} {pairs / bn / 1e6:>9.0f} "
                    f"{memn / 2**20:>8.0f} | {fn_ / f:>6.1f} {bn / b:>6.1f}",
                    flush=True,
                )
            else:
                print(f"{name:>6} {F.shape[0]:>7} {res:>4} | {'naive':>8} skipped: {pairs:.2g} face-pixel pairs > --naive-max-pairs")
    if args.json is not None:
        args.json.write_text(json.dumps({"bench": "render", "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)  # a naive call given up on (--naive-limit) may still be running in its thread
