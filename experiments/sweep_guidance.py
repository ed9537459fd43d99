"""Tiny IF samples judged by the evaluator at several classifier-free guidance scales (eval only, no training).

    .venv/bin/python experiments/sweep_guidance.py --if-run experiments/_work/runs/tiny_if3 \
        --evaluator-run experiments/_work/runs/evaluator --scales 1,2,4,7.5,12,20 --n 16 --out OUT.json

Prints one row per scale: the fraction of samples judged the prompted species (per species, mean, min) and the
biased species' standing rate; writes every row to ``--out`` (JSON). The same sampler and seeds as
``eval_priors.py`` (``priors._eval_priors.if_sample_metrics``), so a scale chosen here is measured there again.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--if-run", required=True, help="a train_tiny_if.py run folder (with snapshot/)")
    p.add_argument("--evaluator-run", default="experiments/_work/runs/evaluator")
    p.add_argument("--scales", default="1,2,4,7.5,12,20", help="comma-separated guidance scales")
    p.add_argument("--n", type=int, default=16, help="samples per species and scale")
    p.add_argument("--steps", type=int, default=50, help="sampler steps")
    p.add_argument("--sampler", choices=("ddim", "ddpm"), default="ddim", help="DDIM (eta = 0) or ancestral DDPM")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="JSON file to write (must not exist)")
    a = p.parse_args(argv)
    out = Path(a.out)
    if out.exists():
        raise SystemExit(f"error: {out} exists; choose another --out")

    from posealign_jax.guidance import load_schedule
    from posealign_jax.models import load_t5, load_unet
    from posealign_jax.priors import world
    from posealign_jax.priors import if_sample_metrics, load_evaluator

    snap = Path(a.if_run) / "snapshot"
    unet, schedule, t5 = load_unet(snap / "unet"), load_schedule(snap), load_t5(snap)
    evaluator = load_evaluator(Path(a.evaluator_run) / "evaluator")
    rows = []
    for s in [float(x) for x in a.scales.split(",")]:
        t0 = time.perf_counter()
        m = if_sample_metrics(unet, schedule, t5, evaluator, n=a.n, steps=a.steps, guidance_scale=s,
                              key=jax.random.PRNGKey(a.seed), sampler=a.sampler)
        per = {k: round(v["species_accuracy"], 3) for k, v in m["per_species"].items()}
        row = {"guidance_scale": s, "species_accuracy": per, "mean": round(m["species_accuracy_mean"], 3),
               "min": round(m["species_accuracy_min"], 3), "biased_standing": m["biased_standing_rate"],
               "seconds": round(time.perf_counter() - t0, 1), "full": m}
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "full"}), flush=True)
        out.write_text(json.dumps({"if_run": a.if_run, "n": a.n, "steps": a.steps, "sampler": a.sampler, "seed": a.seed,
                                   "species": list(world.SPECIES), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
