"""Mesh loading, cleaning, normalisation and export.

A file is read through trimesh with ``process=False``, so a UV-textured OBJ arrives split at its
seams (one raw vertex per distinct position/UV pair). Geometry works on vertices **merged by
position**; the raw layout, the UVs and the normalisation transform are kept on the host in a
:class:`MeshSource`, so that :func:`save_mesh` writes a deformed mesh with the source's faces (same
order, degenerate ones included), UVs and original coordinate frame.

Text files (OBJ, ASCII PLY, OFF) are checked line by line before trimesh sees them, and a malformed
one is a :class:`MeshError` naming the file and the line; OFF is read here entirely.

Normalised frame: ``p_norm = (R @ p_file - center) / scale`` where ``R`` re-orients the ``up`` axis
to +y, ``center`` is the bounding-box centre of the re-oriented mesh and ``scale`` half its largest
extent, so the normalised mesh fits in [-1, 1]³ (the anchors' convention).
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
import warnings
from functools import partial
from pathlib import Path

import jax
import numpy as np
import trimesh

from .._types import Float, Int

SUPPORTED_SUFFIXES = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")

# A face is degenerate when |e1 × e2| < DEGENERATE_SIN · (longest edge)², i.e. its smallest angle's
# sine is below ~1e-10: its cotangent weights would be ~1e10 or infinite.
DEGENERATE_SIN = 1e-10


class MeshError(ValueError):
    """A mesh file or array set that cannot be used, with the file and the place that is wrong."""

    def __init__(self, source: str | os.PathLike | None, message: str):
        self.source = None if source is None else str(source)
        self.detail = message
        super().__init__(f"{self.source or '<arrays>'}: {message}")


@dataclasses.dataclass(frozen=True, eq=False)
class MeshSource:
    """Host-side record of where a :class:`Mesh` came from (original layout + normalisation).

    Attributes:
      path: the file, or None for meshes built from arrays.
      raw_vertices: (R, 3) float64 positions in the file's frame and layout (split at UV seams).
      raw_faces: (Fr, 3) int64 triangles into ``raw_vertices`` in file order (polygons fan-triangulated).
      uv: (R, 2) float64 texture coordinates per raw vertex, or None.
      raw_to_merged: (R,) int64 index of each raw vertex in ``Mesh.vertices``; -1 if unreferenced.
      kept_faces: (Fr,) bool, the raw faces that became ``Mesh.faces`` (in that order).
      rotation: (3, 3) float64 ``R`` applied before centring (re-orientation of ``up`` to +y).
      center: (3,) float64 and scale: float — ``p_norm = (R p - center) / scale``.
      n_degenerate, n_duplicate: faces removed as degenerate / as duplicates of an earlier face.
      nonmanifold_edges: (E, 2) int64 merged-vertex pairs shared by more than two faces.
      file_to_merged: (N,) int64 index in ``Mesh.vertices`` of each vertex in the FILE's own order
        (an OBJ's ``v`` lines, which trimesh re-orders at UV seams and compacts when a vertex is
        unused; for other formats the raw order); -1 for vertices no kept face uses.
    """

    path: str | None
    raw_vertices: np.ndarray
    raw_faces: np.ndarray
    uv: np.ndarray | None
    raw_to_merged: np.ndarray
    kept_faces: np.ndarray
    rotation: np.ndarray
    center: np.ndarray
    scale: float
    n_degenerate: int
    n_duplicate: int
    nonmanifold_edges: np.ndarray
    file_to_merged: np.ndarray

    def to_file_frame(self, V: np.ndarray) -> np.ndarray:
        """Map (..., 3) normalised positions back to the file's frame."""
        return (np.asarray(V, np.float64) * self.scale + self.center) @ self.rotation


@partial(jax.tree_util.register_dataclass, data_fields=["vertices", "faces"], meta_fields=["source"])
@dataclasses.dataclass(frozen=True)
class Mesh:
    """A triangle mesh for geometry: vertices merged by position, clean faces.

    Attributes:
      vertices: (V, 3) float positions in the normalised frame (numpy float64 when loaded).
      faces: (F, 3) int32 counter-clockwise triangles into ``vertices``; no degenerate or
        duplicate faces, every vertex referenced. Several connected components are allowed.
      source: host-side :class:`MeshSource` (static under ``jit``), or None.
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    source: MeshSource | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])


_UP_ROTATIONS = {
    "y": np.eye(3),
    "-y": np.diag([1.0, -1.0, -1.0]),
    "z": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
    "-z": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
    "x": np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]),
    "-x": np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]]),
}


def _rotation_for_up(up: str | None, where) -> np.ndarray:
    if up is None:
        return np.eye(3)
    key = up.lower().lstrip("+")
    if key not in _UP_ROTATIONS:
        raise MeshError(where, f"up={up!r} is not one of x, y, z, -x, -y, -z")
    return _UP_ROTATIONS[key]


def _read_file(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Read raw vertices, triangulated faces, per-vertex UVs and an OBJ's own ``v`` positions.

    Text formats are checked statement by statement first, because trimesh's vectorised readers
    misread malformed text silently (an OBJ index 0 as vertex 1, a short ``v`` line shifting the
    following ones, PLY/OFF counts that do not match the data): a malformed line is a
    :class:`MeshError` naming the file and the line. OFF is then read here; OBJ reaches trimesh as
    the canonical text of :func:`_check_obj`, and for OBJ and ASCII PLY the triangles trimesh returns
    must be the ones the text describes.

    Returns:
      raw_V (R, 3) float64, raw_F (Fr, 3) int64, uv (R, 2) float64 or None, and for OBJ the (N, 3)
      positions of its ``v`` lines in file order (None for other formats).
    """
    if not path.exists():
        raise MeshError(path, "file not found")
    if path.is_dir():
        raise MeshError(path, "is a directory, not a mesh file")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshError(path, f"unsupported file type {suffix or '(none)'}; use one of {', '.join(SUPPORTED_SUFFIXES)}")
    if path.stat().st_size == 0:
        raise MeshError(path, "file is empty")
    if suffix == ".off":
        V, F = _read_off(path, _decode(path.read_bytes()))
        return V, F, None, None
    expected = None  # (positions, triangles) that the text describes
    file_positions = None
    source, file_type, resolver = str(path), None, None
    if suffix == ".obj":
        file_positions, triangles, canonical = _check_obj(path, _decode(path.read_bytes()))
        if len(triangles) == 0:
            raise MeshError(path, f"has no faces ({len(file_positions)} vertices only: a point cloud cannot be deformed)"
                            if len(file_positions) else "has no vertex ('v x y z') or face ('f i j k') lines: is it an OBJ file?")
        expected = (file_positions, triangles)
        source, file_type = io.BytesIO(canonical.encode("utf-8")), "obj"
        resolver = trimesh.resolvers.FilePathResolver(str(path))  # mtllib and textures beside the file
    elif suffix == ".ply":
        expected = _check_ply(path, path.read_bytes())
    try:
        loaded = trimesh.load(source, file_type=file_type, resolver=resolver, process=False, force="mesh")
        V = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
        F = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
        F = F.reshape(-1, 3) if F.size else np.zeros((0, 3), np.int64)
        uv = None
        visual = getattr(loaded, "visual", None)
        if visual is not None and getattr(visual, "kind", None) == "texture" and getattr(visual, "uv", None) is not None:
            uv_arr = np.asarray(visual.uv, dtype=np.float64)
            if uv_arr.shape == (V.shape[0], 2):
                uv = uv_arr
    except Exception as exc:  # trimesh raises many types; report the file and what it said
        raise MeshError(path, f"could not be read as {suffix[1:].upper()} ({type(exc).__name__}: {exc})") from None
    if expected is not None and not _same_triangles(*expected, V, F):
        raise MeshError(
            path,
            f"trimesh read {F.shape[0]} triangles that differ from the {expected[1].shape[0]} the file's text describes",
        )
    return V, F, uv, file_positions


# --- strict text readers ---------------------------------------------------------------------------

# A number as numpy's and C's parsers read it (Python's float() would also take "1_0" and non-ASCII
# digits); nan/inf are accepted here and refused later where a face uses them.
_NUMBER = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf(?:inity)?)", re.IGNORECASE | re.ASCII)
_INTEGER = re.compile(r"[+-]?\d+", re.ASCII)


def _decode(data: bytes) -> str:
    """A text file's bytes as text: UTF-8 (a byte-order mark dropped), else Latin-1 (total on bytes)."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _lines(text: str) -> list[str]:
    """Physical lines (``\\n``, ``\\r\\n`` or ``\\r`` ends), numbered from 1 by the caller."""
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def _numbers(where, line_no: int, what: str, tokens: list[str]) -> list[float]:
    """``tokens`` as floats, or a MeshError naming the line and the first token that is not a number."""
    for tok in tokens:
        if not _NUMBER.fullmatch(tok):
            raise MeshError(where, f"line {line_no}: {what} has a non-numeric value {tok[:40]!r}")
    return [float(tok) for tok in tokens]


def _fan(corners: list[int]) -> list[tuple[int, int, int]]:
    """A polygon's fan triangles (c0, ci, ci+1), i = 1 … n − 2."""
    return [(corners[0], corners[i], corners[i + 1]) for i in range(1, len(corners) - 1)]


def _triangle_array(triangles: list[tuple[int, int, int]]) -> np.ndarray:
    """(T, 3) int64 from a list of index triples (also when it is empty)."""
    return np.asarray(triangles, np.int64).reshape(-1, 3)


def _position_ids(P: np.ndarray) -> np.ndarray:
    """(M,) int64 ids of (M, 3) float64 positions, equal exactly where the positions are bit for bit
    (all NaNs alike)."""
    bits = np.where(np.isnan(P), np.nan, P).view(np.int64)
    order = np.lexsort(bits.T[::-1])
    ordered = bits[order]
    new = np.ones(P.shape[0], bool)
    new[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    ids = np.empty(P.shape[0], np.int64)
    ids[order] = np.cumsum(new) - 1
    return ids


def _same_triangles(pos_a: np.ndarray, tri_a: np.ndarray, pos_b: np.ndarray, tri_b: np.ndarray) -> bool:
    """Whether (Ta, 3) and (Tb, 3) index triangles into (·, 3) positions are the same triangles.

    Corners are compared by position bit for bit, each triangle up to a rotation of its corners (a
    quad's second half is (2, 3, 0) in trimesh, (0, 2, 3) as a fan), the lists in any order.
    """
    if tri_a.shape != tri_b.shape:
        return False
    if tri_a.size == 0:
        return True
    ids = _position_ids(np.concatenate([pos_a, pos_b]))
    tris = np.concatenate([ids[: pos_a.shape[0]][tri_a], ids[pos_a.shape[0] :][tri_b]])
    best = tris.copy()
    for shift in (1, 2):
        rot = np.roll(tris, -shift, axis=1)
        less = (rot[:, 0] < best[:, 0]) | (
            (rot[:, 0] == best[:, 0]) & ((rot[:, 1] < best[:, 1]) | ((rot[:, 1] == best[:, 1]) & (rot[:, 2] < best[:, 2])))
        )
        best[less] = rot[less]
    a, b = best[: tri_a.shape[0]], best[tri_a.shape[0] :]
    return np.array_equal(a[np.lexsort(a.T[::-1])], b[np.lexsort(b.T[::-1])])


# OBJ statements passed on to trimesh besides v, vt, vn and f (objects, groups, smoothing, materials).
_OBJ_PASSED = ("o", "g", "s", "usemtl", "mtllib")
_OBJ_KINDS = {"v": ("vertex", "vertices"), "vt": ("texture coordinate", "texture coordinates"), "vn": ("normal", "normals")}
_WS = re.compile(r"\s+", re.ASCII)
_NUMBERS = re.compile(rf"{_NUMBER.pattern}(?:\s+{_NUMBER.pattern})*", re.IGNORECASE | re.ASCII)
_XYZ = re.compile(rf"{_NUMBER.pattern}\s+{_NUMBER.pattern}\s+{_NUMBER.pattern}", re.IGNORECASE | re.ASCII)
# The corner forms of a face — v, v/vt, v//vn, v/vt/vn — and a face: at least 3 corners of one form
# (the matching group is the form's index + 1).
_OBJ_FORMS = (("v",), ("v", "vt"), ("v", "vn"), ("v", "vt", "vn"))
_OBJ_FACE = re.compile(
    "|".join(
        rf"({corner}(?:\s+{corner}){{2,}})"
        for corner in (r"[+-]?\d+", r"[+-]?\d+/[+-]?\d+", r"[+-]?\d+//[+-]?\d+", r"[+-]?\d+/[+-]?\d+/[+-]?\d+")
    ),
    re.ASCII,
)
_OBJ_FACE_SEPARATORS = re.compile(r"[\s/]+", re.ASCII)


def _obj_lines(text: str) -> list[tuple[int, str]] | enumerate:
    """(line number, line) pairs of an OBJ, a line ending in a backslash joined with the next (as
    trimesh joins them) and numbered by its first physical line."""
    lines = _lines(text)
    if not any(line.endswith("\\") for line in lines):
        return enumerate(lines, 1)
    joined, pending, first = [], "", None
    for line_no, line in enumerate(lines, 1):
        first = line_no if first is None else first
        if line.endswith("\\"):
            pending += line[:-1]
            continue
        joined.append((first, pending + line))
        pending, first = "", None
    if first is not None:
        joined.append((first, pending))
    return joined


def _obj_values(where, line_no: int, what: str, rest: str, needed: int, names: str) -> list[str]:
    """The values of a ``v``/``vt``/``vn`` statement (at least ``needed``, all numbers), or a MeshError."""
    values = _WS.split(rest) if rest else []
    if len(values) < needed:
        raise MeshError(where, f"line {line_no}: {what} has {len(values)} value(s), expected {needed} ({names})")
    if not _NUMBERS.fullmatch(rest):
        _numbers(where, line_no, what, values)  # raises, naming the first non-number
    return values


def _obj_bad_face(where, line_no: int, face_no: int, rest: str):
    """Raise the MeshError for an ``f`` statement that :data:`_OBJ_FACE` does not match."""
    corners = _WS.split(rest) if rest else []
    if len(corners) < 3:
        raise MeshError(where, f"line {line_no}: face {face_no} has {len(corners)} corner(s), a face needs at least 3")
    for corner in corners:
        if not _OBJ_FACE.fullmatch(" ".join([corner] * 3)):
            raise MeshError(
                where,
                f"line {line_no}: face {face_no} has an unreadable corner {corner[:40]!r} (expected v, v/vt, v//vn or v/vt/vn)",
            )
    raise MeshError(where, f"line {line_no}: face {face_no} mixes corner forms ({rest[:60]!r})")


def _obj_index(where, line_no: int, face_no: int, key: str, idx: int, before: int, total: int) -> int:
    """The absolute 1-based index of an OBJ face reference of kind ``key`` (``v``, ``vt``, ``vn``).

    Positive indices count from the file's first ``key`` line (up to ``total``), negative ones back
    from the last of the ``before`` defined above the face; 0 is invalid.
    """
    one, many = _OBJ_KINDS[key]
    if idx == 0:
        raise MeshError(
            where,
            f"line {line_no}: face {face_no} refers to {one} 0, but OBJ indices start at 1 "
            f"(negative ones count back from the last {one} defined)",
        )
    if idx > 0:
        if idx > total:
            raise MeshError(
                where,
                f"line {line_no}: face {face_no} refers to {one} {idx}, but the file defines only {total} {many} "
                "(OBJ indices are 1-based)",
            )
        return idx
    if -idx > before:
        raise MeshError(
            where,
            f"line {line_no}: face {face_no} refers to {one} {idx}, but only {before} {many} are defined before it "
            "(negative indices count back from there)",
        )
    return before + idx + 1


def _check_obj(where, text: str) -> tuple[np.ndarray, np.ndarray, str]:
    """Check an OBJ statement by statement (``#`` starts a comment).

    Returns:
      positions: (N, 3) float64 positions of the ``v`` lines in file order.
      triangles: (T, 3) int64 0-based into ``positions``, each face fan-triangulated, in file order.
      canonical: the same mesh as a text trimesh reads unambiguously: one statement per line,
        comments and the statements trimesh ignores dropped, ``v``/``vt``/``vn`` cut to the values
        used (x y z, u v, nx ny nz), negative face indices made absolute.

    Raises:
      MeshError naming the line: a ``v`` line with fewer than 3 coordinates or a non-numeric value
      (``vt``/``vn`` likewise); a face with fewer than 3 corners, an unreadable corner, corners of
      different forms, or an index that is 0 or out of range.
    """
    n_v = n_vt = n_vn = 0
    xyz: list[str] = []
    canonical: list[str] = []
    faces = _ObjFaces()
    for line_no, line in _obj_lines(text):
        if "#" in line:
            line = line[: line.index("#")]
        parts = line.split(None, 1)
        if not parts:
            continue
        key = parts[0]
        rest = parts[1].rstrip() if len(parts) > 1 else ""
        if key == "v":
            if not _XYZ.fullmatch(rest):  # not exactly three numbers: check, keep x y z
                rest = " ".join(_obj_values(where, line_no, f"vertex {n_v + 1}", rest, 3, "x y z")[:3])
            xyz.append(rest)
            canonical.append("v " + rest)
            n_v += 1
        elif key == "vn":
            if not _XYZ.fullmatch(rest):
                rest = " ".join(_obj_values(where, line_no, f"normal {n_vn + 1}", rest, 3, "nx ny nz")[:3])
            canonical.append("vn " + rest)
            n_vn += 1
        elif key == "vt":
            uv = _obj_values(where, line_no, f"texture coordinate {n_vt + 1}", rest, 1, "u [v [w]]")
            canonical.append(f"vt {uv[0]} {uv[1] if len(uv) > 1 else '0'}")
            n_vt += 1
        elif key == "f":
            match = _OBJ_FACE.fullmatch(rest)
            if match is None:
                _obj_bad_face(where, line_no, len(faces.rest) + 1, rest)
            faces.add(line_no, match.lastindex - 1, rest, len(canonical), (n_v, n_vt, n_vn))
            canonical.append("f " + rest)
        elif key in _OBJ_PASSED:
            canonical.append(f"{key} {rest}".strip())
    positions = np.fromstring(" ".join(xyz), sep=" ").reshape(-1, 3) if xyz else np.zeros((0, 3))
    triangles = faces.triangles(where, {"v": n_v, "vt": n_vt, "vn": n_vn}, canonical)
    return positions, triangles, "\n".join(canonical) + "\n"


class _ObjFaces:
    """The checked ``f`` statements of an OBJ, as parallel lists: line, form (index into
    :data:`_OBJ_FORMS`), corner text, place in the canonical text, and how many v / vt / vn lines
    precede it."""

    def __init__(self):
        self.line_no: list[int] = []
        self.form: list[int] = []
        self.rest: list[str] = []
        self.canonical_at: list[int] = []
        self.before: list[tuple[int, int, int]] = []

    def add(self, line_no: int, form: int, rest: str, canonical_at: int, before: tuple[int, int, int]):
        self.line_no.append(line_no)
        self.form.append(form)
        self.rest.append(rest)
        self.canonical_at.append(canonical_at)
        self.before.append(before)

    def triangles(self, where, totals: dict[str, int], canonical: list[str]) -> np.ndarray:
        """Resolve every reference (vectorised) and return the (T, 3) 0-based fan triangles in file order.

        Faces with negative indices get absolute ones in ``canonical`` (edited in place). On an
        index that is 0 or out of range, the first such face in the file is resolved corner by
        corner by :func:`_obj_index`, which raises its MeshError.
        """
        n_faces = len(self.rest)
        if not n_faces:
            return np.zeros((0, 3), np.int64)
        form = np.array(self.form)
        stride = np.array([len(f) for f in _OBJ_FORMS])[form]
        n_corners = np.array([len(rest.split()) for rest in self.rest])
        # Every corner's integers in file order (values beyond int64 saturate, so are out of range).
        ints = np.fromstring(" ".join(self.rest).replace("/", " "), sep=" ", dtype=np.int64)
        face_of = np.repeat(np.arange(n_faces), n_corners)
        corner_start = np.cumsum(n_corners) - n_corners
        corner = np.arange(face_of.size) - corner_start[face_of]
        int_at = (np.cumsum(n_corners * stride) - n_corners * stride)[face_of] + corner * stride[face_of]
        before = np.array(self.before, np.int64)
        absolute, negative, bad_face = {}, np.zeros(n_faces, bool), n_faces
        for k, key in enumerate(_OBJ_KINDS):
            slot = np.array([f.index(key) if key in f else -1 for f in _OBJ_FORMS])[form][face_of]
            has = slot >= 0
            idx = np.where(has, ints[int_at + np.maximum(slot, 0)], 1)
            res = np.where(idx < 0, before[face_of, k] + idx + 1, idx)
            bad = has & ((idx == 0) | (res < 1) | (res > totals[key]))
            if bad.any():
                bad_face = min(bad_face, int(face_of[np.argmax(bad)]))
            np.logical_or.at(negative, face_of, idx < 0)
            absolute[key] = res
        if bad_face < n_faces:
            keys = _OBJ_FORMS[self.form[bad_face]]
            ints_f = [int(t) for t in _OBJ_FACE_SEPARATORS.split(self.rest[bad_face])]
            for c in range(0, len(ints_f), len(keys)):
                for key, idx in zip(keys, ints_f[c : c + len(keys)]):
                    before_k = self.before[bad_face][list(_OBJ_KINDS).index(key)]
                    _obj_index(where, self.line_no[bad_face], bad_face + 1, key, idx, before_k, totals[key])
        for i in np.flatnonzero(negative):
            keys, rows = _OBJ_FORMS[self.form[i]], slice(corner_start[i], corner_start[i] + n_corners[i])
            joint = "//" if keys == ("v", "vn") else "/"
            corners = zip(*(absolute[key][rows].tolist() for key in keys))
            canonical[self.canonical_at[i]] = "f " + " ".join(joint.join(map(str, c)) for c in corners)
        # Fan triangles (c0, cj, cj+1), j = 1 … n − 2, of each face.
        v = absolute["v"] - 1
        n_tri = n_corners - 2
        tri_face = np.repeat(np.arange(n_faces), n_tri)
        j = np.arange(tri_face.size) - (np.cumsum(n_tri) - n_tri)[tri_face] + 1
        base = corner_start[tri_face]
        return np.stack([v[base], v[base + j], v[base + j + 1]], axis=1).astype(np.int64)


_OFF_HEADER = re.compile(r"(?:ST)?C?N?OFF", re.ASCII)  # OFF with optional texture/colour/normal columns


def _read_off(where, text: str) -> tuple[np.ndarray, np.ndarray]:
    """Read an ASCII OFF file: header, counts, then exactly the declared vertex and face lines.

    Returns (N, 3) float64 vertices and (T, 3) int64 triangles (faces fan-triangulated, in file
    order). ``#`` starts a comment; vertex lines may carry extra columns (colours, normals), face
    lines trailing colour values.
    """
    rows = [(line_no, line.split("#", 1)[0].split()) for line_no, line in enumerate(_lines(text), 1)]
    rows = [(line_no, tok) for line_no, tok in rows if tok]
    if not rows:
        raise MeshError(where, "has no OFF header (only comments or blank lines)")
    line_no, tok = rows[0]
    if not _OFF_HEADER.fullmatch(tok[0]):
        raise MeshError(where, f"line {line_no}: expected the OFF header (OFF, COFF, NOFF, ...), found {tok[0][:40]!r}")
    counts, data = tok[1:], rows[1:]
    if not counts:
        if not data:
            raise MeshError(where, "is truncated after the OFF header: no vertex and face counts")
        (line_no, counts), data = data[0], data[1:]
    if not (2 <= len(counts) <= 3 and all(_INTEGER.fullmatch(t) and int(t) >= 0 for t in counts)):
        raise MeshError(
            where,
            f"line {line_no}: expected the counts 'vertices faces [edges]' as non-negative integers, "
            f"found {' '.join(counts)[:60]!r}",
        )
    n_v, n_f = int(counts[0]), int(counts[1])
    if len(data) < n_v + n_f:
        raise MeshError(
            where,
            f"is truncated: the header declares {n_v} vertices and {n_f} faces, but only {len(data)} data lines follow",
        )
    if len(data) > n_v + n_f:
        raise MeshError(where, f"line {data[n_v + n_f][0]}: unexpected data after the {n_v} vertices and {n_f} faces the header declares")
    V = np.empty((n_v, 3), np.float64)
    for j, (line_no, tok) in enumerate(data[:n_v]):
        if len(tok) < 3:
            raise MeshError(where, f"line {line_no}: vertex {j} (0-based) has {len(tok)} value(s), expected x y z")
        V[j] = _numbers(where, line_no, f"vertex {j} (0-based)", tok)[:3]
    triangles: list[tuple[int, int, int]] = []
    for j, (line_no, tok) in enumerate(data[n_v:]):
        what = f"face {j} (0-based)"
        if not _INTEGER.fullmatch(tok[0]) or int(tok[0]) < 3:
            raise MeshError(where, f"line {line_no}: {what} starts with {tok[0][:40]!r}, expected its corner count (3 or more)")
        n = int(tok[0])
        if len(tok) < 1 + n:
            raise MeshError(where, f"line {line_no}: {what} declares {n} corners but lists {len(tok) - 1} value(s)")
        corners = []
        for t in tok[1 : 1 + n]:
            if not _INTEGER.fullmatch(t) or not 0 <= int(t) < n_v:
                raise MeshError(
                    where, f"line {line_no}: {what} refers to vertex {t[:40]!r}, but the file has {n_v} vertices (0-based indices)"
                )
            corners.append(int(t))
        _numbers(where, line_no, what, tok[1 + n :])  # trailing colour values
        triangles.extend(_fan(corners))
    return V, _triangle_array(triangles)


_PLY_TYPES = {
    "char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4", "float": "f4", "double": "f8",
    "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2", "int32": "i4", "uint32": "u4", "int64": "i8", "uint64": "u8",
    "float16": "f2", "float32": "f4", "float64": "f8",
}  # fmt: skip
_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
_PLY_FACE_LISTS = ("vertex_indices", "vertex_index")


@dataclasses.dataclass
class _PlyElement:
    """One ``element`` of a PLY header: name, row count, header line and properties (name, dtype,
    and for a list the dtype of its length, else None)."""

    name: str
    count: int
    line_no: int
    properties: list[tuple[str, np.dtype, np.dtype | None]] = dataclasses.field(default_factory=list)


def _ply_header(where, data: bytes) -> tuple[str, list[_PlyElement], int, int]:
    """Parse a PLY header strictly: (format, elements, byte offset of the data, lines in the header).

    Raises a MeshError "could not be read as PLY (line N: …)" for anything but the ``ply`` and
    ``format`` lines, ``comment``/``obj_info``, ``element NAME COUNT``, ``property TYPE NAME``,
    ``property list COUNT_TYPE TYPE NAME`` and ``end_header``; and without a ``vertex`` element with
    x, y, z, or a ``face`` element without a vertex_indices list.
    """

    def bad(line_no: int | None, message: str) -> MeshError:
        return MeshError(where, f"could not be read as PLY ({'' if line_no is None else f'line {line_no}: '}{message})")

    elements: list[_PlyElement] = []
    fmt = None
    offset = line_no = 0
    while True:
        end = data.find(b"\n", offset)
        if end < 0:
            raise bad(None, "the header has no end_header line; is the file truncated?")
        raw, offset, line_no = data[offset:end], end + 1, line_no + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise bad(line_no, "the header is not ASCII text") from None
        tok = line.split()
        if line_no == 1:
            if line != "ply":
                raise bad(1, f"expected 'ply', found {line[:40]!r}")
        elif line_no == 2:
            if len(tok) != 3 or tok[0] != "format" or tok[1] not in _PLY_FORMATS:
                raise bad(2, f"expected 'format ascii|binary_little_endian|binary_big_endian 1.0', found {line[:60]!r}")
            fmt = tok[1]
        elif not tok:
            raise bad(line_no, "a blank line in the header")
        elif tok[0] in ("comment", "obj_info"):
            continue
        elif tok == ["end_header"]:
            break
        elif tok[0] == "element":
            if len(tok) != 3 or not _INTEGER.fullmatch(tok[2]) or int(tok[2]) < 0:
                raise bad(line_no, f"expected 'element NAME COUNT' with a non-negative count, found {line[:60]!r}")
            if any(e.name == tok[1] for e in elements):
                raise bad(line_no, f"element {tok[1]!r} is declared twice")
            elements.append(_PlyElement(tok[1], int(tok[2]), line_no))
        elif tok[0] == "property":
            if not elements:
                raise bad(line_no, "a property before any element")
            if len(tok) == 3 and tok[1] in _PLY_TYPES:
                prop = (tok[2], np.dtype(_PLY_TYPES[tok[1]]), None)
            elif len(tok) == 5 and tok[1] == "list" and _PLY_TYPES.get(tok[2], "f")[0] in "iu" and tok[3] in _PLY_TYPES:
                prop = (tok[4], np.dtype(_PLY_TYPES[tok[3]]), np.dtype(_PLY_TYPES[tok[2]]))
            else:
                raise bad(line_no, f"expected 'property TYPE NAME' or 'property list COUNT_TYPE TYPE NAME', found {line[:60]!r}")
            elements[-1].properties.append(prop)
        else:
            raise bad(line_no, f"unknown header line {line[:60]!r}")
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None or not {"x", "y", "z"} <= {name for name, _, count in vertex.properties if count is None}:
        raise bad(None, "the header declares no 'vertex' element with x, y, z properties")
    face = next((e for e in elements if e.name == "face"), None)
    if face is not None and not any(name in _PLY_FACE_LISTS and count is not None for name, _, count in face.properties):
        raise bad(face.line_no, "the 'face' element has no vertex_indices list property")
    return fmt, elements, offset, line_no


def _ply_value(where, line_no: int, what: str, tok: str, dtype: np.dtype) -> int | float:
    """One PLY value of ``dtype`` (a Python int or float), or a MeshError naming the line."""
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        if not _INTEGER.fullmatch(tok) or not info.min <= int(tok) <= info.max:
            raise MeshError(where, f"line {line_no}: {what} has {tok[:40]!r} where a {dtype.name} integer belongs")
        return int(tok)
    return _numbers(where, line_no, what, [tok])[0]


def _ply_row(where, line_no: int, what: str, tok: list[str], element: _PlyElement) -> dict[str, list]:
    """The values of one ASCII PLY row by property name (a list per property), all tokens used."""
    values, pos = {}, 0
    for name, dtype, count_dtype in element.properties:
        n = 1
        if count_dtype is not None:
            if pos >= len(tok):
                break
            n = _ply_value(where, line_no, what, tok[pos], count_dtype)
            if n < 0:
                raise MeshError(where, f"line {line_no}: {what} has a negative list length {n}")
            pos += 1
        if pos + n > len(tok):
            pos += n
            break
        values[name] = [_ply_value(where, line_no, what, t, dtype) for t in tok[pos : pos + n]]
        pos += n
    if pos != len(tok) or len(values) != len(element.properties):
        short = len(values) < len(element.properties) or pos > len(tok)
        raise MeshError(
            where,
            f"line {line_no}: {what} has {len(tok)} value(s), "
            f"{'too few for its properties' if short else 'more than its properties take'} "
            "(do the header's counts match the data?)",
        )
    return values


def _check_ply(where, data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """Check a PLY file; for ASCII data return the (N, 3) positions and (T, 3) triangles it describes.

    The header is checked for every format (binary data is left to trimesh, which checks its length).
    ASCII data has one row per line, as trimesh reads it: each element's rows must hold exactly the
    values its properties take, face corners must be valid 0-based vertices, and nothing but blank
    lines may follow the last element. Coordinates are rounded to their declared type, as trimesh
    stores them.
    """
    fmt, elements, offset, header_lines = _ply_header(where, data)
    if fmt != "ascii":
        return None
    try:
        rows = data[offset:].decode("utf-8").splitlines()
    except UnicodeDecodeError:
        raise MeshError(where, "the ASCII PLY data is not text (invalid UTF-8)") from None
    n_v = next(e.count for e in elements if e.name == "vertex")
    positions = np.zeros((0, 3), np.float64)
    triangles: list[tuple[int, int, int]] = []
    start = 0
    for element in elements:
        if start + element.count > len(rows):
            raise MeshError(
                where,
                f"is truncated: element {element.name!r} declares {element.count} rows, but only "
                f"{max(len(rows) - start, 0)} lines follow for it",
            )
        columns = {"x": [], "y": [], "z": []}
        for j, line in enumerate(rows[start : start + element.count]):
            line_no = header_lines + start + j + 1
            what = f"{element.name} {j} (0-based)"
            values = _ply_row(where, line_no, what, line.split(), element)
            if element.name == "vertex":
                for c in "xyz":
                    columns[c].extend(values[c])
            elif element.name == "face":
                corners = next(values[name] for name in _PLY_FACE_LISTS if name in values)
                if len(corners) < 3:
                    raise MeshError(where, f"line {line_no}: {what} has {len(corners)} corner(s), a face needs at least 3")
                outside = [v for v in corners if not 0 <= v < n_v]
                if outside:
                    raise MeshError(
                        where, f"line {line_no}: {what} refers to vertex {outside[0]}, but the file has {n_v} vertices (0-based indices)"
                    )
                triangles.extend(_fan(corners))
        if element.name == "vertex":
            dtypes = {name: dtype for name, dtype, _ in element.properties}
            positions = np.stack([np.asarray(columns[c], dtypes[c]).astype(np.float64) for c in "xyz"], axis=1)
        start += element.count
    extra = next((i for i, line in enumerate(rows[start:]) if line.strip()), None)
    if extra is not None:
        raise MeshError(
            where,
            f"line {header_lines + start + extra + 1}: unexpected data after the last element "
            f"{elements[-1].name!r} (do the header's counts match the data?)",
        )
    return positions.reshape(-1, 3), _triangle_array(triangles)


def _clean(
    raw_V: np.ndarray,
    raw_F: np.ndarray,
    uv: np.ndarray | None,
    *,
    where,
    normalize: bool,
    up: str | None,
    strict_manifold: bool,
    file_positions: np.ndarray | None = None,
) -> Mesh:
    raw_V = np.asarray(raw_V, np.float64)
    raw_F = np.asarray(raw_F)
    if raw_V.ndim != 2 or raw_V.shape[1] != 3:
        raise MeshError(where, f"vertices must have shape (V, 3), got {raw_V.shape}")
    if raw_F.size == 0 and raw_V.shape[0] == 0:
        raise MeshError(where, "has no vertices and no faces that could be read: is it a mesh in the format its extension names?")
    if raw_F.size == 0:
        raise MeshError(where, f"has no faces ({raw_V.shape[0]} vertices only: a point cloud cannot be deformed)")
    if raw_F.ndim != 2 or raw_F.shape[1] != 3:
        raise MeshError(where, f"faces must have shape (F, 3) triangles, got {raw_F.shape}")
    if not np.issubdtype(raw_F.dtype, np.integer):
        raise MeshError(where, f"faces must be integers, got dtype {raw_F.dtype}")
    raw_F = raw_F.astype(np.int64)
    out_of_range = np.nonzero(((raw_F < 0) | (raw_F >= raw_V.shape[0])).any(axis=1))[0]
    if out_of_range.size:
        f = int(out_of_range[0])
        raise MeshError(
            where,
            f"face {f} (0-based) refers to vertex {raw_F[f].tolist()} but the mesh has {raw_V.shape[0]} vertices "
            f"({out_of_range.size} such faces)",
        )
    used = np.zeros(raw_V.shape[0], bool)
    used[raw_F.ravel()] = True
    bad_v = np.nonzero(used & ~np.isfinite(raw_V).all(axis=1))[0]
    if bad_v.size:
        v = int(bad_v[0])
        raise MeshError(where, f"vertex {v} (0-based) has non-finite coordinates {raw_V[v].tolist()} ({bad_v.size} such vertices)")

    # Merge by exact position (UV seams duplicate positions bit for bit).
    used_idx = np.nonzero(used)[0]
    uniq, inverse = np.unique(raw_V[used_idx], axis=0, return_inverse=True)
    raw_to_uniq = np.full(raw_V.shape[0], -1, np.int64)
    raw_to_uniq[used_idx] = inverse.reshape(-1)
    F = raw_to_uniq[raw_F]

    # Degenerate faces: repeated vertices after merging, or (near-)zero area. The test is
    # scale-invariant, so it runs on the positions scaled by a power of two into [-1, 1] (an exact
    # scaling): squares and cross products of coordinates near 1e±300 would overflow or underflow.
    unit = np.ldexp(uniq, -np.frexp(np.max(np.abs(uniq)))[1])
    p0, p1, p2 = unit[F[:, 0]], unit[F[:, 1]], unit[F[:, 2]]
    cross = np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1)
    longest = np.max(np.stack([np.sum((p1 - p0) ** 2, 1), np.sum((p2 - p1) ** 2, 1), np.sum((p0 - p2) ** 2, 1)]), axis=0)
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])
    degenerate = repeated | (cross <= DEGENERATE_SIN * longest)
    n_degenerate = int(degenerate.sum())
    if n_degenerate == F.shape[0]:
        raise MeshError(where, f"all {F.shape[0]} faces are degenerate (zero area or repeated vertices)")

    # Duplicate faces (same vertex set, any order or orientation): keep the first.
    keep = ~degenerate
    key = np.sort(F, axis=1)
    idx_keep = np.nonzero(keep)[0]
    _, first = np.unique(key[idx_keep], axis=0, return_index=True)
    dup_mask = np.ones(idx_keep.size, bool)
    dup_mask[first] = False
    n_duplicate = int(dup_mask.sum())
    keep[idx_keep[dup_mask]] = False

    # Compact: only vertices referenced by kept faces.
    F_kept = F[keep]
    ref = np.zeros(uniq.shape[0], bool)
    ref[F_kept.ravel()] = True
    uniq_to_merged = np.cumsum(ref) - 1
    uniq_to_merged[~ref] = -1
    V = uniq[ref]
    F_kept = uniq_to_merged[F_kept]
    raw_to_merged = np.where(raw_to_uniq >= 0, uniq_to_merged[np.maximum(raw_to_uniq, 0)], -1)
    if file_positions is None:
        file_to_merged = raw_to_merged
    else:  # exact positions: trimesh parses the same text into the same doubles
        lookup = {tuple(p): int(m) for p, m in zip(uniq.tolist(), uniq_to_merged.tolist())}
        file_to_merged = np.array([lookup.get(tuple(p), -1) for p in file_positions.tolist()], np.int64)

    # Non-manifold edges: an undirected edge shared by more than two faces.
    edges = np.sort(np.concatenate([F_kept[:, [0, 1]], F_kept[:, [1, 2]], F_kept[:, [2, 0]]]), axis=1)
    e_uniq, e_count = np.unique(edges, axis=0, return_counts=True)
    nonmanifold = e_uniq[e_count > 2]
    if nonmanifold.size:
        listed = ", ".join(f"({a}, {b})" for a, b in nonmanifold[:5].tolist())
        more = f" and {nonmanifold.shape[0] - 5} more" if nonmanifold.shape[0] > 5 else ""
        msg = f"{nonmanifold.shape[0]} non-manifold edge(s) shared by more than two faces: {listed}{more} (merged vertex indices)"
        if strict_manifold:
            raise MeshError(where, msg + "; repair the mesh or load with strict_manifold=False")
        warnings.warn(
            f"{where or '<arrays>'}: {msg}; the cotangent operators are defined there, but expect artefacts",
            stacklevel=3,
        )

    R = _rotation_for_up(up, where)
    V_rot = V @ R.T
    if normalize:
        lo, hi = V_rot.min(axis=0), V_rot.max(axis=0)
        # Halve first: lo + hi and hi - lo overflow near the float64 limit (and halving is exact).
        center = lo / 2.0 + hi / 2.0
        scale = float(np.max(hi / 2.0 - lo / 2.0))
        if not scale > 0:
            raise MeshError(where, "has zero extent (all vertices coincide)")
    else:
        center, scale = np.zeros(3), 1.0
    with np.errstate(over="ignore", invalid="ignore"):
        V_norm = (V_rot - center) / scale
    if not np.isfinite(V_norm).all():
        raise MeshError(
            where,
            f"coordinates cannot be normalised in float64 (extent {scale:.3g} around {center.tolist()}: "
            "the positions relative to the centre overflow)",
        )

    source = MeshSource(
        path=None if where is None else str(where),
        raw_vertices=raw_V,
        raw_faces=raw_F,
        uv=uv,
        raw_to_merged=raw_to_merged,
        kept_faces=keep,
        rotation=R,
        center=center,
        scale=scale,
        n_degenerate=n_degenerate,
        n_duplicate=n_duplicate,
        nonmanifold_edges=nonmanifold,
        file_to_merged=file_to_merged,
    )
    return Mesh(vertices=V_norm, faces=F_kept.astype(np.int32), source=source)


def load_mesh(
    path: str | os.PathLike,
    *,
    normalize: bool = True,
    up: str | None = None,
    strict_manifold: bool = False,
) -> Mesh:
    """Load and clean a triangle mesh (OBJ, PLY, OFF, STL, GLB/GLTF) for geometry.

    Args:
      path: the mesh file.
      normalize: centre on the bounding-box centre and scale into [-1, 1]³ (undone by :func:`save_mesh`).
      up: the file's up axis (``"x"``, ``"y"``, ``"z"``, optionally negated) to re-orient to +y.
      strict_manifold: raise on non-manifold edges instead of warning.

    Returns:
      A :class:`Mesh` with vertices merged by position, degenerate and duplicate faces removed
      (counted in ``mesh.source``), several connected components allowed.

    Raises:
      MeshError: the file is missing, empty, unsupported or unreadable; malformed text (a vertex
        line with fewer than 3 numbers, an OBJ face index 0 or out of range, PLY/OFF counts that
        do not match the data, a truncated file); has no faces; has non-finite coordinates, or
        coordinates that cannot be normalised; all faces degenerate; non-manifold edges with
        ``strict_manifold=True``. The message names the file and the line or face/vertex.
    """
    path = Path(path)
    raw_V, raw_F, uv, file_positions = _read_file(path)
    return _clean(
        raw_V, raw_F, uv, where=path, normalize=normalize, up=up, strict_manifold=strict_manifold, file_positions=file_positions
    )


def mesh_from_arrays(
    vertices: Float[np.ndarray, "R 3"],
    faces: Int[np.ndarray, "Fr 3"],
    *,
    uv: Float[np.ndarray, "R 2"] | None = None,
    normalize: bool = False,
    up: str | None = None,
    strict_manifold: bool = False,
    name: str | None = None,
) -> Mesh:
    """Build a cleaned :class:`Mesh` from arrays, with the same checks as :func:`load_mesh`."""
    return _clean(
        np.asarray(vertices), np.asarray(faces), uv, where=name, normalize=normalize, up=up, strict_manifold=strict_manifold
    )


def _write_obj(path: Path, V: np.ndarray, F: np.ndarray, uv: np.ndarray | None) -> None:
    lines = ["# written by posealign_jax\n"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in V.tolist()]
    if uv is not None:
        lines += [f"vt {u:.9g} {w:.9g}\n" for u, w in uv.tolist()]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}\n" for a, b, c in (F + 1).tolist()]
    else:
        lines += [f"f {a} {b} {c}\n" for a, b, c in (F + 1).tolist()]
    path.write_text("".join(lines))


def save_mesh(
    path: str | os.PathLike,
    mesh: Mesh,
    vertices: Float[np.ndarray, "V 3"] | None = None,
    *,
    normalized: bool = False,
    overwrite: bool = False,
) -> Path:
    """Write ``mesh`` with new merged-layout ``vertices`` in the source's layout.

    The file gets the source's raw vertex layout, UVs and face order (faces removed at load time as
    degenerate or duplicate are written too, moved with their vertices), in the original coordinate
    frame unless ``normalized=True``. OBJ keeps UVs; other formats go through trimesh.

    Args:
      path: output file (.obj, .ply, .off, .stl, .glb).
      mesh: the loaded mesh (its ``source`` fixes the layout); a mesh without a source is written as is.
      vertices: (V, 3) positions in the normalised frame; defaults to ``mesh.vertices``.
      normalized: write the normalised frame instead of the file's frame.
      overwrite: replace an existing file (otherwise an existing file is an error).
    """
    path = Path(path)
    if path.suffix.lower() not in SUPPORTED_SUFFIXES:
        raise MeshError(path, f"cannot write {path.suffix or '(no suffix)'}; use one of {', '.join(SUPPORTED_SUFFIXES)}")
    if path.exists() and not overwrite:
        raise MeshError(path, "already exists; pass overwrite=True to replace it")
    V = np.asarray(mesh.vertices if vertices is None else vertices, np.float64)
    if V.shape != (mesh.n_vertices, 3):
        raise MeshError(path, f"vertices must have shape {(mesh.n_vertices, 3)}, got {V.shape}")
    if not np.isfinite(V).all():
        raise MeshError(path, "refusing to write non-finite vertex positions")
    src = mesh.source
    if src is None:
        raw_V, raw_F, uv = V, np.asarray(mesh.faces, np.int64), None
    else:
        moved = V if normalized else src.to_file_frame(V)
        if normalized:
            fallback = (src.raw_vertices @ src.rotation.T - src.center) / src.scale
        else:
            fallback = src.raw_vertices
        referenced = src.raw_to_merged >= 0
        raw_V = np.where(referenced[:, None], moved[np.maximum(src.raw_to_merged, 0)], fallback)
        raw_F, uv = src.raw_faces, src.uv
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".obj":
        _write_obj(path, raw_V, raw_F, uv)
    else:
        trimesh.Trimesh(raw_V, raw_F, process=False).export(str(path))
    return path
