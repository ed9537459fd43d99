"""Blended prompts: ``"0.7 a giraffe + 0.3 a pig"`` is one prompt slot whose guidance mixes its components.

A prompt is a **blend** when it splits at ``" + "`` (a plus sign with white space on both sides) into two or more
parts and one of them starts with a number; then every part must be ``WEIGHT TEXT``. The weights must be finite
and non-negative, with a positive sum, and are normalised to sum to 1. Any other prompt is plain text, one component
of weight 1 (``"a giraffe + a pig"`` and ``"2 giraffes"`` are plain).

What the weights do (MeshUp's blended score distillation): Stage II's conditional noise prediction is
``Σ_k w_k ε(x_t, text_k)`` (one U-Net pass per component, the unconditional pass shared), and Stage I's CLIP loss is
``Σ_k w_k L(text_k)``; the CLIP score of a blend is the same weighted mean of its components' scores.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import NamedTuple

_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf(?:inity)?)"
_PART = re.compile(rf"^\s*({_NUMBER})(?:\s+(.*?))?\s*$", re.IGNORECASE | re.DOTALL)
_SPLIT = re.compile(r"\s\+\s")


class BlendError(ValueError):
    """A prompt that is written as a blend but whose weights or texts are bad (the message says which part)."""


class Blend(NamedTuple):
    """A prompt's components: ``texts[k]`` with weight ``weights[k]`` (normalised to sum 1; a plain prompt: one)."""

    weights: tuple[float, ...]
    texts: tuple[str, ...]


def is_blend(prompt: str) -> bool:
    """Whether ``prompt`` is written as a blend (see the module docstring); its weights may still be bad."""
    parts = _SPLIT.split(prompt)
    return len(parts) >= 2 and any(_PART.match(q) is not None for q in parts)


def parse_prompt(prompt: str) -> Blend:
    """The :class:`Blend` a prompt names (a plain prompt: ``Blend((1.0,), (prompt,))``).

    Raises:
      BlendError: a blend part without a weight or without text, a negative or non-finite weight, or weights that sum to 0.
    """
    if not is_blend(prompt):
        return Blend((1.0,), (prompt,))
    weights, texts = [], []
    for part in _SPLIT.split(prompt):
        m = _PART.match(part)
        if m is None:
            raise BlendError(f"blend {prompt!r}: part {part.strip()!r} has no weight; write every part as 'WEIGHT TEXT', "
                             "e.g. '0.7 a giraffe + 0.3 a pig'")
        w, text = float(m.group(1)), (m.group(2) or "").strip()
        if not math.isfinite(w):
            raise BlendError(f"blend {prompt!r}: weight {m.group(1)!r} is not a finite number")
        if w < 0:
            raise BlendError(f"blend {prompt!r}: weight {m.group(1)} of {text!r} is negative; weights must be >= 0")
        if not text:
            raise BlendError(f"blend {prompt!r}: weight {m.group(1)} has no text after it")
        weights.append(w)
        texts.append(text)
    total = sum(weights)
    if total <= 0:
        raise BlendError(f"blend {prompt!r}: the weights sum to 0; give at least one positive weight")
    return Blend(tuple(w / total for w in weights), tuple(texts))


def blend_table(prompts: Sequence[str]) -> tuple[tuple[tuple[str, ...], ...], tuple[tuple[float, ...], ...]]:
    """Every prompt's components padded to the longest blend: ``(texts[p][k], weights[p][k])``, K columns each.

    A prompt with fewer components is padded with its first text at weight 0 (so every prompt slot has the same
    shape in the vmap; a padded component costs U-Net passes but contributes nothing).
    """
    blends = [parse_prompt(p) for p in prompts]
    K = max(len(b.texts) for b in blends)
    texts = tuple(b.texts + (b.texts[0],) * (K - len(b.texts)) for b in blends)
    weights = tuple(b.weights + (0.0,) * (K - len(b.weights)) for b in blends)
    return texts, weights
