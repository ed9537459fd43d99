"""Training the evaluator (species + pose CNN) on ``world.EVALUATOR_TRAIN`` renders; held-out single-view metrics."""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._types import Array
from .._io import write_json
from ._evaluator import Evaluator, EvaluatorConfig, EvaluatorNet, classify, init_evaluator, save_evaluator, vote
from ._training import adamw, augment, batch_indices, init_state, make_train_step, train_loop


@dataclasses.dataclass(frozen=True)
class EvaluatorTrainConfig:
    """How the evaluator is trained (all fields are CLI flags of ``experiments/train_evaluator.py``).

    Attributes:
      data: a dataset folder of EVALUATOR_TRAIN renders (white). held_out: HELD_OUT renders for the metrics.
      widths, hidden: the CNN (:class:`EvaluatorConfig`).
      steps, batch_size, learning_rate, warmup, weight_decay: AdamW with warm-up and cosine decay.
      seed: initialisation, batch order and augmentation (the priors use other seeds).
      augment_shift: random shift in pixels (plus random horizontal flips).
      checkpoint_every, log_every: loop settings.
    """

    data: str = "experiments/_work/data/evaluator"
    held_out: str = "experiments/_work/data/held_out_white"
    widths: tuple[int, ...] = (32, 64, 128)
    hidden: int = 128
    steps: int = 3000
    batch_size: int = 64
    learning_rate: float = 2e-3
    warmup: int = 100
    weight_decay: float = 1e-4
    seed: int = 7919
    augment_shift: int = 2
    checkpoint_every: int = 250
    log_every: int = 10


def evaluator_loss(net: EvaluatorNet, params: Any, batch: dict, key: Array, *, shift: int) -> tuple[Array, dict]:
    """Cross-entropy of the species head plus that of the pose head, on augmented images."""
    images = batch["images"].astype(jnp.float32) / 255.0
    images = augment(images, key, shift=shift)
    ls, lp = net.apply({"params": params}, images)
    ce_s = optax.softmax_cross_entropy_with_integer_labels(ls, batch["species"].astype(jnp.int32)).mean()
    ce_p = optax.softmax_cross_entropy_with_integer_labels(lp, batch["pose"].astype(jnp.int32)).mean()
    acc = jnp.mean(jnp.argmax(ls, -1) == batch["species"]) * 0.5 + jnp.mean(jnp.argmax(lp, -1) == batch["pose"]) * 0.5
    return ce_s + ce_p, {"ce_species": ce_s, "ce_pose": ce_p, "train_acc": acc}


def held_out_metrics(evaluator: Evaluator, data: dict[str, np.ndarray], *, views: int | None = None) -> dict[str, Any]:
    """Single-view species and pose accuracy on ``data``; with ``views`` also the accuracy of the multi-view vote."""
    ls, lp = classify(evaluator, data["images"].astype(np.float32) / 255.0)
    s, p = data["species"].astype(int), data["pose"].astype(int)
    out = {
        "n_images": int(len(s)),
        "species_accuracy": float(np.mean(ls.argmax(-1) == s)),
        "pose_accuracy": float(np.mean(lp.argmax(-1) == p)),
        "species_accuracy_by_species": {
            name: float(np.mean(ls.argmax(-1)[s == i] == i)) for i, name in enumerate(evaluator.config.species) if np.any(s == i)
        },
        "pose_accuracy_by_pose": {
            name: float(np.mean(lp.argmax(-1)[p == i] == i)) for i, name in enumerate(evaluator.config.poses) if np.any(p == i)
        },
    }
    if views:
        n = len(s) // views * views
        sv = np.asarray(vote(ls[:n].reshape(-1, views, ls.shape[-1])))
        pv = np.asarray(vote(lp[:n].reshape(-1, views, lp.shape[-1])))
        out[f"species_accuracy_vote{views}"] = float(np.mean(sv == s[:n:views]))
        out[f"pose_accuracy_vote{views}"] = float(np.mean(pv == p[:n:views]))
    return out


@functools.lru_cache(maxsize=4)
def _optimizer_and_step(arch: EvaluatorConfig, config: EvaluatorTrainConfig):
    """The optimiser and jitted step of a config (cached: a resumed run in the same process compiles nothing)."""
    net = EvaluatorNet(arch)
    optimizer = adamw(learning_rate=config.learning_rate, steps=config.steps, warmup=config.warmup,
                      weight_decay=config.weight_decay)
    return optimizer, make_train_step(lambda p, b, k: evaluator_loss(net, p, b, k, shift=config.augment_shift), optimizer)


def run(config: EvaluatorTrainConfig, out_dir: str | os.PathLike, *, resume: bool = False,
        stop_after: int | None = None, data: dict | None = None, progress: bool = True) -> dict[str, Any]:
    """Train the evaluator into ``out_dir`` (checkpoint/, evaluator/, metrics.json, history.json).

    ``data`` (a dict like ``load_dataset``'s) replaces ``config.data`` (tests); held-out metrics need
    ``config.held_out`` to exist.
    """
    from .data import load_dataset

    out = Path(out_dir)
    train = data if data is not None else load_dataset(config.data)
    images = train["images"]
    arch = EvaluatorConfig(widths=config.widths, hidden=config.hidden, resolution=int(images.shape[1]))
    key = jax.random.PRNGKey(config.seed)
    k_init, k_loop = jax.random.split(key)
    params = init_evaluator(arch, key=k_init).params
    optimizer, step = _optimizer_and_step(arch, config)
    n = len(images)

    def batch_fn(i: int) -> dict:
        idx = batch_indices(n, config.batch_size, i, seed=config.seed)
        return {"images": images[idx], "species": train["species"][idx], "pose": train["pose"][idx]}

    state = init_state(params, optimizer, key=k_loop)
    state, history = train_loop(step, state, batch_fn, steps=config.steps, out_dir=out, fingerprint=config,
                                checkpoint_every=config.checkpoint_every, log_every=config.log_every, resume=resume,
                                stop_after=stop_after, desc="evaluator", progress=progress)
    evaluator = Evaluator(arch, state.params)
    write_json(out / "history.json", history)
    result: dict[str, Any] = {"step": int(state.step), "steps": config.steps, "n_train_images": n}
    save_evaluator(out / "evaluator", evaluator)
    if data is None and Path(config.held_out).exists():
        held = load_dataset(config.held_out)
        views = int(load_meta_views(config.held_out))
        result["held_out"] = held_out_metrics(evaluator, held, views=views)
    write_json(out / "metrics.json", result)
    write_json(out / "config.json", config)
    return result


def load_meta_views(folder: str | os.PathLike) -> int:
    """Views per creature of a generated dataset (its ``dataset.json``)."""
    import json

    return int(json.loads((Path(folder) / "dataset.json").read_text())["config"]["render"]["views"])
