"""The host-call primitive behind the Poisson solves: same results as ``jax.pure_callback``, one call per vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posealign_jax.geometry import _host_call
from posealign_jax.geometry._host_call import FAST_HOST_CALL, host_columns, host_columns_pure_callback


class ColumnOp:
    """A hashable host function: ``A @ x`` for a fixed matrix, counting its calls and the columns it saw."""

    def __init__(self, n: int, seed: int = 0):
        self.A = np.random.default_rng(seed).normal(size=(n, n))
        self.calls: list[int] = []

    def __call__(self, x: np.ndarray) -> np.ndarray:
        assert x.ndim == 2 and x.shape[0] == self.A.shape[0]
        self.calls.append(x.shape[1])
        return self.A @ np.asarray(x, np.float64)


def test_fast_path_active_under_the_pinned_jax():
    # pyproject pins jax>=0.10.2,<0.11, whose internal host-callback lowering this module uses; if a JAX in that range
    # changes it, the package silently falls back to pure_callback (~0.2 ms slower per solve) — this test says so.
    assert FAST_HOST_CALL, f"host_columns fell back to pure_callback under jax {jax.__version__}"


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_matches_pure_callback_eager_jit_vmap(dtype, x64):
    op = ColumnOp(7)
    b = jnp.asarray(np.random.default_rng(1).normal(size=(7, 3)), dtype)
    bs = jnp.stack([b, 2 * b, -b])  # (3, 7, 3)
    want = (op.A @ np.asarray(b, np.float64)).astype(np.dtype(dtype))
    for f in (host_columns, host_columns_pure_callback):
        for g in (lambda x, f=f: f(op, x), jax.jit(lambda x, f=f: f(op, x))):
            y = g(b)
            assert y.dtype == dtype and y.shape == b.shape
            np.testing.assert_allclose(y, want, rtol=1e-6 if dtype == jnp.float32 else 1e-12)
        np.testing.assert_allclose(jax.jit(jax.vmap(lambda x, f=f: f(op, x)))(bs), np.stack([want, 2 * want, -want]),
                                   rtol=1e-5 if dtype == jnp.float32 else 1e-12, atol=1e-5 if dtype == jnp.float32 else 0)
    # both paths, vmapped twice (batch axes in the middle), agree
    b4 = jnp.asarray(np.random.default_rng(2).normal(size=(2, 7, 2, 3)), dtype)
    fast = jax.jit(jax.vmap(jax.vmap(lambda x: host_columns(op, x), in_axes=1), in_axes=0))(b4)
    slow = jax.jit(jax.vmap(jax.vmap(lambda x: host_columns_pure_callback(op, x), in_axes=1), in_axes=0))(b4)
    np.testing.assert_allclose(fast, slow, rtol=1e-6 if dtype == jnp.float32 else 1e-12)


@pytest.mark.skipif(not FAST_HOST_CALL, reason="the primitive is not in use")
def test_vmap_is_one_multi_column_call():
    op = ColumnOp(5)
    bs = jnp.asarray(np.random.default_rng(3).normal(size=(4, 5, 3)), jnp.float32)
    f = jax.jit(jax.vmap(lambda x: host_columns(op, x)))
    f(bs).block_until_ready()
    op.calls.clear()
    f(bs).block_until_ready()
    assert op.calls == [12]  # 4 batch items × 3 columns, in one call


def test_wrong_shape_from_the_host_function_is_an_error():
    with pytest.raises(RuntimeError, match="returned shape"):
        _host_call._apply_columns(lambda x: x[:, :1], np.zeros((4, 3)), np.float32)
