"""The models a run needs, as one bundle, and the prompts' embeddings computed once per run.

``Priors`` holds the U-Net, its noise schedule, its text encoder and CLIP — the real ones
(:func:`load_priors` from local diffusers/transformers snapshots) or the tiny ones, with the same interfaces.
``embed_prompts`` turns prompts into :class:`PromptEmbeddings` (leading axis P, one row per prompt): the
diffusion model's conditional, reference and unconditional text states and CLIP's text embeddings. A prompt that
names a concept (``"a <elephant-ref>"``, ``guidance.Concept``) gets the T5 states with the concept's vectors at the
placeholder and, as its CLIP target, the concept's reference image embedding instead of a text embedding.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float
from ..guidance import Concept, NoiseSchedule, clip_target, clip_text_features, encode_texts, load_schedule, placeholders
from ..models import CLIP, T5Encoder, UNet, load_clip, load_t5, load_unet
from ._config import RunConfig
from ._prompts import blend_table


@partial(jax.tree_util.register_dataclass, data_fields=["unet", "schedule", "clip", "text_encoder"], meta_fields=["resolution"])
@dataclasses.dataclass(frozen=True)
class Priors:
    """The pretrained models of a run (a pytree; ``resolution`` is static). Any of them may be None if unused.

    Attributes:
      unet: the diffusion U-Net (IF architecture, pixel space). schedule: its :class:`NoiseSchedule`.
      clip: the CLIP model of the CLIP loss.
      text_encoder: the U-Net's text encoder — a :class:`~posealign_jax.models.T5Encoder` with a tokenizer, or a
        host callable ``texts -> (n, L, D)`` text states (used by :func:`embed_prompts` only, never inside jit).
      resolution: the diffusion model's image size (renders for SDS are made at it).
    """

    unet: UNet | None = None
    schedule: NoiseSchedule | None = None
    clip: CLIP | None = None
    text_encoder: Any = None
    resolution: int | None = None

    def __post_init__(self):
        if self.unet is not None and self.resolution is None:
            size = self.unet.config.sample_size
            size = size[0] if isinstance(size, tuple) else size
            if size is None:
                raise ValueError("Priors: the U-Net config has no sample_size; pass resolution=")
            object.__setattr__(self, "resolution", int(size))

    @classmethod
    def from_tiny(cls, tiny) -> Priors:
        """The models of a tiny bundle (``priors.load(...)``, a :class:`~posealign_jax.priors.TinyPriors`): its U-Net,
        schedule and CLIP, and its T5 wrapped so that every prompt is checked against the tiny world's species."""
        from ..priors import CheckedTextEncoder

        return cls(unet=tiny.unet, schedule=tiny.schedule, clip=tiny.clip, text_encoder=CheckedTextEncoder(tiny.text_encoder),
                   resolution=tiny.resolution)

    def for_device(self) -> Priors:
        """The bundle as it enters ``jit``: no text encoder, no tokenizer (prompts are embedded beforehand)."""
        clip = None if self.clip is None else self.clip.replace(tokenizer=None)
        return Priors(unet=self.unet, schedule=self.schedule, clip=clip, text_encoder=None, resolution=self.resolution)


def load_priors(
    *, diffusion: str | os.PathLike | None = None, clip: str | os.PathLike | None = None, dtype: Any = jnp.float32,
    resolution: int | None = None,
) -> Priors:
    """Load a DeepFloyd-IF-style pipeline root (``unet/``, ``scheduler/``, ``text_encoder/``, ``tokenizer/``) and/or
    a transformers CLIP snapshot folder. Loader errors (``CheckpointError``, ``ValueError``) name the bad file."""
    unet = schedule = t5 = None
    if diffusion is not None:
        unet = load_unet(diffusion, dtype=dtype)
        schedule = load_schedule(diffusion)
        t5 = load_t5(diffusion, dtype=dtype)
        if t5.tokenizer is None:
            raise ValueError(f"{diffusion}: the text encoder has no tokenizer (spiece.model)")
    model = load_clip(clip, dtype=dtype) if clip is not None else None
    if model is not None and model.tokenizer is None:
        raise ValueError(f"{clip}: the CLIP snapshot has no tokenizer (vocab.json, merges.txt)")
    return Priors(unet=unet, schedule=schedule, clip=model, text_encoder=t5, resolution=resolution)


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["cond", "reference", "uncond", "clip_text", "clip_base", "weights"],
    meta_fields=["texts"],
)
@dataclasses.dataclass(frozen=True)
class PromptEmbeddings:
    """Per-prompt embeddings (leading axis P; ``texts`` static). Fields a run does not need are None.

    Attributes:
      texts: the P prompts as given.
      cond / reference / uncond: (P, L, D) the U-Net's text states of the prompt (with the suffix), of the
        reference branch (the prompt or the base prompt) and of the negative prompt.
      clip_text / clip_base: (P, Dc) unit CLIP embeddings of the prompt and of the base prompt.
      weights: None, or (P, K) when a prompt is a blend (``_prompts.py``): then ``cond``, ``reference`` and
        ``clip_text`` have a component axis, (P, K, L, D) and (P, K, Dc), and ``weights[p]`` sums to 1 (a prompt with
        fewer components is padded with weight 0).
    """

    texts: tuple[str, ...]
    cond: Float[Array, "P L D"] | None = None
    reference: Float[Array, "P L D"] | None = None
    uncond: Float[Array, "P L D"] | None = None
    clip_text: Float[Array, "P Dc"] | None = None
    clip_base: Float[Array, "P Dc"] | None = None
    weights: Float[Array, "P K"] | None = None

    @property
    def n_prompts(self) -> int:
        return len(self.texts)

    def arrays(self) -> PromptEmbeddings:
        """The same embeddings without the texts (so that ``jit`` does not specialise on the prompts)."""
        return dataclasses.replace(self, texts=())

    def take(self, index: Sequence[int] | int) -> PromptEmbeddings:
        """The embeddings of some prompts (``index`` into the prompt axis)."""
        idx = np.atleast_1d(np.asarray(index))
        return PromptEmbeddings(tuple(self.texts[i] for i in idx), *(None if a is None else a[idx] for a in self._leaves()))

    def _leaves(self):
        return (self.cond, self.reference, self.uncond, self.clip_text, self.clip_base, self.weights)


def _text_states(encoder: Any, texts: list[str], concepts: Mapping[str, Concept] | None = None) -> np.ndarray:
    if encoder is None:
        raise ValueError("embed_prompts: the diffusion guidance needs Priors.text_encoder")
    named = [i for i, t in enumerate(texts) if placeholders(t)]
    if named:  # texts with concepts through the T5 itself (the tiny priors wrap theirs), the others as usual
        t5 = getattr(encoder, "t5", encoder)
        if not isinstance(t5, T5Encoder) or t5.tokenizer is None:
            raise ValueError("embed_prompts: a prompt with a concept needs a T5Encoder text encoder with its tokenizer")
        rest = [i for i in range(len(texts)) if i not in set(named)]
        with_concepts = encode_texts(t5, [texts[i] for i in named], concepts or {})
        plain = _text_states(encoder, [texts[i] for i in rest]) if rest else None
        out = np.empty((len(texts), *with_concepts.shape[1:]), np.float32)
        out[named] = with_concepts
        if plain is not None:
            out[rest] = plain
        return out
    if isinstance(encoder, T5Encoder):
        ids, mask = encoder.tokenize(texts)
        return np.asarray(encoder.encode(ids, mask), np.float32)
    if callable(encoder):
        out = np.asarray(encoder(texts), np.float32)
        if out.ndim != 3 or out.shape[0] != len(texts):
            raise ValueError(f"embed_prompts: text_encoder returned shape {out.shape}, expected ({len(texts)}, L, D)")
        return out
    raise ValueError(f"embed_prompts: text_encoder must be a T5Encoder or a callable, got {type(encoder).__name__}")


def embed_prompts(priors: Priors, prompts: Sequence[str], *, config: RunConfig = RunConfig(),
                  concepts: Mapping[str, Concept] | None = None) -> PromptEmbeddings:
    """Embed the prompts once for a run with ``config`` (only what its stages use); host side.

    ``concepts``: the :class:`~posealign_jax.guidance.Concept` of each ``<name>`` the prompts use. A prompt (or blend
    component) naming concepts is read by the T5 with their vectors at its placeholders, and its CLIP target is the
    normalised mean of their references' CLIP image embeddings (an image-to-image CLIP loss).

    Raises:
      ValueError: no prompt, an empty prompt, or a model the run needs missing from ``priors``;
        ``guidance.ConceptError`` (a ValueError): a placeholder without a concept, or a concept of another model.
    """
    if isinstance(prompts, str) or len(prompts) == 0:
        raise ValueError("embed_prompts: give a non-empty sequence of prompts")
    texts = tuple(str(p) for p in prompts)
    for i, p in enumerate(texts):
        if not p.strip():
            raise ValueError(f"embed_prompts: prompt {i} is empty")
    parts, weights = blend_table(texts)  # BlendError (a ValueError) for a bad blend
    P, K = len(texts), len(parts[0])
    flat = [t for row in parts for t in row]  # prompt-major: component k of prompt p at p * K + k

    def per_prompt(a: np.ndarray) -> np.ndarray:  # (P K, ...) -> (P, ...) or, for blends, (P, K, ...)
        return a.reshape(P, *a.shape[1:]) if K == 1 else a.reshape(P, K, *a.shape[1:])

    stages = [s for s in (config.stage1, config.stage2) if s is not None]
    out: dict[str, Any] = {} if K == 1 else {"weights": jnp.asarray(weights, jnp.float32)}
    if any(s.uses_diffusion for s in stages):
        if priors.unet is None or priors.schedule is None:
            raise ValueError("embed_prompts: SDS guidance needs Priors.unet and Priors.schedule")
        n = len(flat)
        negative = [config.negative_prompt + config.prompt_suffix] if config.negative_prompt else []
        states = _text_states(
            priors.text_encoder,
            [t + config.prompt_suffix for t in flat] + ["", config.base_prompt + config.prompt_suffix] + negative,
            concepts,
        )
        if states.shape[-1] != priors.unet.config.text_dim:
            raise ValueError(
                f"embed_prompts: text states have width {states.shape[-1]}, the U-Net takes {priors.unet.config.text_dim}"
            )
        empty = states[n : n + 1]
        if negative:  # CFG's unconditional branch moved toward the negative prompt (RunConfig.negative_weight)
            w = float(config.negative_weight)
            empty = (1.0 - w) * empty + w * states[n + 2 : n + 3]
        cond, uncond = per_prompt(states[:n]), np.repeat(empty, P, 0)
        base = np.broadcast_to(states[n + 1 : n + 2] if K == 1 else states[n + 1 : n + 2][:, None], cond.shape)
        same = all(s.reference_prompt == "same" for s in stages if s.uses_diffusion)
        out.update(cond=jnp.asarray(cond), uncond=jnp.asarray(uncond), reference=jnp.asarray(cond if same else base))
    if any(s.guidance == "clip" for s in stages):
        if priors.clip is None:
            raise ValueError("embed_prompts: the CLIP loss needs Priors.clip")
        targets = [clip_target(t, concepts, priors.clip) for t in flat]
        words = [t for t, v in zip(flat, targets) if v is None] + [config.base_prompt]
        feats = np.asarray(clip_text_features(priors.clip, words))
        if any(v is not None for v in targets):  # the concepts' image embeddings in their prompts' rows
            it = iter(feats[:-1])
            feats = np.stack([next(it) if v is None else v for v in targets] + [feats[-1]])
        out.update(clip_text=jnp.asarray(per_prompt(feats[:-1])), clip_base=jnp.asarray(np.repeat(feats[-1:], P, 0)))
    return PromptEmbeddings(texts=texts, **out)


def blended_clip_text(emb: PromptEmbeddings) -> np.ndarray | None:
    """(P, Dc) each prompt's CLIP text target for scoring: its embedding, or a blend's weighted sum of its components'
    (so that ``f · t`` is the weighted mean of the components' scores); None without CLIP text embeddings."""
    if emb.clip_text is None:
        return None
    t = np.asarray(emb.clip_text)
    return t if emb.weights is None else np.einsum("pk,pkd->pd", np.asarray(emb.weights), t)

