"""The run report: ``OUT/index.html``, one page that shows every prompt of a finished run folder, offline.

:func:`write_report` builds the page from the files a run wrote (so it can be re-run on an old folder), and
``run_job`` calls it once the run's outputs and its final status are written. Per prompt the page shows the renders
(source | Stage I | final, ``renders.png``), ``turntable.gif`` and ``loss.png`` by relative path, the metrics of
``metrics.json`` with the clean-mesh gates marked pass or fail, and a 3D viewer: the source and the final mesh side by
side, one orbit camera for both (drag either view; wheel to zoom; double-click to reset).

Layout, beside the run's own files::

    OUT/index.html                     the page (static HTML, no inline script)
    OUT/_report/viewer.js, report.css  the WebGL viewer and the style (package data: ``pipeline/report_assets``)
    OUT/_report/_source.mesh.js        the source mesh (OUT/source.obj)
    OUT/_report/<slug>.mesh.js         each prompt's final mesh (OUT/<slug>/mesh.obj)

Why scripts: a page opened from ``file://`` cannot ``fetch()`` its neighbours in Chromium, but it can load
``<script src>``. Each ``.mesh.js`` assigns one record to ``window.POSEALIGN_MESHES``: the vertex count ``vertices``,
the face count ``faces``, ``v`` the (vertices, 3) positions as base64 little-endian float32, ``f`` the (faces, 3)
vertex indices as base64 little-endian ``uint16`` (when every index fits) or ``uint32`` (``index`` says which), or
``f: null`` with ``faces_of: "_source"`` when the faces are the source's (as ``run`` writes them): about 6 bytes of
positions and 6-12 bytes of indices per face before base64's 4/3, so a 100k-face mesh is ~2.4 MB and each further
prompt on it ~0.8 MB. Positions are in the file's frame (OBJ ``v`` lines, the layout ``save_mesh`` writes); the page
orbits about the run's up axis (OUT/config.json's ``mesh.up``, default +y). The ``_`` prefix keeps the names apart
from prompt slugs, which never start with one.

The viewers are lazy (a WebGL context is created and the mesh script loaded only when a viewer scrolls into view, and
at most a few viewers hold contexts at once), so a run of 50 prompts stays usable; ``report_assets/viewer.js`` says
how, and which ``data-*`` attributes expose the cameras (the browser test drives them).

Bad or missing files never stop the page: a missing or unreadable picture, ``metrics.json``, mesh or config is named
on the page as missing, and the rest is shown.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import shutil
import time
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ._folder import CONFIG, REPORT, REPORT_ASSETS, SOURCE, prompt_slugs

#: The static files copied into OUT/_report (from ``pipeline/report_assets``).
ASSETS = ("viewer.js", "report.css")
#: The registry key and script of the source mesh (a name no prompt slug can take).
SOURCE_KEY = "_source"
#: Each prompt folder's pictures, as (file, caption).
PICTURES = (
    ("renders.png", "source | Stage I | final, four fixed views"),
    ("turntable.gif", "the final mesh turning"),
    ("loss.png", "per-step losses of both stages"),
)
#: The viewer's orbit basis for each up axis of the file: (side, up) unit vectors, the rows of the rotation that
#: ``geometry.load_mesh(up=...)`` applies (side becomes +x, up becomes +y, side × up = front becomes +z).
ORBIT_BASIS = {
    "y": ((1, 0, 0), (0, 1, 0)), "-y": ((1, 0, 0), (0, -1, 0)),
    "z": ((1, 0, 0), (0, 0, 1)), "-z": ((1, 0, 0), (0, 0, -1)),
    "x": ((0, -1, 0), (1, 0, 0)), "-x": ((0, 1, 0), (-1, 0, 0)),
}
#: The metrics table: (label, key in metrics.json, the source's key or None, format).
METRIC_ROWS = (
    ("CLIP score", "clip_score", "clip_score_source", "{:.3f}"),
    ("Gaussian curvature similarity", "gaussian_curvature_similarity", None, "{:.3f}"),
    ("mean aspect ratio", "mean_aspect_ratio", "source_mean_aspect_ratio", "{:.3f}"),
    ("self-intersection ratio", "self_intersection_ratio", "source_self_intersection_ratio", "{:.4f}"),
    ("volume ratio (final / source)", "volume_ratio", None, "{:.3f}"),
    ("species accuracy", "species_accuracy", "source_species_accuracy", "{:.2f}"),
    ("voted species", "voted_species", None, "{}"),
    ("pose kept", "pose_kept", None, "{:.2f}"),
    ("voted pose", "voted_pose", "source_pose", "{}"),
    ("LPIPS", "lpips", None, "{:.3f}"),
)


class ReportWarning(UserWarning):
    """A run's report page could not be written; the run's own outputs are complete (``run_job`` warns, never fails)."""


def write_report(out_dir: str | os.PathLike) -> Path:
    """Write ``OUT/index.html`` (and ``OUT/_report/``) for the run folder ``out_dir``; returns the page's path.

    The prompts are OUT/config.json's (``prompts``: text and slug); without a readable config.json, every sub-folder
    that holds a ``metrics.json`` or ``mesh.obj``. Files that are missing or unreadable are marked so on the page;
    nothing in the folder but the report is written or changed. OUT/_report is replaced as a whole, and the page is
    written last, atomically (a temporary file, then a rename).

    Args:
      out_dir: a run folder (``run_job``'s or ``python -m posealign_jax.run``'s ``--out``).

    Returns:
      ``out_dir / "index.html"``.

    Raises:
      ValueError: ``out_dir`` is not a folder. OSError: the report cannot be written there.
    """
    out = Path(out_dir)
    if not out.is_dir():
        raise ValueError(f"write_report: {out} is not a folder")
    run_doc, run_problem = _read_json(out / CONFIG)
    staging = out / (REPORT_ASSETS + ".tmp")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        page = _write_assets(out, staging, run_doc, run_problem)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    assets = out / REPORT_ASSETS
    shutil.rmtree(assets, ignore_errors=True)
    staging.rename(assets)
    target = out / REPORT
    tmp = target.with_name(REPORT + ".tmp")
    tmp.write_text(page, encoding="utf-8")
    tmp.replace(target)
    return target


def _write_assets(out: Path, staging: Path, run_doc: dict[str, Any] | None, run_problem: str | None) -> str:
    """Write the report's scripts and style into ``staging``; returns the page's HTML."""
    prompts = _prompts(out, run_doc)
    up = _dict(_dict(run_doc).get("mesh")).get("up") or "y"
    side, up_vec = ORBIT_BASIS.get(str(up).lower().lstrip("+"), ORBIT_BASIS["y"])
    for name in ASSETS:
        (staging / name).write_bytes(resources.files(__package__).joinpath("report_assets", name).read_bytes())
    source, source_problem = _read_mesh(out / SOURCE)
    if source is not None:
        (staging / f"{SOURCE_KEY}.mesh.js").write_text(_mesh_script(SOURCE_KEY, *source), encoding="ascii")
    # the final meshes share the source's faces (run writes them so): their records then hold positions only
    sections, rows = [], []
    for index, (text, slug) in enumerate(prompts):
        folder = out / slug
        metrics, metrics_problem = _read_json(folder / "metrics.json")
        final, final_problem = _read_mesh(folder / "mesh.obj")
        final_key = None
        if final is not None:
            V, F = final
            shared = source is not None and len(V) == len(source[0]) and np.array_equal(F, source[1])
            final_key = slug
            (staging / f"{slug}.mesh.js").write_text(_mesh_script(slug, V, F, faces_of=SOURCE_KEY if shared else None),
                                                     encoding="ascii")
        viewer = _viewer(source_problem, final_problem, slug=final_key, side=side, up=up_vec)
        sections.append(_section(index, text, slug, folder, metrics, metrics_problem, viewer))
        rows.append(_summary_row(index, text, metrics))
    return _page(out, run_doc, run_problem, rows, sections, n_faces=None if source is None else len(source[1]))


# --- reading the run folder ---------------------------------------------------------------------------------------------


def _read_json(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """(the JSON object in ``path``, None) or (None, why it cannot be used)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None, f"{path.name}: missing"
    except (OSError, ValueError) as err:
        return None, f"{path.name}: unreadable ({type(err).__name__}: {err})"
    if not isinstance(doc, dict):
        return None, f"{path.name}: unreadable (not a JSON object)"
    return doc, None


def _prompts(out: Path, run_doc: dict[str, Any] | None) -> list[tuple[str, str]]:
    """(prompt text, folder name) of each prompt of the run, in order."""
    listed = (run_doc or {}).get("prompts")
    if isinstance(listed, list) and listed:
        texts = [str(p.get("text", "")) if isinstance(p, dict) else str(p) for p in listed]
        fallback = prompt_slugs(texts)
        slugs = [str(p.get("slug") or s) if isinstance(p, dict) else s for p, s in zip(listed, fallback)]
        # a slug is a folder name inside OUT: keep only plain names
        return [(t, s if s == Path(s).name and s not in ("", ".", "..") else f) for t, s, f in zip(texts, slugs, fallback)]
    found = []
    for p in sorted(out.iterdir()) if out.is_dir() else []:
        if p.is_dir() and ((p / "metrics.json").is_file() or (p / "mesh.obj").is_file()):
            metrics, _ = _read_json(p / "metrics.json")
            found.append((str((metrics or {}).get("prompt") or p.name), p.name))
    return found


def read_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(V, F) of an OBJ file as written: (n, 3) float64 positions of its ``v`` lines and (m, 3) int64 0-based
    indices of its ``f`` lines (polygons fanned; ``i/t/n`` corners and negative indices read). No merging, cleaning
    or normalisation: the layout ``save_mesh`` writes, vertex for vertex. A file of triangles with positive indices
    (what ``run`` writes) is read at once with numpy; any other goes line by line.

    Raises:
      ValueError: a malformed ``v`` or ``f`` line (named by its line number), an index out of range, no faces, or a
        non-finite coordinate. OSError: the file cannot be read.
    """
    path = Path(path)
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    v_lines = [line[2:] for line in lines if line.startswith("v ")]
    f_lines = [line[2:] for line in lines if line.startswith("f ")]
    numbers = " ".join(v_lines).split()
    corners = " ".join(f_lines).split()
    V = F = None
    if len(numbers) == 3 * len(v_lines) and len(corners) == 3 * len(f_lines):
        try:
            V = np.array(numbers, np.float64).reshape(-1, 3)
            F = np.array([c.partition("/")[0] for c in corners], np.int64).reshape(-1, 3) - 1
        except ValueError:
            V = F = None
        if F is not None and len(F) and F.min() < 0:  # 0 or negative (relative) indices: read line by line
            V = F = None
    if V is None:
        V, F = _read_obj_lines(path, lines)
    if not len(F):
        raise ValueError(f"{path}: no faces")
    if F.min() < 0 or F.max() >= len(V):
        bad = int(np.flatnonzero((F < 0).any(1) | (F >= len(V)).any(1))[0])
        raise ValueError(f"{path}: face {bad} indexes a vertex outside the file's {len(V)}")
    if not np.isfinite(V).all():
        raise ValueError(f"{path}: non-finite vertex coordinates")
    return V, F


def _read_obj_lines(path: Path, lines: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_obj` statement by statement: extra vertex values ignored, polygons fanned, negative indices."""
    positions: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    for line_no, line in enumerate(lines, 1):
        if line.startswith("v "):
            parts = line.split()
            try:
                positions.append([float(parts[1]), float(parts[2]), float(parts[3])])
            except (IndexError, ValueError):
                raise ValueError(f"{path}: line {line_no}: bad vertex {line.strip()!r}") from None
        elif line.startswith("f "):
            try:
                idx = [int(c.split("/", 1)[0]) for c in line.split()[1:]]
            except ValueError:
                raise ValueError(f"{path}: line {line_no}: bad face {line.strip()!r}") from None
            if len(idx) < 3:
                raise ValueError(f"{path}: line {line_no}: a face needs 3 corners, got {len(idx)}")
            if 0 in idx:
                raise ValueError(f"{path}: line {line_no}: OBJ indices start at 1, got 0")
            n = len(positions)
            idx = [i - 1 if i > 0 else n + i for i in idx]  # OBJ: 1-based, or negative = relative to the end
            faces.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
    return np.asarray(positions, np.float64).reshape(-1, 3), np.asarray(faces, np.int64).reshape(-1, 3)


def _read_mesh(path: Path) -> tuple[tuple[np.ndarray, np.ndarray] | None, str | None]:
    """((V, F), None) of an OBJ, or (None, why it cannot be shown)."""
    try:
        return read_obj(path), None
    except FileNotFoundError:
        return None, f"{path.name}: missing"
    except (OSError, ValueError) as err:
        return None, f"{path.name}: unreadable ({str(err).removeprefix(f'{path}: ')})"


def _image_problem(path: Path) -> str | None:
    """None when ``path`` is a readable image, else why not (checked with PIL, so the page never shows a broken one)."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        return f"{path.name}: missing"
    try:
        with Image.open(path) as img:
            img.verify()
        with Image.open(path) as img:  # verify() checks the structure only; a truncated file fails to decode here
            img.load()
    except (OSError, ValueError, UnidentifiedImageError, SyntaxError) as err:
        return f"{path.name}: unreadable ({type(err).__name__})"
    return None


# --- the mesh scripts ---------------------------------------------------------------------------------------------------


def _mesh_script(key: str, V: np.ndarray, F: np.ndarray, *, faces_of: str | None = None) -> str:
    """The JS file of one mesh's record (see the module docstring): (n, 3) positions ``V`` and (m, 3) faces ``F``;
    with ``faces_of`` the faces are not written, only their count: they are that record's (which must have ``F``)."""
    V = np.ascontiguousarray(V, "<f4")
    record: dict[str, Any] = {"vertices": int(len(V)), "faces": int(len(F)), "v": base64.b64encode(V.tobytes()).decode("ascii")}
    if faces_of is not None:
        record.update(f=None, faces_of=faces_of)
    else:
        dtype = "<u2" if len(V) <= 0xFFFF else "<u4"
        record.update(f=base64.b64encode(np.ascontiguousarray(F, dtype).tobytes()).decode("ascii"),
                      index="uint16" if dtype == "<u2" else "uint32")
    return (f"/* posealign_jax run report: mesh {key}, base64 little-endian arrays (pipeline/_report.py) */\n"
            f"(window.POSEALIGN_MESHES = window.POSEALIGN_MESHES || {{}})[{json.dumps(key)}] = "
            f"{json.dumps(record, separators=(',', ':'))};\n")


# --- the page -----------------------------------------------------------------------------------------------------------


def _dict(value: Any) -> dict[str, Any]:
    """``value`` where it is a JSON object, else {} (a field of an unexpected shape is shown as absent)."""
    return value if isinstance(value, dict) else {}


def _list(value: Any) -> list[Any]:
    return value if isinstance(value, list) else ([] if value in (None, "", False) else [value])


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _fmt(value: Any, fmt: str = "{:.4g}") -> str:
    """A metric's text: numbers with ``fmt``, None/NaN as a dash."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, float)):
        try:
            return fmt.format(value)
        except (ValueError, TypeError):
            return str(value)
    return str(value)


def _missing(problem: str) -> str:
    return f'<p class="missing" data-missing="{_e(problem.split(":", 1)[0])}">{_e(problem)}</p>'


def _badge(ok: Any) -> str:
    if ok is True:
        return '<span class="badge pass">pass</span>'
    if ok is False:
        return '<span class="badge fail">fail</span>'
    return '<span class="badge unknown">unknown</span>'


def _viewer(source_problem: str | None, final_problem: str | None, *, slug: str | None, side, up) -> str:
    def view(label: str, key: str | None, problem: str | None) -> str:
        if key is None:
            return f'<div class="view">{_missing(problem or "mesh: missing")}<span class="label">{_e(label)}</span></div>'
        return (f'<div class="view" tabindex="0" data-mesh-key="{_e(key)}" data-mesh-script="{REPORT_ASSETS}/{_e(key)}.mesh.js">'
                f'<canvas aria-label="{_e(label)} mesh, 3D view"></canvas><span class="label">{_e(label)}</span></div>')

    xyz = lambda v: ",".join(str(c) for c in v)  # noqa: E731
    return (f'<div class="viewer" data-state="idle" data-up="{xyz(up)}" data-side="{xyz(side)}">'
            + view("source", None if source_problem else SOURCE_KEY, source_problem)
            + view("final", slug, final_problem)
            + '<p class="viewer-note">drag either view to orbit both · wheel: zoom · double-click: reset · arrow keys '
              'when focused</p></div>')


def _metrics_table(metrics: dict[str, Any]) -> str:
    rows = []
    for label, key, source_key, fmt in METRIC_ROWS:
        if metrics.get(key) is None and (source_key is None or metrics.get(source_key) is None):
            continue
        src = "" if source_key is None else _fmt(metrics.get(source_key), fmt)
        rows.append(f'<tr data-metric="{key}"><th>{_e(label)}</th><td class="num">{_e(_fmt(metrics.get(key), fmt))}</td>'
                    f'<td class="num">{_e(src)}</td></tr>')
    steps, planned, wall = (_dict(metrics.get(k)) for k in ("steps_run", "steps_planned", "wall_time_s"))
    for n, name in ((1, "Stage I"), (2, "Stage II")):
        key = f"stage{n}"
        if steps.get(key) is not None:
            plan, t = planned.get(key), wall.get(key)
            rows.append(f'<tr data-metric="steps_{key}"><th>{name} steps</th><td class="num">{_e(_fmt(steps[key], "{}"))}'
                        f'{"" if plan is None else " / " + _e(_fmt(plan, "{}"))}</td>'
                        f'<td class="num">{"" if t is None else _e(_fmt(t, "{:.1f}")) + " s"}</td></tr>')
    head = '<tr><th>metric</th><th>final</th><th>source</th></tr>'
    return f'<table class="metrics">{head}{"".join(rows)}</table>'


def _gates_table(metrics: dict[str, Any]) -> str:
    """The clean-mesh gates of ``metrics["gates"]`` (``metrics.clean_mesh_gates``): each marked pass or fail, with
    the figure it judged and its limit."""
    from ..metrics import GATE_ASPECT, GATE_SELF_INTERSECTION, GATE_VOLUME_BAND

    gates = metrics.get("gates")
    if not isinstance(gates, dict):
        return _missing("gates: not in metrics.json")
    lo, hi = GATE_VOLUME_BAND
    f = lambda v: _fmt(v, "{:.3g}")  # noqa: E731
    rows = (
        ("aspect", "aspect ratio", f"mean aspect ratio {f(metrics.get('mean_aspect_ratio'))}, at most "
                                   f"{f(gates.get('aspect_limit'))} ({GATE_ASPECT:g}× the source's)"),
        ("self_intersection", "self-intersections",
         f"{f(metrics.get('self_intersection_ratio'))} of the faces, at most {f(gates.get('self_intersection_limit'))} "
         f"(the source's + {GATE_SELF_INTERSECTION:.0%})"),
        ("volume", "volume", f"{f(gates.get('volume_vs_reference'))}× the reference, within {lo:g}–{hi:g}× "
                             f"(reference: {gates.get('volume_reference', '–')})"),
        ("clean", "clean mesh", "all three gates pass"),
    )
    body = "".join(f'<tr data-gate="{key}" data-pass="{_e(str(gates.get(key)).lower())}"><th>{_e(label)}</th>'
                   f'<td>{_badge(gates.get(key))}</td><td>{_e(what)}</td></tr>' for key, label, what in rows)
    return f'<table class="gates"><tr><th>gate</th><th></th><th>what it judged</th></tr>{body}</table>'


def _section(index: int, text: str, slug: str, folder: Path, metrics: dict[str, Any] | None, metrics_problem: str | None,
             viewer: str) -> str:
    parts = [f'<section class="prompt" id="prompt-{index}" data-slug="{_e(slug)}">',
             f'<h2>{index + 1}. “{_e(text)}” <code>{_e(slug)}/</code></h2>']
    if metrics is not None:
        failures = _list(metrics.get("failures"))
        if metrics.get("failed") or failures:
            parts.append('<ul class="failures">' + "".join(f"<li>{_e(f)}</li>" for f in failures) + "</ul>")
    parts.append(viewer)
    pictures = []
    for name, caption in PICTURES:
        problem = _image_problem(folder / name)
        if problem:
            pictures.append(f"<figure>{_missing(problem)}<figcaption>{_e(caption)}</figcaption></figure>")
        else:
            pictures.append(f'<figure><img src="{_e(slug)}/{name}" alt="{_e(caption)}" loading="lazy">'
                            f"<figcaption>{_e(name)}: {_e(caption)}</figcaption></figure>")
    parts.append('<div class="pictures">' + "".join(pictures) + "</div>")
    if metrics is None:
        parts.append(_missing(metrics_problem or "metrics.json: missing"))
    else:
        parts.append('<div class="tables"><div><h3>metrics</h3>' + _metrics_table(metrics) + "</div>"
                     '<div><h3>clean-mesh gates</h3>' + _gates_table(metrics) + "</div></div>")
        parts.append("<details><summary>metrics.json</summary><pre>" + _e(json.dumps(metrics, indent=2)) + "</pre></details>")
    parts.append("</section>")
    return "".join(parts)


def _summary_row(index: int, text: str, metrics: dict[str, Any] | None) -> str:
    m = metrics or {}
    gates = _dict(m.get("gates"))
    status = "metrics missing" if metrics is None else ("failed" if m.get("failed") else "done")
    cells = [f'<td><a href="#prompt-{index}">{_e(text)}</a></td>', f"<td>{_e(status)}</td>",
             f"<td>{_badge(gates.get('clean')) if metrics is not None else ''}</td>"]
    cells += [f'<td class="num">{_e(_fmt(m.get(k), fmt))}</td>'
              for k, fmt in (("clip_score", "{:.3f}"), ("species_accuracy", "{:.2f}"), ("pose_kept", "{:.2f}"))]
    return "<tr>" + "".join(cells) + "</tr>"


def _page(out: Path, run_doc: dict[str, Any] | None, run_problem: str | None, rows: Sequence[str], sections: Sequence[str],
          *, n_faces: int | None) -> str:
    from .. import __version__

    doc = run_doc or {}
    settings = _dict(doc.get("settings"))
    rc = _dict(settings.get("run_config"))
    mesh = _dict(doc.get("mesh"))
    default = _dict(mesh.get("default"))
    source = mesh.get("path") or (f"the default {default.get('species', '')} ({default.get('pose', '')})".replace("_", " ")
                                  if default else "–")
    facts = [("status", doc.get("status", "–")), ("preset", settings.get("preset", "–")), ("source", source),
             ("faces", mesh.get("n_faces", n_faces if n_faces is not None else "–")),
             ("seed", settings.get("seed", "–"))]
    for n in (1, 2):
        st = rc.get(f"stage{n}")
        if isinstance(st, dict):
            facts.append((f"Stage {'I' * n}", f"{st.get('steps', '–')} steps, {st.get('views', '–')} views, "
                                             f"{st.get('resolution', '–')}²"))
    models = _dict(doc.get("models"))
    facts += [("diffusion", models.get("diffusion", "–")), ("CLIP", models.get("clip", "–")),
              ("started", doc.get("started", "–")), ("finished", doc.get("finished", "–"))]
    if isinstance(doc.get("wall_time_s"), (int, float)):
        facts.append(("wall time", f"{doc['wall_time_s']:.0f} s"))
    fact_html = " ".join(f"<span><b>{_e(k)}</b>: {_e(v)}</span>" for k, v in facts)
    notes = [] if run_problem is None else [_missing(run_problem + "; the prompts are the folders that hold outputs")]
    failures = _list(doc.get("failures"))
    if failures:
        notes.append('<ul class="failures">' + "".join(f"<li>{_e(f)}</li>" for f in failures) + "</ul>")
    summary = ('<nav><table class="summary"><tr><th>prompt</th><th>status</th><th>clean mesh</th><th>CLIP</th>'
               f'<th>species</th><th>pose kept</th></tr>{"".join(rows)}</table></nav>') if rows else "<p>no prompt outputs found</p>"
    title = f"PoseAlign run: {out.resolve().name}"
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_e(title)}</title>"
        f'<link rel="stylesheet" href="{REPORT_ASSETS}/report.css">'
        f'<script src="{REPORT_ASSETS}/viewer.js" defer></script></head>\n<body>'
        f'<header><h1>{_e(title)}</h1><p class="run-facts">{fact_html}</p>{"".join(notes)}</header>\n'
        + summary + "\n" + "\n".join(sections)
        + f'\n<footer><p class="viewer-note">written by posealign_jax {_e(__version__)} (pipeline.write_report) at '
          f'{_e(time.strftime("%Y-%m-%dT%H:%M:%S%z"))}</p></footer>\n</body></html>\n'
    )
