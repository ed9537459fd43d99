"""The tiny priors as shipped: a folder in diffusers/transformers layouts, a MANIFEST, and ``load``.

Layout of a bundle (``src/posealign_jax/priors/weights/tiny/`` when shipped)::

    unet/config.json, unet/diffusion_pytorch_model.safetensors        the tiny IF U-Net (diffusers)
    scheduler/scheduler_config.json                                    its DDPM schedule (diffusers)
    text_encoder/config.json, text_encoder/model.safetensors          the tiny T5 encoder (transformers)
    tokenizer/spiece.model, tokenizer/tokenizer_config.json           its SentencePiece vocabulary
    clip/config.json, clip/model.safetensors, clip/vocab.json, ...    the tiny CLIP (transformers)
    evaluator/config.json, evaluator/model.safetensors                the evaluator CNN
    MANIFEST.json                                                      sha256 of every file, training commands,
                                                                       data seeds, held-out metrics, status

The root is a DeepFloyd-IF pipeline root, so ``pipeline.load_priors(diffusion=root, clip=root / "clip")`` reads
it too; :func:`load` uses the same loaders (``load_unet``, ``load_schedule``, ``load_t5``, ``load_clip``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._io import sha256
from . import world
from ._vocab import PROMPT_SUFFIX

MANIFEST = "MANIFEST.json"
SHIPPED = Path(__file__).parent / "weights"
TRAIN_COMMANDS = (
    "python experiments/make_datasets.py",
    "python experiments/train_evaluator.py",
    "python experiments/train_clip.py",
    "python experiments/train_tiny_if.py",
    "python experiments/eval_priors.py --ship true",
)


class TrialPriorsWarning(UserWarning):
    """The loaded bundle is a trial checkpoint that does not meet the acceptance thresholds."""


def check_prompt(prompt: str) -> str:
    """The species a prompt for the tiny priors names; ValueError listing the known species otherwise.

    The empty prompt and the bare prompt suffix (the pipeline's negative and base prompts) are accepted and
    return "".
    """
    text = str(prompt).strip()
    if text in ("", PROMPT_SUFFIX.strip(), PROMPT_SUFFIX.strip(", ").strip()):
        return ""
    try:
        return world.parse_species(text)
    except ValueError as err:
        raise ValueError(f"the tiny priors only know their world's species: {err}") from None


@dataclasses.dataclass(frozen=True)
class CheckedTextEncoder:
    """The tiny T5 as the pipeline's host-side ``text_encoder`` callable: checks each prompt, returns (n, L, D) states."""

    t5: Any

    def __call__(self, texts: Sequence[str]) -> np.ndarray:
        for t in texts:
            check_prompt(t)
        ids, mask = self.t5.tokenize(list(texts))
        return np.asarray(self.t5.encode(ids, mask), np.float32)


@dataclasses.dataclass(frozen=True)
class TinyPriors:
    """The tiny priors (frozen): U-Net + schedule, T5 text encoder + tokenizer, CLIP, evaluator, and how to use them.

    Attributes:
      unet, schedule: the tiny IF (ε-prediction; ``unet.config.out_channels`` is 3: no learned variance).
      text_encoder: the tiny T5 (``text_encoder.tokenizer`` its SentencePiece tokeniser).
      clip: the tiny CLIP (with its BPE tokeniser). evaluator: the species/pose classifier (metrics only).
      resolution: the image side all of them take. recommended: steps, views and guidance scale for runs.
      manifest: the MANIFEST (status, sha256, commands, data seeds, metrics). path: the bundle folder.
    """

    unet: Any
    schedule: Any
    text_encoder: Any
    clip: Any
    evaluator: Any
    resolution: int
    recommended: Mapping[str, Any]
    manifest: Mapping[str, Any]
    path: Path

    @property
    def tokenizer(self):
        """The U-Net's text tokeniser (the T5's)."""
        return self.text_encoder.tokenizer

    @property
    def is_trial(self) -> bool:
        """True when the MANIFEST marks the weights as a trial checkpoint (acceptance thresholds not met)."""
        return self.manifest.get("status") != "trained"

    def check_prompts(self, prompts: Sequence[str]) -> tuple[str, ...]:
        """The species of each prompt; ValueError listing the known species for a prompt outside the vocabulary."""
        return tuple(check_prompt(p) for p in prompts)


def bundle_files(root: Path) -> list[str]:
    """Every file of a bundle except the MANIFEST, relative and sorted."""
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and p.name != MANIFEST)


def write_manifest(root: str | os.PathLike, *, status: str, metrics: Mapping[str, Any], training: Mapping[str, Any],
                   data: Mapping[str, Any], recommended: Mapping[str, Any], notes: Sequence[str] = ()) -> Path:
    """Write ``MANIFEST.json`` (sha256 of every file, commands, seeds, metrics, status "trained" or "trial")."""
    from .._io import jsonable as to_jsonable, write_json

    if status not in ("trained", "trial", "random"):
        raise ValueError(f"write_manifest: status must be 'trained', 'trial' or 'random', got {status!r}")
    root = Path(root)
    manifest = {
        "name": "tiny",
        "status": status,
        "notes": list(notes),
        "resolution": to_jsonable(recommended.get("resolution")),
        "recommended": dict(recommended),
        "files": {f: sha256(root / f) for f in bundle_files(root)},
        "training": dict(training),
        "data": dict(data),
        "held_out_metrics": dict(metrics),
        "species": list(world.SPECIES),
        "poses": list(world.POSES),
        "training_poses": {k: list(v) for k, v in world.TRAINING_POSES.items()},
    }
    return write_json(root / MANIFEST, manifest)


def bundle_root(spec: str | os.PathLike) -> Path | None:
    """The tiny bundle folder a spec names: ``"tiny"`` (the shipped bundle's folder, whether or not it is there) or
    a folder holding a MANIFEST.json; None for any other spec (e.g. a diffusers or transformers snapshot)."""
    if spec == "tiny":
        return SHIPPED / "tiny"
    return Path(spec) if (Path(spec) / MANIFEST).is_file() else None


def _resolve(name_or_path: str | os.PathLike) -> Path:
    if isinstance(name_or_path, str) and "/" not in name_or_path and os.sep not in name_or_path and not Path(name_or_path).exists():
        return SHIPPED / name_or_path
    return Path(name_or_path)


def load(name_or_path: str | os.PathLike = "tiny", *, verify: bool = True) -> TinyPriors:
    """Load the tiny priors: ``"tiny"`` (shipped inside the package) or a bundle folder.

    Every model goes through the loader of real snapshots (``load_unet``, ``load_schedule``, ``load_t5``,
    ``load_clip``). With ``verify`` the files' sha256 are checked against the MANIFEST. A bundle whose MANIFEST
    says it is a trial checkpoint loads with a :class:`TrialPriorsWarning`.

    Raises:
      FileNotFoundError: the bundle is absent (the tiny priors have not been trained and shipped yet).
      ValueError: a file differs from its MANIFEST entry.
    """
    from ..guidance import load_schedule
    from ..models import load_clip, load_t5, load_unet
    from ._evaluator import load_evaluator

    root = _resolve(name_or_path)
    if not (root / MANIFEST).is_file():
        raise FileNotFoundError(
            f"the tiny priors have not been trained/shipped yet ({root / MANIFEST} not found): run "
            + ", then ".join(TRAIN_COMMANDS)
            + " (see README, 'Tiny priors: training')"
        )
    manifest = json.loads((root / MANIFEST).read_text(encoding="utf-8"))
    if verify:
        bad = [f for f, h in manifest.get("files", {}).items() if not (root / f).is_file() or sha256(root / f) != h]
        if bad:
            raise ValueError(f"{root}: files missing or differing from {MANIFEST}: {', '.join(bad)}")
    unet = load_unet(root / "unet")
    schedule = load_schedule(root)
    t5 = load_t5(root)
    if t5.tokenizer is None:
        raise ValueError(f"{root}: tokenizer/spiece.model is missing")
    clip = load_clip(root / "clip")
    evaluator = load_evaluator(root / "evaluator")
    recommended = dict(manifest.get("recommended", {}))
    resolution = int(unet.config.sample_size if not isinstance(unet.config.sample_size, tuple) else unet.config.sample_size[0])
    priors = TinyPriors(unet=unet, schedule=schedule, text_encoder=t5, clip=clip, evaluator=evaluator,
                        resolution=resolution, recommended=recommended, manifest=manifest, path=root)
    if priors.is_trial:
        warnings.warn(
            f"{root}: these tiny priors are a {manifest.get('status')} checkpoint, not the trained priors; the "
            f"acceptance thresholds are not met (held-out metrics in {MANIFEST})", TrialPriorsWarning, stacklevel=2,
        )
    return priors


def save_bundle(root: str | os.PathLike, *, unet, text_encoder, clip, evaluator, scheduler_config: Mapping[str, Any],
                status: str, metrics: Mapping[str, Any], training: Mapping[str, Any], data: Mapping[str, Any],
                recommended: Mapping[str, Any], notes: Sequence[str] = ()) -> Path:
    """Write a bundle folder (the layout above) and its MANIFEST; returns the folder."""
    from ..models import save_clip
    from ._evaluator import save_evaluator
    from ._train_diffusion import save_snapshot

    root = Path(root)
    save_snapshot(root, unet, text_encoder, scheduler_config)
    save_clip(root / "clip", clip)
    save_evaluator(root / "evaluator", evaluator)
    write_manifest(root, status=status, metrics=metrics, training=training, data=data, recommended=recommended, notes=notes)
    return root
