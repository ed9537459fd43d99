"""The Stage I CLIP loss (paper) and TextDeformer's directional term.

With ``e(x) = E_img(x) / ‖E_img(x)‖`` the normalised image embedding of a view and ``u`` that of the prompt,

    L_cos = mean_views (1 − cos(e(x), u))                                     (paper, Stage I)
    L_dir = mean_views (1 − cos(e(x) − e(x_src), u − u_base))                  (TextDeformer's directional term)
    L     = L_cos + directional_weight · L_dir

``x_src`` is the source mesh rendered from the same camera (and background), ``u_base`` the base prompt's
embedding. For a blend of K prompts ``u_k`` with weights ``w_k`` the loss is ``Σ_k w_k L(u_k)``. Renders enter in [0, 1] (NHWC) and go through CLIP's differentiable preprocessing.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from .._types import Array, Float

#: Added to norms before dividing (a blank render must not give NaN gradients).
NORM_EPS = 1e-6


def _normalize(v: Float[Array, "... D"]) -> Float[Array, "... D"]:
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True) + NORM_EPS**2)


def _cosine(a: Float[Array, "N D"], b: Float[Array, "N D"]) -> Float[Array, "N"]:
    return jnp.sum(_normalize(a) * _normalize(b), axis=-1)


def clip_image_features(clip, images01: Float[Array, "N H W 3"]) -> Float[Array, "N D"]:
    """(N, D) normalised CLIP image embeddings of renders in [0, 1] (differentiable preprocessing)."""
    return _normalize(clip.encode_image(clip.preprocess(images01)))


def clip_text_features(clip, texts: Sequence[str]) -> Float[Array, "N D"]:
    """(N, D) normalised CLIP text embeddings (host-side tokenisation; needs the CLIP's tokenizer)."""
    if isinstance(texts, str):
        raise ValueError("clip_text_features: texts must be a sequence of strings, not one string")
    ids = np.asarray(clip.tokenize(list(texts)))
    return _normalize(clip.encode_text(ids))


def clip_loss(
    clip,
    images01: Float[Array, "N H W 3"],
    text: Float[Array, "D"] | Float[Array, "K D"],
    *,
    text_weights: Float[Array, "K"] | None = None,
    source_images01: Float[Array, "N H W 3"] | None = None,
    base_text: Float[Array, "D"] | None = None,
    directional_weight: float = 0.0,
) -> Float[Array, ""]:
    """``L_cos + directional_weight · L_dir`` (module docstring) of N views against one prompt embedding.

    Args:
      clip: a :class:`~posealign_jax.models.CLIP`.
      images01: (N, H, W, 3) renders in [0, 1]. text: (D,) the prompt's CLIP text embedding; for a blend (K, D),
        with ``text_weights`` (K,) its weights (summing to 1).
      source_images01: (N, H, W, 3) the source rendered from the same cameras (directional term only).
      base_text: (D,) the base prompt's embedding (directional term only).
      directional_weight: weight of TextDeformer's directional term; 0 turns it off.

    Raises:
      ValueError: bad shapes, or a directional weight without the source renders and base prompt.
    """
    if images01.ndim != 4 or images01.shape[-1] != 3:
        raise ValueError(f"clip_loss: images01 must be (N, H, W, 3), got {images01.shape}")
    if text.ndim not in (1, 2) or (text.ndim == 2) != (text_weights is not None):
        raise ValueError(f"clip_loss: text must be one (D,) embedding, or (K, D) with text_weights (K,); got {text.shape}"
                         f" and text_weights {None if text_weights is None else text_weights.shape}")
    if text.ndim == 2 and text_weights.shape != text.shape[:1]:
        raise ValueError(f"clip_loss: text_weights must be ({text.shape[0]},), got {text_weights.shape}")
    src = None
    if directional_weight:
        if source_images01 is None or base_text is None:
            raise ValueError("clip_loss: directional_weight > 0 needs source_images01 and base_text")
        if source_images01.shape != images01.shape:
            raise ValueError(f"clip_loss: source_images01 {source_images01.shape} must match images01 {images01.shape}")
    feats = clip_image_features(clip, images01)
    if directional_weight:
        src = clip_image_features(clip, source_images01)

    def one(u):
        loss = jnp.mean(1.0 - _cosine(feats, jnp.broadcast_to(u, feats.shape)))
        if directional_weight:
            d_text = jnp.broadcast_to(_normalize(u) - _normalize(base_text), feats.shape)
            loss = loss + directional_weight * jnp.mean(1.0 - _cosine(feats - src, d_text))
        return loss

    if text.ndim == 1:
        return one(text)
    return jnp.sum(text_weights.astype(feats.dtype) * jnp.stack([one(u) for u in text]))
