"""Priors: the embedded tiny priors, the procedural creature world they learn from, and their training.

Public names, grouped:

- The shipped bundle (``_bundle.py``): ``load`` (``"tiny"`` or a bundle folder → ``TinyPriors``: U-Net + schedule, T5
  + tokenizer, CLIP, evaluator, recommended run settings, MANIFEST), ``TinyPriors``, ``TrialPriorsWarning``,
  ``check_prompt`` (prompts outside the world's species are refused), ``CheckedTextEncoder``, ``bundle_root``,
  ``MANIFEST``, ``save_bundle``, ``write_manifest``.
- The evaluator (``_evaluator.py``; metrics only, never optimised against): ``Evaluator``, ``EvaluatorConfig``,
  ``EvaluatorNet``, ``init_evaluator``, ``load_evaluator``, ``save_evaluator``, ``classify``, ``vote``,
  ``evaluate_meshes``.
- The world (submodules): ``world`` — creatures (``make_creature``, ``SPECIES``, ``POSES``), the training-pose bias
  (``TRAINING_POSES``), captions (``captions_for``, ``parse_species``), dataset splits (``DatasetSplit``,
  ``split_items``); ``data`` — seeded, resumable rendered datasets (``DatasetConfig``, ``generate``, ``load_dataset``).
- Training and measuring (``experiments/train_*.py``, ``make_datasets.py``, ``eval_priors.py`` call these):
  ``DatasetsConfig``, ``make_datasets``; ``EvaluatorTrainConfig``, ``train_evaluator``; ``ClipTrainConfig``,
  ``train_clip``; ``DiffusionTrainConfig``, ``train_diffusion``, ``ddpm_step``, ``ddpm_sample``; ``EvalPriorsConfig``, ``eval_priors``,
  ``if_sample_metrics``, ``smoke_metrics`` (a bundle's figures on the smoke set that the suite reproduces),
  ``prompt_for``, ``ACCEPTANCE_THRESHOLDS`` (the held-out thresholds a "trained" bundle meets).
"""

from . import data, world
from ._bundle import (
    MANIFEST,
    CheckedTextEncoder,
    TinyPriors,
    TrialPriorsWarning,
    bundle_root,
    check_prompt,
    load,
    save_bundle,
    write_manifest,
)
from ._datasets import DatasetsConfig
from ._datasets import run as make_datasets
from ._eval_priors import THRESHOLDS as ACCEPTANCE_THRESHOLDS
from ._eval_priors import EvalPriorsConfig, if_sample_metrics, prompt_for, smoke_metrics
from ._eval_priors import run as eval_priors
from ._evaluator import (
    Evaluator,
    EvaluatorConfig,
    EvaluatorNet,
    classify,
    evaluate_meshes,
    init_evaluator,
    load_evaluator,
    save_evaluator,
    vote,
)
from ._train_clip import ClipTrainConfig
from ._train_clip import run as train_clip
from ._train_diffusion import DiffusionTrainConfig, ddpm_sample, ddpm_step
from ._train_diffusion import run as train_diffusion
from ._train_evaluator import EvaluatorTrainConfig
from ._train_evaluator import run as train_evaluator

__all__ = [
    # the shipped bundle
    "MANIFEST", "CheckedTextEncoder", "TinyPriors", "TrialPriorsWarning", "bundle_root", "check_prompt", "load",
    "save_bundle", "write_manifest",
    # the evaluator
    "Evaluator", "EvaluatorConfig", "EvaluatorNet", "classify", "evaluate_meshes", "init_evaluator", "load_evaluator",
    "save_evaluator", "vote",
    # the world
    "data", "world",
    # training and measuring
    "ACCEPTANCE_THRESHOLDS", "ClipTrainConfig", "DatasetsConfig", "DiffusionTrainConfig", "EvalPriorsConfig", "EvaluatorTrainConfig",
    "ddpm_sample", "ddpm_step", "eval_priors", "if_sample_metrics", "make_datasets", "prompt_for", "smoke_metrics",
    "train_clip", "train_diffusion", "train_evaluator",
]
