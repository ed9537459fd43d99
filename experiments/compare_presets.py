"""The experiment that matters: the default job under PoseAlign, its ablations and the baselines, several seeds.

Runs ``python -m posealign_jax.run`` (in-process) on the embedded default source (a sitting teddy bear) and its three
prompts under each preset and seed, then writes the table of RESULTS.md's "## Presets on the default job": per preset
the evaluator's species accuracy for the prompt's species (single views) and pose-kept rate (views whose pose is the
source's voted pose), next to the geometry that tells a real gain from a collapse (volume relative to the source,
mean aspect ratio, self-intersection ratio, Gaussian-curvature similarity) and the tiny CLIP's score. Every number
is a mean over prompts and seeds (± the standard deviation over seeds of the per-seed means). Each prompt-run is
judged by the clean-mesh gates of its metrics.json (``metrics.clean_mesh_gates``: aspect ratio, self-intersections,
volume); "unclean" counts the prompt-runs that fail one, and "hits" those with species accuracy ≥ 0.75, pose kept
≥ 0.75 and a clean mesh: a gate failure is a miss, whatever the evaluator says.

Resumable: a finished run folder (all its prompts' metrics.json) is read, not rerun; a partial one is resumed.

    .venv/bin/python experiments/compare_presets.py --seeds 0,1          # ≈ 10 runs of the default job
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

import numpy as np

from posealign_jax import run as run_cli
from posealign_jax.pipeline import CONFIG, prompt_slugs

PRESETS = ("posealign", "no_sharing", "meshup", "textdeformer", "no_stage1")
SECTION = "## Presets on the default job"
HIT_SPECIES, HIT_POSE = 0.75, 0.75
COLUMNS = (
    ("species_accuracy", "species acc."),
    ("pose_kept", "pose kept"),
    ("volume_ratio", "volume / source"),
    ("mean_aspect_ratio", "mean aspect ratio"),
    ("self_intersection_ratio", "self-intersection"),
    ("gaussian_curvature_similarity", "curvature sim."),
    ("clip_score", "CLIP score"),
)


#: the source mesh's value of a column (None: not defined for the source, shown as its identity value or "—")
SOURCE_COLUMNS = {
    "species_accuracy": "source_species_accuracy",
    "mean_aspect_ratio": "source_mean_aspect_ratio",
    "self_intersection_ratio": "source_self_intersection_ratio",
    "clip_score": "clip_score_source",
}
SOURCE_IDENTITY = {"volume_ratio": "1", "gaussian_curvature_similarity": "1", "pose_kept": "—"}


def _finished(folder: Path) -> list[dict] | None:
    cfg = folder / CONFIG
    if not cfg.is_file():
        return None
    doc = json.loads(cfg.read_text())
    prompts = doc.get("prompts") or []
    out = []
    for slug in [q["slug"] if isinstance(q, dict) else s for q, s in zip(prompts, prompt_slugs(
            [q["text"] if isinstance(q, dict) else q for q in prompts]))]:
        m = folder / slug / "metrics.json"
        if not m.is_file():
            return None
        out.append(json.loads(m.read_text()))
    return out or None


def run_one(folder: Path, preset: str, seed: int, extra: list[str]) -> list[dict]:
    """The per-prompt metrics of one run (running or resuming it when needed)."""
    done = _finished(folder)
    if done is not None:
        return done
    argv = ["--preset", preset, "--seed", str(seed), "--out", str(folder), "--quiet", *extra]
    if (folder / CONFIG).is_file():
        argv.append("--resume")
    code = run_cli.main(argv)
    done = _finished(folder)
    if done is None:
        raise SystemExit(f"{folder}: the run exited with {code} and left no complete metrics")
    return done


def _metric(m: dict, key: str):
    """A metric of a prompt's metrics.json (flat or nested under 'metrics')."""
    for d in (m, m.get("metrics", {}) or {}):
        if isinstance(d, dict) and d.get(key) is not None:
            return float(d[key])
    return None


def is_clean(m: dict) -> bool:
    """Whether a prompt-run's metrics.json passes every clean-mesh gate (no gates recorded: not clean)."""
    return bool((m.get("gates") or {}).get("clean", False))


def is_hit(m: dict) -> bool:
    """The default job's target for one prompt-run: the prompted species, the source's pose kept, a clean mesh."""
    sp, pose = _metric(m, "species_accuracy"), _metric(m, "pose_kept")
    return sp is not None and pose is not None and sp >= HIT_SPECIES and pose >= HIT_POSE and is_clean(m)


def _gate_cell(m: dict) -> str:
    g = m.get("gates")
    if not g:
        return "no gates"
    failed = [k.replace("self_intersection", "self-int") for k in ("aspect", "self_intersection", "volume") if not g[k]]
    return "clean" if not failed else "fails " + "+".join(failed)


def summarise(rows: dict[str, dict[int, list[dict]]]) -> dict[str, dict]:
    """Per preset: mean over prompts and seeds, std over seeds of per-seed means, unclean and hit counts."""
    out = {}
    for preset, by_seed in rows.items():
        s: dict[str, dict] = {}
        for key in [k for k, _ in COLUMNS] + list(SOURCE_COLUMNS.values()):
            per_seed = []
            for ms in by_seed.values():
                vals = [v for v in (_metric(m, key) for m in ms) if v is not None]
                if vals:
                    per_seed.append(float(np.mean(vals)))
            s[key] = (float(np.mean(per_seed)), float(np.std(per_seed))) if per_seed else None
        unclean = hits = total = 0
        for ms in by_seed.values():
            for m in ms:
                total += 1
                clean = is_clean(m)
                unclean += int(not clean)
                hits += int(is_hit(m))
        s["unclean"] = (unclean, total)
        s["hits"] = (hits, total)
        s["seeds"] = sorted(by_seed)
        out[preset] = s
    return out


def per_prompt_table(rows: dict[str, dict[int, list[dict]]]) -> list[str]:
    """Markdown lines: per preset and prompt, species accuracy / pose kept / volume ÷ source (means over seeds) and
    the evaluator's votes (species, pose) of each seed."""
    prompts = [m["prompt"] for m in next(iter(next(iter(rows.values())).values()))]
    lines = ["Per prompt, means over seeds (species accuracy / pose kept / volume ÷ source; per seed the evaluator's vote "
             "and the clean-mesh gates):", "",
             "| preset | " + " | ".join(prompts) + " |", "|---|" + "---|" * len(prompts)]
    for preset, by_seed in rows.items():
        cells = []
        for i in range(len(prompts)):
            ms = [by_seed[s][i] for s in sorted(by_seed)]
            mean = lambda k: float(np.mean([v for v in (_metric(m, k) for m in ms) if v is not None]))  # noqa: E731
            votes = ", ".join(f"{m.get('voted_species', '?')} {m.get('voted_pose', '?')}, {_gate_cell(m)}" for m in ms)
            cells.append(f"{mean('species_accuracy'):.2f} / {mean('pose_kept'):.2f} / {mean('volume_ratio'):.2f} ({votes})")
        lines.append(f"| {preset} | " + " | ".join(cells) + " |")
    return lines


def table(summary: dict[str, dict], *, command: str, notes: list[str]) -> str:
    fmt = lambda v: "—" if v is None else f"{v[0]:.3f} ± {v[1]:.3f}"  # noqa: E731
    lines = [SECTION, "", f"`{command}`", "",
             "| preset | " + " | ".join(name for _, name in COLUMNS) + " | unclean | hits |",
             "|---|" + "---:|" * (len(COLUMNS) + 2)]
    first = next(iter(summary.values()))
    cells = []
    for k, _ in COLUMNS:
        if k in SOURCE_COLUMNS:
            v = first.get(SOURCE_COLUMNS[k])
            cells.append("—" if v is None else f"{v[0]:.3f}")
        else:
            cells.append(SOURCE_IDENTITY[k])
    lines.append("| (source mesh) | " + " | ".join(cells) + " | — | — |")
    for preset, s in summary.items():
        (u, n), (h, _) = s["unclean"], s["hits"]
        lines.append(f"| {preset} | " + " | ".join(fmt(s[k]) for k, _ in COLUMNS) + f" | {u}/{n} | {h}/{n} |")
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
    from posealign_jax.metrics import load_deformed
    from posealign_jax.geometry import load_mesh
    from posealign_jax.pipeline import grid_views, picture_radius, picture_settings, render_grid

    first = next(iter(runs.values()))
    cfg = json.loads((first / CONFIG).read_text())
    source = load_mesh(first / "source.obj", up=cfg.get("mesh", {}).get("up"))
    V0, F = np.asarray(source.vertices), np.asarray(source.faces)
    rows = [("source", V0)]
    for preset, folder in runs.items():
        doc = json.loads((folder / CONFIG).read_text())
        for q in doc["prompts"]:
            rows.append((f"{preset}\n{q['text']}", load_deformed(folder / q["slug"] / "mesh.obj", source)))
    radius = picture_radius(*(V for _, V in rows))
    pic = dict(radius=radius, size=size)
    pic["settings"] = picture_settings([V for _, V in rows], F, frames=1, **pic)
    grid = render_grid([(label, grid_views(V, F, **pic)) for label, V in rows],
                       title=f"presets on the default job (seed {seed})")
    path.parent.mkdir(parents=True, exist_ok=True)
    grid.save(path)
    return path


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("experiments/_work/compare"))
    p.add_argument("--presets", default=",".join(PRESETS))
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--results", type=Path, default=Path("experiments/RESULTS.md"))
    p.add_argument("--note", action="append", default=[], help="a line added under the table")
    p.add_argument("--figure", type=Path, default=None,
                   help="also write a render grid of every preset's first seed (e.g. docs/presets.png) and link it under the table")
    ns, extra = p.parse_known_args(argv)
    presets = [s for s in ns.presets.split(",") if s]
    seeds = [int(s) for s in ns.seeds.split(",") if s]
    rows: dict[str, dict[int, list[dict]]] = {}
    for preset in presets:
        for seed in seeds:
            rows.setdefault(preset, {})[seed] = run_one(ns.out / f"{preset}_s{seed}", preset, seed, extra)
            (ns.out / "summary.json").write_text(json.dumps(summarise(rows), indent=1))
    summary = summarise(rows)
    notes = [*per_prompt_table(rows), "", *ns.note]
    if ns.figure is not None:
        render_figure({p: ns.out / f"{p}_s{seeds[0]}" for p in presets}, ns.figure, seed=seeds[0])
        rel = Path(os.path.relpath(ns.figure.resolve(), ns.results.resolve().parent))  # the link, from RESULTS.md's folder
        notes[:0] = [f"Renders (seed {seeds[0]}, every preset and prompt, the four grid azimuths): ![presets]({rel.as_posix()})", ""]
    args = list(argv if argv is not None else sys.argv[1:])
    for i in range(len(args) - 1, -1, -1):  # the notes go under the table, not into the command line
        if args[i] == "--note":
            del args[i : i + 2]
    command = " ".join(["python", "experiments/compare_presets.py", *args])
    write_section(ns.results, table(summary, command=command, notes=notes))
    print(table(summary, command=command, notes=notes))


if __name__ == "__main__":
    main()
