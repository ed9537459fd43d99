"""Timing of the Table 3 quality metrics, and of the self-intersection test against brute force.

Run:  .venv/bin/python benchmarks/bench_quality.py

For each mesh: faces, candidate pairs after the grid broad phase, the time of the broad phase alone,
of ``self_intersection_ratio`` (broad + exact narrow phase), of ``mean_aspect_ratio`` and of
``gaussian_curvature_similarity``; then, on small meshes, the same ratio from the exact pair test on
all non-adjacent pairs (no broad phase), checked equal, with the speed-up. Best of ``REPEATS`` runs.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import trimesh

from posealign_jax.geometry import (
    gaussian_curvature_similarity,
    load_mesh,
    mean_aspect_ratio,
    self_intersecting_faces,
    self_intersection_ratio,
)
from posealign_jax.geometry import candidate_pairs, integer_shift, triangles_meet

REPEATS = 3
SHARED_MESHES = Path(__file__).resolve().parents[1] / "tests" / "data" / "meshes"


def best_time(fn, repeats: int = REPEATS) -> tuple[float, object]:
    """Best wall time of ``fn()`` over ``repeats`` runs, and its last result."""
    best, out = np.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    s = trimesh.creation.icosphere(subdivisions)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def two_spheres(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Two interpenetrating icospheres, offset by (0.8, 0.1, 0.05)."""
    V, F = icosphere(subdivisions)
    return np.r_[V, V + [0.8, 0.1, 0.05]], np.r_[F, F + len(V)]


def flat_grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """An n×n-vertex planar grid in z = 0 (every candidate pair coplanar: the exact predicates' worst case)."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    k = np.arange(n * n).reshape(n, n)
    a, b, c, d = k[:-1, :-1].ravel(), k[:-1, 1:].ravel(), k[1:, :-1].ravel(), k[1:, 1:].ravel()
    return V, np.r_[np.c_[a, b, d], np.c_[a, d, c]]


def brute_force_ratio(V, F) -> float:
    """Self-intersection ratio from the exact pair test over all non-adjacent pairs."""
    i, j = np.triu_indices(len(F), 1)
    keep = ~(F[i][:, :, None] == F[j][:, None, :]).any(axis=(1, 2))
    i, j = i[keep], j[keep]
    mask = np.zeros(len(F), dtype=bool)
    shift = integer_shift(V)
    for s in range(0, len(i), 1 << 18):
        ci, cj = i[s : s + (1 << 18)], j[s : s + (1 << 18)]
        hit = triangles_meet(V[F[ci]], V[F[cj]], shift)
        mask[ci[hit]] = mask[cj[hit]] = True
    return float(mask.mean())


def main() -> None:
    meshes = {
        "icosphere(4)": icosphere(4),
        "bird.obj": None,
        "icosphere(5)": icosphere(5),
        "2 spheres (4)": two_spheres(4),
        "icosphere(6)": icosphere(6),
        "2 spheres (5)": two_spheres(5),
        "2 spheres (6)": two_spheres(6),
        "flat grid z=0": flat_grid(101),
    }
    bird = load_mesh(SHARED_MESHES / "bird.obj")
    meshes["bird.obj"] = (bird.vertices, bird.faces.astype(np.int64))
    rng = np.random.default_rng(0)

    print("| mesh | faces | candidate pairs | broad phase s | self-intersection s | ratio | aspect s | curvature sim. s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, (V, F) in meshes.items():
        t_broad, (i, _) = best_time(lambda: candidate_pairs(V, F))
        t_self, ratio = best_time(lambda: self_intersection_ratio(V, F))
        t_aspect, _ = best_time(lambda: mean_aspect_ratio(V, F))
        V1 = V + 1e-3 * rng.normal(size=V.shape)  # a non-developable perturbation (the flat grid needs it)
        t_curv, _ = best_time(lambda: gaussian_curvature_similarity(V, V1, F))
        print(f"| {name} | {len(F)} | {len(i)} | {t_broad:.3f} | {t_self:.3f} | {ratio:.5f} | {t_aspect:.4f} | {t_curv:.4f} |")

    print()
    print("| mesh | faces | grid + exact s | brute force s | speed-up | same mask |")
    print("|---|---:|---:|---:|---:|---|")
    for name, (V, F) in {"2 spheres (2)": two_spheres(2), "2 spheres (3)": two_spheres(3)}.items():
        t_fast, mask = best_time(lambda: self_intersecting_faces(V, F))
        t_brute, ratio = best_time(lambda: brute_force_ratio(V, F), repeats=1)
        same = ratio == float(mask.mean())
        print(f"| {name} | {len(F)} | {t_fast:.3f} | {t_brute:.2f} | {t_brute / t_fast:.0f}× | {same} |")


if __name__ == "__main__":
    main()
