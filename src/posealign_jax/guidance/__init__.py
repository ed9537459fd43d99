"""Guidance: the Stage I CLIP loss, diffusion noise schedules, SDS and pose-aligned SDS (DESIGN §7)."""

from ._clip_loss import clip_image_features, clip_loss, clip_text_features
from ._schedule import BETA_SCHEDULES, PREDICTION_TYPES, NoiseSchedule, limit_x0, load_schedule, schedule_from_config
from ._sds import SDSOutput, SDSReference, sample_timesteps, sds

__all__ = [
    "BETA_SCHEDULES",
    "PREDICTION_TYPES",
    "NoiseSchedule",
    "SDSOutput",
    "SDSReference",
    "clip_image_features",
    "clip_loss",
    "clip_text_features",
    "limit_x0",
    "load_schedule",
    "sample_timesteps",
    "schedule_from_config",
    "sds",
]
