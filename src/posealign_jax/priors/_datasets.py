"""The rendered datasets the tiny priors and the evaluator are trained and measured on (seeded, resumable)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from . import world
from .data import DatasetConfig, RenderConfig, generate

#: name → (split, background, data seed). Each dataset has its own data seed (views, lights, backgrounds,
#: captions); the evaluator's renders share neither individuals nor cameras with the priors'.
DATASETS: dict[str, tuple[world.DatasetSplit, str, int]] = {
    "prior_white": (world.PRIOR_TRAIN, "white", 0),  # tiny IF
    "prior_random": (world.PRIOR_TRAIN, "random", 10),  # tiny CLIP on the biased world (the bundle's before 2026-12-17)
    "clip_random": (world.CLIP_TRAIN, "random", 50),  # tiny CLIP, every pose of every species
    "evaluator": (world.EVALUATOR_TRAIN, "white", 20),  # evaluator
    "held_out_white": (world.HELD_OUT, "white", 30),  # evaluator metrics, IF reference
    "held_out_random": (world.HELD_OUT, "random", 40),  # CLIP zero-shot metric
}


@dataclasses.dataclass(frozen=True)
class DatasetsConfig:
    """Which datasets to render and how many individuals (seeds) of each split.

    Attributes:
      which: names from :data:`DATASETS`.
      prior_seeds, evaluator_seeds, clip_seeds, held_out_seeds: first seeds of each split used (None: all of them).
      resolution, views: image side and views per creature.
      items_per_shard: creatures per shard (a shard is the unit an interrupted run resumes from).
      prior_standing_only: the species the prior split shows only standing (the others in every pose); None: the
        world's bias (:data:`world.TRAINING_POSES`). Recorded in the dataset's manifest with the split.
    """

    which: tuple[str, ...] = tuple(DATASETS)
    prior_seeds: int | None = None
    evaluator_seeds: int | None = None
    clip_seeds: int | None = None
    held_out_seeds: int | None = None
    resolution: int = 32
    views: int = 8
    items_per_shard: int = 16
    prior_standing_only: tuple[str, ...] | None = None

    def __post_init__(self):
        bad = [w for w in self.which if w not in DATASETS]
        if bad:
            raise ValueError(f"DatasetsConfig.which: unknown dataset(s) {bad}; known: {', '.join(DATASETS)}")
        if self.prior_standing_only is not None:
            for sp in self.prior_standing_only:
                world.species_name(sp)  # raises for an unknown species


def dataset_config(name: str, config: DatasetsConfig) -> DatasetConfig:
    """The :class:`~posealign_jax.priors.data.DatasetConfig` of dataset ``name`` under ``config``."""
    split, background, data_seed = DATASETS[name]
    if split.biased and config.prior_standing_only is not None:
        only = set(config.prior_standing_only)
        split = dataclasses.replace(split, training_poses=tuple(
            (sp, ("standing",) if sp in only else world.POSES) for sp in world.SPECIES))
    n = {world.PRIOR_TRAIN.name: config.prior_seeds, world.EVALUATOR_TRAIN.name: config.evaluator_seeds,
         world.CLIP_TRAIN.name: config.clip_seeds, world.HELD_OUT.name: config.held_out_seeds}[split.name]
    return DatasetConfig(
        split=split,
        render=RenderConfig(resolution=config.resolution, views=config.views, background=background),
        data_seed=data_seed,
        n_seeds=n,
        items_per_shard=config.items_per_shard,
    )


def run(config: DatasetsConfig, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Render every dataset of ``config`` into ``out_dir/<name>`` (resumable); returns name → folder."""
    out = {}
    for name in config.which:
        folder = Path(out_dir) / name
        generate(dataset_config(name, config), folder)
        out[name] = folder
    return out
