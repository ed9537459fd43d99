"""Mesh loading, cleaning, the error for each kind of bad input, and export round trips."""

import warnings

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import SHARED_MESHES, shared_mesh_paths
from posealign_jax.geometry import MeshError, load_mesh, mesh_from_arrays, save_mesh

TRI_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n"


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def _write_bytes(path, text: str):
    path.write_bytes(text.encode("utf-8"))
    return path


@pytest.mark.parametrize("path", shared_mesh_paths(), ids=lambda p: p.name)
def test_shared_meshes_load_normalised(path):
    mesh = load_mesh(path)
    assert mesh.faces.dtype == np.int32 and mesh.vertices.shape[1] == 3
    assert np.allclose(np.abs(mesh.vertices).max(), 1.0)
    assert np.allclose((mesh.vertices.min(0) + mesh.vertices.max(0)) / 2, 0.0, atol=1e-12)
    # the file frame is recovered exactly
    raw = trimesh.load(str(path), process=False, force="mesh")
    back = mesh.source.to_file_frame(mesh.vertices)
    assert np.allclose(back[mesh.source.raw_to_merged], raw.vertices, rtol=0, atol=1e-9 * np.abs(raw.vertices).max())


def test_spot_merges_uv_seams_into_one_component():
    mesh = load_mesh(SHARED_MESHES / "spot.obj")
    assert mesh.source.raw_vertices.shape[0] == 17564 and mesh.source.uv is not None
    assert mesh.n_vertices == 2930 and mesh.n_faces == 5856
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert len(tm.split(only_watertight=False)) == 1 and tm.is_watertight


def test_save_then_load_keeps_faces_uvs_and_frame(tmp_path):
    src = SHARED_MESHES / "spot.obj"
    mesh = load_mesh(src)
    out = save_mesh(tmp_path / "spot_out.obj", mesh)
    raw_in = trimesh.load(str(src), process=False, force="mesh")
    raw_out = trimesh.load(str(out), process=False, force="mesh")
    assert np.array_equal(raw_in.faces, raw_out.faces)
    assert np.allclose(raw_in.visual.uv, raw_out.visual.uv, atol=1e-8)
    assert np.allclose(raw_in.vertices, raw_out.vertices, atol=1e-6)
    # a deformation written and read back lands in the original frame
    moved = mesh.vertices * np.array([1.0, 1.5, 1.0])
    out2 = save_mesh(tmp_path / "moved.obj", mesh, moved)
    again = load_mesh(out2, normalize=False)
    expect = mesh.source.to_file_frame(moved)
    assert np.allclose(np.sort(again.vertices, axis=0), np.sort(expect, axis=0), atol=1e-6)


def test_save_off_origin_mesh_keeps_frame(tmp_path):
    mesh = load_mesh(SHARED_MESHES / "alien.obj")
    assert mesh.source.center[0] > 200  # far from the origin in the file
    out = save_mesh(tmp_path / "alien.ply", mesh)
    raw_in = trimesh.load(str(SHARED_MESHES / "alien.obj"), process=False, force="mesh")
    raw_out = trimesh.load(str(out), process=False, force="mesh")
    assert np.array_equal(raw_in.faces, raw_out.faces)
    assert np.allclose(raw_in.vertices, raw_out.vertices, atol=1e-9 * 256)


def test_save_refuses_to_overwrite(tmp_path):
    mesh = load_mesh(write(tmp_path, "t.obj", TRI_OBJ))
    out = save_mesh(tmp_path / "o.obj", mesh)
    with pytest.raises(MeshError, match="already exists"):
        save_mesh(out, mesh)
    save_mesh(out, mesh, overwrite=True)


def test_up_axis_reorients_and_round_trips(tmp_path):
    mesh = load_mesh(SHARED_MESHES / "hand.obj", up="z")
    plain = load_mesh(SHARED_MESHES / "hand.obj")
    assert np.allclose(np.ptp(mesh.vertices, 0), np.ptp(plain.vertices, 0)[[0, 2, 1]])
    out = save_mesh(tmp_path / "h.obj", mesh)
    assert np.allclose(load_mesh(out, normalize=False).vertices.max(0), plain.source.raw_vertices.max(0), atol=1e-6)


def test_degenerate_and_duplicate_faces_removed_and_counted(tmp_path):
    text = TRI_OBJ + "v 2 0 0\nf 1 2 5\nf 1 2 2\nf 3 2 1\n"  # collinear, repeated vertex, duplicate
    mesh = load_mesh(write(tmp_path, "d.obj", text))
    assert mesh.n_faces == 4
    assert mesh.source.n_degenerate == 2 and mesh.source.n_duplicate == 1


def test_two_components_are_kept(tmp_path):
    a = trimesh.creation.icosphere(subdivisions=1)
    b = trimesh.creation.icosphere(subdivisions=1)
    b.apply_translation([3, 0, 0])
    both = trimesh.util.concatenate([a, b])
    mesh = mesh_from_arrays(both.vertices, both.faces)
    assert mesh.n_faces == 160


# --- one test per kind of bad input ---------------------------------------------------------------


def test_error_missing_file(tmp_path):
    with pytest.raises(MeshError, match="file not found") as e:
        load_mesh(tmp_path / "nope.obj")
    assert "nope.obj" in str(e.value)


def test_error_empty_file(tmp_path):
    with pytest.raises(MeshError, match="empty"):
        load_mesh(write(tmp_path, "e.obj", ""))


def test_error_unsupported_type(tmp_path):
    with pytest.raises(MeshError, match="unsupported file type .xyz"):
        load_mesh(write(tmp_path, "m.xyz", "1 2 3\n"))


def test_error_no_faces(tmp_path):
    with pytest.raises(MeshError, match=r"has no faces \(3 vertices only"):
        load_mesh(write(tmp_path, "p.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"))


def test_error_a_file_that_is_not_a_mesh_of_its_extension(tmp_path):
    with pytest.raises(MeshError, match=r"no vertex .* or face .* lines: is it an OBJ file\?"):
        load_mesh(write(tmp_path, "g.obj", "this is not a mesh\n"))
    bad = tmp_path / "g.stl"
    bad.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(MeshError, match="g.stl") as err:
        load_mesh(bad)
    assert "point cloud" not in str(err.value)


def test_error_non_finite_coordinates(tmp_path):
    with pytest.raises(MeshError, match=r"vertex 1 \(0-based\) has non-finite"):
        load_mesh(write(tmp_path, "n.obj", TRI_OBJ.replace("v 1 0 0", "v nan 0 0")))


def test_error_face_index_out_of_range_obj(tmp_path):
    with pytest.raises(MeshError, match=r"line 9: face 5 refers to vertex 9"):
        load_mesh(write(tmp_path, "o.obj", TRI_OBJ + "f 1 2 9\n"))


def test_error_face_index_out_of_range_arrays():
    with pytest.raises(MeshError, match=r"face 1 \(0-based\) refers to vertex \[0, 1, 7\]"):
        mesh_from_arrays(np.eye(3), [[0, 1, 2], [0, 1, 7]], name="arrays.npz")


def test_error_all_faces_degenerate(tmp_path):
    with pytest.raises(MeshError, match="all 2 faces are degenerate"):
        load_mesh(write(tmp_path, "z.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 3 2 1\n"))


def test_non_manifold_edge_warns_and_strict_raises(tmp_path):
    # three triangles around edge (0, 1)
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 -1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 2 5\n"
    path = write(tmp_path, "nm.obj", text)
    with pytest.warns(UserWarning, match="non-manifold edge"):
        mesh = load_mesh(path)
    assert mesh.source.nonmanifold_edges.shape == (1, 2)
    with pytest.raises(MeshError, match=r"1 non-manifold edge\(s\).*\(\d+, \d+\)"):
        load_mesh(path, strict_manifold=True)


def test_error_unreadable_file(tmp_path):
    with pytest.raises(MeshError, match="could not be read as PLY"):
        load_mesh(write(tmp_path, "bad.ply", "ply\nformat garbage\n"))


def test_error_bad_up_axis(tmp_path):
    with pytest.raises(MeshError, match="up='w'"):
        load_mesh(write(tmp_path, "t.obj", TRI_OBJ), up="w")


def test_file_vertex_order_survives_seams_and_unused_vertices(tmp_path):
    # an unused vertex (line 2) that trimesh drops, then the tetrahedron
    text = "v 0 0 0\nv 5 5 5\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 4\nf 1 4 5\nf 1 5 3\nf 3 5 4\n"
    mesh = load_mesh(write(tmp_path, "u.obj", text), normalize=False)
    f2m = mesh.source.file_to_merged
    assert f2m.shape == (5,) and f2m[1] == -1
    assert np.allclose(mesh.vertices[f2m[[0, 2, 3, 4]]], [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    spot = load_mesh(SHARED_MESHES / "spot.obj")
    assert spot.source.file_to_merged.shape == (2930,) and (spot.source.file_to_merged >= 0).all()
    assert np.array_equal(np.sort(spot.source.file_to_merged), np.arange(2930))


# --- malformed text: a MeshError naming the file and the line --------------------------------------


@pytest.mark.parametrize(
    "text, message",
    [
        (TRI_OBJ.replace("v 1 0 0", "v 1 0"), r"line 2: vertex 2 has 2 value\(s\), expected 3"),
        (TRI_OBJ.replace("v 1 0 0", "v 1 x 0"), r"line 2: vertex 2 has a non-numeric value 'x'"),
        (TRI_OBJ.replace("v 1 0 0", "v 1 0_0 0"), r"line 2: vertex 2 has a non-numeric value '0_0'"),
        (TRI_OBJ.replace("f 1 2 3", "f 0 2 3"), r"line 5: face 1 refers to vertex 0, but OBJ indices start at 1"),
        (TRI_OBJ.replace("f 1 2 3", "f -5 2 3"), r"line 5: face 1 refers to vertex -5, but only 4 vertices are defined before it"),
        (TRI_OBJ + "f 1 2\n", r"line 9: face 5 has 2 corner\(s\)"),
        (TRI_OBJ + "f 1/ 2 3\n", r"line 9: face 5 has an unreadable corner '1/'"),
        (TRI_OBJ + "f 1 2/1 3\n", r"line 9: face 5 mixes corner forms"),
        (TRI_OBJ + "f 1/1 2/1 3/1\n", r"line 9: face 5 refers to texture coordinate 1, but the file defines only 0"),
        (TRI_OBJ + "vt\n", r"line 9: texture coordinate 1 has 0 value\(s\)"),
        (TRI_OBJ + "vn 0 1\n", r"line 9: normal 1 has 2 value\(s\), expected 3"),
    ],
    ids=[
        "v-two-coordinates", "v-letter", "v-underscore", "f-index-0", "f-negative-too-far", "f-two-corners",
        "f-empty-slot", "f-mixed-forms", "f-no-vt", "vt-empty", "vn-two-values",
    ],
)
def test_error_malformed_obj_names_the_line(tmp_path, text, message):
    path = write(tmp_path, "bad.obj", text)
    with pytest.raises(MeshError, match=message) as e:
        load_mesh(path)
    assert str(e.value).startswith(str(path))


def test_obj_negative_indices_count_back_from_the_face(tmp_path):
    # The same tetrahedron with relative indices; the last vertex line comes after two faces.
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 0 0 1\nf -4 -2 -1\nf 1 4 2\nf 2 4 3\n"
    mesh = load_mesh(write(tmp_path, "rel.obj", text), normalize=False)
    plain = load_mesh(write(tmp_path, "abs.obj", TRI_OBJ), normalize=False)
    assert np.array_equal(mesh.vertices, plain.vertices) and np.array_equal(mesh.faces, plain.faces)


PLY_TEXT = (
    "ply\nformat ascii 1.0\ncomment a tetrahedron and a quad\nelement vertex 8\nproperty float x\nproperty float y\n"
    "property float z\nelement face 5\nproperty list uchar int vertex_indices\nend_header\n"
    "0 0 0\n1 0 0\n0 1 0\n0 0 1\n0 0 2\n1 0 2\n1 1 2\n0 1 2\n3 0 1 2\n3 0 2 3\n3 0 3 1\n3 1 3 2\n4 4 5 6 7\n"
)
OFF_TEXT = "OFF\n# a tetrahedron and a quad\n8 5 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n0 0 2\n1 0 2\n1 1 2\n0 1 2\n3 0 1 2\n3 0 2 3\n3 0 3 1\n3 1 3 2\n4 4 5 6 7\n"
OBJ_TEXT = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 0 0 2\nv 1 0 2\nv 1 1 2\nv 0 1 2\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\nf 5 6 7 8\n"


def test_ply_and_off_read_as_the_same_obj(tmp_path):
    ref = load_mesh(write(tmp_path, "m.obj", OBJ_TEXT))
    for name, text in (("m.ply", PLY_TEXT), ("m.off", OFF_TEXT)):
        mesh = load_mesh(write(tmp_path, name, text))
        assert mesh.n_faces == ref.n_faces == 6, name
        np.testing.assert_array_equal(mesh.vertices, ref.vertices)
        key = lambda m: sorted(tuple(np.roll(f, -int(np.argmin(f)))) for f in m.faces.tolist())
        assert key(mesh) == key(ref), name


@pytest.mark.parametrize(
    "text, message",
    [
        (PLY_TEXT.replace("element vertex 8", "element vertex 9"), r"line 19: vertex 8 \(0-based\) has 4 value\(s\), more than"),
        (PLY_TEXT.replace("element vertex 8", "element vertex 7"), r"line 18: face 0 \(0-based\) has 3 value\(s\), more than"),
        (PLY_TEXT.replace("element face 5", "element face 6"), r"is truncated: element 'face' declares 6 rows, but only 5"),
        (PLY_TEXT[: PLY_TEXT.rindex("3 1 3 2")], r"is truncated: element 'face' declares 5 rows, but only 3"),
        (PLY_TEXT + "3 0 1 2\n", r"line 24: unexpected data after the last element 'face'"),
        (PLY_TEXT.replace("\n1 0 0\n", "\n1 zero 0\n"), r"line 12: vertex 1 \(0-based\) has a non-numeric value 'zero'"),
        (PLY_TEXT.replace("3 1 3 2", "3 1 3 9"), r"line 22: face 3 \(0-based\) refers to vertex 9, but the file has 8 vertices"),
        (PLY_TEXT.replace("3 1 3 2", "3 1 -3 2"), r"line 22: face 3 \(0-based\) refers to vertex -3"),
        (PLY_TEXT.replace("3 1 3 2", "3 1 3"), r"line 22: face 3 \(0-based\) has 3 value\(s\), too few"),
        (PLY_TEXT.replace("3 1 3 2", "2 1 3"), r"line 22: face 3 \(0-based\) has 2 corner\(s\)"),
        (PLY_TEXT.replace("3 1 3 2", "3 1 3.5 2"), r"line 22: face 3 \(0-based\) has '3.5' where a int32 integer belongs"),
        (PLY_TEXT.replace("3 1 3 2", "300 1 3 2"), r"line 22: face 3 \(0-based\) has '300' where a uint8 integer belongs"),
        (PLY_TEXT.replace("property float z\n", ""), r"could not be read as PLY \(the header declares no 'vertex' element with x, y, z"),
        (PLY_TEXT.replace("element face 5", "element face five"), r"could not be read as PLY \(line 8: expected 'element NAME COUNT'"),
        (PLY_TEXT.replace("end_header\n", "end_heder\n"), r"could not be read as PLY \(line 10: unknown header line 'end_heder'"),
        (PLY_TEXT[: PLY_TEXT.index("end_header")], r"could not be read as PLY \(the header has no end_header line"),
    ],
)
def test_error_malformed_ply_names_the_line(tmp_path, text, message):
    path = write(tmp_path, "bad.ply", text)
    with pytest.raises(MeshError, match=message) as e:
        load_mesh(path)
    assert str(e.value).startswith(str(path))


def test_error_truncated_binary_ply(tmp_path):
    ico = trimesh.creation.icosphere(subdivisions=1)
    data = ico.export(file_type="ply", encoding="binary")
    path = tmp_path / "cut.ply"
    path.write_bytes(data[:-100])
    with pytest.raises(MeshError, match="could not be read as PLY") as e:
        load_mesh(path)
    assert str(e.value).startswith(str(path))


@pytest.mark.parametrize(
    "text, message",
    [
        (OFF_TEXT.replace("8 5 0", "9 5 0"), r"is truncated: the header declares 9 vertices and 5 faces, but only 13 data lines"),
        (OFF_TEXT.replace("8 5 0", "8 4 0"), r"line 16: unexpected data after the 8 vertices and 4 faces"),
        (OFF_TEXT[: OFF_TEXT.rindex("3 1 3 2")], r"is truncated: the header declares 8 vertices and 5 faces, but only 11"),
        (OFF_TEXT.replace("8 5 0", "8 five 0"), r"line 3: expected the counts 'vertices faces \[edges\]'"),
        (OFF_TEXT.replace("\n1 0 0\n", "\n1 0\n"), r"line 5: vertex 1 \(0-based\) has 2 value\(s\), expected x y z"),
        (OFF_TEXT.replace("\n1 0 0\n", "\n1 x 0\n"), r"line 5: vertex 1 \(0-based\) has a non-numeric value 'x'"),
        (OFF_TEXT.replace("3 1 3 2", "3 1 3 9"), r"line 15: face 3 \(0-based\) refers to vertex '9', but the file has 8 vertices"),
        (OFF_TEXT.replace("3 1 3 2", "3 1 3"), r"line 15: face 3 \(0-based\) declares 3 corners but lists 2"),
        (OFF_TEXT.replace("3 1 3 2", "2 1 3"), r"line 15: face 3 \(0-based\) starts with '2', expected its corner count"),
        (OFF_TEXT.replace("OFF", "FOO"), r"line 1: expected the OFF header"),
    ],
)
def test_error_malformed_off_names_the_line(tmp_path, text, message):
    path = write(tmp_path, "bad.off", text)
    with pytest.raises(MeshError, match=message) as e:
        load_mesh(path)
    assert str(e.value).startswith(str(path))


# --- coordinates near the float64 limits ----------------------------------------------------------


def _obj_text(V, F):
    return "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in V.tolist()) + "".join(f"f {a} {b} {c}\n" for a, b, c in (F + 1).tolist())


@pytest.mark.parametrize("factor", [1e300, 1e-300, 1.5e307])
def test_scaled_coordinates_load_as_the_unscaled_mesh(tmp_path, factor):
    ico = trimesh.creation.icosphere(subdivisions=2)  # 320 good faces
    V, F = np.asarray(ico.vertices) + [0.25, -0.5, 0.125], np.asarray(ico.faces)
    plain = load_mesh(write(tmp_path, "plain.obj", _obj_text(V, F)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow/underflow warnings either
        scaled = load_mesh(write(tmp_path, "scaled.obj", _obj_text(V * factor, F)))
        from_arrays = mesh_from_arrays(V * factor, F)
    assert scaled.n_faces == plain.n_faces == 320 and scaled.source.n_degenerate == 0
    # Merged vertices are ordered by position, which rounding may permute: match them by position.
    match = np.argmin(np.linalg.norm(scaled.vertices[:, None] - plain.vertices[None], axis=-1), axis=1)
    assert np.array_equal(np.sort(match), np.arange(plain.n_vertices))
    np.testing.assert_allclose(scaled.vertices, plain.vertices[match], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(match[scaled.faces], plain.faces)
    back = scaled.source.to_file_frame(scaled.vertices)[scaled.source.raw_to_merged]
    np.testing.assert_allclose(back, V * factor, rtol=0, atol=1e-12 * factor)
    assert from_arrays.n_faces == 320 and from_arrays.source.n_degenerate == 0


# --- fuzzing: mutated OBJ / PLY / OFF text --------------------------------------------------------

# Valid small files to mutate: UVs, normals, relative indices, polygons, comments, a second component.
FUZZ_BASES = {
    ".obj": "# cube corner\nmtllib none.mtl\no part\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1 0.5 0.5 0.5\nvt 0 0\nvt 1 0\nvt 0 1\n"
    "vn 0 0 1\nusemtl a\nf 1/1 2/2 3/3\nf 1/1 3/3 4/1\nf -4//1 -1//1 -3//1\nf 2 4 3\ng quad\nv 0 0 2\nv 1 0 2\nv 1 1 2\n"
    "v 0 1 2 \\\n\nf 5 6 7 8\n",
    ".ply": PLY_TEXT.replace("comment a tetrahedron and a quad\n", "comment fuzz base\nobj_info none\n"),
    ".off": OFF_TEXT.replace("\n0 0 0\n", "\n0 0 0 # a comment\n"),
}
FUZZ_JUNK = "0123456789 -+./eE#\\\tnafivtxpl\x00\u00e9\r\n"


@st.composite
def mutated_text(draw, suffix: str) -> str:
    """A base file with up to 4 lines dropped, duplicated, swapped, truncated, garbled or inserted,
    then possibly cut short; or, now and then, junk from the same alphabet."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.text(alphabet=FUZZ_JUNK, max_size=200))
    lines = FUZZ_BASES[suffix].split("\n")
    ops = st.tuples(
        st.sampled_from(["drop", "duplicate", "swap", "truncate", "garble", "insert"]),
        st.integers(0, 1000),
        st.integers(0, 1000),
        st.text(alphabet=FUZZ_JUNK, max_size=6),
    )
    for op, i, j, junk in draw(st.lists(ops, min_size=1, max_size=4)):
        if not lines:
            break
        i %= len(lines)
        if op == "drop":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "swap":
            k = j % len(lines)
            lines[i], lines[k] = lines[k], lines[i]
        elif op == "truncate":
            lines[i] = lines[i][: j % (len(lines[i]) + 1)]
        elif op == "garble":
            at = j % (len(lines[i]) + 1)
            lines[i] = lines[i][:at] + junk + lines[i][at + 1 :]
        else:
            lines.insert(i, junk)
    text = "\n".join(lines)
    cut = draw(st.none() | st.integers(0, len(text)))
    return text if cut is None else text[:cut]


@pytest.mark.parametrize("suffix", sorted(FUZZ_BASES))
def test_fuzz_load_mesh_raises_only_mesh_errors(tmp_path_factory, suffix):
    """Nothing but a MeshError escapes load_mesh, and what it returns is a clean, finite mesh."""
    folder = tmp_path_factory.mktemp("fuzz")
    path = folder / f"m{suffix}"
    assert load_mesh(_write_bytes(path, FUZZ_BASES[suffix])).n_faces >= 5  # the base itself loads

    @settings(max_examples=150, deadline=None, database=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
    @given(text=mutated_text(suffix))
    def check(text):
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # no overflow / invalid-value warnings
            warnings.simplefilter("error", DeprecationWarning)  # e.g. numpy's partial text parse
            warnings.filterwarnings("ignore", message=".*non-manifold edge", category=UserWarning)
            try:
                mesh = load_mesh(_write_bytes(path, text))
            except MeshError as exc:
                assert str(exc).startswith(str(path))
                return
        V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        assert V.dtype == np.float64 and V.ndim == 2 and V.shape[1] == 3 and np.isfinite(V).all()
        assert np.abs(V).max() <= 1.0 + 1e-12
        assert F.dtype == np.int32 and F.ndim == 2 and F.shape[1] == 3 and F.shape[0] >= 1
        assert np.array_equal(np.unique(F), np.arange(V.shape[0]))  # valid, and every vertex used
        assert ((F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])).all()
        f2m = mesh.source.file_to_merged
        assert ((f2m >= -1) & (f2m < V.shape[0])).all()

    check()

