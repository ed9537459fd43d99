"""Localized deformation: the region of a mesh that may move, its blended masks, and reading it from a file.

A region is a per-vertex weight ``w`` in [0, 1]. Vertices with ``w = 0`` are **fixed**: the Poisson system is
built with them as Dirichlet vertices (``poisson_system(V0, F, fixed=region.fixed)``), so they stay exactly where
they start whatever the representation does; the others are **free**. The representation's change is masked so
that it fades out towards the fixed vertices over ``rings`` rings:

- ``d_v``: the vertex's graph distance (edges) to the nearest fixed vertex (0 for fixed vertices; ∞ in a component
  without one, treated as far away); ``ramp(d) = min(1, d / (rings + 1))``.
- ``vertex_mask = w ⊙ ramp(d_v)`` scales Stage I's Laplacian-coordinate changes δ − δ0 (a vertex next to a fixed
  one gets 1/(rings + 1), ``rings`` vertices in it reaches 1).
- ``face_mask_f = min_corners(w) · ramp(min_corners(d))`` scales Stage II's Jacobian changes J − J0: a face touching
  a fixed vertex keeps its starting Jacobian, one ring further in gets 1/(rings + 1), and so on.

So the blend lies *inside* the region: vertices outside it (``w = 0``) never move (bit for bit in the stages, which
solve for the change), and the region's border moves less than its interior. ``rings = 0`` is a hard cut.
Soft weights in between scale the masks further. A region covering the whole mesh fixes nothing: the solve is the
unconstrained one (pinned and re-centred) and every mask is 1.

``load_region(path, mesh)`` reads the weights from a file in the mesh file's own vertex order (the convention of
``python -m posealign_jax.drag``'s ``--handle``/``--anchor``: an OBJ's ``v`` lines, whatever UV seams did to
them): an ``.npy`` of one float in [0, 1] per file vertex, or a text file of 0-based vertex indices (whitespace
or comma separated; ``#`` starts a comment) that get weight 1. Vertices that share a position (UV seams) are one
mesh vertex, which takes the largest of their weights.
"""

from __future__ import annotations

import dataclasses
import os
import re
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from .._types import Array, Float, Int

#: Default number of vertex rings over which a region's masks ramp from 0 (at its fixed border) to 1.
REGION_RINGS = 2


class RegionError(ValueError):
    """A region that cannot be used (file, length, values, indices, empty), as one line naming it."""


@partial(
    jax.tree_util.register_dataclass, data_fields=["weights", "free", "vertex_mask", "face_mask"], meta_fields=["rings"]
)
@dataclasses.dataclass(frozen=True)
class Region:
    """Where a mesh may deform (a pytree; build with :func:`region_mask` or :func:`load_region`).

    Attributes:
      weights: (V,) float64 the region's weight of each vertex, in [0, 1].
      free: (V,) bool ``weights > 0``: the vertices that may move (the rest are fixed, ``fixed``).
      vertex_mask: (V,) float64 scale of Laplacian-coordinate changes (module docstring).
      face_mask: (F,) float64 scale of Jacobian changes.
      rings: the vertex rings of the ramp.
    """

    weights: Float[Array, "V"]
    free: Array
    vertex_mask: Float[Array, "V"]
    face_mask: Float[Array, "F"]
    rings: int

    @property
    def fixed(self) -> np.ndarray:
        """(V,) bool the vertices held at their starting positions (host side): ``poisson_system(..., fixed=)``."""
        return ~np.asarray(self.free)

    @property
    def n_free(self) -> int:
        return int(np.count_nonzero(np.asarray(self.free)))


def _vertex_adjacency(F: np.ndarray, n: int) -> sp.csr_matrix:
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(edges), np.int8), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    return ((A + A.T) > 0).astype(np.int8).tocsr()



def _check_weights(w: np.ndarray, prefix: str, sep: str = ":") -> None:
    """RegionError (its message starting with ``prefix``) unless every weight is finite and in [0, 1]."""
    bad = ~np.isfinite(w)
    if bad.any():
        i = int(np.argmax(bad))
        raise RegionError(f"{prefix}weight of vertex {i} is not finite ({w[i]})")
    bad = (w < 0) | (w > 1)
    if bad.any():
        i = int(np.argmax(bad))
        raise RegionError(f"{prefix}weights must lie in [0, 1]{sep} vertex {i} has {w[i]:g} ({int(bad.sum())} outside)")

def region_mask(F: Int[np.ndarray, "F 3"], weights: Float[np.ndarray, "V"], *, rings: int = REGION_RINGS) -> Region:
    """The :class:`Region` of per-vertex ``weights`` on the mesh with faces ``F`` (host side, once).

    Args:
      F: (F, 3) faces. weights: (V,) region weights in [0, 1] (0: fixed, > 0: free; V the vertex count).
      rings: vertex rings over which the masks ramp from 0 at the fixed vertices to 1 (0: a hard border).

    Returns:
      A :class:`Region` (its masks are described in the module docstring).

    Raises:
      RegionError: weights of another shape, non-finite or outside [0, 1]; no positive weight; negative rings.
    """
    F = np.asarray(F)
    w = np.asarray(weights)
    if w.ndim != 1 or not (np.issubdtype(w.dtype, np.number) or w.dtype == np.bool_):
        raise RegionError(f"region weights must be a 1-D array of numbers, got {w.dtype} {w.shape}")
    w = w.astype(np.float64)
    n = w.shape[0]
    if F.ndim != 2 or F.shape[1] != 3 or F.size == 0 or F.min() < 0 or F.max() >= n:
        raise RegionError(f"faces {F.shape} do not fit {n} region weights (one per mesh vertex)")
    if not (isinstance(rings, (int, np.integer)) and not isinstance(rings, bool) and rings >= 0):
        raise RegionError(f"rings must be a non-negative integer, got {rings!r}")
    _check_weights(w, "region ")
    free = w > 0
    if not free.any():
        raise RegionError("the region is empty: no vertex has a positive weight")
    # d_v = hops to the nearest fixed vertex, capped at rings + 1 (where the ramp reaches 1); ∞ → the cap
    A = _vertex_adjacency(F, n)
    cap = int(rings) + 1
    dist = np.full(n, cap, np.int64)
    reached = ~free
    dist[reached] = 0
    for k in range(1, cap):
        grown = reached | (A @ reached.astype(np.int8) > 0)
        dist[grown & ~reached] = k
        reached = grown
    ramp = np.minimum(1.0, dist / cap)
    vertex_mask = w * ramp
    face_mask = w[F].min(axis=1) * ramp[F].min(axis=1)
    return Region(weights=w, free=free, vertex_mask=vertex_mask, face_mask=face_mask, rings=int(rings))


def region_change(region: Region, d: Array) -> Array:
    """The change ``d`` as the region lets it act: ``vertex_mask ⊙ d`` for Laplacian coordinates (V, 3),
    ``face_mask ⊙ d`` for Jacobians (F, 3, 3) (works under ``jit``/``vmap``/``grad``)."""
    if d.ndim == 2:
        return jnp.asarray(region.vertex_mask, d.dtype)[:, None] * d
    if d.ndim == 3:
        return jnp.asarray(region.face_mask, d.dtype)[:, None, None] * d
    raise ValueError(f"a change of Laplacian coordinates (V, 3) or of Jacobians (F, 3, 3), got shape {d.shape}")


_INDEX_SPLIT = re.compile(r"[\s,]+")


def _file_table(mesh) -> tuple[np.ndarray, str]:
    """(the merged vertex of each vertex in the mesh file's own order, -1 where unused; the mesh's name)."""
    src = mesh.source
    if src is None:
        return np.arange(mesh.n_vertices, dtype=np.int64), "the mesh"
    return np.asarray(src.file_to_merged, np.int64), (src.path or "the mesh")


def _read_npy(path: Path, table: np.ndarray, where: str) -> np.ndarray:
    try:
        values = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        raise RegionError(f"{path}: not a readable .npy file ({err or type(err).__name__})") from None
    if not isinstance(values, np.ndarray) or not (np.issubdtype(values.dtype, np.number) or values.dtype == np.bool_):
        raise RegionError(f"{path}: expected an array of numbers, got {getattr(values, 'dtype', type(values).__name__)}")
    if values.ndim != 1 or values.shape[0] != table.shape[0]:
        raise RegionError(f"{path}: has shape {values.shape}; {where} has {table.shape[0]} vertices: give one weight "
                          "per vertex, in the file's vertex order")
    values = values.astype(np.float64)
    _check_weights(values, f"{path}: ", sep=";")
    return values


def _read_indices(path: Path, table: np.ndarray, where: str) -> np.ndarray:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise RegionError(f"{path}: not a readable text file of vertex indices ({type(err).__name__}: {err})") from None
    text = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    tokens = [t for t in _INDEX_SPLIT.split(text) if t]
    if not tokens:
        raise RegionError(f"{path}: no vertex index: the region is empty")
    values = np.zeros(table.shape[0])
    for t in tokens:
        if not t.isdigit():
            raise RegionError(f"{path}: {t!r} is not a non-negative integer vertex index (0-based, whitespace or comma "
                              "separated; a .npy file gives weights)")
        i = int(t)
        if i >= table.shape[0]:
            raise RegionError(f"{path}: vertex {i} is out of range: {where} has {table.shape[0]} vertices (0-based indices)")
        if table[i] < 0:
            raise RegionError(f"{path}: vertex {i} is not used by any (non-degenerate) face of {where}")
        values[i] = 1.0
    return values


def load_region(path: str | os.PathLike, mesh, *, rings: int = REGION_RINGS) -> Region:
    """The :class:`Region` a file gives on a loaded mesh (``load_mesh``): an ``.npy`` of one weight in [0, 1] per
    vertex of the mesh file, or a text file of 0-based vertex indices, both in the file's own vertex order (module
    docstring).

    Raises:
      RegionError: one line naming the file: missing or unreadable, another length, weights non-finite or outside
        [0, 1], an index that is not a non-negative integer, out of range or used by no face, an empty region.
    """
    path = Path(path)
    table, where = _file_table(mesh)
    if not path.is_file():
        raise RegionError(f"{path}: no such file")
    reader = _read_npy if path.suffix.lower() == ".npy" else _read_indices
    values = reader(path, table, where)
    used = table >= 0
    weights = np.zeros(mesh.n_vertices)
    np.maximum.at(weights, table[used], values[used])  # seam copies of one vertex: the largest weight
    if not (weights > 0).any():
        raise RegionError(f"{path}: the region is empty: no vertex of {where} has a positive weight")
    try:
        return region_mask(mesh.faces, weights, rings=rings)
    except RegionError as err:
        raise RegionError(f"{path}: {err}") from None
