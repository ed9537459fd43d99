"""The experiment that matters: the default job under PoseAlign, its ablations and the baselines, several seeds.

A sweep (``pipeline.run_sweep``, ``python -m posealign_jax.sweep``) of the embedded default source (a sitting
horse) and its three prompts, one cell per preset and seed, then the table of RESULTS.md's "## Presets on the default
job": per preset the evaluator's species accuracy for the prompt's species (single views) and pose-kept rate (views
whose pose is the source's voted pose), next to the geometry that tells a real gain from a collapse (volume relative
to the source, mean aspect ratio, self-intersection ratio, Gaussian-curvature similarity) and the tiny CLIP's score.
Every number is a mean over prompts and seeds (± the standard deviation over seeds of the per-seed means). Each
prompt-run is judged by the clean-mesh gates of its metrics.json (``metrics.clean_mesh_gates``: aspect ratio,
self-intersections, volume); "unclean" counts the prompt-runs that fail one, and "hits" those with species accuracy
≥ 0.75, pose kept ≥ 0.75 and a clean mesh: a gate failure is a miss, whatever the evaluator says.

The grid is built from ``--presets``, ``--seeds`` and any run flags after them (``--stage2-steps 60``,
``--guidance-scale 5``: a ``pipeline.Job`` field each, the grid's ``[settings]``), or read from ``--grid``.
``experiments/grids/presets.toml`` is the grid of RESULTS.md's run; without this script the same table is::

    python -m posealign_jax.sweep experiments/grids/presets.toml --out experiments/_work/compare
    python -m posealign_jax.sweep --collect experiments/_work/compare    # OUT/table.csv, table.md, index.html

Resumable: run it again; finished cells are read, not rerun, and an interrupted one resumes from its checkpoint. OUT
holds the sweep (OUT/cells/<id>/ per preset and seed, OUT/table.csv, OUT/table.md, OUT/index.html).

    .venv/bin/python experiments/compare_presets.py --seeds 0,1          # 10 cells of the default job
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys
import typing
from pathlib import Path

import numpy as np

from posealign_jax import cli
from posealign_jax import pipeline as pl

PRESETS = ("posealign", "no_sharing", "meshup", "textdeformer", "no_stage1")
SECTION = "## Presets on the default job"
#: The summary's columns: (the sweep row's key, the column's name), the RESULTS.md table of earlier runs.
COLUMNS = (
    ("species_accuracy", "species acc."),
    ("pose_kept", "pose kept"),
    ("volume_ratio", "volume / source"),
    ("mean_aspect_ratio", "mean aspect ratio"),
    ("self_intersection_ratio", "self-intersection"),
    ("gaussian_curvature_similarity", "curvature sim."),
    ("clip_score", "CLIP score"),
)
#: the source mesh's value of a column (its key in the summary, or its identity value)
SOURCE_COLUMNS = {
    "species_accuracy": "source_species_accuracy",
    "mean_aspect_ratio": "source_mean_aspect_ratio",
    "self_intersection_ratio": "source_self_intersection_ratio",
    "clip_score": "clip_score_source",
}
SOURCE_IDENTITY = {"volume_ratio": "1", "gaussian_curvature_similarity": "1", "pose_kept": "—"}


def settings_from_flags(extra: list[str]) -> dict:
    """``--stage2-steps 60 --t-range 0.1,0.5`` as the grid's settings (``pipeline.Job`` fields, typed by the field)."""
    hints = typing.get_type_hints(pl.Job)
    names = {f.name for f in dataclasses.fields(pl.Job)} - {"mesh", "prompts", "preset", "seed", "devices", "up"}
    out, i = {}, 0
    while i < len(extra):
        flag = extra[i]
        name = flag[2:].replace("-", "_") if flag.startswith("--") else None
        if name not in names or i + 1 >= len(extra):
            raise cli.UsageError(f"{flag}: not a run setting with a value (settings: "
                                 + ", ".join("--" + n.replace("_", "-") for n in sorted(names)) + ")")
        text, i = extra[i + 1], i + 2
        kinds = set(typing.get_args(hints[name])) - {type(None)} or {hints[name]}
        try:
            if kinds == {int}:
                out[name] = int(text)
            elif kinds == {float}:
                out[name] = float(text)
            elif kinds == {tuple[float, float]}:
                out[name] = [float(x) for x in text.split(",")]
            else:
                out[name] = text
        except ValueError:
            raise cli.UsageError(f"{flag} {text!r}: not a value of this setting") from None
    return out


def grid_document(presets: list[str], seeds: list[int], settings: dict) -> dict:
    """The sweep grid of the default job: the embedded source, its three prompts, a cell per preset and seed."""
    return {"meshes": ["default"], "prompts": list(pl.DEFAULT_PROMPTS), "seeds": seeds, "presets": presets,
            "settings": settings}


def _label(s: dict, summary: list[dict]) -> str:
    """A summary row's name: its preset, with its mesh and CFG scale when the grid has several."""
    label = s["preset"]
    if len({t["mesh"] for t in summary}) > 1:
        label += f" ({s['mesh']})"
    if s["guidance_scale"] is not None:
        label += f", CFG {s['guidance_scale']:g}"
    return label


def per_prompt_table(rows: list[dict], summary: list[dict]) -> list[str]:
    """Markdown lines: per preset and prompt, species accuracy / pose kept / volume ÷ source (means over seeds) and
    the evaluator's votes (species, pose) and the clean-mesh gates of each seed."""
    prompts = list(dict.fromkeys(r["prompt"] for r in rows))
    lines = ["Per prompt, means over seeds (species accuracy / pose kept / volume ÷ source; per seed the evaluator's vote "
             "and the clean-mesh gates):", "",
             "| preset | " + " | ".join(prompts) + " |", "|---|" + "---|" * len(prompts)]
    for s in summary:
        cells = []
        for prompt in prompts:
            ms = sorted((r for r in rows if (r["mesh"], r["preset"], r["guidance_scale"]) == (s["mesh"], s["preset"], s["guidance_scale"])
                         and r["prompt"] == prompt and r["hit"] is not None), key=lambda r: r["seed"])
            if not ms:
                cells.append("—")
                continue
            mean = lambda k: float(np.mean([r[k] for r in ms if r[k] is not None] or [np.nan]))  # noqa: E731
            votes = ", ".join(f"{r['voted_species'] or '?'} {r['voted_pose'] or '?'}, {r['gates']}" for r in ms)
            cells.append(f"{mean('species_accuracy'):.2f} / {mean('pose_kept'):.2f} / {mean('volume_ratio'):.2f} ({votes})")
        lines.append(f"| {_label(s, summary)} | " + " | ".join(cells) + " |")
    return lines


def table(summary: list[dict], *, command: str, notes: list[str]) -> str:
    fmt = lambda v: "—" if v is None else f"{v[0]:.3f} ± {v[1]:.3f}"  # noqa: E731
    lines = [SECTION, "", f"`{command}`", "",
             "| preset | " + " | ".join(name for _, name in COLUMNS) + " | unclean | hits |",
             "|---|" + "---:|" * (len(COLUMNS) + 2)]
    cells = []
    for k, _ in COLUMNS:
        if k in SOURCE_COLUMNS:
            v = next((s[SOURCE_COLUMNS[k]] for s in summary if s[SOURCE_COLUMNS[k]] is not None), None)
            cells.append("—" if v is None else f"{v[0]:.3f}")
        else:
            cells.append(SOURCE_IDENTITY[k])
    lines.append("| (source mesh) | " + " | ".join(cells) + " | — | — |")
    for s in summary:
        n = s["n"]
        tail = f" | {s['unclean']}/{n} | {s['hits']}/{n}" + (f" ({s['unfinished']} unfinished)" if s["unfinished"] else "")
        lines.append(f"| {_label(s, summary)} | " + " | ".join(fmt(s[k]) for k, _ in COLUMNS) + tail + " |")
    lines += ["", *notes, ""]
    return "\n".join(lines)


def write_section(path: Path, section: str) -> None:
    text = path.read_text(encoding="utf-8") if path.exists() else "# Experiment results\n"
    pattern = re.compile(rf"^{re.escape(SECTION)}\n.*?(?=^## |\Z)", re.S | re.M)
    text = pattern.sub(lambda _: section + "\n", text) if pattern.search(text) else text.rstrip("\n") + "\n\n" + section + "\n"
    path.write_text(text, encoding="utf-8")


def render_figure(runs: dict[str, Path], path: Path, *, seed: int, size: int = 80) -> Path:
    """One picture of the comparison: the source, then per preset (its first seed's run folder) a row per prompt,
    rendered afresh from the same four azimuths as the runs' ``renders.png``."""
    import json

    from posealign_jax.geometry import load_mesh
    from posealign_jax.metrics import load_deformed

    first = next(iter(runs.values()))
    cfg = json.loads((first / pl.CONFIG).read_text())
    source = load_mesh(first / "source.obj", up=cfg.get("mesh", {}).get("up"))
    V0, F = np.asarray(source.vertices), np.asarray(source.faces)
    rows = [("source", V0)]
    for preset, folder in runs.items():
        doc = json.loads((folder / pl.CONFIG).read_text())
        for q in doc["prompts"]:
            rows.append((f"{preset}\n{q['text']}", load_deformed(folder / q["slug"] / "mesh.obj", source)))
    radius = pl.picture_radius(*(V for _, V in rows))
    pic = dict(radius=radius, size=size)
    pic["settings"] = pl.picture_settings([V for _, V in rows], F, frames=1, **pic)
    grid = pl.render_grid([(label, pl.grid_views(V, F, **pic)) for label, V in rows],
                          title=f"presets on the default job (seed {seed})")
    path.parent.mkdir(parents=True, exist_ok=True)
    grid.save(path)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("experiments/_work/compare"), help="the sweep folder")
    p.add_argument("--grid", type=Path, default=None,
                   help="run this grid file (e.g. experiments/grids/presets.toml) instead of the one built from --presets, "
                   "--seeds and the run flags")
    p.add_argument("--presets", default=",".join(PRESETS))
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--devices", default=None, help="shard each cell's prompts over N devices, or all")
    p.add_argument("--results", type=Path, default=Path("experiments/RESULTS.md"))
    p.add_argument("--note", action="append", default=[], help="a line added under the table")
    p.add_argument("--figure", type=Path, default=None,
                   help="also write a render grid of every preset's first seed (e.g. docs/presets.png) and link it under the table")
    ns, extra = p.parse_known_args(argv)

    def body() -> int:
        if ns.grid is not None:
            if extra:
                raise cli.UsageError(f"--grid: give the run settings in the grid's [settings], not as {extra[0]}")
            grid = pl.load_grid(ns.grid)
        else:
            presets = [s for s in ns.presets.split(",") if s]
            try:
                seeds = [int(s) for s in ns.seeds.split(",") if s]
            except ValueError:
                raise cli.UsageError(f"--seeds {ns.seeds!r}: give integers, e.g. 0,1") from None
            grid = pl.make_grid(grid_document(presets, seeds, settings_from_flags(extra)))
        args = list(argv if argv is not None else sys.argv[1:])
        for i in range(len(args) - 1, -1, -1):  # the notes go under the table, not into the command line
            if args[i] == "--note":
                del args[i : i + 2]
        command = " ".join(["python", "experiments/compare_presets.py", *args])
        pl.run_sweep(grid, ns.out, devices=ns.devices, progress=True, log=lambda line: print(line, file=sys.stderr),
                     command=command.split())
        swept = pl.collect_sweep(ns.out)
        rows, summary = [dict(r) for r in swept.rows], [dict(s) for s in swept.summary]
        notes = [*per_prompt_table(rows, summary), "", *ns.note]
        if ns.figure is not None:
            seed = grid.seeds[0]
            firsts = {}
            for c in grid.cells:  # each preset's first cell of the first seed (the first mesh, the first scale)
                if c.seed == seed and c.mesh == grid.meshes[0]:
                    firsts.setdefault(c.preset, ns.out / "cells" / c.id)
            render_figure(firsts, ns.figure, seed=seed)
            rel = Path(os.path.relpath(ns.figure.resolve(), ns.results.resolve().parent))  # the link, from RESULTS.md's folder
            notes[:0] = [f"Renders (seed {seed}, every preset and prompt, the four grid azimuths): ![presets]({rel.as_posix()})", ""]
        text = table(summary, command=command, notes=notes)
        write_section(ns.results, text)
        print(text)
        print(f"wrote {ns.results} and {', '.join(str(f) for f in swept.files)}", file=sys.stderr)
        return 0

    return cli.run_main("compare_presets", body, errors=(pl.JobError,), interrupted="interrupted; run it again to continue")


if __name__ == "__main__":
    sys.exit(main())
