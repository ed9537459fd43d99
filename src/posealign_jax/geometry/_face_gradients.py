"""The gradient operator applied per face, ``G V``, and its transpose ``Gᵀ X``, fast on CPU and under ``vmap``.

``G`` (3F × V, ``igl.grad`` layout) has three entries per row: ``grad_basis[f, k, d] = G[d·F + f, faces[f, k]]``,
the gradient of corner k's hat function. So ``(G V)_f = Σ_k V[faces[f, k]] ⊗ grad_basis[f, k]`` is a gather and
three products, and ``Gᵀ X`` is three products and a vertex sum. Both are written as explicit 3-term sums: XLA:CPU
fuses those into one loop, while an ``einsum`` over 3-long axes (a batched ``dot_general`` under ``vmap``) ran as
many tiny matrix products (14× one call for 3 prompts at 20k vertices), the BCOO products were 4–15× slower, and
autodiff's own transposes of the products are slow reductions — so each map's derivative is the other, by hand
(mutually recursive ``custom_vjp``: exact at any order).

:func:`corner_sum` sums per-corner values into their vertices: ``out[v] = Σ_{(f, k): faces[f, k] = v} x[f, k]``,
the transpose of the gather ``y[faces]``.
A plain ``segment_sum`` is fast for one right-hand side, but under ``vmap`` (several prompts) XLA:CPU turns it into
a batched scatter with one tiny window per prompt — 5× the time of one call for 3 prompts at 20k vertices. Here a
``vmap`` instead folds the batch into the trailing columns (one scatter of wider rows, which XLA does well), and the
reverse-mode derivative is the gather, stated by hand, so the ``vmap`` rule is never differentiated (``custom_vmap``
has no autodiff of its own) and derivatives of any order stay exact.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from .._types import Array, Float, Int


@custom_vmap
def _scatter(x: Float[Array, "F 3 C"], faces: Int[Array, "F 3"], zeros: Float[Array, "V"]) -> Float[Array, "V C"]:
    return jax.ops.segment_sum(x.reshape(-1, x.shape[-1]), faces.reshape(-1), num_segments=zeros.shape[0])


@_scatter.def_vmap
def _scatter_vmap(axis_size: int, in_batched, x, faces, zeros):
    x_b, faces_b, zeros_b = in_batched
    if faces_b or zeros_b:  # a batch of meshes: no shared structure to exploit
        faces = faces if faces_b else jnp.broadcast_to(faces, (axis_size, *faces.shape))
        zeros = zeros if zeros_b else jnp.broadcast_to(zeros, (axis_size, *zeros.shape))
        x = x if x_b else jnp.broadcast_to(x, (axis_size, *x.shape))
        return jax.lax.map(lambda a: _scatter(*a), (x, faces, zeros)), True
    if not x_b:
        return _scatter(x, faces, zeros), False
    n_faces, _, c = x.shape[1:]
    wide = jnp.moveaxis(x, 0, -2).reshape(n_faces, 3, axis_size * c)  # (F, 3, B·C)
    out = _scatter(wide, faces, zeros).reshape(zeros.shape[0], axis_size, c)
    return jnp.moveaxis(out, 1, 0), True


@jax.custom_vjp
def _corner_sum(x, faces, zeros):
    return _scatter(x, faces, zeros)


def _corner_sum_fwd(x, faces, zeros):
    return _corner_sum(x, faces, zeros), faces  # calls itself, so that a second derivative differentiates this rule


def _corner_sum_bwd(faces, g):
    return g[faces], None, None  # (F, 3, C): the transpose of a sum is a gather


_corner_sum.defvjp(_corner_sum_fwd, _corner_sum_bwd)


def corner_sum(x: Float[Array, "F 3 C"], faces: Int[Array, "F 3"], n_vertices: int) -> Float[Array, "V C"]:
    """(V, C) sums of the per-corner values ``x`` into the vertices ``faces`` name (vmap-friendly, any-order grads)."""
    return _corner_sum(x, faces, jnp.zeros((n_vertices,), x.dtype))


def _products(corners: Float[Array, "F 3 C"], gb: Float[Array, "F 3 3"]) -> Float[Array, "F C 3"]:
    """``out[f, c, d] = Σ_k corners[f, k, c] · gb[f, k, d]`` written out."""
    return sum(corners[:, k, :, None] * gb[:, k, None, :] for k in range(3))


def _transposed_products(x: Float[Array, "F C 3"], gb: Float[Array, "F 3 3"]) -> Float[Array, "F 3 C"]:
    """``out[f, k, c] = Σ_d x[f, c, d] · gb[f, k, d]`` written out."""
    return sum(x[:, None, :, d] * gb[:, :, None, d] for d in range(3))


@jax.custom_vjp
def _apply(gb, faces, V):
    return _products(V[faces], gb)


def _apply_fwd(gb, faces, V):
    return _apply(gb, faces, V), (gb, faces, V.shape[0])


def _apply_bwd(res, g):
    gb, faces, n = res
    return jnp.zeros_like(gb), None, _apply_transpose(gb, faces, g, n)


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def _apply_transpose(gb, faces, X, n):
    return corner_sum(_transposed_products(X, gb), faces, n)


def _apply_transpose_fwd(gb, faces, X, n):
    return _apply_transpose(gb, faces, X, n), (gb, faces)


def _apply_transpose_bwd(n, res, g):
    gb, faces = res
    return jnp.zeros_like(gb), None, _apply(gb, faces, g)


_apply.defvjp(_apply_fwd, _apply_bwd)
_apply_transpose.defvjp(_apply_transpose_fwd, _apply_transpose_bwd)


def apply_gradient(grad_basis: Float[Array, "F 3 3"], faces: Int[Array, "F 3"], V: Float[Array, "V C"]) -> Float[Array, "F C 3"]:
    """(F, C, 3) per-face gradients ``J[f, c, d] = ∂V_c/∂x_d`` (``G V``); the operator itself is a constant."""
    return _apply(jax.lax.stop_gradient(grad_basis), faces, V)


def apply_gradient_transpose(grad_basis: Float[Array, "F 3 3"], faces: Int[Array, "F 3"], X: Float[Array, "F C 3"],
                             n_vertices: int) -> Float[Array, "V C"]:
    """(V, C) ``Gᵀ X`` for per-face gradients ``X[f, c, d]``; the operator itself is a constant."""
    return _apply_transpose(jax.lax.stop_gradient(grad_basis), faces, X, n_vertices)
