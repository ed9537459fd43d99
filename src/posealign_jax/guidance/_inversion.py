"""Textual inversion: a concept (``_concepts.py``) learned from reference images with the prior frozen.

With the references ``x₀`` (composited onto white at the U-Net's size, in [-1, 1]), prompts ``c(v)`` built from
templates around the placeholder (``"a <name>"`` + the run's prompt suffix) whose placeholder embedding is ``v``,

    L(v) = E_{x₀, c, t ~ U{0..T-1}, ε ~ N(0, I)} ‖ε̂(√ᾱ_t x₀ + √(1−ᾱ_t) ε, t, T5(c(v))) − ε‖²

(the diffusion model's own training loss, DDPM's ε-MSE) is minimised over ``v`` alone with Adam; the U-Net and
the T5 are constants. ``v`` starts at the embedding of an init word (:func:`~._concepts.init_vector`). Each step
draws ``batch_size`` references (with replacement), a template, a mirror flip (``flip``), ``t`` and ``ε`` from its
key. The concept also keeps the mean unit CLIP image embedding of the references (Stage I's target for a prompt
that names the concept).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._types import Array, Float, Int
from ._clip_loss import clip_image_features
from ._concepts import Concept, ConceptError, check_name, clip_identity, concept_tokens, encode_with_concepts, init_vector, text_encoder_identity

#: Templates of the inversion's prompts (``{}`` is the placeholder); all are phrases of the tiny world's captions.
DEFAULT_TEMPLATES = ("a {}", "a 3d rendering of a {}", "a render of a {}", "a 3d model of a {}", "a picture of a {}")


class ReferenceImageError(ValueError):
    """A reference image that cannot be read (the message names the file)."""


@dataclasses.dataclass(frozen=True)
class InversionConfig:
    """How a concept is learned (the defaults of ``python -m posealign_jax.invert``).

    Attributes:
      steps: Adam steps. learning_rate: Adam's step size, in units of the T5's embedding entries.
      batch_size: references per step (drawn with replacement).
      init_word: the vectors start at its embedding (the mean of its pieces' when it is several).
      num_vectors: vectors the placeholder stands for (positions it takes in a prompt).
      templates: prompt templates, ``{}`` the placeholder; prompt_suffix: appended to each, as the run appends
        ``RunConfig.prompt_suffix`` for the diffusion model.
      flip: mirror each drawn reference with probability 1/2 (the world's creatures are mirror-symmetric).
    """

    steps: int = 500
    learning_rate: float = 5e-3
    batch_size: int = 8
    init_word: str = "animal"
    num_vectors: int = 1
    templates: tuple[str, ...] = DEFAULT_TEMPLATES
    prompt_suffix: str = ", a 3d rendering"
    flip: bool = True

    def __post_init__(self):
        if self.steps < 0 or self.batch_size < 1 or self.num_vectors < 1:
            raise ValueError(f"InversionConfig: steps >= 0, batch_size >= 1 and num_vectors >= 1, got {self.steps}, "
                             f"{self.batch_size}, {self.num_vectors}")
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"InversionConfig: learning_rate must be a positive number, got {self.learning_rate}")
        if not self.templates or any(t.count("{}") != 1 for t in self.templates):
            raise ValueError(f"InversionConfig: every template needs exactly one '{{}}', got {self.templates}")


# --- reference images --------------------------------------------------------------------------------------------------


def load_reference_images(paths: Sequence[str | os.PathLike], *, resolution: int) -> Float[np.ndarray, "n r r 3"]:
    """(n, r, r, 3) float32 in [0, 1]: each PNG/JPEG (any format Pillow reads) composited onto white by its alpha
    channel (an image without one keeps its own, white, background), padded with white to a square, resized to
    ``resolution`` (Lanczos).

    Raises:
      ReferenceImageError: no paths, or a file that is missing, empty, not an image, truncated, of zero size or
        blank (white or transparent everywhere).
    """
    from PIL import Image, UnidentifiedImageError

    if isinstance(paths, (str, os.PathLike)) or not paths:
        raise ReferenceImageError("give at least one reference image")
    out = []
    for p in paths:
        path = Path(p)
        if path.is_dir():
            raise ReferenceImageError(f"{path}: is a folder, not an image file")
        if not path.is_file():
            raise ReferenceImageError(f"{path}: no such image file")
        if path.stat().st_size == 0:
            raise ReferenceImageError(f"{path}: the file is empty, not an image")
        try:
            with Image.open(path) as im:
                im.load()
                if im.width == 0 or im.height == 0:
                    raise ReferenceImageError(f"{path}: the image has zero size ({im.width}x{im.height})")
                rgba = im.convert("RGBA")
        except UnidentifiedImageError:
            raise ReferenceImageError(f"{path}: not an image Pillow can read (give a PNG or JPEG)") from None
        except (OSError, ValueError, SyntaxError) as err:  # truncated or corrupt data
            if isinstance(err, ReferenceImageError):
                raise
            raise ReferenceImageError(f"{path}: the image cannot be decoded ({err})") from None
        side = max(rgba.size)
        canvas = Image.new("RGBA", (side, side), (255, 255, 255, 255))
        canvas.alpha_composite(rgba, ((side - rgba.width) // 2, (side - rgba.height) // 2))
        flat = canvas.convert("RGB")
        if all(lo == 255 for lo, _ in flat.getextrema()):
            raise ReferenceImageError(f"{path}: the image is blank (every pixel white or transparent): give a picture "
                                      "of the concept")
        rgb = flat.resize((resolution, resolution), Image.Resampling.LANCZOS)
        out.append(np.asarray(rgb, np.float32) / 255.0)
    return np.stack(out)


def reference_clip_embedding(clip, images01: Float[Array, "n H W 3"]) -> Float[np.ndarray, "Dc"]:
    """(Dc,) the mean of the references' unit CLIP image embeddings (not renormalised)."""
    return np.asarray(jax.jit(clip_image_features)(clip, jnp.asarray(images01, jnp.float32)), np.float32).mean(0)


# --- the loss and its step ---------------------------------------------------------------------------------------------


class InversionBatch(NamedTuple):
    """One step's data: references ``x0`` (B, r, r, 3) in [-1, 1], their prompts' tokens ``ids``/``mask``/``slots``
    (B, L) and timesteps ``t`` (B,) and noise ``eps`` (B, r, r, 3)."""

    x0: Float[Array, "B r r 3"]
    ids: Int[Array, "B L"]
    mask: Int[Array, "B L"]
    slots: Int[Array, "B L"]
    t: Int[Array, "B"]
    eps: Float[Array, "B r r 3"]


def denoising_loss(table: Float[Array, "N D"], batch: InversionBatch, *, unet, t5, alphas_cumprod: Float[Array, "T"]
                   ) -> Float[Array, ""]:
    """The ε-MSE of the module docstring on one batch, the placeholder's embedding being ``table``; pure."""
    states = encode_with_concepts(t5, (batch.ids, batch.mask, batch.slots), table)
    a = alphas_cumprod[batch.t][:, None, None, None].astype(jnp.float32)
    x_t = jnp.sqrt(a) * batch.x0 + jnp.sqrt(1.0 - a) * batch.eps
    out = unet(x_t.astype(states.dtype), batch.t.astype(jnp.float32), states)[..., :3]
    return jnp.mean((out.astype(jnp.float32) - batch.eps) ** 2)


def draw_batch(key: Array, x0: Float[Array, "n r r 3"], tokens: tuple[Array, Array, Array], *, batch_size: int,
               num_timesteps: int, flip: bool) -> InversionBatch:
    """A step's :class:`InversionBatch` from ``key``: references and templates (``tokens``: (K, L) each) drawn
    uniformly, mirrored with probability 1/2 when ``flip``, ``t`` uniform in [0, T), ``ε`` standard normal; pure."""
    k_i, k_c, k_f, k_t, k_e = jax.random.split(key, 5)
    i = jax.random.randint(k_i, (batch_size,), 0, x0.shape[0])
    c = jax.random.randint(k_c, (batch_size,), 0, tokens[0].shape[0])
    x = x0[i]
    if flip:
        x = jnp.where(jax.random.bernoulli(k_f, 0.5, (batch_size,))[:, None, None, None], x[:, :, ::-1], x)
    ids, mask, slots = (a[c] for a in tokens)
    t = jax.random.randint(k_t, (batch_size,), 0, num_timesteps)
    return InversionBatch(x, ids, mask, slots, t, jax.random.normal(k_e, x.shape))


class InversionState(NamedTuple):
    """The optimisation's state: the vectors ``table`` (N, D) float32, Adam's state, the step."""

    table: Float[Array, "N D"]
    opt_state: Any
    step: Int[Array, ""]


def make_inversion_step(unet, t5, alphas_cumprod, x0, tokens, *, config: InversionConfig
                        ) -> tuple[optax.GradientTransformation, Callable]:
    """``(optimizer, step)``: ``step(state, key) -> (state, loss)`` is one jitted Adam step of :func:`denoising_loss`
    on a batch drawn by :func:`draw_batch`. The models and the references enter the compiled step as arguments, not
    as constants (an IF-XL's weights would otherwise be folded into the program)."""
    opt = optax.adam(config.learning_rate)
    T = int(alphas_cumprod.shape[0])

    @jax.jit
    def _step(models, data, state: InversionState, key: Array) -> tuple[InversionState, Array]:
        (u, t), (x, toks, abar) = models, data
        batch = draw_batch(key, x, toks, batch_size=config.batch_size, num_timesteps=T, flip=config.flip)
        loss, g = jax.value_and_grad(denoising_loss)(state.table, batch, unet=u, t5=t, alphas_cumprod=abar)
        updates, opt_state = opt.update(g, state.opt_state, state.table)
        return InversionState(optax.apply_updates(state.table, updates), opt_state, state.step + 1), loss

    models, data = (unet, t5), (x0, tuple(tokens), alphas_cumprod)
    return opt, lambda state, key: _step(models, data, state, key)


def template_tokens(t5, name: str, config: InversionConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids, mask, slots), each (K, L): the K templates with ``<name>`` and the prompt suffix, tokenised.

    Raises:
      ConceptError: a template whose placeholder the T5's context (L tokens) cuts off.
    """
    texts = [t.format(f"<{name}>") + config.prompt_suffix for t in config.templates]
    tokens = concept_tokens(t5.tokenizer, texts, {name: config.num_vectors})
    for text, slots in zip(texts, tokens.slots):
        if int((slots >= 0).sum()) != config.num_vectors:
            raise ConceptError(f"template {text!r} does not fit the text encoder's {slots.shape[0]} tokens: its placeholder "
                               "is cut off; give shorter templates")
    return tuple(tokens)


def invert(
    unet,
    schedule,
    t5,
    references: Float[np.ndarray, "n r r 3"],
    *,
    name: str,
    key: Array,
    config: InversionConfig = InversionConfig(),
    clip=None,
    clip_references: Float[np.ndarray, "n s s 3"] | None = None,
    on_step: Callable[[int, float], None] | None = None,
    info: dict[str, Any] | None = None,
) -> Concept:
    """Learn the concept ``<name>`` from ``references`` (module docstring).

    Args:
      unet, schedule: the diffusion prior (ε-prediction) and its :class:`NoiseSchedule`.
      t5: its ``T5Encoder`` with a tokenizer. references: (n, r, r, 3) in [0, 1] at the U-Net's size, on white.
      name: the placeholder's name. key: the PRNG key of every draw. config: steps, learning rate, init word...
      clip, clip_references: a CLIP and the references at its image size, in [0, 1]: the concept then keeps their mean
        unit image embedding (Stage I's target).
      on_step: called after each step with (steps done, loss).
      info: extra JSON values recorded in the concept's ``info``.

    Returns:
      the :class:`Concept`; its ``info`` has ``loss_first`` / ``loss_last`` (means over the first and last tenth of
      the steps) and the settings.

    Raises:
      ConceptError: a bad name, or an init word without tokens. ValueError: references of the wrong shape.
    """
    check_name(name)
    size = unet.config.sample_size
    size = int(size[0] if isinstance(size, tuple) else size)
    x = np.asarray(references, np.float32)
    if x.ndim != 4 or x.shape[1:] != (size, size, 3):
        raise ValueError(f"invert: references must be (n, {size}, {size}, 3), the U-Net's size, got {x.shape}")
    v0 = init_vector(t5, config.init_word)
    table = jnp.asarray(np.repeat(v0[None], config.num_vectors, 0))
    tokens = tuple(jnp.asarray(a) for a in template_tokens(t5, name, config))
    abar = jnp.asarray(schedule.alphas_cumprod, jnp.float32)
    opt, step = make_inversion_step(unet, t5, abar, jnp.asarray(x * 2.0 - 1.0), tokens, config=config)
    state = InversionState(table, opt.init(table), jnp.zeros((), jnp.int32))
    losses = []
    for i in range(config.steps):
        state, loss = step(state, jax.random.fold_in(key, i))
        losses.append(float(loss))
        if not np.isfinite(losses[-1]):
            raise FloatingPointError(f"invert: the loss is not finite at step {i + 1}; try a smaller learning rate")
        if on_step is not None:
            on_step(i + 1, losses[-1])
    tenth = max(1, config.steps // 10)
    doc = {"init_word": config.init_word, "steps": config.steps, "learning_rate": config.learning_rate,
           "batch_size": config.batch_size, "num_vectors": config.num_vectors, "templates": list(config.templates),
           "prompt_suffix": config.prompt_suffix, "flip": config.flip, "references": int(x.shape[0]),
           "loss_first": float(np.mean(losses[:tenth])) if losses else None,
           "loss_last": float(np.mean(losses[-tenth:])) if losses else None, **(info or {})}
    clip_image = clip_id = None
    if clip is not None:
        if clip_references is None:
            raise ValueError("invert: clip needs clip_references (the references at the CLIP's image size)")
        clip_image, clip_id = reference_clip_embedding(clip, clip_references), clip_identity(clip)
    return Concept(name=name, vectors=np.asarray(state.table, np.float32), text_encoder=text_encoder_identity(t5),
                   clip_image=clip_image, clip=clip_id, info=doc)

