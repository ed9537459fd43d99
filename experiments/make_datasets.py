"""Render the tiny priors' datasets (seeded, resumable: rerun the same command after an interruption).

    .venv/bin/python experiments/make_datasets.py --out experiments/_work/data                 # full (hours)
    .venv/bin/python experiments/make_datasets.py --out experiments/_work/data_small \\
        --prior-seeds 4 --evaluator-seeds 4 --held-out-seeds 2                                   # a trial
"""

from __future__ import annotations

import sys

from posealign_jax.cli import parse_config, write_json
from posealign_jax.priors import DatasetsConfig
from posealign_jax.priors import make_datasets as run


def main(argv=None) -> None:
    config, ns = parse_config(DatasetsConfig, argv, description=__doc__,
                              extra=[("--out", {"default": "experiments/_work/data"})])
    folders = run(config, ns.out)
    write_json(f"{ns.out}/datasets_config.json", {"config": config, "folders": {k: str(v) for k, v in folders.items()},
                                                   "command": " ".join(sys.argv)})


if __name__ == "__main__":
    main()
