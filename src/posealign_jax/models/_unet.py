"""The IF U-Net as a frozen pytree (static config + parameters), its loaders and the diffusers name mapping.

``load_unet(folder)`` reads a diffusers snapshot (``config.json`` + ``diffusion_pytorch_model[.fp16].safetensors``,
single or sharded); ``save_unet`` writes one that both ``load_unet`` and diffusers'
``UNet2DConditionModel.from_pretrained`` read; ``unet_from_config`` initialises random weights.

Name mapping: the Flax path ``down_blocks_1/attentions_0/to_out_0/kernel`` is the torch tensor
``down_blocks.1.attentions.0.to_out.0.weight``; Dense kernels are transposed (``(in, out)`` ↔ ``(out, in)``), conv
kernels permuted (HWIO ↔ OIHW), norm ``scale`` ↔ ``weight``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np

from posealign_jax._types import Array, Float

from ._attention import Reference, Sharing
from ._checkpoint import CheckpointError, check_state_dict, read_config, read_state_dict, validate_dtype, write_safetensors
from ._conv import WINOGRAD_COLLECTION, prepares_winograd, winograd_weights
from ._unet_blocks import UNetModule, attention_layers
from ._unet_config import UNetConfig

__all__ = [
    "UNet",
    "UNetConfig",
    "load_unet",
    "save_unet",
    "unet_from_config",
    "unet_from_state_dict",
    "unet_state_dict",
    "unet_param_shapes",
    "with_attention_positions",
    "abstract_unet",
]

WEIGHTS_STEM = "diffusion_pytorch_model"
_INDEXED = re.compile(r"^(down_blocks|up_blocks|resnets|attentions|downsamplers|upsamplers|to_out)_(\d+)$")


@dataclasses.dataclass(frozen=True)
class UNet:
    """IF's U-Net: ``unet(x, t, text_states, *, reference=None, sharing=Sharing())`` → ``(B, H, W, out_channels)``.

    A pytree whose leaves are ``params`` (and the optional ``winograd`` cache); ``config`` is static, so a ``UNet``
    can be passed into ``jit``.
    ``x`` is NHWC in the model's pixel range ([-1, 1] for IF), ``t`` the timesteps ``(B,)`` (or a scalar),
    ``text_states`` the encoder states ``(B, L, text_dim)`` (T5 states for IF). With ``reference`` (a ``Reference``
    of the same batch size and text length) the target and reference run as one batch and every attention layer
    that ``sharing`` selects shares with the reference (see ``_attention``); the reference's own output is what it
    would be alone. ``return_reference=True`` returns ``(out, out_ref)``; without it the reference half runs only
    as far as the last attention layer that shares (what follows cannot change the target's output). Outputs are
    float32.
    """

    config: UNetConfig
    params: Any
    #: Pre-transformed Winograd weights of the wide 3×3 convolutions (``with_winograd_weights``), or None.
    winograd: Any = None

    def with_winograd_weights(self) -> "UNet":
        """This U-Net with every wide 3×3 kernel's Winograd weights computed once, for a frozen network on CPU.

        Where a forward runs a convolution by Winograd (``models._conv``, on CPU), it then skips that layer's weight
        transform, ``16·C·O`` floats recomputed per call: an IF-XL-like forward took 0.74–0.88× the plain one's time
        under glibc's default allocator, mostly from fewer freshly mapped pages, and was no faster (one run) under
        ``posealign_jax.malloc_env``'s settings (``benchmarks/RESULTS.md``, "The allocator"). It holds 16/9 of those
        layers' weights a second time. The results are those of the plain U-Net up to float32 rounding, and gradients
        still reach ``params`` (not the cache). The cache belongs to these parameters: after changing ``params``, call
        this again (a mismatched shape is an error, a stale value is not detected).
        """
        def walk(tree):
            out = {}
            for name, sub in tree.items():
                if not isinstance(sub, Mapping):
                    continue
                kernel = sub.get("kernel")
                if kernel is not None and not isinstance(kernel, Mapping) and prepares_winograd(kernel.shape, kernel.dtype):
                    out[name] = {"u": winograd_weights(kernel)}
                else:
                    inner = walk(sub)
                    if inner:
                        out[name] = inner
            return out

        return dataclasses.replace(self, winograd=jax.jit(walk)(self.params))

    @property
    def dtype(self) -> np.dtype:
        """The parameters' dtype (the computation runs in it; softmax and norms in float32)."""
        return np.dtype(self.params["conv_in"]["kernel"].dtype)

    @property
    def attention_layers(self) -> tuple[tuple[str, int], ...]:
        """``(name, level)`` of every attention layer; names are what ``Sharing(layers=...)`` takes."""
        return attention_layers(self.config)

    def __call__(
        self,
        x: Float[Array, "B H W C"],
        t: Float[Array, " B"],
        text_states: Float[Array, "B L D"],
        *,
        reference: Reference | None = None,
        sharing: Sharing = Sharing(),
        return_reference: bool = False,
    ):
        """Predict ``(B, H, W, out_channels)`` (IF: ε and the variance interpolation), optionally with sharing."""
        x, t, text_states = self._check_inputs(x, t, text_states, "")
        module = UNetModule(self.config)
        variables = {"params": self.params}
        if self.winograd is not None:
            variables[WINOGRAD_COLLECTION] = self.winograd
        if reference is None:
            if return_reference:
                raise ValueError("return_reference=True needs a reference")
            return module.apply(variables, x, t, text_states).astype(jnp.float32)
        if not isinstance(reference, Reference):
            reference = Reference(*reference)
        xr, tr, sr = self._check_inputs(reference.x, reference.t, reference.text_states, "reference ")
        if xr.shape != x.shape or sr.shape != text_states.shape:
            raise ValueError(
                f"reference batch must match the target: x {xr.shape} vs {x.shape}, "
                f"text_states {sr.shape} vs {text_states.shape}"
            )
        self._check_sharing(sharing)
        # Without return_reference the reference half is dropped after the last attention layer that shares:
        # its later layers (IF: the full-resolution up block, the output convolution) cannot reach the target.
        both = module.apply(
            variables,
            jnp.concatenate([x, xr]),
            jnp.concatenate([t, tr]),
            jnp.concatenate([text_states, sr]),
            sharing,
            not return_reference,
        ).astype(jnp.float32)
        if not return_reference:
            return both
        out, out_ref = jnp.split(both, 2)
        return out, out_ref

    def _check_inputs(self, x, t, text, what):
        c = self.config
        x, text = jnp.asarray(x), jnp.asarray(text)
        if x.ndim != 4 or x.shape[-1] != c.in_channels:
            raise ValueError(f"{what}x must be NHWC (B, H, W, {c.in_channels}), got shape {x.shape}")
        f = c.downsampling_factor
        if x.shape[1] % f or x.shape[2] % f:
            raise ValueError(f"{what}x height and width must be multiples of {f} for this U-Net, got {x.shape[1:3]}")
        b = x.shape[0]
        if text.ndim != 3 or text.shape[0] != b or text.shape[-1] != c.text_dim:
            raise ValueError(f"{what}text_states must be (B={b}, L, {c.text_dim}), got shape {text.shape}")
        t = jnp.asarray(t)
        if t.ndim == 0:
            t = jnp.broadcast_to(t, (b,))
        if t.shape != (b,):
            raise ValueError(f"{what}t must be a scalar or have shape ({b},), got {t.shape}")
        return x.astype(self.dtype), t, text.astype(self.dtype)

    def _check_sharing(self, sharing: Sharing) -> None:
        if not isinstance(sharing, Sharing):
            raise ValueError(f"sharing must be a Sharing, got {type(sharing).__name__}")
        names = [name for name, _ in self.attention_layers]
        if sharing.layers is not None:
            bad = [n for n in sharing.layers if n not in names]
            if bad:
                raise ValueError(f"Sharing.layers: unknown attention layer(s) {bad}; this U-Net has {names}")
        if sharing.levels is not None:
            bad = [v for v in sharing.levels if not 0 <= v < self.config.num_levels]
            if bad:
                raise ValueError(f"Sharing.levels: {bad} out of range 0..{self.config.num_levels - 1}")


jax.tree_util.register_dataclass(UNet, data_fields=["params", "winograd"], meta_fields=["config"])


def _as_config(config: UNetConfig | Mapping[str, Any]) -> UNetConfig:
    return config if isinstance(config, UNetConfig) else UNetConfig.from_diffusers(config)


def _init_inputs(config: UNetConfig, dtype) -> tuple[Array, Array, Array]:
    s = config.downsampling_factor
    return (
        jnp.zeros((1, s, s, config.in_channels), dtype),
        jnp.zeros((1,), jnp.float32),
        jnp.zeros((1, 1, config.text_dim), dtype),
    )


def unet_from_config(
    config: UNetConfig | Mapping[str, Any], *, key: Array, dtype: Any = jnp.float32
) -> UNet:
    """A U-Net with random weights for a diffusers config dict or ``UNetConfig``, drawn as PyTorch initialises.

    Linear and conv weights and biases ~ U(±1/√fan_in) (torch's default), norms weight 1 / bias 0, the pooling's
    positional embedding ~ N(0, 1/D), the attention position terms (``attention_positions``) zero. The draw is a
    NumPy generator seeded from ``key``: building the parameters needs no compiled forward pass (XLA's compile of
    a jitted ``init`` is slow on CPU).
    """
    config = _as_config(config)
    dt = validate_dtype(dtype)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    abstract = _flat(_abstract_params(config))
    nested: dict[str, Any] = {}
    for path in sorted(abstract):
        shape, leaf, parent = tuple(abstract[path].shape), path[-1], path[:-1]
        kernel = abstract.get((*parent, "kernel"))
        if parent and parent[-1] in ("to_q_pos", "to_k_pos"):
            value = np.zeros(shape)  # the position terms start at zero: the network starts as without them
        elif leaf == "positional_embedding":
            value = rng.standard_normal(shape) / math.sqrt(shape[-1])
        elif kernel is not None and leaf in ("kernel", "bias"):
            fan_in = math.prod(kernel.shape[:-1])
            value = rng.uniform(-1.0, 1.0, shape) / math.sqrt(fan_in)
        elif leaf == "scale":
            value = np.ones(shape)
        else:
            value = np.zeros(shape)
        node = nested
        for m in parent:
            node = node.setdefault(m, {})
        node[leaf] = jnp.asarray(value.astype(dt))
    return UNet(config, flax.core.freeze(nested))


def abstract_unet(config: UNetConfig | Mapping[str, Any], *, dtype: Any = jnp.float32) -> UNet:
    """A ``UNet`` whose parameters are ``jax.ShapeDtypeStruct`` s of ``dtype``: for ``jax.jit(...).lower`` and
    ``jax.eval_shape`` (memory and FLOP planning) without allocating or reading any weight."""
    config = _as_config(config)
    dt = validate_dtype(dtype)
    return UNet(config, jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, dt), _abstract_params(config)))


def with_attention_positions(unet: UNet) -> UNet:
    """``unet`` with ``attention_positions`` switched on: every weight kept, the new position terms zero.

    The result computes exactly what ``unet`` computes until the position terms are trained (a fine-tune of an
    existing prior toward position-aware attention starts from the prior itself).
    """
    config = dataclasses.replace(unet.config, attention_positions=True)
    old = _flat(unet.params)
    nested: dict[str, Any] = {}
    for path, leaf in _flat(_abstract_params(config)).items():
        node = nested
        for m in path[:-1]:
            node = node.setdefault(m, {})
        node[path[-1]] = old[path] if path in old else jnp.zeros(leaf.shape, unet.dtype)
    return UNet(config, flax.core.freeze(nested))


@functools.lru_cache(maxsize=16)
def _abstract_params(config: UNetConfig) -> Any:
    """Parameter shapes of ``config`` (``jax.eval_shape`` of ``init``: traced, never compiled)."""
    shapes = jax.eval_shape(UNetModule(config).init, jax.random.key(0), *_init_inputs(config, jnp.float32))
    return shapes["params"]


def _torch_name(path: tuple[str, ...]) -> str:
    *mods, leaf = path
    parts = []
    for m in mods:
        hit = _INDEXED.match(m)
        parts.extend(hit.groups() if hit else (m,))
    parts.append({"kernel": "weight", "scale": "weight"}.get(leaf, leaf))
    return ".".join(parts)


def _to_torch_layout(leaf_name: str, a: np.ndarray) -> np.ndarray:
    if leaf_name == "kernel":
        return a.T if a.ndim == 2 else a.transpose(3, 2, 0, 1)
    return a


def _to_flax_layout(leaf_name: str, a: np.ndarray) -> np.ndarray:
    if leaf_name == "kernel":
        return a.T if a.ndim == 2 else a.transpose(2, 3, 1, 0)
    return a


def _torch_shape(leaf_name: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    if leaf_name == "kernel":
        return shape[::-1] if len(shape) == 2 else (shape[3], shape[2], shape[0], shape[1])
    return tuple(shape)


def _flat(tree: Any) -> dict[tuple[str, ...], Any]:
    return {tuple(str(getattr(k, "key", k)) for k in path): v for path, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def unet_param_shapes(config: UNetConfig | Mapping[str, Any]) -> dict[str, tuple[int, ...]]:
    """Every tensor of the diffusers state dict of this config, name → shape, from an abstract build (no weights)."""
    abstract = _flat(_abstract_params(_as_config(config)))
    return {_torch_name(p): _torch_shape(p[-1], tuple(v.shape)) for p, v in abstract.items()}


def unet_state_dict(unet: UNet, *, dtype: Any = None) -> dict[str, np.ndarray]:
    """The parameters as a diffusers-named, torch-layout state dict of NumPy arrays (optionally cast)."""
    dt = validate_dtype(dtype)
    out = {}
    for path, v in _flat(unet.params).items():
        a = np.asarray(jax.device_get(v))
        a = np.ascontiguousarray(_to_torch_layout(path[-1], a))
        out[_torch_name(path)] = a.astype(dt) if dt is not None else a
    return out


def unet_from_state_dict(
    config: UNetConfig | Mapping[str, Any],
    state_dict: Mapping[str, Any],
    *,
    dtype: Any = jnp.float32,
    where: str | os.PathLike = "state dict",
) -> UNet:
    """A U-Net from a diffusers-named state dict (NumPy or torch tensors); one CheckpointError lists all mismatches."""
    config = _as_config(config)
    dt = validate_dtype(dtype)
    state = {k: v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v) for k, v in state_dict.items()}
    abstract = _flat(_abstract_params(config))
    names = {_torch_name(p): p for p in abstract}
    expected = {n: jax.ShapeDtypeStruct(_torch_shape(p[-1], abstract[p].shape), jnp.float32) for n, p in names.items()}
    check_state_dict(state, expected, where=where)
    nested: dict[str, Any] = {}
    for name, path in names.items():
        node = nested
        for m in path[:-1]:
            node = node.setdefault(m, {})
        node[path[-1]] = jnp.asarray(_to_flax_layout(path[-1], state[name]).astype(dt))
    return UNet(config, flax.core.freeze(nested))


def _unet_folder(path: str | os.PathLike) -> Path:
    path = Path(path)
    if (path / "unet" / "config.json").is_file() and not (path / "config.json").is_file():
        return path / "unet"  # a pipeline snapshot's root
    return path


def load_unet(path: str | os.PathLike, *, dtype: Any = jnp.float32, variant: str | None = None) -> UNet:
    """Load a diffusers ``UNet2DConditionModel`` snapshot folder (or a pipeline root with ``unet/``) as a ``UNet``.

    Reads ``config.json`` and ``diffusion_pytorch_model[.{variant}].safetensors`` (or its sharded index);
    without ``variant``, a folder holding only the ``fp16`` variant is read as such. Weights are converted to
    ``dtype``. Raises ``CheckpointError`` naming the file for unsupported config options, and one listing every
    missing, unexpected, mis-shaped or wrongly typed tensor.
    """
    folder = _unet_folder(path)
    config_dict = read_config(folder)
    try:
        config = UNetConfig.from_diffusers(config_dict)
    except ValueError as err:
        raise CheckpointError(f"{folder / 'config.json'}: {err}") from err
    if variant is None and folder.is_dir():
        plain = [f"{WEIGHTS_STEM}.safetensors", f"{WEIGHTS_STEM}.safetensors.index.json"]
        fp16 = [f"{WEIGHTS_STEM}.fp16.safetensors", f"{WEIGHTS_STEM}.safetensors.index.fp16.json",
                f"{WEIGHTS_STEM}.fp16.safetensors.index.json"]
        if not any((folder / n).is_file() for n in plain) and any((folder / n).is_file() for n in fp16):
            variant = "fp16"
    state = read_state_dict(folder, stem=WEIGHTS_STEM, variant=variant)
    return unet_from_state_dict(config, state, dtype=dtype, where=folder)


def save_unet(path: str | os.PathLike, unet: UNet, *, dtype: Any = None) -> Path:
    """Write ``unet`` as a diffusers snapshot folder (``config.json`` + ``diffusion_pytorch_model.safetensors``)."""
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    config = unet.config.to_diffusers()
    (folder / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    write_safetensors(folder / f"{WEIGHTS_STEM}.safetensors", unet_state_dict(unet, dtype=dtype), metadata={"format": "pt"})
    return folder
