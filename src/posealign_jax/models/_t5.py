"""The T5 encoder (relative attention bias, RMS layer norm, gated or plain feed-forward) in transformers'
``T5EncoderModel`` layout, Flax linen.

Parameter paths mirror the PyTorch names (``encoder/block/0/layer/0/SelfAttention/q/kernel`` ↔
``encoder.block.0.layer.0.SelfAttention.q.weight``); the token embedding is ``shared``, which PyTorch also
exposes, tied, as ``encoder.embed_tokens.weight``.
"""

from __future__ import annotations

import dataclasses
import json
import math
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
from ._tokenizers import T5Tokenizer, load_t5_tokenizer

__all__ = [
    "abstract_t5",
    "T5Config",
    "T5Encoder",
    "load_t5",
    "relative_position_bucket",
    "save_t5",
    "t5_config_from_dict",
    "t5_from_config",
    "t5_state_dict",
    "t5_state_dict_shapes",
]

_SHARED, _EMBED = "shared.weight", "encoder.embed_tokens.weight"


@dataclasses.dataclass(frozen=True)
class T5Config:
    """The encoder's hyper-parameters (transformers' ``T5Config`` names; defaults of T5-v1.1-XXL's encoder)."""

    vocab_size: int = 32128
    d_model: int = 4096
    d_kv: int = 64
    d_ff: int = 10240
    num_layers: int = 24
    num_heads: int = 64
    relative_attention_num_buckets: int = 32
    relative_attention_max_distance: int = 128
    layer_norm_epsilon: float = 1e-6
    feed_forward_proj: str = "gated-gelu"
    pad_token_id: int = 0
    eos_token_id: int = 1
    initializer_factor: float = 1.0

    @property
    def is_gated(self) -> bool:
        """Whether the feed-forward is ``act(wi_0 x) ⊙ wi_1 x``."""
        return self.feed_forward_proj.split("-")[0] == "gated"

    @property
    def act(self) -> str:
        """The feed-forward activation's transformers name (``gated-gelu`` means ``gelu_new``, as in transformers)."""
        return "gelu_new" if self.feed_forward_proj == "gated-gelu" else self.feed_forward_proj.split("-")[-1]

    def to_dict(self) -> dict[str, Any]:
        """The transformers ``config.json`` contents (an encoder-only ``T5EncoderModel``)."""
        return {
            "architectures": ["T5EncoderModel"],
            "model_type": "t5",
            "is_encoder_decoder": False,
            "use_cache": False,
            "tie_word_embeddings": False,
            "dropout_rate": 0.0,
            **dataclasses.asdict(self),
        }


def t5_config_from_dict(raw: Mapping[str, Any], *, where: str = "T5 config") -> T5Config:
    """Parse a transformers T5 ``config.json`` dict; CheckpointError naming any option this port does not support."""
    model_type = raw.get("model_type", "t5")
    if model_type != "t5":
        raise CheckpointError(f"{where}: model_type={model_type!r} is not supported (expected 't5')")
    if raw.get("is_decoder", False):
        raise CheckpointError(f"{where}: is_decoder=True is not supported (this is the encoder only)")
    names = {f.name for f in dataclasses.fields(T5Config)}
    config = T5Config(**{k: v for k, v in raw.items() if k in names and v is not None})
    parts = config.feed_forward_proj.split("-")
    if len(parts) > 2 or (len(parts) == 2 and parts[0] != "gated") or config.act not in ACTIVATIONS:
        raise CheckpointError(
            f"{where}: feed_forward_proj={config.feed_forward_proj!r} is not supported "
            f"(expected '<act>' or 'gated-<act>' with act one of {', '.join(sorted(ACTIVATIONS))})"
        )
    for key in ("eos_token_id", "pad_token_id"):
        if not isinstance(getattr(config, key), int):
            raise CheckpointError(f"{where}: {key}={getattr(config, key)!r} is not supported (expected one integer)")
    return config


def relative_position_bucket(
    relative_position: np.ndarray, *, bidirectional: bool = True, num_buckets: int = 32, max_distance: int = 128
) -> np.ndarray:
    """T5's bucket of each ``key − query`` offset: exact below ``num_buckets/4``, log-spaced up to ``max_distance``."""
    rel = np.asarray(relative_position, dtype=np.int64)
    buckets = np.zeros_like(rel)
    if bidirectional:
        num_buckets //= 2
        buckets += (rel > 0).astype(np.int64) * num_buckets
        rel = np.abs(rel)
    else:
        rel = -np.minimum(rel, 0)
    max_exact = num_buckets // 2
    safe = np.maximum(rel, 1).astype(np.float32)
    scaled = np.log(safe / np.float32(max_exact)) / np.float32(math.log(max_distance / max_exact))
    large = max_exact + (scaled * np.float32(num_buckets - max_exact)).astype(np.int64)
    large = np.minimum(large, num_buckets - 1)
    return buckets + np.where(rel < max_exact, rel, large)


class _LayerNorm(nn.Module):
    """T5's RMS norm: ``w · x / sqrt(mean(x²) + ε)``, no mean subtraction, no bias; statistics in float32."""

    dim: int
    eps: float

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"]) -> Float[Array, "B L D"]:
        w = self.param("weight", nn.initializers.ones, (self.dim,))
        var = jnp.mean(jnp.square(x.astype(jnp.float32)), axis=-1, keepdims=True)
        y = x * jax.lax.rsqrt(var + self.eps)
        if w.dtype in (jnp.float16, jnp.bfloat16):
            y = y.astype(w.dtype)
        return w * y


class _SelfAttention(nn.Module):
    """Unscaled multi-head attention with T5's relative position bias (owned by the first block only)."""

    cfg: T5Config
    has_bias: bool

    @nn.compact
    def __call__(
        self, x: Float[Array, "B L D"], mask_bias: Float[Array, "B 1 1 L"], position_bias: Float[Array, "1 H L L"] | None
    ) -> tuple[Float[Array, "B L D"], Float[Array, "1 H L L"]]:
        c = self.cfg
        f = c.initializer_factor
        B, L, _ = x.shape
        inner = c.num_heads * c.d_kv

        def dense(features: int, std: float, name: str) -> nn.Dense:
            return nn.Dense(features, use_bias=False, kernel_init=nn.initializers.normal(std), name=name)

        q = dense(inner, f * (c.d_model * c.d_kv) ** -0.5, "q")(x).reshape(B, L, c.num_heads, c.d_kv)
        k = dense(inner, f * c.d_model**-0.5, "k")(x).reshape(B, L, c.num_heads, c.d_kv)
        v = dense(inner, f * c.d_model**-0.5, "v")(x).reshape(B, L, c.num_heads, c.d_kv)
        if position_bias is None:
            if self.has_bias:
                table = nn.Embed(
                    c.relative_attention_num_buckets,
                    c.num_heads,
                    embedding_init=nn.initializers.normal(f * c.d_model**-0.5),
                    name="relative_attention_bias",
                )
                pos = np.arange(L)
                buckets = relative_position_bucket(
                    pos[None, :] - pos[:, None],
                    bidirectional=True,
                    num_buckets=c.relative_attention_num_buckets,
                    max_distance=c.relative_attention_max_distance,
                )
                position_bias = jnp.transpose(table(jnp.asarray(buckets, jnp.int32)), (2, 0, 1))[None]
            else:
                position_bias = jnp.zeros((1, c.num_heads, L, L), x.dtype)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) + position_bias.astype(q.dtype) + mask_bias
        weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(v.dtype)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(B, L, inner)
        return dense(c.d_model, f * inner**-0.5, "o")(out), position_bias


class _AttentionLayer(nn.Module):
    """x + SelfAttention(layer_norm(x))."""

    cfg: T5Config
    has_bias: bool

    @nn.compact
    def __call__(self, x: Array, mask_bias: Array, position_bias: Array | None) -> tuple[Array, Array]:
        h = _LayerNorm(self.cfg.d_model, self.cfg.layer_norm_epsilon, name="layer_norm")(x)
        h, position_bias = _SelfAttention(self.cfg, self.has_bias, name="SelfAttention")(h, mask_bias, position_bias)
        return x + h, position_bias


class _DenseReluDense(nn.Module):
    """Feed-forward: ``wo(act(wi_0 x) ⊙ wi_1 x)`` when gated, else ``wo(act(wi x))``."""

    cfg: T5Config

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"]) -> Float[Array, "B L D"]:
        c = self.cfg
        f = c.initializer_factor
        act = activation(c.act)

        def dense(features: int, std: float, name: str) -> nn.Dense:
            return nn.Dense(features, use_bias=False, kernel_init=nn.initializers.normal(std), name=name)

        if c.is_gated:
            h = act(dense(c.d_ff, f * c.d_model**-0.5, "wi_0")(x)) * dense(c.d_ff, f * c.d_model**-0.5, "wi_1")(x)
        else:
            h = act(dense(c.d_ff, f * c.d_model**-0.5, "wi")(x))
        return dense(c.d_model, f * c.d_ff**-0.5, "wo")(h)


class _FFLayer(nn.Module):
    """x + DenseReluDense(layer_norm(x))."""

    cfg: T5Config

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"]) -> Float[Array, "B L D"]:
        h = _LayerNorm(self.cfg.d_model, self.cfg.layer_norm_epsilon, name="layer_norm")(x)
        return x + _DenseReluDense(self.cfg, name="DenseReluDense")(h)


class _BlockLayers(nn.Module):
    """A block's ``layer`` list: ``0`` self-attention, ``1`` feed-forward."""

    cfg: T5Config
    has_bias: bool

    @nn.compact
    def __call__(self, x: Array, mask_bias: Array, position_bias: Array | None) -> tuple[Array, Array]:
        x, position_bias = _AttentionLayer(self.cfg, self.has_bias, name="0")(x, mask_bias, position_bias)
        return _FFLayer(self.cfg, name="1")(x), position_bias


class _Blocks(nn.Module):
    """The ``block`` list; block 0 computes the position bias every later block reuses."""

    cfg: T5Config

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"], mask_bias: Float[Array, "B 1 1 L"]) -> Float[Array, "B L D"]:
        position_bias = None
        for i in range(self.cfg.num_layers):
            block = _Block(self.cfg, i == 0, name=str(i))
            x, position_bias = block(x, mask_bias, position_bias)
        return x


class _Block(nn.Module):
    """One encoder block (a wrapper for the ``layer`` name level)."""

    cfg: T5Config
    has_bias: bool

    @nn.compact
    def __call__(self, x: Array, mask_bias: Array, position_bias: Array | None) -> tuple[Array, Array]:
        return _BlockLayers(self.cfg, self.has_bias, name="layer")(x, mask_bias, position_bias)


class _Stack(nn.Module):
    """transformers' ``T5Stack`` for the encoder: blocks then the final norm."""

    cfg: T5Config

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"], mask_bias: Float[Array, "B 1 1 L"]) -> Float[Array, "B L D"]:
        x = _Blocks(self.cfg, name="block")(x, mask_bias)
        return _LayerNorm(self.cfg.d_model, self.cfg.layer_norm_epsilon, name="final_layer_norm")(x)


class T5EncoderModule(nn.Module):
    """transformers' ``T5EncoderModel`` as a linen module: ``(ids, mask) → last hidden states``.

    ``inputs_embeds`` (B, L, d_model), as transformers' argument of that name, replaces the token embedding
    lookup ``shared(ids)``; ``ids`` then only give the shape. Textual inversion (``guidance``) passes the lookup
    with learned vectors at a placeholder's positions.
    """

    config: T5Config

    @nn.compact
    def __call__(self, ids: Int[Array, "B L"], mask: Int[Array, "B L"],
                 inputs_embeds: Float[Array, "B L D"] | None = None) -> Float[Array, "B L D"]:
        c = self.config
        shared = nn.Embed(c.vocab_size, c.d_model, embedding_init=nn.initializers.normal(c.initializer_factor), name="shared")
        x = shared(ids) if inputs_embeds is None else inputs_embeds
        mask_bias = jnp.where(mask[:, None, None, :] > 0, 0.0, jnp.finfo(x.dtype).min).astype(x.dtype)
        return _Stack(c, name="encoder")(x, mask_bias)


@struct.dataclass
class T5Encoder:
    """A T5 encoder: parameters (pytree leaves) + configuration and tokenizer (static)."""

    params: Any
    config: T5Config = struct.field(pytree_node=False)
    tokenizer: T5Tokenizer | None = struct.field(pytree_node=False, default=None)

    @property
    def module(self) -> T5EncoderModule:
        """The linen module these parameters belong to."""
        return T5EncoderModule(self.config)

    def encode(self, ids: Int[Array, "B L"], mask: Int[Array, "B L"] | None = None, *,
               inputs_embeds: Float[Array, "B L D"] | None = None) -> Float[Array, "B L D"]:
        """Last hidden states (after the final norm) for token ids and their attention mask (1 = token, 0 = pad);
        ``inputs_embeds`` (B, L, d_model) replaces the ids' token embeddings (:meth:`embed`) when given."""
        ids = jnp.asarray(ids)
        mask = jnp.ones_like(ids) if mask is None else jnp.asarray(mask)
        if mask.shape != ids.shape:
            raise ValueError(f"T5 encode: mask shape {mask.shape} differs from ids shape {ids.shape}")
        if inputs_embeds is not None and inputs_embeds.shape != (*ids.shape, self.config.d_model):
            raise ValueError(f"T5 encode: inputs_embeds shape {inputs_embeds.shape}, expected {(*ids.shape, self.config.d_model)}")
        return self.module.apply({"params": self.params}, ids, mask, inputs_embeds)

    def embed(self, ids: Int[Array, "..."]) -> Float[Array, "... D"]:
        """The input (token) embeddings of ``ids``: rows of ``shared``, in the parameters' dtype."""
        return jnp.take(self.params["shared"]["embedding"], jnp.asarray(ids), axis=0)

    def tokenize(self, texts: Sequence[str], *, max_length: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Host-side ``(ids, mask)``, each ``(B, max_length)`` int32, as transformers' ``T5Tokenizer`` pads/truncates."""
        if self.tokenizer is None:
            raise ValueError("this T5 encoder has no tokenizer (load it from a snapshot with spiece.model)")
        return self.tokenizer(texts, max_length=max_length)


def _torch_name(path: tuple[str, ...]) -> str:
    leaf = {"kernel": "weight", "embedding": "weight"}.get(path[-1], path[-1])
    return ".".join((*path[:-1], leaf))


def _flat(tree: Any) -> dict[tuple[str, ...], Any]:
    return {tuple(getattr(k, "key", str(k)) for k in path): leaf for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def _abstract_params(config: T5Config) -> Any:
    ids = jax.ShapeDtypeStruct((1, 2), jnp.int32)
    return jax.eval_shape(lambda k, i: T5EncoderModule(config).init(k, i, jnp.ones_like(i))["params"], jax.random.key(0), ids)


def abstract_t5(config: T5Config | Mapping[str, Any], *, dtype: Any = jnp.float32) -> T5Encoder:
    """A ``T5Encoder`` whose parameters are ``jax.ShapeDtypeStruct`` s of ``dtype`` (planning; no weights)."""
    config = config if isinstance(config, T5Config) else t5_config_from_dict(config)
    dt = validate_dtype(dtype)
    return T5Encoder(jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, dt), _abstract_params(config)), config)


def t5_state_dict_shapes(config: T5Config) -> dict[str, jax.ShapeDtypeStruct]:
    """The PyTorch state-dict names and shapes of ``T5EncoderModel`` (tied embedding under both names), abstractly."""
    out = {}
    for p, leaf in _flat(_abstract_params(config)).items():
        shape = tuple(reversed(leaf.shape)) if p[-1] == "kernel" else tuple(leaf.shape)
        out[_torch_name(p)] = jax.ShapeDtypeStruct(shape, leaf.dtype)
    out[_EMBED] = out[_SHARED]
    return out


def t5_state_dict(t5: T5Encoder, *, tied: bool = True) -> dict[str, np.ndarray]:
    """The parameters under transformers' names and layouts; ``tied`` adds ``encoder.embed_tokens.weight``."""
    out = {_torch_name(p): (np.asarray(v).T if p[-1] == "kernel" else np.asarray(v)) for p, v in _flat(t5.params).items()}
    if tied:
        out[_EMBED] = out[_SHARED]
    return out


def _params_from_state_dict(config: T5Config, state: Mapping[str, np.ndarray], where: str, dtype: Any) -> Any:
    state = dict(state)
    if _SHARED not in state and _EMBED in state:
        state[_SHARED] = state[_EMBED]
    if _EMBED not in state and _SHARED in state:
        state[_EMBED] = state[_SHARED]
    check_state_dict(state, t5_state_dict_shapes(config), where=where)
    target = validate_dtype(dtype) or np.dtype(np.float32)

    def convert(path: Any, _leaf: Any) -> jax.Array:
        p = tuple(getattr(k, "key", str(k)) for k in path)
        value = np.asarray(state[_torch_name(p)])
        return jnp.asarray((value.T if p[-1] == "kernel" else value).astype(target))

    return jax.tree_util.tree_map_with_path(convert, _abstract_params(config))


def _init_rule(config: T5Config) -> Any:
    """transformers' ``T5PreTrainedModel._init_weights`` (encoder part) as a rule on our parameter paths."""
    c, f = config, config.initializer_factor
    stds = {
        "shared": f * 1.0,
        "q": f * (c.d_model * c.d_kv) ** -0.5,
        "k": f * c.d_model**-0.5,
        "v": f * c.d_model**-0.5,
        "o": f * (c.num_heads * c.d_kv) ** -0.5,
        "relative_attention_bias": f * c.d_model**-0.5,
        "wi": f * c.d_model**-0.5,
        "wi_0": f * c.d_model**-0.5,
        "wi_1": f * c.d_model**-0.5,
        "wo": f * c.d_ff**-0.5,
    }

    def rule(path: tuple[str, ...], shape: tuple[int, ...]) -> tuple[str, float]:
        if path[-1] == "weight":  # layer norms
            return ("constant", 1.0)
        return ("normal", stds[path[-2]])

    return rule


def t5_from_config(config: T5Config | Mapping[str, Any], *, key: jax.Array, dtype: Any = jnp.float32) -> T5Encoder:
    """A randomly initialised T5 encoder (transformers' initialisation scheme); no tokenizer attached."""
    if not isinstance(config, T5Config):
        config = t5_config_from_dict(config)
    target = validate_dtype(dtype)
    params = init_params(_abstract_params(config), key=key, rule=_init_rule(config), dtype=target)
    return T5Encoder(params=params, config=config)


def _folders(path: Path) -> tuple[Path, Path]:
    """(model folder, tokenizer folder) for a text-encoder folder or a DeepFloyd-IF pipeline root."""
    if not (path / "config.json").is_file() and (path / "text_encoder" / "config.json").is_file():
        return path / "text_encoder", path / "tokenizer"
    if (path / "spiece.model").is_file() or not (path.parent / "tokenizer" / "spiece.model").is_file():
        return path, path
    return path, path.parent / "tokenizer"


def load_t5(
    path: str | os.PathLike,
    *,
    dtype: Any = jnp.float32,
    variant: str | None = None,
    tokenizer: bool = True,
    max_length: int | None = None,
) -> T5Encoder:
    """Load a transformers T5 encoder snapshot (a ``text_encoder`` folder, or a DeepFloyd-IF pipeline root).

    Reads ``config.json`` and ``model.safetensors`` (``model.{variant}.safetensors`` with ``variant``; single or
    sharded with its index); floating tensors become
    ``dtype``. The tokenizer is ``spiece.model`` from the folder or its sibling ``tokenizer/`` folder; its default
    length is ``max_length``, else the tokenizer config's (DeepFloyd-IF encodes prompts with ``max_length=77``).
    Raises CheckpointError on any mismatch, listing every problem.
    """
    model_dir, tok_dir = _folders(Path(path))
    validate_dtype(dtype)
    config = t5_config_from_dict(read_config(model_dir), where=str(model_dir / "config.json"))
    state = read_state_dict(model_dir, stem="model", variant=variant)
    params = _params_from_state_dict(config, state, str(model_dir), dtype)
    tok = None
    if tokenizer and (tok_dir / "spiece.model").is_file():
        tok = load_t5_tokenizer(tok_dir, max_length=max_length)
    return T5Encoder(params=params, config=config, tokenizer=tok)


def save_t5(path: str | os.PathLike, t5: T5Encoder) -> None:
    """Write a snapshot transformers' ``T5EncoderModel.from_pretrained`` reads (config, safetensors, spiece.model)."""
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(t5.config.to_dict(), indent=2), encoding="utf-8")
    write_safetensors(folder / "model.safetensors", t5_state_dict(t5, tied=False), metadata={"format": "pt"})
    if t5.tokenizer is not None:
        t5.tokenizer.save(folder)
