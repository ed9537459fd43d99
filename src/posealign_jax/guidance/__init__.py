"""Guidance: the Stage I CLIP loss, diffusion noise schedules, SDS and pose-aligned SDS (DESIGN §7).

Public names, grouped:

- CLIP loss (``_clip_loss.py``): ``clip_loss``, ``clip_image_features``, ``clip_text_features``.
- Noise schedules (``_schedule.py``): ``NoiseSchedule``, ``load_schedule``, ``schedule_from_config``, ``limit_x0``,
  ``BETA_SCHEDULES``, ``PREDICTION_TYPES``.
- SDS and pose-aligned SDS (``_sds.py``): ``sds``, ``sample_timesteps``, ``SDSOutput``, ``SDSReference``.
- Concepts, ``<name>`` in a prompt (``_concepts.py``): ``Concept``, ``ConceptError``, ``ConceptPriorError``,
  ``load_concept``, ``save_concept``, ``check_concept``, ``check_name``, ``placeholders``, ``text_encoder_identity``,
  ``clip_identity``, ``clip_target``, ``ConceptTokens``, ``concept_tokens``, ``concept_table``, ``concept_embeds``,
  ``encode_with_concepts``, ``encode_texts``, ``init_vector``, ``token_count``.
- Textual inversion (``_inversion.py``): ``invert``, ``InversionConfig``, ``DEFAULT_TEMPLATES``,
  ``load_reference_images``, ``ReferenceImageError``, ``reference_clip_embedding``, ``denoising_loss``,
  ``InversionBatch``, ``InversionState``, ``draw_batch``, ``make_inversion_step``, ``template_tokens``.
"""

from ._clip_loss import clip_image_features, clip_loss, clip_text_features
from ._concepts import (
    Concept,
    ConceptError,
    ConceptPriorError,
    ConceptTokens,
    check_concept,
    check_name,
    clip_identity,
    clip_target,
    concept_embeds,
    concept_table,
    concept_tokens,
    encode_texts,
    encode_with_concepts,
    init_vector,
    load_concept,
    placeholders,
    save_concept,
    text_encoder_identity,
    token_count,
)
from ._inversion import (
    DEFAULT_TEMPLATES,
    InversionBatch,
    InversionConfig,
    InversionState,
    ReferenceImageError,
    denoising_loss,
    draw_batch,
    invert,
    load_reference_images,
    make_inversion_step,
    reference_clip_embedding,
    template_tokens,
)
from ._schedule import BETA_SCHEDULES, PREDICTION_TYPES, NoiseSchedule, limit_x0, load_schedule, schedule_from_config
from ._sds import SDSOutput, SDSReference, sample_timesteps, sds

__all__ = [
    # concepts and textual inversion
    "Concept", "ConceptError", "ConceptPriorError", "ConceptTokens", "DEFAULT_TEMPLATES", "InversionBatch",
    "InversionConfig", "InversionState", "ReferenceImageError", "check_concept", "check_name", "clip_identity", "clip_target",
    "concept_embeds", "concept_table", "concept_tokens", "denoising_loss", "draw_batch", "encode_texts",
    "encode_with_concepts", "init_vector", "invert", "load_concept", "load_reference_images", "make_inversion_step",
    "placeholders", "reference_clip_embedding", "save_concept", "template_tokens", "text_encoder_identity",
    "token_count",
    # CLIP loss, schedules, SDS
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
