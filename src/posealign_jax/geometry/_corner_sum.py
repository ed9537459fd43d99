"""Sum per-corner values into their vertices: ``out[v] = Σ_{(f, k): faces[f, k] = v} x[f, k]``.

The transpose of the gather ``y[faces]``; ``Gᵀ X`` of the gradient operator is this sum of per-corner products.
A plain ``segment_sum`` is fast for one right-hand side, but under ``vmap`` (several prompts) XLA:CPU turns it into
a batched scatter with one tiny window per prompt — 5× the time of one call for 3 prompts at 20k vertices. Here a
``vmap`` instead folds the batch into the trailing columns (one scatter of wider rows, which XLA does well), and the
reverse-mode derivative is the gather, stated by hand, so the ``vmap`` rule is never differentiated (``custom_vmap``
has no autodiff of its own) and derivatives of any order stay exact.
"""

from __future__ import annotations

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
