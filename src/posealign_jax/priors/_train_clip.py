"""Training the tiny CLIP contrastively on (render with random background, caption) pairs; zero-shot species metric.

The loss is CLIP's symmetric InfoNCE with a learnable logit scale (clamped at ln 100, as CLIP does), with one
change forced by the world's tiny caption space: a batch holds many images of one species, so every caption of
the same species is a positive (the target row is uniform over them) instead of a false negative.

Two options address what a batch of 64 from a 6-species world does badly (both off by default, so earlier runs
keep their meaning): ``caption_negatives`` scores each image against *every* caption of the world (6 species ×
the templates, encoded by the text tower each step) instead of the batch's captions, so its image→text half no
longer depends on which species happen to share the batch; ``balance_species`` draws batches with every species
equally likely (the biased world holds 3× fewer giraffes and horses than pigs, which only stand).
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float
from ..models import CLIP, CLIPConfig, CLIPTextConfig, CLIPTokenizer, CLIPVisionConfig, clip_from_config, load_clip, save_clip
from ..models import load_clip_tokenizer
from . import world
from .._io import write_json
from ._training import (CHECKPOINT, adamw, augment, balanced_indices, batch_indices, init_state, make_train_step, params_like,
                        train_loop, warm_start_params)
from ._vocab import build_clip_tokenizer

TOKENIZER = "tokenizer"  # the run folder's own tokeniser, written before the first step


@dataclasses.dataclass(frozen=True)
class ClipTrainConfig:
    """How the tiny CLIP is built and trained (CLI flags of ``experiments/train_clip.py``).

    Attributes:
      data: CLIP_TRAIN renders (every pose of every species) on random backgrounds. held_out: HELD_OUT renders for the zero-shot metric.
      width, layers, heads, patch_size, projection_dim, max_length: the towers (both of width ``width``).
      steps, batch_size, learning_rate, warmup, weight_decay: AdamW with warm-up and cosine decay.
      seed: initialisation, batch order, augmentation.
      init_from: optional run folder of an earlier tiny-CLIP run with the same architecture whose checkpoint's
        parameters (or, without a checkpoint, its exported ``clip/`` snapshot's) replace the random initialisation
        (warm start; optimiser, schedule and batch order afresh; the snapshot's tokenizer is kept).
      caption_negatives: the image→text half of the loss ranks every caption of the world (module docstring).
      balance_species: batches drawn with species equally likely (with replacement, seeded per step).
    """

    data: str = "experiments/_work/data/clip_random"
    held_out: str = "experiments/_work/data/held_out_random"
    width: int = 128
    vision_layers: int = 4
    text_layers: int = 3
    heads: int = 4
    patch_size: int = 4
    projection_dim: int = 128
    max_length: int = 24
    steps: int = 3000
    batch_size: int = 64
    learning_rate: float = 1e-3
    warmup: int = 200
    weight_decay: float = 0.05
    seed: int = 101
    checkpoint_every: int = 250
    log_every: int = 10
    init_from: str = ""
    caption_negatives: bool = False
    balance_species: bool = False


def tiny_clip_config(config: ClipTrainConfig, *, resolution: int, vocab_size: int, bos: int, eos: int) -> CLIPConfig:
    """The transformers ``CLIPConfig`` of the tiny CLIP."""
    w = config.width
    return CLIPConfig(
        text=CLIPTextConfig(vocab_size=vocab_size, hidden_size=w, intermediate_size=4 * w, num_hidden_layers=config.text_layers,
                            num_attention_heads=config.heads, max_position_embeddings=config.max_length,
                            pad_token_id=eos, bos_token_id=bos, eos_token_id=eos),
        vision=CLIPVisionConfig(hidden_size=w, intermediate_size=4 * w, num_hidden_layers=config.vision_layers,
                                num_attention_heads=config.heads, image_size=resolution, patch_size=config.patch_size),
        projection_dim=config.projection_dim,
    )


def _unit(x: Float[Array, "B P"]) -> Float[Array, "B P"]:
    return x / jnp.sqrt(jnp.sum(x * x, axis=-1, keepdims=True) + 1e-12)


def _multi_positive_ce(logits: Float[Array, "B C"], row_labels: Array, col_labels: Array) -> Float[Array, ""]:
    """Mean cross-entropy of each row's softmax against the uniform distribution over its same-label columns."""
    same = (row_labels[:, None] == col_labels[None, :]).astype(jnp.float32)
    return -jnp.sum(same / same.sum(axis=1, keepdims=True) * jax.nn.log_softmax(logits, axis=1), axis=1).mean()


def contrastive_loss(img: Float[Array, "B P"], txt: Float[Array, "B P"], logit_scale: Float[Array, ""],
                     labels: Array) -> Float[Array, ""]:
    """Symmetric InfoNCE over the batch; pairs with equal ``labels`` (species) all count as positives."""
    scale = jnp.exp(jnp.minimum(logit_scale, math.log(100.0)))
    logits = scale * _unit(img) @ _unit(txt).T
    return 0.5 * (_multi_positive_ce(logits, labels, labels) + _multi_positive_ce(logits.T, labels, labels))


def caption_set_loss(img: Float[Array, "B P"], txt: Float[Array, "B P"], captions: Float[Array, "C P"],
                     logit_scale: Float[Array, ""], labels: Array, caption_labels: Array) -> Float[Array, ""]:
    """InfoNCE with every caption of the world as the image→text candidates (same species: positives), and the
    batch's images as the text→image candidates, as in :func:`contrastive_loss`."""
    scale = jnp.exp(jnp.minimum(logit_scale, math.log(100.0)))
    li = _multi_positive_ce(scale * _unit(img) @ _unit(captions).T, labels, caption_labels)
    lt = _multi_positive_ce(scale * _unit(txt) @ _unit(img).T, labels, labels)
    return 0.5 * (li + lt)


def clip_loss_fn(clip: CLIP, params: Any, batch: dict, key: Array) -> tuple[Array, dict]:
    """The contrastive loss of one batch (images uint8 NHWC, caption ids, species labels), images augmented.

    With ``batch["all_ids"]``/``batch["all_species"]`` (every caption of the world) it is :func:`caption_set_loss`;
    then ``batch["caption_pos"]`` (optional), each caption's row in ``all_ids``, takes the batch's text features from
    that set's instead of encoding ``batch["ids"]`` again.
    """
    images = augment(batch["images"].astype(jnp.float32) / 255.0, key, shift=2, fill=0.5)
    model = clip.replace(params=params)
    img = model.encode_image(model.preprocess(images))
    if "all_ids" in batch:
        every = model.encode_text(batch["all_ids"])
        # the batch's captions are rows of the world's caption set: gather them instead of encoding them again
        # (the text tower is deterministic, so this is the same loss and gradient; ~17 % of a step on one core)
        txt = every[batch["caption_pos"]] if "caption_pos" in batch else model.encode_text(batch["ids"])
        loss = caption_set_loss(img, txt, every, params["logit_scale"], batch["species"], batch["all_species"])
    else:
        txt = model.encode_text(batch["ids"])
        loss = contrastive_loss(img, txt, params["logit_scale"], batch["species"])
    return loss, {"logit_scale": jnp.exp(params["logit_scale"])}


def species_text_features(clip: CLIP, *, species: tuple[str, ...] = world.SPECIES) -> Float[Array, "S P"]:
    """(S, P) unit text embeddings of each species, averaged over every caption template (prompt ensembling)."""
    feats = []
    for s in species:
        ids = clip.tokenize(list(world.captions_for(s)))
        feats.append(_unit(_unit(clip.encode_text(ids)).mean(axis=0, keepdims=True))[0])
    return jnp.stack(feats)


@jax.jit
def _image_features(clip: CLIP, images01):
    return _unit(clip.encode_image(clip.preprocess(images01)))


def zero_shot(clip: CLIP, images: np.ndarray, species: np.ndarray, *, pose: np.ndarray | None = None,
              batch: int = 256) -> dict[str, Any]:
    """Zero-shot species top-1 of single renders ``images`` (uint8 NHWC) against the template-ensembled species texts.

    With ``pose`` (pose indices) also the top-1 on the (species, pose) pairs of the biased world
    (``prior_train_pairs``: :data:`world.TRAINING_POSES`, what the tiny IF trains on) and on the others
    (``other_pairs``: the biased species outside their training poses, e.g. a sitting giraffe).
    """
    text = species_text_features(clip)
    single = jnp.stack([_unit(clip.encode_text(clip.tokenize([f"a 3d rendering of {world.captions_for(s)[0]}"])))[0]
                        for s in world.SPECIES])
    pred, pred1 = [], []
    for i in range(0, len(images), batch):
        f = _image_features(clip, jnp.asarray(images[i : i + batch], jnp.float32) / 255.0)
        pred.append(np.asarray(jnp.argmax(f @ text.T, -1)))
        pred1.append(np.asarray(jnp.argmax(f @ single.T, -1)))
    pred, pred1 = np.concatenate(pred), np.concatenate(pred1)
    species = species.astype(int)
    out = {
        "n_images": int(len(species)),
        "zero_shot_top1": float(np.mean(pred == species)),
        "zero_shot_top1_single_template": float(np.mean(pred1 == species)),
        "by_species": {s: float(np.mean(pred[species == i] == i)) for i, s in enumerate(world.SPECIES) if np.any(species == i)},
    }
    if pose is not None:
        trained = np.array([world.POSES[int(q)] in world.TRAINING_POSES[world.SPECIES[s]] for s, q in zip(species, pose)], bool)
        for name, sel in (("prior_train_pairs", trained), ("other_pairs", ~trained)):
            out[f"zero_shot_top1_{name}"] = float(np.mean(pred[sel] == species[sel])) if sel.any() else None
            out[f"n_images_{name}"] = int(sel.sum())
    return out


def _run_tokenizer(config: ClipTrainConfig, out: Path, *, resume: bool) -> CLIPTokenizer:
    """The run's tokeniser: the one stored in ``out/tokenizer`` on resume, the warm-start run's own (its ``clip/``
    snapshot) with ``init_from``, else a new one; stored in ``out/tokenizer`` so that token ids never change mid-run."""
    stored = out / TOKENIZER
    if resume and stored.is_dir():
        return load_clip_tokenizer(stored, max_length=config.max_length)
    if config.init_from:
        source = Path(config.init_from) / "clip"
        if not (source / "vocab.json").is_file():
            raise ValueError(f"{config.init_from}: no clip/ snapshot with its tokenizer to warm-start from; export the "
                             "run first (train_clip.py --resume at its last step)")
        tok = load_clip_tokenizer(source, max_length=config.max_length)
    else:
        tok = build_clip_tokenizer(max_length=config.max_length)
    stored.mkdir(parents=True, exist_ok=True)
    tok.save(stored)
    return tok


def _warm_start(run_dir: str | os.PathLike, like: Any) -> Any:
    """Parameters to start from: ``run_dir``'s checkpoint, else its exported ``clip/`` snapshot (e.g. a copy of the
    shipped bundle's CLIP), shaped like ``like.params``.

    Raises:
      ValueError: neither is there, or the snapshot's architecture differs (:func:`._training.params_like`).
    """
    if (Path(run_dir) / CHECKPOINT).exists():
        return warm_start_params(run_dir, like)
    snapshot = Path(run_dir) / "clip"
    if not (snapshot / "model.safetensors").is_file():
        raise ValueError(f"{run_dir}: neither a checkpoint/ nor a clip/ snapshot to warm-start from")
    return params_like(load_clip(snapshot, tokenizer=False).params, like.params, source=str(snapshot))


def run(config: ClipTrainConfig, out_dir: str | os.PathLike, *, resume: bool = False, stop_after: int | None = None,
        data: dict | None = None, progress: bool = True) -> dict[str, Any]:
    """Train the tiny CLIP into ``out_dir`` (checkpoint/, clip/ snapshot, metrics.json, history.json)."""
    from .data import load_dataset

    out = Path(out_dir)
    train = data if data is not None else load_dataset(config.data)
    images = train["images"]
    tok = _run_tokenizer(config, out, resume=resume)
    arch = tiny_clip_config(config, resolution=int(images.shape[1]), vocab_size=len(tok.vocab),
                            bos=tok.vocab[tok.bos_token], eos=tok.eos_token_id)
    key = jax.random.PRNGKey(config.seed)
    k_init, k_loop = jax.random.split(key)
    clip = clip_from_config(arch, key=k_init).replace(tokenizer=None)
    captions = [str(c) for c in train["caption"]]
    uniq = sorted(set(captions))
    uniq_ids = tok(uniq)
    cap_index = np.array([uniq.index(c) for c in captions])
    optimizer = adamw(learning_rate=config.learning_rate, steps=config.steps, warmup=config.warmup,
                      weight_decay=config.weight_decay)
    step = make_train_step(lambda p, b, k: clip_loss_fn(clip, p, b, k), optimizer)
    n = len(images)

    train_species = train["species"].astype(np.int32)
    extra, caption_pos = {}, None
    if config.caption_negatives:
        every = [(c, i) for i, s in enumerate(world.SPECIES) for c in world.captions_for(s)]
        extra = {"all_ids": tok([c for c, _ in every]), "all_species": np.array([i for _, i in every], np.int32)}
        row = {c: j for j, (c, _) in enumerate(every)}
        # each training caption's row in the world's caption set (None: a caption outside it, encoded as it is)
        caption_pos = np.array([row[c] for c in captions], np.int32) if all(c in row for c in uniq) else None

    def batch_fn(i: int) -> dict:
        if config.balance_species:
            idx = balanced_indices(train_species, config.batch_size, i, seed=config.seed)
        else:
            idx = batch_indices(n, config.batch_size, i, seed=config.seed)
        out = {"images": images[idx], "ids": uniq_ids[cap_index[idx]], "species": train_species[idx], **extra}
        if caption_pos is not None:
            out["caption_pos"] = caption_pos[idx]
        return out

    state = init_state(clip.params, optimizer, key=k_loop)
    if config.init_from:
        state = state._replace(params=_warm_start(config.init_from, state))
    state, history = train_loop(step, state, batch_fn, steps=config.steps, out_dir=out, fingerprint=config,
                                checkpoint_every=config.checkpoint_every, log_every=config.log_every, resume=resume,
                                stop_after=stop_after, desc="tiny CLIP", progress=progress)
    trained = CLIP(params=state.params, config=arch, tokenizer=tok)
    write_json(out / "history.json", history)
    result: dict[str, Any] = {"step": int(state.step), "steps": config.steps, "n_train_images": n,
                              "parameters": int(sum(np.size(x) for x in jax.tree_util.tree_leaves(state.params)))}
    save_clip(out / "clip", trained)
    if data is None and Path(config.held_out).exists():
        held = load_dataset(config.held_out)
        result["held_out"] = zero_shot(trained, held["images"], held["species"], pose=held.get("pose"))
    write_json(out / "metrics.json", result)
    write_json(out / "config.json", config)
    return result


__all__ = ["ClipTrainConfig", "balanced_indices", "caption_set_loss", "contrastive_loss", "run", "species_text_features", "tiny_clip_config", "zero_shot"]
