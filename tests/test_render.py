"""Renderer: camera conventions and sampling, exactness against a ray cast, gradients, overflow, degeneracies."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import trimesh

from conftest import shared_mesh_paths
from posealign_jax import render as R
from posealign_jax.geometry import load_mesh

SHARP = R.RasterSettings(sigma=1e-3, gamma=1e-4, faces_per_pixel=4)


def icosphere(subdivisions, radius=0.9):
    m = trimesh.creation.icosphere(subdivisions)
    return jnp.asarray(m.vertices * radius, jnp.float32), jnp.asarray(m.faces, jnp.int32)


def cams_from_key(seed, n):
    return R.sample_cameras(jax.random.PRNGKey(seed), n)


def take(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i : i + 1], tree)


# ------------------------------------------------------------------------------------------------
# Exact ray cast (numpy, float64): vectorised Möller–Trumbore over the faces whose projected
# bounding box contains the pixel centre.


def ray_cast(V, F, camera, resolution):
    """Hit mask and depth along the optical axis for every pixel centre of one camera."""
    H, W = resolution
    V = np.asarray(V, np.float64)
    F = np.asarray(F)
    eye = np.asarray(camera.eye, np.float64).reshape(3)
    Rm = np.asarray(camera.rotation, np.float64).reshape(3, 3)
    f = H / (2.0 * float(np.asarray(camera.tan_half_fov).reshape(())))
    pc = (V - eye) @ Rm.T
    z = -pc[:, 2]
    front = z > 1e-9
    x = np.where(front, 0.5 * W + f * pc[:, 0] / np.where(front, z, 1), 0)
    y = np.where(front, 0.5 * H - f * pc[:, 1] / np.where(front, z, 1), 0)
    ok = front[F].all(1)
    lo_x = np.clip(np.ceil(x[F].min(1) - 0.5), 0, W)
    hi_x = np.clip(np.floor(x[F].max(1) - 0.5), -1, W - 1)
    lo_y = np.clip(np.ceil(y[F].min(1) - 0.5), 0, H)
    hi_y = np.clip(np.floor(y[F].max(1) - 0.5), -1, H - 1)
    nx = np.where(ok, np.maximum(hi_x - lo_x + 1, 0), 0).astype(np.int64)
    ny = np.where(ok, np.maximum(hi_y - lo_y + 1, 0), 0).astype(np.int64)
    cnt = nx * ny
    face = np.repeat(np.arange(len(F)), cnt)
    local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    j = (lo_x[face] + local % nx[face]).astype(np.int64)
    i = (lo_y[face] + local // nx[face]).astype(np.int64)
    d_cam = np.stack([(j + 0.5 - 0.5 * W) / f, -(i + 0.5 - 0.5 * H) / f, -np.ones_like(j, float)], -1)
    d = d_cam @ Rm  # world direction with unit forward component
    a, b, c = V[F[face, 0]], V[F[face, 1]], V[F[face, 2]]
    e1, e2 = b - a, c - a
    pv = np.cross(d, e2)
    det = np.sum(e1 * pv, -1)
    good = np.abs(det) > 1e-14
    inv = 1.0 / np.where(good, det, 1.0)
    tv = eye - a
    u = np.sum(tv * pv, -1) * inv
    qv = np.cross(tv, e1)
    v = np.sum(d * qv, -1) * inv
    t = np.sum(e2 * qv, -1) * inv
    hit = good & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    depth = np.full(H * W, np.inf)
    np.minimum.at(depth, (i * W + j)[hit], t[hit])
    depth = depth.reshape(H, W)
    return np.isfinite(depth), depth


@pytest.mark.parametrize("path", shared_mesh_paths(), ids=lambda p: p.name)
def test_sharp_coverage_and_depth_match_ray_cast(path):
    mesh = load_mesh(path)
    V, F = jnp.asarray(mesh.vertices, jnp.float32), jnp.asarray(mesh.faces)
    cams, lights = cams_from_key(7, 8)
    settings = R.plan_capacity(V, F, cams, resolution=128, settings=SHARP, headroom=1.0)
    out = R.render(V, F, cams, resolution=128, lights=lights, settings=settings)
    assert not np.any(out.overflow)
    n_both = n_bad = n_off_edge = 0
    for n in range(8):
        hit, depth = ray_cast(mesh.vertices, mesh.faces, take(cams, n), (128, 128))
        covered = np.asarray(out.alpha[n]) > 0.5
        agree = np.mean(covered == hit)
        assert agree >= 0.99, f"{path.name} view {n}: alpha>0.5 agrees with the ray cast on {agree:.4f} of pixels"
        both = covered & hit
        err = np.where(both, np.abs(np.asarray(out.depth[n], np.float64) - np.where(hit, depth, 0.0)), 0.0)
        bad = err > 1e-3
        # Pixels within the blur radius (here 0.003 px) of an occluding edge take the nearer face's
        # depth; every larger error must sit next to a depth jump of the ray cast.
        d = np.pad(np.where(hit, depth, np.inf), 1, constant_values=np.inf)
        centre = d[1:-1, 1:-1]
        jump = np.zeros_like(hit)
        for nb in (d[:-2, 1:-1], d[2:, 1:-1], d[1:-1, :-2], d[1:-1, 2:]):
            jump |= ~np.isfinite(nb) | (np.abs(nb - centre) > 1e-2)
        assert np.median(err[both]) <= 1e-5
        n_both += both.sum()
        n_bad += bad.sum()
        n_off_edge += (bad & ~jump).sum()
    print(f"{path.name}: depth error > 1e-3 at {n_bad} of {n_both} covered pixels ({n_off_edge} not next to a depth jump)")
    assert n_off_edge == 0 and n_bad <= 1e-3 * n_both, f"{path.name}: depth error > 1e-3 at {n_bad} of {n_both} covered pixels"


# ------------------------------------------------------------------------------------------------
# Cameras


def test_look_at_conventions():
    cam = R.look_at_camera(jnp.array([0.0, 0.0, 3.0]), fov_deg=90.0)
    H, W = 32, 48
    pts = jnp.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.5, 0.0, 0.0], [0.0, 0.0, 2.0]])
    xy, depth, front = R.project_points(cam, pts, resolution=(H, W))
    np.testing.assert_allclose(xy[0], [W / 2, H / 2], atol=1e-5)
    assert xy[1, 1] < H / 2 and abs(xy[1, 0] - W / 2) < 1e-5  # up is towards row 0
    assert xy[2, 0] > W / 2  # +x to the right
    np.testing.assert_allclose(depth, [3.0, 3.0, 3.0, 1.0], atol=1e-6)
    # vertical FOV 90°: a point at 45° above the axis lands on the top edge
    np.testing.assert_allclose(xy[1, 1], H / 2 - (H / 2) * (1.0 / 3.0), atol=1e-4)
    top = R.project_points(cam, jnp.array([[0.0, 3.0, 0.0]]), resolution=(H, W))[0]
    np.testing.assert_allclose(top[0, 1], 0.0, atol=1e-4)
    np.testing.assert_allclose(cam.fov_deg, 90.0, atol=1e-4)
    # straight down is well defined
    down = R.look_at_camera(jnp.array([0.0, 3.0, 0.0]))
    assert np.all(np.isfinite(down.rotation))
    np.testing.assert_allclose(down.rotation @ down.rotation.T, np.eye(3), atol=1e-6)


def test_sample_cameras_distribution():
    cfg = R.CameraConfig(extent=1.2)
    cams, lights = R.sample_cameras(jax.random.PRNGKey(0), 4000, config=cfg)
    again, _ = R.sample_cameras(jax.random.PRNGKey(0), 4000, config=cfg)
    np.testing.assert_array_equal(cams.eye, again.eye)
    eye = np.asarray(cams.eye, np.float64)
    dist = np.linalg.norm(eye, axis=1)
    assert dist.min() >= 2.5 * 1.2 - 1e-4 and dist.max() <= 3.5 * 1.2 + 1e-4
    el = np.degrees(np.arcsin(eye[:, 1] / dist))
    assert el.min() >= -1e-3 and el.max() <= 60.0 + 1e-3
    assert abs(el.mean() - 60.0 / 6.0) < 0.6  # E[60·Beta(1, 5)] = 10°
    az = np.degrees(np.arctan2(eye[:, 0], eye[:, 2])) % 360
    assert np.histogram(az, bins=4, range=(0, 360))[0].min() > 900
    fov = np.asarray(cams.fov_deg)
    assert fov.min() >= 30 - 1e-3 and fov.max() <= 90 + 1e-3 and np.mean(np.abs(fov - np.round(fov)) > 1e-3) > 0.9
    # every camera looks at the origin: it projects to the image centre
    xy = jax.vmap(lambda c: R.project_points(c, jnp.zeros((1, 3)), resolution=(64, 64))[0][0])(cams)
    np.testing.assert_allclose(xy, 32.0, atol=1e-3)
    # lights: at the camera distance, cosine-distributed around the view direction, intensity 5
    lp = np.asarray(lights.position, np.float64)
    np.testing.assert_allclose(np.linalg.norm(lp, axis=1), dist, rtol=1e-5)
    cos = np.sum(lp * eye, 1) / dist**2
    assert cos.min() >= -1e-5 and abs(cos.mean() - 2.0 / 3.0) < 0.02  # E[cos] = 2/3 for cosine sampling
    np.testing.assert_array_equal(lights.intensity, 5.0)


@pytest.mark.parametrize("ab", [(1.0, 5.0), (2.5, 1.0), (2.0, 3.0)])
def test_elevation_beta_sampler_matches_scipy(ab):
    """The elevation sampler's closed forms (a = 1 or b = 1) and its fallback follow Beta(a, b) (Kolmogorov–Smirnov)."""
    from scipy import stats

    from posealign_jax.render._camera import _beta

    x = np.asarray(jax.jit(lambda k: _beta(k, *ab, 20000, jnp.float32))(jax.random.PRNGKey(1)), np.float64)
    assert x.min() >= 0.0 and x.max() <= 1.0
    assert stats.kstest(x, stats.beta(*ab).cdf).pvalue > 1e-3
    assert stats.kstest(x, stats.beta(ab[0] * 1.15, ab[1]).cdf).pvalue < 1e-6  # the test can tell a 15 % change


# ------------------------------------------------------------------------------------------------
# Exact single-triangle cases, shading and blending by coverage


def test_single_triangle_coverage_depth_and_shading():
    V = jnp.array([[-0.5, -0.4, 0.0], [0.6, -0.3, 0.0], [0.0, 0.7, 0.0]])
    F = jnp.array([[0, 1, 2]])
    cam = R.look_at_camera(jnp.array([0.0, 0.0, 2.0]), fov_deg=60.0)
    light = R.PointLight(position=jnp.array([0.3, 0.2, 1.5]), intensity=jnp.array(5.0))
    bg = jnp.array([0.2, 0.4, 0.6])
    out = R.render(V, F, cam, resolution=32, lights=light, background=bg, settings=SHARP)
    hit, depth = ray_cast(V, F, cam, (32, 32))
    np.testing.assert_array_equal(np.asarray(out.alpha[0]) > 0.5, hit)
    np.testing.assert_allclose(np.asarray(out.depth[0])[hit], 2.0, atol=1e-5)
    # Lambert at one covered pixel, computed by hand
    i, j = 16, 16
    f = 32 / (2 * np.tan(np.radians(30)))
    p = np.array([(j + 0.5 - 16) / f * 2.0, -(i + 0.5 - 16) / f * 2.0, 0.0])
    to_l = np.array([0.3, 0.2, 1.5]) - p
    expected = 0.5 * min(1.0, 5.0 * to_l[2] / np.linalg.norm(to_l) / np.dot(to_l, to_l))
    np.testing.assert_allclose(out.rgb[0, i, j], expected, rtol=1e-5)
    np.testing.assert_allclose(out.normals[0, i, j], [0, 0, 1], atol=1e-5)
    np.testing.assert_allclose(out.rgb[0][~hit], np.broadcast_to(bg, (np.sum(~hit), 3)), atol=1e-6)
    assert np.all(np.asarray(out.face_ids[0])[hit] == 0) and np.all(np.asarray(out.face_ids[0])[~hit] == -1)


def test_colour_is_blended_with_background_by_coverage():
    """In the blur band of a silhouette: rgb = alpha · face colour + (1 − alpha) · background."""
    V = jnp.array([[-0.5, -0.4, 0.0], [0.6, -0.3, 0.0], [0.0, 0.7, 0.0]])
    F = jnp.array([[0, 1, 2]])
    cam = R.look_at_camera(jnp.array([0.0, 0.0, 2.0]), fov_deg=60.0)
    soft = R.RasterSettings(sigma=1.0)
    sharp_img = R.render(V, F, cam, resolution=32, background="black", settings=soft, shading=R.ShadeSettings(albedo=0.5))
    white = R.render(V, F, cam, resolution=32, background="white", settings=soft)
    a = np.asarray(sharp_img.alpha[0])
    band = (a > 0.02) & (a < 0.5)
    assert band.sum() > 10
    # same face colour c: black bg gives a·c, white bg gives a·c + (1 − a)
    np.testing.assert_allclose(np.asarray(white.rgb[0])[band] - np.asarray(sharp_img.rgb[0])[band], np.broadcast_to((1 - a[band])[:, None], (band.sum(), 3)), atol=1e-5)
    assert np.all(np.asarray(sharp_img.rgb[0])[band] <= 0.5 * a[band][:, None] + 1e-6)


def test_backgrounds_are_seeded_and_shown_where_nothing_is_drawn():
    key = jax.random.PRNGKey(3)
    made = {}
    for kind in R.BACKGROUND_KINDS:
        b = made[kind] = np.asarray(R.backgrounds(key, 4, resolution=(16, 24), kind=kind))
        assert b.shape == (4, 16, 24, 3) and b.min() >= 0 and b.max() <= 1
        np.testing.assert_array_equal(b, R.backgrounds(key, 4, resolution=(16, 24), kind=kind))
        if kind != "white":
            assert not np.array_equal(b, R.backgrounds(jax.random.PRNGKey(4), 4, resolution=(16, 24), kind=kind))
    np.testing.assert_array_equal(made["white"], 1.0)
    assert np.all(np.ptp(made["solid"].reshape(4, -1, 3), axis=1) == 0)
    assert all(len(np.unique(c.reshape(-1, 3), axis=0)) == 2 for c in made["checkerboard"])
    assert all(len(np.unique(c.reshape(-1, 3), axis=0)) > 300 for c in made["noise"])
    V, F = icosphere(1, 0.3)
    cams, _ = cams_from_key(1, 2)
    bg = R.backgrounds(key, 2, resolution=32, kind="random")
    out = R.render(V, F, cams, resolution=32, background=bg)
    empty = np.asarray(out.alpha) == 0
    assert empty.mean() > 0.5
    np.testing.assert_array_equal(np.asarray(out.rgb)[empty], np.asarray(bg)[empty])
    with pytest.raises(ValueError, match="kind"):
        R.backgrounds(key, 1, resolution=8, kind="plasma")


# ------------------------------------------------------------------------------------------------
# Gradients


def _loss_weights(n, res, seed=5):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    return jax.random.normal(k1, (n, res, res, 3)), jax.random.normal(k2, (n, res, res))


def test_gradient_matches_finite_differences(x64):
    V, F = icosphere(1, 0.8)
    V = jnp.asarray(V, jnp.float64) * jnp.array([1.0, 0.8, 1.1])
    cams, lights = cams_from_key(2, 2)
    settings = R.RasterSettings(sigma=0.7, gamma=0.05, faces_per_pixel=64)
    wr, wa = _loss_weights(2, 24)

    def loss(V):
        o = R.render(V, F, cams, resolution=24, lights=lights, settings=settings, background=jnp.array([0.3, 0.6, 0.9]))
        return jnp.sum(o.rgb * wr) + jnp.sum(o.alpha * wa)

    g = jax.jit(jax.grad(loss))(V)
    assert g.dtype == jnp.float64 and np.all(np.isfinite(g))
    rng = np.random.default_rng(0)
    loss_j = jax.jit(loss)
    for vi in rng.choice(V.shape[0], 4, replace=False):
        d = jnp.zeros_like(V).at[vi].set(jnp.asarray(rng.normal(size=3)))
        h = 1e-5
        fd = (loss_j(V + h * d) - loss_j(V - h * d)) / (2 * h)
        an = jnp.sum(g * d)
        assert abs(fd - an) <= 1e-4 * max(1.0, abs(fd)), (vi, float(fd), float(an))


def _iou(a, b):
    a, b = np.asarray(a) > 0.5, np.asarray(b) > 0.5
    return np.sum(a & b) / np.sum(a | b)


def test_inverse_rendering_raises_silhouette_iou_without_recompiling():
    box = trimesh.creation.box(extents=(1.5, 0.7, 0.9))
    box = box.subdivide().subdivide()
    Vt, Ft = jnp.asarray(box.vertices, jnp.float32), jnp.asarray(box.faces, jnp.int32)
    V0, F = icosphere(2, 0.6)
    cams, lights = cams_from_key(11, 4)
    res = 40
    settings = R.plan_capacity(V0, F, cams, resolution=res, settings=R.RasterSettings(sigma=0.5), headroom=2.0)
    target = R.render(Vt, Ft, cams, resolution=res, lights=lights).alpha
    nbr = np.zeros((V0.shape[0], V0.shape[0]))
    for a, b in np.asarray(F)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2):
        nbr[a, b] = nbr[b, a] = 1
    L = jnp.asarray(np.eye(len(nbr)) - nbr / nbr.sum(1, keepdims=True), jnp.float32)
    opt = optax.adam(0.01)

    def loss(D):
        V = V0 + D
        sil = R.render(V, F, cams, resolution=res, lights=lights, settings=settings).alpha
        return jnp.mean((sil - target) ** 2) + 2.0 * jnp.mean((L @ V) ** 2)

    @jax.jit
    def step(D, state):
        value, g = jax.value_and_grad(loss)(D)
        upd, state = opt.update(g, state)
        return optax.apply_updates(D, upd), state, value

    D = jnp.zeros_like(V0)
    state = opt.init(D)
    iou0 = np.mean([_iou(a, b) for a, b in zip(R.render(V0, F, cams, resolution=res).alpha, target)])
    sizes = []
    for _ in range(60):
        D, state, _ = step(D, state)
        sizes.append(step._cache_size())
    assert sizes[0] == 1 and sizes[-1] == 1, "the optimisation step recompiled"
    out = R.render(V0 + D, F, cams, resolution=res)
    assert not np.any(out.overflow)
    iou1 = np.mean([_iou(a, b) for a, b in zip(out.alpha, target)])
    assert iou1 >= iou0 + 0.1 and iou1 >= 0.85, (iou0, iou1)


# ------------------------------------------------------------------------------------------------
# jit, vmap, multi-view


def test_jit_and_eager_agree_and_multiview_equals_single_view():
    V, F = icosphere(2, 0.8)
    key = jax.random.PRNGKey(9)

    @jax.jit
    def jitted(V, key):
        cams, lights = R.sample_cameras(key, 4)  # cameras built by vmap-style batching inside the same jit
        return R.render(V, F, cams, resolution=32, lights=lights)

    a = jitted(V, key)
    cams, lights = R.sample_cameras(key, 4)
    b = R.render(V, F, cams, resolution=32, lights=lights)
    for name in ("rgb", "alpha", "depth", "normals"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-6, err_msg=name)
    np.testing.assert_array_equal(a.face_ids, b.face_ids)
    for n in range(4):
        single = R.render(V, F, take(cams, n), resolution=32, lights=take(lights, n))
        np.testing.assert_allclose(single.rgb[0], b.rgb[n], atol=1e-6)
        np.testing.assert_allclose(single.alpha[0], b.alpha[n], atol=1e-6)
        np.testing.assert_array_equal(single.face_ids[0], b.face_ids[n])
    # vmap over stacked meshes (several prompts share faces and cameras)
    Vs = jnp.stack([V, V * 0.9])
    vm = jax.jit(jax.vmap(lambda V: R.render(V, F, cams, resolution=32, lights=lights).alpha))(Vs)
    np.testing.assert_allclose(vm[0], b.alpha, atol=1e-6)
    np.testing.assert_allclose(vm[1], R.render(V * 0.9, F, cams, resolution=32, lights=lights).alpha, atol=1e-6)


def test_binned_renderer_equals_all_faces_when_no_pixel_is_full():
    """When K ≥ the faces within the blur radius of every pixel, the result is the naive renderer's."""
    V, F = icosphere(2, 0.8)
    cams, lights = cams_from_key(4, 2)
    need = int(np.max(R.render(V, F, cams, resolution=32, lights=lights).max_pixel_faces))
    s = R.RasterSettings(faces_per_pixel=need)
    wr, wa = _loss_weights(2, 32)
    f = lambda fn: lambda V: fn(V, F, cams, resolution=32, lights=lights, settings=s)  # noqa: E731
    a, b = f(R.render)(V), f(R.render_all_faces)(V)
    for name in ("rgb", "alpha", "depth", "normals"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=2e-5, err_msg=name)
    def loss(fn):
        def value(V):
            out = f(fn)(V)
            return jnp.sum(out.rgb * wr) + jnp.sum(out.alpha * wa)

        return value

    ga, gb = jax.jit(jax.grad(loss(R.render)))(V), jax.jit(jax.grad(loss(R.render_all_faces)))(V)
    np.testing.assert_allclose(ga, gb, rtol=1e-3, atol=1e-3 * float(jnp.abs(gb).max()))


# ------------------------------------------------------------------------------------------------
# Overflow never drops faces silently


def test_overflow_is_retried_eagerly_and_fails_loudly_under_jit():
    cone = trimesh.creation.cone(radius=0.9, height=1.2, sections=1024)  # 2,048 long sliver faces
    V, F = jnp.asarray(cone.vertices, jnp.float32), jnp.asarray(cone.faces, jnp.int32)
    cams, lights = cams_from_key(3, 2)
    default = R.RasterSettings()
    assert default.pair_capacity is None
    with pytest.warns(R.RenderCapacityWarning, match="pair_capacity"):
        out = R.render(V, F, cams, resolution=32, lights=lights)
    assert not np.any(out.overflow) and int(np.max(out.n_pairs)) > default.pairs(F.shape[0], (32, 32))
    planned = R.plan_capacity(V, F, cams, resolution=32, headroom=1.0)
    assert planned.pair_capacity >= int(np.max(out.n_pairs))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = R.render(V, F, cams, resolution=32, lights=lights, settings=planned)
    np.testing.assert_allclose(again.rgb, out.rgb, atol=1e-6)
    # the retried render considered every face: equal to the all-faces renderer where K suffices
    need = int(np.max(out.max_pixel_faces))
    exact = R.RasterSettings(faces_per_pixel=need, pair_capacity=planned.pair_capacity)
    np.testing.assert_allclose(
        R.render(V, F, cams, resolution=32, lights=lights, settings=exact).alpha,
        R.render_all_faces(V, F, cams, resolution=32, lights=lights, settings=exact).alpha,
        atol=2e-5,
    )
    # inside jit no retry is possible: fail with the setting to raise, or report the flag
    with pytest.raises(Exception, match="pair_capacity"):
        jax.block_until_ready(jax.jit(lambda V: R.render(V, F, cams, resolution=32, lights=lights).rgb)(V))
    flagged = jax.jit(lambda V: R.render(V, F, cams, resolution=32, lights=lights, on_overflow="flag"))(V)
    assert np.all(flagged.overflow)
    with pytest.raises(Exception, match="pair_capacity"):
        jax.block_until_ready(jax.jit(jax.grad(lambda V: R.render(V, F, cams, resolution=32).alpha.sum()))(V))


# ------------------------------------------------------------------------------------------------
# NaN-safe gradients in degenerate cases


def _finite_grads(V, F, cams, res=16):
    wr, wa = _loss_weights(cams.eye.shape[0], res, seed=1)

    def loss(V):
        o = R.render(V, F, cams, resolution=res, background=jnp.array([0.2, 0.3, 0.4]))
        return jnp.sum(o.rgb * wr) + jnp.sum(o.alpha * wa) + 1e-2 * jnp.sum(o.depth) + jnp.sum(o.normals)

    value, g = jax.jit(jax.value_and_grad(loss))(V)
    out = R.render(V, F, cams, resolution=res)
    for name in ("rgb", "alpha", "depth", "normals"):
        assert np.all(np.isfinite(getattr(out, name))), name
    assert np.isfinite(value) and np.all(np.isfinite(g)), "non-finite gradient"
    return out, g


def _front_cam(eye=(0.3, 0.2, 2.5), target=(0.0, 0.0, 0.0)):
    return R.look_at_camera(jnp.array([eye]), jnp.array([target]), fov_deg=jnp.array([60.0]))


def test_nan_safe_zero_area_faces():
    V, F = icosphere(1, 0.7)
    extra_v = jnp.array([[0.0, 0.0, 0.95], [0.2, 0.1, 0.95], [0.4, 0.2, 0.95]])  # collinear
    V = jnp.concatenate([V, extra_v])
    n = V.shape[0]
    F = jnp.concatenate([F, jnp.array([[n - 3, n - 2, n - 1], [n - 3, n - 3, n - 2], [n - 1, n - 1, n - 1]])])
    out, g = _finite_grads(V, F, _front_cam((0.0, 0.0, 2.5)))
    assert np.abs(g[: n - 3]).max() > 0


def test_nan_safe_face_seen_edge_on():
    V = jnp.array([[0.0, -0.5, -0.5], [0.0, -0.5, 0.5], [0.0, 0.5, 0.0], [-0.5, -0.5, -0.3], [0.5, -0.5, -0.3], [0.0, 0.4, -0.3]])
    F = jnp.array([[0, 1, 2], [3, 4, 5]])
    cam = _front_cam((0.0, 0.0, 2.5))  # the first face's plane x = 0 contains the camera
    out, g = _finite_grads(V, F, cam)
    assert np.abs(g[3:]).max() > 0


def test_nan_safe_mesh_outside_view():
    V, F = icosphere(1, 0.5)
    out, g = _finite_grads(V + jnp.array([6.0, 0.0, 0.0]), F, _front_cam((0.0, 0.0, 2.5)))
    assert np.all(np.asarray(out.alpha) == 0) and np.all(np.asarray(g) == 0)


def test_nan_safe_camera_inside_mesh():
    V, F = icosphere(2, 1.0)
    out, g = _finite_grads(V, F, _front_cam((0.0, 0.1, 0.0), (1.0, 0.1, 0.3)))
    # one layer of faces all round: every pixel is covered (alpha dips below 1 only at interior edges,
    # where the product 1 − Π(1 − D) of two half-covering faces of a single layer is < 1)
    assert np.all(np.asarray(out.face_ids) >= 0) and np.asarray(out.alpha).min() > 0.5


def test_nan_safe_empty_image():
    V, F = icosphere(1, 0.5)
    out, g = _finite_grads(V + jnp.array([0.0, 0.0, 5.0]), F, _front_cam((0.0, 0.0, 2.5)))  # behind the camera
    assert np.all(np.asarray(out.alpha) == 0) and np.all(np.asarray(out.face_ids) == -1)
    assert np.all(np.asarray(g) == 0)


def test_validation_errors():
    V, F = icosphere(0, 0.5)
    cam = _front_cam()
    with pytest.raises(ValueError, match="V must"):
        R.render(V[:, :2], F, cam, resolution=16)
    with pytest.raises(ValueError, match="face 3"):
        R.render(V, F.at[3, 1].set(99), cam, resolution=16)
    with pytest.raises(ValueError, match="background"):
        R.render(V, F, cam, resolution=16, background=jnp.ones((5, 5, 3)))
    with pytest.raises(ValueError, match="on_overflow"):
        R.render(V, F, cam, resolution=16, on_overflow="ignore")
    with pytest.raises(ValueError, match="pair_capacity"):
        R.RasterSettings(pair_capacity=0)
    with pytest.raises(ValueError, match="fov_deg"):
        R.CameraConfig(fov_deg=(30.0, 190.0))


# ------------------------------------------------------------------------------------------------
# Gradient accuracy of the default settings against the all-faces soft rasteriser


def _gradient_cosine(V, F, res, n_views, seed):
    """Cosine between default-settings gradients and the exact (all-faces) gradient of an image loss.

    The reference keeps every face within the blur radius of each pixel (K = ``max_pixel_faces``),
    which equals the naive all-faces renderer (see test_binned_renderer_equals_all_faces_when_no_pixel_is_full)
    at a fraction of its cost; σ, γ, ε are the defaults in both.
    """
    cams, lights = cams_from_key(seed, n_views)
    default = R.plan_capacity(V, F, cams, resolution=res, headroom=1.0)
    need = int(np.max(R.render(V, F, cams, resolution=res, lights=lights, settings=default).max_pixel_faces))
    assert need > default.faces_per_pixel, "the case must need more than K candidates somewhere"
    exact = dataclasses.replace(default, faces_per_pixel=need)
    wr, wa = _loss_weights(n_views, res, seed=seed)

    def grad(settings):
        def loss(V):
            o = R.render(V, F, cams, resolution=res, lights=lights, settings=settings)
            return jnp.sum(o.rgb * wr) + jnp.sum(o.alpha * wa)

        return np.asarray(jax.jit(jax.grad(loss))(V), np.float64)

    g, g_ref = grad(default), grad(exact)
    return float(np.sum(g * g_ref) / np.linalg.norm(g) / np.linalg.norm(g_ref))


def test_default_gradient_matches_all_faces_on_sub_pixel_faces():
    """5,120 faces at 32² have the face density of ~20k faces at 64² (faces ≈ 0.3 px², sub-pixel)."""
    V, F = icosphere(4, 0.9)
    cos = _gradient_cosine(V, F, 32, 2, seed=21)
    assert cos >= 0.95, cos


def test_default_gradient_matches_all_faces_on_a_shared_mesh():
    mesh = load_mesh(shared_mesh_paths()[-1].parent / "spot.obj")
    cos = _gradient_cosine(jnp.asarray(mesh.vertices, jnp.float32), jnp.asarray(mesh.faces), 64, 1, seed=22)
    assert cos >= 0.95, cos


@pytest.mark.slow
@pytest.mark.parametrize("name", ["icosphere5", "bird"])
def test_default_gradient_matches_all_faces_at_20k_faces_64px(name):
    if name == "bird":
        mesh = load_mesh(shared_mesh_paths()[-1].parent / "bird.obj")
        V, F = jnp.asarray(mesh.vertices, jnp.float32), jnp.asarray(mesh.faces)
    else:
        V, F = icosphere(5, 0.9)
    cos = _gradient_cosine(V, F, 64, 2, seed=23)
    assert cos >= 0.95, cos


# ------------------------------------------------------------------------------------------------
# The exact selection (the default): every face within the blur radius, however many


def _default_creature():
    from posealign_jax.priors import world

    mesh = world.make_creature("teddy_bear", "sitting", seed=world.HELD_OUT.seed_start, target_faces=2500)
    return jnp.asarray(mesh.vertices, jnp.float32), jnp.asarray(mesh.faces)


def test_exact_selection_equals_all_faces_where_pixels_hold_more_than_k_faces():
    """The default creature from the pipeline's cameras at 32²: up to hundreds of faces per pixel, far above K."""
    V, F = _default_creature()
    cams, lights = cams_from_key(31, 2)
    settings = R.plan_capacity(V, F, cams, resolution=32)
    a = R.render(V, F, cams, resolution=32, lights=lights, settings=settings)
    assert int(np.max(a.max_pixel_faces)) > 2 * settings.faces_per_pixel
    b = R.render_all_faces(V, F, cams, resolution=32, lights=lights, settings=settings)
    for name in ("rgb", "alpha", "depth"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=2e-5, err_msg=name)
    wr, wa = _loss_weights(2, 32, seed=31)

    def loss(render):
        def value(V):
            out = render(V, F, cams, resolution=32, lights=lights, settings=settings)
            return jnp.sum(out.rgb * wr) + jnp.sum(out.alpha * wa)

        return value

    ga = np.asarray(jax.jit(jax.grad(loss(R.render)))(V), np.float64)
    gb = np.asarray(jax.jit(jax.grad(loss(R.render_all_faces)))(V), np.float64)
    assert float(np.sum(ga * gb) / np.linalg.norm(ga) / np.linalg.norm(gb)) >= 0.9999
    np.testing.assert_allclose(ga, gb, rtol=1e-3, atol=1e-3 * float(np.abs(gb).max()))


def test_default_gradient_matches_all_faces_on_the_default_creature():
    """Cosine ≥ 0.99 on the default job's shapes (4 views at 32²) against the dense top-K pass with K = every face
    within the blur radius (the all-faces result, through the other pass's formulas)."""
    V, F = _default_creature()
    cams, lights = cams_from_key(0, 4)
    exact = R.plan_capacity(V, F, cams, resolution=32, headroom=1.0)
    top_k = dataclasses.replace(exact, selection="top_k")
    need = int(np.max(R.render(V, F, cams, resolution=32, lights=lights, settings=exact).max_pixel_faces))
    assert need > top_k.faces_per_pixel
    wr, wa = _loss_weights(4, 32, seed=32)

    def grad(settings):
        def loss(V):
            o = R.render(V, F, cams, resolution=32, lights=lights, settings=settings)
            return jnp.sum(o.rgb * wr) + jnp.sum(o.alpha * wa)

        return np.asarray(jax.jit(jax.grad(loss))(V), np.float64)

    cos = lambda a, b: float(np.sum(a * b) / np.linalg.norm(a) / np.linalg.norm(b))  # noqa: E731
    assert cos(grad(exact), grad(dataclasses.replace(top_k, faces_per_pixel=need))) >= 0.999


def test_selection_is_validated_and_top_k_is_still_available():
    with pytest.raises(ValueError, match="selection"):
        R.RasterSettings(selection="all")
    V, F = icosphere(2, 0.8)
    cams, lights = cams_from_key(5, 1)
    need = int(np.max(R.render(V, F, cams, resolution=24, lights=lights).max_pixel_faces))
    exact = R.render(V, F, cams, resolution=24, lights=lights)
    top = R.render(V, F, cams, resolution=24, lights=lights, settings=R.RasterSettings(selection="top_k", faces_per_pixel=need))
    np.testing.assert_allclose(exact.rgb, top.rgb, atol=2e-5)
    np.testing.assert_array_equal(exact.n_pairs, top.n_pairs)
