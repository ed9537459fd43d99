"""Pre-factorised Poisson solves that turn Laplacian coordinates or face Jacobians into vertices.

``system = poisson_system(V0, F)`` is built once, on the host: the cotangent stiffness matrix
``L = Gᵀ M G`` of the source, with **one vertex pinned per connected component** (the lowest vertex
index of each component), factorised once. Then, inside ``jit``/``vmap``/``grad``:

- Stage I  ``vertices_from_laplacian(system, δ)`` solves ``L φ = δ`` in the least-squares sense
  (the paper's ``argmin Σ‖Lφ − δ‖²``); ``laplacian_coordinates(system, V) = L V``.
- Stage II ``vertices_from_jacobians(system, J)`` solves ``L φ = Gᵀ M J``;
  ``face_jacobians(system, V)`` is ``G V`` as (F, 3, 3) matrices ``J_f[c, d] = ∂φ_c/∂x_d``.

The solution operator is ``φ = P K P b + μ``: ``P`` removes each component's mean (projecting ``b``
onto the range of ``L``, which makes the pinned solve the exact least-squares solution), ``K`` is
the pinned solve (zero at the pinned vertices) and ``μ`` puts back each component's **source**
vertex mean.

**Fixed vertices** (``poisson_system(V0, F, fixed=...)``, localized deformation: ``geometry.region_mask``): a
Dirichlet-constrained solve. The fixed vertices C stay at their source positions and the free ones F solve the free
rows, ``L_FF φ_F = b_F − L_FC V0_C`` (Stage I: the rows of ``L φ = δ`` of the free vertices; Stage II:
``b = Gᵀ M J``). The fixed vertices anchor the translation, so a component with a fixed vertex is **not**
re-centred (``L_FF`` is positive definite there: a principal block of ``L`` whose kernel, the constants, has no
free-only member). A component with no fixed vertex keeps the behaviour above (one pinned vertex, re-centred on its
source mean). The same factorisation serves both: the pinned set is the fixed vertices plus one vertex of each
component without any (``K`` = ``L_FF⁻¹`` on the free rows, zero on the fixed ones; factorised as ``L_FF ⊕ I``),
and ``P`` removes the means of the components without fixed vertices only. ``P K P`` is still symmetric.
:func:`poisson_change` is the linear part ``P K P b`` (zero at fixed vertices), which the stages use. With no
vertex fixed (a region covering the whole mesh) the system is the unconstrained one, bit for bit. ``P K P`` is symmetric, so the backward pass is the same solve applied to the
cotangent. ``K`` is a ``jax.custom_vjp`` whose forward and backward are one float64 host call each
(``_host_call.host_columns``: XLA's host callback, with ``jax.pure_callback``'s semantics and
``vmap_method="broadcast_all"`` — a ``vmap`` over prompts is one multi-right-hand-side solve — without its
per-call ``device_put`` of the arguments), or, for the on-device backends, plain differentiable JAX. ``P`` stays on
the device: XLA fuses it (numpy's broadcast over (V, 3) rows took 0.3 ms per pass at 20k). Reverse
mode only for the host backend: a ``custom_vjp`` has no forward-mode (``jvp``/``jacfwd``) rule.

Backends (``backend=``):
- ``"cholespy"``: sparse Cholesky (CHOLMOD bundled in the cholespy wheel) on the host, float64.
- ``"dense"``: a dense Cholesky factor kept on the device, for accelerators and small meshes.
- ``"cg"``: matrix-free Jacobi-preconditioned conjugate gradients under ``lax.custom_linear_solve``;
  a fallback only: in float32 it stalls near 4e-4 relative error and stops at a step cap instead.
  (lineax's CG was tried first: differentiating through it cost 126 s of compilation for a
  second-order check, and in float32 its backward solve broke down into NaN after stalling.)
- ``"auto"``: ``"cholespy"`` on CPU; on accelerators ``"dense"`` up to
  ``DENSE_MAX_VERTICES`` vertices, else ``"cholespy"``.
"""

from __future__ import annotations

import contextlib
import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import igl
import numpy as np
import scipy.sparse as sp
from jax.experimental import sparse
from scipy.sparse.csgraph import connected_components

from .._types import Array, Float, Int
from ._face_gradients import apply_gradient, apply_gradient_transpose
from ._host_call import host_columns

BACKENDS = ("auto", "cholespy", "dense", "cg")
DENSE_MAX_VERTICES = 8000


class _HostCholesky:
    """A factorised pinned Laplacian on the host (static under jit: hashed by identity)."""

    def __init__(self, L_pinned: sp.csr_matrix):
        from cholespy import CholeskySolverD, MatrixType

        coo = L_pinned.tocoo()
        self.n = L_pinned.shape[0]
        self._solver = CholeskySolverD(
            self.n,
            np.ascontiguousarray(coo.row, dtype=np.int32),
            np.ascontiguousarray(coo.col, dtype=np.int32),
            np.ascontiguousarray(coo.data, dtype=np.float64),
            MatrixType.COO,
        )

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Solve ``L_pinned x = b`` for b of shape (n,) or (n, k), float64, on the host."""
        # pure_callback hands read-only buffers; cholespy needs writable C-contiguous float64.
        rhs = np.array(b, dtype=np.float64, order="C", copy=True)
        out = np.empty_like(rhs)
        self._solver.solve(rhs, out)
        return out


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["L", "G", "faces", "grad_basis", "areas", "components", "component_means", "pinned", "dense_factor", "jacobi",
                 "fixed", "fixed_positions", "recentred"],
    meta_fields=["backend", "host_solver", "n_components", "n_recentred"],
)
@dataclasses.dataclass(frozen=True)
class PoissonSystem:
    """The factorised Poisson system of a source mesh (a pytree; build with :func:`poisson_system`).

    Attributes:
      L: (V, V) BCOO source stiffness matrix ``Gᵀ M G`` (positive semi-definite).
      G: (3F, V) BCOO source gradient operator (``igl.grad`` layout).
      faces: (F, 3) int32 faces. grad_basis: (F, 3, 3) the same operator per face, ``grad_basis[f, k, d] =
        G[d·F + f, faces[f, k]]`` (the gradient of corner k's hat function): ``G V`` and ``Gᵀ X`` as a gather
        and a segment sum, several times faster on CPU than the BCOO products and cheaper under ``vmap``.
      areas: (F,) source face areas.
      components: (V,) int32 connected-component label of each vertex.
      component_means: (C, 3) source vertex mean of each component (solutions are re-centred on it).
      pinned: (V,) bool, one pinned vertex per component.
      dense_factor: (V, V) lower Cholesky factor of the pinned L (``"dense"`` backend) or None.
      jacobi: (V,) diagonal of the pinned L (``"cg"`` backend) or None.
      fixed: (V,) bool Dirichlet vertices kept at their source positions, or None (none fixed: the unconstrained
        system). fixed_positions: (V, 3) source positions at fixed vertices, zero elsewhere, or None.
      recentred: (C,) bool components with no fixed vertex (pinned and re-centred), or None (all of them).
      backend: the resolved backend name. host_solver: the host factor (``"cholespy"``) or None.
      n_components: number of connected components C. n_recentred: how many are re-centred.
    """

    L: sparse.BCOO
    G: sparse.BCOO
    faces: Int[Array, "F 3"]
    grad_basis: Float[Array, "F 3 3"]
    areas: Float[Array, "F"]
    components: Int[Array, "V"]
    component_means: Float[Array, "C 3"]
    pinned: Array
    dense_factor: Float[Array, "V V"] | None
    jacobi: Float[Array, "V"] | None
    fixed: Array | None
    fixed_positions: Float[Array, "V 3"] | None
    recentred: Array | None
    backend: str
    host_solver: _HostCholesky | None
    n_components: int
    n_recentred: int

    @property
    def n_vertices(self) -> int:
        return int(self.components.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.areas.shape[0])


def _resolve_backend(backend: str, n_vertices: int) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is not one of {BACKENDS}")
    if backend != "auto":
        return backend
    if jax.default_backend() == "cpu":
        return "cholespy"
    return "dense" if n_vertices <= DENSE_MAX_VERTICES else "cholespy"


def poisson_system(
    V: Float[np.ndarray, "V 3"], F: Int[np.ndarray, "F 3"], *, backend: str = "auto", fixed: np.ndarray | None = None
) -> PoissonSystem:
    """Build and factorise the pinned Poisson system of the source mesh ``(V, F)`` (host side, once).

    Args:
      V: (V, 3) source vertices; F: (F, 3) faces. Every vertex must belong to a face.
      backend: ``"auto"``, ``"cholespy"``, ``"dense"`` or ``"cg"`` (see the module docstring).
      fixed: (V,) bool vertices held at their positions in ``V`` (a Dirichlet-constrained solve, module docstring),
        e.g. ``region.fixed`` of :func:`~posealign_jax.geometry.region_mask`; None = none.

    Returns:
      A :class:`PoissonSystem` to pass to the solve functions (inside or outside ``jit``).

    Raises:
      ValueError: bad shapes, non-finite or unreferenced vertices, zero-area faces, or every vertex fixed.
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"V must have shape (V, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0:
        raise ValueError(f"F must have shape (F, 3) with F > 0, got {F.shape}")
    n = V.shape[0]
    if F.min() < 0 or F.max() >= n:
        raise ValueError(f"F refers to vertices outside [0, {n})")
    if not np.isfinite(V).all():
        raise ValueError("V has non-finite coordinates")
    referenced = np.zeros(n, bool)
    referenced[F.ravel()] = True
    if not referenced.all():
        raise ValueError(f"{int((~referenced).sum())} vertices belong to no face (e.g. vertex {int(np.argmin(referenced))}); load meshes with load_mesh")
    resolved = _resolve_backend(backend, n)
    if fixed is not None:
        fixed = np.asarray(fixed)
        if fixed.shape != (n,) or fixed.dtype != np.bool_:
            raise ValueError(f"fixed must be a ({n},) bool array, got {fixed.dtype} {fixed.shape}")
        if fixed.all():
            raise ValueError(f"every one of the {n} vertices is fixed: nothing can move")

    # Host side, float64, with libigl (no compilation): the same operators as the JAX functions in
    # _operators.py (their equality is tested), as scipy matrices with unique indices.
    areas64 = igl.doublearea(V, F).reshape(-1) / 2.0
    if not (areas64 > 0).all():
        bad = int(np.argmin(areas64 > 0))
        raise ValueError(f"face {bad} has zero area; load meshes with load_mesh, which removes degenerate faces")
    L_csr = (-igl.cotmatrix(V, F)).tocsr()
    L_csr.sum_duplicates()
    G_csr = igl.grad(V, F).tocsr()
    G_coo = G_csr.tocoo()
    f_rows = np.arange(3)[None, None, :] * F.shape[0] + np.arange(F.shape[0])[:, None, None]  # (F, 1, 3): d·F + f
    grad_basis = np.asarray(G_csr[np.broadcast_to(f_rows, (F.shape[0], 3, 3)).ravel(),
                                  np.broadcast_to(F[:, :, None], (F.shape[0], 3, 3)).ravel()]).reshape(F.shape[0], 3, 3)
    L_coo = L_csr.tocoo()
    L_data, L_idx = L_coo.data, np.stack([L_coo.row, L_coo.col], axis=1).astype(np.int32)
    G_data, G_idx = G_coo.data, np.stack([G_coo.row, G_coo.col], axis=1).astype(np.int32)

    n_comp, labels = connected_components(L_csr, directed=False)
    pin_idx = np.unique(labels, return_index=True)[1]  # lowest vertex index of each component
    # components without a fixed vertex: pinned at that vertex and re-centred; the others are anchored by the fixed
    recentred = np.ones(n_comp, bool) if fixed is None else np.bincount(labels[fixed], minlength=n_comp) == 0
    pinned = np.zeros(n, bool) if fixed is None else fixed.copy()
    pinned[pin_idx[recentred]] = True
    counts = np.bincount(labels, minlength=n_comp)
    means = np.stack([np.bincount(labels, weights=V[:, d], minlength=n_comp) for d in range(3)], axis=1) / counts[:, None]

    # Pinned matrix: pinned rows/columns replaced by the identity (so x_pinned = b_pinned = 0); with fixed vertices
    # this is L_FF ⊕ I, the free block of the Dirichlet problem.
    keep = sp.diags((~pinned).astype(np.float64))
    L_pinned = (keep @ L_csr @ keep + sp.diags(pinned.astype(np.float64))).tocsr()
    L_pinned.eliminate_zeros()

    host_solver = dense_factor = jacobi = None
    if resolved == "cholespy":
        host_solver = _HostCholesky(L_pinned)
    elif resolved == "dense":
        dense_factor = jnp.asarray(np.linalg.cholesky(L_pinned.toarray()))
    else:
        jacobi = jnp.asarray(L_pinned.diagonal())

    L_bcoo = sparse.BCOO((jnp.asarray(L_data), jnp.asarray(L_idx)), shape=(n, n))
    G_bcoo = sparse.BCOO((jnp.asarray(G_data), jnp.asarray(G_idx)), shape=(3 * F.shape[0], n))
    return PoissonSystem(
        L=L_bcoo,
        G=G_bcoo,
        faces=jnp.asarray(F.astype(np.int32)),
        grad_basis=jnp.asarray(grad_basis),
        areas=jnp.asarray(areas64),
        components=jnp.asarray(labels.astype(np.int32)),
        component_means=jnp.asarray(means),
        pinned=jnp.asarray(pinned),
        dense_factor=dense_factor,
        jacobi=jacobi,
        fixed=None if fixed is None else jnp.asarray(fixed),
        fixed_positions=None if fixed is None else jnp.asarray(np.where(fixed[:, None], V, 0.0)),
        recentred=None if fixed is None else jnp.asarray(recentred),
        backend=resolved,
        host_solver=host_solver,
        n_components=int(n_comp),
        n_recentred=int(recentred.sum()),
    )


# --- the pinned solve K --------------------------------------------------------------------------


#: How the host solve is called: ``[host_columns]`` unless :func:`host_call` swaps it (read at trace time).
_HOST_CALL = [host_columns]


@contextlib.contextmanager
def host_call(fn):
    """Within the block, the host solver is called through ``fn(solve, b)`` (e.g. ``host_columns_pure_callback``, the
    fallback) instead of ``host_columns``; read at trace time, so it applies to functions traced inside the block."""
    previous = _HOST_CALL[0]
    _HOST_CALL[0] = fn
    try:
        yield
    finally:
        _HOST_CALL[0] = previous


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _host_pinned_solve(solver: _HostCholesky, b: Float[Array, "V k"]) -> Float[Array, "V k"]:
    """K b on the host: the pinned solve (b's pinned rows must already be zero); a vmap is one multi-RHS call."""
    return _HOST_CALL[0](solver.solve, b)


def _host_pinned_solve_fwd(solver, b):
    return _host_pinned_solve(solver, b), None


def _host_pinned_solve_bwd(solver, _, g):
    return (_host_pinned_solve(solver, g),)  # K is symmetric: the backward pass is the same solve


_host_pinned_solve.defvjp(_host_pinned_solve_fwd, _host_pinned_solve_bwd)


def _pinned_operator(system: PoissonSystem, x: Float[Array, "V k"]) -> Float[Array, "V k"]:
    """Matrix-free product with the pinned L (identity on pinned rows/columns)."""
    free = (~system.pinned)[:, None]
    return jnp.where(free, system.L @ jnp.where(free, x, 0.0), x)


def _pinned_solve(system: PoissonSystem, b: Float[Array, "V k"]) -> Float[Array, "V k"]:
    """K b: solve the pinned system with zero at the pinned vertices."""
    b = jnp.where(system.pinned[:, None], 0.0, b)
    if system.backend == "cholespy":
        return _host_pinned_solve(system.host_solver, b)
    if system.backend == "dense":
        factor = jax.lax.stop_gradient(system.dense_factor).astype(b.dtype)
        return jax.scipy.linalg.cho_solve((factor, True), b)
    # "cg": Jacobi-preconditioned conjugate gradients on the SPD pinned operator, differentiated
    # implicitly by lax.custom_linear_solve (symmetric: the backward pass is the same solve).
    return jax.lax.custom_linear_solve(
        lambda x: _pinned_operator(system, x), b, lambda _, rhs: _conjugate_gradients(system, rhs), symmetric=True
    )


def _conjugate_gradients(system: PoissonSystem, b: Float[Array, "V k"]) -> Float[Array, "V k"]:
    """Jacobi-preconditioned CG on the pinned operator, column by column, NaN-free at breakdown.

    float64 stops at relative residual 1e-12. float32 CG stalls near 4e-4 relative error on
    Laplacians (measured on a 4.8k-vertex sphere: reached by ~1000 steps, never below), so it stops
    at relative residual 1e-5 or after ~30·√V steps, whichever comes first.
    """
    if b.dtype == jnp.float64:
        tol, max_steps = 1e-12, 20 * system.n_vertices
    else:
        tol, max_steps = 1e-5, 500 + int(30 * system.n_vertices**0.5)
    inv_diag = (1.0 / system.jacobi).astype(b.dtype)[:, None]
    threshold = tol * jnp.sqrt(jnp.sum(b * b, axis=0))

    def safe_div(num, den):
        ok = den > 0
        return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)

    def cond(state):
        i, _, r, _, _ = state
        return (i < max_steps) & jnp.any(jnp.sqrt(jnp.sum(r * r, axis=0)) > threshold)

    def body(state):
        i, x, r, p, rz = state
        active = jnp.sqrt(jnp.sum(r * r, axis=0)) > threshold
        Ap = _pinned_operator(system, p)
        alpha = jnp.where(active, safe_div(rz, jnp.sum(p * Ap, axis=0)), 0.0)
        x = x + alpha * p
        r = r - alpha * Ap
        z = inv_diag * r
        rz_new = jnp.sum(r * z, axis=0)
        p = z + safe_div(rz_new, rz) * p
        return i + 1, x, r, p, rz_new

    z0 = inv_diag * b
    state = (0, jnp.zeros_like(b), b, z0, jnp.sum(b * z0, axis=0))
    return jax.lax.while_loop(cond, body, state)[1]


def _remove_component_means(system: PoissonSystem, x: Float[Array, "V k"]) -> Float[Array, "V k"]:
    """P x: subtract the mean of each re-centred connected component (projection onto the range of L there)."""
    if system.n_recentred == 0:  # every component is anchored by fixed vertices
        return x
    if system.n_components == 1:  # the common case: a fused reduction, no segment sum or gather
        return x - jnp.mean(x, axis=0, keepdims=True)
    sums = jax.ops.segment_sum(x, system.components, num_segments=system.n_components)
    counts = jax.ops.segment_sum(jnp.ones(x.shape[:1], x.dtype), system.components, num_segments=system.n_components)
    means = sums / counts[:, None]
    if system.n_recentred < system.n_components:
        means = jnp.where(system.recentred[:, None], means, 0.0)
    return x - means[system.components]


def _recentring_offset(system: PoissonSystem, dtype) -> Float[Array, "V 3"]:
    """(V, 3) or (1, 3) what the solve adds back: the source mean of each re-centred component (and 0 elsewhere)."""
    means = system.component_means.astype(dtype)
    if system.n_components == 1:
        return means  # re-centred (one component, n_recentred == 1) or unused (n_recentred == 0)
    if system.n_recentred < system.n_components:
        means = jnp.where(system.recentred[:, None], means, 0.0)
    return means[system.components]


def poisson_change(system: PoissonSystem, b: Float[Array, "V k"]) -> Float[Array, "V k"]:
    """(V, k) the linear part ``P K P b`` of the solve: the vertex change a right-hand-side change ``b`` makes.

    Zero at fixed vertices; mean zero on each re-centred component. Symmetric in ``b`` (its VJP is itself).
    ``solve_poisson(system, b) = poisson_change(system, b − L x_C) + x_C + μ`` with ``x_C`` the fixed positions.
    """
    return _remove_component_means(system, _pinned_solve(system, _remove_component_means(system, b)))


def solve_poisson(system: PoissonSystem, b: Float[Array, "V 3"]) -> Float[Array, "V 3"]:
    """(V, 3) solution of ``L φ = b``: least squares, each component re-centred on its source mean; with fixed
    vertices, those at their source positions and the free rows solved (``L_FF φ_F = b_F − L_FC V0_C``), components
    without a fixed vertex as before."""
    if system.fixed is None:
        b = _remove_component_means(system, b)
        phi = _remove_component_means(system, _pinned_solve(system, b))
        if system.n_components == 1:
            return phi + system.component_means.astype(phi.dtype)
        return phi + system.component_means.astype(phi.dtype)[system.components]
    x_fixed = system.fixed_positions.astype(b.dtype)
    phi = poisson_change(system, b - system.L.astype(b.dtype) @ x_fixed)
    if system.n_recentred == 0:
        return phi + x_fixed
    return phi + x_fixed + _recentring_offset(system, phi.dtype)


# --- Stage I and Stage II parameterisations ------------------------------------------------------


def laplacian_coordinates(system: PoissonSystem, V: Float[Array, "V 3"]) -> Float[Array, "V 3"]:
    """(V, 3) Laplacian coordinates ``δ = L V`` with the source's stiffness matrix L."""
    return system.L.astype(V.dtype) @ V


def vertices_from_laplacian(system: PoissonSystem, delta: Float[Array, "V 3"]) -> Float[Array, "V 3"]:
    """(V, 3) vertices from Laplacian coordinates: least-squares solve of ``L φ = δ`` (Stage I)."""
    if delta.shape != (system.n_vertices, 3):
        raise ValueError(f"delta must have shape {(system.n_vertices, 3)}, got {delta.shape}")
    return solve_poisson(system, delta)


def face_jacobians(system: PoissonSystem, V: Float[Array, "V 3"]) -> Float[Array, "F 3 3"]:
    """(F, 3, 3) per-face Jacobians ``J_f[c, d] = ∂φ_c/∂x_d`` of the map V0 → V (source G)."""
    return apply_gradient(system.grad_basis.astype(V.dtype), system.faces, V)


def jacobian_rhs(system: PoissonSystem, J: Float[Array, "F 3 3"]) -> Float[Array, "V 3"]:
    """(V, 3) right-hand side ``Gᵀ M J`` of the Stage II Poisson equation."""
    weighted = J * system.areas.astype(J.dtype)[:, None, None]  # (F, c, d)
    return apply_gradient_transpose(system.grad_basis.astype(J.dtype), system.faces, weighted, system.n_vertices)


def vertices_from_jacobians(system: PoissonSystem, J: Float[Array, "F 3 3"]) -> Float[Array, "V 3"]:
    """(V, 3) vertices whose face gradients best fit ``J``: solve ``L φ = Gᵀ M J`` (Stage II).

    ``J = I`` and ``J = face_jacobians(system, V0)`` (``I − n nᵀ``) both reproduce the source.
    """
    if J.shape != (system.n_faces, 3, 3):
        raise ValueError(f"J must have shape {(system.n_faces, 3, 3)}, got {J.shape}")
    return solve_poisson(system, jacobian_rhs(system, J))
