"""2-D convolution of the U-Net: ``nn.Conv``'s parameters and results, with a Winograd path for wide 3×3 layers on CPU.

XLA:CPU's direct 3×3 convolution ran at ~80 GFLOP/s on AVX2 cores (benchmarks/RESULTS.md); torch's oneDNN was about as fast,
and at IF-XL-like widths convolutions are 80 % of a U-Net forward. Winograd's F(2×2, 3×3) algorithm computes each
2×2 output tile from a 4×4 input tile with 16 products instead of 36 — as 16 independent matrix products
``(tiles × C) @ (C × O)`` on transformed tiles and weights — so it does 2.25× fewer multiplications. It pays on CPU
when those products are large (many tiles, ≥ 128 channels); there the whole convolution was 1.3–1.8× faster on one
machine and up to 1.7× on an AVX-512 one (``benchmarks/RESULTS.md``, "3×3 convolutions"). Elsewhere (narrow or low-resolution layers, other
kernels, half precision, and on every non-CPU platform, whose own libraries pick their algorithms) it is XLA's
convolution. Winograd changes float32 results by round-off (~2e-6 relative to the largest output), well inside the
1e-4 parity with diffusers.

The transforms (Lavin & Gray 2016, F(2, 3)):

    Y = Aᵀ [ (G g Gᵀ) ⊙ (Bᵀ d B) ] A,   Bᵀ = [[1,0,-1,0],[0,1,1,0],[0,-1,1,0],[0,1,0,-1]],
    G = [[1,0,0],[½,½,½],[½,-½,½],[0,0,1]],   Aᵀ = [[1,1,1,0],[0,1,-1,-1]],

for the cross-correlation that deep-learning "convolution" is (``y_i = Σ_k d_{i+k} g_k``).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from posealign_jax._types import Array, Float

__all__ = ["WINOGRAD_COLLECTION", "Conv2d", "conv2d", "prepares_winograd", "winograd_conv3x3", "winograd_plan", "winograd_weights"]

_G = np.array([[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]], np.float32)
_GG = np.kron(_G, _G)  # (16, 9): U[4a + b] = Σ_kl G[a, k] G[b, l] g[3k + l]

# Where Winograd pays on XLA:CPU (tuned on one core: benchmarks/RESULTS.md, "3×3 convolutions"; the bands below
# were re-tuned on an AVX-512 machine): both channel
# counts at least _MIN_CHANNELS and at least _MIN_TILES 2×2 output tiles in the batch — or only _MIN_TILES_WIDE for
# layers with at least _WIDE channels each and at most _SMALL_WEIGHTS weights per tap (IF-XL-like 16² layers; with
# more weights their transform, 16·C·O floats written per call, costs more than the products save). Narrower layers
# with few tiles (8² × 128 at batch 4) win in isolation but not inside a whole forward (prior64 1.05× slower), so
# they stay on XLA's convolution. The channel floor also keeps the shipped tiny priors (≤ 96 channels) on XLA's
# convolution, so their results do not depend on this path.
_MIN_CHANNELS = 128
_MIN_TILES = 256
_MIN_TILES_WIDE = 64
_WIDE = 512
_SMALL_WEIGHTS = 1 << 19
# Row bands bound memory, not cache misses: transformed tiles and products above _MAX_UNBANDED_BYTES are computed in
# bands of tile rows of at most _BAND_BYTES each — unless the transformed weights, which every band reads again, are
# more than half as large as the tiles. Cache-sized bands (6 MiB, the first rule) were slower than one band on every
# layer timed on the AVX-512 machine (IF-I-XL's 64²×704: 915 ms in 16 bands, 616 ms in one, XLA 764 ms; whole
# IF-XL-like forwards 3–16 % slower); bands of ≤ 128 MiB were within noise of one band even at 352 MiB of tiles.
_MAX_UNBANDED_BYTES = 256 << 20
_BAND_BYTES = 128 << 20


@dataclass(frozen=True)
class WinogradPlan:
    """How a convolution of a given shape runs: ``bands`` row bands of ``band_rows`` tile rows each."""

    bands: int
    band_rows: int


def winograd_plan(shape: tuple[int, int, int, int], features: int, kernel: tuple[int, int], dtype) -> WinogradPlan | None:
    """The Winograd plan for a stride-1, same-padded convolution of NHWC ``shape`` to ``features``, or None (XLA's)."""
    b, h, w, c = shape
    if tuple(kernel) != (3, 3) or jnp.dtype(dtype) != jnp.float32 or h % 2 or w % 2:
        return None
    tiles = b * (h // 2) * (w // 2)
    wide = min(c, features) >= _WIDE and c * features <= _SMALL_WEIGHTS
    min_tiles = _MIN_TILES_WIDE if wide else _MIN_TILES
    if min(c, features) < _MIN_CHANNELS or tiles < min_tiles:
        return None
    rows = h // 2
    row_bytes = 16 * b * (w // 2) * (c + features) * 4
    weight_bytes = 16 * c * features * 4
    if rows * row_bytes <= _MAX_UNBANDED_BYTES or 2 * weight_bytes > rows * row_bytes:
        return WinogradPlan(bands=1, band_rows=rows)
    return banded_plan(rows, row_bytes, _BAND_BYTES)


#: The plan rule ``conv2d`` reads when it is traced: ``[winograd_plan]`` unless :func:`plan_rule` swaps it.
_RULE = [winograd_plan]


@contextlib.contextmanager
def plan_rule(rule):
    """Within the block, ``conv2d`` plans with ``rule(shape, features, kernel, dtype) -> WinogradPlan | None`` (None:
    XLA's convolution) instead of :func:`winograd_plan`; read at trace time, so it applies to functions traced inside
    the block (benchmarks compare plans this way)."""
    previous = _RULE[0]
    _RULE[0] = rule
    try:
        yield
    finally:
        _RULE[0] = previous


def banded_plan(rows: int, row_bytes: int, band_bytes: int) -> WinogradPlan:
    """The fewest equal bands of ``rows`` tile rows (``row_bytes`` each) with at most ``band_bytes`` per band."""
    band_rows = max([d for d in range(1, rows + 1) if rows % d == 0 and d * row_bytes <= band_bytes], default=1)
    return WinogradPlan(bands=rows // band_rows, band_rows=band_rows)


def _bt(d0, d1, d2, d3):
    """``Bᵀ d`` for the four rows (or columns) of a 4-wide tile."""
    return d0 - d2, d1 + d2, d2 - d1, d1 - d3


def _input_tiles(xp: Float[Array, "B H2 W2 C"], rows: int, cols: int) -> Float[Array, "16 N C"]:
    """``Bᵀ d B`` for every 4×4 input tile (stride 2) of the padded ``xp``, tiles flattened in (B, row, col) order."""
    r = [xp[:, k : k + 2 * rows : 2] for k in range(4)]
    out = []
    for t in _bt(*r):
        out += _bt(*[t[:, :, k : k + 2 * cols : 2] for k in range(4)])
    return jnp.stack(out).reshape(16, -1, xp.shape[-1])


def _output_tiles(m: Float[Array, "16 B R Q O"]) -> Float[Array, "B R2 Q2 O"]:
    """``Aᵀ m A`` for every tile, the 2×2 output tiles interleaved back into an image."""
    m = m.reshape(4, 4, *m.shape[1:])
    r0, r1 = m[0] + m[1] + m[2], m[1] - m[2] - m[3]

    def cols(r):
        return jnp.stack([r[0] + r[1] + r[2], r[1] - r[2] - r[3]], axis=3)  # (B, R, Q, 2, O)

    y = jnp.stack([cols(r0), cols(r1)], axis=2)  # (B, R, 2, Q, 2, O)
    b, rows, _, q, _, o = y.shape
    return y.reshape(b, 2 * rows, 2 * q, o)


def winograd_weights(kernel: Float[Array, "3 3 C O"]) -> Float[Array, "16 C O"]:
    """The transformed weights ``G g Gᵀ`` of every (input, output) channel pair, as 16 (C, O) matrices."""
    c, o = kernel.shape[2:]
    hi = jax.lax.Precision.HIGHEST
    return jnp.dot(jnp.asarray(_GG, kernel.dtype), kernel.reshape(9, c * o), precision=hi).reshape(16, c, o)


def prepares_winograd(kernel_shape: tuple[int, ...], dtype) -> bool:
    """Whether a kernel of this shape and dtype can take the Winograd path at some input size (see ``winograd_plan``)."""
    return (len(kernel_shape) == 4 and tuple(kernel_shape[:2]) == (3, 3) and jnp.dtype(dtype) == jnp.float32
            and min(kernel_shape[2:]) >= _MIN_CHANNELS)


@jax.custom_jvp
def _given_weights(kernel: Float[Array, "3 3 C O"], u: Float[Array, "16 C O"]) -> Float[Array, "16 C O"]:
    """``u``, taken to be ``winograd_weights(kernel)``: the transform is skipped, its derivative is not.

    A ``custom_jvp`` (not ``custom_vjp``), so that derivatives of every order see ``u`` as the kernel's (linear)
    transform: the tangent is ``winograd_weights(dk)``, whose transpose gives the kernel its cotangent; ``u`` itself,
    a cache, gets none.
    """
    return u


@_given_weights.defjvp
def _given_weights_jvp(primals, tangents):
    kernel, u = primals
    dk, _ = tangents
    return _given_weights(kernel, u), winograd_weights(dk)


def winograd_conv3x3(
    x: Float[Array, "B H W C"],
    kernel: Float[Array, "3 3 C O"],
    plan: WinogradPlan,
    weights: Float[Array, "16 C O"] | None = None,
) -> Float[Array, "B H W O"]:
    """Stride-1, zero-padded 3×3 cross-correlation by Winograd F(2×2, 3×3), in ``plan``'s row bands (no bias).

    ``weights``: ``winograd_weights(kernel)`` computed beforehand (a frozen network's), so that the call skips it;
    gradients still reach ``kernel`` as if it had been computed here.
    """
    b, h, w, c = x.shape
    o = kernel.shape[-1]
    hi = jax.lax.Precision.HIGHEST
    u = winograd_weights(kernel) if weights is None else _given_weights(kernel, weights.astype(kernel.dtype))
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    cols = w // 2

    def band(xs: Float[Array, "B R2p W2 C"]) -> Float[Array, "B R2 W O"]:
        rows = (xs.shape[1] - 2) // 2
        v = _input_tiles(xs, rows, cols)
        m = jax.lax.dot_general(v, u, (((2,), (1,)), ((0,), (0,))), precision=hi)  # (16, N, O)
        return _output_tiles(m.reshape(16, b, rows, cols, o))

    if plan.bands == 1:
        return band(xp)
    step = 2 * plan.band_rows

    def one(i):
        return band(jax.lax.dynamic_slice_in_dim(xp, i * step, step + 2, axis=1))

    ys = jax.lax.map(one, jnp.arange(plan.bands))  # (bands, B, step, W, O)
    return jnp.moveaxis(ys, 0, 1).reshape(b, h, w, o)


def conv2d(
    x: Float[Array, "B H W C"], kernel: Float[Array, "k k C O"], winograd: Float[Array, "16 C O"] | None = None
) -> Float[Array, "B H W O"]:
    """Stride-1, same-padded (odd ``k``) convolution, no bias: Winograd on CPU where it pays, else XLA's.

    ``winograd``: the kernel's ``winograd_weights``, computed beforehand (used only where the Winograd path runs).
    """
    kh, kw = kernel.shape[:2]
    assert kh == kw and kh % 2 == 1, f"conv2d takes odd square kernels, got {kernel.shape[:2]}"
    p = (kh - 1) // 2

    def xla(x, kernel):
        return jax.lax.conv_general_dilated(x, kernel, (1, 1), ((p, p), (p, p)),
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"))

    plan = _RULE[0](x.shape, kernel.shape[-1], (kh, kw), jnp.result_type(x, kernel))
    if plan is None:
        return xla(x, kernel)
    if winograd is None:
        return jax.lax.platform_dependent(x, kernel, cpu=lambda x, k: winograd_conv3x3(x, k, plan), default=xla)
    return jax.lax.platform_dependent(
        x, kernel, winograd, cpu=lambda x, k, u: winograd_conv3x3(x, k, plan, u), default=lambda x, k, u: xla(x, k)
    )


#: The variable collection that holds pre-transformed Winograd weights (``UNet.with_winograd_weights``).
WINOGRAD_COLLECTION = "winograd"


class Conv2d(nn.Module):
    """``nn.Conv(features, (k, k), padding=same)`` — the same parameters (``kernel`` k×k×C×O, ``bias``), initialisation
    and results — computed by :func:`conv2d`. If the ``"winograd"`` collection holds this layer's ``u``
    (``winograd_weights(kernel)``), the Winograd path uses it instead of transforming the kernel on every call."""

    features: int
    kernel_size: int

    @nn.compact
    def __call__(self, x: Float[Array, "B H W C"]) -> Float[Array, "B H W O"]:
        k = self.kernel_size
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        dtype = jnp.result_type(x, kernel)
        u = self.get_variable(WINOGRAD_COLLECTION, "u") if self.has_variable(WINOGRAD_COLLECTION, "u") else None
        if u is not None and u.shape != (16, *kernel.shape[2:]):
            raise ValueError(f"{self.name}: pre-transformed Winograd weights of shape {u.shape} do not fit the kernel "
                             f"{kernel.shape}; compute them again from these parameters")
        y = conv2d(x.astype(dtype), kernel.astype(dtype), None if u is None else u.astype(dtype))
        return y + bias.astype(dtype)
