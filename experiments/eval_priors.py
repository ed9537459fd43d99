"""Held-out metrics of the tiny priors (CLIP zero-shot top-1, evaluator species/pose accuracy, tiny IF samples'
species accuracy and the biased species' standing rate); writes experiments/RESULTS.md "## Tiny priors" and,
with ``--ship true``, the bundle src/posealign_jax/priors/weights/tiny/ with its MANIFEST (status "trained" only if
every acceptance threshold is met, else "trial").

    .venv/bin/python experiments/eval_priors.py --out experiments/_work/runs/eval_priors [--ship true]
"""

from __future__ import annotations

import sys

from posealign_jax.cli import parse_config
from posealign_jax.priors import EvalPriorsConfig
from posealign_jax.priors import eval_priors as run


def main(argv=None) -> None:
    config, ns = parse_config(EvalPriorsConfig, argv, description=__doc__,
                              extra=[("--out", {"default": "experiments/_work/runs/eval_priors"})])
    m = run(config, ns.out, command=" ".join(["python", *sys.argv]))
    print({k: v["value"] for k, v in m["acceptance"].items()})


if __name__ == "__main__":
    main()
