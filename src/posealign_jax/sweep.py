"""``python -m posealign_jax.sweep``: run a grid of jobs — meshes × presets × seeds (× guidance scales), every prompt of
a cell in one vmap — into one folder, resumable and split over processes, and collect one table.

Examples::

    python -m posealign_jax.sweep experiments/grids/presets.toml --out runs/presets              # every cell
    python -m posealign_jax.sweep experiments/grids/presets.toml --out runs/presets --shard 0/2  # one of two machines
    python -m posealign_jax.sweep experiments/grids/presets.toml --out runs/presets --shard 1/2  # the other
    python -m posealign_jax.sweep --collect runs/presets      # runs/presets/table.csv, table.md, index.html
    # every cell spread over two machines' devices (jax.distributed; run on each, process 0 writes DIR)
    python -m posealign_jax.sweep grid.toml --out /shared/runs --distributed --coordinator host0:1234 \
        --num-processes 2 --process-id 0

The grid file (TOML)::

    meshes = ["default", "cow.obj", {path = "horse.glb", up = "z", name = "horse"}]
    prompts = ["a giraffe", "a pig"]
    seeds = [0, 1]
    presets = ["posealign", "no_sharing"]
    guidance_scales = [5.0, 20.0]       # optional
    [settings]                          # optional: pipeline.Job fields for every cell
    stage1_steps = 40

This module parses the command line; ``pipeline._sweep`` checks the grid (every error before any model loads), runs
each cell with ``pipeline.run_job`` into DIR/cells/<id>/ (a finished cell is skipped, an interrupted one resumed
from its checkpoint: run the same command again) and writes the table. Exit status: 0 when this shard's cells are
finished (a prompt that stopped on a non-finite value is a warning and a miss in the table); 2 for bad input (one
line on stderr); 130 after Ctrl-C.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from . import cli
from .pipeline import JobError, collect_sweep, load_grid, parse_shard, run_sweep
from .priors import TrialPriorsWarning

PROG, TOOL = "sweep", "posealign_jax.sweep"


def _parser() -> argparse.ArgumentParser:
    p = cli.Parser(
        prog="python -m posealign_jax.sweep",
        description="Run a grid of PoseAlign jobs (meshes x presets x seeds x guidance scales; each cell one vmapped "
        "run of every prompt) into DIR/cells/<id>/, resumable and split over processes with --shard; --collect writes "
        "DIR/table.csv, DIR/table.md and DIR/index.html.",
        epilog="Grid keys: meshes, prompts, seeds, presets, guidance_scales (optional), [settings] (optional: Job field "
        "names such as stage1_steps, stage2_steps, views, resolution, model, clip, picture_size). Run the same command "
        "again to continue: finished cells are skipped, an interrupted one resumes from its checkpoint.",
    )
    add = p.add_argument
    add("grid", nargs="?", type=Path, default=None, metavar="GRID.toml", help="the grid file")
    add("--out", type=Path, default=None, metavar="DIR", help="the sweep folder (cells/, sweep.json, the table)")
    add("--shard", default="0/1", metavar="I/N",
        help="run the cells whose place in the ids' sorted order is I modulo N (default: 0/1, every cell)")
    add("--devices", default=None, metavar="N|all",
        help="shard each cell's prompts over N devices, or all (default: one device)")
    add("--collect", nargs="?", const=True, default=None, metavar="DIR",
        help="write DIR/table.csv, table.md and index.html from the cells finished so far: '--collect DIR' alone (or "
        "with GRID, which DIR must be the sweep of), or '--collect' after a run with GRID --out DIR")
    add("--distributed", action="store_true",
        help="join a jax.distributed run: every process runs this command (same grid and DIR), each cell's prompts are "
        "sharded over every process's devices, and process 0 writes DIR (resuming needs DIR on a shared filesystem)")
    add("--coordinator", default=None, metavar="HOST:PORT", help="--distributed: process 0's address")
    add("--num-processes", type=int, default=None, metavar="N", help="--distributed: how many processes join")
    add("--process-id", type=int, default=None, metavar="I", help="--distributed: this process's index, 0..N-1")
    add("--quiet", action="store_true", help="no progress bars or per-cell lines")
    add("--stop-after", type=int, default=None, help=argparse.SUPPRESS)  # testing: interrupt after N steps in all
    return p


def main(argv: list[str] | None = None, *, systems: dict | None = None) -> int:
    """Entry point; returns the exit status (0; 2 after a one-line error on stderr; 130 interrupted).

    ``systems``: an optional dict in which Poisson systems are kept between calls in one process (``run_sweep``).
    """

    def body() -> int:
        args = _parser().parse_args(argv)
        collect_dir = args.collect if isinstance(args.collect, str) else None
        if args.grid is None and args.collect is None:
            raise cli.UsageError("give a GRID.toml file (with --out DIR), or --collect DIR")
        if args.collect is True and (args.grid is None or args.out is None):
            raise cli.UsageError("--collect without DIR collects after a run: give GRID.toml and --out DIR, or --collect DIR")
        if collect_dir is not None and args.out is not None:
            raise cli.UsageError("--collect DIR collects without running: leave out --out (or give '--out DIR --collect')")
        if args.grid is None and (args.shard != "0/1" or args.devices is not None or args.stop_after is not None):
            raise cli.UsageError("--shard, --devices and --stop-after run a grid: give GRID.toml and --out DIR")
        if args.grid is not None and args.out is None and collect_dir is None:
            raise cli.UsageError("give --out DIR, the sweep folder")
        if args.stop_after is not None and args.stop_after < 0:
            raise cli.UsageError(f"--stop-after {args.stop_after}: give a non-negative number of steps")
        shard = parse_shard(args.shard)
        joining = [args.coordinator, args.num_processes, args.process_id]
        if not args.distributed and any(v is not None for v in joining):
            raise cli.UsageError("--coordinator, --num-processes and --process-id join a distributed sweep: add --distributed")
        if args.distributed:
            if args.grid is None or args.out is None:
                raise cli.UsageError("--distributed runs a grid: give GRID.toml and --out DIR")
            if shard != (0, 1):
                raise cli.UsageError("--shard splits the cells over independent processes and --distributed joins processes "
                                     "in every cell: give one of them")
            if any(v is None for v in joining) and any(v is not None for v in joining):
                raise cli.UsageError("give all of --coordinator, --num-processes and --process-id, or none (jax.distributed "
                                     "then finds them in the cluster's environment)")
            if args.num_processes is not None and not 0 <= args.process_id < args.num_processes:
                raise cli.UsageError(f"--process-id {args.process_id}: give 0..{args.num_processes - 1}")
        grid = None if args.grid is None else load_grid(args.grid)
        writer = True
        if args.distributed:
            from .pipeline import initialize_distributed

            kwargs = {} if args.coordinator is None else dict(
                coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id)
            try:
                initialize_distributed(**kwargs)
            except (RuntimeError, ValueError) as err:
                raise cli.UsageError(f"--distributed: cannot join the run ({str(err).splitlines()[0] if str(err) else type(err).__name__})") from None
            import jax

            writer = jax.process_index() == 0
        log = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr))
        if args.out is not None:
            command = ["python", "-m", TOOL, *(sys.argv[1:] if argv is None else argv)]
            with cli.print_warnings(PROG, TrialPriorsWarning):
                warnings.simplefilter("once", TrialPriorsWarning)  # every cell loads the bundle: say it once
                result = run_sweep(grid, args.out, shard=shard, devices=args.devices, progress=not args.quiet, log=log,
                                   command=command, systems=systems, stop_after=args.stop_after,
                                   distributed=args.distributed)
            if not writer:
                return 0  # process 0 reports and collects
            if result.stopped:
                print(f"stopped after {args.stop_after} steps (--stop-after); run the same command again to continue",
                      file=sys.stderr)
                return 0
            where = "" if shard == (0, 1) else f"shard {shard[0]}/{shard[1]}: "
            print(f"{where}{len(result.cells)} cell(s): {len(result.ran)} run, {len(result.resumed)} resumed, "
                  f"{len(result.skipped)} finished before; wrote {result.out}")
            if result.failed:
                print(f"{PROG}: warning: {len(result.failed)} cell(s) have a prompt that stopped on a non-finite value "
                      f"(misses in the table): {', '.join(result.failed)}", file=sys.stderr)
            if args.collect is not True:
                return 0
        table = collect_sweep(args.out if collect_dir is None else Path(collect_dir), grid=grid if collect_dir else None)
        print(table.files[1].read_text(encoding="utf-8").split("## Every prompt")[0].rstrip())
        print("wrote " + ", ".join(str(f) for f in table.files))
        if table.unfinished:
            shown = ", ".join(table.unfinished[:5]) + (", ..." if len(table.unfinished) > 5 else "")
            n_cells = len({r["cell"] for r in table.rows})
            print(f"{PROG}: warning: {len(table.unfinished)} of {n_cells} cells are not finished ({shown}): their rows have "
                  "no figures; run their shards, then --collect again", file=sys.stderr)
        return 0

    return cli.run_main(PROG, body, errors=(JobError,),
                        interrupted="interrupted; run the same command again to continue (finished cells are kept, the "
                        "interrupted one resumes from its checkpoint)")


if __name__ == "__main__":
    sys.exit(main())
