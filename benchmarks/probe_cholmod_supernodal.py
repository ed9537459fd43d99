"""Would CHOLMOD's *supernodal* factor make a 3-prompt vmap of the Poisson solve cheaper? (issue 2, evidence)

cholespy forces CHOLMOD's simplicial factor, whose triangular solves sweep the factor once per group of ≤ 4
right-hand sides, so 9 columns (3 prompts × xyz) cost ~2.5 sweeps. A supernodal factor solves every column in
one sweep with dense BLAS blocks. cholespy's wheel exports the whole CHOLMOD API (``cholmod_super_*`` included),
so this probe calls it through ctypes on the same pinned Laplacian and times 1/3/4/9/12 columns, simplicial and
supernodal, beside cholespy's own solve, in one run:

    .venv/bin/python benchmarks/probe_cholmod_supernodal.py

It relies on CHOLMOD's struct layouts (checked against the defaults ``cholmod_start`` writes) and is a
measurement only: nothing in the package calls CHOLMOD this way.
"""

from __future__ import annotations

import ctypes
import glob
import os
import time

import cholespy
import igl
import numpy as np
import scipy.sparse as sp
import trimesh

from posealign_jax.geometry import HostCholesky

SIMPLICIAL, SUPERNODAL = 0, 2  # CHOLMOD_SIMPLICIAL, CHOLMOD_SUPERNODAL


class _Sparse(ctypes.Structure):
    _fields_ = [("nrow", ctypes.c_size_t), ("ncol", ctypes.c_size_t), ("nzmax", ctypes.c_size_t),
                ("p", ctypes.c_void_p), ("i", ctypes.c_void_p), ("nz", ctypes.c_void_p), ("x", ctypes.c_void_p),
                ("z", ctypes.c_void_p), ("stype", ctypes.c_int), ("itype", ctypes.c_int), ("xtype", ctypes.c_int),
                ("dtype", ctypes.c_int), ("sorted", ctypes.c_int), ("packed", ctypes.c_int)]


class _Dense(ctypes.Structure):
    _fields_ = [("nrow", ctypes.c_size_t), ("ncol", ctypes.c_size_t), ("nzmax", ctypes.c_size_t), ("d", ctypes.c_size_t),
                ("x", ctypes.c_void_p), ("z", ctypes.c_void_p), ("xtype", ctypes.c_int), ("dtype", ctypes.c_int)]


def _library():
    lib = ctypes.CDLL(glob.glob(os.path.join(os.path.dirname(cholespy.__file__), "_cholespy_core*"))[0])
    lib.cholmod_start.argtypes = [ctypes.c_void_p]
    lib.cholmod_analyze.restype = ctypes.c_void_p
    lib.cholmod_analyze.argtypes = [ctypes.POINTER(_Sparse), ctypes.c_void_p]
    lib.cholmod_factorize.argtypes = [ctypes.POINTER(_Sparse), ctypes.c_void_p, ctypes.c_void_p]
    lib.cholmod_solve.restype = ctypes.POINTER(_Dense)
    lib.cholmod_solve.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.POINTER(_Dense), ctypes.c_void_p]
    lib.cholmod_free_dense.argtypes = [ctypes.POINTER(ctypes.POINTER(_Dense)), ctypes.c_void_p]
    return lib


class _Cholmod:
    def __init__(self, lib, A: sp.csc_matrix, mode: int):
        self.lib, self.n = lib, A.shape[0]
        self.common = ctypes.create_string_buffer(1 << 16)
        lib.cholmod_start(self.common)
        head = (np.frombuffer(self.common, np.float64, 3), np.frombuffer(self.common, np.uint64, 2, offset=24),
                np.frombuffer(self.common, np.float64, 1, offset=40), np.frombuffer(self.common, np.int32, 1, offset=48))
        expect = ([0.0, 1.2, 1.2], [5, 8], [40.0], [1])  # dbound, grow0, grow1, grow2, maxrank, switch, supernodal
        if not all(np.allclose(h, e) for h, e in zip(head, expect)):
            raise RuntimeError("cholmod_common layout is not the one this probe knows")
        ctypes.c_int.from_buffer(self.common, 48).value = mode
        U = sp.triu(A).tocsc()
        U.sort_indices()
        self._keep = (U.indptr.astype(np.int32), U.indices.astype(np.int32), U.data.astype(np.float64))
        p, i, x = self._keep
        self._A = _Sparse(self.n, self.n, U.nnz, p.ctypes.data, i.ctypes.data, None, x.ctypes.data, None, 1, 0, 1, 0, 1, 1)
        self.factor = lib.cholmod_analyze(ctypes.byref(self._A), self.common)
        lib.cholmod_factorize(ctypes.byref(self._A), self.factor, self.common)
        self.nsuper = ctypes.c_size_t.from_address(self.factor + 104).value

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.asfortranarray(b)
        B = _Dense(self.n, b.shape[1], b.size, self.n, b.ctypes.data, None, 1, 0)
        X = self.lib.cholmod_solve(0, self.factor, ctypes.byref(B), self.common)
        out = np.ctypeslib.as_array(ctypes.cast(X.contents.x, ctypes.POINTER(ctypes.c_double)), shape=(b.shape[1], self.n))
        out = out.T.copy()
        self.lib.cholmod_free_dense(ctypes.byref(X), self.common)
        return out


def _median_ms(f, reps=30):
    f()
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(t))


def main():
    lib = _library()
    print("| vertices | columns | cholespy ms | CHOLMOD simplicial ms | CHOLMOD supernodal ms | supernodal / cholespy |")
    print("|---:|---:|---:|---:|---:|---:|")
    for sub in (5, 6):
        m = trimesh.creation.icosphere(subdivisions=sub)
        L = -igl.cotmatrix(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)).tocsr()
        n = L.shape[0]
        pin = np.zeros(n, bool)
        pin[0] = True
        keep = sp.diags((~pin).astype(float))
        Lp = (keep @ L @ keep + sp.diags(pin.astype(float))).tocsc()
        ref, simp, sup = HostCholesky(Lp.tocsr()), _Cholmod(lib, Lp, SIMPLICIAL), _Cholmod(lib, Lp, SUPERNODAL)
        assert simp.nsuper == 0 and sup.nsuper > 0, (simp.nsuper, sup.nsuper)
        rng = np.random.default_rng(0)
        for k in (1, 3, 4, 9, 12):
            b = rng.standard_normal((n, k))
            for s in (simp, sup):
                x = s.solve(b)
                assert np.abs(Lp @ x - b).max() < 1e-8 * np.abs(b).max()
            t = [_median_ms(lambda s=s: s.solve(b)) for s in (ref, simp, sup)]
            print(f"| {n} | {k} | {t[0]:.3f} | {t[1]:.3f} | {t[2]:.3f} | {t[2] / t[0]:.2f} |", flush=True)
    print(f"supernodal factor: {sup.nsuper} supernodes at {n} vertices")


if __name__ == "__main__":
    main()
