"""``python -m posealign_jax.run``: deform a mesh toward text prompts with PoseAlign (Stage I, then Stage II).

Examples::

    python -m posealign_jax.run                 # the embedded default job (below), tiny priors, CPU
    python -m posealign_jax.run --mesh cow.obj --prompt "a giraffe" --prompt "a pig" \\
        --model IF-I-XL-v1.0/ --clip clip-vit-base-patch32/ --out runs/cow
    python -m posealign_jax.run --plan --model if-i-xl --clip clip-vit-b32 --dtype float16 \
        --accelerator rtx-6000-ada --mesh cow.obj --out runs/cow_plan   # memory and time, no weights read

The embedded default job: a **sitting horse** of the tiny world (the first held-out individual,
``world.HELD_OUT.seed_start``, about 2,500 faces) deformed toward "a giraffe", "an elephant" and "a dachshund" with
the tiny priors and the ``posealign`` preset. The tiny diffusion prior has seen giraffes (and horses) only standing, so
"a giraffe" asks for a pose the prior is biased against; elephants and dachshunds it has seen in every pose.

This module only parses the command line into a ``pipeline.Job`` and calls ``pipeline.run_job``, which resolves the
settings (the preset, then the tiny bundle's recommendations, then the flags), owns the output folder (lock, resume,
overwrite, checkpoints) and writes it; see ``pipeline._job`` for the folder's layout. Exit status: 0 when done; 2 for
bad input (one line on stderr) or when a prompt stopped on a non-finite value (its last good mesh is written); 130
after Ctrl-C.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import cli
from .metrics import format_table
from .pipeline import ACCELERATORS, REFERENCE_MODELS, check_plan_target, format_plan, plan_job, write_plan
from .pipeline import DEFAULT_PROMPTS, PRESETS, Job, JobError, ReportWarning, prompt_slugs, run_job, slugify  # noqa: F401 (slugs: the folder names)
from .priors import TrialPriorsWarning

PROG, TOOL = "run", "posealign_jax.run"
DEFAULT_OUT = Path("runs") / "default"
INTERRUPTED = cli.INTERRUPTED
_PAPER = "the tiny bundle's recommendation, else"


def _t_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give two fractions LO,HI, e.g. 0.02,0.98") from None
    if not 0.0 <= lo <= hi <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r}: need 0 <= LO <= HI <= 1")
    return lo, hi


def _parser() -> argparse.ArgumentParser:
    p = cli.Parser(
        prog="python -m posealign_jax.run",
        description="Deform a mesh toward text prompts with PoseAlign: Stage I (Laplacian coordinates, CLIP loss) then "
        "Stage II (Jacobians, pose-aligned SDS), every prompt in one vmapped run. Without arguments: the embedded default "
        "job, a sitting horse of the tiny world deformed toward 'a giraffe', 'an elephant' and 'a dachshund', steering away from 'a horse', with the tiny priors.",
        epilog="Settings: the preset's (the paper's) values, replaced by the tiny bundle's recommended run settings when the "
        "tiny priors are used, replaced by flags. Writes OUT/config.json, OUT/source.obj, OUT/checkpoints/ and per prompt "
        "OUT/<slug>/{mesh.obj, stage1.obj, renders.png, turntable.gif, loss.png, metrics.json, config.json}. "
        "Exit status 0 when done, 2 on bad input or when a prompt stopped on a non-finite value.",
    )
    add = p.add_argument
    add("--mesh", type=Path, default=None, metavar="PATH",
        help="source mesh (OBJ, PLY, OFF, STL, GLB) (default: the embedded sitting horse, ~2,500 faces)")
    add("--prompt", dest="prompts", action="append", default=[], metavar="TEXT",
        help="a target prompt; repeatable (default: " + ", ".join(repr(t) for t in DEFAULT_PROMPTS) + ")")
    add("--out", type=Path, default=DEFAULT_OUT, metavar="DIR", help=f"output folder (default: {DEFAULT_OUT})")
    add("--preset", choices=PRESETS, default="posealign", metavar="NAME",
        help="posealign (default), or a baseline/ablation: " + ", ".join(PRESETS[1:]))
    add("--model", default="tiny", metavar="tiny|DIR",
        help="diffusion prior: 'tiny' (the shipped tiny priors), a tiny bundle folder, or a local diffusers "
        "DeepFloyd-IF pipeline root (unet/, scheduler/, text_encoder/, tokenizer/) (default: tiny)")
    add("--clip", default="tiny", metavar="tiny|DIR",
        help="CLIP of the Stage I loss: 'tiny' (the tiny bundle's: --model's when it is one, else the shipped "
        "one), a tiny bundle folder, or a transformers CLIP snapshot folder (default: tiny)")
    add("--stage1-steps", type=int, default=None, metavar="N", help=f"Stage I steps (default: {_PAPER} the paper's 200)")
    add("--stage2-steps", type=int, default=None, metavar="N", help=f"Stage II steps (default: {_PAPER} the paper's 800)")
    add("--views", type=int, default=None, metavar="N", help=f"cameras per step in both stages (default: {_PAPER} 8)")
    add("--stage1-views", type=int, default=None, metavar="N", help="Stage I's cameras per step, before --views (default: --views)")
    add("--stage2-views", type=int, default=None, metavar="N", help="Stage II's cameras per step, before --views (default: --views)")
    add("--resolution", type=int, default=None, metavar="PX",
        help=f"render size of both stages (default: {_PAPER} each model's input size)")
    add("--guidance-scale", type=float, default=None, metavar="S",
        help=f"classifier-free guidance scale of the SDS stages (default: {_PAPER} 100)")
    add("--t-range", type=_t_range, default=None, metavar="LO,HI",
        help=f"SDS timesteps as fractions of T, drawn uniformly in [LO, HI] (default: {_PAPER} 0.02,0.98)")
    add("--reference-ratio", type=float, default=None, metavar="R",
        help=f"pose-aligned SDS: the reference branch is noised to floor(R * t) (default: {_PAPER} the paper's 0.5)")
    add("--sharing-bias", type=float, default=None, metavar="B",
        help="pose-aligned SDS: added to the target's attention scores on the reference's keys; > 0 weights the "
        f"reference (the source's pose) more (default: {_PAPER} 0)")
    add("--sharing-locality", type=float, default=None, metavar="SIGMA",
        help="pose-aligned SDS: a spatial prior on the reference's keys, each target pixel drawing on the reference "
        f"within about SIGMA image widths of it (default: {_PAPER} off, the paper's sharing)")
    add("--reference-scale", type=float, default=None, metavar="R",
        help="pose-aligned SDS: give the reference a guidance scale of its own, eps_u + S (eps_c - eps_u) + "
        "R (eps_c,ref - eps_c), with unshared eps_u and eps_c, instead of sharing in both CFG halves, where the "
        f"reference's effect largely cancels (default: {_PAPER} off, the paper's form)")
    add("--negative-prompt", default=None, metavar="TEXT",
        help="what the SDS stages' classifier-free guidance steers away from, e.g. the source's species; read with the "
        "prompts' suffix; '' = none (default: 'a horse' for the embedded sitting horse, else none)")
    add("--negative-weight", type=float, default=None, metavar="W",
        help="how far CFG's unconditional branch moves toward --negative-prompt, in [0, 1]: its text states are "
        f"(1 - W) T5('') + W T5(negative) (default: {_PAPER} 1)")
    add("--stage1-directional-weight", type=float, default=None, metavar="W",
        help="weight of TextDeformer's directional CLIP term in Stage I: the change of the renders' CLIP embedding from "
        f"the source's is aimed along the text direction from --base-prompt to the prompt (default: {_PAPER} 0 = off)")
    add("--base-prompt", default=None, metavar="TEXT",
        help="what the source mesh is, e.g. 'a horse': the start of the directional term's text direction (default: "
        "'a horse' for the embedded sitting horse, else none; needed with --stage1-directional-weight)")
    add("--stage1-lr", type=float, default=None, metavar="LR",
        help=f"Stage I's Adam learning rate (default: {_PAPER} the paper's 2e-5)")
    add("--stage2-lr", type=float, default=None, metavar="LR",
        help=f"Stage II's Adam learning rate (default: {_PAPER} the paper's 2.5e-3)")
    add("--regularizer-weight", type=float, default=None, metavar="W",
        help=f"weight of Stage II's Jacobian regulariser (default: {_PAPER} the preset's: 1e3 for posealign)")
    add("--rotation-weight", type=float, default=None, metavar="W",
        help="weight of Stage II's rotation regulariser, W * mean |skew(J)|^2 over faces: it resists parts turning away "
        f"from the source's orientation and leaves stretch free (default: {_PAPER} 0 = off)")
    for n in (1, 2):
        add(f"--stage{n}-shrink-weight", type=float, default=None, metavar="W",
            help=f"weight of Stage {'I' * n}'s shrink regulariser, W * mean over faces of sum_k relu(1 - s_k)^2 over the "
            "face's principal stretches s from the source: it resists thinning (a stick) and leaves stretching free "
            f"(default: {_PAPER} 0 = off)")
        add(f"--stage{n}-anisotropy-weight", type=float, default=None, metavar="W",
            help=f"weight of Stage {'I' * n}'s anisotropy regulariser, W * mean over faces of relu(s1/s2 - 2)^2 over the "
            "face's principal stretches s1 >= s2 from the source: it resists faces pulled into needles and leaves "
            f"uniform growth free (default: {_PAPER} 0 = off)")
        add(f"--stage{n}-contact-weight", type=float, default=None, metavar="W",
            help=f"weight of Stage {'I' * n}'s contact regulariser: vertices at least two mean edge lengths apart in the "
            "source pay relu(1 - d/e)^2 for coming within one edge length e of each other, so that a limb cannot be "
            f"folded into the body (default: {_PAPER} 0 = off)")
    add("--seed", type=cli.seed_arg, default=0, help="run seed: prompt i of stage n uses fold_in(fold_in(PRNGKey(seed), n), i) (default: 0)")
    add("--region", type=Path, default=None, metavar="FILE",
        help="deform only this region of the mesh: a .npy of one weight in [0, 1] per vertex of the --mesh file, or a "
        "text file of 0-based vertex indices (whitespace or comma separated), in the file's own vertex order (as "
        "drag's --handle); vertices outside it keep their source positions exactly (default: the whole mesh)")
    add("--region-rings", type=int, default=None, metavar="N",
        help="--region: vertex rings over which the deformation fades out towards the region's border; 0 = a hard "
        "border (default: 2)")
    add("--concept", dest="concepts", type=cli.concept_arg, action="append", default=[], metavar="NAME=FILE",
        help="a learned concept (python -m posealign_jax.invert) that <NAME> in a prompt stands for; repeatable. "
        "Stage II reads the prompt with the concept's T5 vectors; Stage I's CLIP loss aims at the concept's "
        "reference images' CLIP embedding instead of a text embedding")
    add("--up", default=None, metavar="AXIS", help="the --mesh file's up axis (x, y, z, -x, -y, -z), re-oriented to +y (default: y)")
    add("--devices", default=None, metavar="N|all", help="shard the prompts over N devices, or all (default: one device)")
    add("--checkpoint-every", type=int, default=25, metavar="N",
        help="write OUT/checkpoints every N steps and at the end of each stage (default: 25)")
    add("--resume", action="store_true", help="continue the run in OUT (same settings) from its last checkpoint")
    add("--overwrite", action="store_true", help="replace OUT if it is a run folder written by this tool")
    add("--picture-size", type=int, default=192, metavar="PX", help="pixels per view in renders.png and turntable.gif (default: 192)")
    add("--turntable-frames", type=int, default=16, metavar="N", help="frames of turntable.gif (default: 16)")
    add("--score-views", type=int, default=180, metavar="N",
        help="azimuths of the CLIP score in metrics.json, with the preset's CLIP or, for presets without one, the tiny "
        "bundle's CLIP (or a given --clip folder); 0 skips it (default: 180)")
    add("--evaluator-views", type=int, default=16, metavar="N",
        help="views judged by the tiny evaluator in metrics.json; 0 skips it (default: 16)")
    add("--plan", action="store_true",
        help="plan instead of running: build both stages' steps from the models' config files alone (no weight is "
        "read), print their memory, FLOPs and projected time on --accelerator, write OUT/plan.json; --model/--clip "
        "may also name the shipped configurations " + " and ".join(repr(k) for k in REFERENCE_MODELS))
    add("--accelerator", default="h100-sxm", choices=list(ACCELERATORS), metavar="CARD",
        help="--plan: the card to project onto: " + ", ".join(ACCELERATORS) + " (default: h100-sxm)")
    add("--dtype", default="float32", choices=("float32", "float16", "bfloat16"),
        help="parameter dtype of real snapshots, for a run and for --plan (the tiny priors run in float32) (default: float32)")
    add("--force", action="store_true",
        help="run even when the up-front memory check says a step cannot fit this machine")
    add("--quiet", action="store_true", help="no progress bars")
    add("--stop-after", type=int, default=None, help=argparse.SUPPRESS)  # testing: interrupt after N steps in all
    return p


#: flags that are Job fields of the same name (the rest: prompts' default, --out, --resume/--overwrite, --quiet).
JOB_FLAGS = ("mesh", "preset", "model", "clip", "seed", "up", "stage1_steps", "stage2_steps", "views", "stage1_views", "stage2_views", "resolution",
             "guidance_scale", "t_range", "reference_ratio", "sharing_bias", "sharing_locality", "reference_scale", "stage1_lr", "stage2_lr",
             "regularizer_weight", "rotation_weight", "stage1_shrink_weight", "stage2_shrink_weight", "stage1_anisotropy_weight", "stage2_anisotropy_weight", "stage1_contact_weight", "stage2_contact_weight",
             "stage1_directional_weight", "base_prompt", "devices", "checkpoint_every", "picture_size", "turntable_frames", "score_views",
             "evaluator_views", "dtype", "region", "region_rings", "concepts", "negative_prompt", "negative_weight")


def job_from_args(args: argparse.Namespace) -> Job:
    """The ``pipeline.Job`` a parsed command line names (no --prompt: the default prompts)."""
    return Job(prompts=tuple(args.prompts) or DEFAULT_PROMPTS, **{k: getattr(args, k) for k in JOB_FLAGS})


def main(argv: list[str] | None = None, *, systems: dict | None = None) -> int:
    """Entry point; returns the exit status (0; 2 after a one-line error on stderr or a non-finite stop; 130 interrupted).

    ``systems``: an optional dict in which Poisson systems are kept between calls in one process (``pipeline.run_job``).
    """

    def body() -> int:
        args = _parser().parse_args(argv)
        if args.stop_after is not None and args.stop_after < 0:
            raise cli.UsageError(f"--stop-after {args.stop_after}: give a non-negative number of steps")
        command = ["python", "-m", TOOL, *(sys.argv[1:] if argv is None else argv)]
        if args.plan:
            return _plan(args, command)
        if args.model in REFERENCE_MODELS or args.clip in REFERENCE_MODELS:
            raise cli.UsageError(f"--model/--clip {args.model if args.model in REFERENCE_MODELS else args.clip}: a shipped "
                                 "configuration for --plan only; to run, give the snapshot's folder")
        with cli.print_warnings(PROG, TrialPriorsWarning, ReportWarning):
            result = run_job(job_from_args(args), args.out, resume=args.resume, overwrite=args.overwrite,
                             progress=not args.quiet, log=lambda line: print(line, file=sys.stderr), command=command,
                             systems=systems, stop_after=args.stop_after, force=args.force)
        if result.stopped_after is not None:
            print(f"stopped after {result.stopped_after} steps (--stop-after); continue with --resume", file=sys.stderr)
            return 0
        print(format_table(result.metrics))
        print(f"wrote {result.out}")
        if result.failures:
            print(f"{PROG}: error: {len(result.failures)} prompt stage(s) stopped on a non-finite value: "
                  + " | ".join(result.failures), file=sys.stderr)
            return cli.USAGE_ERROR
        return 0

    return cli.run_main(PROG, body, errors=(JobError,),
                        interrupted="interrupted; continue with --resume (checkpoints are in OUT/checkpoints)")


def _plan(args, command) -> int:
    """``--plan``: print the plan and write OUT/plan.json (an existing plan.json is replaced, nothing else)."""
    check_plan_target(args.out)
    with cli.print_warnings(PROG, TrialPriorsWarning, ReportWarning):
        plan = plan_job(job_from_args(args), accelerator=args.accelerator, dtype=args.dtype,
                        log=lambda line: None if args.quiet else print(line, file=sys.stderr))
    plan["command"] = command
    target = write_plan(args.out, plan)
    print(format_plan(plan))
    print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
