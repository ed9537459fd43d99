"""Train the evaluator (species + pose CNN) on EVALUATOR_TRAIN renders.

Resumable: an interrupted run continues with the same command plus ``--resume`` and ends where an uninterrupted
run would. Uses a GPU when JAX sees one, else the CPU. Long runs belong in the background, e.g.

    nice -n 10 .venv/bin/python experiments/train_evaluator.py --out experiments/_work/runs/evaluator > evaluator.log 2>&1 &
"""

from __future__ import annotations

import sys

from posealign_jax.cli import parse_config, write_json
from posealign_jax.priors import EvaluatorTrainConfig
from posealign_jax.priors import train_evaluator as run


def main(argv=None) -> None:
    config, ns = parse_config(EvaluatorTrainConfig, argv, description=__doc__, extra=[
        ("--out", {"default": "experiments/_work/runs/evaluator"}),
        ("--resume", {"action": "store_true", "help": "continue from OUT/checkpoint"}),
    ])
    write_json(f"{ns.out}/command.json", {"command": " ".join(["python", *sys.argv])})
    metrics = run(config, ns.out, resume=ns.resume)
    print(metrics)


if __name__ == "__main__":
    main()
