"""``python -m posealign_jax.drag``: drag handle vertices of a mesh, keep anchors, write the results.

Example::

    python -m posealign_jax.drag --mesh vase1.obj --handle 12,13:0.2,0.1,0 --anchor 0,1,2 \\
        --representation both --out runs/drag/vase1

writes ``laplacian.<ext>`` and/or ``jacobian.<ext>`` (the source's faces, UVs and coordinate frame),
``drag.png`` (source | Laplacian | Jacobian, handles red, anchors green, the drag as an arrow) and
``drag.json`` (constraints, errors, solver iterations and wall times). Every user error is one line
on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from . import cli
from .cli import USAGE_ERROR, UsageError  # noqa: F401 (the exit status of bad input)


def _parser() -> argparse.ArgumentParser:
    p = cli.Parser(
        prog="python -m posealign_jax.drag",
        description="Drag handle vertices of a mesh while anchors stay fixed; the rest follows a "
        "Laplacian (biharmonic-like) or Jacobian (harmonic-like) representation.",
    )
    p.add_argument("--mesh", required=True, type=Path, help="mesh file (OBJ, PLY, OFF, STL, GLB)")
    p.add_argument(
        "--handle",
        action="append",
        default=[],
        metavar="IDX[,IDX...]:dx,dy,dz",
        help="handle vertices (0-based indices in the file's own vertex order) and their displacement "
        "in normalised units (the mesh is scaled into [-1, 1]^3 for the solve); repeatable",
    )
    p.add_argument(
        "--anchor",
        action="append",
        default=[],
        metavar="IDX[,IDX...]",
        help="vertices kept at their source positions (0-based file indices); repeatable",
    )
    p.add_argument("--representation", choices=("laplacian", "jacobian", "both"), default="both")
    p.add_argument("--solver", choices=("gauss_newton", "adam"), default="gauss_newton")
    p.add_argument("--regularization", type=float, default=None, help="weight of the pull toward the source representation")
    p.add_argument("--up", default=None, help="the file's up axis (x, y, z, -x, -y, -z), re-oriented to +y")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/drag/<mesh name>); must not exist")
    p.add_argument("--overwrite", action="store_true", help="write into an existing output folder, replacing its files")
    p.add_argument("--picture-size", type=int, default=360, help="pixels per picture panel")
    return p


def _indices(text: str, what: str) -> list[int]:
    items = [s.strip() for s in text.split(",")]
    if not text.strip() or any(not s for s in items):
        raise UsageError(f"{what} {text!r}: expected comma-separated vertex indices such as 10,11,12")
    out = []
    for s in items:
        if not s.isdigit():
            raise UsageError(f"{what} {text!r}: {s!r} is not a non-negative integer vertex index")
        out.append(int(s))
    return out


def parse_handle(text: str) -> tuple[list[int], tuple[float, float, float]]:
    """``"IDX[,IDX…]:dx,dy,dz"`` → (file indices, displacement)."""
    if text.count(":") != 1:
        raise UsageError(f"--handle {text!r}: expected IDX[,IDX...]:dx,dy,dz (one ':')")
    idx_text, disp_text = text.split(":")
    idx = _indices(idx_text, "--handle")
    parts = disp_text.split(",")
    try:
        disp = tuple(float(s) for s in parts)
    except ValueError:
        raise UsageError(f"--handle {text!r}: displacement {disp_text!r} must be three numbers dx,dy,dz") from None
    if len(disp) != 3 or not all(math.isfinite(x) for x in disp):
        raise UsageError(f"--handle {text!r}: displacement {disp_text!r} must be three finite numbers dx,dy,dz")
    return idx, disp


def file_to_merged(mesh) -> np.ndarray:
    """(N,) merged vertex of each vertex in the file's own order (an OBJ's ``v`` lines); -1 where no face uses it."""
    return np.asarray(mesh.source.file_to_merged, np.int64)


def _to_merged(mesh, table: np.ndarray, file_idx: int, what: str) -> int:
    """Map a 0-based file vertex index to the merged vertex, or a UsageError."""
    if file_idx >= table.shape[0]:
        raise UsageError(f"{what} vertex {file_idx} is out of range: {mesh.source.path} has {table.shape[0]} vertices (0-based indices)")
    merged = int(table[file_idx])
    if merged < 0:
        raise UsageError(f"{what} vertex {file_idx} is not used by any (non-degenerate) face of {mesh.source.path}")
    return merged


def resolve_constraints(mesh, handle_args: list[str], anchor_args: list[str]):
    """File-index arguments → merged (handles, displacements, anchors) and the file index of each."""
    if not handle_args:
        raise UsageError("no --handle given: drag needs at least one handle vertex")
    table = file_to_merged(mesh)
    handles: dict[int, tuple[tuple[float, float, float], int]] = {}
    for text in handle_args:
        idx, disp = parse_handle(text)
        for i in idx:
            m = _to_merged(mesh, table, i, "handle")
            if m in handles and handles[m][0] != disp:
                raise UsageError(
                    f"handle vertex {i} (same position as vertex {handles[m][1]}) is given two displacements {handles[m][0]} and {disp}"
                )
            handles.setdefault(m, (disp, i))
    anchors: dict[int, int] = {}
    for text in anchor_args:
        for i in _indices(text, "--anchor"):
            m = _to_merged(mesh, table, i, "anchor")
            if m in handles:
                raise UsageError(f"vertex {i} is both a handle and an anchor (contradictory constraints)")
            anchors.setdefault(m, i)
    h = np.array(sorted(handles), np.int64)
    disp = np.array([handles[m][0] for m in h], np.float64).reshape(-1, 3)
    a = np.array(sorted(anchors), np.int64)
    return h, disp, a, [handles[m][1] for m in h], [anchors[m] for m in a]


def run(args: argparse.Namespace) -> dict:
    """Load, solve, write meshes + picture + summary; returns the summary (UsageError on bad input)."""
    import jax

    from .geometry import MeshError, load_mesh, poisson_system, save_mesh
    from .pipeline import DragConfig, DragError, drag, drag_picture

    out = args.out if args.out is not None else Path("runs") / "drag" / args.mesh.stem
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder")
    if out.exists() and not args.overwrite:
        raise UsageError(f"--out {out} already exists; pass --overwrite to write into it")
    if args.picture_size < 32:
        raise UsageError(f"--picture-size {args.picture_size} is too small (at least 32)")
    if args.regularization is not None and not (math.isfinite(args.regularization) and args.regularization > 0):
        raise UsageError(f"--regularization {args.regularization} must be a positive number")
    try:
        mesh = load_mesh(args.mesh, up=args.up)
    except MeshError as exc:
        raise UsageError(str(exc)) from None
    h, disp, a, h_file, a_file = resolve_constraints(mesh, args.handle, args.anchor)
    suffix = args.mesh.suffix.lower() if args.mesh.suffix.lower() != ".gltf" else ".glb"
    reps = ("laplacian", "jacobian") if args.representation == "both" else (args.representation,)
    options = {} if args.regularization is None else {"regularization": args.regularization}

    # 1e-4 anchor accuracy needs float64. Set globally for the solve (and restored): the Poisson
    # solve's host callback runs on an XLA thread that does not see the thread-local
    # ``jax.enable_x64`` context manager and would receive float32 right-hand sides.
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        V0 = np.asarray(mesh.vertices)
        targets = V0[h] + disp
        system = poisson_system(V0, mesh.faces)
        results = {}
        for rep in reps:
            cfg = DragConfig(representation=rep, solver=args.solver, **options)
            try:
                results[rep] = drag(mesh, h, targets, a, system=system, config=cfg)
            except DragError as exc:  # non-finite results or an unsettled solve: one line, exit 2
                raise UsageError(str(exc)) from None
        deformed = {rep: np.asarray(res.vertices) for rep, res in results.items()}
    finally:
        jax.config.update("jax_enable_x64", previous)

    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "mesh": str(args.mesh),
        "solver": args.solver,
        "handles": [{"vertex": i, "displacement": list(d)} for i, d in zip(h_file, disp.tolist())],
        "anchors": a_file,
        "units": "normalised (mesh scaled into [-1, 1]^3)",
        "results": {},
    }
    for rep, res in results.items():
        try:
            path = save_mesh(out / f"{rep}{suffix}", mesh, deformed[rep], overwrite=args.overwrite)
        except MeshError as exc:  # e.g. positions that overflow in the file's frame
            raise UsageError(str(exc)) from None
        summary["results"][rep] = {
            "file": path.name,
            "handle_error": res.handle_error,
            "anchor_error": res.anchor_error,
            "iterations": res.iterations,
            "wall_time_s": res.wall_time,
        }
    titles = {"laplacian": "Laplacian", "jacobian": "Jacobian"}
    panels = [("source", V0)] + [(titles[rep], deformed[rep]) for rep in reps]
    picture = drag_picture(mesh.faces, panels, V0, h, targets, a, size=args.picture_size)
    picture.save(out / "drag.png")
    summary["picture"] = "drag.png"
    cli.write_json(out / "drag.json", summary)  # strict JSON: a non-finite number is written as null
    return summary


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0, or 2 after a one-line error on stderr)."""

    def body() -> int:
        summary = run(_parser().parse_args(argv))
        for rep, res in summary["results"].items():
            print(
                f"{rep}: handle error {res['handle_error']:.2e}, anchor error {res['anchor_error']:.2e}, "
                f"{res['iterations']} iterations, {res['wall_time_s']:.2f} s -> {res['file']}"
            )
        return 0

    return cli.run_main("drag", body)


if __name__ == "__main__":
    sys.exit(main())
