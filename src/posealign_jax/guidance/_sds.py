"""Score distillation sampling (SDS) and the paper's pose-aligned SDS (DESIGN §7).

For N rendered views ``x`` (N, H, W, C) in the model's pixel range ([-1, 1] for IF), one integer timestep per
view ``t ~ U{⌊t_lo·T⌋, …, ⌊t_hi·T⌋}`` (``T`` training timesteps; ``t_range = (0.02, 0.98)``) and noise ``ε``:

    x_t = √ᾱ_t x + √(1 − ᾱ_t) ε
    ε̂   = ε_u + s (ε_c − ε_u)                     classifier-free guidance, scale s
    ∇   = w(t) (ε̂ − ε),   w(t) = 1 − ᾱ_t
    L   = ½ ‖x − sg(x − ∇)‖²                      so that ∂L/∂x = ∇ exactly (evaluated without the rounding of x − ∇)

The U-Net sees only stopped values (its parameters and inputs are wrapped in ``stop_gradient``): no gradient
flows through it, and the backward pass never touches it. IF's U-Net predicts ``2C`` channels (ε and its
variance interpolation); the first ``C`` are ε. A ``v_prediction`` model's output is converted to ε.

**Blended SDS** (MeshUp's blended score distillation): with K prompts ``cond_k`` and weights ``w_k`` (summing to 1),
``ε_c = Σ_k w_k ε(x_t, cond_k)``, one U-Net pass per prompt and one shared unconditional pass.

**Pose-aligned SDS** (paper Eq. 8): the source mesh rendered from the same cameras, ``x0``, is noised with the
*same* ε to the reference timestep ``t_ref = ⌊ratio · t⌋`` (ratio ½):

    x0_ref = √ᾱ_{t_ref} x0 + √(1 − ᾱ_{t_ref}) ε

and every attention layer of the U-Net shares with it (``UNet(..., reference=...)``). Each CFG half has its own
reference: the conditional half shares with ``x0_ref`` under the reference prompt's states, the unconditional half
with ``x0_ref`` under the unconditional states. With ``Sharing(log_bias=-inf)`` the result equals plain SDS.

**A reference guidance scale** (ours; ``SDSReference.scale = r``). In the paper's form both CFG halves share with the
reference, so ``ε_c − ε_u`` largely cancels what the reference changes, and only the text's direction is multiplied
by s. With a scale r the reference gets a guidance direction of its own, over the prompt alone:

    ε̂ = ε_u + s (ε_c − ε_u) + r (ε_c,ref − ε_c)

where ``ε_u`` and ``ε_c`` are the plain (unshared) predictions and ``ε_c,ref`` the conditional one shared with the
reference. For one prompt it runs as many images through the U-Net as the paper's form, four per view (the target
unconditional, conditional, and conditional with the reference, and the reference once, against the target and the
reference twice each); a blend of K prompts runs 3K + 1 against 2K + 2. r = 0 is plain SDS.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .._types import Array, Float, Int
from ..models import Reference, Sharing
from ._schedule import NoiseSchedule


@partial(jax.tree_util.register_dataclass, data_fields=["x0", "cond", "uncond"], meta_fields=["ratio", "scale"])
@dataclasses.dataclass(frozen=True)
class SDSReference:
    """The reference branch of pose-aligned SDS (a pytree; ``ratio`` is static).

    Attributes:
      x0: (N, H, W, C) the source rendered from the same cameras, in the model's pixel range.
      cond: (L, D) text states the conditional half's reference is run with (the prompt, or a base prompt); (K, L, D)
        for a blend, one per prompt of ``sds``'s ``cond``.
      uncond: (L, D) text states of the unconditional half's reference (the negative / empty prompt).
      ratio: reference timestep ``t_ref = ⌊ratio · t⌋``; ½ in the paper, 1 for the "reference at t" ablation.
      scale: None (the paper's form: both CFG halves share with the reference) or the reference guidance scale r
        (a finite number >= 0; see the module docstring). ``uncond`` is then unused, since the unconditional
        half runs without the reference.
    """

    x0: Float[Array, "N H W C"]
    cond: Float[Array, "L D"] | Float[Array, "K L D"]
    uncond: Float[Array, "L D"]
    ratio: float = 0.5
    scale: float | None = None

    def __post_init__(self):
        if not 0.0 <= float(self.ratio) <= 1.0:
            raise ValueError(f"SDSReference: ratio must lie in [0, 1], got {self.ratio}")
        if self.scale is not None and not (math.isfinite(float(self.scale)) and float(self.scale) >= 0.0):
            raise ValueError(f"SDSReference: scale must be None or a finite number >= 0, got {self.scale}")


class SDSOutput(NamedTuple):
    """What :func:`sds` returns: the loss and, for logging and tests, its ingredients."""

    loss: Float[Array, ""]
    grad: Float[Array, "N H W C"]
    t: Int[Array, "N"]
    t_ref: Int[Array, "N"]
    noise: Float[Array, "N H W C"]
    eps_hat: Float[Array, "N H W C"]


def sample_timesteps(key, n: int, *, num_train_timesteps: int, t_range: tuple[float, float] = (0.02, 0.98)) -> Int[Array, "n"]:
    """(n,) int32 timesteps uniform on ``{⌊t_lo·T⌋, …, ⌊t_hi·T⌋}`` (clipped to ``T − 1``)."""
    lo, hi = t_range
    if not 0.0 <= lo <= hi <= 1.0:
        raise ValueError(f"t_range must satisfy 0 <= lo <= hi <= 1, got {t_range}")
    T = num_train_timesteps
    t_lo, t_hi = int(lo * T), min(int(hi * T), T - 1)
    return jax.random.randint(key, (n,), t_lo, t_hi + 1, dtype=jnp.int32)


def _eps_from_output(out: Float[Array, "B H W K"], x_t: Float[Array, "B H W C"], abar: Float[Array, "B"], prediction_type: str):
    C = x_t.shape[-1]
    if out.shape[-1] not in (C, 2 * C):
        raise ValueError(f"sds: the U-Net returned {out.shape[-1]} channels; expected {C} (ε) or {2 * C} (ε and variance)")
    pred = out[..., :C]
    if prediction_type == "epsilon":
        return pred
    # v = √ᾱ ε − √(1−ᾱ) x0  ⇒  ε = √ᾱ v + √(1−ᾱ) x_t
    a = abar[:, None, None, None]
    return jnp.sqrt(a) * pred + jnp.sqrt(1.0 - a) * x_t


def sds(
    unet: Any,
    schedule: NoiseSchedule,
    x: Float[Array, "N H W C"],
    *,
    key: Array,
    cond: Float[Array, "L D"] | Float[Array, "K L D"],
    uncond: Float[Array, "L D"],
    cond_weights: Float[Array, "K"] | None = None,
    guidance_scale: float = 100.0,
    t_range: tuple[float, float] = (0.02, 0.98),
    reference: SDSReference | None = None,
    sharing: Sharing = Sharing(),
) -> SDSOutput:
    """SDS (``reference=None``) or pose-aligned SDS of N views ``x`` (see the module docstring for the maths).

    Args:
      unet: an ε-predictor called as ``unet(x, t, text_states, *, reference=None, sharing=...)`` — a
        :class:`~posealign_jax.models.UNet` or any pytree callable with that signature.
      schedule: the model's :class:`NoiseSchedule`.
      x: (N, H, W, C) renders in the model's pixel range. key: PRNG key (timesteps and noise).
      cond, uncond: (L, D) text states of the prompt and of the unconditional (empty/negative) prompt; for a blend,
        ``cond`` is (K, L, D) and ``cond_weights`` (K,) its weights (summing to 1; zeros allowed).
      guidance_scale: CFG scale s. t_range: fractions of T bounding the timesteps.
      reference: the pose-aligned branch, or None for plain SDS. sharing: the U-Net's sharing options.

    Returns:
      :class:`SDSOutput` with ``loss = ½‖x − sg(x − ∇)‖²`` (summed over views and pixels; ``∂loss/∂x = ∇``).
    """
    if x.ndim != 4:
        raise ValueError(f"sds: x must be (N, H, W, C), got {x.shape}")
    blended = cond.ndim == 3
    if uncond.ndim != 2 or cond.shape[-2:] != uncond.shape or cond.ndim not in (2, 3):
        raise ValueError(f"sds: cond must be (L, D) or (K, L, D) and uncond (L, D) of the same (L, D), got {cond.shape} and {uncond.shape}")
    if blended != (cond_weights is not None) or (blended and cond_weights.shape != cond.shape[:1]):
        raise ValueError(f"sds: a (K, L, D) cond needs cond_weights of shape (K,), a (L, D) one none; got cond {cond.shape}, "
                         f"cond_weights {None if cond_weights is None else cond_weights.shape}")
    conds = cond if blended else cond[None]
    K = conds.shape[0]
    N = x.shape[0]
    k_t, k_eps = jax.random.split(key)
    t = sample_timesteps(k_t, N, num_train_timesteps=schedule.num_train_timesteps, t_range=t_range)
    noise = jax.random.normal(k_eps, x.shape, x.dtype)
    abar_all = schedule.alphas_cumprod.astype(x.dtype)
    abar = abar_all[t]
    sg = jax.lax.stop_gradient
    x_t = sg(jnp.sqrt(abar)[:, None, None, None] * x + jnp.sqrt(1.0 - abar)[:, None, None, None] * noise)
    frozen = sg(unet)
    L, D = uncond.shape

    def per_view(states):  # (K + 1, L, D) -> ((K + 1) N, L, D): the batch is prompt-major, N views each
        return jnp.broadcast_to(states[:, None], (K + 1, N, L, D)).reshape((K + 1) * N, L, D)

    texts = per_view(jnp.concatenate([conds, uncond[None]]))
    xs = jnp.concatenate([x_t] * (K + 1))
    t2 = jnp.concatenate([t] * (K + 1)).astype(jnp.float32)
    if reference is None:
        t_ref = t
        out = frozen(xs, t2, sg(texts))
    else:
        if reference.x0.shape != x.shape:
            raise ValueError(f"sds: reference.x0 {reference.x0.shape} must match x {x.shape}")
        if reference.cond.shape != cond.shape or reference.uncond.shape != uncond.shape:
            raise ValueError(f"sds: reference text states must be {cond.shape} and {uncond.shape}, got "
                             f"{reference.cond.shape}, {reference.uncond.shape}")
        t_ref = jnp.floor(reference.ratio * t.astype(jnp.float32)).astype(jnp.int32)
        abar_ref = abar_all[t_ref][:, None, None, None]
        x0_ref = jnp.sqrt(abar_ref) * reference.x0 + jnp.sqrt(1.0 - abar_ref) * noise
        ref_conds = reference.cond if blended else reference.cond[None]
        if reference.scale is None:
            ref_texts = per_view(jnp.concatenate([ref_conds, reference.uncond[None]]))
            ref = Reference(
                x=sg(jnp.concatenate([x0_ref] * (K + 1))), t=jnp.concatenate([t_ref] * (K + 1)).astype(jnp.float32),
                text_states=sg(ref_texts),
            )
            out = frozen(xs, t2, sg(texts), reference=ref, sharing=sharing)
        else:
            # the plain predictions of every prompt and of the unconditional prompt, then the prompts' shared ones
            out = frozen(xs, t2, sg(texts))
            ref = Reference(
                x=sg(jnp.concatenate([x0_ref] * K)), t=jnp.concatenate([t_ref] * K).astype(jnp.float32),
                text_states=sg(jnp.broadcast_to(ref_conds[:, None], (K, N, L, D)).reshape(K * N, L, D)),
            )
            out_ref = frozen(xs[: K * N], t2[: K * N], sg(texts[: K * N]), reference=ref, sharing=sharing)
            out = jnp.concatenate([out, out_ref])
    out = sg(jnp.asarray(out, x.dtype))
    M = K + 1 if reference is None or reference.scale is None else 2 * K + 1
    eps = _eps_from_output(out, jnp.concatenate([xs, xs[: (M - K - 1) * N]]), jnp.concatenate([abar] * M), schedule.prediction_type)
    eps = eps.reshape(M, N, *eps.shape[1:])
    eps_u = eps[K]

    def combine(e):  # (K, N, H, W, C) -> the blend's (N, H, W, C)
        return jnp.tensordot(sg(cond_weights).astype(eps.dtype), e, axes=1) if blended else e[0]

    eps_c = combine(eps[:K])
    eps_hat = eps_u + guidance_scale * (eps_c - eps_u)
    if M > K + 1:
        eps_hat = eps_hat + reference.scale * (combine(eps[K + 1:]) - eps_c)
    grad = (1.0 - abar)[:, None, None, None] * (eps_hat - noise)
    # ½‖x − sg(x − ∇)‖² written as ⟨sg(∇), x − sg(x)⟩ + ½‖sg(∇)‖²: the same value and, in floating point too,
    # the gradient ∇ exactly (x − (x − ∇) would round).
    g = sg(grad)
    loss = jnp.sum(g * (x - sg(x))) + 0.5 * jnp.sum(g * g)
    return SDSOutput(loss=loss, grad=grad, t=t, t_ref=t_ref, noise=noise, eps_hat=eps_hat)
