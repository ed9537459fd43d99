"""A contact regulariser: parts of the surface that were apart in the source resist being pressed together.

A guide that makes a sitting creature tall can do it by folding a limb flat against the body and sinking it in, and
the mesh then intersects itself. The self-intersection test (``_quality.py``) is exact but discrete; this energy is
its smooth stand-in for optimisation. For vertices ``i ≠ j`` with source distance ``d⁰_ij = ‖v⁰_i − v⁰_j‖`` and
current distance ``d_ij = ‖v_i − v_j‖``, and a radius ``r``:

    E = (1 / V) Σ_i Σ_{j : d⁰_ij ≥ 2r} relu(1 − d_ij / r)²

Pairs within ``2r`` in the source (a vertex's own neighbourhood, and parts already touching) never count, so the
source costs 0 and any motion that keeps every other pair at least ``r`` apart is free. Approaching vertices pay
quadratically from ``r`` down; since an optimiser moves vertices continuously, a part must come within ``r`` of the
other's vertices before it can pass through its faces. ``r`` defaults to the source's mean edge length.

The sum is over all pairs, in row blocks of ``block`` vertices, with squared distances by the Gram identity (memory
``block × V``; time ``V²``: about 1.7 M pairs for the ~1.3 k-vertex tiny-world creatures, 10⁸ for a 10 k-vertex
mesh). In float32 the identity's rounding is about 1e-7 of the squared extent: negligible against ``r²`` for meshes
normalised to unit size with edges above 1e-3 of it. Pure JAX, differentiable, jit-able.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._types import Array, Float, Int

#: added to squared distances before their square root: finite gradients for coincident vertices.
_EPS = 1e-12


def mean_edge_length(V: Float[Array, "V 3"], F: Int[Array, "F 3"]) -> Float[Array, ""]:
    """The mean over faces of the mean of their three edge lengths (interior edges counted once per face)."""
    P = V[F]
    e = jnp.linalg.norm(P - jnp.roll(P, 1, axis=1), axis=-1)
    return jnp.mean(e)


def contact_energy(
    V0: Float[Array, "V 3"], V: Float[Array, "V 3"], F: Int[Array, "F 3"], radius: float | None = None, *, block: int = 2048
) -> Float[Array, ""]:
    """``(1/V) Σ_i Σ_{j: ‖v⁰_i − v⁰_j‖ ≥ 2r} relu(1 − ‖v_i − v_j‖ / r)²`` (module docstring); 0 at ``V = V0``.

    Args:
      V0: (V, 3) the source's vertices. V: (V, 3) the deformed ones. F: (F, 3) faces (for the default radius).
      radius: r, in the vertices' units; None = ``mean_edge_length(V0, F)``. block: rows per block (static).
    """
    n = V.shape[0]
    r = jax.lax.stop_gradient(mean_edge_length(V0, F)) if radius is None else jnp.asarray(radius, V.dtype)
    pad = (-n) % block if n > block else 0
    size = block if n > block else n
    rows0 = jnp.pad(V0, ((0, pad), (0, 0))).reshape(-1, size, 3)
    rows = jnp.pad(V, ((0, pad), (0, 0))).reshape(-1, size, 3)
    valid = jnp.pad(jnp.ones((n,), bool), (0, pad)).reshape(-1, size)
    sq0, sq = jnp.sum(V0 * V0, axis=-1), jnp.sum(V * V, axis=-1)

    def gram_distance2(p, Q, sq_q):  # ‖p_i − q_j‖² by the Gram identity: one matrix product instead of B × V × 3
        return jnp.maximum(jnp.sum(p * p, axis=-1)[:, None] + sq_q[None, :] - 2.0 * p @ Q.T, 0.0)

    def one(args):
        p0, p, ok = args
        far = (gram_distance2(p0, V0, sq0) >= (2.0 * r) ** 2) & ok[:, None]
        d = jnp.sqrt(gram_distance2(p, V, sq) + _EPS)
        c = jnp.maximum(1.0 - d / r, 0.0)
        return jnp.sum(jnp.where(far, c * c, 0.0))

    return jnp.sum(jax.lax.map(one, (rows0, rows, valid))) / n
