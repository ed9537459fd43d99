"""Models: Flax ports of the networks a run uses, loading the same files as their PyTorch references.

Public names, grouped:

- Checkpoints (``_checkpoint.py``): ``read_config``, ``read_state_dict``, ``check_state_dict``, ``read_safetensors``,
  ``write_safetensors``, ``CheckpointError``.
- CLIP (``_clip.py``, transformers' ``CLIPModel`` layout): ``CLIP``, ``CLIPConfig``, ``CLIPTextConfig``,
  ``CLIPVisionConfig``, ``clip_from_config``, ``clip_config_from_dict``, ``clip_params_from_state_dict``, ``load_clip``,
  ``save_clip``.
- T5 encoder (``_t5.py``, transformers' ``T5EncoderModel``): ``T5Config``, ``t5_config_from_dict``, ``T5Encoder``, ``T5EncoderModule``,
  ``t5_from_config``, ``load_t5``, ``save_t5``.
- Tokenizers (``_tokenizers.py``): ``CLIPTokenizer``, ``T5Tokenizer``, ``load_clip_tokenizer``, ``load_t5_tokenizer``,
  ``clip_normalizer_and_pre_tokenizer``.
- LPIPS (``_lpips.py``, AlexNet / VGG-16 trunk, from user-supplied weights): ``LPIPS``, ``LPIPSWeightsError``,
  ``LPIPS_MIN_SIZE``, ``load_lpips``, ``lpips_distance``.
- Abstract models for planning (parameters as ``jax.ShapeDtypeStruct``, no weights): ``abstract_unet``,
  ``abstract_t5``, ``abstract_clip``.
- IF U-Net with reference-shared attention (``_unet.py``, ``_unet_blocks.py``, ``_unet_config.py``, ``_attention.py``):
  ``UNet``, ``UNetConfig``, ``Reference``, ``Sharing``, ``unet_from_config``, ``unet_from_state_dict``,
  ``unet_param_shapes``, ``unet_state_dict``, ``load_unet``, ``save_unet``, ``with_attention_positions`` (the
  project's extension for the tiny priors: position-aware attention).
- The U-Net's 3×3 convolution by Winograd F(2,3) tiles (``_conv.py``; benchmarks and probes time them):
  ``WinogradPlan``, ``winograd_plan``, ``banded_plan``, ``winograd_conv3x3``, ``winograd_input_tiles``,
  ``winograd_output_tiles``, ``WINOGRAD_GG``, ``winograd_plan_rule`` (swaps the plan rule within a block).
"""

from ._attention import Reference, Sharing
from ._checkpoint import CheckpointError, check_state_dict, read_config, read_safetensors, read_state_dict, write_safetensors
from ._clip import CLIP, CLIPConfig, abstract_clip, CLIPTextConfig, CLIPVisionConfig, clip_config_from_dict, clip_from_config, load_clip, save_clip
from ._clip import _params_from_state_dict as clip_params_from_state_dict
from ._conv import _GG as WINOGRAD_GG
from ._conv import WinogradPlan, banded_plan, winograd_conv3x3, winograd_plan
from ._conv import plan_rule as winograd_plan_rule
from ._conv import _input_tiles as winograd_input_tiles
from ._conv import _output_tiles as winograd_output_tiles
from ._lpips import LPIPS, LPIPSWeightsError, load_lpips, lpips_distance
from ._lpips import MIN_SIZE as LPIPS_MIN_SIZE
from ._t5 import T5Config, abstract_t5, t5_config_from_dict, T5Encoder, T5EncoderModule, load_t5, save_t5, t5_from_config
from ._tokenizers import CLIPTokenizer, T5Tokenizer, clip_normalizer_and_pre_tokenizer, load_clip_tokenizer, load_t5_tokenizer
from ._unet import (
    UNet,
    UNetConfig,
    abstract_unet,
    load_unet,
    save_unet,
    unet_from_config,
    unet_from_state_dict,
    unet_param_shapes,
    unet_state_dict,
    with_attention_positions,
)

__all__ = [
    # checkpoints
    "CheckpointError", "check_state_dict", "read_config", "read_safetensors", "read_state_dict", "write_safetensors",
    # CLIP
    "CLIP", "CLIPConfig", "CLIPTextConfig", "CLIPVisionConfig", "clip_config_from_dict", "clip_from_config",
    "clip_params_from_state_dict", "load_clip", "save_clip",
    # T5
    "T5Config", "T5Encoder", "T5EncoderModule", "load_t5", "save_t5", "t5_config_from_dict", "t5_from_config",
    # tokenizers
    "CLIPTokenizer", "T5Tokenizer", "clip_normalizer_and_pre_tokenizer", "load_clip_tokenizer", "load_t5_tokenizer",
    # LPIPS
    "LPIPS", "LPIPSWeightsError", "LPIPS_MIN_SIZE", "load_lpips", "lpips_distance",
    # abstract models (parameters as ShapeDtypeStructs: planning without weights)
    "abstract_clip", "abstract_t5", "abstract_unet",
    # U-Net
    "Reference", "Sharing", "UNet", "UNetConfig", "load_unet", "save_unet", "unet_from_config", "unet_from_state_dict",
    "unet_param_shapes", "unet_state_dict", "with_attention_positions",
    # Winograd convolution
    "WINOGRAD_GG", "WinogradPlan", "banded_plan", "winograd_conv3x3", "winograd_input_tiles", "winograd_output_tiles",
    "winograd_plan", "winograd_plan_rule",
]
