"""A benchmark command run under the system's allocator settings and under ``posealign_jax.malloc_env``'s, alternately.

glibc reads its ``malloc`` settings when a process starts, so the two cannot share one process: this script runs the
given command (any benchmark here that prints a markdown table with ``… ms`` / ``… s`` cells) ``--rounds`` times
under each, alternating (system, kept, system, kept, …) so that a drift of the machine hits both alike. It prints each
run's table, then one table with the median over rounds of every timed cell under the two settings and their ratio
(kept / system; below 1 means the settings make it faster).

    .venv/bin/python benchmarks/bench_malloc.py -- benchmarks/bench_models.py --config xl_narrow64 --repeats 3
    .venv/bin/python benchmarks/bench_malloc.py --rounds 1 -- benchmarks/bench_pipeline.py --default-job --repeats 3
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys

from posealign_jax import malloc_env

TIME = re.compile(r"^\s*([0-9][0-9,]*(?:\.[0-9]+)?)\s*(ms|s)\s*$")


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _seconds(cell: str, header: str) -> float | None:
    """The time in ``cell`` ("812 ms", "1.2 s", or a bare number under a "… ms" / "… s" header), else None."""
    m = TIME.match(cell)
    if m:
        return float(m.group(1).replace(",", "")) * (1e-3 if m.group(2) == "ms" else 1.0)
    unit = re.search(r"\b(ms|s)$", header.strip())
    if unit and re.fullmatch(r"[0-9][0-9,]*(?:\.[0-9]+)?", cell):
        return float(cell.replace(",", "")) * (1e-3 if unit.group(1) == "ms" else 1.0)
    return None


def timed_cells(output: str) -> dict[tuple[str, str], float]:
    """``{(row label, column header): seconds}`` for every cell of a markdown table that holds one time.

    A row is labelled by its first two cells (the config or stage, and its size or prompt count).
    """
    found, header = {}, None
    for line in output.splitlines():
        if not line.lstrip().startswith("|"):
            header = None
            continue
        cells = _cells(line)
        if header is None:
            header = cells
            continue
        if all(set(c) <= set("-: ") for c in cells):
            continue
        label = " / ".join(cells[:2])
        for c, h in zip(cells, header):
            value = _seconds(c, h)
            if value is not None:
                found[(label, h)] = value
    return found


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=2, help="runs under each setting (default 2)")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- SCRIPT [ARG ...], run with this interpreter")
    args = ap.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        ap.error("give the benchmark to run after --")
    kept = malloc_env.environment({k: v for k, v in os.environ.items() if k not in malloc_env.KEEP_FREED})
    if kept is None:
        print("bench_malloc: error: the settings do not apply here (not glibc, or POSEALIGN_SYSTEM_MALLOC is set)",
              file=sys.stderr)
        return 2
    system = {k: v for k, v in os.environ.items() if k not in malloc_env.KEEP_FREED}
    system[malloc_env.OPT_OUT] = "1"  # a command that itself goes through the launcher keeps these settings too
    print(f"# {' '.join(command)}; {args.rounds} round(s) per setting, alternating", flush=True)
    results: dict[str, list[dict]] = {"system": [], "kept": []}
    for r in range(args.rounds):
        for name, env in (("system", system), ("kept", kept)):
            out = subprocess.run([sys.executable, *command], env=env, capture_output=True, text=True)
            print(f"\n## round {r + 1}, {name} settings (exit {out.returncode})\n{out.stdout.rstrip()}", flush=True)
            if out.returncode != 0:
                print(out.stderr[-3000:], file=sys.stderr)
                return out.returncode
            results[name].append(timed_cells(out.stdout))
    keys = [k for k in results["system"][0] if all(k in run for runs in results.values() for run in runs)]
    print("\n| row | column | system settings | kept freed memory | kept / system |")
    print("|---|---|---:|---:|---:|")
    for key in keys:
        a = statistics.median(run[key] for run in results["system"])
        b = statistics.median(run[key] for run in results["kept"])
        print(f"| {key[0]} | {key[1]} | {1e3 * a:.4g} ms | {1e3 * b:.4g} ms | {b / a:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
