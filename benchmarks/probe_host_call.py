"""What a host call costs inside jit, and whether CHOLMOD's solve (cholespy) runs in parallel threads.

Prints, in one run, medians of interleaved calls:
1. a jitted no-op, the package's ``host_columns`` (an identity host function) and ``jax.pure_callback`` (the same
   identity), on a tiny array and on a (4762, 3) one — the fixed cost each adds to a Poisson solve;
2. cholespy's raw 3- and 9-column solves against the same columns split over two Python threads (two solver
   objects, so no shared workspace) — whether a 3-prompt ``vmap`` could use a second core.

    taskset -c 0 .venv/bin/python benchmarks/probe_host_call.py
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import igl
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import trimesh

from _timing import median_interleaved
from posealign_jax.geometry import FAST_HOST_CALL, HostCholesky, host_columns, host_columns_pure_callback


def identity(x: np.ndarray) -> np.ndarray:
    return x


def host_call_costs():
    print(f"# jax {jax.__version__}; host_columns fast path: {FAST_HOST_CALL}")
    for shape in ((4, 1), (4762, 3)):
        b = jnp.ones(shape, jnp.float32)
        fns = {
            "jit no-op": jax.jit(lambda x: x * 2.0),
            "host_columns": jax.jit(lambda x: host_columns(identity, x)),
            "pure_callback": jax.jit(lambda x: host_columns_pure_callback(identity, x)),
        }
        calls = {k: (lambda f=f: f(b).block_until_ready()) for k, f in fns.items()}
        ms = {k: 1e3 * v for k, v in median_interleaved(calls, repeats=1000, warmup=20).items()}
        print(f"{str(shape):>10}: " + "  ".join(f"{k} {v:.3f} ms" for k, v in ms.items())
              + f"  | over the no-op: host_columns {ms['host_columns'] - ms['jit no-op']:.3f} ms,"
              f" pure_callback {ms['pure_callback'] - ms['jit no-op']:.3f} ms")


def pinned_laplacian(subdivisions: int) -> sp.csr_matrix:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    L = (-igl.cotmatrix(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64))).tolil()
    L[0, :] = 0
    L[:, 0] = 0
    L[0, 0] = 1.0
    return L.tocsr()


def threaded_solves():
    pool = ThreadPoolExecutor(2)
    for sub in (5, 6):
        L = pinned_laplacian(sub)
        s1, s2 = HostCholesky(L), HostCholesky(L)
        rng = np.random.default_rng(0)
        for k, split in ((3, 2), (9, 4)):
            b = rng.standard_normal((L.shape[0], k))

            def two_threads(b=b, split=split):
                f1, f2 = pool.submit(s1.solve, b[:, :split]), pool.submit(s2.solve, b[:, split:])
                return np.concatenate([f1.result(), f2.result()], axis=1)

            calls = {"one call": lambda b=b: s1.solve(b), "two threads": two_threads}
            ms = {k: 1e3 * v for k, v in median_interleaved(calls, repeats=40, warmup=20).items()}
            print(f"{L.shape[0]:>6} vertices, {k} columns: one call {ms['one call']:.2f} ms, split {split}+{k - split}"
                  f" over two threads {ms['two threads']:.2f} ms ({ms['two threads'] / ms['one call']:.2f}×)")


if __name__ == "__main__":
    host_call_costs()
    threaded_solves()
