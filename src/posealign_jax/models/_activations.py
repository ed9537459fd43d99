"""Activation functions under transformers' ``ACT2FN`` names, for the CLIP and T5 ports."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

__all__ = ["ACTIVATIONS", "activation", "gelu_erf"]


def gelu_erf(x: jax.Array) -> jax.Array:
    """torch's exact ``gelu``, ``x·(1 + erf(x/√2))/2``.

    Written out with ``lax.erf`` because ``jax.nn.gelu(approximate=False)`` takes a slower erfc path: on XLA:CPU
    this is ~3× faster (1.5 vs 4.7 ms on 2×64²×256 float32, max. difference to torch 1.4e-6).
    """
    half = jnp.asarray(0.5, x.dtype)
    return half * x * (1 + jax.lax.erf(x * jnp.asarray(0.7071067811865476, x.dtype)))


def _quick_gelu(x: jax.Array) -> jax.Array:
    """CLIP's ``x·σ(1.702 x)``."""
    return x * jax.nn.sigmoid(1.702 * x)


ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "quick_gelu": _quick_gelu,
    "gelu": gelu_erf,
    "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu_fast": lambda x: jax.nn.gelu(x, approximate=True),
    "relu": jax.nn.relu,
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
    "tanh": jnp.tanh,
}


def activation(name: str) -> Callable[[jax.Array], jax.Array]:
    """The activation called ``name`` in transformers; KeyError for names this port does not implement."""
    return ACTIVATIONS[name]
