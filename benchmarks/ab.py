"""Old commit against this checkout, in one run: a benchmark run alternately on both package trees.

The old commit is checked out in a ``git worktree`` (kept under ``--worktree``); each round runs the benchmark
script of *this* checkout twice, once importing the old tree's package (``PYTHONPATH=<worktree>/src``) and once
this checkout's, in alternating order, each writing its rows with ``--json``. The table gives, per row, the median
over rounds of each side and the ratio old / new (> 1: this checkout is faster). Works with bench_render.py and
bench_pipeline.py, whose ``--json`` rows it matches by their non-timing fields.

    .venv/bin/python benchmarks/ab.py --old 82090d6 --rounds 3 -- benchmarks/bench_render.py --res 64 --meshes 20k --no-naive
    .venv/bin/python benchmarks/ab.py --old 82090d6 --rounds 2 -- benchmarks/bench_pipeline.py --default-job --stages 2 --prompts 3

An old commit may import packages this checkout no longer depends on (82090d6 imports lineax and optimistix);
install them outside the environment and name the folder with ``--old-path``:

    .venv/bin/pip install --target /tmp/oldsite --no-deps lineax equinox optimistix
    .venv/bin/python benchmarks/ab.py --old 82090d6 --old-path /tmp/oldsite -- ...

A benchmark script that has since moved to names the old tree lacks runs on the old side as it was at
``--old-script-rev`` (e.g. 320398a, whose ``bench_pipeline.py`` times the same step through the old names).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worktree(rev: str, where: Path) -> Path:
    """A worktree of ``rev`` at ``where`` (reused when it is already there at that commit)."""
    sha = subprocess.check_output(["git", "-C", str(ROOT), "rev-parse", rev], text=True).strip()
    if where.exists():
        have = subprocess.check_output(["git", "-C", str(where), "rev-parse", "HEAD"], text=True).strip()
        if have == sha:
            return where
        raise SystemExit(f"ab: {where} holds {have[:10]}, not {rev}; remove it or pass another --worktree")
    subprocess.check_call(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(where), sha], stdout=subprocess.DEVNULL)
    return where


def run(script: list[str], src: str, out: Path) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": src + os.pathsep + str(ROOT / "benchmarks")}
    subprocess.check_call([sys.executable, *script, "--json", str(out)], env=env, cwd=ROOT)
    return json.loads(out.read_text())["rows"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", required=True, help="the commit to compare against")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--old-path", default=None,
                    help="a folder added to the old side's PYTHONPATH (packages the old commit needs, this one does not)")
    ap.add_argument("--old-script-rev", default=None,
                    help="run the benchmark script as it was at this commit on the old side")
    ap.add_argument("--worktree", type=Path, default=ROOT / "experiments" / "_work" / "ab_worktree")
    ap.add_argument("script", nargs=argparse.REMAINDER, help="-- then the benchmark script and its arguments")
    args = ap.parse_args(argv)
    script = args.script[1:] if args.script[:1] == ["--"] else args.script
    if not script:
        ap.error("give the benchmark after --")
    old_src = str(worktree(args.old, args.worktree) / "src")
    if args.old_path:
        old_src += os.pathsep + str(Path(args.old_path).resolve())
    sides = {"old": old_src, "new": str(ROOT / "src")}
    results: dict[str, list[list[dict]]] = {"old": [], "new": []}
    with tempfile.TemporaryDirectory() as tmp:
        scripts = {"old": script, "new": script}
        if args.old_script_rev:
            old_copy = Path(tmp) / Path(script[0]).name
            old_copy.write_text(subprocess.check_output(["git", "-C", str(ROOT), "show", f"{args.old_script_rev}:{script[0]}"], text=True))
            scripts["old"] = [str(old_copy), *script[1:]]
        for r in range(args.rounds):
            order = ("old", "new") if r % 2 == 0 else ("new", "old")
            for side in order:
                print(f"# round {r + 1}/{args.rounds}: {side} ({sides[side]}; {scripts[side][0]})", flush=True)
                results[side].append(run(scripts[side], sides[side], Path(tmp) / f"{side}{r}.json"))
    timing = lambda k: k.endswith("_s")  # noqa: E731
    first = results["new"][0]
    print(f"\n# {' '.join(script)}; old = {args.old}, new = this checkout; medians of {args.rounds} alternating rounds")
    for i, row in enumerate(first):
        key = ", ".join(f"{k}={v}" for k, v in row.items() if not timing(k))
        cells = []
        for k in (k for k in row if timing(k) and k != "compile_s"):
            o = statistics.median(rs[i][k] for rs in results["old"])
            n = statistics.median(rs[i][k] for rs in results["new"])
            cells.append(f"{k[:-2]} {1e3 * o:.0f} → {1e3 * n:.0f} ms ({o / n:.2f}×)")
        print(f"{key}: " + "; ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
