"""Probe: Winograd F(4×4, 3×3) against the package's F(2×2, 3×3) and XLA's convolution on IF-XL-like layers.

    taskset -c 0 .venv/bin/python benchmarks/probe_winograd_f43.py [N_SHAPES]

F(4, 3) computes a 4×4 output tile from a 6×6 input tile with 36 products (2.25 multiplications per output and
channel pair, against F(2, 3)'s 4 and the direct 9), but transforms 36·C·O weights per call instead of 16·C·O and
has larger round-off (interpolation points 0, ±1, ±2). Prints the median of 7 interleaved calls per path, each
path's error relative to the largest output of XLA's convolution at HIGHEST precision, and the ratios. A
measurement, not a code path of the package (benchmarks/RESULTS.md, "3×3 convolutions").
"""
import time, sys
import numpy as np, jax, jax.numpy as jnp
from posealign_jax.models import WinogradPlan, winograd_conv3x3, winograd_plan

BT = np.array([[4,0,-5,0,1,0],[0,-4,-4,1,1,0],[0,4,-4,-1,1,0],[0,-2,-1,2,1,0],[0,2,-1,-2,1,0],[0,4,0,-5,0,1]], np.float64)
G = np.array([[1/4,0,0],[-1/6,-1/6,-1/6],[-1/6,1/6,-1/6],[1/24,1/12,1/6],[1/24,-1/12,1/6],[0,0,1]], np.float64)
AT = np.array([[1,1,1,1,1,0],[0,1,-1,2,-2,0],[0,1,1,4,4,0],[0,1,-1,8,-8,1]], np.float64)
# 1-D check: y_i = sum_k d_{i+k} g_k
d = np.random.randn(6); g = np.random.randn(3)
y = AT @ ((G @ g) * (BT @ d)); ref = np.array([d[i:i+3] @ g for i in range(4)]); assert np.allclose(y, ref), (y, ref)
GG = np.kron(G, G).astype(np.float32)  # (36, 9)

def comb(mat, xs):
    out = []
    for row in mat:
        acc = None
        for c, x in zip(row, xs):
            if c == 0: continue
            t = x if c == 1 else (-x if c == -1 else c * x)
            acc = t if acc is None else acc + t
        out.append(acc)
    return out

def w43(x, kernel):
    b, h, w, c = x.shape; o = kernel.shape[-1]
    hi = jax.lax.Precision.HIGHEST
    u = jnp.dot(jnp.asarray(GG), kernel.reshape(9, c * o), precision=hi).reshape(36, c, o)
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    R, Q = h // 4, w // 4
    r = [xp[:, k:k + 4 * R:4] for k in range(6)]
    v = []
    for t in comb(BT, r):
        v += comb(BT, [t[:, :, k:k + 4 * Q:4] for k in range(6)])
    v = jnp.stack(v).reshape(36, -1, c)
    m = jax.lax.dot_general(v, u, (((2,), (1,)), ((0,), (0,))), precision=hi).reshape(6, 6, b, R, Q, o)
    rows = comb(AT, [m[i] for i in range(6)])  # 4 x (6, b, R, Q, o)
    ys = []
    for rr in rows:
        ys.append(jnp.stack(comb(AT, [rr[j] for j in range(6)]), axis=3))  # (b,R,Q,4,o)
    y = jnp.stack(ys, axis=2)  # (b, R, 4, Q, 4, o)
    return y.reshape(b, 4 * R, 4 * Q, o)

def xla(x, k):
    return jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))

def w23(x, k):
    plan = winograd_plan(x.shape, k.shape[-1], (3, 3), jnp.float32) or WinogradPlan(1, x.shape[1] // 2)
    return winograd_conv3x3(x, k, plan)

shapes = [(1, 64, 64, 192, 192), (1, 64, 64, 384, 192), (1, 32, 32, 384, 384), (1, 32, 32, 576, 384), (1, 16, 16, 576, 576), (1, 16, 16, 768, 576), (1, 8, 8, 768, 768), (4, 64, 64, 128, 128)]
if len(sys.argv) > 1: shapes = shapes[:int(sys.argv[1])]
rng = np.random.default_rng(0)
for (b, h, w, c, o) in shapes:
    x = jnp.asarray(rng.normal(size=(b, h, w, c)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, c, o)) / np.sqrt(9 * c), jnp.float32)
    fs = {"xla": jax.jit(xla), "w23": jax.jit(w23), "w43": jax.jit(w43)}
    ref = np.asarray(jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                                  precision=jax.lax.Precision.HIGHEST))
    res = {}
    for n, f in fs.items():
        out = np.asarray(f(x, k)); err = np.abs(out - ref).max() / np.abs(ref).max()
        res[n] = [err, []]
    for _ in range(7):
        for n, f in fs.items():
            t = time.perf_counter(); f(x, k).block_until_ready(); res[n][1].append(time.perf_counter() - t)
    med = {n: np.median(v[1]) for n, v in res.items()}
    print((b, h, w, c, o), "  ".join(f"{n}: {1e3*med[n]:.1f} ms (err {v[0]:.1e})" for n, v in res.items()),
          f" w43/w23 {med['w43'] / med['w23']:.2f}  w43/xla {med['w43'] / med['xla']:.2f}", flush=True)
