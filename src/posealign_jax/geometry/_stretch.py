"""Per-face principal stretches of a deformation, and a regulariser that resists thinning.

A deformation maps each source triangle (``V0[F]``) to a deformed one (``V[F]``). Its tangent map is the linear map
from the source triangle's plane to the deformed one's that takes edges to edges; its two singular values
``σ₁ ≥ σ₂`` are the face's principal stretches (1, 1 for a rigid motion). With edge matrices ``E = [v1 − v0,
v2 − v0]`` (3 × 2) and metric tensors ``G = EᵀE`` (2 × 2), ``σ²`` are the eigenvalues of ``G₀⁻¹ G₁``:
``σ₁² σ₂² = det G₁ / det G₀`` and ``σ₁² + σ₂² = tr(G₀⁻¹ G₁)``.

``shrink_energy`` is ``mean_f Σ_k relu(1 − σ_k)²``: zero for any deformation that only stretches (a neck growing
longer keeps it at zero), positive where a face's tangent plane is compressed in some direction. A shape guide that
reaches a long thin target by thinning the whole body into a stick compresses every face across it, and pays for
it here; lengthening the parts that should be longer costs nothing.

``anisotropy_energy`` is ``mean_f relu(σ₁/σ₂ − κ)²``: zero while every face is stretched at most κ times more in one
direction than across it. A triangle's aspect ratio grows with that ratio, so a guide that pulls a limb or a neck
into a needle pays for it, while uniform growth and moderate lengthening are free. Pure JAX, differentiable,
jit-able.
"""

from __future__ import annotations

import jax.numpy as jnp

from .._types import Array, Float, Int

#: floor of ``σ²`` and of the discriminant before their square roots (finite gradients for collapsed faces).
_EPS = 1e-12


def _metric(V: Float[Array, "V 3"], F: Int[Array, "F 3"]) -> Float[Array, "F 2 2"]:
    P = V[F]
    E = jnp.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]], axis=-1)  # (F, 3, 2)
    return jnp.einsum("fki,fkj->fij", E, E)


def face_stretches(V0: Float[Array, "V 3"], V: Float[Array, "V 3"], F: Int[Array, "F 3"]) -> Float[Array, "F 2"]:
    """(F, 2) principal stretches ``(σ₁, σ₂)``, ``σ₁ ≥ σ₂ ≥ 0``, of each face from ``V0`` to ``V`` (module docstring).

    Faces degenerate in ``V0`` (zero area) give non-finite values; sources are cleaned meshes without them."""
    G0, G1 = _metric(V0, F), _metric(V, F)
    det0 = G0[:, 0, 0] * G0[:, 1, 1] - G0[:, 0, 1] * G0[:, 1, 0]
    # tr(G0⁻¹ G1) with G0⁻¹ = adj(G0) / det0
    tr = (G0[:, 1, 1] * G1[:, 0, 0] - G0[:, 0, 1] * G1[:, 1, 0] - G0[:, 1, 0] * G1[:, 0, 1] + G0[:, 0, 0] * G1[:, 1, 1]) / det0
    det = (G1[:, 0, 0] * G1[:, 1, 1] - G1[:, 0, 1] * G1[:, 1, 0]) / det0
    disc = jnp.sqrt(jnp.maximum(tr * tr - 4.0 * det, 0.0) + _EPS)
    lam1 = 0.5 * (tr + disc)
    lam2 = jnp.maximum(det, 0.0) / jnp.maximum(lam1, _EPS)  # = (tr − disc) / 2 without the cancellation
    return jnp.sqrt(jnp.maximum(jnp.stack([lam1, lam2], axis=-1), _EPS))


def shrink_energy(V0: Float[Array, "V 3"], V: Float[Array, "V 3"], F: Int[Array, "F 3"]) -> Float[Array, ""]:
    """``mean_f Σ_k relu(1 − σ_k)²`` over the faces' principal stretches from ``V0`` to ``V``: 0 when no face is
    compressed in any tangent direction (rigid motions and pure stretches included)."""
    s = face_stretches(V0, V, F)
    c = jnp.maximum(1.0 - s, 0.0)
    return jnp.mean(jnp.sum(c * c, axis=-1))


def anisotropy_energy(V0: Float[Array, "V 3"], V: Float[Array, "V 3"], F: Int[Array, "F 3"], limit: float = 2.0) -> Float[Array, ""]:
    """``mean_f relu(σ₁/σ₂ − limit)²`` over the faces' principal stretches from ``V0`` to ``V``: 0 while no face is
    stretched more than ``limit`` times as much along one tangent direction as across it (``limit`` ≥ 1)."""
    s = face_stretches(V0, V, F)
    e = jnp.maximum(s[:, 0] / jnp.maximum(s[:, 1], 1e-6) - limit, 0.0)
    return jnp.mean(e * e)
