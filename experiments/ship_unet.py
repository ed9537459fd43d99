"""Ship a fine-tuned tiny-IF U-Net: replace the shipped bundle's ``unet/`` by a ``train_sharing.py --snapshot``'s.

The evaluator, the CLIP, the T5 encoder and the scheduler stay byte for byte. What the new U-Net changes in the
MANIFEST is re-measured here, never copied: the file hashes, ``held_out_metrics.tiny_if`` (the IF's samples judged by
the unchanged evaluator, the protocol of ``eval_priors.py``: DDPM 100 steps, CFG 7.5, 32 per species, key
``PRNGKey(0)``) and its two acceptance rows, the smoke set's ``if_eps_mse`` (which the fast suite reproduces), and
``training.tiny_if`` (the fine-tune's command on top of the previous record). ``--recommended KEY=VALUE`` (a JSON
value) sets the bundle's recommended run settings; ``--note`` is put first in the MANIFEST's notes. The status stays
what the thresholds say ("trained" only if all are met).

    .venv/bin/python experiments/ship_unet.py --snapshot experiments/_work/snap/fa3_c \\
        --command "python experiments/train_sharing.py --full-attention ... --out experiments/_work/fa3 --resume" \\
        --note "..." --recommended stage2_steps=300 --recommended reference_scale=7.5
"""

from __future__ import annotations

import argparse
import json
import shutil
import warnings
from pathlib import Path

import jax
import numpy as np

from posealign_jax import priors as ppriors

REPO = Path(__file__).resolve().parents[1]
TRIAL = "TRIAL CHECKPOINT"


def _write(root: Path, manifest: dict) -> None:
    """The MANIFEST through ``priors.write_manifest`` (which hashes every file), then the keys it does not write."""
    ppriors.write_manifest(root, status=manifest["status"], metrics=manifest["held_out_metrics"],
                           training=manifest["training"], data=manifest["data"], recommended=manifest["recommended"],
                           notes=manifest["notes"])
    path = root / ppriors.MANIFEST
    written = json.loads(path.read_text())
    written["smoke_metrics"] = manifest["smoke_metrics"]
    path.write_text(json.dumps(written, indent=2) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--snapshot", type=Path, required=True, help="a bundle folder written by train_sharing.py --snapshot")
    p.add_argument("--command", required=True, help="the fine-tune's command, recorded in training.tiny_if")
    p.add_argument("--note", required=True, help="a note put first in the MANIFEST's notes")
    p.add_argument("--recommended", action="append", default=[], metavar="KEY=VALUE", help="a recommended setting (JSON value)")
    p.add_argument("--bundle", type=Path, default=ppriors.bundle_root("tiny"), help="the bundle to change (default: the shipped one)")
    p.add_argument("--samples", type=int, default=32, help="IF samples per species")
    a = p.parse_args(argv)
    if not (a.snapshot / "unet").is_dir() or not (a.snapshot / ppriors.MANIFEST).is_file():
        p.error(f"{a.snapshot} is not a bundle folder with a unet/")
    recommended = {}
    for item in a.recommended:
        key, sep, value = item.partition("=")
        if not sep:
            p.error(f"--recommended {item!r}: use KEY=VALUE")
        recommended[key] = json.loads(value)

    manifest = json.loads((a.bundle / ppriors.MANIFEST).read_text())
    old_training = manifest["training"]["tiny_if"]
    shutil.rmtree(a.bundle / "unet")
    shutil.copytree(a.snapshot / "unet", a.bundle / "unet")
    manifest["recommended"].update(recommended)
    _write(a.bundle, manifest)  # the hashes (load() checks them) and the settings first, then the measurements

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tiny = ppriors.load(a.bundle)
    m = manifest["held_out_metrics"]
    old = m.get("tiny_if", {})
    m["tiny_if"] = ppriors.if_sample_metrics(tiny.unet, tiny.schedule, tiny.text_encoder, tiny.evaluator, n=a.samples,
                                             steps=old.get("sample_steps", 100), guidance_scale=old.get("guidance_scale", 7.5),
                                             key=jax.random.PRNGKey(0), sampler=old.get("sampler", "ddpm"))
    values = {"if_species_accuracy_min_over_species": m["tiny_if"]["species_accuracy_min"],
              "if_biased_standing_rate_min": min(m["tiny_if"]["biased_standing_rate"].values())}
    for k, v in values.items():
        threshold = ppriors.ACCEPTANCE_THRESHOLDS[k]
        m["acceptance"][k] = {"value": v, "threshold": threshold, "met": bool(v >= threshold)}
    m["all_met"] = all(x["met"] for x in m["acceptance"].values())
    manifest["status"] = "trained" if m["all_met"] else "trial"

    rec = manifest["smoke_metrics"]
    with np.load(REPO / rec["file"]) as z:
        smoke = {k: z[k] for k in z.files}
    rec["if_eps_mse"] = ppriors.smoke_metrics(tiny, smoke)["if_eps_mse"]

    manifest["training"]["tiny_if"] = {"command": a.command, "snapshot": str(a.snapshot),
                                       "snapshot_note": json.loads((a.snapshot / ppriors.MANIFEST).read_text())["notes"][0],
                                       "fine_tuned_from": old_training}
    rest = [n for n in manifest["notes"] if not n.startswith(TRIAL) and n != a.note]
    manifest["notes"] = [a.note] + ([] if manifest["status"] == "trained" else
                                    [n for n in manifest["notes"] if n.startswith(TRIAL)][:1]) + rest
    _write(a.bundle, manifest)
    print(json.dumps({"status": manifest["status"], "acceptance": {k: v["value"] for k, v in m["acceptance"].items()},
                      "if_eps_mse": rec["if_eps_mse"],
                      "species": {s: r["species_accuracy"] for s, r in m["tiny_if"]["per_species"].items()}}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
