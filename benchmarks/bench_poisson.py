"""Benchmark of the pre-factorised Poisson solves, every backend and the baselines in one run.

For meshes of ~5k, ~20k and ~100k vertices (uv-spheres) and shared meshes, prints per backend:
set-up (factorisation) time, jitted forward and forward+backward of the solve ``b → φ`` and of
``vertices_from_jacobians``, the raw cholespy call (3 right-hand sides), a factorise-every-call
baseline (scipy ``spsolve``), a 3-prompt ``vmap`` against one prompt, and peak RSS. Then the ratios
the foundation issue targets. A backend's timings (and, with ``--pure-callback-too``, the pure_callback path's)
are medians of one round-robin loop over all of them, so that drifts of the machine hit every column alike.

    .venv/bin/python benchmarks/bench_poisson.py            # full run (~100k included)
    .venv/bin/python benchmarks/bench_poisson.py --quick    # 5k and 20k only
    .venv/bin/python benchmarks/bench_poisson.py --backends cholespy   # the CPU default only (the ratios)
    .venv/bin/python benchmarks/bench_poisson.py --backends cholespy --pure-callback-too
        # also the cholespy backend through jax.pure_callback (the host call's fallback), side by side
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import trimesh

from _timing import median_interleaved
from posealign_jax.geometry import load_mesh, mesh_from_arrays, poisson_system, solve_poisson, vertices_from_jacobians
from posealign_jax.geometry import FAST_HOST_CALL, host_call, host_columns_pure_callback

SHARED = Path(__file__).resolve().parents[1] / "tests" / "data" / "meshes"


def timeit(fn, *, repeat: int, min_time: float = 0.3) -> float:
    """Median seconds per call after one warm-up call (compilation excluded)."""
    fn()
    times = []
    t_start = time.perf_counter()
    while len(times) < repeat or (time.perf_counter() - t_start < min_time and len(times) < 200):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def compile_time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def sphere(n_vertices: int):
    n = int(round(np.sqrt(n_vertices / 4)))  # uv_sphere(count=[n, 2n]) has ~4n² vertices
    s = trimesh.creation.uv_sphere(count=[n, 2 * n])
    return mesh_from_arrays(s.vertices, s.faces)


def block(x):
    return jax.tree_util.tree_map(lambda a: a.block_until_ready(), x)


def solve_functions(system, b, b3, J, J3, target):
    """Fresh jitted forward, forward+backward and 3-prompt ``vmap`` of the solve and of ``vertices_from_jacobians``."""
    jac_loss = lambda s, j: jnp.sum((vertices_from_jacobians(s, j) - target) ** 2)  # noqa: E731
    solve_loss = lambda s, x: jnp.sum(solve_poisson(s, x) ** 2)  # noqa: E731
    fwd = jax.jit(lambda s, x: solve_poisson(s, x))  # fresh functions: no trace is shared across host-call paths
    fwdbwd = jax.jit(jax.value_and_grad(solve_loss, argnums=1))
    solve_vmap = jax.jit(jax.vmap(jax.value_and_grad(solve_loss, argnums=1), in_axes=(None, 0)))
    jac_fwdbwd = jax.jit(jax.value_and_grad(jac_loss, argnums=1))
    jac_vmap = jax.jit(jax.vmap(jax.value_and_grad(jac_loss, argnums=1), in_axes=(None, 0)))
    return {
        "fwd": lambda: block(fwd(system, b)),
        "fwdbwd": lambda: block(fwdbwd(system, b)),
        "solve_vmap3": lambda: block(solve_vmap(system, b3)),
        "jac_fwdbwd": lambda: block(jac_fwdbwd(system, J)),
        "jac_vmap3": lambda: block(jac_vmap(system, J3)),
        "jac_seq3": lambda: [block(jac_fwdbwd(system, J3[i])) for i in range(3)],
    }, fwd


def bench_mesh(name, mesh, backends, rows, pure_callback_too=False):
    V0, F = mesh.vertices, mesh.faces
    nv, nf = mesh.n_vertices, mesh.n_faces
    rng = np.random.default_rng(0)
    b = jnp.asarray(rng.normal(size=(nv, 3)), jnp.float32)
    b3 = jnp.asarray(rng.normal(size=(3, nv, 3)), jnp.float32)
    J = jnp.asarray(np.broadcast_to(np.eye(3), (nf, 3, 3)) + 0.01 * rng.normal(size=(nf, 3, 3)), jnp.float32)
    J3 = jnp.stack([J, J * 1.01, J * 0.99])
    target = jnp.asarray(V0, jnp.float32)
    rounds = 15 if nv > 50_000 else 100

    reference = None
    for backend in backends:
        if backend == "dense" and nv > 10_000:
            continue
        if backend == "cg" and nv > 10_000:  # float32 CG runs to its step cap (~1 s per solve at 5k)
            continue
        t0 = time.perf_counter()
        system = poisson_system(V0, F, backend=backend)
        setup = time.perf_counter() - t0
        rss = peak_rss_mb()

        fns, fwd = solve_functions(system, b, b3, J, J3, target)
        comp = compile_time(fns["jac_fwdbwd"])
        phi = np.asarray(fwd(system, b), np.float64)
        if backend == "cholespy":
            reference = phi
        err = float(np.abs(phi - reference).max() / np.abs(reference).max())
        paths = {"host_columns" if backend == "cholespy" else "-": fns}
        if backend == "cholespy":
            rhs = np.asarray(b, np.float64)
            fns["raw"] = lambda: system.host_solver.solve(rhs)
            if pure_callback_too:
                # the same backend with its host call patched to the pure_callback fallback, traced now (first calls)
                slow, _ = solve_functions(system, b, b3, J, J3, target)
                with host_call(host_columns_pure_callback):
                    for f in slow.values():
                        f()
                paths["pure_callback"] = slow
        # every path's functions timed in one interleaved loop, so the ratios compare like with like
        flat = {(path, k): f for path, fs in paths.items() for k, f in fs.items()}
        # the on-device backends take 0.2-2 s per call on CPU (RESULTS): a few rounds, not the host solver's hundred
        ms = {key: 1e3 * t for key, t in median_interleaved(flat, repeats=rounds if backend == "cholespy" else 5).items()}
        if backend == "cholespy":
            # factorise-every-call baseline on the same pinned matrix
            L = system.L
            idx = np.asarray(L.indices)
            Lc = sp.csr_matrix((np.asarray(L.data, np.float64), (idx[:, 0], idx[:, 1])), shape=L.shape)
            pinned = np.asarray(system.pinned)
            keep = sp.diags((~pinned).astype(float))
            Lp = (keep @ Lc @ keep + sp.diags(pinned.astype(float))).tocsc()
            spsolve_ms = 1e3 * timeit(lambda: spla.spsolve(Lp, rhs), repeat=3, min_time=0.0)
        for path, fs in paths.items():
            row = dict(mesh=name, V=nv, F=nf, backend=system.backend, host_call=path, setup_s=setup, compile_s=comp,
                       err_vs_cholespy=err, rss_mb=rss, **{f"{k}_ms": ms[(path, k)] for k in fs})
            if backend == "cholespy":
                row["raw_ms"], row["spsolve_ms"] = ms[("host_columns", "raw")], spsolve_ms
            rows.append(row)
            print(
                f"{name:>12} V={nv:>6} {system.backend:>8} {path:>13}  setup {setup:6.2f}s  compile {comp:5.2f}s  "
                f"solve fwd {row['fwd_ms']:8.2f}ms  fwd+bwd {row['fwdbwd_ms']:8.2f}ms  vmap3 {row['solve_vmap3_ms']:8.2f}ms  "
                f"jac fwd+bwd {row['jac_fwdbwd_ms']:8.2f}ms  jac vmap3 {row['jac_vmap3_ms']:8.2f}ms"
                + (f"  raw {row['raw_ms']:7.2f}ms  spsolve {row['spsolve_ms']:8.1f}ms" if "raw_ms" in row else "")
                + f"  err {err:.1e}  peakRSS {rss:6.0f}MB",
                flush=True,
            )


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="skip the ~100k-vertex mesh")
    parser.add_argument("--backends", default="cholespy,dense,cg", help="comma-separated backends to time")
    parser.add_argument("--pure-callback-too", action="store_true",
                        help="time the cholespy backend a second time with its host call through jax.pure_callback")
    args = parser.parse_args()
    print(f"jax {jax.__version__} on {jax.default_backend()}, float32 inputs, solves in float64 on the host; "
          f"host_columns fast path: {FAST_HOST_CALL}")
    meshes = [("sphere5k", sphere(5_000)), ("sphere20k", sphere(20_000))]
    if not args.quick:
        meshes.append(("sphere100k", sphere(100_000)))
    meshes += [("hand.obj", load_mesh(SHARED / "hand.obj")), ("bird.obj", load_mesh(SHARED / "bird.obj"))]
    rows: list[dict] = []
    for name, mesh in meshes:
        bench_mesh(name, mesh, args.backends.split(","), rows, pure_callback_too=args.pure_callback_too)

    print("\nratios (cholespy backend, same run):")
    print(
        f"{'mesh':>12} {'V':>7} {'host call':>13} {'spsolve/prefactored':>20} {'wrapped fwd+bwd / 2 raw':>24} {'vmap3 / 1 (solve)':>18} "
        f"{'vmap3 / 1 (jacobians)':>22} {'vmap3 / 3 sequential':>21}"
    )
    for r in rows:
        if r["backend"] != "cholespy":
            continue
        print(
            f"{r['mesh']:>12} {r['V']:>7} {r['host_call']:>13} {r['spsolve_ms'] / r['raw_ms']:>20.1f} {r['fwdbwd_ms'] / (2 * r['raw_ms']):>24.2f} "
            f"{r['solve_vmap3_ms'] / r['fwdbwd_ms']:>18.2f} {r['jac_vmap3_ms'] / r['jac_fwdbwd_ms']:>22.2f} "
            f"{r['jac_vmap3_ms'] / r['jac_seq3_ms']:>21.2f}"
        )
    chol = {r["mesh"]: r for r in rows if r["backend"] == "cholespy"}
    print("\nbackend comparison (solve fwd+bwd ms):")
    for name in chol:
        others = {f"{r['backend']}" + (f"/{r['host_call']}" if r["backend"] == "cholespy" else ""): r["fwdbwd_ms"]
                  for r in rows if r["mesh"] == name}
        print(f"{name:>12}: " + "  ".join(f"{k} {v:.2f}" for k, v in others.items()))


if __name__ == "__main__":
    main()
