"""Localized deformation: region masks (hand-computed), the Dirichlet-constrained Poisson solve against scipy's
``spsolve`` and finite differences, the whole mesh = no region, components, real meshes read through their file's
vertex order, bad region files, and a short run whose vertices outside the region stay at the source's."""

import json

import igl
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse.linalg as spla
from jax.test_util import check_grads

from conftest import SHARED_MESHES
from test_poisson import two_spheres
from posealign_jax.geometry import (
    RegionError,
    face_jacobians,
    jacobian_rhs,
    laplacian_coordinates,
    load_mesh,
    load_region,
    poisson_change,
    poisson_system,
    region_change,
    region_mask,
    vertices_from_jacobians,
    vertices_from_laplacian,
)

OUTSIDE_RTOL = 1e-6  # acceptance: vertices outside the region move at most this fraction of the mesh's extent
SPSOLVE_RTOL = 1e-10  # float64 agreement with scipy's direct solve of the same constrained system
BACKENDS = ["cholespy", "dense", "cg"]


def strip(n: int = 10):
    """A 1 × (n − 1) strip of 2(n − 1) triangles: vertex 2i at (i, 0), 2i + 1 at (i, 1)."""
    V = np.array([[i, j, 0.0] for i in range(n) for j in (0, 1)])
    F = np.array([f for i in range(n - 1) for f in ([2 * i, 2 * i + 2, 2 * i + 1], [2 * i + 1, 2 * i + 2, 2 * i + 3])])
    return V, F


def half_and_whole(mesh):
    """Weights: the first sphere's upper half (a component with fixed vertices) and all of the second (none)."""
    V = np.asarray(mesh.vertices)
    second = V[:, 0] > 1.5
    return ((V[:, 1] > 0.1) | second).astype(float), second


def operators(V, F):
    """Independent reference operators: (L = −cotmatrix, G, face areas) from libigl, float64."""
    return (-igl.cotmatrix(V, F)).tocsr(), igl.grad(V, F).tocsr(), igl.doublearea(V, F).reshape(-1) / 2


def constrained_reference(L, b, V0, free):
    """``spsolve`` of the free rows: ``L_FF φ_F = b_F − L_FC V0_C``, ``φ_C = V0_C``."""
    out = np.array(V0, float)
    out[free] = spla.spsolve(L[free][:, free].tocsc(), b[free] - L[free][:, ~free] @ V0[~free])
    return out


# --- masks ------------------------------------------------------------------------------------------------------------


def test_masks_ramp_over_rings_inside_the_region():
    V, F = strip()
    col = np.arange(len(V)) // 2  # each vertex's column
    w = (col >= 3).astype(float)  # columns 0–2 fixed
    r = region_mask(F, w, rings=2)
    assert r.rings == 2 and r.n_free == 14 and np.array_equal(r.fixed, col < 3)
    # vertices: 1/3, 2/3 at one and two hops from the fixed columns, then 1; fixed ones 0
    np.testing.assert_allclose(r.vertex_mask, np.select([col < 3, col == 3, col == 4], [0.0, 1 / 3, 2 / 3], 1.0), rtol=1e-15)
    # faces between columns c and c + 1: 0 while touching a fixed vertex, then 1/3, 2/3, 1
    fcol = F.min(axis=1) // 2
    np.testing.assert_allclose(r.face_mask, np.select([fcol < 3, fcol == 3, fcol == 4], [0.0, 1 / 3, 2 / 3], 1.0), rtol=1e-15)
    hard = region_mask(F, w, rings=0)  # a hard border: every free vertex 1, faces touching a fixed vertex 0
    np.testing.assert_array_equal(hard.vertex_mask, w)
    np.testing.assert_array_equal(hard.face_mask, (fcol >= 3).astype(float))
    soft = region_mask(F, 0.5 * w, rings=2)  # soft weights scale the masks
    np.testing.assert_allclose(soft.vertex_mask, 0.5 * r.vertex_mask, rtol=1e-15)
    np.testing.assert_allclose(soft.face_mask, 0.5 * r.face_mask, rtol=1e-15)
    whole = region_mask(F, np.ones(len(V)), rings=2)  # no fixed vertex: no ramp
    assert whole.n_free == len(V) and (whole.vertex_mask == 1).all() and (whole.face_mask == 1).all()
    # the masks act on changes of either representation, under jit and vmap
    dd, dj = jnp.ones((3, len(V), 3)), jnp.ones((3, len(F), 3, 3))
    np.testing.assert_allclose(jax.jit(jax.vmap(lambda d: region_change(r, d)))(dd)[1, :, 0], r.vertex_mask, rtol=1e-6)
    np.testing.assert_allclose(jax.vmap(lambda d: region_change(r, d))(dj)[2, :, 1, 2], r.face_mask, rtol=1e-6)


@pytest.mark.parametrize("weights,rings,match", [
    (np.zeros(20), 2, "the region is empty"),
    (np.full(20, 1.5), 2, r"\[0, 1\]: vertex 0 has 1.5"),
    (np.r_[np.ones(19), np.nan], 2, "vertex 19 is not finite"),
    (np.ones(19), 2, "do not fit 19 region weights"),
    (np.ones((20, 1)), 2, "1-D array"),
    (np.ones(20), -1, "non-negative integer"),
])
def test_bad_weights_are_clear(weights, rings, match):
    _, F = strip()
    with pytest.raises(RegionError, match=match):
        region_mask(F, weights, rings=rings)


def test_every_vertex_fixed_is_refused():
    mesh = two_spheres()
    with pytest.raises(ValueError, match="every one of the .* vertices is fixed"):
        poisson_system(mesh.vertices, mesh.faces, fixed=np.ones(mesh.n_vertices, bool))
    with pytest.raises(ValueError, match="bool array"):
        poisson_system(mesh.vertices, mesh.faces, fixed=np.ones(mesh.n_vertices))


# --- the constrained solve ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_constrained_solves_match_spsolve_and_components(backend, x64):
    """Component 0 has fixed vertices: its free rows equal ``spsolve`` and its fixed vertices stay exactly; component 1
    lies wholly inside the region: pinned and re-centred, the unconstrained solve's result there."""
    mesh = two_spheres()
    V0, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    w, second = half_and_whole(mesh)
    region = region_mask(F, w)
    system = poisson_system(V0, F, backend=backend, fixed=region.fixed)
    plain = poisson_system(V0, F, backend=backend)
    assert (system.n_components, system.n_recentred) == (2, 1)
    L, G, areas = operators(V0, F)
    rng = np.random.default_rng(0)
    delta = L @ V0 + 0.3 * rng.normal(size=V0.shape)
    J = np.eye(3) + 0.3 * rng.normal(size=(len(F), 3, 3))
    tol = SPSOLVE_RTOL if backend != "cg" else 1e-9
    for got, unconstrained, b in (
        (vertices_from_laplacian(system, jnp.asarray(delta)), vertices_from_laplacian(plain, jnp.asarray(delta)), delta),
        (vertices_from_jacobians(system, jnp.asarray(J)), vertices_from_jacobians(plain, jnp.asarray(J)),
         G.T @ (J * areas[:, None, None]).transpose(2, 0, 1).reshape(3 * len(F), 3)),
    ):
        got, unconstrained = np.asarray(got), np.asarray(unconstrained)
        first = ~second
        assert np.array_equal(got[region.fixed], V0[region.fixed])  # exactly: no re-centring moves them
        ref = constrained_reference(L[first][:, first], b[first], V0[first], region.free[first])
        assert np.abs(got[first] - ref).max() <= tol * np.abs(ref).max()
        assert np.abs(got[second] - unconstrained[second]).max() <= tol  # the inside component: as without a region
        np.testing.assert_allclose(got[second].mean(0), V0[second].mean(0), atol=1e-12)


def test_region_covering_everything_is_the_unconstrained_solve(x64):
    """No vertex fixed: the same vertices as no region (both re-centred on each component's source mean)."""
    mesh = two_spheres()
    V0, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    region = region_mask(F, np.ones(len(V0)))
    system, plain = poisson_system(V0, F, fixed=region.fixed), poisson_system(V0, F)
    assert not region.fixed.any() and system.n_recentred == 2
    rng = np.random.default_rng(1)
    delta = jnp.asarray(rng.normal(size=V0.shape))
    J = jnp.asarray(np.eye(3) + 0.3 * rng.normal(size=(len(F), 3, 3)))
    scale = np.ptp(V0, axis=0).max()
    for fn, x in ((vertices_from_laplacian, delta), (vertices_from_jacobians, J)):
        assert np.abs(np.asarray(fn(system, x)) - np.asarray(fn(plain, x))).max() <= 1e-12 * scale


def test_region_covering_everything_is_the_unconstrained_solve_in_float32():
    """As above in float32, as the stages run, through the stages' ``delta_vertices`` too (mask 1 everywhere)."""
    from posealign_jax.pipeline import delta_vertices

    mesh = two_spheres()
    V0, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    region = region_mask(F, np.ones(len(V0)))
    system, plain = poisson_system(V0, F, fixed=region.fixed), poisson_system(V0, F)
    rng = np.random.default_rng(1)
    delta = jnp.asarray(rng.normal(size=V0.shape), jnp.float32)
    J = jnp.asarray(np.eye(3) + 0.3 * rng.normal(size=(len(F), 3, 3)), jnp.float32)
    scale = np.ptp(V0, axis=0).max()
    for fn, x, kind in ((vertices_from_laplacian, delta, "laplacian"), (vertices_from_jacobians, J, "jacobian")):
        assert fn(system, x).dtype == jnp.float32
        assert np.abs(np.asarray(fn(system, x)) - np.asarray(fn(plain, x))).max() <= OUTSIDE_RTOL * scale
        change = delta_vertices(system, kind, x, region=region)
        assert np.abs(np.asarray(change) - np.asarray(delta_vertices(plain, kind, x))).max() <= OUTSIDE_RTOL * scale


@pytest.mark.parametrize("backend", ["cholespy", "dense"])
def test_gradients_match_finite_differences_and_compose_with_jit_vmap(backend, x64):
    mesh = two_spheres()
    V0, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    region = region_mask(F, half_and_whole(mesh)[0])
    system = poisson_system(V0, F, backend=backend, fixed=region.fixed)
    rng = np.random.default_rng(2)
    delta = jnp.asarray(rng.normal(size=V0.shape))
    J = jnp.asarray(np.eye(3) + 0.1 * rng.normal(size=(len(F), 3, 3)))
    w = jnp.asarray(rng.normal(size=V0.shape))
    for fn, x in ((vertices_from_laplacian, delta), (vertices_from_jacobians, J)):
        check_grads(lambda x, fn=fn: jnp.sum(jnp.sin(fn(system, x)) * w), (x,), order=1, modes=["rev"])
    # the stages' parameterisation: the masked change through poisson_change
    change = lambda j: jnp.sum(jnp.sin(poisson_change(system, jacobian_rhs(system, region_change(region, j)))) * w)  # noqa: E731
    check_grads(change, (J - jnp.eye(3),), order=1, modes=["rev"])
    # a vmap over three right-hand sides (one multi-column host solve) equals three solves, jitted, with gradients
    Js = J[None] + 0.1 * jnp.asarray(rng.normal(size=(3, len(F), 3, 3)))
    loss = lambda sys, j: jnp.sum((vertices_from_jacobians(sys, j) - w) ** 2)  # noqa: E731
    vals, grads = jax.jit(jax.vmap(jax.value_and_grad(loss, argnums=1), in_axes=(None, 0)))(system, Js)
    for i in range(3):
        v, g = jax.value_and_grad(loss, argnums=1)(system, Js[i])
        assert float(vals[i]) == pytest.approx(float(v), rel=1e-10)
        np.testing.assert_allclose(grads[i], g, rtol=1e-9, atol=1e-12)


# --- real meshes, through their file's vertex order --------------------------------------------------------------------


def file_positions(path):
    """(N, 3) the OBJ's own ``v`` lines, in file order."""
    return np.array([[float(x) for x in line.split()[1:4]] for line in path.read_text().splitlines() if line.startswith("v ")])


@pytest.mark.parametrize("name,kind", [("spot", "indices"), ("alien", "npy")])
def test_real_mesh_outside_vertices_stay_after_stage_like_solves(name, kind, tmp_path):
    """spot (UV-split: 2,930 ``v`` lines merged by position) with a head given as file indices; alien (x ≈ 220–256)
    with soft .npy weights. float32, as the stages run: a random Jacobian field (Stage II) and random Laplacian
    coordinates (Stage I), absolute and as the stages' masked change; outside vertices stay within 1e-6 of the extent
    (in fact exactly), inside ones move."""
    path = SHARED_MESHES / f"{name}.obj"
    mesh = load_mesh(path)
    P = file_positions(path)
    head = P[:, 2] > np.quantile(P[:, 2], 0.8) if name == "spot" else P[:, 1] > np.quantile(P[:, 1], 0.75)
    if kind == "indices":
        region_file = tmp_path / "head.txt"
        region_file.write_text("# the head\n" + "\n".join(", ".join(map(str, c)) for c in np.array_split(np.flatnonzero(head), 50)))
        region = load_region(region_file, mesh)
        expected = np.zeros(mesh.n_vertices, bool)
        expected[mesh.source.file_to_merged[head]] = True  # a merged vertex is in if any of its file copies is
        assert np.array_equal(region.free, expected)
    else:
        weights = np.clip((P[:, 1] - np.quantile(P[:, 1], 0.75)) / np.ptp(P[:, 1]) * 8, 0, 1)  # a soft ramp, 0 below
        np.save(tmp_path / "head.npy", weights.astype(np.float32))
        region = load_region(tmp_path / "head.npy", mesh, rings=1)
        assert ((region.weights > 0) & (region.weights < 1)).any() and (region.weights == 1).any()  # soft, then 1
    V0, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    outside, extent = region.fixed, np.ptp(V0, axis=0).max()
    assert 0 < outside.sum() < len(V0)
    system = poisson_system(V0, F, fixed=outside)
    rng = np.random.default_rng(3)
    V0_32 = jnp.asarray(V0, jnp.float32)
    J0 = face_jacobians(system, V0_32)
    dJ = region_change(region, jnp.asarray(0.3 * rng.normal(size=(len(F), 3, 3)), jnp.float32))
    delta0 = laplacian_coordinates(system, V0_32)
    d_delta = region_change(region, jnp.asarray(rng.normal(size=V0.shape), jnp.float32) * jnp.abs(delta0).mean())
    for absolute, change in (
        (vertices_from_jacobians(system, J0 + dJ), V0_32 + poisson_change(system, jacobian_rhs(system, dJ))),
        (vertices_from_laplacian(system, delta0 + d_delta), V0_32 + poisson_change(system, d_delta)),
    ):
        for V in (np.asarray(absolute, np.float64), np.asarray(change, np.float64)):
            assert V.dtype == np.float64 and np.isfinite(V).all()
            assert np.abs(V[outside] - V0[outside]).max() <= OUTSIDE_RTOL * extent
            assert np.abs(V[~outside] - V0[~outside]).max() > 1e-3 * extent
        assert np.array_equal(np.asarray(change)[outside], np.asarray(V0_32)[outside])  # the stages' form: bit for bit


def _obj_with_unused_vertex(tmp_path):
    path = tmp_path / "tet.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 5 5 5\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    return path


@pytest.mark.parametrize("case,content,match", [
    ("missing.txt", None, "no such file"),
    ("garbage.npy", b"not an npy file", "not a readable .npy file"),
    ("short.npy", np.ones(3), r"has shape \(3,\); .* has 5 vertices"),
    ("above.npy", np.array([0, 0.5, 1.5, 0, 0]), r"\[0, 1\]; vertex 2 has 1.5"),
    ("nan.npy", np.array([0, np.nan, 1, 0, 0]), "vertex 1 is not finite"),
    ("zeros.npy", np.zeros(5), "the region is empty"),
    ("names.npy", np.array(["a"] * 5), "array of numbers"),
    ("far.txt", "0 1 7", "vertex 7 is out of range: .* has 5 vertices"),
    ("negative.txt", "0, -1", "'-1' is not a non-negative integer"),
    ("unused.txt", "0 4", "vertex 4 is not used by any"),
    ("empty.txt", "  # nothing\n", "no vertex index: the region is empty"),
    ("binary.txt", b"\xff\xfe\x00", "not a readable text file"),
])
def test_bad_region_files_are_one_line_errors_naming_the_file(case, content, match, tmp_path):
    mesh = load_mesh(_obj_with_unused_vertex(tmp_path))
    path = tmp_path / case
    if isinstance(content, np.ndarray):
        np.save(path, content)
    elif isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    with pytest.raises(RegionError, match=match) as err:
        load_region(path, mesh)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_good_region_file_on_the_small_mesh(tmp_path):
    mesh = load_mesh(_obj_with_unused_vertex(tmp_path))
    (tmp_path / "r.txt").write_text("1,2\n3")
    region = load_region(tmp_path / "r.txt", mesh, rings=0)
    table = mesh.source.file_to_merged
    assert region.free[table[[1, 2, 3]]].all() and not region.free[table[0]] and region.rings == 0


# --- a run ------------------------------------------------------------------------------------------------------------


@pytest.mark.slow  # compiles both stages' steps (the region's Poisson system is a new static): ~3 min on this CPU
def test_a_run_with_a_region_keeps_every_vertex_outside_it(tmp_path):
    """The CLI, both stages (the random tiny bundle's recommended 2 + 2 steps at 16²): the written meshes' vertices
    outside the region (the creature's upper part, as file indices) are the source's to 1e-6 of its extent."""
    from test_run_cli import args_for, build_bundle, read_obj, write_uv_obj

    from posealign_jax import run

    bundle, mesh_path = build_bundle(tmp_path / "bundle"), write_uv_obj(tmp_path / "creature.obj")
    P = file_positions(mesh_path)
    head = np.flatnonzero(P[:, 1] > np.quantile(P[:, 1], 0.7))
    (tmp_path / "head.txt").write_text(" ".join(map(str, head)))
    out = tmp_path / "run"
    assert run.main(args_for(bundle, mesh_path, out, "--region", str(tmp_path / "head.txt"), prompts=["a pig"])) == 0
    settings = json.loads((out / "config.json").read_text())["settings"]
    assert settings["region"]["rings"] == 2 and settings["region"]["path"].endswith("head.txt")
    mesh = load_mesh(mesh_path)
    region = load_region(tmp_path / "head.txt", mesh)
    raw = mesh.source.raw_vertices  # the written meshes' layout
    raw_out = (mesh.source.raw_to_merged >= 0) & region.fixed[np.maximum(mesh.source.raw_to_merged, 0)]
    extent = np.ptp(raw, axis=0).max()
    for name in ("stage1.obj", "mesh.obj"):
        v, _, _ = read_obj(out / "a_pig" / name)
        assert np.abs(v[raw_out] - raw[raw_out]).max() <= OUTSIDE_RTOL * extent, name
        assert np.abs(v[~raw_out] - raw[~raw_out]).max() > 0, name  # the region moved
