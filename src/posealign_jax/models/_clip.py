"""CLIP (ViT image tower + causal text tower + projections) in transformers' ``CLIPModel`` layout, Flax linen.

Parameters live in a Flax tree whose paths mirror the PyTorch names (``text_model/encoder/layers/0/self_attn/
q_proj/kernel`` ↔ ``text_model.encoder.layers.0.self_attn.q_proj.weight``); this is also the layout of the
``flax_model.msgpack`` files transformers 4 wrote, so those load through the same name mapping.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from posealign_jax._types import Array, Float, Int

from ._activations import ACTIVATIONS, activation
from ._checkpoint import CheckpointError, check_state_dict, read_config, read_state_dict, validate_dtype, write_safetensors
from ._init import init_params
from ._tokenizers import CLIPTokenizer, load_clip_tokenizer

__all__ = [
    "abstract_clip",
    "CLIP",
    "CLIPConfig",
    "CLIPTextConfig",
    "CLIPVisionConfig",
    "CLIP_MEAN",
    "CLIP_STD",
    "clip_config_from_dict",
    "clip_from_config",
    "clip_state_dict",
    "clip_state_dict_shapes",
    "load_clip",
    "save_clip",
]

#: CLIP's image normalisation (openai's preprocessor_config.json).
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
#: Buffers older CLIP checkpoints store but the model does not own.
TOLERATED = ("*.position_ids",)


@dataclasses.dataclass(frozen=True)
class CLIPTextConfig:
    """The text tower's hyper-parameters (transformers' ``CLIPTextConfig`` names and defaults)."""

    vocab_size: int = 49408
    hidden_size: int = 512
    intermediate_size: int = 2048
    num_hidden_layers: int = 12
    num_attention_heads: int = 8
    max_position_embeddings: int = 77
    hidden_act: str = "quick_gelu"
    layer_norm_eps: float = 1e-5
    pad_token_id: int = 1
    bos_token_id: int = 49406
    eos_token_id: int = 49407
    initializer_range: float = 0.02
    initializer_factor: float = 1.0


@dataclasses.dataclass(frozen=True)
class CLIPVisionConfig:
    """The ViT's hyper-parameters (transformers' ``CLIPVisionConfig`` names and defaults, ViT-B/32)."""

    hidden_size: int = 768
    intermediate_size: int = 3072
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    num_channels: int = 3
    image_size: int = 224
    patch_size: int = 32
    hidden_act: str = "quick_gelu"
    layer_norm_eps: float = 1e-5
    initializer_range: float = 0.02
    initializer_factor: float = 1.0


@dataclasses.dataclass(frozen=True)
class CLIPConfig:
    """A whole CLIP model: both towers, the projection width and the initial logit scale."""

    text: CLIPTextConfig = CLIPTextConfig()
    vision: CLIPVisionConfig = CLIPVisionConfig()
    projection_dim: int = 512
    logit_scale_init_value: float = 2.6592
    initializer_factor: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        """The transformers ``config.json`` contents for this configuration."""
        text = dataclasses.asdict(self.text)
        vision = dataclasses.asdict(self.vision)
        text["projection_dim"] = vision["projection_dim"] = self.projection_dim
        return {
            "architectures": ["CLIPModel"],
            "model_type": "clip",
            "projection_dim": self.projection_dim,
            "logit_scale_init_value": self.logit_scale_init_value,
            "initializer_factor": self.initializer_factor,
            "text_config": {"model_type": "clip_text_model", **text},
            "vision_config": {"model_type": "clip_vision_model", **vision},
        }


def _fields(cls: type, raw: Mapping[str, Any]) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in raw.items() if k in names and v is not None}


def _check_common(cfg: CLIPTextConfig | CLIPVisionConfig, where: str) -> None:
    if cfg.hidden_act not in ACTIVATIONS:
        raise CheckpointError(
            f"{where}: hidden_act={cfg.hidden_act!r} is not supported (supported: {', '.join(sorted(ACTIVATIONS))})"
        )
    if cfg.hidden_size % cfg.num_attention_heads:
        raise CheckpointError(
            f"{where}: hidden_size={cfg.hidden_size} is not divisible by num_attention_heads={cfg.num_attention_heads}"
        )


def clip_config_from_dict(raw: Mapping[str, Any], *, where: str = "CLIP config") -> CLIPConfig:
    """Parse a transformers CLIP ``config.json`` dict; CheckpointError naming any option this port does not support."""
    model_type = raw.get("model_type", "clip")
    if model_type != "clip":
        raise CheckpointError(f"{where}: model_type={model_type!r} is not supported (expected 'clip', a CLIPModel)")
    text_raw = dict(raw.get("text_config") or {})
    vision_raw = dict(raw.get("vision_config") or {})
    eos = text_raw.get("eos_token_id", CLIPTextConfig.eos_token_id)
    if not isinstance(eos, int):
        raise CheckpointError(f"{where}: text_config.eos_token_id={eos!r} is not supported (expected one integer)")
    image_size = vision_raw.get("image_size", CLIPVisionConfig.image_size)
    patch_size = vision_raw.get("patch_size", CLIPVisionConfig.patch_size)
    for key, value in (("image_size", image_size), ("patch_size", patch_size)):
        if isinstance(value, (list, tuple)):
            if len(value) != 2 or value[0] != value[1]:
                raise CheckpointError(f"{where}: vision_config.{key}={value!r} is not supported (square only)")
            vision_raw[key] = int(value[0])
    text = CLIPTextConfig(**_fields(CLIPTextConfig, text_raw))
    vision = CLIPVisionConfig(**_fields(CLIPVisionConfig, vision_raw))
    _check_common(text, f"{where}: text_config")
    _check_common(vision, f"{where}: vision_config")
    if vision.image_size % vision.patch_size:
        raise CheckpointError(
            f"{where}: vision_config.image_size={vision.image_size} is not a multiple of patch_size={vision.patch_size}"
        )
    return CLIPConfig(
        text=text,
        vision=vision,
        projection_dim=int(raw.get("projection_dim", CLIPConfig.projection_dim)),
        logit_scale_init_value=float(raw.get("logit_scale_init_value", CLIPConfig.logit_scale_init_value)),
        initializer_factor=float(raw.get("initializer_factor", 1.0)),
    )


# ---------------------------------------------------------------------------------------------------------------------
# Flax modules (names mirror transformers' CLIP submodules)


def _normal(std: float) -> Any:
    return nn.initializers.normal(stddev=std)


class _Attention(nn.Module):
    """Multi-head self-attention with q/k/v/out projections and an additive bias."""

    hidden: int
    heads: int
    layers: int
    factor: float

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"], bias: Float[Array, "B 1 L L"] | None) -> Float[Array, "B L D"]:
        in_std = self.hidden**-0.5 * (2 * self.layers) ** -0.5 * self.factor
        out_std = self.hidden**-0.5 * self.factor
        B, L, _ = x.shape
        hd = self.hidden // self.heads
        q = nn.Dense(self.hidden, kernel_init=_normal(in_std), name="q_proj")(x).reshape(B, L, self.heads, hd)
        k = nn.Dense(self.hidden, kernel_init=_normal(in_std), name="k_proj")(x).reshape(B, L, self.heads, hd)
        v = nn.Dense(self.hidden, kernel_init=_normal(in_std), name="v_proj")(x).reshape(B, L, self.heads, hd)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) * (hd**-0.5)
        if bias is not None:
            logits = logits + bias
        weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(q.dtype)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(B, L, self.hidden)
        return nn.Dense(self.hidden, kernel_init=_normal(out_std), name="out_proj")(out)


class _EncoderLayer(nn.Module):
    """Pre-norm transformer block: x + attn(LN₁ x), then x + MLP(LN₂ x)."""

    cfg: CLIPTextConfig | CLIPVisionConfig

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"], bias: Float[Array, "B 1 L L"] | None) -> Float[Array, "B L D"]:
        c = self.cfg
        f = c.initializer_factor
        h = nn.LayerNorm(epsilon=c.layer_norm_eps, name="layer_norm1")(x)
        x = x + _Attention(c.hidden_size, c.num_attention_heads, c.num_hidden_layers, f, name="self_attn")(h, bias)
        h = nn.LayerNorm(epsilon=c.layer_norm_eps, name="layer_norm2")(x)
        fc1_std = (2 * c.hidden_size) ** -0.5 * f
        fc2_std = c.hidden_size**-0.5 * (2 * c.num_hidden_layers) ** -0.5 * f
        mlp = _MLP(c.intermediate_size, c.hidden_size, c.hidden_act, fc1_std, fc2_std, name="mlp")
        return x + mlp(h)


class _MLP(nn.Module):
    """fc2(act(fc1 x))."""

    inner: int
    hidden: int
    act: str
    fc1_std: float
    fc2_std: float

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"]) -> Float[Array, "B L D"]:
        x = nn.Dense(self.inner, kernel_init=_normal(self.fc1_std), name="fc1")(x)
        return nn.Dense(self.hidden, kernel_init=_normal(self.fc2_std), name="fc2")(activation(self.act)(x))


class _Layers(nn.Module):
    """The stack of encoder layers, children named ``0 … n−1``."""

    cfg: CLIPTextConfig | CLIPVisionConfig

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"], bias: Float[Array, "B 1 L L"] | None) -> Float[Array, "B L D"]:
        for i in range(self.cfg.num_hidden_layers):
            x = _EncoderLayer(self.cfg, name=str(i))(x, bias)
        return x


class _Encoder(nn.Module):
    """transformers' ``CLIPEncoder`` (one level of nesting, for the names)."""

    cfg: CLIPTextConfig | CLIPVisionConfig

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"], bias: Float[Array, "B 1 L L"] | None) -> Float[Array, "B L D"]:
        return _Layers(self.cfg, name="layers")(x, bias)


class _TextEmbeddings(nn.Module):
    """Token plus learned absolute position embeddings."""

    cfg: CLIPTextConfig

    @nn.compact
    def __call__(self, ids: Int[Array, "B L"]) -> Float[Array, "B L D"]:
        c = self.cfg
        std = 0.02 * c.initializer_factor
        tok = nn.Embed(c.vocab_size, c.hidden_size, embedding_init=_normal(std), name="token_embedding")
        pos = nn.Embed(c.max_position_embeddings, c.hidden_size, embedding_init=_normal(std), name="position_embedding")
        return tok(ids) + pos(jnp.arange(ids.shape[-1]))[None]


class _TextTransformer(nn.Module):
    """Causal text transformer; returns the final-norm state at each sequence's end-of-text token."""

    cfg: CLIPTextConfig

    @nn.compact
    def __call__(self, ids: Int[Array, "B L"], mask: Int[Array, "B L"] | None) -> Float[Array, "B D"]:
        c = self.cfg
        B, L = ids.shape
        if L > c.max_position_embeddings:
            raise ValueError(f"CLIP text: sequence length {L} exceeds max_position_embeddings={c.max_position_embeddings}")
        x = _TextEmbeddings(c, name="embeddings")(ids)
        allowed = jnp.tril(jnp.ones((L, L), dtype=bool))[None, None]
        if mask is not None:
            allowed = allowed & (mask[:, None, None, :] > 0)
        bias = jnp.where(allowed, 0.0, jnp.finfo(x.dtype).min).astype(x.dtype)
        x = _Encoder(c, name="encoder")(x, bias)
        x = nn.LayerNorm(epsilon=c.layer_norm_eps, name="final_layer_norm")(x)
        if c.eos_token_id == 2:  # configs older than transformers#24773: the end token has the largest id
            pos = jnp.argmax(ids, axis=-1)
        else:
            pos = jnp.argmax((ids == c.eos_token_id).astype(jnp.int32), axis=-1)
        return x[jnp.arange(B), pos]


class _VisionEmbeddings(nn.Module):
    """Patchify by a strided convolution, prepend the class token, add learned positions."""

    cfg: CLIPVisionConfig

    @nn.compact
    def __call__(self, pixels: Float[Array, "B H W C"]) -> Float[Array, "B N D"]:
        c = self.cfg
        f = c.initializer_factor
        cls = self.param("class_embedding", _normal(c.hidden_size**-0.5 * f), (c.hidden_size,))
        patches = nn.Conv(
            c.hidden_size,
            kernel_size=(c.patch_size, c.patch_size),
            strides=(c.patch_size, c.patch_size),
            padding="VALID",
            use_bias=False,
            kernel_init=_normal(c.initializer_range * f),
            name="patch_embedding",
        )(pixels)
        B, gh, gw, D = patches.shape
        x = jnp.concatenate([jnp.broadcast_to(cls.astype(patches.dtype), (B, 1, D)), patches.reshape(B, gh * gw, D)], 1)
        n = (c.image_size // c.patch_size) ** 2 + 1
        pos = nn.Embed(n, c.hidden_size, embedding_init=_normal(c.initializer_range * f), name="position_embedding")
        return x + pos(jnp.arange(n))[None]


class _VisionTransformer(nn.Module):
    """ViT: embeddings → pre-norm → encoder → post-norm of the class token."""

    cfg: CLIPVisionConfig

    @nn.compact
    def __call__(self, pixels: Float[Array, "B H W C"]) -> Float[Array, "B D"]:
        c = self.cfg
        if pixels.shape[1:] != (c.image_size, c.image_size, c.num_channels):
            raise ValueError(
                f"CLIP vision: expected pixels (B, {c.image_size}, {c.image_size}, {c.num_channels}) NHWC, "
                f"got {pixels.shape}; use clip.preprocess(images01) first"
            )
        x = _VisionEmbeddings(c, name="embeddings")(pixels)
        x = nn.LayerNorm(epsilon=c.layer_norm_eps, name="pre_layrnorm")(x)
        x = _Encoder(c, name="encoder")(x, None)
        return nn.LayerNorm(epsilon=c.layer_norm_eps, name="post_layernorm")(x[:, 0])


class CLIPModule(nn.Module):
    """transformers' ``CLIPModel`` as a linen module; ``encode_image``/``encode_text`` give unnormalised projections."""

    config: CLIPConfig

    def setup(self) -> None:
        c = self.config
        f = c.initializer_factor
        self.text_model = _TextTransformer(c.text)
        self.vision_model = _VisionTransformer(c.vision)
        self.visual_projection = nn.Dense(
            c.projection_dim, use_bias=False, kernel_init=_normal(c.vision.hidden_size**-0.5 * f)
        )
        self.text_projection = nn.Dense(c.projection_dim, use_bias=False, kernel_init=_normal(c.text.hidden_size**-0.5 * f))
        self.logit_scale = self.param("logit_scale", nn.initializers.constant(c.logit_scale_init_value), ())

    def encode_image(self, pixels: Float[Array, "B H W C"]) -> Float[Array, "B P"]:
        """Projected image features (transformers' ``get_image_features``)."""
        return self.visual_projection(self.vision_model(pixels))

    def encode_text(self, ids: Int[Array, "B L"], mask: Int[Array, "B L"] | None = None) -> Float[Array, "B P"]:
        """Projected text features (transformers' ``get_text_features``)."""
        return self.text_projection(self.text_model(ids, mask))

    def __call__(self, ids: Int[Array, "B L"], pixels: Float[Array, "B H W C"]) -> tuple[Array, Array, Array]:
        """Both encodings and the logit scale (used to create every parameter at init)."""
        return self.encode_text(ids), self.encode_image(pixels), self.logit_scale


# ---------------------------------------------------------------------------------------------------------------------
# The frozen pytree users hold


@struct.dataclass
class CLIP:
    """A CLIP model: parameters (pytree leaves) + configuration, tokenizer and normalisation (static)."""

    params: Any
    config: CLIPConfig = struct.field(pytree_node=False)
    tokenizer: CLIPTokenizer | None = struct.field(pytree_node=False, default=None)
    image_mean: tuple[float, ...] = struct.field(pytree_node=False, default=CLIP_MEAN)
    image_std: tuple[float, ...] = struct.field(pytree_node=False, default=CLIP_STD)

    @property
    def module(self) -> CLIPModule:
        """The linen module these parameters belong to."""
        return CLIPModule(self.config)

    @property
    def logit_scale(self) -> Float[Array, ""]:
        """The learned log temperature (``exp`` of it scales cosine similarities)."""
        return self.params["logit_scale"]

    def encode_image(self, pixels: Float[Array, "B H W C"]) -> Float[Array, "B P"]:
        """Image embeddings (unnormalised) of preprocessed NHWC pixels of the model's size."""
        return self.module.apply({"params": self.params}, pixels, method=CLIPModule.encode_image)

    def encode_text(self, ids: Int[Array, "B L"], *, mask: Int[Array, "B L"] | None = None) -> Float[Array, "B P"]:
        """Text embeddings (unnormalised) of token ids from ``tokenize``; ``mask`` optionally hides padding."""
        return self.module.apply({"params": self.params}, jnp.asarray(ids), mask, method=CLIPModule.encode_text)

    def tokenize(self, texts: Sequence[str]) -> np.ndarray:
        """Host-side token ids ``(B, max_length)`` int32, as transformers' ``CLIPTokenizer`` pads and truncates."""
        if self.tokenizer is None:
            raise ValueError("this CLIP has no tokenizer (load it from a snapshot with vocab.json and merges.txt)")
        return self.tokenizer(texts)

    def preprocess(self, images01: Float[Array, "B H W C"], *, antialias: bool = True) -> Float[Array, "B S S C"]:
        """Differentiable CLIP preprocessing of NHWC images in [0, 1]: resize, centre crop, normalise.

        The shorter side is resized to the model's image size with Keys bicubic (a = −0.5, the filter of PIL's
        BICUBIC that ``CLIPImageProcessor`` uses; with ``antialias`` its support widens when downscaling, as PIL's
        does), the longer side is centre-cropped, then ``(x − mean) / std``. Images already of the model's size
        are only normalised.
        """
        return clip_preprocess(
            images01, size=self.config.vision.image_size, mean=self.image_mean, std=self.image_std, antialias=antialias
        )


def clip_preprocess(
    images01: Float[Array, "B H W C"],
    *,
    size: int,
    mean: Sequence[float] = CLIP_MEAN,
    std: Sequence[float] = CLIP_STD,
    antialias: bool = True,
) -> Float[Array, "B S S C"]:
    """Resize the shorter side to ``size`` (bicubic), centre-crop to ``size × size``, normalise by mean/std."""
    images01 = jnp.asarray(images01)
    if images01.ndim != 4 or images01.shape[-1] != len(mean):
        raise ValueError(f"preprocess expects NHWC images with {len(mean)} channels, got shape {images01.shape}")
    B, H, W, C = images01.shape
    short, long = (H, W) if H <= W else (W, H)
    new_long = int(size * long / short)
    nh, nw = (size, new_long) if H <= W else (new_long, size)
    x = images01
    if (nh, nw) != (H, W):
        x = jax.image.resize(x, (B, nh, nw, C), method="cubic", antialias=antialias)
    top, left = (nh - size) // 2, (nw - size) // 2
    x = x[:, top : top + size, left : left + size]
    m = jnp.asarray(mean, dtype=x.dtype)
    s = jnp.asarray(std, dtype=x.dtype)
    return (x - m) / s


# ---------------------------------------------------------------------------------------------------------------------
# Names: Flax tree ↔ PyTorch state dict


def _torch_name(path: tuple[str, ...]) -> str:
    leaf = {"kernel": "weight", "scale": "weight", "embedding": "weight"}.get(path[-1], path[-1])
    return ".".join((*path[:-1], leaf))


def _to_torch(path: tuple[str, ...], value: np.ndarray) -> np.ndarray:
    if path[-1] == "kernel":
        return value.transpose(3, 2, 0, 1) if value.ndim == 4 else value.T
    return value


def _from_torch(path: tuple[str, ...], value: np.ndarray) -> np.ndarray:
    if path[-1] == "kernel":
        return value.transpose(2, 3, 1, 0) if value.ndim == 4 else value.T
    return value


def _torch_shape(path: tuple[str, ...], shape: tuple[int, ...]) -> tuple[int, ...]:
    if path[-1] == "kernel":
        return (shape[3], shape[2], shape[0], shape[1]) if len(shape) == 4 else tuple(reversed(shape))
    return tuple(shape)


def flax_tree_to_torch(flat: Mapping[tuple[str, ...], np.ndarray]) -> dict[str, np.ndarray]:
    """Map a flattened Flax CLIP tree (ours or transformers' ``flax_model.msgpack``) to PyTorch names."""
    out = {}
    for path, value in flat.items():
        if path and path[0] == "params":
            path = path[1:]
        out[_torch_name(path)] = _to_torch(path, np.asarray(value))
    return out


def _abstract_params(config: CLIPConfig) -> Any:
    c = config
    ids = jax.ShapeDtypeStruct((1, c.text.max_position_embeddings), jnp.int32)
    pix = jax.ShapeDtypeStruct((1, c.vision.image_size, c.vision.image_size, c.vision.num_channels), jnp.float32)
    return jax.eval_shape(lambda k, i, p: CLIPModule(c).init(k, i, p)["params"], jax.random.key(0), ids, pix)


def abstract_clip(config: CLIPConfig | Mapping[str, Any], *, dtype: Any = jnp.float32) -> CLIP:
    """A ``CLIP`` whose parameters are ``jax.ShapeDtypeStruct`` s of ``dtype`` (planning; no weights)."""
    config = config if isinstance(config, CLIPConfig) else clip_config_from_dict(config)
    dt = validate_dtype(dtype)
    return CLIP(jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, dt), _abstract_params(config)), config)


def _flat(tree: Any) -> dict[tuple[str, ...], Any]:
    return {tuple(getattr(k, "key", str(k)) for k in path): leaf for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def clip_state_dict_shapes(config: CLIPConfig) -> dict[str, jax.ShapeDtypeStruct]:
    """The PyTorch state-dict names and shapes of ``CLIPModel`` for ``config``, built abstractly (no weights)."""
    return {
        _torch_name(p): jax.ShapeDtypeStruct(_torch_shape(p, leaf.shape), leaf.dtype)
        for p, leaf in _flat(_abstract_params(config)).items()
    }


def clip_state_dict(clip: CLIP) -> dict[str, np.ndarray]:
    """The model's parameters under transformers' PyTorch names and layouts (NumPy)."""
    return {_torch_name(p): _to_torch(p, np.asarray(v)) for p, v in _flat(clip.params).items()}


def _params_from_state_dict(config: CLIPConfig, state: Mapping[str, np.ndarray], where: str, dtype: Any) -> Any:
    abstract = _abstract_params(config)
    check_state_dict(state, clip_state_dict_shapes(config), where=where, tolerated=TOLERATED)
    target = validate_dtype(dtype) or np.dtype(np.float32)

    def convert(path: Any, _leaf: Any) -> jax.Array:
        p = tuple(getattr(k, "key", str(k)) for k in path)
        return jnp.asarray(_from_torch(p, np.asarray(state[_torch_name(p)])).astype(target))

    return jax.tree_util.tree_map_with_path(convert, abstract)


def _init_rule(config: CLIPConfig) -> Any:
    """transformers' ``CLIPPreTrainedModel._init_weights`` as a rule on our parameter paths."""
    f = config.initializer_factor

    def rule(path: tuple[str, ...], shape: tuple[int, ...]) -> tuple[str, float]:
        leaf, parent = path[-1], (path[-2] if len(path) > 1 else "")
        if leaf == "logit_scale":
            return ("constant", config.logit_scale_init_value)
        if leaf == "bias":
            return ("constant", 0.0)
        if leaf == "scale":
            return ("constant", 1.0)
        if parent == "visual_projection":
            return ("normal", config.vision.hidden_size**-0.5 * f)
        if parent == "text_projection":
            return ("normal", config.text.hidden_size**-0.5 * f)
        tower = config.text if path[0] == "text_model" else config.vision
        D, L = tower.hidden_size, tower.num_hidden_layers
        if leaf == "class_embedding":
            return ("normal", D**-0.5 * f)
        if parent in ("token_embedding", "position_embedding", "patch_embedding"):
            std = 0.02 if path[0] == "text_model" else tower.initializer_range
            return ("normal", std * f)
        if parent in ("q_proj", "k_proj", "v_proj"):
            return ("normal", D**-0.5 * (2 * L) ** -0.5 * f)
        if parent == "out_proj":
            return ("normal", D**-0.5 * f)
        if parent == "fc1":
            return ("normal", (2 * D) ** -0.5 * f)
        if parent == "fc2":
            return ("normal", D**-0.5 * (2 * L) ** -0.5 * f)
        raise AssertionError(f"no initialisation rule for {'/'.join(path)}")

    return rule


def clip_from_config(config: CLIPConfig | Mapping[str, Any], *, key: jax.Array, dtype: Any = jnp.float32) -> CLIP:
    """A randomly initialised CLIP (transformers' initialisation scheme) for training; no tokenizer attached."""
    if not isinstance(config, CLIPConfig):
        config = clip_config_from_dict(config)
    target = validate_dtype(dtype)
    params = init_params(_abstract_params(config), key=key, rule=_init_rule(config), dtype=target)
    return CLIP(params=params, config=config)


def load_clip(
    path: str | os.PathLike,
    *,
    dtype: Any = jnp.float32,
    variant: str | None = None,
    tokenizer: bool = True,
) -> CLIP:
    """Load a transformers ``CLIPModel`` snapshot folder.

    Reads ``config.json`` and ``model.safetensors`` (``model.{variant}.safetensors`` with ``variant``, e.g.
    ``"fp16"``; single or sharded), falling back to ``flax_model.msgpack``
    (openai/clip-vit-base-patch32's main branch); pickled ``pytorch_model.bin`` is refused. Floating tensors are
    converted to ``dtype``. The tokenizer comes from ``vocab.json``/``merges.txt`` and the normalisation from
    ``preprocessor_config.json`` when present. Raises CheckpointError on any mismatch, listing every problem.
    """
    folder = Path(path)
    validate_dtype(dtype)
    config = clip_config_from_dict(read_config(folder), where=str(folder / "config.json"))
    state = read_state_dict(folder, stem="model", from_flax=flax_tree_to_torch, variant=variant)
    params = _params_from_state_dict(config, state, str(folder), dtype)
    tok = None
    if tokenizer and (folder / "vocab.json").is_file():
        tok = load_clip_tokenizer(folder)
    mean, std = CLIP_MEAN, CLIP_STD
    if (folder / "preprocessor_config.json").is_file():
        pre = read_config(folder, "preprocessor_config.json")
        mean = tuple(float(v) for v in pre.get("image_mean", mean))
        std = tuple(float(v) for v in pre.get("image_std", std))
    return CLIP(params=params, config=config, tokenizer=tok, image_mean=mean, image_std=std)


def save_clip(path: str | os.PathLike, clip: CLIP) -> None:
    """Write a snapshot transformers' ``CLIPModel.from_pretrained`` reads (config, safetensors, tokenizer, preprocessor)."""
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(clip.config.to_dict(), indent=2), encoding="utf-8")
    write_safetensors(folder / "model.safetensors", clip_state_dict(clip), metadata={"format": "pt"})
    size = clip.config.vision.image_size
    pre = {
        "image_processor_type": "CLIPImageProcessor",
        "do_resize": True,
        "size": {"shortest_edge": size},
        "do_center_crop": True,
        "crop_size": {"height": size, "width": size},
        "do_rescale": True,
        "rescale_factor": 1 / 255,
        "do_normalize": True,
        "image_mean": list(clip.image_mean),
        "image_std": list(clip.image_std),
        "resample": 3,
    }
    (folder / "preprocessor_config.json").write_text(json.dumps(pre, indent=2), encoding="utf-8")
    if clip.tokenizer is not None:
        clip.tokenizer.save(folder)
