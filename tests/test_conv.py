"""The U-Net's convolution: Winograd F(2×2, 3×3) against torch's conv2d, ``Conv2d`` against ``nn.Conv``, the plan."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from posealign_jax.models._conv import (
    WINOGRAD_COLLECTION,
    Conv2d,
    WinogradPlan,
    conv2d,
    winograd_conv3x3,
    winograd_plan,
    winograd_weights,
)


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("plan", [WinogradPlan(bands=1, band_rows=4), WinogradPlan(bands=2, band_rows=2),
                                  WinogradPlan(bands=4, band_rows=1)])
def test_winograd_matches_torch_conv2d(plan):
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 8, 10, 5)).astype(np.float32)
    k = rng.normal(size=(3, 3, 5, 7)).astype(np.float32)
    want = torch.nn.functional.conv2d(torch.from_numpy(x).permute(0, 3, 1, 2), torch.from_numpy(k).permute(3, 2, 0, 1),
                                      padding=1).permute(0, 2, 3, 1).numpy()
    got = jax.jit(winograd_conv3x3, static_argnums=2)(jnp.asarray(x), jnp.asarray(k), plan)
    assert got.shape == want.shape
    assert _rel(got, want) < 1e-5


def test_winograd_gradients(x64):
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(1, 4, 6, 2)))
    k = jnp.asarray(rng.normal(size=(3, 3, 2, 3)))
    plan = WinogradPlan(bands=2, band_rows=1)
    check_grads(lambda x, k: winograd_conv3x3(x, k, plan), (x, k), order=2, modes=["rev"])
    # and the gradients are the direct convolution's
    direct = lambda x, k: jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)),  # noqa: E731
                                                       dimension_numbers=("NHWC", "HWIO", "NHWC"))
    loss = lambda f: lambda x, k: jnp.sum(jnp.sin(f(x, k)))  # noqa: E731
    for a, b in zip(jax.grad(loss(lambda x, k: winograd_conv3x3(x, k, plan)), (0, 1))(x, k),
                    jax.grad(loss(direct), (0, 1))(x, k)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


def test_plan_choices():
    f32 = jnp.float32
    assert winograd_plan((1, 64, 64, 192), 192, (3, 3), f32) == WinogradPlan(bands=1, band_rows=32)
    # 37.7 MB of transformed tiles and products (IF-XL-like layers at batch 1): one band
    assert winograd_plan((1, 64, 64, 384), 192, (3, 3), f32) == WinogradPlan(bands=1, band_rows=32)
    # IF-I-XL's 64² × 704 at batch 4: 352 MiB of tiles and products, banded to bound memory, each band ≤ 128 MiB
    assert winograd_plan((4, 64, 64, 704), 704, (3, 3), f32) == WinogradPlan(bands=4, band_rows=8)
    # transformed weights larger than the tiles: one band
    assert winograd_plan((1, 32, 32, 1408), 1408, (3, 3), f32) == WinogradPlan(bands=1, band_rows=16)
    assert winograd_plan((1, 16, 16, 576), 576, (3, 3), f32) is not None  # 64 tiles, wide layer, small weights
    assert winograd_plan((4, 16, 16, 128), 128, (3, 3), f32) is not None  # 256 tiles
    for shape, o, k, dt in [((1, 16, 16, 1152), 576, (3, 3), f32),  # 64 tiles, large weights
                            ((1, 8, 8, 768), 768, (3, 3), f32),  # 16 tiles
                            ((4, 8, 8, 128), 128, (3, 3), f32),  # 64 tiles of a narrow layer
                            ((4, 32, 32, 96), 96, (3, 3), f32),  # narrow: the shipped tiny IF's widths
                            ((1, 64, 64, 192), 192, (1, 1), f32),  # not 3×3
                            ((1, 63, 64, 192), 192, (3, 3), f32),  # odd size
                            ((1, 64, 64, 192), 192, (3, 3), jnp.bfloat16)]:  # half precision
        assert winograd_plan(shape, o, k, dt) is None, (shape, o, k, dt)


def test_conv2d_module_is_nn_conv():
    """Same parameters, initialisation and results as ``nn.Conv`` — exactly on XLA's path, to round-off on Winograd's,
    and under ``grad`` and ``vmap``."""
    key = jax.random.PRNGKey(3)
    for shape, o, k, exact in [((2, 8, 8, 5), 7, 3, True), ((1, 6, 6, 4), 3, 1, True), ((4, 16, 16, 128), 128, 3, False)]:
        assert (winograd_plan(shape, o, (k, k), jnp.float32) is None) == exact
        x = jax.random.normal(key, shape)
        ref, ours = nn.Conv(o, (k, k), padding=((k // 2, k // 2),) * 2), Conv2d(o, k)
        params = ref.init(key, x)
        assert jax.tree.structure(params) == jax.tree.structure(ours.init(key, x))
        for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(ours.init(key, x))):
            np.testing.assert_array_equal(a, b)
        params = jax.tree.map(lambda p: p + 0.05, params)  # a non-zero bias
        want, got = ref.apply(params, x), jax.jit(ours.apply)(params, x)
        if exact:
            np.testing.assert_array_equal(got, want)
        else:
            assert _rel(got, want) < 1e-5
            hlo = jax.jit(ours.apply).lower(params, x).as_text()
            assert "convolution" not in hlo  # the Winograd path is the one compiled on CPU
        gw = jax.grad(lambda p: jnp.sum(jnp.tanh(ref.apply(p, x))))(params)
        gg = jax.jit(jax.grad(lambda p: jnp.sum(jnp.tanh(ours.apply(p, x)))))(params)
        for a, b in zip(jax.tree.leaves(gg), jax.tree.leaves(gw)):
            assert _rel(a, b) < 1e-5
    xs = jax.random.normal(key, (2, 4, 16, 16, 128))
    kern = jax.random.normal(key, (3, 3, 128, 128)) / 30
    got = jax.jit(jax.vmap(conv2d, in_axes=(0, None)))(xs, kern)
    for i in range(2):
        assert _rel(got[i], conv2d(xs[i], kern)) < 1e-6


def test_given_winograd_weights_same_results_and_gradients(x64):
    """Weights transformed beforehand: the same convolution, and check_grads (orders 1 and 2) passes with gradients
    reaching the kernel as if the transform ran inside; the cache itself gets a zero cotangent."""
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.normal(size=(1, 4, 6, 2)))
    k = jnp.asarray(rng.normal(size=(3, 3, 2, 3)))
    plan = WinogradPlan(bands=2, band_rows=1)
    u = winograd_weights(k)
    np.testing.assert_allclose(winograd_conv3x3(x, k, plan, u), winograd_conv3x3(x, k, plan), rtol=1e-12, atol=1e-12)
    check_grads(lambda x, k: winograd_conv3x3(x, k, plan, winograd_weights(jax.lax.stop_gradient(k))), (x, k),
                order=2, modes=["rev"])
    loss = lambda *a: jnp.sum(jnp.sin(winograd_conv3x3(*a)))  # noqa: E731
    gx, gk, gu = jax.grad(loss, (0, 1, 3))(x, k, plan, u)
    want_x, want_k = jax.grad(loss, (0, 1))(x, k, plan)
    np.testing.assert_allclose(gx, want_x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(gk, want_k, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(gu, np.zeros_like(u))


def test_conv2d_module_uses_the_winograd_collection():
    """``Conv2d`` with its ``u`` in the "winograd" collection: the transform is not in the compiled forward, the
    output equals the plain module's to round-off, parameter gradients match, and a mis-shaped cache is an error."""
    key = jax.random.PRNGKey(5)
    x = jax.random.normal(key, (4, 16, 16, 128))
    conv = Conv2d(128, 3)
    params = conv.init(key, x)
    u = winograd_weights(params["params"]["kernel"])
    given = {**params, WINOGRAD_COLLECTION: {"u": u}}
    plain_out = jax.jit(conv.apply)(params, x)
    np.testing.assert_allclose(jax.jit(conv.apply)(given, x), plain_out, rtol=1e-6, atol=1e-6 * float(jnp.abs(plain_out).max()))
    # the plain forward contracts the 16×9 transform with the kernel; the given one has no such dot
    assert "16x9xf32" in jax.jit(conv.apply).lower(params, x).as_text()
    assert "16x9xf32" not in jax.jit(conv.apply).lower(given, x).as_text()
    loss = lambda p, extra: jnp.sum(jnp.tanh(conv.apply({**p, **extra}, x)))  # noqa: E731
    g_plain = jax.jit(jax.grad(loss))(params, {})
    g_given = jax.jit(jax.grad(loss))(params, {WINOGRAD_COLLECTION: {"u": u}})
    for a, b in zip(jax.tree.leaves(g_given), jax.tree.leaves(g_plain)):
        assert _rel(a, b) < 1e-5
    with pytest.raises(ValueError, match="do not fit the kernel"):
        conv.apply({**params, WINOGRAD_COLLECTION: {"u": u[:, :64]}}, x)
