"""The U-Net configuration: diffusers' ``UNet2DConditionModel`` ``config.json`` restricted to DeepFloyd-IF's blocks.

``UNetConfig.from_diffusers(d)`` reads a diffusers config dict with diffusers' defaults for absent keys and rejects,
naming the option, every value this port does not implement. ``to_diffusers()`` writes a dict that diffusers'
``UNet2DConditionModel.from_config`` builds into the same network.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

__all__ = ["UNetConfig", "DOWN_BLOCK_TYPES", "UP_BLOCK_TYPES", "MID_BLOCK_TYPES", "ACTIVATION_NAMES"]

DOWN_BLOCK_TYPES = ("ResnetDownsampleBlock2D", "SimpleCrossAttnDownBlock2D")
UP_BLOCK_TYPES = ("ResnetUpsampleBlock2D", "SimpleCrossAttnUpBlock2D")
MID_BLOCK_TYPES = ("UNetMidBlock2DSimpleCrossAttn",)
#: diffusers' ``get_activation`` names implemented here.
ACTIVATION_NAMES = ("silu", "swish", "gelu", "mish", "relu")

#: Options of this port that diffusers does not have, with their defaults (see ``UNetConfig.attention_positions``).
_EXTENSIONS: dict[str, Any] = {"attention_positions": False}

# diffusers 0.43 defaults of every UNet2DConditionModel.__init__ argument.
_DIFFUSERS_DEFAULTS: dict[str, Any] = {
    "sample_size": None,
    "in_channels": 4,
    "out_channels": 4,
    "center_input_sample": False,
    "flip_sin_to_cos": True,
    "freq_shift": 0,
    "down_block_types": ("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
    "mid_block_type": "UNetMidBlock2DCrossAttn",
    "up_block_types": ("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
    "only_cross_attention": False,
    "block_out_channels": (320, 640, 1280, 1280),
    "layers_per_block": 2,
    "downsample_padding": 1,
    "mid_block_scale_factor": 1,
    "dropout": 0.0,
    "act_fn": "silu",
    "norm_num_groups": 32,
    "norm_eps": 1e-5,
    "cross_attention_dim": 1280,
    "transformer_layers_per_block": 1,
    "reverse_transformer_layers_per_block": None,
    "encoder_hid_dim": None,
    "encoder_hid_dim_type": None,
    "attention_head_dim": 8,
    "num_attention_heads": None,
    "dual_cross_attention": False,
    "use_linear_projection": False,
    "class_embed_type": None,
    "addition_embed_type": None,
    "addition_time_embed_dim": None,
    "num_class_embeds": None,
    "upcast_attention": False,
    "resnet_time_scale_shift": "default",
    "resnet_skip_time_act": False,
    "resnet_out_scale_factor": 1.0,
    "time_embedding_type": "positional",
    "time_embedding_dim": None,
    "time_embedding_act_fn": None,
    "timestep_post_act": None,
    "time_cond_proj_dim": None,
    "conv_in_kernel": 3,
    "conv_out_kernel": 3,
    "projection_class_embeddings_input_dim": None,
    "attention_type": "default",
    "class_embeddings_concat": False,
    "mid_block_only_cross_attention": None,
    "cross_attention_norm": None,
    "addition_embed_type_num_heads": 64,
}

# Options that have no effect on IF's block types at inference (diffusers does not pass them to these blocks, or
# they only act with features rejected below): accepted with any value.
_NO_EFFECT = (
    "dropout",
    "downsample_padding",
    "upcast_attention",
    "use_linear_projection",
    "dual_cross_attention",
    "transformer_layers_per_block",
    "reverse_transformer_layers_per_block",
    "addition_time_embed_dim",
    "projection_class_embeddings_input_dim",
    "class_embeddings_concat",
)

# Options whose only supported value is the one given (the feature they switch on is not implemented).
_FIXED: dict[str, tuple[Any, ...]] = {
    "class_embed_type": (None,),
    "num_class_embeds": (None,),
    "num_attention_heads": (None,),
    "time_cond_proj_dim": (None,),
    "attention_type": ("default",),
    "time_embedding_type": ("positional",),
    "only_cross_attention": (False,),
    "mid_block_only_cross_attention": (None, False),
    "encoder_hid_dim_type": (None, "text_proj"),
    "addition_embed_type": (None, "text"),
    "cross_attention_norm": (None, "group_norm"),
    "resnet_time_scale_shift": ("default", "scale_shift"),
}


def _per_block(name: str, value: Any, n: int) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        return (value,) * n
    if isinstance(value, (list, tuple)) and len(value) == n and all(isinstance(v, int) for v in value):
        return tuple(value)
    raise ValueError(f"U-Net config option {name!r}={value!r}: expected an int or a list of {n} ints")


@dataclasses.dataclass(frozen=True)
class UNetConfig:
    """A validated IF-style ``UNet2DConditionModel`` configuration (hashable: it is the U-Net's static part)."""

    in_channels: int
    out_channels: int
    block_out_channels: tuple[int, ...]
    down_block_types: tuple[str, ...]
    up_block_types: tuple[str, ...]
    mid_block_type: str
    layers_per_block: tuple[int, ...]
    attention_head_dim: tuple[int, ...]
    cross_attention_dim: int
    encoder_hid_dim: int | None
    encoder_hid_dim_type: str | None
    addition_embed_type: str | None
    addition_embed_type_num_heads: int
    norm_num_groups: int
    norm_eps: float
    act_fn: str
    resnet_time_scale_shift: str
    resnet_skip_time_act: bool
    resnet_out_scale_factor: float
    mid_block_scale_factor: float
    flip_sin_to_cos: bool
    freq_shift: float
    time_embedding_dim: int | None
    time_embedding_act_fn: str | None
    timestep_post_act: str | None
    cross_attention_norm: str | None
    conv_in_kernel: int
    conv_out_kernel: int
    center_input_sample: bool
    sample_size: int | tuple[int, int] | None
    #: posealign extension, not a diffusers option (default off, absent from diffusers configs): the attention
    #: layers add a learned projection of a fixed 2-D sinusoidal position code to their image queries and keys
    #: (``to_q_pos`` / ``to_k_pos``, zero-initialised), so that attention — and reference sharing — can match
    #: positions as well as content. Used by the embedded tiny priors only.
    attention_positions: bool = False

    @property
    def num_levels(self) -> int:
        """Number of resolution levels (down blocks)."""
        return len(self.block_out_channels)

    @property
    def time_embed_dim(self) -> int:
        """Width of the timestep embedding fed to the resnets."""
        return self.time_embedding_dim or 4 * self.block_out_channels[0]

    @property
    def text_dim(self) -> int:
        """Width of the text states the U-Net takes (``encoder_hid_dim`` with a text projection)."""
        return self.encoder_hid_dim if self.encoder_hid_dim_type == "text_proj" else self.cross_attention_dim

    @property
    def downsampling_factor(self) -> int:
        """Input height and width must be multiples of this."""
        return 2 ** (self.num_levels - 1)

    @classmethod
    def from_diffusers(cls, config: Mapping[str, Any]) -> UNetConfig:
        """Parse a diffusers ``UNet2DConditionModel`` config dict; ValueError naming any unsupported option."""
        unknown = sorted(
            k for k in config if not k.startswith("_") and k not in _DIFFUSERS_DEFAULTS and k not in _EXTENSIONS
        )
        if unknown:
            raise ValueError(f"unknown U-Net config option(s) {', '.join(map(repr, unknown))}")
        if config.get("_class_name", "UNet2DConditionModel") != "UNet2DConditionModel":
            raise ValueError(f"U-Net config _class_name={config['_class_name']!r}: only UNet2DConditionModel is supported")
        c = {**_DIFFUSERS_DEFAULTS, **_EXTENSIONS, **{k: v for k, v in config.items() if not k.startswith("_")}}
        if not isinstance(c["attention_positions"], bool):
            raise ValueError(f"U-Net config option 'attention_positions'={c['attention_positions']!r}: expected a bool")
        for name, allowed in _FIXED.items():
            if c[name] not in allowed:
                raise ValueError(
                    f"unsupported U-Net config option {name!r}={c[name]!r} (this port supports "
                    f"{' or '.join(map(repr, allowed))})"
                )
        down, up = tuple(c["down_block_types"]), tuple(c["up_block_types"])
        for name, types, ok in (("down_block_types", down, DOWN_BLOCK_TYPES), ("up_block_types", up, UP_BLOCK_TYPES)):
            bad = [b for b in types if b not in ok]
            if bad:
                raise ValueError(f"unsupported U-Net config option {name!r}: block type(s) {bad} (supported: {list(ok)})")
        if c["mid_block_type"] not in MID_BLOCK_TYPES:
            raise ValueError(
                f"unsupported U-Net config option 'mid_block_type'={c['mid_block_type']!r} (supported: {list(MID_BLOCK_TYPES)})"
            )
        channels = tuple(c["block_out_channels"])
        n = len(channels)
        if len(down) != n or len(up) != n:
            raise ValueError(
                f"U-Net config: block_out_channels {channels}, down_block_types {down} and up_block_types {up} "
                "must have the same length"
            )
        for name in ("act_fn", "time_embedding_act_fn", "timestep_post_act"):
            if c[name] is not None and c[name] not in ACTIVATION_NAMES:
                raise ValueError(f"unsupported U-Net config option {name!r}={c[name]!r} (supported: {list(ACTIVATION_NAMES)})")
        if c["act_fn"] is None:
            raise ValueError("unsupported U-Net config option 'act_fn'=None")
        groups = c["norm_num_groups"]
        if groups is None:
            raise ValueError("unsupported U-Net config option 'norm_num_groups'=None (group norms are required)")
        bad = [ch for ch in channels if ch % groups]
        if bad:
            raise ValueError(f"U-Net config: block_out_channels {bad} not divisible by norm_num_groups={groups}")
        cross = c["cross_attention_dim"]
        if not isinstance(cross, int):
            raise ValueError(f"unsupported U-Net config option 'cross_attention_dim'={cross!r} (one int is supported)")
        hid, hid_type = c["encoder_hid_dim"], c["encoder_hid_dim_type"]
        if hid_type is None and hid is not None:
            hid_type = "text_proj"  # as diffusers does
        if hid_type is not None and hid is None:
            raise ValueError(f"U-Net config: encoder_hid_dim_type={hid_type!r} needs encoder_hid_dim")
        if c["cross_attention_norm"] == "group_norm" and cross % 32:
            raise ValueError(f"U-Net config: cross_attention_norm='group_norm' needs cross_attention_dim={cross} divisible by 32")
        if c["addition_embed_type"] == "text":
            pool_dim = hid if hid is not None else cross
            if pool_dim % c["addition_embed_type_num_heads"]:
                raise ValueError(
                    f"U-Net config: addition_embed_type_num_heads={c['addition_embed_type_num_heads']} does not divide "
                    f"the text width {pool_dim}"
                )
        head_dim = _per_block("attention_head_dim", c["attention_head_dim"], n)
        for i, (ch, d) in enumerate(zip(channels, head_dim)):
            if ch // d < 1:
                raise ValueError(f"U-Net config: attention_head_dim={d} exceeds block_out_channels[{i}]={ch}")
        for name in ("conv_in_kernel", "conv_out_kernel"):
            if c[name] % 2 != 1:
                raise ValueError(f"unsupported U-Net config option {name!r}={c[name]!r} (odd kernel sizes only)")
        sample = c["sample_size"]
        return cls(
            in_channels=int(c["in_channels"]),
            out_channels=int(c["out_channels"]),
            block_out_channels=channels,
            down_block_types=down,
            up_block_types=up,
            mid_block_type=c["mid_block_type"],
            layers_per_block=_per_block("layers_per_block", c["layers_per_block"], n),
            attention_head_dim=head_dim,
            cross_attention_dim=cross,
            encoder_hid_dim=hid,
            encoder_hid_dim_type=hid_type,
            addition_embed_type=c["addition_embed_type"],
            addition_embed_type_num_heads=int(c["addition_embed_type_num_heads"]),
            norm_num_groups=int(groups),
            norm_eps=float(c["norm_eps"]),
            act_fn=c["act_fn"],
            resnet_time_scale_shift=c["resnet_time_scale_shift"],
            resnet_skip_time_act=bool(c["resnet_skip_time_act"]),
            resnet_out_scale_factor=float(c["resnet_out_scale_factor"]),
            mid_block_scale_factor=float(c["mid_block_scale_factor"]),
            flip_sin_to_cos=bool(c["flip_sin_to_cos"]),
            freq_shift=float(c["freq_shift"]),
            time_embedding_dim=c["time_embedding_dim"],
            time_embedding_act_fn=c["time_embedding_act_fn"],
            timestep_post_act=c["timestep_post_act"],
            cross_attention_norm=c["cross_attention_norm"],
            conv_in_kernel=int(c["conv_in_kernel"]),
            conv_out_kernel=int(c["conv_out_kernel"]),
            center_input_sample=bool(c["center_input_sample"]),
            sample_size=tuple(sample) if isinstance(sample, (list, tuple)) else sample,
            attention_positions=c["attention_positions"],
        )

    def to_diffusers(self) -> dict[str, Any]:
        """A diffusers ``config.json`` dict describing this network."""
        d: dict[str, Any] = {"_class_name": "UNet2DConditionModel"}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            d[f.name] = list(v) if isinstance(v, tuple) else v
        d["mid_block_only_cross_attention"] = None
        d["only_cross_attention"] = False
        if not self.attention_positions:  # a diffusers config stays exactly a diffusers config
            del d["attention_positions"]
        return d
