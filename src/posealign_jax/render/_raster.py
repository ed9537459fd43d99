"""Soft rasterisation: a discrete pass (binning faces to pixels) and a differentiable pass.

Per view and pixel p the renderer evaluates, for each candidate face k,
  * ``s_k`` — the signed distance in pixels from p to the projected triangle (positive inside);
  * the coverage ``D_k = max(0, (sigmoid(s_k/σ) − ε) / (1 − ε))``, which is exactly zero beyond the blur
    radius ``r = σ · log((1 − ε)/ε)``, so the candidates of a pixel are the faces within ``r`` of it;
  * the perspective-correct depth ``z_k`` of the triangle's plane at p (barycentrics clipped to the
    triangle outside it), and its shading ``c_k``.
Aggregation (SoftRas's depth softmax, blended with the background by coverage):
  ``w_k ∝ D_k exp(−z_k/γ)`` normalised over the candidates, ``alpha = 1 − Π_k (1 − D_k)``,
  ``rgb = alpha · Σ_k w_k c_k + (1 − alpha) · background``, ``depth = Σ_k w_k z_k``.
The faces of a pixel are found under ``stop_gradient``: faces are binned to the pixels of their
blur-expanded bounding boxes in one fixed-capacity (face, pixel) pair buffer with an overflow flag.
Two selections (``RasterSettings.selection``):
  * ``"exact"`` (default; :func:`bin_pairs`, :func:`shade_pairs`): every pair within the blur radius is
    evaluated once and aggregated per pixel by segment sums, so image and gradient equal the all-faces
    renderer's, with work proportional to the pairs and no sort;
  * ``"top_k"`` (:func:`select_candidates`, :func:`shade_view`): each pixel keeps the K candidates with the
    largest importance (their depth-softmax weight or gradient weight relative to the pixel's largest, or
    their coverage) in a dense (H, W, K) layout, found by one sort of the pairs.
The all-faces reference (:func:`all_faces_view`) evaluates the same formulas over every face.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from .._types import Array, Float, Int
from ._camera import Camera, PointLight, project_points


@dataclasses.dataclass(frozen=True)
class RasterSettings:
    """Static settings of the soft rasteriser (hashable; pass them as a static argument under ``jit``).

    Attributes:
      sigma: sharpness of the sigmoid coverage, in pixels.
      gamma: temperature of the depth softmax, in depth units (the normalised mesh spans [−1, 1]).
      eps: coverage below which a face is cut off; sets the blur radius ``sigma · log((1 − eps)/eps)``.
      selection: "exact" (every face within the blur radius of a pixel) or "top_k" (its K most important).
      faces_per_pixel: K, the candidates kept per pixel by the "top_k" selection.
      pair_capacity: the most (face, pixel) pairs binned per view; None: ``12 · F + 4 · H · W``.
      z_near: faces with a vertex at depth ≤ z_near are not drawn (no near-plane clipping).
    """

    sigma: float = 0.3
    gamma: float = 0.01
    eps: float = 0.05
    faces_per_pixel: int = 32
    pair_capacity: int | None = None
    z_near: float = 1e-2
    selection: str = "exact"

    def __post_init__(self):
        if not self.sigma > 0 or not self.gamma > 0:
            raise ValueError(f"RasterSettings: sigma and gamma must be positive, got sigma={self.sigma}, gamma={self.gamma}")
        if not 0 < self.eps < 0.5:
            raise ValueError(f"RasterSettings: eps must lie in (0, 0.5), got {self.eps}")
        if self.faces_per_pixel < 1:
            raise ValueError(f"RasterSettings: faces_per_pixel must be >= 1, got {self.faces_per_pixel}")
        if self.pair_capacity is not None and self.pair_capacity < 1:
            raise ValueError(f"RasterSettings: pair_capacity must be >= 1 or None, got {self.pair_capacity}")
        if not self.z_near > 0:
            raise ValueError(f"RasterSettings: z_near must be positive, got {self.z_near}")
        if self.selection not in ("exact", "top_k"):
            raise ValueError(f"RasterSettings: selection must be 'exact' or 'top_k', got {self.selection!r}")

    @property
    def blur_radius(self) -> float:
        """Distance in pixels beyond which a face's coverage is exactly zero."""
        return self.sigma * math.log((1.0 - self.eps) / self.eps)

    def pairs(self, n_faces: int, resolution: tuple[int, int]) -> int:
        """The (face, pixel) pair capacity used for ``n_faces`` faces at ``resolution``."""
        if self.pair_capacity is not None:
            return self.pair_capacity
        H, W = resolution
        return 12 * n_faces + 4 * H * W


# ----------------------------------------------------------------------------------------------
# Triangle terms shared by both passes


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _segment_d2(p, a, e):
    """Squared distance from points p to segments a + t e, t in [0, 1] (zero-length segments allowed)."""
    den = jnp.sum(e * e, axis=-1)
    ok = den > 0
    t = jnp.where(ok, jnp.sum((p - a) * e, axis=-1) / jnp.where(ok, den, 1.0), 0.0)
    t = jnp.clip(t, 0.0, 1.0)
    d = p - (a + t[..., None] * e)
    return jnp.sum(d * d, axis=-1)


def _safe_sqrt(x):
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def triangle_terms(
    p: Float[Array, "*b 2"], tri: Float[Array, "*b 3 2"], tz: Float[Array, "*b 3"]
) -> tuple[Float[Array, "*b"], Float[Array, "*b 3"], Float[Array, "*b"]]:
    """Signed distance (px, + inside), perspective-correct clipped barycentrics and depth at pixels p.

    Inputs broadcast against each other. Both orientations count as inside (no culling); zero-area
    triangles have no inside and use their edges' distance, with equal barycentrics.
    """
    v0, v1, v2 = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    e0, e1, e2 = v1 - v0, v2 - v1, v0 - v2
    area2 = _cross2(e0, v2 - v0)
    b0 = _cross2(e1, p - v1)
    b1 = _cross2(e2, p - v2)
    b2 = _cross2(e0, p - v0)
    pos = (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
    neg = (b0 <= 0) & (b1 <= 0) & (b2 <= 0)
    inside = jnp.where(area2 > 0, pos, (area2 < 0) & neg)
    d2 = jnp.minimum(jnp.minimum(_segment_d2(p, v0, e0), _segment_d2(p, v1, e1)), _segment_d2(p, v2, e2))
    dist = _safe_sqrt(d2)
    s = jnp.where(inside, dist, -dist)
    ok = jnp.abs(area2) > 1e-12
    lam = jnp.stack([b0, b1, b2], axis=-1) / jnp.where(ok, area2, 1.0)[..., None]
    lam = jnp.where(ok[..., None], jnp.clip(lam, 0.0, 1.0), 1.0 / 3.0)
    lam_sum = jnp.sum(lam, axis=-1, keepdims=True)
    lam = lam / jnp.where(lam_sum > 0, lam_sum, 1.0)
    q = lam / tz  # tz > z_near > 0 for drawable faces; placeholders elsewhere are finite and positive
    q_sum = jnp.sum(q, axis=-1, keepdims=True)
    depth = 1.0 / q_sum[..., 0]
    return s, q / q_sum, depth


def coverage(s: Float[Array, "..."], *, sigma: float, eps: float) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """Compact-support sigmoid coverage ``D`` of signed distances ``s`` (px) and ``1 − D`` computed stably."""
    x = s / sigma
    D = jnp.maximum(0.0, (jax.nn.sigmoid(x) - eps) / (1.0 - eps))
    T = jnp.minimum(1.0, jax.nn.sigmoid(-x) / (1.0 - eps))
    return D, T


# ----------------------------------------------------------------------------------------------
# Discrete pass


def _face_forms(tri: Float[Array, "F 3 2"], tz: Float[Array, "F 3"]) -> Float[Array, "F 27"]:
    """Per-face affine forms in pixel coordinates for the discrete pass (no gradient needed).

    Columns: for each edge i (v_i → v_i+1) its left unit normal n (2) and offset (line distance
    ``n·p + o``), unit tangent t (2) and offset (``t·p + o`` runs from 0 to the length L over the edge),
    L; then the orientation sign, the affine form of 1/depth (3) and 1/depth's range over the face (2).
    A zero-length edge gets an arbitrary unit tangent, so its distance is the distance to its point.
    """
    v = tri
    e = jnp.roll(v, -1, axis=1) - v
    L = jnp.sqrt(jnp.sum(e * e, axis=-1))
    tang = jnp.where((L > 0)[..., None], e / jnp.where(L > 0, L, 1.0)[..., None], jnp.array([1.0, 0.0], v.dtype))
    nrm = jnp.stack([-tang[..., 1], tang[..., 0]], axis=-1)
    n_off = -jnp.sum(nrm * v, axis=-1)
    t_off = -jnp.sum(tang * v, axis=-1)
    area2 = _cross2(e[:, 0], v[:, 2] - v[:, 0])
    orient = jnp.sign(area2)
    ok = jnp.abs(area2) > 1e-12
    inv_z = 1.0 / tz
    # lambda_i(p) = cross(e_{i+1}, p - v_{i+1}) / area2 is affine in p; 1/z(p) = sum_i lambda_i(p) / z_i.
    e_next = jnp.roll(e, -1, axis=1)
    v_next = jnp.roll(v, -1, axis=1)
    a = jnp.where(ok, 1.0, 0.0)[:, None] * inv_z / jnp.where(ok, area2, 1.0)[:, None]
    gx = jnp.sum(a * -e_next[..., 1], axis=-1)
    gy = jnp.sum(a * e_next[..., 0], axis=-1)
    g0 = jnp.sum(a * (e_next[..., 1] * v_next[..., 0] - e_next[..., 0] * v_next[..., 1]), axis=-1)
    g0 = jnp.where(ok, g0, jnp.mean(inv_z, axis=-1))
    cols = [nrm[..., 0], nrm[..., 1], n_off, tang[..., 0], tang[..., 1], t_off, L]  # each (F, 3)
    per_edge = jnp.stack(cols, axis=-1).reshape(tri.shape[0], 21)
    rest = jnp.stack([orient, gx, gy, g0, jnp.min(inv_z, -1), jnp.max(inv_z, -1)], axis=-1)
    return jnp.concatenate([per_edge, rest], axis=-1)


def _form_terms(p: Float[Array, "*b 2"], f: Float[Array, "*b 27"]) -> tuple[Float[Array, "*b"], Float[Array, "*b"]]:
    """Signed distance (px) and depth (1/depth clamped to the face's range) from :func:`_face_forms`."""
    px, py = p[..., 0], p[..., 1]
    d2 = None
    lds = []
    for i in range(3):
        nx, ny, no, tx, ty, to, L = (f[..., 7 * i + k] for k in range(7))
        ld = nx * px + ny * py + no
        al = tx * px + ty * py + to
        ex = jnp.maximum(jnp.maximum(-al, al - L), 0.0)
        di = ld * ld + ex * ex
        d2 = di if d2 is None else jnp.minimum(d2, di)
        lds.append(ld)
    orient = f[..., 21]
    pos = (lds[0] >= 0) & (lds[1] >= 0) & (lds[2] >= 0)
    neg = (lds[0] <= 0) & (lds[1] <= 0) & (lds[2] <= 0)
    inside = ((orient > 0) & pos) | ((orient < 0) & neg)
    dist = jnp.sqrt(d2)
    inv_z = jnp.clip(f[..., 22] * px + f[..., 23] * py + f[..., 24], f[..., 25], f[..., 26])
    return jnp.where(inside, dist, -dist), 1.0 / inv_z


def _bin(V, F, camera, *, resolution: tuple[int, int], settings: RasterSettings, distances: bool = True):
    """Binning for one camera (under stop_gradient): every face paired with each pixel of its blur-expanded box.

    Returns, per slot of the ``pair_capacity`` buffer: the face, pixel row and column, signed distance s and
    depth at the pixel centre, whether the slot holds a pair within the blur radius (``ok``), and the number of
    pairs the view needs (``total``; the buffer overflowed where ``total > pair_capacity``). With
    ``distances=False``, s and the depth are None and ``ok`` only says that the slot holds a pair.
    """
    V = lax.stop_gradient(V)
    H, W = resolution
    P = settings.pairs(F.shape[0], resolution)
    r = settings.blur_radius
    xy, z, front = project_points(camera, V, resolution=resolution, z_near=settings.z_near)
    tri = xy[F]
    tz = jnp.where(front[F], z[F], 1.0)
    drawable = jnp.all(front[F], axis=-1)

    lim = jnp.array([W - 1, H - 1], tri.dtype)
    lo = jnp.ceil(jnp.min(tri, axis=1) - r - 0.5)
    hi = jnp.floor(jnp.max(tri, axis=1) + r - 0.5)
    touches = drawable & jnp.all((hi >= 0) & (lo <= lim) & (hi >= lo), axis=-1)
    lo = jnp.clip(lo, 0, lim).astype(jnp.int32)
    hi = jnp.clip(hi, 0, lim).astype(jnp.int32)
    n_x = hi[:, 0] - lo[:, 0] + 1
    n_pairs = jnp.where(touches, n_x * (hi[:, 1] - lo[:, 1] + 1), 0)
    ends = jnp.cumsum(n_pairs)
    total = ends[-1]
    slot = jnp.arange(P, dtype=jnp.int32)
    face = jnp.minimum(jnp.searchsorted(ends, slot, side="right"), F.shape[0] - 1).astype(jnp.int32)
    local = slot - (ends[face] - n_pairs[face])
    nx_f = jnp.maximum(n_x[face], 1)
    row = lo[face, 1] + local // nx_f
    col = lo[face, 0] + local % nx_f
    if not distances:
        return face, row, col, None, None, slot < total, total
    p = jnp.stack([col, row], axis=-1).astype(tri.dtype) + 0.5
    s, zp = _form_terms(p, _face_forms(tri, tz)[face])
    ok = (slot < total) & (s > -r)
    return face, row, col, s, zp, ok, total


def bin_pairs(
    V: Float[Array, "V 3"],
    F: Int[Array, "F 3"],
    camera: Camera,
    *,
    resolution: tuple[int, int],
    settings: RasterSettings,
) -> tuple[Int[Array, "P"], Int[Array, "P"], Array, Int[Array, ""]]:
    """Discrete pass of the exact selection for one camera: every (face, pixel-in-its-blur-expanded-box) pair.

    Returns the pairs' faces and pixels (``row * W + col``; ``H * W`` marks an unused slot), whether the pair
    buffer overflowed and the number of pairs the view needs. There is no per-pixel limit and no sort: the
    differentiable pass (:func:`shade_pairs`) evaluates every pair once, drops those beyond the blur radius
    (D = 0) and aggregates the rest, so the image and its gradient are those of the all-faces renderer.
    """
    H, W = resolution
    face, row, col, _, _, ok, total = _bin(V, F, camera, resolution=resolution, settings=settings, distances=False)
    pix = jnp.where(ok, row * W + col, H * W)
    overflow = total > settings.pairs(F.shape[0], resolution)
    return face, pix, overflow, total


def select_candidates(
    V: Float[Array, "V 3"],
    F: Int[Array, "F 3"],
    camera: Camera,
    *,
    resolution: tuple[int, int],
    settings: RasterSettings,
) -> tuple[Int[Array, "H W K"], Array, Int[Array, ""], Int[Array, ""]]:
    """Discrete pass of the top-K selection for one camera: the K candidate face ids per pixel (−1: none).

    The pairs of :func:`_bin` farther than the blur radius (D = 0) are discarded, and one sort by
    (pixel, −importance, depth) leaves every pixel's candidates in a contiguous run, of which the first K
    are kept. The importance is ``max(w_k / max_j w_j, w'_k / max_j w'_j, D_k)`` with
    ``w_k = D_k exp(−z_k/γ)`` and ``w'_k = D'_k exp(−z_k/γ)`` (D' = dD/ds): the face's depth-softmax weight,
    or the weight of its gradient, relative to the pixel's largest, or its coverage.

    Returns the candidates, whether the pair buffer overflowed (faces were not considered), the most
    faces within the blur radius of one pixel (all of them are kept when it is ≤ K) and the number of
    pairs the view needs (what ``pair_capacity`` must hold).
    """
    H, W = resolution
    K = settings.faces_per_pixel
    P = settings.pairs(F.shape[0], resolution)
    sigma, eps, gamma = settings.sigma, settings.eps, settings.gamma
    face, row, col, s, zp, ok, total = _bin(V, F, camera, resolution=resolution, settings=settings)
    D, _ = coverage(s, sigma=sigma, eps=eps)
    logD = jnp.log(jnp.where(ok, D, 1.0))
    # d D / d s = sigmoid(x) sigmoid(-x) / (sigma (1 - eps)): what a face's weight contributes to gradients
    x = s / sigma
    logdD = jax.nn.log_sigmoid(x) + jax.nn.log_sigmoid(-x)
    n_pix = H * W
    pix = jnp.where(ok, row * W + col, n_pix)

    def relative(logv):
        top = jax.ops.segment_max(jnp.where(ok, logv, -jnp.inf), pix, num_segments=n_pix + 1)[pix]
        return logv - jnp.where(jnp.isfinite(top), top, 0.0)

    score = jnp.maximum(jnp.maximum(relative(logD - zp / gamma), relative(logdD - zp / gamma)), logD)
    score = jnp.where(ok, score, 0.0)
    # ties (e.g. several fully covering layers, all with D = 1) go to the nearest face
    pix, _, _, face = lax.sort((pix, -score, zp, face), num_keys=3)
    bounds = jnp.searchsorted(pix, jnp.arange(n_pix + 1, dtype=jnp.int32), side="left").astype(jnp.int32)
    start, count = bounds[:-1], bounds[1:] - bounds[:-1]
    k = jnp.arange(K, dtype=jnp.int32)
    cand = jnp.where(k[None, :] < count[:, None], face[jnp.minimum(start[:, None] + k[None, :], P - 1)], -1)
    overflow = total > P
    return cand.reshape(H, W, K), overflow, jnp.max(count), total


# ----------------------------------------------------------------------------------------------
# Differentiable pass


def vertex_normals(V: Float[Array, "V 3"], F: Int[Array, "F 3"]) -> Float[Array, "V 3"]:
    """Area-weighted unit vertex normals (zero for vertices of zero-area faces only)."""
    fn = jnp.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N = jnp.zeros_like(V).at[F.reshape(-1)].add(jnp.repeat(fn, 3, axis=0))
    n2 = jnp.sum(N * N, axis=-1, keepdims=True)
    ok = n2 > 0
    return jnp.where(ok, N / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


def _unit(v):
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    ok = n2 > 0
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


@dataclasses.dataclass(frozen=True)
class ShadeSettings:
    """Static shading options: grey Lambertian ``albedo``; interpolated vertex normals or flat ones."""

    albedo: float = 0.5
    smooth_normals: bool = True


def pixel_values(
    p: Float[Array, "P 1 2"],
    tri: Float[Array, "P K 3 2"],
    tz: Float[Array, "P K 3"],
    tw: Float[Array, "P K 3 3"],
    tn: Float[Array, "P K 3 3"],
    has: Array,
    bg: Float[Array, "P 3"],
    camera: Camera,
    light: PointLight,
    *,
    raster: RasterSettings,
    shade: ShadeSettings,
):
    """Aggregate the candidate faces of each pixel: rgb (P, 3), alpha, depth (P,), normals (P, 3), argmax (P,).

    Leading axes of the face inputs may be 1 (broadcast over pixels), as in the all-faces reference.
    """
    s, lam, zp = triangle_terms(p, tri, tz)
    D, T = coverage(s, sigma=raster.sigma, eps=raster.eps)
    has = has & (D > 0)
    D = jnp.where(has, D, 0.0)
    T = jnp.where(has, T, 1.0)
    pw = jnp.sum(lam[..., None] * tw, axis=-2)  # world point on each face's plane
    fn = jnp.cross(tw[..., 1, :] - tw[..., 0, :], tw[..., 2, :] - tw[..., 0, :])
    flip = jnp.where(jnp.sum(fn * (camera.eye - tw[..., 0, :]), axis=-1) >= 0, 1.0, -1.0)
    n = _unit(jnp.sum(lam[..., None] * tn, axis=-2)) if shade.smooth_normals else _unit(fn)
    n = n * flip[..., None]
    to_light = light.position - pw
    d2 = jnp.sum(to_light * to_light, axis=-1)
    cos = jnp.maximum(0.0, jnp.sum(n * _unit(to_light), axis=-1))
    radiance = light.intensity * cos / jnp.where(d2 > 0, d2, 1.0)
    colour = shade.albedo * jnp.minimum(1.0, radiance)

    zmin = lax.stop_gradient(jnp.min(jnp.where(has, zp, jnp.inf), axis=-1, keepdims=True))
    zmin = jnp.where(jnp.isfinite(zmin), zmin, 0.0)
    w = jnp.where(has, D * jnp.exp(-jnp.where(has, zp - zmin, 0.0) / raster.gamma), 0.0)
    Z = jnp.sum(w, axis=-1, keepdims=True)
    w = w / jnp.where(Z > 0, Z, 1.0)
    alpha = 1.0 - jnp.prod(T, axis=-1)
    face_rgb = jnp.sum(w * colour, axis=-1)
    rgb = alpha[..., None] * face_rgb[..., None] + (1.0 - alpha[..., None]) * bg
    depth = jnp.sum(w * zp, axis=-1)
    normals = jnp.sum(w[..., None] * n, axis=-2)
    best = jnp.where(jnp.any(has, axis=-1), jnp.argmax(w, axis=-1), -1)
    return rgb, alpha, depth, normals, best


def shade_view(
    V: Float[Array, "V 3"],
    Vn: Float[Array, "V 3"],
    F: Int[Array, "F 3"],
    camera: Camera,
    light: PointLight,
    cand: Int[Array, "H W K"],
    bg: Float[Array, "H W 3"],
    *,
    resolution: tuple[int, int],
    raster: RasterSettings,
    shade: ShadeSettings,
):
    """Differentiable pass for one camera over its K candidates per pixel; returns per-pixel outputs."""
    H, W = resolution
    xy, z, front = project_points(camera, V, resolution=resolution, z_near=raster.z_near)
    z = jnp.where(front, z, 1.0)
    K = cand.shape[-1]
    c = cand.reshape(H * W, K)
    has = c >= 0
    fv = F[jnp.maximum(c, 0)]  # (P, K, 3)
    jj, ii = jnp.meshgrid(jnp.arange(W), jnp.arange(H))
    p = (jnp.stack([jj, ii], axis=-1).reshape(H * W, 1, 2) + 0.5).astype(xy.dtype)
    rgb, alpha, depth, normals, best = pixel_values(
        p, xy[fv], z[fv], V[fv], Vn[fv], has, bg.reshape(H * W, 3), camera, light, raster=raster, shade=shade
    )
    face_ids = jnp.where(best >= 0, jnp.take_along_axis(c, jnp.maximum(best, 0)[:, None], axis=-1)[:, 0], -1)
    return (
        rgb.reshape(H, W, 3),
        alpha.reshape(H, W),
        depth.reshape(H, W),
        normals.reshape(H, W, 3),
        face_ids.reshape(H, W),
    )


def _face_columns(V, Vn, F, camera, *, resolution, raster: RasterSettings, shade: ShadeSettings) -> tuple[Array, ...]:
    """Per-face inputs of the pair pass for one camera, as separate (F,) columns (differentiable in V).

    Columns: the corners' pixel x, y (6), their depths (3), their world positions (9), and the shading
    normals flipped towards the camera: the corners' vertex normals (9), or the face's unit normal (3).
    """
    xy, z, front = project_points(camera, V, resolution=resolution, z_near=raster.z_near)
    z = jnp.where(front, z, 1.0)
    tw = V[F]
    fn = jnp.cross(tw[:, 1] - tw[:, 0], tw[:, 2] - tw[:, 0])
    flip = lax.stop_gradient(jnp.where(jnp.sum(fn * (camera.eye - tw[:, 0]), axis=-1) >= 0, 1.0, -1.0))
    if shade.smooth_normals:
        tn = Vn[F] * flip[:, None, None]
        normals = [tn[:, i, k] for i in range(3) for k in range(3)]
    else:
        fu = _unit(fn) * flip[:, None]
        normals = [fu[:, k] for k in range(3)]
    tri, tz = xy[F], z[F]
    return tuple(
        [tri[:, i, k] for i in range(3) for k in range(2)]
        + [tz[:, i] for i in range(3)]
        + [tw[:, i, k] for i in range(3) for k in range(3)]
        + normals
    )


@jax.custom_vjp
def _gather_columns(columns: tuple[Array, ...], index: Int[Array, "P"]) -> tuple[Array, ...]:
    """``tuple(c[index] for c in columns)``; the backward pass scatter-adds each cotangent into its column."""
    return tuple(c[index] for c in columns)


def _gather_columns_fwd(columns, index):
    return _gather_columns(columns, index), (index, columns[0].shape[0])


def _gather_columns_bwd(res, cotangents):
    index, n = res
    sums = tuple(jax.ops.segment_sum(g, index, num_segments=n) for g in cotangents)
    return sums, None


_gather_columns.defvjp(_gather_columns_fwd, _gather_columns_bwd)


@jax.custom_vjp
def _materialize(xs: tuple[Array, ...], token: Int[Array, ""]) -> tuple[Array, ...]:
    """The identity on a tuple of arrays, whose cotangents the backward pass writes to memory.

    Without it XLA:CPU fuses the whole backward pass of the per-pair formulas into the cotangent of each of
    the 28 gathered face columns, recomputing the shared terms in every one (several times the work). A
    conditional is a fusion boundary that XLA keeps, so its operands are computed once. Both branches are the
    identity; the predicate ``token >= 0`` only has to be data-dependent, so that it is not folded away, and
    unbatched, so that a ``vmap`` (over prompts) keeps the conditional instead of turning it into a select:
    ``token`` is an entry of the face array, which a vmap over prompts shares.
    """
    return xs


def _materialize_fwd(xs, token):
    return xs, token


def _materialize_bwd(token, g):
    g = tuple(g)
    return lax.cond(token >= 0, lambda t: t, lambda t: tuple(x + 0 for x in t), g), None


_materialize.defvjp(_materialize_fwd, _materialize_bwd)


def _pair_terms(px, py, x0, y0, x1, y1, x2, y2, z0, z1, z2, token):
    """:func:`triangle_terms` on separate component arrays: s (px), the perspective-correct barycentrics, depth."""
    e0x, e0y, e1x, e1y, e2x, e2y = x1 - x0, y1 - y0, x2 - x1, y2 - y1, x0 - x2, y0 - y2
    area2 = e0x * (y2 - y0) - e0y * (x2 - x0)
    b0 = e1x * (py - y1) - e1y * (px - x1)
    b1 = e2x * (py - y2) - e2y * (px - x2)
    b2 = e0x * (py - y0) - e0y * (px - x0)
    area2, b0, b1, b2 = _materialize((area2, b0, b1, b2), token)
    pos = (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
    neg = (b0 <= 0) & (b1 <= 0) & (b2 <= 0)
    inside = jnp.where(area2 > 0, pos, (area2 < 0) & neg)

    def segment_d2(ax, ay, ex, ey):
        den = ex * ex + ey * ey
        ok = den > 0
        t = jnp.clip(jnp.where(ok, ((px - ax) * ex + (py - ay) * ey) / jnp.where(ok, den, 1.0), 0.0), 0.0, 1.0)
        dx, dy = px - (ax + t * ex), py - (ay + t * ey)
        return dx * dx + dy * dy

    d2 = jnp.minimum(segment_d2(x0, y0, e0x, e0y), segment_d2(x1, y1, e1x, e1y))
    d2 = jnp.minimum(d2, segment_d2(x2, y2, e2x, e2y))
    dist = _safe_sqrt(d2)
    s = jnp.where(inside, dist, -dist)
    ok = jnp.abs(area2) > 1e-12
    a = jnp.where(ok, area2, 1.0)
    lam = [jnp.where(ok, jnp.clip(b / a, 0.0, 1.0), 1.0 / 3.0) for b in (b0, b1, b2)]
    lam_sum = lam[0] + lam[1] + lam[2]
    lam_sum = jnp.where(lam_sum > 0, lam_sum, 1.0)
    q = [l / lam_sum / zi for l, zi in zip(lam, (z0, z1, z2))]
    q_sum = q[0] + q[1] + q[2]
    s, l0, l1, l2, z = _materialize((s, q[0] / q_sum, q[1] / q_sum, q[2] / q_sum, 1.0 / q_sum), token)
    return s, [l0, l1, l2], z


def _pair_values(
    px, py, c: tuple[Array, ...], light: PointLight, token, *, raster: RasterSettings, shade: ShadeSettings
):
    """The per-(face, pixel) terms of the aggregation, on arrays that broadcast against each other.

    ``px, py``: pixel centres; ``c``: the face columns of :func:`_face_columns` (gathered per pair, or all
    faces); ``token``: an int32 scalar of the face array (see :func:`_materialize`). Returns the coverage D,
    ``log T = log min(1, sigmoid(−s/σ) / (1 − ε))`` (finite where T underflows), the depth, the shaded colour
    and the unit shading normal (3 arrays).
    """
    x0, y0, x1, y1, x2, y2, z0, z1, z2 = c[:9]
    tw, tn = c[9:18], c[18:]
    s, lam, zp = _pair_terms(px, py, x0, y0, x1, y1, x2, y2, z0, z1, z2, token)
    x = s / raster.sigma
    D = jnp.maximum(0.0, (jax.nn.sigmoid(x) - raster.eps) / (1.0 - raster.eps))
    log_t = jnp.minimum(0.0, jax.nn.log_sigmoid(-x) - math.log1p(-raster.eps))
    pw = [lam[0] * tw[k] + lam[1] * tw[3 + k] + lam[2] * tw[6 + k] for k in range(3)]
    n = [lam[0] * tn[k] + lam[1] * tn[3 + k] + lam[2] * tn[6 + k] for k in range(3)] if shade.smooth_normals else list(tn)
    pw = list(_materialize(tuple(pw), token))
    n = list(_materialize(tuple(n), token))
    n2 = n[0] * n[0] + n[1] * n[1] + n[2] * n[2]
    ok_n = n2 > 0
    inv_n = jnp.where(ok_n, 1.0 / jnp.sqrt(jnp.where(ok_n, n2, 1.0)), 0.0)
    n = [v * inv_n for v in n]
    to_light = [light.position[k] - pw[k] for k in range(3)]
    d2 = to_light[0] * to_light[0] + to_light[1] * to_light[1] + to_light[2] * to_light[2]
    ok_l = d2 > 0
    inv_l = jnp.where(ok_l, 1.0 / jnp.sqrt(jnp.where(ok_l, d2, 1.0)), 0.0)
    cos = jnp.maximum(0.0, (n[0] * to_light[0] + n[1] * to_light[1] + n[2] * to_light[2]) * inv_l)
    radiance = light.intensity * cos / jnp.where(ok_l, d2, 1.0)
    colour = shade.albedo * jnp.minimum(1.0, radiance)
    return D, log_t, zp, colour, n


def shade_pairs(
    V: Float[Array, "V 3"],
    Vn: Float[Array, "V 3"],
    F: Int[Array, "F 3"],
    camera: Camera,
    light: PointLight,
    face: Int[Array, "P"],
    pix: Int[Array, "P"],
    bg: Float[Array, "H W 3"],
    *,
    resolution: tuple[int, int],
    raster: RasterSettings,
    shade: ShadeSettings,
):
    """Differentiable pass for one camera over the (face, pixel) pairs of :func:`bin_pairs`.

    The same formulas as :func:`pixel_values`, evaluated once per pair on separate component arrays, and
    aggregated per pixel by segment sums (``alpha = 1 − exp(Σ log T)``). Returns the per-pixel outputs and
    the most faces within the blur radius of one pixel.
    """
    H, W = resolution
    n_pix = H * W
    dt = V.dtype
    columns = _face_columns(V, Vn, F, camera, resolution=resolution, raster=raster, shade=shade)
    px = (pix % W).astype(dt) + 0.5
    py = (pix // W).astype(dt) + 0.5
    D, log_t, zp, colour, n = _pair_values(px, py, _gather_columns(columns, face), light, F[0, 0], raster=raster, shade=shade)
    has = (pix < n_pix) & (D > 0)
    seg = jnp.where(has, pix, n_pix)
    log_t = jnp.where(has, log_t, 0.0)

    segments = partial(jax.ops.segment_sum, segment_ids=seg, num_segments=n_pix + 1)
    zmin = lax.stop_gradient(jax.ops.segment_min(jnp.where(has, zp, jnp.inf), seg, num_segments=n_pix + 1))
    zmin = jnp.where(jnp.isfinite(zmin), zmin, 0.0)
    w = jnp.where(has, D * jnp.exp(-jnp.where(has, zp - zmin[seg], 0.0) / raster.gamma), 0.0)
    Z = segments(w)[:n_pix]
    inv_z = jnp.where(Z > 0, 1.0 / jnp.where(Z > 0, Z, 1.0), 0.0)
    alpha = 1.0 - jnp.exp(segments(log_t)[:n_pix])
    face_rgb = segments(w * colour)[:n_pix] * inv_z
    rgb = alpha[:, None] * face_rgb[:, None] + (1.0 - alpha[:, None]) * bg.reshape(n_pix, 3)
    depth = segments(w * zp)[:n_pix] * inv_z
    normals = jnp.stack([segments(w * v)[:n_pix] * inv_z for v in n], axis=-1)
    # the face of largest weight; ties go to the lowest face id
    w_sg = lax.stop_gradient(w)
    top = jax.ops.segment_max(w_sg, seg, num_segments=n_pix + 1)
    n_f = F.shape[0]
    best = jax.ops.segment_min(jnp.where(has & (w_sg >= top[seg]), face, n_f), seg, num_segments=n_pix + 1)[:n_pix]
    face_ids = jnp.where(best < n_f, best, -1).astype(jnp.int32)
    count = jax.ops.segment_sum(has.astype(jnp.int32), seg, num_segments=n_pix + 1)[:n_pix]
    return (
        rgb.reshape(H, W, 3),
        alpha.reshape(H, W),
        depth.reshape(H, W),
        normals.reshape(H, W, 3),
        face_ids.reshape(H, W),
        jnp.max(count),
    )


def all_faces_view(
    V: Float[Array, "V 3"],
    Vn: Float[Array, "V 3"],
    F: Int[Array, "F 3"],
    camera: Camera,
    light: PointLight,
    bg: Float[Array, "H W 3"],
    *,
    resolution: tuple[int, int],
    raster: RasterSettings,
    shade: ShadeSettings,
    chunk_pairs: int = 1 << 19,
):
    """The naive reference for one camera: every face is a candidate of every pixel (chunked, checkpointed).

    It evaluates :func:`_pair_values` — the terms :func:`shade_pairs` aggregates — for every (face, pixel) pair and
    reduces them over the faces, so it checks that binning drops nothing.
    """
    H, W = resolution
    n_f = F.shape[0]
    columns = tuple(c[None] for c in _face_columns(V, Vn, F, camera, resolution=resolution, raster=raster, shade=shade))
    xy, z, front = project_points(camera, V, resolution=resolution, z_near=raster.z_near)
    drawable = jnp.all(front[F], axis=-1)[None]
    n_pix = H * W
    B = max(1, min(n_pix, chunk_pairs // n_f))
    n_chunks = -(-n_pix // B)
    pix = jnp.arange(n_chunks * B).reshape(n_chunks, B)
    bgf = jnp.concatenate([bg.reshape(n_pix, 3), jnp.zeros((n_chunks * B - n_pix, 3), bg.dtype)]).reshape(n_chunks, B, 3)

    @jax.checkpoint
    def chunk(args):
        pc, bgc = args
        px = (pc % W).astype(V.dtype)[:, None] + 0.5
        py = (pc // W).astype(V.dtype)[:, None] + 0.5
        D, log_t, zp, colour, n = _pair_values(px, py, columns, light, F[0, 0], raster=raster, shade=shade)
        has = drawable & (D > 0)
        zmin = lax.stop_gradient(jnp.min(jnp.where(has, zp, jnp.inf), axis=-1, keepdims=True))
        zmin = jnp.where(jnp.isfinite(zmin), zmin, 0.0)
        w = jnp.where(has, D * jnp.exp(-jnp.where(has, zp - zmin, 0.0) / raster.gamma), 0.0)
        Z = jnp.sum(w, axis=-1)
        inv_z = jnp.where(Z > 0, 1.0 / jnp.where(Z > 0, Z, 1.0), 0.0)
        alpha = 1.0 - jnp.exp(jnp.sum(jnp.where(has, log_t, 0.0), axis=-1))
        face_rgb = jnp.sum(w * colour, axis=-1) * inv_z
        rgb = alpha[:, None] * face_rgb[:, None] + (1.0 - alpha[:, None]) * bgc
        depth = jnp.sum(w * zp, axis=-1) * inv_z
        normals = jnp.stack([jnp.sum(w * v, axis=-1) * inv_z for v in n], axis=-1)
        best = jnp.where(jnp.any(has, axis=-1), jnp.argmax(lax.stop_gradient(w), axis=-1), -1)
        return rgb, alpha, depth, normals, best

    rgb, alpha, depth, normals, best = lax.map(chunk, (pix, bgf))
    cut = lambda a: a.reshape((n_chunks * B,) + a.shape[2:])[:n_pix].reshape((H, W) + a.shape[2:])  # noqa: E731
    return cut(rgb), cut(alpha), cut(depth), cut(normals), cut(best)
