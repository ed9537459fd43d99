"""Drag-based deformation: pull handle vertices, keep anchors, let a representation decide the rest.

The unknowns are a representation ``r`` of the mesh — Laplacian coordinates ``δ`` (V, 3) or
per-face Jacobians ``J`` (F, 3, 3) — plus one translation ``t_c`` per connected component. Vertices
are ``φ(r, t) = S(r) + t[component]`` where ``S`` is the pre-factorised Poisson solve of the source
(:func:`~posealign_jax.geometry.vertices_from_laplacian` / ``vertices_from_jacobians``). The energy
is the weighted least-squares sum

    E(r, t) = Σ_h w_h² ‖φ_h − c_h‖² + Σ_a w_a² ‖φ_a − x_a‖² + λ ‖r − r0‖²_W

with handle targets ``c_h``, anchors kept at their source positions ``x_a``, and a regulariser toward
the source representation ``r0`` in the mesh's own L² norm: ``‖Δδ‖²_W = Σ_i |Δδ_i|² / m_i``
(``m_i`` barycentric vertex areas) for Laplacians, ``‖ΔJ‖²_W = Σ_f a_f ‖ΔJ_f‖²_F`` for Jacobians,
so that λ does not depend on the resolution.

**Why a translation per component.** ``S`` re-centres every component on its *source* vertex mean,
so no representation can move a component's mean. Pulling a handle while anchoring the base needs
the mean to move; we therefore add ``t_c`` as explicit, unregularised unknowns (only for components
that carry a constraint: an unconstrained component has no residual and keeps ``t_c = 0``). A
component with handles but no anchors is free to translate rigidly, which is the minimum-energy
answer there.

**What the two representations mean.** With the regulariser above, the optimal ``Δr`` satisfies
``λ W Δr = −Bᵀ w² ρ`` (``B`` the map from ``r`` to the constrained vertices, ``ρ`` their residuals),
so ``Δr = W⁻¹ Bᵀ y`` for some ``y`` (k, 3) — one coefficient per constrained vertex and coordinate.
For Jacobians ``W⁻¹Bᵀ y = ∇(L⁺ Eᵀ y)`` and the vertex change is ``L⁺ Eᵀ y``: a *harmonic*
(membrane) deformation, spiky at point handles. For Laplacians the vertex change is
``L⁺ M L⁺ Eᵀ y``: a *biharmonic* (thin-plate) deformation, smooth at the handles. Here ``L⁺`` is the
system's component-wise pseudo-inverse and ``E`` selects the k constrained vertices.

**Solver** (``solver="gauss_newton"``). We solve the exact problem in that span. With
``X = L⁺ Eᵀ`` (V, k) (one multi-right-hand-side Poisson solve) and the k×k Gram matrix
``Q = E S D W⁻¹ Dᵀ X`` (a second solve; ``D`` maps r to the Poisson right-hand side, ``S`` solves),
the energy becomes ``Σ_c ‖w ⊙ (Q y_c + T t_c − d_c)‖² + λ ‖Q^{1/2} y_c‖²`` per coordinate c, with
``d`` the constrained vertices' required displacements and ``T`` (k, C') assigning each constrained
vertex its component's translation — a dense least-squares problem with 2k residuals and k + C'
unknowns, independent of the mesh size (``‖Q^{1/2} y‖² = ‖Δr‖²_W`` exactly). Q becomes nearly
singular when constrained vertices come close (anchors 2e-4 apart can make cond(Q) ~1e9), so the
problem is posed in Q's eigenbasis, ``u = Σ^{1/2} Uᵀ y``, where it is a ridge regression whose
conditioning λ bounds. It is linear, so Gauss–Newton's first step (a Householder QR solve of the
materialised Jacobian, not the normal equations: cond(Jacobian), not its square) is the minimiser;
further steps refine it with the same factorisation while they still lower the objective
(relative decrease above ``GN_TOLERANCE``, at most ``GN_MAX_STEPS``). The stopping rule is on the
objective, not on the change of the unknowns, which for an ill-conditioned problem stays at
cond·eps however long one iterates. The representation and vertices are then rebuilt with the library solves,
and every residual reported is measured on those final vertices.

**Baseline** (``solver="adam"``): optax Adam on the full ``(r, t)`` for ``adam_steps`` steps (the
paper's 300), the same energy, gradients through the Poisson solve's custom VJP.
"""

from __future__ import annotations

import dataclasses
import time
from functools import partial
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._types import Array, Float, Int
from ..geometry import (
    Mesh,
    PoissonSystem,
    face_jacobians,
    laplacian_coordinates,
    poisson_system,
    vertices_from_jacobians,
    vertices_from_laplacian,
)

REPRESENTATIONS = ("laplacian", "jacobian")
SOLVERS = ("gauss_newton", "adam")

# Gauss–Newton termination, by precision: stop once a step lowers no coordinate's objective by
# more than this fraction.
GN_TOLERANCE = {jnp.dtype("float64"): 1e-10, jnp.dtype("float32"): 1e-5}
GN_MAX_STEPS = 16
# Accuracy targets of the drag acceptance test (normalised units: the mesh fits in [-1, 1]³).
HANDLE_TOLERANCE = 1e-3
ANCHOR_TOLERANCE = 1e-4


class DragError(RuntimeError):
    """A drag whose solve failed: non-finite values (e.g. targets so far away that the float type
    overflows) or a reduced solve that did not settle in ``GN_MAX_STEPS`` steps."""


@dataclasses.dataclass(frozen=True)
class DragConfig:
    """Options of :func:`drag` (host side: the weights reach the jitted solves as arrays).

    Attributes:
      representation: ``"laplacian"`` (δ, V×3) or ``"jacobian"`` (J, F×3×3).
      solver: ``"gauss_newton"`` (Gauss–Newton, i.e. a QR least-squares solve with refinement, on the
        exact reduced problem) or ``"adam"`` (baseline).
      handle_weight: w_h, weight of the handle residuals (normalised units).
      anchor_weight: w_a, weight of the anchor residuals.
      regularization: λ, weight of ``‖r − r0‖²_W``; small values approach hard constraints.
      adam_steps: Adam iterations (the paper's 300). adam_lr: Adam learning rate per representation
        (``None``: ``ADAM_LR[representation]``).
      backend: Poisson backend when :func:`drag` builds the system itself.
    """

    representation: Literal["laplacian", "jacobian"] = "laplacian"
    solver: Literal["gauss_newton", "adam"] = "gauss_newton"
    handle_weight: float = 1.0
    anchor_weight: float = 10.0
    regularization: float = 1e-6
    adam_steps: int = 300
    adam_lr: float | None = None
    backend: str = "auto"

    def __post_init__(self):
        if self.representation not in REPRESENTATIONS:
            raise ValueError(f"representation={self.representation!r} is not one of {REPRESENTATIONS}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver={self.solver!r} is not one of {SOLVERS}")
        for name in ("handle_weight", "anchor_weight", "regularization"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if not (isinstance(self.adam_steps, int) and self.adam_steps > 0):
            raise ValueError(f"adam_steps must be a positive integer, got {self.adam_steps!r}")
        if self.adam_lr is not None and not (np.isfinite(self.adam_lr) and self.adam_lr > 0):
            raise ValueError(f"adam_lr must be a positive finite number or None, got {self.adam_lr!r}")

    @property
    def learning_rate(self) -> float:
        return ADAM_LR[self.representation] if self.adam_lr is None else float(self.adam_lr)


# Adam learning rates: the best of a 3× grid on vase1/guitar drags (benchmarks/bench_drag.py sweeps them).
ADAM_LR = {"laplacian": 1e-2, "jacobian": 3e-2}


@partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "vertices",
        "representation",
        "translation",
        "handle_residuals",
        "anchor_residuals",
        "energy",
        "history",
    ],
    meta_fields=["kind", "solver", "iterations", "wall_time"],
)
@dataclasses.dataclass(frozen=True)
class DragResult:
    """The outcome of :func:`drag` (a pytree).

    Attributes:
      vertices: (V, 3) deformed vertices in the normalised frame.
      representation: the optimised δ (V, 3) or J (F, 3, 3).
      translation: (C, 3) translation of each connected component.
      handle_residuals: (H, 3) ``φ_h − c_h``; anchor_residuals: (A, 3) ``φ_a − x_a``.
      energy: () the energy E at the result.
      history: (steps, 2) max handle / anchor error after each Adam step; (0, 2) for gauss_newton.
      kind: ``"laplacian"`` or ``"jacobian"``; solver: ``"gauss_newton"`` or ``"adam"``.
      iterations: solver steps taken. wall_time: seconds of the numerical work (compilation included
        on the first call with a given system and shapes).
    """

    vertices: Float[Array, "V 3"]
    representation: Float[Array, "..."]
    translation: Float[Array, "C 3"]
    handle_residuals: Float[Array, "H 3"]
    anchor_residuals: Float[Array, "A 3"]
    energy: Float[Array, ""]
    history: Float[Array, "S 2"]
    kind: str
    solver: str
    iterations: int
    wall_time: float

    @property
    def handle_error(self) -> float:
        """Largest handle distance ``max_h ‖φ_h − c_h‖``."""
        return float(np.max(np.linalg.norm(np.asarray(self.handle_residuals), axis=-1), initial=0.0))

    @property
    def anchor_error(self) -> float:
        """Largest anchor distance ``max_a ‖φ_a − x_a‖`` (0 without anchors)."""
        return float(np.max(np.linalg.norm(np.asarray(self.anchor_residuals), axis=-1), initial=0.0))


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["index", "target", "weight", "slot", "slot_component", "vertex_area", "regularization"],
    meta_fields=["n_handles"],
)
@dataclasses.dataclass(frozen=True)
class _Constraints:
    """Handles then anchors as one constrained set of k vertices, and the energy's weights (internal).

    ``slot`` (k,) numbers the translation of each constrained vertex's component among the C'
    constrained components; ``slot_component`` (C',) is the component of each slot.
    """

    index: Int[Array, "k"]
    target: Float[Array, "k 3"]
    weight: Float[Array, "k"]
    slot: Int[Array, "k"]
    slot_component: Int[Array, "Cp"]
    vertex_area: Float[Array, "V"]
    regularization: Float[Array, ""]
    n_handles: int


# --- the representation and its energy -----------------------------------------------------------


def _source_representation(system: PoissonSystem, V0: Float[Array, "V 3"], kind: str) -> Float[Array, "..."]:
    return laplacian_coordinates(system, V0) if kind == "laplacian" else face_jacobians(system, V0)


def _vertices(system: PoissonSystem, r: Float[Array, "..."], kind: str) -> Float[Array, "V 3"]:
    return vertices_from_laplacian(system, r) if kind == "laplacian" else vertices_from_jacobians(system, r)


def _regulariser(system: PoissonSystem, con: _Constraints, dr: Float[Array, "..."], kind: str) -> Float[Array, ""]:
    """``‖Δr‖²_W``: Σ |Δδ_i|²/m_i (Laplacian) or Σ a_f ‖ΔJ_f‖² (Jacobian)."""
    if kind == "laplacian":
        return jnp.sum(dr**2 / con.vertex_area[:, None])
    return jnp.sum(system.areas.astype(dr.dtype)[:, None, None] * dr**2)


def _energy(system, con, r0, r, t_full, kind) -> Float[Array, ""]:
    """The drag energy E(r, t) with per-component translations ``t_full`` (C, 3)."""
    phi = _vertices(system, r, kind) + t_full[system.components]
    res = con.weight[:, None] * (phi[con.index] - con.target)
    return jnp.sum(res**2) + con.regularization * _regulariser(system, con, r - r0, kind)


# --- Gauss–Newton: the exact reduced problem --------------------------------------------------------


def _apply_columns(fn, X: Float[Array, "V k"]) -> Float[Array, "..."]:
    """Apply a per-coordinate linear map ``fn`` ((V, 3) → (N, 3) or (F, 3, 3)) to the k columns of X.

    The columns are packed three at a time into (V, 3) blocks, so a vmap over the blocks is one
    multi-right-hand-side Poisson solve with ⌈k/3⌉·3 columns. Output: (N, k) or (F, k, 3).
    """
    n, k = X.shape
    pad = (-k) % 3
    blocks = jnp.pad(X, ((0, 0), (0, pad))).reshape(n, -1, 3).transpose(1, 0, 2)  # (k/3, V, 3)
    out = jax.vmap(fn)(blocks)  # (k/3, N, 3) or (k/3, F, 3, 3)
    if out.ndim == 3:
        return jnp.moveaxis(out, 0, 1).reshape(out.shape[1], -1)[:, :k]
    return jnp.moveaxis(out, 0, 1).reshape(out.shape[1], -1, 3)[:, :k]


def _direction(system: PoissonSystem, con: _Constraints, kind: str):
    """The map u ↦ W⁻¹ Dᵀ u from vertex fields (V, 3) to representation changes."""
    if kind == "laplacian":
        return lambda u: con.vertex_area[:, None] * u  # D = I, W = M⁻¹
    return lambda u: face_jacobians(system, u)  # D = Gᵀ M, W = M: the per-face gradient of u


def _linear_vertices(system: PoissonSystem, kind: str, dr):
    """The linear part of r ↦ φ (the solve without the source means it adds back)."""
    return _vertices(system, dr, kind) - system.component_means.astype(dr.dtype)[system.components]


@partial(jax.jit, static_argnames=("kind",))
def _reduced_problem(system: PoissonSystem, con: _Constraints, V0: Float[Array, "V 3"], kind: str):
    """X = L⁺ Eᵀ (V, k), the Gram matrix Q = E S D W⁻¹ Dᵀ X (k, k) and the displacements d (k, 3)."""
    n, k = system.n_vertices, con.index.shape[0]
    dtype = V0.dtype
    Et = jnp.zeros((n, k), dtype).at[con.index, jnp.arange(k)].set(1.0)
    X = _apply_columns(partial(_linear_vertices, system, "laplacian"), Et)  # D = I: plain L⁺
    direction = _direction(system, con, kind)
    U = _apply_columns(lambda u: _linear_vertices(system, kind, direction(u)), X)
    Q = U[con.index]
    r0 = _source_representation(system, V0, kind)
    d = con.target - _vertices(system, r0, kind)[con.index]
    return X, 0.5 * (Q + Q.T), d, r0


@partial(jax.jit, static_argnames=("n_slots",))
def _gauss_newton(
    Q: Float[Array, "k k"], d: Float[Array, "k 3"], w: Float[Array, "k"], slot: Int[Array, "k"], lam: Float[Array, ""], n_slots: int
):
    """min over y (k, 3), t (C', 3) of ‖w ⊙ (Q y + T t − d)‖² + λ ‖Q^{1/2} y‖², per coordinate.

    Solved in the eigenbasis of Q = U Σ Uᵀ: with u = Σ^{1/2} Uᵀ y the problem is the ridge regression
    ``‖w ⊙ (U Σ^{1/2} u + T t − d)‖² + λ ‖u‖²``, whose Jacobian ``[[w ⊙ U Σ^{1/2}, w ⊙ T], [√λ I, 0]]``
    has its condition number bounded through λ, where the one in y grows like cond(Q) as
    constrained vertices come close (Q nearly singular). Eigen-directions with σ below
    ``k · eps · σ_max`` are Q's numerical null space: they move no vertex and keep u = 0.

    The residual is affine, so the first Gauss–Newton step from 0 (a QR least-squares solve) is the
    minimiser up to rounding; further steps, with the same factorisation, refine it while they
    lower the objective of some coordinate by more than ``GN_TOLERANCE`` relative (and more than
    eps times its value at 0), at most ``GN_MAX_STEPS`` steps in all.

    Returns:
      y (k, 3), t (C', 3), the steps taken, and whether the objective settled with every value finite.

    Shapes depend on k and C' only, so one compilation serves every mesh with as many constraints.
    """
    dtype = Q.dtype
    k = Q.shape[0]
    sigma, U = jnp.linalg.eigh(Q)
    kept = sigma > k * jnp.finfo(dtype).eps * jnp.max(sigma)
    root = jnp.sqrt(jnp.where(kept, sigma, 1.0))
    T = jax.nn.one_hot(slot, n_slots, dtype=dtype)  # (k, C')
    A = jnp.block(
        [
            [w[:, None] * U * jnp.where(kept, root, 0.0), w[:, None] * T],
            [jnp.sqrt(lam) * jnp.eye(k, dtype=dtype), jnp.zeros((k, n_slots), dtype)],
        ]
    )  # (2k, k + C'): full column rank (the √λ block, and T's one-hot columns)
    B = jnp.concatenate([w[:, None] * d, jnp.zeros((k, 3), dtype)])  # (2k, 3), one column per coordinate
    q, r = jnp.linalg.qr(A)
    solve = lambda rhs: jax.scipy.linalg.solve_triangular(r, q.T @ rhs)
    objective = lambda z: jnp.sum((A @ z - B) ** 2, axis=0)  # (3,)
    tol = GN_TOLERANCE[jnp.dtype(dtype)]
    # Below eps times the objective at z = 0 a decrease is rounding (an exactly solvable drag, e.g.
    # a pure translation, ends there).
    floor = jnp.finfo(dtype).eps * jnp.sum(B**2, axis=0)

    def refine(state):
        z, f, steps, _ = state
        z_new = z + solve(B - A @ z)
        f_new = objective(z_new)
        settled = jnp.all(f - f_new <= tol * f + floor)  # no coordinate still improves noticeably
        better = f_new < f
        return jnp.where(better, z_new, z), jnp.where(better, f_new, f), steps + 1, settled

    def going(state):
        z, f, steps, settled = state
        return ~settled & (steps < GN_MAX_STEPS) & jnp.all(jnp.isfinite(f))

    z0 = solve(B)
    z, f, steps, settled = jax.lax.while_loop(going, refine, (z0, objective(z0), jnp.int32(1), jnp.bool_(False)))
    ok = settled & jnp.all(jnp.isfinite(f)) & jnp.all(jnp.isfinite(z))
    y = (U * jnp.where(kept, 1.0 / root, 0.0)) @ z[:k]  # y = U Σ^{-1/2} u
    return y, z[k:], steps, ok


@partial(jax.jit, static_argnames=("kind",))
def _assemble(system: PoissonSystem, con: _Constraints, X, r0, y, t, kind: str):
    """The representation r = r0 + W⁻¹ Dᵀ X y and the (C, 3) translations."""
    r = r0 + _direction(system, con, kind)(X @ y)
    t_full = jnp.zeros((system.n_components, 3), r.dtype).at[con.slot_component].set(t)
    return r, t_full


def _solve_gauss_newton(system: PoissonSystem, con: _Constraints, V0: Float[Array, "V 3"], kind: str):
    """Gauss–Newton on the reduced problem; returns r, translations, steps and success."""
    X, Q, d, r0 = _reduced_problem(system, con, V0, kind)
    n_slots = con.slot_component.shape[0]
    y, t, steps, ok = _gauss_newton(Q, d, con.weight, con.slot, con.regularization, n_slots)
    r, t_full = _assemble(system, con, X, r0, y, t, kind)
    return r, t_full, steps, ok


# --- Adam baseline --------------------------------------------------------------------------------


@partial(jax.jit, static_argnames=("kind", "steps"))
def _solve_adam(system: PoissonSystem, con: _Constraints, V0: Float[Array, "V 3"], lr: Float[Array, ""], kind: str, steps: int):
    """``steps`` Adam steps on the full (r, t) energy; returns r, translations, (steps, 2) errors."""
    r0 = _source_representation(system, V0, kind)
    params0 = (r0, jnp.zeros((system.n_components, 3), V0.dtype))
    opt = optax.adam(lr)
    loss = lambda p: _energy(system, con, r0, p[0], p[1], kind)

    def step(carry, _):
        params, state = carry
        grad = jax.grad(loss)(params)
        updates, state = opt.update(grad, state, params)
        params = optax.apply_updates(params, updates)
        phi = _vertices(system, params[0], kind) + params[1][system.components]
        dist = jnp.linalg.norm(phi[con.index] - con.target, axis=-1)
        h = con.n_handles
        errors = jnp.stack([jnp.max(dist[:h]), jnp.max(dist[h:], initial=0.0)])
        return (params, state), errors

    (params, _), history = jax.lax.scan(step, (params0, opt.init(params0)), None, length=steps)
    return params[0], params[1], history


@partial(jax.jit, static_argnames=("kind",))
def _finish(system: PoissonSystem, con: _Constraints, V0, r, t_full, kind: str):
    """Vertices, residuals and energy measured on the final representation."""
    phi = _vertices(system, r, kind) + t_full[system.components]
    res = phi[con.index] - con.target
    r0 = _source_representation(system, V0, kind)
    return phi, res, _energy(system, con, r0, r, t_full, kind)


# --- validation and the public function -----------------------------------------------------------


def _as_indices(name: str, idx, n: int) -> np.ndarray:
    arr = np.asarray(idx)
    if arr.size == 0:
        return np.zeros((0,), np.int64)
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must be a 1-D array of integer vertex indices, got shape {arr.shape} dtype {arr.dtype}")
    bad = np.flatnonzero((arr < 0) | (arr >= n))
    if bad.size:
        raise ValueError(f"{name}[{int(bad[0])}] = {int(arr[bad[0]])} is outside the mesh's {n} vertices")
    uniq, counts = np.unique(arr, return_counts=True)
    if (counts > 1).any():
        raise ValueError(f"{name} lists vertex {int(uniq[np.argmax(counts > 1)])} more than once")
    return arr.astype(np.int64)


def _constraints(mesh: Mesh, system: PoissonSystem, handles, targets, anchors, cfg: DragConfig, dtype) -> _Constraints:
    n = mesh.n_vertices
    h = _as_indices("handles", handles, n)
    if h.size == 0:
        raise ValueError("handles is empty: give at least one handle vertex to drag")
    a = _as_indices("anchors", [] if anchors is None else anchors, n)
    both = np.intersect1d(h, a)
    if both.size:
        raise ValueError(f"vertex {int(both[0])} is both a handle and an anchor (contradictory constraints)")
    c = np.asarray(targets, np.float64)
    if c.shape != (h.size, 3):
        raise ValueError(f"targets must have shape {(h.size, 3)} (one 3-D target per handle), got {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("targets has non-finite entries")
    V0 = np.asarray(mesh.vertices, np.float64)
    index = np.concatenate([h, a])
    target = np.concatenate([c, V0[a]])
    weight = np.concatenate([np.full(h.size, cfg.handle_weight), np.full(a.size, cfg.anchor_weight)])
    comp = np.asarray(system.components)[index]
    active, slot = np.unique(comp, return_inverse=True)
    F = np.asarray(mesh.faces, np.int64)
    areas = np.asarray(system.areas, np.float64)
    vertex_area = np.bincount(F.ravel(), weights=np.repeat(areas / 3.0, 3), minlength=n)
    return _Constraints(
        index=jnp.asarray(index.astype(np.int32)),
        target=jnp.asarray(target, dtype),
        weight=jnp.asarray(weight, dtype),
        slot=jnp.asarray(slot.reshape(-1).astype(np.int32)),
        slot_component=jnp.asarray(active.astype(np.int32)),
        vertex_area=jnp.asarray(vertex_area, dtype),
        regularization=jnp.asarray(cfg.regularization, dtype),
        n_handles=int(h.size),
    )


def _check_result(cfg: DragConfig, con: _Constraints, V0, values, settled: bool) -> None:
    """Raise a :class:`DragError` if any of ``values`` is non-finite or the reduced solve did not settle."""
    what = f"{cfg.representation} drag ({cfg.solver})"
    if not all(bool(jnp.all(jnp.isfinite(v))) for v in values):
        h = con.n_handles
        reach = float(np.max(np.abs(np.asarray(con.target[:h]) - np.asarray(V0)[np.asarray(con.index[:h])])))
        raise DragError(
            f"{what} produced non-finite values: handle displacements up to {reach:.3g} normalised units "
            f"(the mesh spans [-1, 1]) overflow {jnp.dtype(V0.dtype).name}"
        )
    if not settled:
        raise DragError(
            f"{what}: the reduced least-squares solve did not settle in {GN_MAX_STEPS} Gauss–Newton steps "
            f"(its objective still fell by more than {GN_TOLERANCE[jnp.dtype(V0.dtype)]:g} relative per step)"
        )


def drag(
    mesh: Mesh,
    handles: Int[np.ndarray, "H"],
    targets: Float[np.ndarray, "H 3"],
    anchors: Int[np.ndarray, "A"] | None = None,
    *,
    config: DragConfig | None = None,
    system: PoissonSystem | None = None,
    **options,
) -> DragResult:
    """Deform ``mesh`` so that ``handles`` reach ``targets`` and ``anchors`` stay put.

    Minimises ``Σ w_h²‖φ_h − c_h‖² + Σ w_a²‖φ_a − x_a‖² + λ‖r − r0‖²_W`` over the representation
    ``r`` (Laplacian coordinates or face Jacobians) and one translation per component; see the
    module docstring for the maths, the solver and why translations are separate unknowns.

    Args:
      mesh: the source (``mesh.vertices`` (V, 3) normalised frame, ``mesh.faces`` (F, 3)).
      handles: (H,) merged vertex indices to drag (H ≥ 1, no repeats).
      targets: (H, 3) target positions of the handles, normalised frame.
      anchors: (A,) merged vertex indices kept at their source positions (may be empty or None).
      config: a :class:`DragConfig`; keyword ``options`` (its field names, e.g.
        ``representation="jacobian"``, ``solver="adam"``) override its fields.
      system: a prebuilt :func:`~posealign_jax.geometry.poisson_system` of ``mesh`` (reused across
        calls, it also reuses the compiled solver); built here when None.

    Returns:
      A :class:`DragResult` (vertices, representation, translations, residuals, energy, iterations,
      wall time). Computations use JAX's default float type: enable x64 for 1e-4 accuracy, globally
      (``jax.config.update("jax_enable_x64", True)``): the host Poisson solve's callback runs on an
      XLA thread that does not see the thread-local ``jax.enable_x64`` context manager.

    Raises:
      ValueError: empty handles; an index outside the mesh or repeated; a vertex both handle and
        anchor; targets of the wrong shape or non-finite; a system built for another mesh; bad options.
      TypeError: an unknown option.
      DragError: the solve produced non-finite values (targets too far for the float type) or the
        reduced solve did not settle.
    """
    cfg = dataclasses.replace(config or DragConfig(), **options)
    V0 = jnp.asarray(np.asarray(mesh.vertices, np.float64))
    if system is None:
        system = poisson_system(np.asarray(mesh.vertices), np.asarray(mesh.faces), backend=cfg.backend)
    elif system.n_vertices != mesh.n_vertices or system.n_faces != mesh.n_faces:
        raise ValueError(
            f"system was built for {system.n_vertices} vertices / {system.n_faces} faces, "
            f"the mesh has {mesh.n_vertices} / {mesh.n_faces}"
        )
    con = _constraints(mesh, system, handles, targets, anchors, cfg, V0.dtype)

    start = time.perf_counter()
    settled = True
    if cfg.solver == "gauss_newton":
        r, t_full, steps, ok = _solve_gauss_newton(system, con, V0, cfg.representation)
        settled = bool(ok)
        history = jnp.zeros((0, 2), V0.dtype)
        iterations = int(steps)
    else:
        lr = jnp.asarray(cfg.learning_rate, V0.dtype)
        r, t_full, history = _solve_adam(system, con, V0, lr, cfg.representation, cfg.adam_steps)
        iterations = cfg.adam_steps
    phi, res, energy = _finish(system, con, V0, r, t_full, cfg.representation)
    jax.block_until_ready((phi, res, energy, history))
    wall = time.perf_counter() - start
    _check_result(cfg, con, V0, (phi, res, energy, r, t_full), settled)
    h = con.n_handles
    return DragResult(
        vertices=phi,
        representation=r,
        translation=t_full,
        handle_residuals=res[:h],
        anchor_residuals=res[h:],
        energy=energy,
        history=history,
        kind=cfg.representation,
        solver=cfg.solver,
        iterations=iterations,
        wall_time=wall,
    )
