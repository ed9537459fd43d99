"""A column-wise host (numpy) function called from jitted code: one host call per evaluation, one per ``vmap``.

``host_columns(fn, b)`` applies ``fn``, a host function from an (n, m) float64 array to an (n, m) float64 array that
treats its m columns independently (a pre-factorised linear solve), to ``b`` of shape (..., n, k). Leading axes —
those a ``vmap`` adds — are folded into the columns, so a ``vmap`` over prompts becomes a single call with
``batch · k`` columns. The result has ``b``'s shape and dtype. No derivative rules: callers wrap it in a
``jax.custom_vjp`` (a symmetric solve's backward pass is the same call).

Why not ``jax.pure_callback`` with ``vmap_method="broadcast_all"`` (the same semantics, and the fallback here):
``pure_callback`` hands its callback ``jax.Array`` s, ``device_put`` from the host buffers XLA passes it, on every
call. On this project's CPU that costs ~0.2 ms per call against ~0.02 ms for XLA's host callback alone
(``benchmarks/probe_host_call.py``), and a Poisson solve at 5k vertices takes 0.5–0.8 ms. So this module lowers its
own primitive to XLA's Python host callback (``jax._src.callback.emit_python_callback``, the function
``pure_callback``'s own lowering calls), whose callback receives numpy arrays directly. That function is internal to
JAX; the package pins ``jax<0.11``, and where it is missing or its signature differs the module falls back to
``pure_callback`` (``FAST_HOST_CALL`` says which path is active; a test checks that the fast path is active under the
pinned JAX and that both paths agree).
"""

from __future__ import annotations

import inspect
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float

__all__ = ["FAST_HOST_CALL", "host_columns", "host_columns_pure_callback"]

HostFn = Callable[[np.ndarray], np.ndarray]


def _apply_columns(fn: HostFn, b: np.ndarray, dtype) -> np.ndarray:
    """``fn`` on b of shape (..., n, k), leading axes folded into columns, cast back to ``dtype``."""
    b = np.asarray(b)
    lead, (n, k) = b.shape[:-2], b.shape[-2:]
    flat = b.reshape(n, k) if not lead else np.moveaxis(b.reshape(-1, n, k), 0, 1).reshape(n, -1)
    x = np.asarray(fn(flat))
    if x.shape != flat.shape:
        raise RuntimeError(f"host function returned shape {x.shape} for input of shape {flat.shape}")
    if lead:
        x = np.moveaxis(x.reshape(n, -1, k), 1, 0).reshape(*lead, n, k)
    return np.ascontiguousarray(x, dtype=dtype)


def host_columns_pure_callback(fn: HostFn, b: Float[Array, "*batch n k"]) -> Float[Array, "*batch n k"]:
    """:func:`host_columns` through ``jax.pure_callback`` (``vmap_method="broadcast_all"``)."""
    dtype = np.dtype(b.dtype)
    return jax.pure_callback(
        lambda x: _apply_columns(fn, x, dtype), jax.ShapeDtypeStruct(b.shape, b.dtype), b, vmap_method="broadcast_all"
    )


def _fast_path_available() -> bool:
    try:
        from jax._src.callback import emit_python_callback
        from jax._src.interpreters import mlir  # noqa: F401
        from jax.extend.core import Primitive  # noqa: F401
        from jax.interpreters import batching  # noqa: F401
    except ImportError:
        return False
    params = inspect.signature(emit_python_callback).parameters
    return all(p in params for p in ("ctx", "callback", "token", "operands", "operand_avals", "result_avals",
                                     "has_side_effect", "returns_token"))


#: Whether :func:`host_columns` uses its own primitive (True) or falls back to ``jax.pure_callback``.
FAST_HOST_CALL = _fast_path_available()

if FAST_HOST_CALL:
    from jax._src.callback import emit_python_callback
    from jax._src.interpreters import mlir
    from jax.extend.core import Primitive
    from jax.interpreters import batching

    _host_columns_p = Primitive("posealign_host_columns")

    @_host_columns_p.def_impl
    def _impl(b, *, fn):
        return jnp.asarray(_apply_columns(fn, np.asarray(b), np.dtype(b.dtype)))

    @_host_columns_p.def_abstract_eval
    def _abstract_eval(b, *, fn):
        return jax.core.ShapedArray(b.shape, b.dtype)

    def _batch(args, dims, *, fn):
        (b,), (d,) = args, dims
        return _host_columns_p.bind(jnp.moveaxis(b, d, 0), fn=fn), 0  # the new leading axis becomes columns

    batching.primitive_batchers[_host_columns_p] = _batch

    def _lowering(ctx, b, *, fn):
        dtype = np.dtype(ctx.avals_out[0].dtype)

        def callback(x):
            return (_apply_columns(fn, x, dtype),)

        results, _, _ = emit_python_callback(
            ctx, callback, None, [b], ctx.avals_in, ctx.avals_out, has_side_effect=False, returns_token=False
        )
        return results

    mlir.register_lowering(_host_columns_p, _lowering, cacheable=False)


def host_columns(fn: HostFn, b: Float[Array, "*batch n k"]) -> Float[Array, "*batch n k"]:
    """``fn`` applied on the host to ``b``'s columns (leading axes folded into columns), in ``b``'s shape and dtype.

    ``fn`` must be hashable (it is a static parameter of the call: the same object reuses compiled code).
    """
    if not FAST_HOST_CALL:
        return host_columns_pure_callback(fn, b)
    return _host_columns_p.bind(b, fn=fn)
