"""Benchmark of the pre-factorised Poisson solves, every backend and the baselines in one run.

For meshes of ~5k, ~20k and ~100k vertices (uv-spheres) and shared meshes, prints per backend:
set-up (factorisation) time, jitted forward and forward+backward of the solve ``b → φ`` and of
``vertices_from_jacobians``, the raw cholespy call (3 right-hand sides), a factorise-every-call
baseline (scipy ``spsolve``), a 3-prompt ``vmap`` against one prompt, and peak RSS. Then the ratios
the foundation issue targets.

    .venv/bin/python benchmarks/bench_poisson.py            # full run (~100k included)
    .venv/bin/python benchmarks/bench_poisson.py --quick    # 5k and 20k only
    .venv/bin/python benchmarks/bench_poisson.py --backends cholespy   # the CPU default only (the ratios)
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

from posealign_jax.geometry import load_mesh, mesh_from_arrays, poisson_system, solve_poisson, vertices_from_jacobians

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


def bench_mesh(name, mesh, backends, rows):
    V0, F = mesh.vertices, mesh.faces
    nv, nf = mesh.n_vertices, mesh.n_faces
    rng = np.random.default_rng(0)
    b = jnp.asarray(rng.normal(size=(nv, 3)), jnp.float32)
    b3 = jnp.asarray(rng.normal(size=(3, nv, 3)), jnp.float32)
    J = jnp.asarray(np.broadcast_to(np.eye(3), (nf, 3, 3)) + 0.01 * rng.normal(size=(nf, 3, 3)), jnp.float32)
    J3 = jnp.stack([J, J * 1.01, J * 0.99])
    target = jnp.asarray(V0, jnp.float32)
    repeat = 5 if nv > 50_000 else 20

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

        fwd = jax.jit(solve_poisson)
        fwdbwd = jax.jit(jax.value_and_grad(lambda s, x: jnp.sum(solve_poisson(s, x) ** 2), argnums=1))
        jac_fwdbwd = jax.jit(jax.value_and_grad(lambda s, j: jnp.sum((vertices_from_jacobians(s, j) - target) ** 2), argnums=1))
        jac_vmap = jax.jit(jax.vmap(jax.value_and_grad(lambda s, j: jnp.sum((vertices_from_jacobians(s, j) - target) ** 2), argnums=1), in_axes=(None, 0)))
        solve_vmap = jax.jit(jax.vmap(jax.value_and_grad(lambda s, x: jnp.sum(solve_poisson(s, x) ** 2), argnums=1), in_axes=(None, 0)))

        comp = compile_time(lambda: block(jac_fwdbwd(system, J)))
        phi = np.asarray(fwd(system, b), np.float64)
        if backend == "cholespy":
            reference = phi
        err = float(np.abs(phi - reference).max() / np.abs(reference).max())
        row = dict(
            mesh=name, V=nv, F=nf, backend=system.backend, setup_s=setup, compile_s=comp,
            fwd_ms=1e3 * timeit(lambda: block(fwd(system, b)), repeat=repeat),
            fwdbwd_ms=1e3 * timeit(lambda: block(fwdbwd(system, b)), repeat=repeat),
            solve_vmap3_ms=1e3 * timeit(lambda: block(solve_vmap(system, b3)), repeat=repeat),
            jac_fwdbwd_ms=1e3 * timeit(lambda: block(jac_fwdbwd(system, J)), repeat=repeat),
            jac_vmap3_ms=1e3 * timeit(lambda: block(jac_vmap(system, J3)), repeat=repeat),
            jac_seq3_ms=1e3 * timeit(lambda: [block(jac_fwdbwd(system, J3[i])) for i in range(3)], repeat=repeat),
            err_vs_cholespy=err,
            rss_mb=rss,
        )
        if backend == "cholespy":
            rhs = np.asarray(b, np.float64)
            row["raw_ms"] = 1e3 * timeit(lambda: system.host_solver.solve(rhs), repeat=repeat)
            # factorise-every-call baseline on the same pinned matrix
            L = system.L
            idx = np.asarray(L.indices)
            Lc = sp.csr_matrix((np.asarray(L.data, np.float64), (idx[:, 0], idx[:, 1])), shape=L.shape)
            pinned = np.asarray(system.pinned)
            keep = sp.diags((~pinned).astype(float))
            Lp = (keep @ Lc @ keep + sp.diags(pinned.astype(float))).tocsc()
            row["spsolve_ms"] = 1e3 * timeit(lambda: spla.spsolve(Lp, rhs), repeat=3, min_time=0.0)
        rows.append(row)
        print(
            f"{name:>12} V={nv:>6} {system.backend:>8}  setup {setup:6.2f}s  compile {comp:5.2f}s  "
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
    args = parser.parse_args()
    print(f"jax {jax.__version__} on {jax.default_backend()}, float32 inputs, solves in float64 on the host")
    meshes = [("sphere5k", sphere(5_000)), ("sphere20k", sphere(20_000))]
    if not args.quick:
        meshes.append(("sphere100k", sphere(100_000)))
    meshes += [("hand.obj", load_mesh(SHARED / "hand.obj")), ("bird.obj", load_mesh(SHARED / "bird.obj"))]
    rows: list[dict] = []
    for name, mesh in meshes:
        bench_mesh(name, mesh, args.backends.split(","), rows)

    print("\nratios (cholespy backend, same run):")
    print(
        f"{'mesh':>12} {'V':>7} {'spsolve/prefactored':>20} {'wrapped fwd+bwd / 2 raw':>24} {'vmap3 / 1 (solve)':>18} "
        f"{'vmap3 / 1 (jacobians)':>22} {'vmap3 / 3 sequential':>21}"
    )
    for r in rows:
        if r["backend"] != "cholespy":
            continue
        print(
            f"{r['mesh']:>12} {r['V']:>7} {r['spsolve_ms'] / r['raw_ms']:>20.1f} {r['fwdbwd_ms'] / (2 * r['raw_ms']):>24.2f} "
            f"{r['solve_vmap3_ms'] / r['fwdbwd_ms']:>18.2f} {r['jac_vmap3_ms'] / r['jac_fwdbwd_ms']:>22.2f} "
            f"{r['jac_vmap3_ms'] / r['jac_seq3_ms']:>21.2f}"
        )
    chol = {r["mesh"]: r for r in rows if r["backend"] == "cholespy"}
    print("\nbackend comparison (solve fwd+bwd ms):")
    for name in chol:
        others = {r["backend"]: r["fwdbwd_ms"] for r in rows if r["mesh"] == name}
        print(f"{name:>12}: " + "  ".join(f"{k} {v:.2f}" for k, v in others.items()))


if __name__ == "__main__":
    main()
