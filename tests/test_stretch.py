"""Per-face principal stretches and the shrink and anisotropy regularisers (geometry._stretch), against numpy's SVD."""

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from posealign_jax.geometry import anisotropy_energy, face_stretches, shrink_energy


def _sphere():
    s = trimesh.creation.icosphere(2)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def _svd_stretches(V0, V1, F):
    """Singular values of each face's tangent map, built independently: an orthonormal 2-D frame of the source
    triangle's plane, the 2 × 2 source edge matrix in it, and the deformed edges (3 × 2) times its inverse."""
    out = []
    for f in F:
        a0, b0, c0 = V0[f]
        e1, e2 = b0 - a0, c0 - a0
        u = e1 / np.linalg.norm(e1)
        n = np.cross(e1, e2)
        w = np.cross(n / np.linalg.norm(n), u)
        E0 = np.array([[e1 @ u, e2 @ u], [e1 @ w, e2 @ w]])
        a1, b1, c1 = V1[f]
        E1 = np.stack([b1 - a1, c1 - a1], axis=1)
        out.append(np.linalg.svd(E1 @ np.linalg.inv(E0), compute_uv=False))
    return np.array(out)


def test_stretches_equal_the_svd_of_each_faces_tangent_map():
    V0, F = _sphere()
    rng = np.random.default_rng(0)
    A = np.eye(3) + 0.4 * rng.normal(size=(3, 3))
    V1 = V0 @ A.T + 0.05 * rng.normal(size=V0.shape)
    got = np.asarray(face_stretches(jnp.asarray(V0), jnp.asarray(V1), jnp.asarray(F)))
    np.testing.assert_allclose(got, _svd_stretches(V0, V1, F), rtol=2e-4, atol=1e-5)


def test_rigid_motions_and_pure_stretches_cost_nothing_and_thinning_does():
    V0, F = _sphere()
    V0j, Fj = jnp.asarray(V0, jnp.float32), jnp.asarray(F)
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    rigid = jnp.asarray(V0 @ R.T + 3.0, jnp.float32)
    np.testing.assert_allclose(face_stretches(V0j, rigid, Fj), 1.0, atol=1e-3)
    assert float(shrink_energy(V0j, rigid, Fj)) < 1e-6
    longer = jnp.asarray(V0 * np.array([1.0, 3.0, 1.0]), jnp.float32)  # a neck growing: stretch only
    assert float(shrink_energy(V0j, longer, Fj)) < 1e-6
    stick = jnp.asarray(V0 * np.array([0.3, 3.0, 0.3]), jnp.float32)  # thinned across: every face compressed
    thin = float(shrink_energy(V0j, stick, Fj))
    assert thin > 0.1
    # equal to the definition on the SVD's stretches
    sv = _svd_stretches(V0, np.asarray(stick, np.float64), F)
    np.testing.assert_allclose(thin, np.mean(np.sum(np.maximum(1 - sv, 0) ** 2, axis=1)), rtol=1e-4)


def test_shrink_gradient_matches_finite_differences_and_is_finite_on_collapsed_faces(x64):
    V0, F = _sphere()
    rng = np.random.default_rng(1)
    V1 = V0 * np.array([0.6, 1.4, 0.8]) + 0.02 * rng.normal(size=V0.shape)
    f = lambda v: shrink_energy(jnp.asarray(V0), v, jnp.asarray(F))  # noqa: E731
    v = jnp.asarray(V1, jnp.float64)
    g = np.asarray(jax.grad(f)(v))
    d = rng.normal(size=V1.shape)
    h = 1e-6
    fd = (float(f(v + h * d)) - float(f(v - h * d))) / (2 * h)
    np.testing.assert_allclose(np.sum(g * d), fd, rtol=1e-4)
    flat = jnp.asarray(V0 * np.array([1.0, 1.0, 0.0]), jnp.float32)  # faces at the equator collapse to lines
    g = jax.grad(lambda v: shrink_energy(jnp.asarray(V0, jnp.float32), v, jnp.asarray(F)))(flat)
    assert np.all(np.isfinite(np.asarray(g)))


def test_anisotropy_charges_needles_only(x64):
    V0, F = _sphere()
    V0j, Fj = jnp.asarray(V0), jnp.asarray(F)
    grown = jnp.asarray(V0 * 2.5)  # uniform growth: no face is anisotropic
    assert float(anisotropy_energy(V0j, grown, Fj, 2.0)) < 1e-12
    mild = jnp.asarray(V0 * np.array([1.0, 1.8, 1.0]))  # lengthening below the limit: free
    assert float(anisotropy_energy(V0j, mild, Fj, 2.0)) < 1e-12
    needle = V0 * np.array([0.5, 4.0, 0.5])
    sv = _svd_stretches(V0, needle, F)
    want = np.mean(np.maximum(sv[:, 0] / sv[:, 1] - 2.0, 0.0) ** 2)
    assert want > 1.0
    np.testing.assert_allclose(float(anisotropy_energy(V0j, jnp.asarray(needle), Fj, 2.0)), want, rtol=1e-6)
    f = lambda v: anisotropy_energy(V0j, v, Fj, 2.0)  # noqa: E731
    rng = np.random.default_rng(2)
    v = jnp.asarray(needle + 0.02 * rng.normal(size=V0.shape))
    d = rng.normal(size=V0.shape)
    h = 1e-6
    fd = (float(f(v + h * d)) - float(f(v - h * d))) / (2 * h)
    np.testing.assert_allclose(float(np.sum(np.asarray(jax.grad(f)(v)) * d)), fd, rtol=1e-4)
