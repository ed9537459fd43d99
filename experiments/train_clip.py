"""Train the tiny CLIP contrastively on PRIOR_TRAIN renders with random backgrounds.

Resumable: an interrupted run continues with the same command plus ``--resume`` and ends where an uninterrupted
run would. Uses a GPU when JAX sees one, else the CPU. Long runs belong in the background, e.g.

    nice -n 10 .venv/bin/python experiments/train_clip.py --out experiments/_work/runs/clip > clip.log 2>&1 &
"""

from __future__ import annotations

import sys

from posealign_jax.cli import parse_config, write_json
from posealign_jax.priors import ClipTrainConfig
from posealign_jax.priors import train_clip as run


def main(argv=None) -> None:
    config, ns = parse_config(ClipTrainConfig, argv, description=__doc__, extra=[
        ("--out", {"default": "experiments/_work/runs/clip"}),
        ("--resume", {"action": "store_true", "help": "continue from OUT/checkpoint"}),
        ("--stop-after", {"type": int, "default": None,
                          "help": "stop at this step (checkpointed) and export the snapshot there; with --resume and "
                                  "the checkpoint's own step it only exports (a run cut short on purpose)"}),
    ])
    if not ns.resume:  # a resumed run keeps the command that started it
        write_json(f"{ns.out}/command.json", {"command": " ".join(["python", *sys.argv])})
    metrics = run(config, ns.out, resume=ns.resume, stop_after=ns.stop_after)
    print(metrics)


if __name__ == "__main__":
    main()
