"""Noise schedules of discrete-time diffusion models, read from a diffusers ``scheduler_config.json``.

Only what score distillation needs is kept: the cumulative products ``ᾱ_t = Π_{s≤t} (1 − β_s)`` for the
``T = num_train_timesteps`` training timesteps ``t = 0 … T−1`` (diffusers' indexing), and the model's
``prediction_type`` (``"epsilon"`` for DeepFloyd-IF). The betas follow diffusers' ``DDPMScheduler`` /
``DDIMScheduler`` exactly (same float32 rounding): ``linear``, ``scaled_linear``, ``squaredcos_cap_v2``
(the GLIDE cosine schedule, IF's), ``sigmoid`` or ``trained_betas``, optionally rescaled to zero terminal SNR.
The predicted-x₀ limits of diffusers' samplers (``clip_sample`` / ``clip_sample_range`` and IF's dynamic
``thresholding`` with ``dynamic_thresholding_ratio`` / ``sample_max_value``) are kept for the samplers
(:func:`limit_x0`); they do not enter SDS. Other sampling options (``timestep_spacing``, …) are ignored.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2", "sigmoid")
PREDICTION_TYPES = ("epsilon", "v_prediction")
#: Scheduler classes whose ``alphas_cumprod`` this module reproduces.
SCHEDULER_CLASSES = ("DDPMScheduler", "DDIMScheduler")


@partial(jax.tree_util.register_dataclass, data_fields=["alphas_cumprod"],
         meta_fields=["prediction_type", "variance_type", "clip_sample", "clip_sample_range", "thresholding",
                      "dynamic_thresholding_ratio", "sample_max_value"])
@dataclasses.dataclass(frozen=True)
class NoiseSchedule:
    """A discrete diffusion schedule (a pytree; every field but ``alphas_cumprod`` is static).

    Attributes:
      alphas_cumprod: (T,) float32 ``ᾱ_t`` for ``t = 0 … T−1``.
      prediction_type: what the model predicts, ``"epsilon"`` or ``"v_prediction"``.
      variance_type: diffusers' ``variance_type`` (``"learned_range"`` for IF: the U-Net outputs ε and a
        variance interpolation, 2 × the image channels).
      clip_sample, clip_sample_range, thresholding, dynamic_thresholding_ratio, sample_max_value: how a
        sampler limits its predicted x₀ (diffusers' options and defaults; see :func:`limit_x0`).
    """

    alphas_cumprod: Float[Array, "T"]
    prediction_type: str = "epsilon"
    variance_type: str = "fixed_small"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    thresholding: bool = False
    dynamic_thresholding_ratio: float = 0.995
    sample_max_value: float = 1.0

    @property
    def num_train_timesteps(self) -> int:
        return int(self.alphas_cumprod.shape[0])


def _linspace32(lo: float, hi: float, n: int) -> np.ndarray:
    """float32 ``torch.linspace``: start + i·step, with the second half counted back from the end."""
    i = np.arange(n, dtype=np.float32)
    step = np.float32((np.float32(hi) - np.float32(lo)) / np.float32(max(n - 1, 1)))
    half = n // 2
    out = np.where(i < half, np.float32(lo) + step * i, np.float32(hi) - step * (np.float32(n - 1) - i))
    return out.astype(np.float32)


def _cosine_betas(n: int, max_beta: float = 0.999) -> np.ndarray:
    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    return np.array([min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), max_beta) for i in range(n)], np.float32)


def _zero_terminal_snr(betas: np.ndarray) -> np.ndarray:
    """Rescale betas so that ``ᾱ_{T−1} = 0`` while keeping ``ᾱ_0`` (Lin et al. 2024, Algorithm 1)."""
    sqrt_ab = np.sqrt(np.cumprod(1.0 - betas, dtype=np.float32))
    first, last = sqrt_ab[0], sqrt_ab[-1]
    sqrt_ab = (sqrt_ab - last) * (first / (first - last))
    ab = sqrt_ab**2
    alphas = np.concatenate([ab[:1], ab[1:] / ab[:-1]])
    return (1.0 - alphas).astype(np.float32)


def schedule_from_config(config: Mapping[str, Any], *, where: str = "scheduler config") -> NoiseSchedule:
    """A :class:`NoiseSchedule` from a diffusers scheduler config dict (ValueError naming a bad option)."""
    cls = config.get("_class_name", "DDPMScheduler")
    if cls not in SCHEDULER_CLASSES:
        raise ValueError(f"{where}: _class_name={cls!r} is not supported (supported: {', '.join(SCHEDULER_CLASSES)})")
    n = config.get("num_train_timesteps", 1000)
    if not isinstance(n, int) or isinstance(n, bool) or n < 2:
        raise ValueError(f"{where}: num_train_timesteps must be an integer >= 2, got {n!r}")
    beta_start = float(config.get("beta_start", 0.0001))
    beta_end = float(config.get("beta_end", 0.02))
    trained = config.get("trained_betas")
    schedule = config.get("beta_schedule", "linear")
    if trained is not None:
        betas = np.asarray(trained, np.float32)
        if betas.shape != (n,):
            raise ValueError(f"{where}: trained_betas has shape {betas.shape}, expected ({n},)")
    elif schedule == "linear":
        betas = _linspace32(beta_start, beta_end, n)
    elif schedule == "scaled_linear":
        betas = _linspace32(beta_start**0.5, beta_end**0.5, n) ** 2
    elif schedule == "squaredcos_cap_v2":
        betas = _cosine_betas(n)
    elif schedule == "sigmoid":
        s = 1.0 / (1.0 + np.exp(-_linspace32(-6.0, 6.0, n).astype(np.float32)))
        betas = (s * np.float32(beta_end - beta_start) + np.float32(beta_start)).astype(np.float32)
    else:
        raise ValueError(f"{where}: beta_schedule={schedule!r} is not supported (supported: {', '.join(BETA_SCHEDULES)})")
    if config.get("rescale_betas_zero_snr", False):
        betas = _zero_terminal_snr(betas)
    if not (np.all(np.isfinite(betas)) and np.all(betas >= 0) and np.all(betas <= 1)):
        raise ValueError(f"{where}: betas must lie in [0, 1]")
    prediction = config.get("prediction_type", "epsilon")
    if prediction not in PREDICTION_TYPES:
        raise ValueError(f"{where}: prediction_type={prediction!r} is not supported (supported: {', '.join(PREDICTION_TYPES)})")
    alphas_cumprod = np.cumprod(np.float32(1.0) - betas, dtype=np.float32)
    limits = {}
    for name, default, kind in (("clip_sample", True, bool), ("clip_sample_range", 1.0, float), ("thresholding", False, bool),
                                ("dynamic_thresholding_ratio", 0.995, float), ("sample_max_value", 1.0, float)):
        value = config.get(name, default)
        if kind is bool and not isinstance(value, bool):
            raise ValueError(f"{where}: {name} must be true or false, got {value!r}")
        if kind is float and (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)):
            raise ValueError(f"{where}: {name} must be a finite number, got {value!r}")
        limits[name] = kind(value)
    if not 0.0 < limits["dynamic_thresholding_ratio"] <= 1.0:
        raise ValueError(f"{where}: dynamic_thresholding_ratio must lie in (0, 1], got {limits['dynamic_thresholding_ratio']!r}")
    if limits["sample_max_value"] < 1.0 or limits["clip_sample_range"] <= 0.0:
        raise ValueError(f"{where}: sample_max_value must be >= 1 and clip_sample_range > 0")
    return NoiseSchedule(
        alphas_cumprod=jnp.asarray(alphas_cumprod),
        prediction_type=prediction,
        variance_type=str(config.get("variance_type", "fixed_small")),
        **limits,
    )


def limit_x0(schedule: NoiseSchedule, x0: Float[Array, "n H W C"]) -> Float[Array, "n H W C"]:
    """A sampler's predicted x₀ limited as diffusers' schedulers do: dynamic thresholding when ``thresholding``
    (per image, ``s = clip(quantile(|x₀|, ratio), 1, sample_max_value)``, ``x₀ ← clip(x₀, −s, s) / s``, as
    DeepFloyd-IF's stage-I scheduler does), else clipping to ``±clip_sample_range`` when ``clip_sample``."""
    if schedule.thresholding:
        flat = jnp.abs(x0.astype(jnp.float32)).reshape(x0.shape[0], -1)
        s = jnp.clip(jnp.quantile(flat, schedule.dynamic_thresholding_ratio, axis=1), 1.0, schedule.sample_max_value)
        s = s.reshape((-1,) + (1,) * (x0.ndim - 1)).astype(x0.dtype)
        return jnp.clip(x0, -s, s) / s
    if schedule.clip_sample:
        return jnp.clip(x0, -schedule.clip_sample_range, schedule.clip_sample_range)
    return x0


def load_schedule(path: str | os.PathLike) -> NoiseSchedule:
    """Read ``scheduler_config.json`` from a file, a scheduler folder, or a pipeline root with ``scheduler/``."""
    path = Path(path)
    candidates = [path] if path.suffix == ".json" else [path / "scheduler_config.json", path / "scheduler" / "scheduler_config.json"]
    for file in candidates:
        if file.is_file():
            try:
                config = json.loads(file.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
                raise ValueError(f"{file}: not a readable JSON scheduler config ({err})") from None
            if not isinstance(config, dict):
                raise ValueError(f"{file}: expected a JSON object")
            return schedule_from_config(config, where=str(file))
    raise ValueError(f"{path}: no scheduler_config.json found (looked at {', '.join(map(str, candidates))})")
