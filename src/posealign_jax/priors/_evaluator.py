"""The evaluator: a species and pose classifier of its own architecture (a small CNN), used only to measure results.

It shares nothing with the priors — not the architecture (convolutions and group norms, no attention, no text),
not the initialisation seed, not the training individuals (``world.EVALUATOR_TRAIN``) nor the cameras (its own
data seed) — so that it does not reward the priors' own shortcuts. Images are NHWC in [0, 1] on white.

``vote`` turns per-view logits into one decision per object (the sum of per-view log-probabilities);
``evaluate_meshes`` renders meshes from N random views and reports the voted species accuracy and pose-kept rate.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float, Int
from ..models import read_safetensors, write_safetensors
from . import world

WEIGHTS = "model.safetensors"


@dataclasses.dataclass(frozen=True)
class EvaluatorConfig:
    """The classifier's architecture (hashable: the static part of :class:`Evaluator`).

    Attributes:
      widths: channels of each stage (two 3×3 conv + group norm + SiLU, then 2× average pooling).
      hidden: width of the shared dense layer before the species and pose heads.
      groups: group-norm groups. resolution: input side in pixels.
      species, poses: the class names, in head order.
    """

    widths: tuple[int, ...] = (32, 64, 128)
    hidden: int = 128
    groups: int = 8
    resolution: int = 32
    species: tuple[str, ...] = world.SPECIES
    poses: tuple[str, ...] = world.POSES

    def to_dict(self) -> dict[str, Any]:
        return {"model_type": "posealign_evaluator_cnn", **{k: list(v) if isinstance(v, tuple) else v
                                                             for k, v in dataclasses.asdict(self).items()}}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EvaluatorConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in names})


class EvaluatorNet(nn.Module):
    """``images (B, H, W, 3) in [0, 1] → (species logits (B, S), pose logits (B, P))``."""

    config: EvaluatorConfig

    @nn.compact
    def __call__(self, images: Float[Array, "B H W 3"]) -> tuple[Float[Array, "B S"], Float[Array, "B P"]]:
        c = self.config
        x = images * 2.0 - 1.0
        for i, w in enumerate(c.widths):
            for j in range(2):
                x = nn.Conv(w, (3, 3), name=f"conv_{i}_{j}")(x)
                x = nn.GroupNorm(num_groups=min(c.groups, w), name=f"norm_{i}_{j}")(x)
                x = nn.silu(x)
            x = nn.avg_pool(x, (2, 2), strides=(2, 2))
        x = jnp.concatenate([x.mean(axis=(1, 2)), x.max(axis=(1, 2))], axis=-1)
        x = nn.silu(nn.Dense(c.hidden, name="hidden")(x))
        return nn.Dense(len(c.species), name="species_head")(x), nn.Dense(len(c.poses), name="pose_head")(x)


@partial(jax.tree_util.register_dataclass, data_fields=["params"], meta_fields=["config"])
@dataclasses.dataclass(frozen=True)
class Evaluator:
    """A trained classifier (a pytree of its parameters; ``config`` static): ``evaluator(images) -> (species, pose) logits``."""

    config: EvaluatorConfig
    params: Any

    def __call__(self, images: Float[Array, "B H W 3"]) -> tuple[Float[Array, "B S"], Float[Array, "B P"]]:
        images = jnp.asarray(images, jnp.float32)
        r = self.config.resolution
        if images.ndim != 4 or images.shape[1:] != (r, r, 3):
            raise ValueError(f"evaluator: expected images (B, {r}, {r}, 3) in [0, 1], got shape {images.shape}")
        return EvaluatorNet(self.config).apply({"params": self.params}, images)


def init_evaluator(config: EvaluatorConfig, *, key: Array) -> Evaluator:
    """An evaluator with random weights."""
    r = config.resolution
    params = EvaluatorNet(config).init(key, jnp.zeros((1, r, r, 3)))["params"]
    return Evaluator(config, params)


def _flat(params: Any) -> dict[str, np.ndarray]:
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    return {".".join(str(getattr(k, "key", k)) for k in p): np.asarray(v, np.float32) for p, v in leaves}


def save_evaluator(path: str | os.PathLike, evaluator: Evaluator) -> Path:
    """Write ``config.json`` + ``model.safetensors`` into the folder ``path``."""
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(evaluator.config.to_dict(), indent=2) + "\n", encoding="utf-8")
    write_safetensors(folder / WEIGHTS, _flat(evaluator.params), metadata={"format": "flax"})
    return folder


def load_evaluator(path: str | os.PathLike) -> Evaluator:
    """Read an evaluator folder written by :func:`save_evaluator`; ValueError naming a missing or mis-shaped tensor."""
    folder = Path(path)
    cfg_path = folder / "config.json"
    if not cfg_path.is_file() or not (folder / WEIGHTS).is_file():
        raise ValueError(f"{folder}: not an evaluator folder (needs config.json and {WEIGHTS})")
    config = EvaluatorConfig.from_dict(json.loads(cfg_path.read_text(encoding="utf-8")))
    template = init_evaluator(config, key=jax.random.PRNGKey(0)).params
    state = read_safetensors(folder / WEIGHTS)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for p, leaf in leaves:
        name = ".".join(str(getattr(k, "key", k)) for k in p)
        if name not in state or state[name].shape != leaf.shape:
            got = state[name].shape if name in state else "missing"
            raise ValueError(f"{folder / WEIGHTS}: tensor {name}: expected shape {leaf.shape}, got {got}")
        out.append(jnp.asarray(state[name]))
    return Evaluator(config, jax.tree_util.tree_unflatten(treedef, out))


def vote(logits: Float[Array, "*batch V K"], *, method: str = "log_prob") -> Int[Array, "*batch"]:
    """One class per object from its V views' logits.

    ``"log_prob"``: argmax of the summed per-view log-softmax (the views' product of experts);
    ``"majority"``: the most frequent per-view argmax, ties broken by the summed log-probabilities.
    """
    logits = jnp.asarray(logits)
    if logits.ndim < 2:
        raise ValueError(f"vote: logits must be (..., V, K), got shape {logits.shape}")
    logp = jax.nn.log_softmax(logits, axis=-1).sum(axis=-2)
    if method == "log_prob":
        return jnp.argmax(logp, axis=-1)
    if method == "majority":
        counts = jax.nn.one_hot(jnp.argmax(logits, axis=-1), logits.shape[-1]).sum(axis=-2)
        # counts are integers; the log-prob term (scaled into (0, 1)) only orders tied counts
        tie = jax.nn.softmax(logp, axis=-1) * 0.5
        return jnp.argmax(counts + tie, axis=-1)
    raise ValueError(f"vote: method must be 'log_prob' or 'majority', got {method!r}")


@jax.jit
def _predict(evaluator: Evaluator, images):
    s, p = evaluator(images)
    return jax.nn.log_softmax(s, -1), jax.nn.log_softmax(p, -1)


def classify(evaluator: Evaluator, images: Float[Array, "N H W 3"], *, batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Per-image species and pose log-probabilities ``(N, S)``, ``(N, P)`` (host arrays, batched)."""
    images = np.asarray(images, np.float32)
    s_out, p_out = [], []
    for i in range(0, len(images), batch):
        s, p = _predict(evaluator, jnp.asarray(images[i : i + batch]))
        s_out.append(np.asarray(s))
        p_out.append(np.asarray(p))
    return np.concatenate(s_out), np.concatenate(p_out)


def render_views(V, F, *, key: Array, views: int, resolution: int) -> np.ndarray:
    """(views, r, r, 3) renders in [0, 1] of one mesh on white, from the pipeline's camera distribution."""
    from .. import render
    from .data import FACE_PAD, padded_arrays

    cams, lights = render.sample_cameras(key, views)
    V, F = np.asarray(V, np.float32), np.asarray(F, np.int32)
    # padded to one shape, so that meshes of different sizes share one compiled renderer
    Vp, Fp = padded_arrays(SimpleNamespace(vertices=V, faces=F)) if F.shape[0] <= FACE_PAD else (V, F)
    out = render.render(Vp, Fp, cams, resolution=resolution, lights=lights, background="white")
    return np.asarray(out.rgb)


def evaluate_meshes(
    evaluator: Evaluator,
    meshes: Sequence[tuple[Any, Any]],
    *,
    species: Sequence[str],
    poses: Sequence[str] | None = None,
    key: Array,
    views: int = 8,
) -> dict[str, Any]:
    """Render each ``(V, F)`` from ``views`` random views and judge it by the multi-view vote.

    Args:
      meshes: (V, F) pairs (normalised frame: y up, in [-1, 1]). species: the target species of each.
      poses: the pose each should have kept (the source's), or None. key: PRNG key of the cameras.

    Returns:
      ``species_accuracy`` (voted species == target), ``pose_kept`` (voted pose == given pose, if poses),
      ``view_species_accuracy`` (single views), and the per-mesh ``species_votes`` / ``pose_votes`` names.
    """
    if len(species) != len(meshes) or (poses is not None and len(poses) != len(meshes)):
        raise ValueError(f"evaluate_meshes: {len(meshes)} meshes, {len(species)} species, {len(poses or [])} poses")
    c = evaluator.config
    s_idx = np.array([c.species.index(world.parse_species(s) if s not in c.species else s) for s in species])
    s_votes, p_votes, view_hits = [], [], []
    for i, (V, F) in enumerate(meshes):
        imgs = render_views(V, F, key=jax.random.fold_in(key, i), views=views, resolution=c.resolution)
        ls, lp = classify(evaluator, imgs)
        s_votes.append(int(vote(ls)))
        p_votes.append(int(vote(lp)))
        view_hits.append(float(np.mean(ls.argmax(-1) == s_idx[i])))
    out: dict[str, Any] = {
        "n_meshes": len(meshes),
        "views": views,
        "species_accuracy": float(np.mean(np.array(s_votes) == s_idx)),
        "view_species_accuracy": float(np.mean(view_hits)),
        "species_votes": [c.species[v] for v in s_votes],
        "pose_votes": [c.poses[v] for v in p_votes],
    }
    if poses is not None:
        out["pose_kept"] = float(np.mean([c.poses[v] == p for v, p in zip(p_votes, poses)]))
    return out
