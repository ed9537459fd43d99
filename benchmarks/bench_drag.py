"""Drag: Gauss–Newton vs the paper's 300 Adam steps, same energy, same run.

Run:  .venv/bin/python benchmarks/bench_drag.py [--write]

For each shared mesh (vase1, guitar, chair1) and representation: handles = the top vertex and its
one-ring displaced by (0.15, 0.10, 0), anchors = the lowest 5% of vertices (as in
experiments/drag_experiment.py). Correctness first: the Gauss–Newton result must meet the
acceptance targets (handles ≤ 1e-3, anchors ≤ 1e-4). Timings are warm (compiled on a first call,
compile time reported separately), best of ``REPEATS``, ``block_until_ready``. Adam runs its 300
steps at its default learning rate and at 1/3× and 3× of it; its "final accuracy" is the best of
the three, its time the 300 steps. The ratio is Adam time / Gauss–Newton time. ``--write`` replaces
the ``## Drag`` section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import jax
import numpy as np

from posealign_jax.geometry import load_mesh, poisson_system
from posealign_jax.pipeline import ADAM_LR, ANCHOR_TOLERANCE, HANDLE_TOLERANCE, DragConfig, drag

REPEATS = 5
ADAM_REPEATS = 2
MESHES = ("vase1", "guitar", "chair1")
SHARED_MESHES = Path(__file__).resolve().parents[1] / "tests" / "data" / "meshes"
RESULTS_MD = Path(__file__).resolve().parent / "RESULTS.md"
SECTION = "## Drag"


def case(name: str):
    mesh = load_mesh(SHARED_MESHES / f"{name}.obj")
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    top = int(np.argmax(V[:, 1]))
    handles = np.unique(F[(F == top).any(1)])
    anchors = np.setdiff1d(np.argsort(V[:, 1])[: max(3, int(0.05 * len(V)))], handles)
    return mesh, handles, V[handles] + np.array([0.15, 0.10, 0.0]), anchors


def timed(fn, repeats: int):
    """(first-call seconds, best warm seconds, last result)."""
    t = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return first, best, out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help="replace the ## Drag section of benchmarks/RESULTS.md")
    args = p.parse_args()
    jax.config.update("jax_enable_x64", True)
    rows = []
    for name in MESHES:
        mesh, h, c, a = case(name)
        system = poisson_system(mesh.vertices, mesh.faces)
        for rep in ("laplacian", "jacobian"):
            run = lambda **kw: drag(mesh, h, c, a, system=system, config=DragConfig(representation=rep, **kw))
            gn_first, gn_best, gn = timed(run, REPEATS)
            assert gn.handle_error <= HANDLE_TOLERANCE and gn.anchor_error <= ANCHOR_TOLERANCE, (name, rep, gn.handle_error, gn.anchor_error)
            ad_first, ad_best, _ = timed(lambda: run(solver="adam"), ADAM_REPEATS)
            adam = [run(solver="adam", adam_lr=ADAM_LR[rep] * s) for s in (1 / 3, 1.0, 3.0)]
            best = min(adam, key=lambda r: max(r.handle_error / HANDLE_TOLERANCE, r.anchor_error / ANCHOR_TOLERANCE))
            rows.append(
                dict(
                    mesh=f"{name} (V={mesh.n_vertices}, k={len(h) + len(a)})", rep=rep,
                    gn_time=gn_best, gn_compile=gn_first - gn_best, gn_steps=gn.iterations, gn_h=gn.handle_error, gn_a=gn.anchor_error,
                    adam_time=ad_best, adam_compile=ad_first - ad_best, adam_h=best.handle_error, adam_a=best.anchor_error,
                    adam_ok=best.handle_error <= HANDLE_TOLERANCE and best.anchor_error <= ANCHOR_TOLERANCE,
                )
            )
            r = rows[-1]
            print(
                f"{r['mesh']:28s} {rep:9s}  GN {r['gn_time'] * 1e3:7.1f} ms ({r['gn_steps']} steps, h {r['gn_h']:.1e}, a {r['gn_a']:.1e})"
                f"  Adam {r['adam_time'] * 1e3:7.1f} ms (h {r['adam_h']:.1e}, a {r['adam_a']:.1e})  ratio {r['adam_time'] / r['gn_time']:6.1f}x"
            )
    lines = [
        SECTION,
        "",
        "`.venv/bin/python benchmarks/bench_drag.py --write` — Gauss–Newton (`solver=\"gauss_newton\"`) vs 300 Adam",
        "steps (`solver=\"adam\"`) on the same energy and constraints, same run, float64, "
        f"{platform.machine()} CPU ({jax.default_backend()}), shared by other jobs (timings noisy; best of {REPEATS} GN / {ADAM_REPEATS} Adam warm runs,",
        "compile time excluded and listed). Handles: top vertex + one-ring moved by (0.15, 0.10, 0); anchors: lowest 5% of vertices.",
        "Adam's accuracy: best of lr ∈ {⅓, 1, 3} × default. Ratio = Adam time / GN time (GN meets handles ≤ 1e-3 and anchors ≤ 1e-4).",
        "",
        "| mesh | repr. | GN time | GN compile | GN steps | GN handle / anchor err | Adam 300 time | Adam compile | Adam handle / anchor err | Adam meets targets | ratio |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['mesh']} | {r['rep']} | {r['gn_time'] * 1e3:.1f} ms | {r['gn_compile']:.1f} s | {r['gn_steps']} | {r['gn_h']:.1e} / {r['gn_a']:.1e} | "
            f"{r['adam_time'] * 1e3:.0f} ms | {r['adam_compile']:.1f} s | {r['adam_h']:.1e} / {r['adam_a']:.1e} | {'yes' if r['adam_ok'] else 'no'} | "
            f"**{r['adam_time'] / r['gn_time']:.0f}×** |"
        )
    section = "\n".join(lines) + "\n"
    print()
    print(section)
    if args.write:
        text = RESULTS_MD.read_text() if RESULTS_MD.exists() else "# Benchmarks\n\n"
        start = text.find(SECTION + "\n")
        if start < 0:
            text = text.rstrip("\n") + "\n\n" + section
        else:
            nxt = text.find("\n## ", start + len(SECTION))
            text = text[:start] + section + (text[nxt + 1 :] if nxt >= 0 else "")
        RESULTS_MD.write_text(text)
        print(f"wrote {RESULTS_MD} ({SECTION})")


if __name__ == "__main__":
    main()
