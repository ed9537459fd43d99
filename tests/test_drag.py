"""Drag deformation: accuracy on shared meshes, optimality in the full space, exact cases, errors, CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from PIL import Image

from conftest import REPO, SHARED_MESHES
from posealign_jax.drag import main, parse_handle, UsageError
from posealign_jax.geometry import load_mesh, mesh_from_arrays, poisson_system
from posealign_jax.pipeline import DragConfig, DragResult, drag
from posealign_jax.pipeline import _drag
from posealign_jax.pipeline._drag_picture import ANCHOR_COLOR, HANDLE_COLOR, drag_picture

ACCURACY_MESHES = ("vase1", "guitar", "chair1")
DISPLACEMENT = np.array([0.15, 0.1, 0.0])


@pytest.fixture
def x64_global():
    """float64 set globally for the test (restored after).

    The conftest ``x64`` fixture uses the thread-local ``jax.enable_x64`` context manager; the
    cholespy Poisson solve's host callback runs on an XLA worker thread that does not see it and
    receives float32 right-hand sides (then fails its dtype check), so drag tests set x64 globally.
    """
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)


def top_bottom_case(mesh):
    """Handles: the 3 highest vertices, pulled by DISPLACEMENT; anchors: the 12 lowest vertices.

    (k = 15 constraints everywhere, so the reduced Gauss–Newton solve compiles once.)
    """
    V = np.asarray(mesh.vertices)
    order = np.argsort(V[:, 1])
    handles, anchors = order[-3:], order[:12]
    return handles, V[handles] + DISPLACEMENT, anchors


def symmetric_sphere():
    """An icosphere (162 vertices), mirror-symmetric in x vertex for vertex, and the mirror map."""
    ico = trimesh.creation.icosphere(subdivisions=2)
    mesh = mesh_from_arrays(np.asarray(ico.vertices), np.asarray(ico.faces))
    V = np.asarray(mesh.vertices)
    mirrored = V * np.array([-1.0, 1.0, 1.0])
    dist = np.linalg.norm(mirrored[:, None] - V[None], axis=-1)
    partner = dist.argmin(1)
    assert dist.min(1).max() < 1e-12, "icosphere should be mirror-symmetric"
    return mesh, partner


@pytest.fixture(scope="module")
def vase():
    mesh = load_mesh(SHARED_MESHES / "vase1.obj")
    return mesh


# --- accuracy and optimality ---------------------------------------------------------------------


@pytest.mark.parametrize("name", ACCURACY_MESHES)
def test_handles_and_anchors_reached_on_shared_meshes(name, x64_global):
    mesh = load_mesh(SHARED_MESHES / f"{name}.obj")
    handles, targets, anchors = top_bottom_case(mesh)
    system = poisson_system(mesh.vertices, mesh.faces)
    for rep in ("laplacian", "jacobian"):
        res = drag(mesh, handles, targets, anchors, representation=rep, system=system)
        assert res.handle_error < _drag.HANDLE_TOLERANCE, (name, rep, res.handle_error)
        assert res.anchor_error < _drag.ANCHOR_TOLERANCE, (name, rep, res.anchor_error)
        assert res.vertices.dtype == jnp.float64
        assert 1 <= res.iterations <= _drag.GN_MAX_STEPS
        # The vertices really are the representation's Poisson solution plus the translations.
        again = _drag._vertices(system, res.representation, rep) + res.translation[system.components]
        np.testing.assert_allclose(again, res.vertices, atol=1e-12)


@pytest.mark.parametrize("rep", ["laplacian", "jacobian"])
def test_reduced_solution_is_the_full_space_minimiser(vase, rep, x64_global):
    """The gradient of the full (r, t) energy vanishes at the Gauss–Newton answer; Adam is worse."""
    handles, targets, anchors = top_bottom_case(vase)
    system = poisson_system(vase.vertices, vase.faces)
    cfg = DragConfig(representation=rep)
    res = drag(vase, handles, targets, anchors, config=cfg, system=system)
    con = _drag._constraints(vase, system, handles, targets, anchors, cfg, jnp.float64)
    V0 = jnp.asarray(vase.vertices)
    r0 = _drag._source_representation(system, V0, rep)
    energy = lambda r, t: _drag._energy(system, con, r0, r, t, rep)
    g_start = jax.grad(energy, argnums=(0, 1))(r0, jnp.zeros_like(res.translation))
    g_end = jax.grad(energy, argnums=(0, 1))(res.representation, res.translation)
    size = lambda g: float(jnp.sqrt(sum(jnp.sum(x**2) for x in g)))
    assert size(g_end) < 1e-6 * size(g_start)
    np.testing.assert_allclose(float(energy(res.representation, res.translation)), float(res.energy), rtol=1e-10)
    adam = drag(vase, handles, targets, anchors, config=cfg, system=system, solver="adam")
    assert adam.iterations == 300 and adam.history.shape == (300, 2)
    assert float(adam.energy) > float(res.energy)


def test_identity_drag_returns_the_source(vase, x64_global):
    V = np.asarray(vase.vertices)
    for rep in ("laplacian", "jacobian"):
        handles, _, anchors = top_bottom_case(vase)
        res = drag(vase, handles, V[handles], anchors, representation=rep)
        np.testing.assert_allclose(res.vertices, V, atol=1e-10)
        np.testing.assert_allclose(res.translation, 0.0, atol=1e-10)


def test_without_anchors_a_uniform_pull_is_a_translation(vase, x64_global):
    V = np.asarray(vase.vertices)
    handles = np.array([5, 50, 200])
    res = drag(vase, handles, V[handles] + DISPLACEMENT, None, representation="jacobian")
    np.testing.assert_allclose(res.vertices, V + DISPLACEMENT, atol=1e-9)
    assert res.anchor_residuals.shape == (0, 3) and res.anchor_error == 0.0


def test_unconstrained_component_stays_put(x64_global):
    a = trimesh.creation.icosphere(subdivisions=1)
    b = trimesh.creation.icosphere(subdivisions=1)
    V = np.concatenate([a.vertices, b.vertices + np.array([3.0, 0, 0])])
    F = np.concatenate([a.faces, b.faces + len(a.vertices)])
    mesh = mesh_from_arrays(V, F)  # merges and reorders vertices: index into mesh.vertices
    V = np.asarray(mesh.vertices)
    first = V[:, 0] < 1.5
    top = int(np.argmax(np.where(first, V[:, 1], -np.inf)))
    bottom = np.flatnonzero(first & (V[:, 1] < -0.8))
    for rep in ("laplacian", "jacobian"):
        res = drag(mesh, np.array([top]), V[[top]] + DISPLACEMENT, bottom, representation=rep)
        assert res.handle_error < 1e-3 and res.anchor_error < 1e-4
        np.testing.assert_allclose(res.vertices[~first], V[~first], atol=1e-10)
        assert np.abs(res.vertices[first] - V[first]).max() > 0.05


def test_symmetric_pull_in_the_mirror_plane_stays_symmetric(x64_global):
    mesh, partner = symmetric_sphere()
    V = np.asarray(mesh.vertices)
    on_plane = np.flatnonzero((np.abs(V[:, 0]) < 1e-12) & (V[:, 1] > 0.5))
    handle = on_plane[:1]
    anchors = np.flatnonzero(V[:, 1] < -0.7)
    assert np.array_equal(np.sort(partner[anchors]), anchors)
    mirror = np.array([-1.0, 1.0, 1.0])
    for rep in ("laplacian", "jacobian"):
        res = drag(mesh, handle, V[handle] + np.array([0.0, 0.3, 0.2]), anchors, representation=rep)
        W = np.asarray(res.vertices)
        assert np.abs(W[partner] * mirror - W).max() < 1e-9
        assert np.abs(W - V).max() > 0.1  # it did deform


def test_float32_default_runs_and_is_close(vase):
    """Without x64 the solve runs in float32 and still lands near the targets."""
    handles, targets, anchors = top_bottom_case(vase)
    res = drag(vase, handles, targets, anchors)
    assert res.vertices.dtype == jnp.float32
    assert res.handle_error < 1e-2 and res.anchor_error < 1e-2


def test_second_call_does_not_recompile(vase, x64_global):
    handles, targets, anchors = top_bottom_case(vase)
    system = poisson_system(vase.vertices, vase.faces)
    drag(vase, handles, targets, anchors, system=system)
    jitted = (_drag._reduced_problem, _drag._gauss_newton, _drag._assemble, _drag._finish)
    sizes = [f._cache_size() for f in jitted]
    res = drag(vase, handles, targets + 0.01, anchors, system=system, handle_weight=2.0, regularization=1e-5)
    assert [f._cache_size() for f in jitted] == sizes
    assert isinstance(res, DragResult) and res.wall_time > 0


# --- validation ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "handles, targets, anchors, options, message",
    [
        (np.array([], int), np.zeros((0, 3)), None, {}, "handles is empty"),
        (np.array([10**6]), np.zeros((1, 3)), None, {}, "outside the mesh"),
        (np.array([-1]), np.zeros((1, 3)), None, {}, "outside the mesh"),
        (np.array([4, 4]), np.zeros((2, 3)), None, {}, "more than once"),
        (np.array([4]), np.zeros((1, 3)), np.array([4, 5]), {}, "both a handle and an anchor"),
        (np.array([4]), np.zeros((2, 3)), None, {}, "targets must have shape"),
        (np.array([4]), np.full((1, 3), np.nan), None, {}, "non-finite"),
        (np.array([4.0]), np.zeros((1, 3)), None, {}, "integer vertex indices"),
        (np.array([4]), np.zeros((1, 3)), None, {"representation": "mesh"}, "representation="),
        (np.array([4]), np.zeros((1, 3)), None, {"solver": "sgd"}, "solver="),
        (np.array([4]), np.zeros((1, 3)), None, {"regularization": 0.0}, "regularization"),
        (np.array([4]), np.zeros((1, 3)), None, {"adam_steps": 0}, "adam_steps"),
    ],
)
def test_bad_arguments_raise_value_errors(vase, handles, targets, anchors, options, message):
    with pytest.raises(ValueError, match=message):
        drag(vase, handles, targets, anchors, **options)


def test_unknown_option_and_foreign_system(vase):
    with pytest.raises(TypeError):
        drag(vase, np.array([1]), np.zeros((1, 3)), None, step_size=1.0)
    mesh, _ = symmetric_sphere()
    other = poisson_system(mesh.vertices, mesh.faces)
    with pytest.raises(ValueError, match="system was built for"):
        drag(vase, np.array([1]), np.zeros((1, 3)), None, system=other)


# --- picture -------------------------------------------------------------------------------------


def test_picture_has_panels_markers_and_arrow(vase):
    V = np.asarray(vase.vertices)
    handles, targets, anchors = top_bottom_case(vase)
    moved = V + 0.05
    img = np.asarray(drag_picture(vase.faces, [("source", V), ("moved", moved)], V, handles, targets, anchors, size=120))
    assert img.shape == (144, 240, 3)
    for color in (HANDLE_COLOR, ANCHOR_COLOR):
        assert (np.abs(img.astype(int) - np.array(color)).sum(-1) < 30).any()
    assert (img.sum(-1) < 100).any()  # the dark arrow
    grey = np.abs(img[24:, :120].astype(int) - np.array([255, 255, 255])).sum(-1) > 30
    assert 0.05 < grey.mean() < 0.9  # the surface covers part of the panel


# --- CLI -----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_obj(tmp_path_factory):
    """An icosphere OBJ with one extra vertex (index 42 in file order) used by no face."""
    ico = trimesh.creation.icosphere(subdivisions=1)
    V = np.insert(np.asarray(ico.vertices) * 2.0 + 1.0, 42, [9.0, 9.0, 9.0], axis=0)
    F = np.asarray(ico.faces)
    F = np.where(F >= 42, F + 1, F)
    path = tmp_path_factory.mktemp("obj") / "ball.obj"
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in V) + "".join(f"f {a} {b} {c}\n" for a, b, c in F + 1))
    return path


def test_parse_handle():
    assert parse_handle("1,2,3:0.1,-0.2,3e-1") == ([1, 2, 3], (0.1, -0.2, 0.3))
    for bad in ("1,2", "1:0,0", "a:0,0,0", "1::0,0,0", ":0,0,0", "1,,2:0,0,0", "1:0,0,nan", "-1:0,0,0"):
        with pytest.raises(UsageError):
            parse_handle(bad)


def test_cli_writes_meshes_picture_and_summary(small_obj, tmp_path):
    out = tmp_path / "run"
    # File indices 0, 1, 5, 6, 7 come before the unused vertex 42, so they are also trimesh's indices.
    argv = ["--mesh", str(small_obj), "--handle", "0,1:0,0.2,0", "--anchor", "5,6,7", "--out", str(out), "--picture-size", "96"]
    assert main(argv) == 0
    summary = json.loads((out / "drag.json").read_text())
    assert set(summary["results"]) == {"laplacian", "jacobian"}
    assert Image.open(out / "drag.png").size == (3 * 96, 96 + 24)
    src = trimesh.load(small_obj, process=False)
    for rep, res in summary["results"].items():
        assert res["handle_error"] < 1e-3 and res["anchor_error"] < 1e-4
        moved = trimesh.load(out / res["file"], process=False)
        assert np.array_equal(moved.faces, src.faces) and len(moved.vertices) == len(src.vertices)
        # The file is in the source frame: normalised displacement 0.2 along y × scale 2 = 0.4.
        np.testing.assert_allclose(moved.vertices[[0, 1]] - src.vertices[[0, 1]], [[0, 0.4, 0]] * 2, atol=3e-3)
        np.testing.assert_allclose(moved.vertices[[5, 6, 7]], src.vertices[[5, 6, 7]], atol=3e-4)
    assert main(argv + ["--representation", "laplacian"]) == 2  # the folder now exists
    assert main(argv + ["--representation", "laplacian", "--overwrite"]) == 0


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--handle", "999:0,0,0.1"], "out of range"),
        (["--handle", "42:0,0,0.1"], "not used by any"),
        (["--handle", "1:0,0,0.1", "--anchor", "77"], "out of range"),
        ([], "no --handle given"),
        (["--handle", "1,2:0,0,0.1", "--anchor", "2,3"], "both a handle and an anchor"),
        (["--handle", "1:0,0,0.1", "--handle", "1:0,0.1,0"], "two displacements"),
        (["--handle", "1:0,0"], "three"),
        (["--handle", "x:0,0,0"], "not a non-negative integer"),
        (["--handle", "1:0,0,0.1", "--anchor", ""], "comma-separated"),
        (["--handle", "1:0,0,0.1", "--representation", "arap"], "invalid choice"),
        (["--handle", "1:0,0,0.1", "--bogus"], "unrecognized arguments"),
        (["--handle", "1:0,0,0.1", "--regularization", "-1"], "positive"),
    ],
)
def test_cli_errors_are_one_line_exit_2(small_obj, tmp_path, capsys, extra, message):
    code = main(["--mesh", str(small_obj), "--out", str(tmp_path / "new"), *extra])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("drag: error: ") and message in err, err
    assert not (tmp_path / "new").exists()


def test_file_indices_after_an_unused_obj_vertex_map_by_position(small_obj):
    from posealign_jax.drag import file_to_merged

    mesh = load_mesh(small_obj)
    table = file_to_merged(mesh)
    file_V = np.array([[float(x) for x in line.split()[1:]] for line in small_obj.read_text().splitlines() if line.startswith("v ")])
    assert table.shape == (43,) and table[42] == -1
    used = np.flatnonzero(table >= 0)
    np.testing.assert_allclose(mesh.source.to_file_frame(mesh.vertices[table[used]]), file_V[used], atol=1e-12)


def test_cli_missing_mesh_and_existing_folder(tmp_path, capsys, small_obj):
    assert main(["--mesh", str(tmp_path / "nope.obj"), "--handle", "1:0,0,0.1", "--out", str(tmp_path / "o")]) == 2
    assert "file not found" in capsys.readouterr().err
    (tmp_path / "taken").mkdir()
    assert main(["--mesh", str(small_obj), "--handle", "1:0,0,0.1", "--out", str(tmp_path / "taken")]) == 2
    assert "already exists" in capsys.readouterr().err


def test_cli_subprocess_error_has_no_traceback(small_obj, tmp_path):
    (tmp_path / "taken").mkdir()
    proc = subprocess.run(
        [sys.executable, "-m", "posealign_jax.drag", "--mesh", str(small_obj), "--handle", "1,2:0,0,0.1", "--anchor", "2",
         "--out", str(tmp_path / "fresh")],
        capture_output=True, text=True, cwd=REPO, timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "both a handle and an anchor" in proc.stderr


# --- ill-conditioned and failing solves -------------------------------------------------------------


def close_pairs(V, below):
    """Vertex pairs (i, j), i < j, closer than ``below`` (normalised units)."""
    dist = np.linalg.norm(V[:, None] - V[None], axis=-1) + np.eye(len(V)) * 9.0
    i, j = np.nonzero(np.triu(dist < below))
    return np.stack([i, j], axis=1)


def split_edge_sphere(gap):
    """An icosphere (642 vertices) with one bottom edge split ``gap`` from its lowest end, and the
    indices (in the cleaned mesh) of that end and of the new vertex."""
    ico = trimesh.creation.icosphere(subdivisions=3)
    V, F = np.asarray(ico.vertices), np.asarray(ico.faces)
    a = int(np.argmin(V[:, 1]))
    b = int(next(v for v in F[np.flatnonzero((F == a).any(1))[0]] if v != a))
    p = V[a] + gap * (V[b] - V[a]) / np.linalg.norm(V[b] - V[a])
    n = len(V)
    faces = []
    for f in F.tolist():
        if a in f and b in f:  # the two faces on the edge become four, keeping their orientation
            faces += [[n if v == b else v for v in f], [n if v == a else v for v in f]]
        else:
            faces.append(f)
    mesh = mesh_from_arrays(np.vstack([V, p]), np.array(faces))
    W = np.asarray(mesh.vertices)
    near = lambda q: int(np.argmin(np.linalg.norm(W - q, axis=1)))
    return mesh, near(V[a]), near(p)


def test_close_anchors_on_the_chair_converge(x64_global):
    """Chair legs: one handle at the top, 20 anchors at the feet and on the legs, three pairs of
    them 2.3e-4 apart (the reduced problem's condition number is ~1e9)."""
    mesh = load_mesh(SHARED_MESHES / "chair1.obj")
    V = np.asarray(mesh.vertices)
    pairs = close_pairs(V, 3e-4)
    assert len(pairs) >= 3
    order = np.argsort(V[:, 1])
    anchors = np.union1d(order[:14], pairs[:3].ravel())
    handles = order[-1:]
    system = poisson_system(mesh.vertices, mesh.faces)
    for rep in ("laplacian", "jacobian"):
        res = drag(mesh, handles, V[handles] + DISPLACEMENT, anchors, representation=rep, system=system)
        assert res.handle_error < _drag.HANDLE_TOLERANCE and res.anchor_error < _drag.ANCHOR_TOLERANCE, (rep, res)
        assert res.iterations <= 4, (rep, res.iterations)


@pytest.mark.parametrize("gap", [1e-4, 1e-6])
def test_anchors_a_gap_apart_settle_at_once(gap, x64_global):
    """An anchor and a vertex ``gap`` away from it, among the other bottom vertices (redundant
    anchors), with the Laplacian's (biharmonic) Gram matrix, the worse conditioned of the two."""
    mesh, a, p = split_edge_sphere(gap)
    V = np.asarray(mesh.vertices)
    np.testing.assert_allclose(np.linalg.norm(V[a] - V[p]), gap, rtol=1e-6)
    anchors = np.union1d(np.flatnonzero(V[:, 1] < -0.9), [a, p])
    top = np.array([int(np.argmax(V[:, 1]))])
    res = drag(mesh, top, V[top] + DISPLACEMENT, anchors, representation="laplacian")
    assert res.handle_error < _drag.HANDLE_TOLERANCE and res.anchor_error < _drag.ANCHOR_TOLERANCE, res
    assert res.iterations <= 4, res.iterations


def test_huge_displacement_raises_drag_error(vase, x64_global):
    handles, _, anchors = top_bottom_case(vase)
    V = np.asarray(vase.vertices)
    with pytest.raises(_drag.DragError, match=r"non-finite values: handle displacements up to 1e\+300"):
        drag(vase, handles, V[handles] + [0.0, 1e300, 0.0], anchors)


def test_cli_huge_displacement_is_one_line_exit_2(small_obj, tmp_path, capsys):
    out = tmp_path / "huge"
    code = main(["--mesh", str(small_obj), "--handle", "0,1:0,1e300,0", "--anchor", "5,6,7", "--out", str(out),
                 "--representation", "laplacian"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("drag: error: ") and "non-finite" in err, err
    assert not out.exists()


def test_cli_unsettled_solve_is_one_line_exit_2(small_obj, tmp_path, capsys, monkeypatch):
    solve = _drag._solve_gauss_newton
    monkeypatch.setattr(_drag, "_solve_gauss_newton", lambda *a: solve(*a)[:3] + (jnp.bool_(False),))
    code = main(["--mesh", str(small_obj), "--handle", "0,1:0,0.2,0", "--out", str(tmp_path / "o"), "--representation", "jacobian"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "did not settle in 16 Gauss–Newton steps" in err, err


def test_cli_summary_is_strict_json(small_obj, tmp_path, monkeypatch):
    """drag.json is strict JSON even when a reported number is not finite (written as null)."""
    monkeypatch.setattr(DragResult, "anchor_error", property(lambda self: float("nan")))
    out = tmp_path / "strict"
    argv = ["--mesh", str(small_obj), "--handle", "0,1:0,0.2,0", "--anchor", "5,6,7", "--out", str(out),
            "--representation", "laplacian", "--picture-size", "64"]
    assert main(argv) == 0

    def refuse(name):
        raise ValueError(f"drag.json holds {name}, which is not JSON")

    summary = json.loads((out / "drag.json").read_text(), parse_constant=refuse)
    assert summary["results"]["laplacian"]["anchor_error"] is None
    assert summary["results"]["laplacian"]["handle_error"] < 1e-3


def test_cli_malformed_mesh_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "short.obj"
    bad.write_text("v 0 0 0\nv 1 2\nv 0 1 0\nf 1 2 3\n")
    code = main(["--mesh", str(bad), "--handle", "0:0,0,0.1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and f"{bad}: line 2: vertex 2 has 2 value(s)" in err, err
