"""posealign_jax.models"""

# CLIP, T5 encoder, tokenizers and the checkpoint reader (see _clip.py, _t5.py, _tokenizers.py, _checkpoint.py).
from ._checkpoint import CheckpointError, check_state_dict, read_config, read_state_dict
from ._clip import CLIP, CLIPConfig, CLIPTextConfig, CLIPVisionConfig, clip_from_config, load_clip, save_clip
from ._t5 import T5Config, T5Encoder, load_t5, save_t5, t5_from_config
from ._tokenizers import CLIPTokenizer, T5Tokenizer

# LPIPS (AlexNet / VGG-16 trunk) for the evaluation, from user-supplied weights (see _lpips.py).
from ._lpips import LPIPS, LPIPSWeightsError, load_lpips, lpips_distance

# IF U-Net with reference-shared attention (see _unet.py, _unet_blocks.py, _unet_config.py, _attention.py).
from ._attention import Reference, Sharing
from ._unet import (
    UNet,
    UNetConfig,
    load_unet,
    save_unet,
    unet_from_config,
    unet_from_state_dict,
    unet_param_shapes,
    unet_state_dict,
)

__all__ = [
    "CheckpointError",
    "check_state_dict",
    "read_config",
    "read_state_dict",
    "CLIP",
    "CLIPConfig",
    "CLIPTextConfig",
    "CLIPVisionConfig",
    "clip_from_config",
    "load_clip",
    "save_clip",
    "T5Config",
    "T5Encoder",
    "load_t5",
    "save_t5",
    "t5_from_config",
    "CLIPTokenizer",
    "T5Tokenizer",
    "LPIPS",
    "LPIPSWeightsError",
    "load_lpips",
    "lpips_distance",
    "Reference",
    "Sharing",
    "UNet",
    "UNetConfig",
    "load_unet",
    "save_unet",
    "unet_from_config",
    "unet_from_state_dict",
    "unet_param_shapes",
    "unet_state_dict",
]
