"""The contact regulariser (geometry._contact) against a brute-force double loop, finite differences, and two parts
pressed into each other."""

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from posealign_jax.geometry import contact_energy, mean_edge_length


def _two_spheres(gap: float):
    """Two icospheres of radius 0.5 side by side along x, ``gap`` apart: one mesh of two parts."""
    s = trimesh.creation.icosphere(2, radius=0.5)
    V, F = np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)
    shift = np.array([0.5 + gap / 2, 0.0, 0.0])
    return np.concatenate([V - shift, V + shift]), np.concatenate([F, F + len(V)])


def _brute(V0, V, r):
    n, total = len(V), 0.0
    for i in range(n):
        for j in range(n):
            if i != j and np.linalg.norm(V0[i] - V0[j]) >= 2 * r:
                total += max(1.0 - np.linalg.norm(V[i] - V[j]) / r, 0.0) ** 2
    return total / n


def test_mean_edge_length_is_the_mean_over_faces_of_their_edges():
    V, F = _two_spheres(0.4)
    P = V[F]
    want = np.mean([np.linalg.norm(P[:, k] - P[:, (k + 1) % 3], axis=1) for k in range(3)])
    np.testing.assert_allclose(float(mean_edge_length(jnp.asarray(V), jnp.asarray(F))), want, rtol=1e-6)


def test_contact_equals_the_double_loop_in_any_block_size(x64):
    V0, F = _two_spheres(0.4)
    rng = np.random.default_rng(0)
    pressed = V0 + 0.01 * rng.normal(size=V0.shape)
    pressed[: len(V0) // 2, 0] += 0.3  # the parts now 0.1 apart: within r of each other at their facing poles
    r = 0.2
    want = _brute(V0, pressed, r)
    assert want > 1e-3
    for block in (2048, 100, 7):  # one block; padded blocks
        got = float(contact_energy(jnp.asarray(V0), jnp.asarray(pressed), jnp.asarray(F), r, block=block))
        np.testing.assert_allclose(got, want, rtol=1e-9)


def test_the_source_rigid_motions_and_growth_cost_nothing():
    V0, F = _two_spheres(0.4)
    V0j, Fj = jnp.asarray(V0, jnp.float32), jnp.asarray(F)
    assert float(contact_energy(V0j, V0j, Fj)) == 0.0
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert float(contact_energy(V0j, jnp.asarray(V0 @ R.T + 3.0, jnp.float32), Fj)) == 0.0
    assert float(contact_energy(V0j, jnp.asarray(V0 * 1.5, jnp.float32), Fj)) == 0.0


def test_pressing_the_parts_together_costs_and_the_gradient_pulls_them_apart(x64):
    V0, F = _two_spheres(0.4)
    V0j, Fj = jnp.asarray(V0), jnp.asarray(F)
    r = float(mean_edge_length(V0j, Fj))
    n = len(V0) // 2
    f = lambda v: contact_energy(V0j, v, Fj)  # noqa: E731
    pressed = V0.copy()
    pressed[:n, 0] += 0.38  # the left sphere moved to 0.02 from the right one
    v = jnp.asarray(pressed)
    assert float(f(v)) > 0.0 and float(f(jnp.asarray(V0))) == 0.0
    g = np.asarray(jax.grad(f)(v))
    # descending the energy moves the left part left and the right part right
    assert g[:n, 0].sum() > 0 and g[n:, 0].sum() < 0
    # finite differences
    rng = np.random.default_rng(1)
    d = rng.normal(size=V0.shape)
    h = 1e-7
    fd = (float(f(v + h * d)) - float(f(v - h * d))) / (2 * h)
    np.testing.assert_allclose(float(np.sum(g * d)), fd, rtol=1e-5)
    assert r < 0.2  # the radius defaults to the mesh's edge length, well below the parts' gap
