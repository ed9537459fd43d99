"""``python -m posealign_jax.evaluate``: the paper's metrics of deformed meshes against their source.

Examples::

    python -m posealign_jax.evaluate --source cow.obj --mesh runs/cow/a_giraffe/mesh.obj --prompt "a giraffe"
    python -m posealign_jax.evaluate --run runs/default --json runs/default_evaluation.json

Metrics of each deformed mesh (paper Tables 1-3, in the source's normalised frame): ``metrics.compute_metrics``
(see ``posealign_jax.metrics`` for each one: CLIP score, Gaussian-curvature similarity, aspect ratio,
self-intersections, volume, the clean-mesh gates, in the tiny world the evaluator's species accuracy and pose kept,
and LPIPS with ``--lpips FILE``). No LPIPS weights are shipped; the file is the state dict of ``lpips.LPIPS`` saved as
safetensors, and without it the metric is skipped. ``python -m posealign_jax.run`` writes the same metrics into each
prompt's ``metrics.json``. Every user error is one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import cli
from .cli import UsageError
from .metrics import CLIP_SCORE_VIEWS, EVALUATOR_VIEWS, LPIPS_SIZE, LPIPS_VIEWS, compute_metrics, format_table, load_deformed
from .pipeline import JobError, load_clip_spec, load_tiny_spec
from .priors import MANIFEST, TrialPriorsWarning, bundle_root

PROG = "evaluate"

LPIPS_NOTE = ("LPIPS skipped: it needs AlexNet/VGG-16 LPIPS weights, none are shipped; give --lpips FILE (an lpips.LPIPS "
              "state dict saved as safetensors)")


# --- command line ------------------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = cli.Parser(
        prog="python -m posealign_jax.evaluate",
        description="Metrics of deformed meshes against their source: CLIP score over 180 azimuths, Gaussian-curvature "
        "similarity, mean aspect ratio, self-intersection ratio, volume relative to the source, in the tiny world "
        "the evaluator's species accuracy and pose-kept rate, and LPIPS between source and deformed renders when "
        "--lpips weights are given (none are shipped).",
        epilog="Give either --source with one --mesh per --prompt, or --run DIR (a folder written by "
        "python -m posealign_jax.run: its config.json, source.obj and <prompt>/mesh.obj). Errors: one line, exit status 2.",
    )
    p.add_argument("--source", type=Path, metavar="PATH", help="the source mesh (OBJ, PLY, OFF, STL, GLB)")
    p.add_argument("--mesh", "--deformed", dest="meshes", action="append", type=Path, default=[], metavar="PATH",
                   help="a deformed mesh with the source's faces (e.g. a run's mesh.obj); repeatable, one per --prompt")
    p.add_argument("--prompt", dest="prompts", action="append", default=[], metavar="TEXT", help="the prompt of the matching --mesh; repeatable")
    p.add_argument("--run", type=Path, metavar="DIR", help="a run folder of python -m posealign_jax.run (instead of --source/--mesh/--prompt)")
    p.add_argument("--clip", default=None, metavar="tiny|DIR|none",
                   help="CLIP for the CLIP score: 'tiny' (the shipped tiny priors' CLIP), a tiny bundle folder, a transformers "
                   "CLIP snapshot folder, or 'none' (default: the run's CLIP with --run, else 'tiny'; skipped with a note "
                   "when the default tiny priors are absent)")
    p.add_argument("--evaluator", default=None, metavar="tiny|DIR|none",
                   help="species/pose evaluator: 'tiny', a tiny bundle folder, or 'none' (default: the run's tiny bundle with "
                   "--run, else 'tiny' when the shipped tiny priors exist)")
    p.add_argument("--views", type=int, default=CLIP_SCORE_VIEWS, metavar="N", help=f"CLIP-score azimuths (default {CLIP_SCORE_VIEWS})")
    p.add_argument("--evaluator-views", type=int, default=EVALUATOR_VIEWS, metavar="N",
                   help=f"random views judged by the evaluator (default {EVALUATOR_VIEWS})")
    p.add_argument("--up", default=None, metavar="AXIS", help="the files' up axis (x, y, z, -x, -y, -z), re-oriented to +y (default: y; "
                   "with --run: the run's)")
    p.add_argument("--lpips", type=Path, default=None, metavar="FILE",
                   help="LPIPS weights: an lpips.LPIPS(net='alex'|'vgg') state dict as safetensors, e.g. made with python -c "
                   "\"import lpips, safetensors.torch as s; s.save_model(lpips.LPIPS(net='alex'), 'lpips_alex.safetensors')\" "
                   "(default: none, LPIPS skipped)")
    p.add_argument("--lpips-views", type=int, default=LPIPS_VIEWS, metavar="N",
                   help=f"CLIP-score azimuths rendered for LPIPS (default {LPIPS_VIEWS})")
    p.add_argument("--lpips-size", type=int, default=LPIPS_SIZE, metavar="PX", help=f"LPIPS render size (default {LPIPS_SIZE})")
    p.add_argument("--concept", dest="concepts", action="append", type=cli.concept_arg, default=[], metavar="NAME=FILE",
                   help="the concept file (python -m posealign_jax.invert) of <NAME> in a prompt, whose CLIP score is against "
                   "its references' image embedding; repeatable (default: with --run, the run's)")
    p.add_argument("--seed", type=cli.seed_arg, default=0, help="seed of the evaluator's cameras (default 0)")
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="also write the results as JSON to this file (default: none)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    return p


def _inputs(args) -> tuple[Path, list[Path], list[str], str | None, str | None, str | None]:
    """(source, meshes, prompts, up, clip spec, evaluator spec) from --run or the explicit flags."""
    if args.run is not None:
        if args.source is not None or args.meshes or args.prompts:
            raise UsageError("give either --run or --source/--mesh/--prompt, not both")
        cfg_path = args.run / "config.json"
        try:
            cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise UsageError(f"--run {args.run}: no readable config.json of python -m posealign_jax.run ({err})") from None
        if cfg.get("tool") != "posealign_jax.run":
            raise UsageError(f"--run {args.run}: {cfg_path} was not written by python -m posealign_jax.run")
        slugs = [p["slug"] for p in cfg["prompts"]]
        meshes = [args.run / s / "mesh.obj" for s in slugs]
        missing = [str(m) for m in meshes if not m.is_file()]
        if missing:
            raise UsageError(f"--run {args.run}: the run has not finished ({', '.join(missing)} missing; continue it with --resume)")
        models = cfg.get("models", {})
        up = args.up if args.up is not None else cfg.get("mesh", {}).get("up")
        clip = args.clip if args.clip is not None else models.get("clip_spec")
        if args.clip is None and clip in (None, "none") and models.get("score_clip"):
            clip = models["score_clip"]  # a preset optimised without CLIP: the CLIP its run scored with
        ev = args.evaluator if args.evaluator is not None else models.get("evaluator_spec") or "none"
        return args.run / "source.obj", meshes, [p["text"] for p in cfg["prompts"]], up, clip, ev
    if args.source is None:
        raise UsageError("give --source with --mesh/--prompt pairs, or --run DIR")
    if not args.meshes:
        raise UsageError("give at least one --mesh (a deformed copy of --source) with its --prompt")
    if len(args.meshes) != len(args.prompts):
        raise UsageError(f"{len(args.meshes)} --mesh but {len(args.prompts)} --prompt: give one prompt per mesh, in order")
    return args.source, list(args.meshes), list(args.prompts), args.up, args.clip, args.evaluator


def _shipped_tiny_exists() -> bool:
    return (bundle_root("tiny") / MANIFEST).is_file()


def _prepare_output(path: Path, what: str) -> list[Path]:
    """Make sure a file can be written at ``path`` before any work: create its missing folders and write (then
    remove) a probe file beside it; returns the folders created, deepest first (UsageError when it cannot)."""
    import tempfile

    if path.is_dir():
        raise UsageError(f"{what} {path} is a folder; give a file name")
    missing, p = [], path.parent
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    if not p.is_dir():
        raise UsageError(f"{what} {path} cannot be written: {p} is a file, not a folder")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        _remove_empty(missing)
        raise UsageError(f"{what} {path} cannot be written ({err.strerror or err})") from None
    return missing


def _remove_empty(folders: Sequence[Path]) -> None:
    """Remove ``folders`` (deepest first) while they are empty."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            break


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Load the meshes and models, compute the metrics; returns the JSON document (UsageError on bad input)."""
    source_path, mesh_paths, prompts, up, clip_spec, ev_spec = _inputs(args)
    for i, p in enumerate(prompts):
        if not str(p).strip():
            raise UsageError(f"prompt {i + 1} is empty")
    if args.views < 0 or args.evaluator_views < 0 or args.lpips_views < 0:
        raise UsageError("--views, --evaluator-views and --lpips-views must be non-negative")
    if args.json is not None and args.json.exists() and not args.overwrite:
        raise UsageError(f"--json {args.json} already exists; pass --overwrite to replace it")
    created = [] if args.json is None else _prepare_output(args.json, "--json")
    try:
        return _run(args, source_path, mesh_paths, prompts, up, clip_spec, ev_spec)
    except BaseException:
        _remove_empty(created)  # the folders made for --json, when nothing was written into them
        raise


def _run(args, source_path, mesh_paths, prompts, up, clip_spec, ev_spec) -> dict[str, Any]:
    from .geometry import MeshError, load_mesh

    try:
        source = load_mesh(source_path, up=up)
        deformed = [load_deformed(m, source) for m in mesh_paths]
    except MeshError as err:
        raise UsageError(str(err)) from None
    notes = []
    lpips = None
    if args.lpips is None:
        notes.append(LPIPS_NOTE)
    elif args.lpips_views > 0:
        from .models import LPIPS_MIN_SIZE as MIN_SIZE
        from .models import LPIPSWeightsError, load_lpips

        try:
            lpips = load_lpips(args.lpips)
        except LPIPSWeightsError as err:
            raise UsageError(f"--lpips {err}") from None
        if args.lpips_size < MIN_SIZE[lpips.net]:
            raise UsageError(f"--lpips-size {args.lpips_size}: the {lpips.net} trunk needs renders of at least "
                             f"{MIN_SIZE[lpips.net]} px")
    clip = None
    if clip_spec is None:  # the default: the shipped tiny CLIP when it exists
        if _shipped_tiny_exists():
            clip_spec = "tiny"
        else:
            notes.append("CLIP score skipped: the tiny priors are not shipped and no --clip was given")
    if clip_spec not in (None, "none") and args.views > 0:
        clip = load_clip_spec(clip_spec)
    evaluator = None
    if ev_spec is None:
        ev_spec = "tiny" if _shipped_tiny_exists() else "none"
        if ev_spec == "none":
            notes.append("evaluator metrics skipped: the tiny priors are not shipped and no --evaluator was given")
    if ev_spec != "none" and args.evaluator_views > 0:
        root = bundle_root(ev_spec)
        if root is None:
            raise UsageError(f"--evaluator {ev_spec}: not a tiny bundle folder (no MANIFEST.json); give 'tiny', a bundle folder or 'none'")
        evaluator = load_tiny_spec(ev_spec if ev_spec == "tiny" else root, what="--evaluator").evaluator
    concepts = _concepts(args, prompts, clip)
    results = compute_metrics(np.asarray(source.vertices), deformed, np.asarray(source.faces), prompts, clip=clip,
                              evaluator=evaluator, clip_views=args.views, evaluator_views=args.evaluator_views, seed=args.seed,
                              lpips=lpips, lpips_views=args.lpips_views, lpips_size=args.lpips_size, concepts=concepts)
    if evaluator is not None:
        # the evaluator judges only the tiny world's species: say so for prompts outside it (run would refuse them)
        from .priors import world

        for i, p in enumerate(prompts):
            try:
                world.parse_species(p)
            except ValueError as err:
                notes.append(f"species and pose not measured for prompt {i + 1}: {err}")
    for r, m in zip(results, mesh_paths):
        r["mesh"] = str(m)
    doc = {
        "source": str(source_path),
        "up": up,
        "clip": clip_spec if clip is not None else None,
        "evaluator": ev_spec if evaluator is not None else None,
        "lpips": {"weights": str(args.lpips), "net": lpips.net, "views": args.lpips_views, "size": args.lpips_size} if lpips is not None else None,
        "notes": notes,
        "results": results,
    }
    if args.json is not None:
        cli.write_json(args.json, doc)
    return doc


def _concepts(args, prompts: Sequence[str], clip) -> dict[str, Any]:
    """The concepts the prompts name: ``--concept`` files, else (``--run``) the run's, whose sha256 must be the
    recorded one; each checked against the scoring CLIP (UsageError)."""
    from ._io import sha256
    from .guidance import ConceptError, check_concept, load_concept, placeholders
    from .pipeline import parse_prompt

    given = {n: (f, None) for n, f in args.concepts}
    if not given and args.run is not None:
        recorded = json.loads((args.run / "config.json").read_text(encoding="utf-8")).get("settings", {}).get("concepts", {})
        given = {n: (d["path"], d["sha256"]) for n, d in recorded.items()}
    out = {}
    for i, p in enumerate(prompts):
        try:
            names = [n for text in parse_prompt(p).texts for n in placeholders(text)]
        except ValueError as err:
            raise UsageError(f"prompt {i + 1}: {err}") from None
        for n in names:
            if n in out:
                continue
            if n not in given:
                raise UsageError(f"prompt {i + 1} {p!r} uses <{n}>, but no --concept {n}=FILE is given")
            path, digest = given[n]
            try:
                if digest is not None and Path(path).is_file() and sha256(path) != digest:
                    raise ConceptError(f"{path} has changed since the run (its sha256 differs from config.json's)")
                out[n] = load_concept(path)
                if clip is not None:
                    check_concept(out[n], clip=clip)
            except ConceptError as err:
                raise UsageError(f"--concept {n}={path}: {err}") from None
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0, or 2 after a one-line error on stderr)."""

    def body() -> int:
        args = _parser().parse_args(argv)
        with cli.print_warnings(PROG, TrialPriorsWarning):
            doc = run(args)
        print(format_table(doc["results"]))
        for note in doc["notes"]:
            print(f"note: {note}")
        if args.json is not None:
            print(f"wrote {args.json}")
        return 0

    return cli.run_main(PROG, body, errors=(JobError,))


if __name__ == "__main__":
    sys.exit(main())
