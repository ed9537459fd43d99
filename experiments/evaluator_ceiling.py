"""What the evaluator says of the tiny world's own creatures, judged the way ``run`` judges a deformed mesh.

For each (species, pose) named, held-out individuals ``world.HELD_OUT.seed_start + k`` (k = 1..--individuals, the
ones ``metrics.world_volume_ratio`` also uses) are built at ``--faces`` faces (the default source's 2,500) and
rendered with the cameras of ``run``'s metrics (``metrics.evaluator_cameras(16, seed=s)`` for each --camera-seeds s,
at the evaluator's resolution on white). Per set of 16 views: the share the evaluator calls the creature's species
and its pose. A deformation that reached the world's creature exactly would score these: they are the ceiling of the
species-accuracy and pose-kept lines, and show whether the lines' 0.75 sits inside the evaluator's own noise.

    .venv/bin/python experiments/evaluator_ceiling.py --pairs dachshund:sitting giraffe:lying --out ceiling.json

Prints a markdown table (species, pose, the pose's minimum over the sets, the other poses' shares, the sets with
both shares >= 0.75) and writes the same figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _pair(text: str) -> tuple[str, str]:
    from posealign_jax.priors import world

    species, _, pose = text.partition(":")
    if species not in world.SPECIES or pose not in world.POSES:
        raise argparse.ArgumentTypeError(f"{text!r}: expected SPECIES:POSE with SPECIES in {', '.join(world.SPECIES)} "
                                         f"and POSE in {', '.join(world.POSES)}")
    return species, pose


def judge(evaluator, species: str, pose: str, *, individuals: int, camera_seeds: list[int], faces: int) -> dict:
    """The shares of one (species, pose) row: one entry per (individual, camera seed) set of 16 views."""
    import jax.numpy as jnp

    from posealign_jax import metrics
    from posealign_jax.priors import classify, world
    from posealign_jax.render import plan_capacity

    c = evaluator.config
    size = int(c.resolution)
    sets = []
    for k in range(1, individuals + 1):
        m = world.make_creature(species, pose, seed=world.HELD_OUT.seed_start + k, target_faces=faces)
        V, F = np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)
        for s in camera_seeds:
            cams, lights = metrics.evaluator_cameras(metrics.EVALUATOR_VIEWS, seed=s)
            plan = plan_capacity(jnp.asarray(V), jnp.asarray(F), cams, resolution=size)
            ls, lp = classify(evaluator, metrics.render_views(V, F, cams, lights, size=size, settings=plan))
            sets.append({"individual": world.HELD_OUT.seed_start + k, "camera_seed": s,
                         "species": float(np.mean(ls.argmax(-1) == c.species.index(species))),
                         "poses": {q: float(np.mean(lp.argmax(-1) == i)) for i, q in enumerate(c.poses)}})
    sp = np.array([x["species"] for x in sets])
    po = np.array([x["poses"][pose] for x in sets])
    return {"species_mean": float(sp.mean()), "pose_mean": float(po.mean()), "pose_min": float(po.min()),
            "other_poses": {q: float(np.mean([x["poses"][q] for x in sets])) for q in c.poses if q != pose},
            "sets_both_ge_075": int(np.sum((sp >= 0.75) & (po >= 0.75))), "sets": sets}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", nargs="+", type=_pair, required=True, metavar="SPECIES:POSE")
    p.add_argument("--individuals", type=int, default=4)
    p.add_argument("--camera-seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--faces", type=int, default=2500)
    p.add_argument("--out", type=Path, default=None, help="JSON file to write (new)")
    a = p.parse_args(argv)
    if a.individuals < 1:
        p.error("--individuals must be >= 1")
    if a.out is not None and a.out.exists():
        p.error(f"{a.out} exists")
    from posealign_jax import priors

    evaluator = priors.load("tiny").evaluator
    rows = {}
    print("| creature | species | pose | pose, min over sets | other poses | sets with both >= 0.75 |")
    print("|---|---:|---:|---:|---|---:|")
    for species, pose in a.pairs:
        r = judge(evaluator, species, pose, individuals=a.individuals, camera_seeds=a.camera_seeds, faces=a.faces)
        rows[f"{species}:{pose}"] = r
        others = ", ".join(f"{q} {x:.2f}" for q, x in r["other_poses"].items())
        print(f"| {species.replace('_', ' ')}, {pose} | {r['species_mean']:.2f} | {r['pose_mean']:.2f} | "
              f"{r['pose_min']:.2f} | {others} | {r['sets_both_ge_075']}/{len(r['sets'])} |", flush=True)
    if a.out is not None:
        a.out.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
