"""The pinned Poisson system: round trips, components, gradients, jit/vmap/grad composition, backends."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from jax.test_util import check_grads

from conftest import SHARED_MESHES
from posealign_jax.geometry import (
    face_jacobians,
    laplacian_coordinates,
    load_mesh,
    mesh_from_arrays,
    poisson_system,
    vertices_from_jacobians,
    vertices_from_laplacian,
)

ROUND_TRIP = 1e-8
BACKENDS = ["cholespy", "dense", "cg"]


def two_spheres():
    a = trimesh.creation.icosphere(subdivisions=1)
    b = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    b.apply_translation([2.5, 0.3, 0])
    both = trimesh.util.concatenate([a, b])
    return mesh_from_arrays(both.vertices, both.faces)


def rel(a, b):
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


def identity_jacobians(n_faces):
    return jnp.broadcast_to(jnp.eye(3), (n_faces, 3, 3))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("which", ["spot", "two_spheres"])
def test_round_trips(which, backend, x64):
    mesh = load_mesh(SHARED_MESHES / "spot.obj") if which == "spot" else two_spheres()
    system = poisson_system(mesh.vertices, mesh.faces, backend=backend)
    assert system.n_components == (1 if which == "spot" else 2)
    V0 = jnp.asarray(mesh.vertices)
    assert rel(vertices_from_laplacian(system, laplacian_coordinates(system, V0)), V0) < ROUND_TRIP
    assert rel(vertices_from_jacobians(system, face_jacobians(system, V0)), V0) < ROUND_TRIP
    assert rel(vertices_from_jacobians(system, identity_jacobians(mesh.n_faces)), V0) < ROUND_TRIP


def test_identity_jacobian_is_tangent_projection(x64):
    mesh = two_spheres()
    system = poisson_system(mesh.vertices, mesh.faces)
    J = np.asarray(face_jacobians(system, jnp.asarray(mesh.vertices)))
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    n = tm.face_normals
    assert np.allclose(J, np.eye(3) - n[:, :, None] * n[:, None, :], atol=1e-10)


def test_per_face_gradients_equal_the_sparse_operator(x64):
    """``face_jacobians`` (a gather) is ``G V`` and ``jacobian_rhs`` (a segment sum) is ``Gᵀ M J`` with igl's G."""
    import igl
    from posealign_jax.geometry._poisson import jacobian_rhs

    mesh = load_mesh(SHARED_MESHES / "spot.obj")
    system = poisson_system(mesh.vertices, mesh.faces)
    V0, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    G = igl.grad(V0, F)
    Vx = V0 + 0.05 * np.random.default_rng(0).normal(size=V0.shape)
    GV = (G @ Vx).reshape(3, len(F), 3).transpose(1, 2, 0)  # J_f[c, d] = row d·F + f, column c
    assert rel(face_jacobians(system, jnp.asarray(Vx)), GV) < 1e-12
    J = np.random.default_rng(1).normal(size=(len(F), 3, 3))
    weighted = (J * igl.doublearea(V0, F).reshape(-1, 1, 1) / 2).transpose(2, 0, 1).reshape(3 * len(F), 3)
    assert rel(jacobian_rhs(system, jnp.asarray(J)), G.T @ weighted) < 1e-12


def test_least_squares_for_inconsistent_laplacian(x64):
    """A δ outside the range of L gives the least-squares solution (the paper's argmin)."""
    mesh = two_spheres()
    system = poisson_system(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(0)
    delta = jnp.asarray(rng.normal(size=(mesh.n_vertices, 3)))
    V = vertices_from_laplacian(system, delta)
    L = np.asarray(system.L.todense())
    ref = np.linalg.lstsq(L, np.asarray(delta), rcond=None)[0]
    # same up to each component's translation; compare after removing component means
    labels = np.asarray(system.components)
    for c in range(2):
        m = labels == c
        a, b = np.asarray(V)[m], ref[m]
        assert np.allclose(a - a.mean(0), b - b.mean(0), atol=1e-9 * np.abs(b).max())
        assert np.allclose(a.mean(0), mesh.vertices[m].mean(0), atol=1e-12)  # re-centred on the source


@pytest.mark.parametrize("backend,order", [("cholespy", 2), ("dense", 2), ("cg", 2)])
def test_check_grads_both_solves(backend, order, x64):
    mesh = two_spheres()
    system = poisson_system(mesh.vertices, mesh.faces, backend=backend)
    rng = np.random.default_rng(1)
    delta = jnp.asarray(rng.normal(size=(mesh.n_vertices, 3)))
    J = identity_jacobians(mesh.n_faces) + 0.1 * jnp.asarray(rng.normal(size=(mesh.n_faces, 3, 3)))
    w = jnp.asarray(rng.normal(size=(mesh.n_vertices, 3)))
    check_grads(lambda d: jnp.sum(jnp.sin(vertices_from_laplacian(system, d)) * w), (delta,), order=order, modes=["rev"])
    check_grads(lambda j: jnp.sum(jnp.sin(vertices_from_jacobians(system, j)) * w), (J,), order=order, modes=["rev"])


@pytest.mark.parametrize("backend", ["cholespy", "dense"])
def test_jit_vmap_grad_compose_and_match_separate_calls(backend, x64):
    mesh = two_spheres()
    system = poisson_system(mesh.vertices, mesh.faces, backend=backend)
    rng = np.random.default_rng(2)
    Js = identity_jacobians(mesh.n_faces)[None] + 0.1 * jnp.asarray(rng.normal(size=(3, mesh.n_faces, 3, 3)))
    deltas = jnp.asarray(rng.normal(size=(3, mesh.n_vertices, 3)))
    target = jnp.asarray(rng.normal(size=(mesh.n_vertices, 3)))

    def loss_j(sys, J):
        return jnp.sum((vertices_from_jacobians(sys, J) - target) ** 2)

    def loss_d(sys, d):
        return jnp.sum((vertices_from_laplacian(sys, d) - target) ** 2)

    for loss, params in ((loss_j, Js), (loss_d, deltas)):
        batched = jax.jit(jax.vmap(jax.value_and_grad(loss, argnums=1), in_axes=(None, 0)))
        vals, grads = batched(system, params)
        for i in range(3):
            v_i, g_i = jax.value_and_grad(loss, argnums=1)(system, params[i])
            assert float(vals[i]) == pytest.approx(float(v_i), rel=1e-10)
            assert rel(grads[i], g_i) < 1e-10
        # grad of a vmapped objective (sum over prompts), jitted
        total = jax.jit(jax.grad(lambda sys, p: jnp.sum(jax.vmap(loss, in_axes=(None, 0))(sys, p)), argnums=1))(system, params)
        assert rel(total, grads) < 1e-10


def test_float32_solves_are_accurate_and_stay_float32():
    mesh = load_mesh(SHARED_MESHES / "vase1.obj")
    system = poisson_system(mesh.vertices, mesh.faces)
    V0 = jnp.asarray(mesh.vertices, jnp.float32)
    out = jax.jit(vertices_from_jacobians)(system, identity_jacobians(mesh.n_faces).astype(jnp.float32))
    assert out.dtype == jnp.float32
    assert rel(out, V0) < 1e-5


def test_bad_inputs_are_clear():
    mesh = two_spheres()
    with pytest.raises(ValueError, match="backend='gpu'"):
        poisson_system(mesh.vertices, mesh.faces, backend="gpu")
    system = poisson_system(mesh.vertices, mesh.faces)
    with pytest.raises(ValueError, match="delta must have shape"):
        vertices_from_laplacian(system, jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="J must have shape"):
        vertices_from_jacobians(system, jnp.zeros((mesh.n_faces, 3)))
    with pytest.raises(ValueError, match="belong to no face"):
        poisson_system(np.vstack([mesh.vertices, [[9.0, 9, 9]]]), mesh.faces)


def test_corner_sum_vmap_and_grads(x64):
    """The vertex sum behind ``Gᵀ X``: equals ``segment_sum`` alone, under ``vmap`` (batch folded into columns), under
    nested ``vmap``, with batched faces, and its reverse derivatives (orders 1 and 2) pass ``check_grads``."""
    from posealign_jax.geometry._face_gradients import corner_sum

    rng = np.random.default_rng(0)
    faces = jnp.asarray(rng.integers(0, 7, (10, 3)))
    x = jnp.asarray(rng.normal(size=(4, 10, 3, 2)))
    ref = lambda x, f=faces: jax.ops.segment_sum(x.reshape(-1, 2), f.reshape(-1), num_segments=7)  # noqa: E731
    f = lambda x: corner_sum(x, faces, 7)  # noqa: E731
    np.testing.assert_allclose(f(x[0]), ref(x[0]), rtol=1e-12)
    np.testing.assert_allclose(jax.jit(jax.vmap(f))(x), jax.vmap(ref)(x), rtol=1e-12)
    np.testing.assert_allclose(jax.vmap(jax.vmap(f))(x.reshape(2, 2, 10, 3, 2)), jax.vmap(ref)(x).reshape(2, 2, 7, 2), rtol=1e-12)
    other = jnp.asarray(rng.integers(0, 7, (4, 10, 3)))
    np.testing.assert_allclose(jax.vmap(lambda a, b: corner_sum(a, b, 7))(x, other), jax.vmap(ref)(x, other), rtol=1e-12)
    loss = lambda x: jnp.sum(jnp.sin(f(x)) ** 2)  # noqa: E731
    check_grads(loss, (x[0],), order=2, modes=["rev"])
    check_grads(jax.vmap(loss), (x,), order=2, modes=["rev"])


def test_face_gradient_maps_are_transposes_with_exact_derivatives(x64):
    """``G V`` and ``Gᵀ X`` (hand-written derivatives, each the other) against igl's G: values, vmap, check_grads."""
    import igl
    from posealign_jax.geometry._face_gradients import apply_gradient, apply_gradient_transpose

    tm = trimesh.creation.icosphere(subdivisions=1)
    V0, F = np.asarray(tm.vertices), np.asarray(tm.faces)
    system = poisson_system(V0, F)
    G = igl.grad(V0, F)
    rng = np.random.default_rng(2)
    Vs = jnp.asarray(rng.normal(size=(3, len(V0), 3)))
    Xs = jnp.asarray(rng.normal(size=(3, len(F), 3, 3)))
    gv = lambda V: apply_gradient(system.grad_basis, system.faces, V)  # noqa: E731
    gt = lambda X: apply_gradient_transpose(system.grad_basis, system.faces, X, len(V0))  # noqa: E731
    want_gv = np.stack([(G @ np.asarray(V)).reshape(3, len(F), 3).transpose(1, 2, 0) for V in Vs])
    want_gt = np.stack([G.T @ np.asarray(X).transpose(2, 0, 1).reshape(3 * len(F), 3) for X in Xs])
    np.testing.assert_allclose(jax.vmap(gv)(Vs), want_gv, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jax.jit(jax.vmap(gt))(Xs), want_gt, rtol=1e-12, atol=1e-12)
    for fn, x in ((gv, Vs[0]), (gt, Xs[0])):
        loss = lambda x, fn=fn: jnp.sum(jnp.sin(fn(x)) ** 2)  # noqa: E731
        check_grads(loss, (x,), order=2, modes=["rev"])
    check_grads(jax.vmap(lambda V: jnp.sum(jnp.sin(gt(gv(V))) ** 2)), (0.1 * Vs,), order=2, modes=["rev"])
