"""Flax (linen) modules of IF's U-Net, mirroring diffusers' ``UNet2DConditionModel`` module for module.

Layout is NHWC throughout. Submodules are named as diffusers names them, with ``name.i`` written ``name_i``
(``down_blocks_1/attentions_0/to_out_0``), so the torch ↔ Flax name mapping in ``_unet.py`` is mechanical.
Every attention layer knows its diffusers path and resolution level, which is what ``Sharing`` selects on.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from posealign_jax._types import Array, Float

from ._activations import gelu_erf
from ._attention import Sharing, added_kv_attention, shared_added_kv_attention
from ._conv import Conv2d
from ._unet_config import UNetConfig

__all__ = ["UNetModule", "timestep_embedding", "attention_layers"]


def _mish(x: Array) -> Array:
    """``x · tanh(softplus(x))``."""
    return x * jnp.tanh(jax.nn.softplus(x))


_ACT: dict[str, Callable[[Array], Array]] = {
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
    "gelu": gelu_erf,
    "mish": _mish,
    "relu": jax.nn.relu,
}


def timestep_embedding(
    t: Float[Array, " B"], dim: int, *, flip_sin_to_cos: bool, freq_shift: float
) -> Float[Array, "B dim"]:
    """diffusers' sinusoidal ``get_timestep_embedding`` (max period 10⁴), in float32."""
    half = dim // 2
    # The frequency table is a constant; float32 arithmetic as torch does it, exp rounded from float64.
    exponent = (np.float32(-math.log(10000)) * np.arange(half, dtype=np.float32)) / np.float32(half - freq_shift)
    freqs = np.exp(exponent.astype(np.float64)).astype(np.float32)
    arg = t.astype(jnp.float32)[:, None] * freqs[None, :]
    sin, cos = jnp.sin(arg), jnp.cos(arg)
    emb = jnp.concatenate([cos, sin] if flip_sin_to_cos else [sin, cos], axis=-1)
    if dim % 2:
        emb = jnp.pad(emb, ((0, 0), (0, 1)))
    return emb


class GroupNorm(nn.Module):
    """torch's ``GroupNorm`` over the last (channel) axis of (B, ..., C): two-pass statistics in float32.

    Parameters ``scale`` and ``bias`` (C,), as ``flax.linen.GroupNorm`` names them. The per-group sums are taken
    as a sum over positions followed by a (C, G) one-hot matmul at full precision: on XLA:CPU this is 4–8× faster
    than reducing over a reshaped (…, G, C/G) layout (``benchmarks/RESULTS.md``, "Models: U-Net").
    """

    num_groups: int
    epsilon: float = 1e-5

    @nn.compact
    def __call__(self, x: Float[Array, "B *N C"]) -> Float[Array, "B *N C"]:
        c = x.shape[-1]
        if c % self.num_groups:
            raise ValueError(f"GroupNorm: {c} channels are not divisible into {self.num_groups} groups")
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        dtype = x.dtype
        y = x.reshape(x.shape[0], -1, c).astype(jnp.promote_types(dtype, jnp.float32))
        onehot = jnp.asarray(np.arange(c)[:, None] // (c // self.num_groups) == np.arange(self.num_groups)[None, :],
                             y.dtype)
        count = y.shape[1] * (c // self.num_groups)
        hi = jax.lax.Precision.HIGHEST
        mean = jnp.matmul(jnp.sum(y, axis=1), onehot, precision=hi) / count  # (B, G)
        d = y - jnp.matmul(mean, onehot.T, precision=hi)[:, None, :]
        var = jnp.matmul(jnp.sum(d * d, axis=1), onehot, precision=hi) / count
        inv = jnp.matmul(jax.lax.rsqrt(var + self.epsilon), onehot.T, precision=hi)[:, None, :]  # (B, 1, C)
        out = d * (inv * scale.astype(y.dtype)) + bias.astype(y.dtype)
        return out.reshape(x.shape).astype(dtype)


def _group_norm(groups: int, eps: float, name: str) -> GroupNorm:
    return GroupNorm(num_groups=groups, epsilon=eps, name=name)


def _conv(features: int, kernel: int, name: str) -> Conv2d:
    return Conv2d(features, kernel, name=name)


def _upsample2x(x: Float[Array, "B H W C"]) -> Float[Array, "B H2 W2 C"]:
    """Nearest-neighbour ×2 (``F.interpolate(scale_factor=2, mode="nearest")``)."""
    b, h, w, c = x.shape
    return jnp.broadcast_to(x[:, :, None, :, None, :], (b, h, 2, w, 2, c)).reshape(b, 2 * h, 2 * w, c)


def _avgpool2x(x: Float[Array, "B H W C"]) -> Float[Array, "B H2 W2 C"]:
    """2×2 average pooling with stride 2 (``nn.AvgPool2d(2, 2)``)."""
    b, h, w, c = x.shape
    return x.reshape(b, h // 2, 2, w // 2, 2, c).mean(axis=(2, 4))


class ResnetBlock(nn.Module):
    """diffusers' ``ResnetBlock2D`` (pre-norm, optional ×2 up/down resampling inside, 1×1 shortcut if needed)."""

    out_channels: int
    groups: int
    eps: float
    act: str
    time_scale_shift: str
    skip_time_act: bool
    output_scale_factor: float
    up: bool = False
    down: bool = False

    @nn.compact
    def __call__(self, x: Float[Array, "B H W Ci"], temb: Float[Array, "B T"]) -> Float[Array, "B H2 W2 Co"]:
        act = _ACT[self.act]
        h = act(_group_norm(self.groups, self.eps, "norm1")(x))
        if self.up:
            x, h = _upsample2x(x), _upsample2x(h)
        elif self.down:
            x, h = _avgpool2x(x), _avgpool2x(h)
        h = _conv(self.out_channels, 3, "conv1")(h)
        shift_scale = self.time_scale_shift == "scale_shift"
        temb = temb if self.skip_time_act else act(temb)
        temb = nn.Dense(self.out_channels * (2 if shift_scale else 1), name="time_emb_proj")(temb)[:, None, None, :]
        norm2 = _group_norm(self.groups, self.eps, "norm2")
        if shift_scale:
            scale, shift = jnp.split(temb, 2, axis=-1)
            h = norm2(h) * (1 + scale) + shift
        else:
            h = norm2(h + temb)
        h = _conv(self.out_channels, 3, "conv2")(act(h))
        if x.shape[-1] != self.out_channels:
            x = _conv(self.out_channels, 1, "conv_shortcut")(x)
        out = x + h
        return out if self.output_scale_factor == 1.0 else out / self.output_scale_factor


def position_code(height: int, width: int, channels: int) -> np.ndarray:
    """A fixed 2-D sinusoidal position code, ``(height · width, channels)`` in row-major token order.

    Half the channels code the row, half the column, as sin/cos pairs of ``channels // 4`` frequencies spaced
    geometrically from half a cycle across the grid to a cycle per 4 tokens (nothing above the grid's Nyquist
    rate). Channels left over when ``channels`` is not a multiple of 4 are zero.
    """
    n = max(channels // 4, 1)
    top = max(min(height, width) / 4.0, 0.5)
    freqs = 0.5 * (top / 0.5) ** (np.arange(n) / max(n - 1, 1))  # cycles across the grid
    ys, xs = np.meshgrid((np.arange(height) + 0.5) / height, (np.arange(width) + 0.5) / width, indexing="ij")
    parts = []
    for u in (ys.ravel(), xs.ravel()):
        ang = 2 * np.pi * u[:, None] * freqs[None, :]
        parts += [np.sin(ang), np.cos(ang)]
    code = np.concatenate(parts, axis=1)[:, :channels]
    return np.pad(code, ((0, 0), (0, channels - code.shape[1]))).astype(np.float32)


class AddedKVAttention(nn.Module):
    """diffusers' ``Attention`` with ``added_kv_proj_dim`` run by ``AttnAddedKVProcessor``, plus reference sharing.

    With ``sharing`` given the batch is ``[target; reference]`` (two equal halves): the reference half attends as
    usual, the target half as in ``shared_added_kv_attention`` when ``sharing.shares(layer, level)``.
    ``drop_reference`` (a sharing layer only): return the target half alone; the reference's own attention output
    is then not computed (its queries, keys and values still are: the target needs them).
    """

    heads: int
    dim_head: int
    groups: int
    cross_norm: bool
    layer: str  # the diffusers module path, e.g. "down_blocks.1.attentions.0"
    level: int
    positions: bool = False  # UNetConfig.attention_positions

    @nn.compact
    def __call__(
        self,
        x: Float[Array, "B H W C"],
        text: Float[Array, "B L D"],
        sharing: Sharing | None = None,
        drop_reference: bool = False,
    ) -> Float[Array, "B2 H W C"]:
        b, hgt, wid, c = x.shape
        inner = self.heads * self.dim_head
        h = _group_norm(self.groups, 1e-5, "group_norm")(x).reshape(b, hgt * wid, c)
        if self.cross_norm:
            text = _group_norm(32, 1e-5, "norm_cross")(text)

        def heads(y: Array) -> Array:
            return y.reshape(y.shape[0], y.shape[1], self.heads, self.dim_head).transpose(0, 2, 1, 3)

        q_in, k_in = nn.Dense(inner, name="to_q")(h), nn.Dense(inner, name="to_k")(h)
        if self.positions:  # queries and keys also see where their token is (the same code for the reference)
            code = jnp.asarray(position_code(hgt, wid, c), h.dtype)
            zeros = nn.initializers.zeros
            q_in = q_in + nn.Dense(inner, use_bias=False, kernel_init=zeros, name="to_q_pos")(code)
            k_in = k_in + nn.Dense(inner, use_bias=False, kernel_init=zeros, name="to_k_pos")(code)
        q, k = heads(q_in), heads(k_in)
        v = heads(nn.Dense(inner, name="to_v")(h))
        k_txt = heads(nn.Dense(inner, name="add_k_proj")(text))
        v_txt = heads(nn.Dense(inner, name="add_v_proj")(text))
        scale = self.dim_head**-0.5
        if sharing is not None and sharing.shares(self.layer, self.level):
            n = b // 2
            out_t = shared_added_kv_attention(
                q[:n], k_txt[:n], v_txt[:n], k[:n], v[:n], q[n:], k[n:], v[n:], scale=scale, sharing=sharing,
                grid=(hgt, wid),
            )
            if drop_reference:
                out, x, b = out_t, x[:n], n
            else:
                out_r = added_kv_attention(q[n:], k_txt[n:], v_txt[n:], k[n:], v[n:], scale=scale)
                out = jnp.concatenate([out_t, out_r], axis=0)
        else:
            assert not drop_reference, f"{self.layer}: drop_reference needs a layer that shares"
            out = added_kv_attention(q, k_txt, v_txt, k, v, scale=scale)
        out = out.transpose(0, 2, 1, 3).reshape(b, hgt * wid, inner)
        out = nn.Dense(c, name="to_out_0")(out)
        return out.reshape(b, hgt, wid, c) + x


class _BlockBase(nn.Module):
    """Shared constructors of a block's resnets and attention layers from the U-Net config."""

    config: UNetConfig
    index: int  # position of the block in down_blocks / up_blocks

    def resnet(self, out_channels: int, name: str, **kw) -> ResnetBlock:
        c = self.config
        return ResnetBlock(
            out_channels=out_channels,
            groups=c.norm_num_groups,
            eps=c.norm_eps,
            act=c.act_fn,
            time_scale_shift=c.resnet_time_scale_shift,
            skip_time_act=c.resnet_skip_time_act,
            output_scale_factor=kw.pop("output_scale_factor", c.resnet_out_scale_factor),
            name=name,
            **kw,
        )

    def attention(self, channels: int, head_dim: int, path: str, level: int, name: str) -> AddedKVAttention:
        c = self.config
        return AddedKVAttention(
            heads=channels // head_dim,
            dim_head=head_dim,
            groups=c.norm_num_groups,
            cross_norm=c.cross_attention_norm == "group_norm",
            layer=path,
            level=level,
            positions=c.attention_positions,
            name=name,
        )


class DownBlock(_BlockBase):
    """``ResnetDownsampleBlock2D`` or ``SimpleCrossAttnDownBlock2D`` (resnet [+ attention] per layer, resnet-down)."""

    @nn.compact
    def __call__(
        self,
        h: Float[Array, "B H W Ci"],
        temb: Float[Array, "B T"],
        text: Float[Array, "B L D"],
        sharing: Sharing | None,
        drop_after: str | None = None,
    ) -> tuple[Float[Array, "B H2 W2 Co"], list[Float[Array, "B _ _ Co"]]]:
        """``drop_after``: the path of the attention layer after which only the target half goes on."""
        c, i = self.config, self.index
        out_ch = c.block_out_channels[i]
        with_attn = c.down_block_types[i] == "SimpleCrossAttnDownBlock2D"
        skips = []
        for j in range(c.layers_per_block[i]):
            h = self.resnet(out_ch, f"resnets_{j}")(h, temb)
            if with_attn:
                path = f"down_blocks.{i}.attentions.{j}"
                drop = path == drop_after
                h = self.attention(out_ch, c.attention_head_dim[i], path, i, f"attentions_{j}")(h, text, sharing, drop)
                if drop:
                    temb, text, sharing = temb[: h.shape[0]], text[: h.shape[0]], None
            skips.append(h)
        if i < c.num_levels - 1:
            h = self.resnet(out_ch, "downsamplers_0", down=True)(h, temb)
            skips.append(h)
        return h, skips


class MidBlock(_BlockBase):
    """``UNetMidBlock2DSimpleCrossAttn`` with one attention layer: resnet, attention, resnet."""

    @nn.compact
    def __call__(
        self,
        h: Float[Array, "B H W C"],
        temb: Float[Array, "B T"],
        text: Float[Array, "B L D"],
        sharing: Sharing | None,
        drop_after: str | None = None,
    ) -> Float[Array, "B2 H W C"]:
        """``drop_after``: ``"mid_block.attentions.0"`` to go on with the target half only after the attention."""
        c = self.config
        ch, level = c.block_out_channels[-1], c.num_levels - 1
        scale = c.mid_block_scale_factor
        h = self.resnet(ch, "resnets_0", output_scale_factor=scale)(h, temb)
        path = "mid_block.attentions.0"
        h = self.attention(ch, c.attention_head_dim[-1], path, level, "attentions_0")(h, text, sharing, path == drop_after)
        return self.resnet(ch, "resnets_1", output_scale_factor=scale)(h, temb[: h.shape[0]])


class UpBlock(_BlockBase):
    """``ResnetUpsampleBlock2D`` or ``SimpleCrossAttnUpBlock2D`` (skip-concat resnet [+ attention], resnet-up)."""

    @nn.compact
    def __call__(
        self,
        h: Float[Array, "B H W Ci"],
        skips: list[Float[Array, "B H W _"]],
        temb: Float[Array, "B T"],
        text: Float[Array, "B L D"],
        sharing: Sharing | None,
        drop_after: str | None = None,
    ) -> Float[Array, "B2 H2 W2 Co"]:
        """``drop_after``: the path of the attention layer after which only the target half goes on."""
        c, i = self.config, self.index
        n = c.num_levels
        out_ch = c.block_out_channels[n - 1 - i]
        with_attn = c.up_block_types[i] == "SimpleCrossAttnUpBlock2D"
        head_dim = c.attention_head_dim[i]  # diffusers indexes this list unreversed in the up path
        for j, skip in enumerate(skips):
            h = jnp.concatenate([h, skip[: h.shape[0]]], axis=-1)
            h = self.resnet(out_ch, f"resnets_{j}")(h, temb)
            if with_attn:
                path = f"up_blocks.{i}.attentions.{j}"
                drop = path == drop_after
                h = self.attention(out_ch, head_dim, path, n - 1 - i, f"attentions_{j}")(h, text, sharing, drop)
                if drop:
                    temb, text, sharing = temb[: h.shape[0]], text[: h.shape[0]], None
        if i < n - 1:
            h = self.resnet(out_ch, "upsamplers_0", up=True)(h, temb)
        return h


class TextTimeEmbedding(nn.Module):
    """diffusers' ``TextTimeEmbedding``: LayerNorm, IF's attention pooling, projection, LayerNorm."""

    time_embed_dim: int
    num_heads: int

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"]) -> Float[Array, "B T"]:
        x = nn.LayerNorm(epsilon=1e-5, use_fast_variance=False, name="norm1")(x)
        x = AttentionPooling(self.num_heads, name="pool")(x)
        x = nn.Dense(self.time_embed_dim, name="proj")(x)
        return nn.LayerNorm(epsilon=1e-5, use_fast_variance=False, name="norm2")(x)


class AttentionPooling(nn.Module):
    """IF's attention pooling: a mean + positional class token attends over ``[class, tokens]``."""

    num_heads: int

    @nn.compact
    def __call__(self, x: Float[Array, "B L D"]) -> Float[Array, "B D"]:
        b, _, d = x.shape
        dph = d // self.num_heads
        pos = self.param("positional_embedding", lambda k, s: jax.random.normal(k, s) / d**0.5, (1, d))
        cls = x.mean(axis=1, keepdims=True) + pos.astype(x.dtype)
        x = jnp.concatenate([cls, x], axis=1)

        def heads(y: Array) -> Array:
            return y.reshape(b, -1, self.num_heads, dph)

        q = heads(nn.Dense(d, name="q_proj")(cls))
        k = heads(nn.Dense(d, name="k_proj")(x))
        v = heads(nn.Dense(d, name="v_proj")(x))
        s = jnp.asarray(1 / math.sqrt(math.sqrt(dph)), x.dtype)
        w = jnp.einsum("bqhc,bkhc->bhqk", q * s, k * s)
        w = jax.nn.softmax(w.astype(jnp.float32), axis=-1).astype(w.dtype)
        a = jnp.einsum("bhqk,bkhc->bqhc", w, v)
        return a.reshape(b, d)


class TimestepEmbedding(nn.Module):
    """diffusers' ``TimestepEmbedding``: linear, activation, linear, optional post-activation."""

    dim: int
    act: str
    post_act: str | None

    @nn.compact
    def __call__(self, x: Float[Array, "B C"]) -> Float[Array, "B T"]:
        x = nn.Dense(self.dim, name="linear_1")(x)
        x = nn.Dense(self.dim, name="linear_2")(_ACT[self.act](x))
        return _ACT[self.post_act](x) if self.post_act else x


class UNetModule(nn.Module):
    """The whole ``UNet2DConditionModel`` forward for IF's configuration, NHWC."""

    config: UNetConfig

    @nn.compact
    def __call__(
        self,
        x: Float[Array, "B H W Cin"],
        t: Float[Array, " B"],
        text: Float[Array, "B L D"],
        sharing: Sharing | None = None,
        target_only: bool = False,
    ) -> Float[Array, "B H W Cout"]:
        """With ``sharing`` the batch is ``[target; reference]``. ``target_only``: return only the target half's
        output and carry the reference half only as far as the last attention layer that shares (the reference's
        later layers cannot change the target's output); otherwise both halves, ``(2B, H, W, Cout)``."""
        c = self.config
        dtype = x.dtype
        stop = _reference_stop(c, sharing) if target_only and sharing is not None else None
        half = x.shape[0] // 2
        if stop == ("start", None):  # no layer shares: the reference cannot change the target at all
            x, t, text, sharing = x[:half], t[:half], text[:half], None
        drop = stop[1] if stop is not None else None
        if c.center_input_sample:
            x = 2 * x - 1.0
        t_emb = timestep_embedding(
            t, c.block_out_channels[0], flip_sin_to_cos=c.flip_sin_to_cos, freq_shift=c.freq_shift
        ).astype(dtype)
        emb = TimestepEmbedding(c.time_embed_dim, c.act_fn, c.timestep_post_act, name="time_embedding")(t_emb)
        if c.addition_embed_type == "text":
            emb = emb + TextTimeEmbedding(c.time_embed_dim, c.addition_embed_type_num_heads, name="add_embedding")(text)
        if c.time_embedding_act_fn is not None:
            emb = _ACT[c.time_embedding_act_fn](emb)
        if c.encoder_hid_dim_type == "text_proj":
            text = nn.Dense(c.cross_attention_dim, name="encoder_hid_proj")(text)

        h = _conv(c.block_out_channels[0], c.conv_in_kernel, "conv_in")(x)
        skips = [h]
        for i in range(c.num_levels):
            here = stop is not None and stop[0] == ("down", i)
            h, block_skips = DownBlock(c, i, name=f"down_blocks_{i}")(h, emb, text, sharing, drop if here else None)
            skips.extend(block_skips)
            if here:
                skips, emb, text, sharing = _target_half(half, skips, emb, text)
        here = stop is not None and stop[0] == ("mid", 0)
        h = MidBlock(c, 0, name="mid_block")(h, emb, text, sharing, drop if here else None)
        if here:
            skips, emb, text, sharing = _target_half(half, skips, emb, text)
        for i in range(c.num_levels):
            n_res = c.layers_per_block[c.num_levels - 1 - i] + 1
            block_skips, skips = skips[-n_res:], skips[:-n_res]
            here = stop is not None and stop[0] == ("up", i)
            h = UpBlock(c, i, name=f"up_blocks_{i}")(h, block_skips[::-1], emb, text, sharing, drop if here else None)
            if here:
                skips, emb, text, sharing = _target_half(half, skips, emb, text)
        h = _ACT[c.act_fn](_group_norm(c.norm_num_groups, c.norm_eps, "conv_norm_out")(h))
        return _conv(c.out_channels, c.conv_out_kernel, "conv_out")(h)


def _target_half(half: int, skips: list, emb: Array, text: Array) -> tuple[list, Array, Array, None]:
    """The skips, embedding and text states of the target half only (those already halved stay), no more sharing."""
    return [s[:half] for s in skips], emb[:half], text[:half], None


def _reference_stop(config: UNetConfig, sharing: Sharing) -> tuple:
    """``(block, path)`` of the last attention layer that shares — block ``("down", i)``, ``("mid", 0)`` or
    ``("up", i)`` — or ``("start", None)`` when none shares: where a target-only forward drops the reference half
    (the reference's output at that layer is not computed; nothing after it can reach the target)."""
    stop: tuple = ("start", None)
    for path, level in attention_layers(config):
        if sharing.shares(path, level):
            kind, _, rest = path.partition(".")
            block = ("mid", 0) if kind == "mid_block" else ("down" if kind == "down_blocks" else "up", int(rest.split(".")[0]))
            stop = (block, path)
    return stop


def attention_layers(config: UNetConfig) -> tuple[tuple[str, int], ...]:
    """``(diffusers path, resolution level)`` of every attention layer, in forward order."""
    out = []
    n = config.num_levels
    for i, kind in enumerate(config.down_block_types):
        if kind == "SimpleCrossAttnDownBlock2D":
            out += [(f"down_blocks.{i}.attentions.{j}", i) for j in range(config.layers_per_block[i])]
    out.append(("mid_block.attentions.0", n - 1))
    for i, kind in enumerate(config.up_block_types):
        if kind == "SimpleCrossAttnUpBlock2D":
            out += [(f"up_blocks.{i}.attentions.{j}", n - 1 - i) for j in range(config.layers_per_block[n - 1 - i] + 1)]
    return tuple(out)
