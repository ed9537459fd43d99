"""Probe: how much of the package's Winograd F(2×2, 3×3) convolution is the weight transform it redoes every call.

    taskset -c 0 .venv/bin/python benchmarks/probe_winograd_hoist.py

Times, interleaved (median of 9), the convolution as the package runs it (weights transformed in the call), the
same with the transformed weights ``G g Gᵀ`` given, and the transform alone, on IF-XL-like layers. A measurement,
not a code path of the package (benchmarks/RESULTS.md, "3×3 convolutions").
"""
import time, numpy as np, jax, jax.numpy as jnp
from posealign_jax.models import WINOGRAD_GG, winograd_conv3x3, winograd_input_tiles, winograd_output_tiles, winograd_plan
hi = jax.lax.Precision.HIGHEST
def w23_pre(x, u):
    b, h, w, c = x.shape; o = u.shape[-1]
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0))); rows, cols = h // 2, w // 2
    v = winograd_input_tiles(xp, rows, cols)
    m = jax.lax.dot_general(v, u, (((2,), (1,)), ((0,), (0,))), precision=hi)
    return winograd_output_tiles(m.reshape(16, b, rows, cols, o))
def tr(k):
    c, o = k.shape[2:]
    return jnp.dot(jnp.asarray(WINOGRAD_GG), k.reshape(9, c * o), precision=hi).reshape(16, c, o)
def w23(x, k):
    return winograd_conv3x3(x, k, winograd_plan(x.shape, k.shape[-1], (3, 3), jnp.float32))
rng = np.random.default_rng(0)
for (b, h, w, c, o) in [(1, 64, 64, 192, 192), (1, 64, 64, 384, 192), (1, 32, 32, 384, 384), (1, 32, 32, 576, 384), (1, 16, 16, 576, 576)]:
    x = jnp.asarray(rng.normal(size=(b, h, w, c)), jnp.float32); k = jnp.asarray(rng.normal(size=(3, 3, c, o)), jnp.float32)
    u = jax.jit(tr)(k)
    f1, f2, f3 = jax.jit(w23), jax.jit(w23_pre), jax.jit(tr)
    f1(x, k); f2(x, u); f3(k)
    t = {1: [], 2: [], 3: []}
    for _ in range(9):
        s = time.perf_counter(); f1(x, k).block_until_ready(); t[1].append(time.perf_counter() - s)
        s = time.perf_counter(); f2(x, u).block_until_ready(); t[2].append(time.perf_counter() - s)
        s = time.perf_counter(); f3(k).block_until_ready(); t[3].append(time.perf_counter() - s)
    m = {i: 1e3 * np.median(v) for i, v in t.items()}
    print((b, h, w, c, o), f"in-call {m[1]:.1f}  pre-transformed {m[2]:.1f}  transform alone {m[3]:.1f} ms  ratio {m[2]/m[1]:.2f}", flush=True)
