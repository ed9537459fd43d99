"""One table of many run folders: the settings that differ, and per prompt species / pose kept / clean-mesh gates.

For choosing Stage II's SDS settings for the tiny priors on validation seeds (never the acceptance seeds 0-2).
Each folder is evaluated afresh with ``python -m posealign_jax.evaluate --run`` (16 evaluator views, no CLIP
score; cached as ``<folder>/sweep_eval.json``), so runs made before the clean-mesh gates existed are judged the
same way. A prompt-run is a hit when species accuracy >= 0.75, pose kept >= 0.75 and every gate passes.

    .venv/bin/python experiments/sds_sweep_table.py experiments/_work/sweep/*/

The runs themselves are ordinary ``python -m posealign_jax.run`` folders, e.g. (one core each)::

    taskset -c 0 .venv/bin/python -m posealign_jax.run --mesh experiments/_work/dach/dachshund_sitting.obj \\
        --prompt "a giraffe" --prompt "a horse" --prompt "a pig" --seed 3 --stage2-steps 300 --t-range 0.02,0.5 \\
        --score-views 0 --turntable-frames 1 --picture-size 96 --quiet --out experiments/_work/sweep/t05_s3
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from posealign_jax import evaluate

KEYS = ("mesh", "stage2.steps", "stage2.guidance_scale", "stage2.t_range", "stage2.reference_ratio", "stage2.sharing.log_bias",
        "stage2.learning_rate", "stage2.regularizer_weight", "stage2.rotation_weight", "stage2.views", "preset")


def settings(folder: Path) -> dict:
    doc = json.loads((folder / "config.json").read_text())
    rc = doc["settings"]["run_config"]
    s2 = rc["stage2"]
    mesh = doc.get("mesh") or {}
    return {"mesh": Path(str(mesh.get("path") or mesh.get("source") or "default")).name, "stage2.steps": s2["steps"], "stage2.guidance_scale": s2["guidance_scale"], "stage2.t_range": tuple(s2["t_range"]),
            "stage2.reference_ratio": s2["reference_ratio"], "stage2.sharing.log_bias": s2["sharing"]["log_bias"],
            "stage2.learning_rate": s2["learning_rate"], "stage2.regularizer_weight": s2["regularizer_weight"],
            "stage2.rotation_weight": s2.get("rotation_weight", 0.0),
            "stage2.views": s2["views"], "preset": doc["settings"].get("preset"), "seed": rc["seed"]}


def evaluated(folder: Path) -> list[dict]:
    cache = folder / "sweep_eval.json"
    if not cache.is_file():
        code = evaluate.main(["--run", str(folder), "--views", "0", "--evaluator-views", "16", "--json", str(cache)])
        if code != 0:
            raise SystemExit(f"{folder}: evaluate exited with {code}")
    return json.loads(cache.read_text())["results"]


def cell(r: dict) -> str:
    g = r.get("gates") or {}
    failed = [k for k in ("aspect", "self_intersection", "volume") if not g.get(k)]
    hit = r.get("species_accuracy", 0) >= 0.75 and r.get("pose_kept", 0) >= 0.75 and not failed
    gate = "clean" if not failed else "✗" + "+".join(f.replace("self_intersection", "self-int") for f in failed)
    return (f"{r['species_accuracy']:.2f} / {r['pose_kept']:.2f} / {gate} (a {r['mean_aspect_ratio']:.2f}, "
            f"si {r['self_intersection_ratio']:.3f}, v {g.get('volume_vs_reference', float('nan')):.2f})" + (" **hit**" if hit else ""))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="+", type=Path)
    a = p.parse_args(argv)
    done = [f for f in a.folders if all((f / q / "metrics.json").is_file() for q in _slugs(f))]
    if not done:
        print("no finished run folder", file=sys.stderr)
        return 2
    rows = [(f, settings(f), evaluated(f)) for f in done]
    varying = [k for k in KEYS if len({str(s[k]) for _, s, _ in rows}) > 1]
    prompts = [r["prompt"] for r in rows[0][2]]
    print("| run | seed | " + " | ".join(varying) + " | " + " | ".join(prompts) + " | hits |")
    print("|---|---|" + "---|" * (len(varying) + len(prompts) + 1))
    for f, s, res in rows:
        hits = sum(r.get("species_accuracy", 0) >= 0.75 and r.get("pose_kept", 0) >= 0.75 and (r.get("gates") or {}).get("clean", False)
                   for r in res)
        print(f"| {f.name} | {s['seed']} | " + " | ".join(str(s[k]) for k in varying) + " | " + " | ".join(cell(r) for r in res)
              + f" | {hits}/{len(res)} |")
    return 0


def _slugs(folder: Path) -> list[str]:
    cfg = folder / "config.json"
    if not cfg.is_file():
        return ["-missing-"]
    return [q["slug"] for q in json.loads(cfg.read_text())["prompts"]]


if __name__ == "__main__":
    sys.exit(main())
