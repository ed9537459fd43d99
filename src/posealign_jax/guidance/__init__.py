"""Guidance: the Stage I CLIP loss, diffusion noise schedules, SDS and pose-aligned SDS (DESIGN §7).

Public names, grouped:

- CLIP loss (``_clip_loss.py``): ``clip_loss``, ``clip_image_features``, ``clip_text_features``.
- Noise schedules (``_schedule.py``): ``NoiseSchedule``, ``load_schedule``, ``schedule_from_config``, ``limit_x0``,
  ``BETA_SCHEDULES``, ``PREDICTION_TYPES``.
- SDS and pose-aligned SDS (``_sds.py``): ``sds``, ``sample_timesteps``, ``SDSOutput``, ``SDSReference``.
"""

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
