"""Write a trial bundle folder: the shipped tiny bundle with its U-Net's weights replaced by a probe's fine-tuned ones.

``experiments/train_sharing.py`` saves ``ema_params.msgpack``; this copies the shipped bundle (or
``--base``) to ``--out``, writes the fine-tuned U-Net in the diffusers layout and re-hashes the MANIFEST's files, so
that ``python -m posealign_jax.run --model OUT`` runs the pipeline with it (every other model unchanged). Optional
``--recommended KEY=VALUE`` entries override the MANIFEST's recommended settings (JSON values).

    .venv/bin/python experiments/probe_bundle.py --params experiments/_work/share1/ema_params.msgpack \\
        --out experiments/_work/share1/bundle2 --recommended stage2_steps=300
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

from flax import serialization

from posealign_jax import priors as ppriors
import jax

from posealign_jax.models import save_unet, unet_from_config, with_attention_positions

SHIPPED_TINY = Path(ppriors.__file__).parent / "weights" / "tiny"


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--params", type=Path, required=True, help="U-Net parameters (flax msgpack) of a train_sharing.py run")
    p.add_argument("--out", type=Path, required=True, help="new bundle folder (must not exist)")
    p.add_argument("--base", default=str(SHIPPED_TINY), help="bundle to copy (default: the shipped tiny bundle)")
    p.add_argument("--note", default="", help="a note added to the MANIFEST")
    p.add_argument("--recommended", action="append", default=[], metavar="KEY=JSON")
    a = p.parse_args(argv)
    if a.out.exists():
        p.error(f"{a.out} exists")
    base = ppriors.load(a.base)
    raw = a.params.read_bytes()
    template = base.unet
    scratch = a.params.parent / "unet_config.json"
    if scratch.exists():  # a train_sharing.py --scratch run: its own architecture
        template = unet_from_config(json.loads(scratch.read_text()), key=jax.random.PRNGKey(0))
    elif b"to_q_pos" in raw:  # a run with --positions: the U-Net has the attention position terms
        template = with_attention_positions(template)
    params = serialization.from_bytes(template.params, raw)
    shutil.copytree(Path(a.base), a.out)
    save_unet(a.out / "unet", dataclasses.replace(template, params=params))
    manifest = json.loads((a.out / "MANIFEST.json").read_text())
    manifest["files"] = {f: sha256(a.out / f) for f in manifest["files"]}
    manifest["status"] = "trial"
    manifest["notes"] = [f"probe bundle: U-Net from {a.params}. {a.note}".strip()] + manifest.get("notes", [])
    for kv in a.recommended:
        k, v = kv.split("=", 1)
        manifest["recommended"][k] = json.loads(v)
    (a.out / "MANIFEST.json").write_text(json.dumps(manifest, indent=2))
    ppriors.load(a.out)  # verifies the hashes
    print(a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
