"""A sweep: a grid of jobs — meshes × presets × seeds (× guidance scales) — each cell one ``run_job`` of every prompt
of the grid (one vmap), written into its own run folder, resumable, split over processes, collected into one table.

The grid is a TOML file (read with the stdlib ``tomllib``)::

    meshes = ["default", "cow.obj", {path = "horse.glb", up = "z", name = "horse"}]
    prompts = ["a giraffe", "a pig"]
    seeds = [0, 1]
    presets = ["posealign", "no_sharing"]
    guidance_scales = [5.0, 20.0]   # optional: one cell per scale (traced: no recompilation)

    [settings]                      # optional: Job fields applied to every cell
    stage1_steps = 40
    stage2_steps = 120

- ``meshes``: file paths (relative to the grid file's folder), ``"default"`` for the embedded sitting horse, or
  tables ``{path, up, name, region, region_rings}``; a mesh's name (``name``, else its file's stem, slugified) starts
  its cells' ids; ``region`` (a file, ``Job.region``) deforms only that part of it.
- Every axis is a non-empty list without repeats; ``guidance_scales`` may be left out (the preset's or the bundle's
  recommended scale). Presets without a diffusion stage (``textdeformer``) ignore the scale: they get one cell.
- ``[settings]`` takes :class:`~posealign_jax.pipeline.Job` field names (``stage1_steps``, ``views``, ``resolution``,
  ``guidance_scale`` when there is no ``guidance_scales`` axis, ``model``, ``clip`` — paths relative to the grid's
  folder —, ``picture_size``, ...). The axes' own fields (``mesh``, ``prompts``, ``seed``, ``preset``), ``up``
  (per mesh) and ``devices`` (the machine's: ``run_sweep(devices=)``, ``--devices``) are refused there. A setting
  that a preset has no use for (``stage1_steps`` without a Stage I, ``regularizer_weight`` without a regulariser,
  ``rotation_weight`` without Jacobians) is left out of that preset's cells; one that no preset of the grid uses is
  refused.

Every check — keys, types, presets, meshes (each is loaded), each cell's settings (``Job`` and ``resolve_config``'s
checks), prompts — is done by :func:`load_grid` / :func:`make_grid`, before any model loads; failures are one-line
:class:`GridError`\\ s.

The sweep folder::

    DIR/sweep.json       the grid as given and every cell (id, axes, Job fields); the marker of a sweep folder
    DIR/grid.toml        a copy of the grid file (when the sweep was started from one)
    DIR/cells/<id>/      each cell's run folder (``run_job``'s layout), id ``<mesh>__<preset>__s<seed>[__g<scale>]``
    DIR/table.csv        :func:`collect_sweep`: one row per (cell, prompt), ``ROW_COLUMNS``
    DIR/table.md         the summary per (mesh, preset, scale) over seeds and prompts, then every row
    DIR/index.html       every cell's renders, linked to its folder and its report page

A finished cell (its config.json says ``done``, or ``failed`` by a non-finite stop, and every prompt has its
metrics.json) is skipped; any other (stopped, interrupted, killed while ``running``, failed by an error) is resumed
from its checkpoints with ``resume=True``. ``shard=(i, n)`` runs the cells whose position in the ids' sorted order is
``i`` modulo ``n``: shards share nothing but the folder (one shared DIR, or several whose ``cells/`` are copied together
before collecting), and their union is the grid. A sweep folder accepts only its own grid, or a grid that extends it
with new cells (every earlier cell unchanged).

A row is a **hit** when its species accuracy and pose kept are both at least ``HIT_SPECIES`` / ``HIT_POSE``, its mesh
passes every clean-mesh gate (``metrics.clean_mesh_gates``) and its prompt did not stop on a non-finite value; a gate
failure is a miss whatever the evaluator says.
"""

from __future__ import annotations

import csv
import dataclasses
import html
import io
import json
import math
import os
import tomllib
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..cli import SEEDS
from .._io import jsonable, write_json
from ._config import PRESETS, preset as preset_config
from ._folder import CONFIG, LOCK, REPORT, TOOL, _read_marker, slugify
from ._inputs import JobError, check_prompts, load_source, needs
from ._job import _APPLIES, _REFUSED, RECOMMENDED_SETTINGS, Job, _devices, _load_region, check_job, resolve_config, run_job

#: sweep.json's ``tool``: the marker of a sweep folder.
SWEEP_TOOL = "posealign_jax.sweep"
FORMAT = 1
SWEEP_FILE, GRID_COPY, CELLS = "sweep.json", "grid.toml", "cells"
TABLE_CSV, TABLE_MD, INDEX = "table.csv", "table.md", "index.html"
#: The grid file's keys; ``guidance_scales`` and ``settings`` may be left out.
AXES = ("meshes", "prompts", "seeds", "presets", "guidance_scales")
GRID_KEYS = (*AXES, "settings")
MESH_KEYS = ("path", "up", "name", "region", "region_rings")
#: The string that names the embedded default source (a sitting horse) in ``meshes``.
DEFAULT_MESH = "default"
#: A hit needs at least this species accuracy and this pose-kept rate (and a clean mesh).
HIT_SPECIES, HIT_POSE = 0.75, 0.75
#: Job fields the grid's axes set, and what ``[settings]`` says when given one.
_NOT_SETTINGS = {
    "mesh": "give it as the meshes axis",
    "prompts": "give it as the prompts axis",
    "seed": "give it as the seeds axis",
    "preset": "give it as the presets axis",
    "up": "give it per mesh: meshes = [{path = \"...\", up = \"z\"}]",
    "region": "give it per mesh: meshes = [{path = \"...\", region = \"...npy\"}]",
    "region_rings": "give it per mesh: meshes = [{path = \"...\", region = \"...npy\", region_rings = 2}]",
    "devices": "a machine's setting, not the grid's: give --devices on the command line (run_sweep(devices=))",
}
#: metrics.json's figures in every row (and table.csv's columns after the cell's own), in order.
METRIC_COLUMNS = (
    "species", "species_accuracy", "pose_kept", "voted_species", "voted_pose", "source_pose",
    "volume_ratio", "mean_aspect_ratio", "self_intersection_ratio", "gaussian_curvature_similarity", "clip_score",
)
GATE_COLUMNS = ("aspect_limit", "self_intersection_limit", "volume_vs_reference", "gates", "clean", "hit")
SOURCE_COLUMNS = ("source_species_accuracy", "source_mean_aspect_ratio", "source_self_intersection_ratio", "clip_score_source")
#: table.csv's header: one row per (cell, prompt).
ROW_COLUMNS = ("cell", "mesh", "preset", "seed", "guidance_scale", "prompt", "status", *METRIC_COLUMNS, *GATE_COLUMNS,
               *SOURCE_COLUMNS)
#: The summary's figures: (row key, the column's name in table.md, the source mesh's key or its identity value).
SUMMARY_COLUMNS = (
    ("species_accuracy", "species acc.", "source_species_accuracy"),
    ("pose_kept", "pose kept", "—"),
    ("volume_ratio", "volume / source", "1"),
    ("mean_aspect_ratio", "mean aspect ratio", "source_mean_aspect_ratio"),
    ("self_intersection_ratio", "self-intersection", "source_self_intersection_ratio"),
    ("gaussian_curvature_similarity", "curvature sim.", "1"),
    ("clip_score", "CLIP score", "clip_score_source"),
)


class GridError(JobError):
    """A bad grid file, a bad shard or a sweep folder that is not this grid's, as one line naming it."""


@dataclasses.dataclass(frozen=True)
class GridMesh:
    """One entry of ``meshes``: its name (the cells' id prefix), file (None: the embedded default), up axis, and the
    region to deform (``Job.region``, ``Job.region_rings``; None: the whole mesh)."""

    name: str
    path: Path | None
    up: str | None
    region: Path | None = None
    region_rings: int | None = None


@dataclasses.dataclass(frozen=True)
class GridCell:
    """One cell: its id (its folder's name), its axes' values and the job it runs (every prompt of the grid)."""

    id: str
    mesh: GridMesh
    preset: str
    seed: int
    guidance_scale: float | None
    job: Job


@dataclasses.dataclass(frozen=True)
class Grid:
    """A checked grid (:func:`load_grid`, :func:`make_grid`).

    Attributes:
      meshes, prompts, seeds, presets, guidance_scales (None: no such axis), settings: the grid's axes and settings
      (paths resolved). cells: every cell, in the grid's order (meshes, then presets, scales, seeds).
      document: the grid as given (sweep.json keeps it). source: the grid file, when read from one.
    """

    meshes: tuple[GridMesh, ...]
    prompts: tuple[str, ...]
    seeds: tuple[int, ...]
    presets: tuple[str, ...]
    guidance_scales: tuple[float, ...] | None
    settings: Mapping[str, Any]
    cells: tuple[GridCell, ...]
    document: Mapping[str, Any]
    source: Path | None = None


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """What :func:`run_sweep` did for its shard.

    Attributes:
      out: the sweep folder. shard: (index, count). cells: this shard's cell ids, in the order run.
      ran, resumed, skipped: the ids run from the start, continued from a checkpoint, and found finished.
      failed: ids of finished cells with a prompt that stopped on a non-finite value (their rows are misses).
      stopped: the sweep ended early (``stop_after``); run it again to continue.
    """

    out: Path
    shard: tuple[int, int]
    cells: tuple[str, ...]
    ran: tuple[str, ...]
    resumed: tuple[str, ...]
    skipped: tuple[str, ...]
    failed: tuple[str, ...]
    stopped: bool = False


@dataclasses.dataclass(frozen=True)
class SweepTable:
    """What :func:`collect_sweep` read: one row per (cell, prompt) (``ROW_COLUMNS``), the summary per (mesh, preset,
    scale), the cells not finished, and the files written."""

    rows: tuple[dict[str, Any], ...]
    summary: tuple[dict[str, Any], ...]
    unfinished: tuple[str, ...]
    files: tuple[Path, ...]


# --- the grid ----------------------------------------------------------------------------------------------------------


def load_grid(path: str | os.PathLike) -> Grid:
    """The grid of a TOML file, checked (module docstring); relative paths are the file's folder's.

    Raises:
      GridError: an unreadable file, bad TOML, unknown keys, wrong types, empty or repeated axes, unknown presets, a
        missing or unreadable mesh, a bad setting, a prompt the models cannot take — one line, before any model loads.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise GridError(f"{path}: cannot be read ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise GridError(f"{path}: not a UTF-8 text file") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise GridError(f"{path}: not valid TOML ({err})") from None
    return make_grid(doc, root=path.parent, source=path)


def make_grid(document: Mapping[str, Any], *, root: str | os.PathLike = ".", source: str | os.PathLike | None = None) -> Grid:
    """The grid of a parsed document (what ``tomllib`` gives), checked like :func:`load_grid`; relative paths are
    ``root``'s. ``source`` names the grid file in error messages and in sweep.json."""
    where = str(source) if source is not None else "grid"
    root = Path(root)

    def fail(message: str):
        raise GridError(f"{where}: {message}")

    if not isinstance(document, Mapping):
        fail("the grid must be a table of keys")
    unknown = [k for k in document if k not in GRID_KEYS]
    if unknown:
        fail(f"unknown key {unknown[0]!r} (a grid has {', '.join(GRID_KEYS)})")
    for key in ("meshes", "prompts", "seeds", "presets"):
        if key not in document:
            fail(f"no {key!r}: give a list, e.g. {_EXAMPLES[key]}")
    axes = {key: _axis(document, key, fail) for key in AXES if key in document}
    meshes = tuple(_mesh(entry, i, root, fail) for i, entry in enumerate(axes["meshes"]))
    names = [m.name for m in meshes]
    for name in names:
        if names.count(name) > 1:
            fail(f"meshes: two meshes are named {name!r}: give them distinct names, e.g. {{path = \"...\", name = \"...\"}}")
    prompts = tuple(_typed(p, str, f"prompts[{i}]", "a string", fail) for i, p in enumerate(axes["prompts"]))
    seeds = tuple(_typed(s, int, f"seeds[{i}]", "an integer", fail) for i, s in enumerate(axes["seeds"]))
    for i, s in enumerate(seeds):
        if s not in SEEDS:
            fail(f"seeds[{i}] = {s} is out of range: a seed is a 64-bit signed integer (|seed| < 2**63)")
    presets = tuple(_typed(p, str, f"presets[{i}]", "a preset name", fail) for i, p in enumerate(axes["presets"]))
    for p in presets:
        if p not in PRESETS:
            fail(f"presets: unknown preset {p!r} (presets: {', '.join(PRESETS)})")
    scales = None
    if "guidance_scales" in axes:
        scales = tuple(float(_typed(g, float, f"guidance_scales[{i}]", "a number", fail)) for i, g in enumerate(axes["guidance_scales"]))
        for g in scales:
            if not (math.isfinite(g) and g > 0):
                fail(f"guidance_scales: {g}: give positive numbers")
        labels = [_scale_label(g) for g in scales]
        if len(set(labels)) < len(labels):
            fail(f"guidance_scales: {', '.join(map(str, scales))} give the same cell ids; give scales that differ more")
    settings = _settings(document.get("settings", {}), root, fail, has_scales=scales is not None)
    unused = [k for k in settings if not any(_applies(k, p) for p in presets)]
    if unused:
        fail(f"settings: {unused[0]} applies to none of the presets {', '.join(presets)}")
    for m in meshes:  # each mesh (and its region) is read now, so a bad one fails before any model loads
        try:
            mesh, _ = load_source(m.path, m.up)
            _load_region(Job(mesh=m.path, up=m.up, region=m.region, region_rings=m.region_rings), mesh)
        except JobError as err:
            fail(f"meshes: {m.name}: {err}")
    cells = []
    for m in meshes:
        for p in presets:
            diffusion = needs(preset_config(p))[0]
            for g in (scales if scales is not None and diffusion else (None,)):
                for s in seeds:
                    cells.append(_cell(m, p, s, g, prompts, settings, fail))
    grid_doc = jsonable(dict(document))
    return Grid(meshes=meshes, prompts=prompts, seeds=seeds, presets=presets, guidance_scales=scales, settings=settings,
                cells=tuple(cells), document=grid_doc, source=None if source is None else Path(source))


_EXAMPLES = {"meshes": '["default"]', "prompts": '["a giraffe", "a pig"]', "seeds": "[0, 1]", "presets": '["posealign"]'}


def _axis(document: Mapping[str, Any], key: str, fail) -> list:
    values = document[key]
    if not isinstance(values, list):
        fail(f"{key} must be a list, e.g. {key} = {_EXAMPLES.get(key, '[5.0, 20.0]')}; got {type(values).__name__} {values!r}")
    if not values:
        fail(f"{key} is empty: give at least one value")
    seen = []
    for v in values:
        marker = json.dumps(jsonable(v), sort_keys=True, default=str)
        if marker in seen:
            fail(f"{key}: {v!r} is given twice")
        seen.append(marker)
    return values


def _typed(value: Any, kind: type, what: str, described: str, fail) -> Any:
    """``value`` when it is a ``kind`` (an int for a float; never a bool for a number)."""
    ok = isinstance(value, kind) and not isinstance(value, bool)
    if kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok:
        fail(f"{what} must be {described}, got {type(value).__name__} {value!r}")
    if kind is str and not value.strip():
        fail(f"{what} is empty")
    return value


def _mesh(entry: Any, i: int, root: Path, fail) -> GridMesh:
    what = f"meshes[{i}]"
    if isinstance(entry, str):
        entry = {"path": entry}
    if not isinstance(entry, Mapping):
        fail(f"{what} must be a path or a table {{{', '.join(MESH_KEYS)}}}, got {type(entry).__name__} {entry!r}")
    unknown = [k for k in entry if k not in MESH_KEYS]
    if unknown:
        fail(f"{what}: unknown key {unknown[0]!r} (a mesh has {', '.join(MESH_KEYS)})")
    if "path" not in entry:
        fail(f"{what}: no path")
    text = _typed(entry["path"], str, f"{what}.path", "a path", fail)
    up = None if entry.get("up") is None else _typed(entry["up"], str, f"{what}.up", "an axis such as 'z'", fail)
    name = entry.get("name")
    if name is not None:
        name = _typed(name, str, f"{what}.name", "a string", fail)
    region = entry.get("region")
    if region is not None:
        region = (root / _typed(region, str, f"{what}.region", "a path", fail)).resolve()
    rings = entry.get("region_rings")
    if rings is not None:
        rings = _typed(rings, int, f"{what}.region_rings", "an integer", fail)
    extra = {"region": region, "region_rings": rings}
    if text == DEFAULT_MESH:
        return GridMesh(name=slugify(name or DEFAULT_MESH), path=None, up=up, **extra)
    path = (root / text).resolve()
    if not path.is_file():
        fail(f"{what}: {path}: file not found" if not path.exists() else f"{what}: {path} is not a file")
    return GridMesh(name=slugify(name or path.stem), path=path, up=up, **extra)


def _setting_kinds() -> dict[str, str]:
    """Job fields that ``[settings]`` takes, and their kind: "int", "float", "pair" (two numbers) or "str"."""
    kinds = {}
    hints = typing.get_type_hints(Job)
    for f in dataclasses.fields(Job):
        if f.name in _NOT_SETTINGS:
            continue
        args = set(typing.get_args(hints[f.name])) - {type(None)} or {hints[f.name]}
        if args == {int}:
            kinds[f.name] = "int"
        elif args == {float}:
            kinds[f.name] = "float"
        elif args == {str}:
            kinds[f.name] = "str"
        elif args == {tuple[float, float]}:
            kinds[f.name] = "pair"
    return kinds


SETTING_KINDS = _setting_kinds()
_PATH_SETTINGS = ("model", "clip")


def _settings(table: Any, root: Path, fail, *, has_scales: bool) -> dict[str, Any]:
    if not isinstance(table, Mapping):
        fail(f"settings must be a table ([settings]), got {type(table).__name__} {table!r}")
    out = {}
    for key, value in table.items():
        if key in _NOT_SETTINGS:
            fail(f"settings: {key} is not a setting: {_NOT_SETTINGS[key]}")
        if key == "guidance_scale" and has_scales:
            fail("settings: guidance_scale and the guidance_scales axis both given: give one")
        kind = SETTING_KINDS.get(key)
        if kind is None:
            fail(f"settings: unknown setting {key!r} (settings: {', '.join(sorted(SETTING_KINDS))})")
        what = f"settings.{key}"
        if kind == "int":
            value = _typed(value, int, what, "an integer", fail)
        elif kind == "float":
            value = float(_typed(value, float, what, "a number", fail))
        elif kind == "str":
            value = _typed(value, str, what, "a string", fail)
            if key in _PATH_SETTINGS and value != "tiny":
                value = str((root / value).resolve())
        else:
            if not (isinstance(value, list) and len(value) == 2):
                fail(f"{what} must be two numbers [LO, HI], got {value!r}")
            value = tuple(float(_typed(v, float, what, "two numbers [LO, HI]", fail)) for v in value)
        out[key] = value
    return out


def _applies(field: str, preset: str) -> bool:
    """Whether the preset has a use for the Job setting ``field`` (a stage setting of a stage it lacks, or a
    regulariser/Jacobian setting it has no regulariser/Jacobians for, it has not; the rest always)."""
    config = preset_config(preset)
    rows = [row for row in RECOMMENDED_SETTINGS if row[0] == field]
    if not rows:
        return True
    for _, _, stages, _, applies in rows:
        for n in stages:
            st = getattr(config, f"stage{n}")
            if st is not None and (applies not in _REFUSED or _APPLIES[applies](st)):
                return True
    return False


def _scale_label(scale: float) -> str:
    return f"{scale:g}".replace("+", "")


def cell_id(mesh: str, preset: str, seed: int, guidance_scale: float | None = None) -> str:
    """A cell's id, its folder's name: ``<mesh>__<preset>__s<seed>``, then ``__g<scale>`` on a guidance-scale axis."""
    base = f"{mesh}__{preset}__s{seed}"
    return base if guidance_scale is None else f"{base}__g{_scale_label(guidance_scale)}"


def _cell(mesh: GridMesh, preset: str, seed: int, scale: float | None, prompts: tuple[str, ...], settings: dict, fail) -> GridCell:
    ident = cell_id(mesh.name, preset, seed, scale)
    fields = {k: v for k, v in settings.items() if _applies(k, preset)}
    if scale is not None:
        fields["guidance_scale"] = scale
    job = Job(mesh=mesh.path, up=mesh.up, region=mesh.region, region_rings=mesh.region_rings, prompts=prompts, preset=preset,
              seed=seed, **fields)
    try:
        check_job(job)
        resolve_config(job, {})
        base = preset_config(preset)
        diffusion, clip = needs(base)
        from .. import priors

        tiny = (diffusion and priors.bundle_root(job.model) is not None) or (
            clip and (job.clip == "tiny" or priors.bundle_root(job.clip) is not None))
        check_prompts(list(prompts), tiny=tiny)
    except JobError as err:
        fail(f"cell {ident}: {_setting_words(str(err), fields)}")
    return GridCell(id=ident, mesh=mesh, preset=preset, seed=seed, guidance_scale=scale, job=job)


def _setting_words(message: str, fields: Iterable[str]) -> str:
    """A job's message in the grid's words: ``--stage1-steps`` becomes ``settings.stage1_steps``."""
    for key in sorted(fields, key=len, reverse=True):
        message = message.replace(f"--{key.replace('_', '-')}", f"settings.{key}")
    return message


# --- running -------------------------------------------------------------------------------------------------------------


def shard_cells(cells: Sequence[GridCell], index: int, count: int) -> list[GridCell]:
    """The cells of shard ``index`` of ``count``: every ``count``-th cell of the ids' sorted order, from ``index``."""
    if not (isinstance(index, int) and isinstance(count, int) and count >= 1 and 0 <= index < count):
        raise GridError(f"--shard {index}/{count}: give I/N with 0 <= I < N")
    return sorted(cells, key=lambda c: c.id)[index::count]


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` as (I, N); GridError unless 0 <= I < N."""
    i, sep, n = text.partition("/")
    if not (sep and i.strip().isdigit() and n.strip().isdigit()) or not 0 <= int(i) < int(n):
        raise GridError(f"--shard {text!r}: give I/N with 0 <= I < N, e.g. 0/2")
    return int(i), int(n)


def cell_state(folder: str | os.PathLike) -> str:
    """``"new"`` (no run yet), ``"finished"`` (done, or failed by a non-finite stop, with every prompt's metrics.json),
    ``"partial"`` (a run to resume: stopped, interrupted, killed while running, failed by an error) or ``"foreign"``
    (a folder with files but no run's config.json)."""
    folder = Path(folder)
    if not folder.is_dir() or not any(p.name != LOCK for p in folder.iterdir()):
        return "new"
    doc = _read_marker(folder)
    if doc is None:
        return "foreign"
    status = doc.get("status")
    if status == "done" or (status == "failed" and "error" not in doc):
        slugs = [p.get("slug") for p in doc.get("prompts", []) if isinstance(p, dict)]
        if slugs and all((folder / s / "metrics.json").is_file() for s in slugs):
            return "finished"
    return "partial"


def _cell_doc(cell: GridCell) -> dict[str, Any]:
    """sweep.json's record of a cell: its axes and the Job fields it sets (those not at Job's default, so that a Job
    field added later leaves earlier sweeps valid), ``devices`` (the machine's) left out."""
    defaults = Job()
    job = {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(cell.job).items()
           if k != "devices" and v != getattr(defaults, k)}
    return jsonable({"id": cell.id, "mesh": cell.mesh.name, "preset": cell.preset, "seed": cell.seed,
                     "guidance_scale": cell.guidance_scale, "prompts": list(cell.job.prompts), "job": job})


def _read_sweep(out: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads((out / SWEEP_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("tool") == SWEEP_TOOL and isinstance(doc.get("cells"), list) else None


def _claim_sweep(grid: Grid, out: Path, log) -> None:
    """Write DIR/sweep.json (and DIR/grid.toml) for ``grid``, refusing a folder that is not a sweep of it."""
    if out.exists() and not out.is_dir():
        raise GridError(f"--out {out} exists and is not a folder")
    cells = [_cell_doc(c) for c in grid.cells]
    previous = _read_sweep(out) if out.is_dir() else None
    if previous is None and out.is_dir() and any(out.iterdir()):
        raise GridError(f"--out {out} is not empty and holds no sweep ({SWEEP_FILE}): choose another --out")
    if previous is not None:
        new = {c["id"]: c for c in cells}
        for old in previous["cells"]:
            if old.get("id") not in new:
                raise GridError(f"--out {out} is a sweep of another grid (its cell {old.get('id')} is not in this one): "
                                "choose another --out")
            if old != new[old["id"]]:
                differ = sorted(k for k in set(old) | set(new[old["id"]]) if old.get(k) != new[old["id"]].get(k))
                if differ == ["job"]:
                    differ = sorted(k for k in set(old["job"]) | set(new[old["id"]]["job"])
                                    if old["job"].get(k) != new[old["id"]]["job"].get(k))
                raise GridError(f"--out {out}: cell {old['id']} was run with other settings ({', '.join(differ)} differ): "
                                "use the same grid, or another --out")
        if len(cells) > len(previous["cells"]):
            log(f"{out}: the grid adds {len(cells) - len(previous['cells'])} cell(s) to the sweep")
    try:
        write_json(out / SWEEP_FILE, {"tool": SWEEP_TOOL, "format": FORMAT, "grid": grid.document,
                                      "grid_file": None if grid.source is None else str(grid.source),
                                      "prompts": list(grid.prompts), "cells": cells})
        if grid.source is not None:
            tmp = out / (GRID_COPY + ".tmp")
            tmp.write_bytes(Path(grid.source).read_bytes())
            os.replace(tmp, out / GRID_COPY)
    except OSError as err:
        raise GridError(f"--out {out} cannot be written ({err.strerror or err})") from None


def run_sweep(grid: Grid, out_dir: str | os.PathLike, *, shard: tuple[int, int] = (0, 1), devices: int | str | None = None,
              progress: bool = False, log: Callable[[str], None] | None = None, command: Sequence[str] | None = None,
              systems: dict | None = None, stop_after: int | None = None, distributed: bool = False) -> SweepResult:
    """Run shard ``shard`` of ``grid``'s cells into ``out_dir`` (module docstring): each cell is one :func:`run_job`
    of every prompt into ``out_dir/cells/<id>``; finished cells are skipped, partial ones resumed.

    Args:
      grid: from :func:`load_grid` / :func:`make_grid`. out_dir: the sweep folder (created; a folder that holds
        something else, or a sweep of another grid, is refused). shard: (index, count).
      devices: each cell's prompt axis is sharded over this many devices, or ``"all"`` (``Job.devices``).
      progress: progress bars. log: called with a line per cell (and each job's notes). command: recorded in each
        cell's config.json. systems: a dict in which Poisson systems are kept across cells (and calls) of one mesh,
        so that each stage compiles once per mesh (``run_job``); one is made for the call when None.
      stop_after: end after this many optimisation steps of this call's cells together, counted from each cell's
        start, as an interruption would (the cell it falls in is left "stopped", to be resumed); for tests.
      distributed: every process of a ``jax.distributed`` run (``initialize_distributed`` first) calls this with
        the same arguments, and each cell's prompt axis is sharded over every process's devices (``devices``
        defaults to ``"all"``). Process 0 alone writes ``out_dir``; the others compute into a private scratch
        folder that is removed after each cell. Which cells to skip or resume is process 0's reading of
        ``out_dir``, broadcast to the others; resuming a cell needs ``out_dir`` on a filesystem every process
        sees (each copies the cell's checkpoints), and a process that cannot see it stops every process with a
        :class:`GridError` before the cell starts.

    Returns:
      a :class:`SweepResult`.

    Raises:
      GridError: a bad shard or ``out_dir``, before anything is written. JobError: a cell's bad input (named),
        e.g. a model folder that cannot be read; the cells before it are kept.
    """
    log = log or (lambda line: None)
    cells = shard_cells(grid.cells, *shard)
    team = _Team.join() if distributed else None
    if team is not None:
        if shard != (0, 1):
            raise GridError("--shard splits the cells over independent processes and --distributed joins processes in "
                            "every cell: give one of them")
        devices = "all" if devices is None else devices
        if not team.writer:
            log = lambda line: None  # noqa: E731  (process 0 reports)
            progress = False
    try:
        devices = _devices(devices)
    except JobError as err:
        raise GridError(str(err)) from None
    out = Path(out_dir)
    if team is None:
        _claim_sweep(grid, out, log)
    else:  # the folder is claimed (or refused, in every process) before any process looks at a cell
        claimed, why = True, ""
        if team.writer:
            try:
                _claim_sweep(grid, out, log)
            except GridError as err:
                claimed, why = False, str(err)
        team.agree(claimed, why)
    systems = {} if systems is None else systems
    ran, resumed, skipped, failed = [], [], [], []
    remaining = stop_after
    for k, cell in enumerate(cells, 1):
        folder = out / CELLS / cell.id
        state = cell_state(folder) if team is None or team.writer else "new"
        if team is not None:
            state = team.broadcast_state(state)
            folder = team.folder_for(folder, cell.id, state)
        where = f"[{k}/{len(cells)}] {cell.id}"
        if state == "finished":
            log(f"{where}: finished, skipped")
            skipped.append(cell.id)
            if (team is None or team.writer) and json.loads((folder / CONFIG).read_text(encoding="utf-8")).get("status") == "failed":
                failed.append(cell.id)
            continue
        if state == "foreign":
            raise JobError(f"cell {cell.id}: {folder} holds files but no run's {CONFIG} (marker of {TOOL}): remove the "
                           "folder to run the cell again")
        log(f"{where}: {'resuming' if state == 'partial' else 'running'}")
        job = dataclasses.replace(cell.job, devices=devices)
        try:
            result = run_job(job, folder, resume=state == "partial", progress=progress, log=log, command=command,
                             systems=systems, stop_after=remaining)
        except JobError as err:
            raise JobError(f"cell {cell.id}: {err}") from None
        if team is not None:
            team.done(cell.id)
        (resumed if state == "partial" else ran).append(cell.id)
        if result.status == "stopped":
            return SweepResult(out=out, shard=shard, cells=tuple(c.id for c in cells), ran=tuple(ran), resumed=tuple(resumed),
                               skipped=tuple(skipped), failed=tuple(failed), stopped=True)
        if result.status == "failed":
            failed.append(cell.id)
        if remaining is not None:
            c = result.config
            remaining -= (0 if c.stage1 is None else c.stage1.steps) + c.stage2.steps
    return SweepResult(out=out, shard=shard, cells=tuple(c.id for c in cells), ran=tuple(ran), resumed=tuple(resumed),
                       skipped=tuple(skipped), failed=tuple(failed))


_STATES = ("new", "finished", "partial", "foreign")


class _Team:
    """The processes of a ``jax.distributed`` sweep: process 0 writes, the others compute into scratch folders.

    Every method is called by every process at the same point (each is a collective over all devices).
    """

    def __init__(self, index: int, count: int):
        import tempfile

        self.index, self.count, self.writer = index, count, index == 0
        self.scratch = None if self.writer else Path(tempfile.mkdtemp(prefix=f"posealign-sweep-p{index}-"))

    @classmethod
    def join(cls) -> _Team:
        import jax

        if jax.process_count() < 2:
            raise GridError("--distributed needs a jax.distributed run of two or more processes (every process calls "
                            "pipeline.initialize_distributed first; the sweep CLI does it with --coordinator, "
                            f"--num-processes and --process-id); this process is alone (jax.process_count() = {jax.process_count()})")
        return cls(jax.process_index(), jax.process_count())

    def agree(self, ok: bool, message: str) -> None:
        """Raise ``GridError(message)`` in every process if any process says not ok."""
        from jax.experimental import multihost_utils

        oks = np.asarray(multihost_utils.process_allgather(np.asarray([1 if ok else 0], np.int32))).ravel()
        if not oks.all():
            bad = ", ".join(str(i) for i in np.flatnonzero(oks == 0))
            raise GridError(message if not ok else f"process {bad} of the distributed sweep cannot go on (its own error "
                            "says why); every process stops")

    def broadcast_state(self, state: str) -> str:
        from jax.experimental import multihost_utils

        code = multihost_utils.broadcast_one_to_all(np.asarray(_STATES.index(state), np.int32))
        return _STATES[int(np.asarray(code))]

    def folder_for(self, folder: Path, cell_id: str, state: str) -> Path:
        """The folder this process runs the cell in: the cell's own on process 0, a scratch copy elsewhere (holding
        process 0's checkpoints when the cell resumes)."""
        if self.writer:
            self.agree(True, "")
            return folder
        mine = self.scratch / cell_id
        ok, why = True, ""
        if state == "partial":
            import shutil

            if cell_state(folder) != "partial":
                ok, why = False, (f"cell {cell_id}: resuming it needs the sweep folder on a filesystem every process "
                                  f"sees, and this process does not see {folder}'s checkpoints")
            else:
                try:
                    shutil.copytree(folder, mine, ignore=shutil.ignore_patterns(LOCK))
                except OSError as err:
                    ok, why = False, f"cell {cell_id}: cannot copy {folder} ({err.strerror or err})"
        self.agree(ok, why)
        return mine

    def done(self, cell_id: str) -> None:
        if not self.writer:
            import shutil

            shutil.rmtree(self.scratch / cell_id, ignore_errors=True)


# --- collecting ----------------------------------------------------------------------------------------------------------


def _is_hit(m: Mapping[str, Any]) -> bool:
    sp, pose = m.get("species_accuracy"), m.get("pose_kept")
    clean = bool((m.get("gates") or {}).get("clean", False))
    return sp is not None and pose is not None and sp >= HIT_SPECIES and pose >= HIT_POSE and clean and not m.get("failed")


def _gate_text(gates: Mapping[str, Any] | None) -> str:
    if not gates:
        return "no gates"
    failed = [k.replace("self_intersection", "self-int") for k in ("aspect", "self_intersection", "volume") if not gates.get(k)]
    return "clean" if not failed else "fails " + "+".join(failed)


def metrics_row(cell: Mapping[str, Any], prompt: str, metrics: Mapping[str, Any] | None, *, status: str) -> dict[str, Any]:
    """One table row (``ROW_COLUMNS``) of a cell (sweep.json's record) and a prompt's metrics.json (None: not run)."""
    row = {k: cell.get(k) for k in ("mesh", "preset", "seed", "guidance_scale")}
    row.update(cell=cell["id"], prompt=prompt, status=status)
    m = metrics or {}
    gates = m.get("gates") or {}
    for key in (*METRIC_COLUMNS, *SOURCE_COLUMNS):
        row[key] = m.get(key)
    for key in ("aspect_limit", "self_intersection_limit", "volume_vs_reference"):
        row[key] = gates.get(key)
    if metrics is None:
        row.update(gates=None, clean=None, hit=None)
    else:
        row.update(status="failed" if m.get("failed") else status, gates=_gate_text(gates), clean=bool(gates.get("clean", False)),
                   hit="hit" if _is_hit(m) else "miss")
    return {k: row.get(k) for k in ROW_COLUMNS}


def _cell_rows(out: Path, cell: Mapping[str, Any]) -> tuple[list[dict[str, Any]], bool]:
    """(the cell's rows, whether it is finished)."""
    folder = out / CELLS / cell["id"]
    state = cell_state(folder)
    if state == "finished":
        doc = json.loads((folder / CONFIG).read_text(encoding="utf-8"))
        rows = []
        for q in doc["prompts"]:
            m = json.loads((folder / q["slug"] / "metrics.json").read_text(encoding="utf-8"))
            rows.append(metrics_row(cell, q["text"], m, status="done"))
        return rows, True
    status = {"new": "missing", "partial": "unfinished", "foreign": "unreadable"}[state]
    return [metrics_row(cell, p, None, status=status) for p in cell["prompts"]], False


def summarise(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per (mesh, preset, guidance scale), in the rows' order: each ``SUMMARY_COLUMNS`` figure as (mean over seeds of
    the per-seed means over prompts, standard deviation over seeds) or None, the source mesh's figures, and the
    finished rows' ``unclean``, ``hits`` and ``n`` (plus ``unfinished``)."""
    groups: dict[tuple, list] = {}
    for r in rows:
        groups.setdefault((r["mesh"], r["preset"], r["guidance_scale"]), []).append(r)
    out = []
    for (mesh, preset, scale), members in groups.items():
        done = [r for r in members if r["hit"] is not None]
        s: dict[str, Any] = {"mesh": mesh, "preset": preset, "guidance_scale": scale}
        seeds = sorted({r["seed"] for r in done})
        for key in [k for k, _, _ in SUMMARY_COLUMNS] + list(SOURCE_COLUMNS):
            per_seed = []
            for seed in seeds:
                vals = [r[key] for r in done if r["seed"] == seed and r[key] is not None]
                if vals:
                    per_seed.append(float(np.mean(vals)))
            s[key] = (float(np.mean(per_seed)), float(np.std(per_seed))) if per_seed else None
        s.update(seeds=seeds, n=len(done), unfinished=len(members) - len(done),
                 unclean=sum(not r["clean"] for r in done), hits=sum(r["hit"] == "hit" for r in done))
        out.append(s)
    return out


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def format_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """table.csv: the header ``ROW_COLUMNS``, one line per row; floats in full (``repr``), None as empty."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(ROW_COLUMNS)
    for r in rows:
        w.writerow([_csv_value(r[k]) for k in ROW_COLUMNS])
    return buf.getvalue()


def _md(v: Any, fmt: str = "{:.3f}") -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return fmt.format(v)
    return str(v).replace("|", "\\|")


def format_markdown(rows: Sequence[Mapping[str, Any]], summary: Sequence[Mapping[str, Any]]) -> str:
    """table.md: the summary per (mesh, preset, scale) with each mesh's source row, then every (cell, prompt) row."""
    scales = any(r["guidance_scale"] is not None for r in rows)
    cells = list(dict.fromkeys(r["cell"] for r in rows))
    finished = len({r["cell"] for r in rows if r["hit"] is not None})
    pm = lambda v: "—" if v is None else f"{v[0]:.3f} ± {v[1]:.3f}"  # noqa: E731
    head = ["mesh", "preset", *(["CFG"] if scales else []), *(name for _, name, _ in SUMMARY_COLUMNS), "unclean", "hits"]
    lines = [f"# Sweep: {len(cells)} cells × {len({r['prompt'] for r in rows})} prompts ({finished} cells finished)", "",
             f"Means over prompts and seeds (± the standard deviation over seeds of the per-seed means). A hit: species "
             f"accuracy ≥ {HIT_SPECIES}, pose kept ≥ {HIT_POSE}, a clean mesh (every gate passed) and no non-finite stop; a "
             "gate failure is a miss.", "", "## Summary", "",
             "| " + " | ".join(head) + " |", "|---|---|" + ("---:|" if scales else "") + "---:|" * (len(SUMMARY_COLUMNS) + 2)]
    shown = set()
    for s in summary:
        if s["mesh"] not in shown:
            shown.add(s["mesh"])
            mine = [t for t in summary if t["mesh"] == s["mesh"]]
            src = []
            for key, _, source in SUMMARY_COLUMNS:
                if source in SOURCE_COLUMNS:
                    v = next((t[source] for t in mine if t[source] is not None), None)
                    src.append("—" if v is None else f"{v[0]:.3f}")
                else:
                    src.append(source)
            lines.append(f"| {s['mesh']} (source mesh) | — | " + ("— | " if scales else "") + " | ".join(src) + " | — | — |")
        n = s["n"] + s["unfinished"]
        tail = f" | {s['unclean']}/{s['n']} | {s['hits']}/{s['n']}"
        if s["unfinished"]:
            tail += f" ({s['unfinished']} of {n} rows unfinished)"
        lines.append(f"| {s['mesh']} | {s['preset']} | " + (f"{_md(s['guidance_scale'], '{:g}')} | " if scales else "")
                     + " | ".join(pm(s[k]) for k, _, _ in SUMMARY_COLUMNS) + tail + " |")
    lines += ["", "## Every prompt", "",
              "| cell | prompt | status | species acc. | pose kept | vote | volume / source | aspect (limit) | self-int. (limit) "
              "| volume vs ref. | curvature sim. | CLIP score | gates | hit |",
              "|---|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in rows:
        vote = "—" if r["voted_species"] is None else f"{r['voted_species']} {r['voted_pose']}"
        lines.append("| " + " | ".join([
            r["cell"], _md(r["prompt"]), r["status"], _md(r["species_accuracy"], "{:.2f}"), _md(r["pose_kept"], "{:.2f}"), vote,
            _md(r["volume_ratio"]), f"{_md(r['mean_aspect_ratio'])} ({_md(r['aspect_limit'])})",
            f"{_md(r['self_intersection_ratio'], '{:.4f}')} ({_md(r['self_intersection_limit'], '{:.4f}')})",
            _md(r["volume_vs_reference"]), _md(r["gaussian_curvature_similarity"]), _md(r["clip_score"]), _md(r["gates"]),
            _md(r["hit"])]) + " |")
    return "\n".join(lines) + "\n"


_STYLE = """body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse}
td,th{border:1px solid #ccc;padding:.3em .5em;vertical-align:top;text-align:left}th{background:#f4f4f4}
img{max-width:320px;display:block}.miss{color:#a00}.hit{color:#070;font-weight:bold}.status{color:#666}
figure{margin:0}figcaption{font-size:85%}"""


def format_index(out: Path, rows: Sequence[Mapping[str, Any]], cells: Sequence[Mapping[str, Any]]) -> str:
    """index.html: one row per cell, its prompts' renders.png with their figures, linked to the cell's folder (its
    report page when it has one). Self-contained: inline style, relative links, no script."""
    e = html.escape
    by_cell: dict[str, list] = {}
    for r in rows:
        by_cell.setdefault(r["cell"], []).append(r)
    body = []
    for cell in cells:
        folder = out / CELLS / cell["id"]
        link = f"{CELLS}/{cell['id']}/" + (REPORT if (folder / REPORT).is_file() else "")
        doc = _read_marker(folder) or {}
        slugs = {q.get("text"): q.get("slug") for q in doc.get("prompts", []) if isinstance(q, dict)}
        figures = []
        for r in by_cell.get(cell["id"], []):
            slug = slugs.get(r["prompt"])
            picture = f"{CELLS}/{cell['id']}/{slug}/renders.png" if slug else None
            if r["hit"] is None:
                caption = f"{e(r['prompt'])}: <span class=status>{e(r['status'])}</span>"
            else:
                caption = (f"{e(r['prompt'])}: species {_md(r['species_accuracy'], '{:.2f}')}, pose kept "
                           f"{_md(r['pose_kept'], '{:.2f}')}, {e(r['gates'])} — <span class={r['hit']}>{r['hit']}</span>")
            img = (f'<a href="{e(picture)}"><img src="{e(picture)}" alt="{e(r["prompt"])}"></a>'
                   if picture and (out / picture).is_file() else "")
            figures.append(f"<td><figure>{img}<figcaption>{caption}</figcaption></figure></td>")
        axes = f"{e(cell['mesh'])} · {e(cell['preset'])} · seed {cell['seed']}" + (
            "" if cell.get("guidance_scale") is None else f" · CFG {cell['guidance_scale']:g}")
        body.append(f'<tr><th><a href="{e(link)}">{e(cell["id"])}</a><br><span class=status>{axes}</span></th>'
                    + "".join(figures) + "</tr>")
    finished = len({r["cell"] for r in rows if r["hit"] is not None})
    return ("<!doctype html>\n<html lang=en><head><meta charset=utf-8><title>sweep</title>"
            f"<style>{_STYLE}</style></head><body>\n<h1>Sweep: {len(cells)} cells</h1>\n"
            f"<p>{finished} of {len(cells)} cells finished · <a href={TABLE_MD}>{TABLE_MD}</a> · <a href={TABLE_CSV}>{TABLE_CSV}</a></p>\n"
            "<table>\n" + "\n".join(body) + "\n</table>\n</body></html>\n")


def collect_sweep(out_dir: str | os.PathLike, *, grid: Grid | None = None) -> SweepTable:
    """Read every cell of the sweep folder ``out_dir`` (its sweep.json) and write DIR/table.csv, DIR/table.md and
    DIR/index.html; cells not finished have rows of status "missing" / "unfinished" and no figures. Nothing in the
    cells' folders is changed.

    Args:
      out_dir: the sweep folder. grid: when given, the folder must be this grid's sweep (the same cells).

    Raises:
      GridError: ``out_dir`` is no sweep folder, or not ``grid``'s.
    """
    out = Path(out_dir)
    doc = _read_sweep(out)
    if doc is None:
        raise GridError(f"--collect {out}: not a sweep folder (no {SWEEP_FILE} written by {SWEEP_TOOL})")
    if grid is not None:
        mine = [_cell_doc(c) for c in grid.cells]
        if mine != doc["cells"]:
            raise GridError(f"--collect {out}: the folder is a sweep of another grid (or an extension of it): collect it "
                            "without the grid, or give its own")
    rows, unfinished = [], []
    for cell in doc["cells"]:
        cell_rows, finished = _cell_rows(out, cell)
        rows += cell_rows
        if not finished:
            unfinished.append(cell["id"])
    summary = summarise(rows)
    files = []
    for name, text in ((TABLE_CSV, format_csv(rows)), (TABLE_MD, format_markdown(rows, summary)),
                       (INDEX, format_index(out, rows, doc["cells"]))):
        target, tmp = out / name, out / (name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, target)
        files.append(target)
    return SweepTable(rows=tuple(rows), summary=tuple(summary), unfinished=tuple(unfinished), files=tuple(files))
