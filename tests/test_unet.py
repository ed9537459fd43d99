"""IF U-Net port: parity with diffusers (snapshots written by diffusers, read by ``load_unet``), completeness against
the real IF-I-XL tensor list, snapshot errors, saving, and reference-shared attention against a torch processor.

Relative error is ``max|ours − torch| / max|torch|``. Torch models are built once per module; inputs are NHWC for
us and NCHW for diffusers.
"""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from diffusers import UNet2DConditionModel
from diffusers.models.attention_processor import AttnAddedKVProcessor
from diffusers.models.embeddings import get_timestep_embedding

from conftest import SHARED_REFERENCE
from posealign_jax.models import (
    CheckpointError,
    Reference,
    Sharing,
    UNet,
    load_unet,
    save_unet,
    unet_from_config,
    unet_from_state_dict,
    unet_param_shapes,
    unet_state_dict,
    with_attention_positions,
)
from posealign_jax.models._attention import _query_chunk, _softmax_attention, _two_set_attention
from posealign_jax.models._checkpoint import read_safetensors, write_safetensors
from posealign_jax.models._conv import winograd_plan
from posealign_jax.models._unet_blocks import timestep_embedding

PARITY_RTOL = 1e-4  # acceptance: float32 parity with diffusers
SAME_RTOL = 1e-6  # two of our own computations that should agree up to float32 rounding

# IF-I-XL's topology (block types, 3 layers per block, scale-shift, text_proj, text pooling, group-norm cross
# norm) at tiny widths: 2 channels per norm group, encoder_hid_dim != cross_attention_dim.
IF_XL_TINY = {
    "sample_size": 16,
    "in_channels": 3,
    "out_channels": 6,
    "block_out_channels": [16, 32, 48, 64],
    "layers_per_block": 3,
    "down_block_types": ["ResnetDownsampleBlock2D"] + ["SimpleCrossAttnDownBlock2D"] * 3,
    "mid_block_type": "UNetMidBlock2DSimpleCrossAttn",
    "up_block_types": ["SimpleCrossAttnUpBlock2D"] * 3 + ["ResnetUpsampleBlock2D"],
    "norm_num_groups": 8,
    "attention_head_dim": 8,
    "cross_attention_dim": 64,
    "encoder_hid_dim": 40,
    "encoder_hid_dim_type": "text_proj",
    "addition_embed_type": "text",
    "addition_embed_type_num_heads": 4,
    "cross_attention_norm": "group_norm",
    "resnet_time_scale_shift": "scale_shift",
    "act_fn": "gelu",
    "norm_eps": 1e-5,
}

# diffusers' own IF test dummy (tests/pipelines/deepfloyd_if/__init__.py, _get_dummy_components).
IF_DUMMY = {
    "sample_size": 32,
    "layers_per_block": 1,
    "block_out_channels": [32, 64],
    "down_block_types": ["ResnetDownsampleBlock2D", "SimpleCrossAttnDownBlock2D"],
    "mid_block_type": "UNetMidBlock2DSimpleCrossAttn",
    "up_block_types": ["SimpleCrossAttnUpBlock2D", "ResnetUpsampleBlock2D"],
    "in_channels": 3,
    "out_channels": 6,
    "cross_attention_dim": 32,
    "encoder_hid_dim": 32,
    "attention_head_dim": 8,
    "addition_embed_type": "text",
    "addition_embed_type_num_heads": 2,
    "cross_attention_norm": "group_norm",
    "resnet_time_scale_shift": "scale_shift",
    "act_fn": "gelu",
}

# A small three-level net with attention at levels 1 and 2, for the sharing variants (cheap to compile).
SHARE_SMALL = {
    **IF_XL_TINY,
    "block_out_channels": [16, 32, 48],
    "layers_per_block": 1,
    "down_block_types": ["ResnetDownsampleBlock2D", "SimpleCrossAttnDownBlock2D", "SimpleCrossAttnDownBlock2D"],
    "up_block_types": ["SimpleCrossAttnUpBlock2D", "SimpleCrossAttnUpBlock2D", "ResnetUpsampleBlock2D"],
    "cross_attention_dim": 32,
    "encoder_hid_dim": 24,
    "addition_embed_type_num_heads": 2,
}

# wide enough that its 3×3 convolutions take the Winograd path on CPU at 16² with a batch of 4 (models/_conv.py)
WIDE_WINOGRAD = {**IF_DUMMY, "block_out_channels": [128, 256], "cross_attention_dim": 256, "attention_head_dim": 64}

CONFIGS = {"if_xl_tiny": IF_XL_TINY, "if_dummy": IF_DUMMY}
ALL_CONFIGS = {**CONFIGS, "share_small": SHARE_SMALL, "wide_winograd": WIDE_WINOGRAD}
TEXT_LEN = 7


def rel_err(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    return float(np.abs(ours - ref).max() / np.abs(ref).max())


def torch_unet(config: dict, seed: int = 0) -> UNet2DConditionModel:
    torch.manual_seed(seed)
    model = UNet2DConditionModel(**config).eval()
    # diffusers' default init leaves resnet outputs and embeddings near trivial; perturb every tensor so each path
    # of the network carries signal into the output.
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    model.set_attn_processor(AttnAddedKVProcessor())
    return model


def inputs(config: dict, *, seed: int, batch: int = 2, size: int = 16):
    rng = np.random.default_rng(seed)
    text_dim = config.get("encoder_hid_dim") or config["cross_attention_dim"]
    x = rng.uniform(-1, 1, (batch, size, size, config["in_channels"])).astype(np.float32)
    t = rng.integers(0, 1000, batch).astype(np.float32)
    text = rng.standard_normal((batch, TEXT_LEN, text_dim)).astype(np.float32)
    return x, t, text


def torch_forward(model, x, t, text) -> np.ndarray:
    with torch.no_grad():
        out = model(
            torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2))), torch.from_numpy(t), torch.from_numpy(text)
        ).sample
    return out.numpy().transpose(0, 2, 3, 1)


@jax.jit
def jit_forward(unet, x, t, text):
    return unet(x, t, text)


@jax.jit
def jit_shared(unet, x, t, text, reference, sharing):
    return unet(x, t, text, reference=reference, sharing=sharing, return_reference=True)


@jax.jit
def jit_shared_target(unet, x, t, text, reference, sharing):
    return unet(x, t, text, reference=reference, sharing=sharing)


class Built:
    """A diffusers model saved with ``save_pretrained``, its output on fixed inputs, and our U-Net loaded from it."""

    def __init__(self, name, config, folder):
        self.name, self.config, self.folder = name, config, folder
        self.model = torch_unet(config)
        self.model.save_pretrained(folder)
        self.args = inputs(config, seed=1)
        self.torch_out = torch_forward(self.model, *self.args)
        self.unet = load_unet(folder)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """``built(name)``: the ``Built`` case for ``name`` in ``ALL_CONFIGS``, made once per module."""
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = Built(name, ALL_CONFIGS[name], tmp_path_factory.mktemp(name))
        return cache[name]

    return get


# --- parity --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(CONFIGS))
def test_parity_with_diffusers_jit(built, name):
    case = built(name)
    out = jit_forward(case.unet, *case.args)
    assert out.shape == case.torch_out.shape and out.dtype == jnp.float32
    assert rel_err(out, case.torch_out) <= PARITY_RTOL


@pytest.mark.parametrize(
    "name",
    # op-by-op, the XL topology compiles ~2000 small XLA programs (1.5 min on this shared 2-core CPU): slow suite
    ["if_dummy", pytest.param("if_xl_tiny", marks=pytest.mark.slow)],
)
def test_parity_with_diffusers_without_jit(built, name):
    case = built(name)
    out = case.unet(*case.args)
    assert rel_err(out, case.torch_out) <= PARITY_RTOL


def test_parity_at_64px_where_attention_runs_chunked(built):
    # at 64×64 the dummy's attention has 32×32 = 1024 image tokens: the chunked attention path (as IF-I-XL at 64²)
    case = built("if_dummy")
    x, t, text = inputs(IF_DUMMY, seed=8, batch=1, size=64)
    assert _query_chunk(32 * 32, 32 * 32 + TEXT_LEN) is not None
    assert rel_err(jit_forward(case.unet, x, t, text), torch_forward(case.model, x, t, text)) <= PARITY_RTOL


def test_parity_where_convolutions_run_winograd(built):
    case = built("wide_winograd")
    x, t, text = inputs(WIDE_WINOGRAD, seed=9, batch=4, size=16)
    # the first level's 3×3 convolutions (16² × 128 channels, batch 4: 256 tiles) take the Winograd path, the second
    # level's (8² × 256: 64 tiles) XLA's: both paths in one forward
    assert winograd_plan(x.shape[:3] + (128,), 128, (3, 3), jnp.float32) is not None
    assert winograd_plan((4, 8, 8, 256), 256, (3, 3), jnp.float32) is None
    assert rel_err(jit_forward(case.unet, x, t, text), torch_forward(case.model, x, t, text)) <= PARITY_RTOL


def test_pretransformed_winograd_weights_keep_parity(built):
    """``with_winograd_weights``: a cache for exactly the 3×3 kernels the Winograd path can take, and the same forward
    (to diffusers' parity, and to round-off of the plain one)."""
    case = built("wide_winograd")
    x, t, text = inputs(WIDE_WINOGRAD, seed=9, batch=4, size=16)
    fast = case.unet.with_winograd_weights()
    cached = {"/".join(str(getattr(k, "key", k)) for k in path[:-1])
              for path, _ in jax.tree_util.tree_flatten_with_path(fast.winograd)[0]}
    kernels = {"/".join(str(getattr(k, "key", k)) for k in path[:-1]): leaf.shape
               for path, leaf in jax.tree_util.tree_flatten_with_path(case.unet.params)[0]
               if getattr(path[-1], "key", None) == "kernel"}
    want = {name for name, shape in kernels.items() if len(shape) == 4 and shape[:2] == (3, 3) and min(shape[2:]) >= 128}
    assert cached == want and len(want) > 0
    plain = jit_forward(case.unet, x, t, text)
    out = jit_forward(fast, x, t, text)
    assert rel_err(out, torch_forward(case.model, x, t, text)) <= PARITY_RTOL
    assert rel_err(out, plain) <= 1e-5
    # (gradients through the cache: tests/test_conv.py, at the layer, orders 1 and 2)


def test_loaded_unet_is_a_pytree_of_parameters_only(built):
    case = built("if_xl_tiny")
    unet = case.unet
    leaves = jax.tree.leaves(unet)
    assert len(leaves) == len(case.model.state_dict())
    assert all(leaf.dtype == jnp.float32 for leaf in leaves)
    rebuilt = jax.tree.map(lambda a: a, unet)
    assert isinstance(rebuilt, UNet) and rebuilt.config == unet.config
    with pytest.raises(dataclasses.FrozenInstanceError):
        unet.params = None


def test_timestep_embedding_matches_diffusers():
    t = np.array([0.0, 1.0, 17.0, 499.0, 999.0], np.float32)
    for dim, flip, shift in ((16, True, 0), (704, True, 0), (33, False, 1)):
        ours = timestep_embedding(jnp.asarray(t), dim, flip_sin_to_cos=flip, freq_shift=shift)
        ref = get_timestep_embedding(torch.from_numpy(t), dim, flip_sin_to_cos=flip, downscale_freq_shift=shift)
        # torch's float32 exp is not always correctly rounded (ours is): one ulp of a frequency times t ≤ 999
        # moves the angle by ≤ 6e-5, which bounds the difference.
        assert np.abs(np.asarray(ours) - ref.numpy()).max() < 1e-4


def test_fp16_and_sharded_snapshots_load(tmp_path):
    model = torch_unet(IF_DUMMY, seed=3)
    model.half().save_pretrained(tmp_path / "fp16", variant="fp16")
    model.float().save_pretrained(tmp_path / "sharded", max_shard_size="100KB")
    assert (tmp_path / "sharded" / "diffusion_pytorch_model.safetensors.index.json").is_file()
    assert (tmp_path / "fp16" / "diffusion_pytorch_model.fp16.safetensors").is_file()
    args = inputs(IF_DUMMY, seed=4)
    ref = torch_forward(model, *args)  # the weights are fp16-rounded by the round trip through half()
    loaded = {folder: load_unet(tmp_path / folder, dtype=jnp.float32) for folder in ("fp16", "sharded")}
    for folder, unet in loaded.items():
        assert rel_err(jit_forward(unet, *args), ref) <= PARITY_RTOL, folder
    half = load_unet(tmp_path / "fp16", dtype=jnp.float16)
    assert half.dtype == np.float16 and all(p.dtype == jnp.float16 for p in jax.tree.leaves(half))
    full = jax.tree.leaves(loaded["sharded"])
    assert all(np.array_equal(np.asarray(a, np.float32), b) for a, b in zip(jax.tree.leaves(half), full))


def test_pipeline_root_with_unet_subfolder(tmp_path):
    model = torch_unet(IF_DUMMY, seed=6)
    model.save_pretrained(tmp_path / "unet")
    (tmp_path / "model_index.json").write_text("{}")
    args = inputs(IF_DUMMY, seed=6)
    assert rel_err(jit_forward(load_unet(tmp_path), *args), torch_forward(model, *args)) <= PARITY_RTOL


def test_chunked_long_attention_equals_the_full_softmax():
    rng = np.random.default_rng(0)
    q, k, v = (jnp.asarray(rng.standard_normal(shape), jnp.float32) for shape in ((2, 2, 1024, 8), (2, 2, 1040, 8), (2, 2, 1040, 8)))
    bias = jnp.concatenate([jnp.zeros(1040 - 1024), jnp.full(1024, -jnp.inf)])  # reference columns switched off
    assert _query_chunk(1024, 1040) == 256 and _query_chunk(1024, 2064) == 128 and _query_chunk(64, 71) is None
    for b in (None, jnp.asarray(rng.standard_normal(1040), jnp.float32), bias):
        full = _softmax_attention(q, k, v, scale=0.3, bias=b, chunk=1024)
        for chunk in (None, 64):
            assert rel_err(_softmax_attention(q, k, v, scale=0.3, bias=b, chunk=chunk), full) <= 10 * SAME_RTOL


def test_two_key_set_attention_equals_the_softmax_over_the_concatenated_keys():
    # the shared attention's form: one softmax over [k1, k2] with a log-bias on k2's columns, never concatenated
    rng = np.random.default_rng(1)
    shapes = ((2, 2, 1024, 8), (2, 2, 1040, 8), (2, 2, 1040, 8), (2, 2, 1024, 8), (2, 2, 1024, 8))
    q, k1, v1, k2, v2 = (jnp.asarray(rng.standard_normal(s), jnp.float32) for s in shapes)
    keys, values = jnp.concatenate([k1, k2], axis=2), jnp.concatenate([v1, v2], axis=2)
    assert _query_chunk(1024, 2064) == 128
    for b in (0.0, -1.7, 2.5, -jnp.inf):
        bias = jnp.concatenate([jnp.zeros(1040), jnp.full(1024, b)])
        full = _softmax_attention(q, keys, values, scale=0.3, bias=bias, chunk=1024)
        for chunk in (None, 1024, 64):
            got = _two_set_attention(q, k1, v1, k2, v2, scale=0.3, log_bias=jnp.float32(b), chunk=chunk)
            assert rel_err(got, full) <= 10 * SAME_RTOL, (b, chunk)
    # -inf: exactly the attention over the first set alone
    alone = _softmax_attention(q, k1, v1, scale=0.3, chunk=1024)
    assert rel_err(_two_set_attention(q, k1, v1, k2, v2, scale=0.3, log_bias=jnp.float32(-jnp.inf)), alone) <= 10 * SAME_RTOL


def test_locality_draws_each_target_token_from_the_reference_at_its_own_place():
    from posealign_jax.models._attention import locality_bias

    rng = np.random.default_rng(2)
    h = w = 8
    n = h * w
    q = jnp.asarray(rng.standard_normal((1, 2, n, 4)), jnp.float32)
    k1, v1 = (jnp.asarray(rng.standard_normal((1, 2, 5, 4)), jnp.float32) for _ in range(2))
    k2 = jnp.zeros((1, 2, n, 4), jnp.float32)  # the reference's keys say nothing: only the prior can place it
    v2 = jnp.broadcast_to(jnp.eye(n, dtype=jnp.float32)[None, None], (1, 2, n, n))  # value q: one-hot of q
    v1p = jnp.zeros((1, 2, 5, n), jnp.float32)
    got = _two_set_attention(q, k1, v1p, k2, v2, scale=0.5, log_bias=jnp.float32(3.0), bias2=locality_bias(h, w, 0.05))
    assert np.array_equal(np.asarray(got.argmax(-1))[0, 0], np.arange(n))  # token p draws most from reference p
    # chunked = unchunked with the bias, and a very wide prior = none
    qq, kk1, vv1, kk2, vv2 = (jnp.asarray(rng.standard_normal(sh), jnp.float32) for sh in
                              ((1, 2, 256, 8), (1, 2, 270, 8), (1, 2, 270, 8), (1, 2, 256, 8), (1, 2, 256, 8)))
    b2 = locality_bias(16, 16, 0.1)
    full = _two_set_attention(qq, kk1, vv1, kk2, vv2, scale=0.3, log_bias=jnp.float32(0.5), bias2=b2, chunk=256)
    for chunk in (None, 64, 16):
        got = _two_set_attention(qq, kk1, vv1, kk2, vv2, scale=0.3, log_bias=jnp.float32(0.5), bias2=b2, chunk=chunk)
        assert rel_err(got, full) <= 10 * SAME_RTOL, chunk
    wide = _two_set_attention(qq, kk1, vv1, kk2, vv2, scale=0.3, log_bias=jnp.float32(0.5), bias2=locality_bias(16, 16, 1e4))
    plain = _two_set_attention(qq, kk1, vv1, kk2, vv2, scale=0.3, log_bias=jnp.float32(0.5))
    assert rel_err(wide, plain) <= 1e-5
    for bad in (0.0, -1.0, float("nan"), True, "0.1"):
        with pytest.raises(ValueError, match="locality"):
            Sharing(locality=bad)


# --- completeness --------------------------------------------------------------------------------------------


def test_if_i_xl_abstract_build_has_exactly_the_reference_tensors():
    config = json.loads((SHARED_REFERENCE / "if_i_xl_unet_config.json").read_text())
    expected = {}
    for line in (SHARED_REFERENCE / "if_i_xl_unet_state_dict_keys.txt").read_text().splitlines():
        name, shape = line.split("\t")
        expected[name] = tuple(int(d) for d in shape.strip("()").split(",") if d.strip())
    found = unet_param_shapes(config)
    assert len(expected) == 775
    assert sorted(found) == sorted(expected)
    assert {k: found[k] for k in expected} == expected
    assert sum(math.prod(s) for s in found.values()) == 4_304_695_110


# --- snapshot errors -----------------------------------------------------------------------------------------


def corrupt_copy(src, dst, edit_state=None, edit_config=None):
    dst.mkdir()
    config = json.loads((src / "config.json").read_text())
    if edit_config:
        edit_config(config)
    (dst / "config.json").write_text(json.dumps(config))
    state = read_safetensors(src / "diffusion_pytorch_model.safetensors")
    if edit_state:
        edit_state(state)
    write_safetensors(dst / "diffusion_pytorch_model.safetensors", state)
    return dst


def test_mismatched_snapshot_gives_one_error_listing_everything(built, tmp_path):
    def edit(state):
        del state["mid_block.attentions.0.to_q.weight"]
        state["down_blocks.0.resnets.0.conv1.weight"] = state["down_blocks.0.resnets.0.conv1.weight"][:, :8]
        state["up_blocks.1.resnets.0.norm1.bias"] = np.zeros(state["up_blocks.1.resnets.0.norm1.bias"].shape, np.int32)
        state["extra.weight"] = np.zeros(3, np.float32)

    folder = corrupt_copy(built("if_xl_tiny").folder, tmp_path / "bad", edit_state=edit)
    with pytest.raises(CheckpointError) as err:
        load_unet(folder)
    msg = str(err.value)
    assert str(folder) in msg and "4 problems" in msg
    assert "missing (1)" in msg and "mid_block.attentions.0.to_q.weight" in msg
    assert "unexpected (1)" in msg and "extra.weight" in msg
    assert "wrong shape (1)" in msg and "down_blocks.0.resnets.0.conv1.weight: found (16, 8, 3, 3), expected (16, 16, 3, 3)" in msg
    assert "wrong dtype (1)" in msg and "up_blocks.1.resnets.0.norm1.bias: found int32" in msg


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("class_embed_type", "timestep"),
        ("down_block_types", ["CrossAttnDownBlock2D", "SimpleCrossAttnDownBlock2D", "SimpleCrossAttnDownBlock2D", "SimpleCrossAttnDownBlock2D"]),
        ("mid_block_type", "UNetMidBlock2DCrossAttn"),
        ("only_cross_attention", True),
        ("time_embedding_type", "fourier"),
        ("cross_attention_norm", "layer_norm"),
        ("act_fn", "softplus"),
        ("some_future_option", 1),
    ],
)
def test_unsupported_config_option_is_named(built, tmp_path, option, value):
    folder = corrupt_copy(built("if_xl_tiny").folder, tmp_path / "bad", edit_config=lambda c: c.__setitem__(option, value))
    with pytest.raises(CheckpointError, match=f"{option}") as err:
        load_unet(folder)
    assert "config.json" in str(err.value)
    with pytest.raises(ValueError, match=option):
        unet_from_config({**IF_XL_TINY, option: value}, key=jax.random.key(0))


def test_truncated_weight_file_and_missing_weights(built, tmp_path):
    bad = corrupt_copy(built("if_dummy").folder, tmp_path / "bad")
    data = (bad / "diffusion_pytorch_model.safetensors").read_bytes()
    (bad / "diffusion_pytorch_model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_unet(bad)
    (bad / "diffusion_pytorch_model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="no weights found"):
        load_unet(bad)


def test_bad_inputs_are_rejected_with_their_shapes(built):
    unet = built("if_xl_tiny").unet
    x, t, text = inputs(IF_XL_TINY, seed=2)
    with pytest.raises(ValueError, match=r"multiples of 8.*\(12, 12\)"):
        unet(x[:, :12, :12], t, text)
    with pytest.raises(ValueError, match=r"NHWC"):
        unet(x.transpose(0, 3, 1, 2), t, text)
    with pytest.raises(ValueError, match=r"text_states must be \(B=2, L, 40\)"):
        unet(x, t, text[..., :8])
    with pytest.raises(ValueError, match=r"t must be"):
        unet(x, t[:1], text)
    with pytest.raises(ValueError, match=r"unknown attention layer"):
        unet(x, t, text, reference=Reference(x, t, text), sharing=Sharing(layers=("down_blocks.0.attentions.0",)))
    with pytest.raises(ValueError, match=r"levels"):
        unet(x, t, text, reference=Reference(x, t, text), sharing=Sharing(levels=(4,)))
    with pytest.raises(ValueError, match=r"reference batch must match"):
        unet(x, t, text, reference=Reference(x[:1], t[:1], text[:1]))
    with pytest.raises(ValueError, match=r"log_bias"):
        Sharing(log_bias=float("nan"))


# --- init and save --------------------------------------------------------------------------------------------


def test_random_init_saves_a_snapshot_diffusers_and_we_read(tmp_path):
    unet = unet_from_config(IF_DUMMY, key=jax.random.key(7))
    assert sorted(unet_state_dict(unet)) == sorted(unet_param_shapes(IF_DUMMY))
    folder = save_unet(tmp_path / "snap", unet)
    again = load_unet(folder)
    assert again.config == unet.config
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(unet)))
    model = UNet2DConditionModel.from_pretrained(folder).eval()
    model.set_attn_processor(AttnAddedKVProcessor())
    args = inputs(IF_DUMMY, seed=5)
    assert rel_err(jit_forward(unet, *args), torch_forward(model, *args)) <= PARITY_RTOL
    back = unet_from_state_dict(IF_DUMMY, model.state_dict())
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(unet)))


# --- reference-shared attention ------------------------------------------------------------------------------


def torch_adain(x, ref, eps=1e-5):
    mu_x, mu_r = x.mean(dim=-2, keepdim=True), ref.mean(dim=-2, keepdim=True)
    sd_x, sd_r = (x.var(dim=-2, keepdim=True) + eps).sqrt(), (ref.var(dim=-2, keepdim=True) + eps).sqrt()
    return (x - mu_x) / sd_x * sd_r + mu_r


class SharedAddedKVProcessor:
    """Torch reference for DESIGN §6 on a ``[target; reference]`` batch, written from the rule, not from our code."""

    def __init__(self, *, share=True, adain_queries=True, adain_keys=True, log_bias=0.0, locality=None):
        self.share, self.adain_queries, self.adain_keys, self.log_bias = share, adain_queries, adain_keys, log_bias
        self.locality = locality

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, **kwargs):
        residual = hidden_states
        b, c, h, w = hidden_states.shape
        tokens = hidden_states.view(b, c, h * w).transpose(1, 2)
        text = attn.norm_encoder_hidden_states(encoder_hidden_states) if attn.norm_cross else encoder_hidden_states
        tokens = attn.group_norm(tokens.transpose(1, 2)).transpose(1, 2)

        def split(y):  # (b, n, heads*d) -> (b, heads, n, d)
            return y.view(y.shape[0], y.shape[1], attn.heads, -1).transpose(1, 2)

        q, k, v = split(attn.to_q(tokens)), split(attn.to_k(tokens)), split(attn.to_v(tokens))
        kt, vt = split(attn.add_k_proj(text)), split(attn.add_v_proj(text))
        n = b // 2

        def attend(query, keys, values, bias=None):
            scores = attn.scale * query @ keys.transpose(-1, -2)
            if bias is not None:
                scores = scores + bias
            return scores.float().softmax(dim=-1) @ values

        ref = attend(q[n:], torch.cat([kt[n:], k[n:]], 2), torch.cat([vt[n:], v[n:]], 2))
        if self.share:
            qt = torch_adain(q[:n], q[n:]) if self.adain_queries else q[:n]
            kh = torch_adain(k[:n], k[n:]) if self.adain_keys else k[:n]
            keys = torch.cat([kt[:n], kh, k[n:]], 2)
            bias = torch.zeros(h * w, keys.shape[2])
            bias[:, -h * w :] = self.log_bias
            if self.locality is not None:  # a Gaussian in image widths between target row p and reference column q
                yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
                pos = torch.stack([yy.flatten(), xx.flatten()], 1).float() / max(h, w)
                bias[:, -h * w :] += -torch.cdist(pos, pos) ** 2 / (2 * self.locality**2)
            tgt = attend(qt, keys, torch.cat([vt[:n], v[:n], v[n:]], 2), bias)
        else:
            tgt = attend(q[:n], torch.cat([kt[:n], k[:n]], 2), torch.cat([vt[:n], v[:n]], 2))
        out = torch.cat([tgt, ref]).transpose(1, 2).reshape(b, h * w, -1)
        out = attn.to_out[1](attn.to_out[0](out))
        return out.transpose(1, 2).reshape(residual.shape) + residual


class SharedCase:
    """Target and reference inputs that differ in image, timestep (t_ref = t/2) and text, and plain outputs."""

    def __init__(self, case):
        self.unet, self.model = case.unet, case.model
        x, t, text = inputs(case.config, seed=10)
        xr, _, textr = inputs(case.config, seed=11)
        self.target, self.reference = (x, t, text), Reference(xr, (t / 2).astype(np.float32), textr)
        self.plain = np.asarray(jit_forward(self.unet, *self.target))
        self.plain_ref = np.asarray(jit_forward(self.unet, *self.reference))

    def ours(self, sharing):
        return jit_shared(self.unet, *self.target, self.reference, sharing)

    def torch(self, processors):
        self.model.set_attn_processor(processors)
        try:
            both = torch_forward(self.model, *(np.concatenate([a, b]) for a, b in zip(self.target, self.reference)))
        finally:
            self.model.set_attn_processor(AttnAddedKVProcessor())
        return np.split(both, 2)


@pytest.fixture(scope="module")
def shared(built):
    """``shared(name)``: the ``SharedCase`` of config ``name``."""
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = SharedCase(built(name))
        return cache[name]

    return get


@pytest.mark.parametrize(
    ("name", "options"),
    [
        ("share_small", {"adain_queries": True, "adain_keys": True, "log_bias": 0.0}),
        ("share_small", {"adain_queries": False, "adain_keys": False, "log_bias": 0.0}),
        ("share_small", {"adain_queries": True, "adain_keys": True, "log_bias": -1.5}),
        ("share_small", {"adain_queries": True, "adain_keys": True, "log_bias": 1.0, "locality": 0.1}),
        # the XL topology's shared forward takes ~1 min to compile on this shared CPU: slow suite
        pytest.param("if_xl_tiny", {"adain_queries": True, "adain_keys": True, "log_bias": 0.0}, marks=pytest.mark.slow),
    ],
    ids=["adain", "no_adain", "adain_logbias", "adain_locality", "xl_tiny_adain"],
)
def test_sharing_matches_torch_processor(shared, name, options):
    case = shared(name)
    out, out_ref = case.ours(Sharing(**options))
    t_out, t_ref = case.torch(SharedAddedKVProcessor(**options))
    assert rel_err(out, t_out) <= PARITY_RTOL
    assert rel_err(out_ref, t_ref) <= PARITY_RTOL
    # (b): sharing changes the target and leaves the reference's own output as it is alone
    assert rel_err(out, case.plain) > 1e-3
    assert rel_err(out_ref, case.plain_ref) <= 10 * SAME_RTOL


def test_sharing_restricted_to_layers_and_levels_matches_torch(shared):
    case = shared("share_small")
    layers = case.unet.attention_layers
    assert {level for _, level in layers} == {1, 2}
    sharing = Sharing(levels=(2,), layers=("down_blocks.2.attentions.0", "up_blocks.0.attentions.1", "up_blocks.1.attentions.0"))
    chosen = {"down_blocks.2.attentions.0", "up_blocks.0.attentions.1"}  # up_blocks.1 is level 1: not in `levels`
    assert {name for name, level in layers if sharing.shares(name, level)} == chosen
    processors = {f"{name}.processor": SharedAddedKVProcessor(share=name in chosen) for name, _ in layers}
    out, out_ref = case.ours(sharing)
    t_out, t_ref = case.torch(processors)
    assert rel_err(out, t_out) <= PARITY_RTOL and rel_err(out_ref, t_ref) <= PARITY_RTOL
    assert rel_err(out, case.plain) > 1e-4


@pytest.mark.parametrize(
    "sharing",
    # python floats are traced (weakly typed) like the default 0.0: the −inf case reuses the default's compile
    [Sharing(layers=()), Sharing(log_bias=-math.inf)],
    ids=["no_layers", "minus_inf_bias"],
)
def test_sharing_disabled_equals_no_reference(shared, sharing):
    case = shared("share_small")
    out, out_ref = case.ours(sharing)
    assert rel_err(out, case.plain) <= 10 * SAME_RTOL
    assert rel_err(out_ref, case.plain_ref) <= 10 * SAME_RTOL


@pytest.mark.parametrize(
    ("sharing", "stop"),
    [
        (Sharing(), (("up", 1), "up_blocks.1.attentions.1")),
        (Sharing(layers=("down_blocks.2.attentions.0",)), (("down", 2), "down_blocks.2.attentions.0")),
        (Sharing(layers=("mid_block.attentions.0",)), (("mid", 0), "mid_block.attentions.0")),
        # the last shared layer inside an up block: its later layer runs on the target half and its skip
        (Sharing(layers=("down_blocks.1.attentions.0", "up_blocks.0.attentions.0")), (("up", 0), "up_blocks.0.attentions.0")),
        (Sharing(layers=()), ("start", None)),
    ],
    ids=["all_layers", "down_only", "mid_only", "inside_up_block", "no_layers"],
)
def test_target_only_forward_drops_the_reference_after_its_last_shared_layer(shared, sharing, stop):
    # without return_reference the reference half stops at the last layer that shares; the target is unchanged
    from posealign_jax.models._unet_blocks import _reference_stop

    case = shared("share_small")
    assert _reference_stop(case.unet.config, sharing) == stop
    both, _ = case.ours(sharing)
    alone = jit_shared_target(case.unet, *case.target, case.reference, sharing)
    assert alone.shape == both.shape
    assert rel_err(alone, both) <= 10 * SAME_RTOL
    if stop != ("start", None):
        assert rel_err(alone, case.plain) > 1e-4  # it did share


@pytest.mark.slow  # op-by-op run of a doubled batch: ~40 s on this shared CPU
def test_sharing_without_jit_matches_jit(shared):
    case = shared("share_small")
    eager, eager_ref = case.unet(*case.target, reference=case.reference, return_reference=True)
    jitted, jitted_ref = case.ours(Sharing())
    assert rel_err(eager, jitted) <= 10 * SAME_RTOL and rel_err(eager_ref, jitted_ref) <= 10 * SAME_RTOL


def test_sharing_with_itself_is_not_an_identity(shared):
    # IF's text and image keys share one softmax: duplicated image keys gain weight against the text keys, so a
    # target sharing with itself is not an identity (unlike Stable Diffusion's separate self-attention).
    case = shared("share_small")
    self_shared, self_ref = jit_shared(case.unet, *case.target, Reference(*case.target), Sharing())
    assert rel_err(self_shared, case.plain) > 1e-4
    assert rel_err(self_ref, case.plain) <= 10 * SAME_RTOL


def test_log_bias_is_traced_not_static(shared):
    case = shared("share_small")
    before = jit_shared._cache_size()
    outs = [case.ours(Sharing(log_bias=b))[0] for b in (0.5, -0.5)]
    assert jit_shared._cache_size() - before <= 1
    assert rel_err(outs[0], outs[1]) > 1e-4


# --- the project's extension: position-aware attention (tiny priors) -----------------------------------------


def test_attention_positions_start_as_the_network_without_them_and_round_trip(tmp_path):
    plain = unet_from_config(SHARE_SMALL, key=jax.random.key(3))
    assert "attention_positions" not in plain.config.to_diffusers()  # a diffusers config stays one
    pos = with_attention_positions(plain)
    names = set(unet_state_dict(pos)) - set(unet_state_dict(plain))
    assert names and all(n.endswith(("to_q_pos.weight", "to_k_pos.weight")) for n in names)
    assert len(names) == 2 * len(plain.attention_layers)
    args = inputs(SHARE_SMALL, seed=4)
    assert np.array_equal(jit_forward(pos, *args), jit_forward(plain, *args))  # zero terms: the same network
    again = load_unet(save_unet(tmp_path / "snap", pos))
    assert again.config.attention_positions and again.config == pos.config
    # trained (here: random) position terms change what attention computes
    rng = np.random.default_rng(0)
    moved = jax.tree_util.tree_map_with_path(
        lambda p, v: jnp.asarray(rng.standard_normal(v.shape), v.dtype)
        if any(getattr(k, "key", None) in ("to_q_pos", "to_k_pos") for k in p) else v,
        pos.params,
    )
    assert rel_err(jit_forward(dataclasses.replace(pos, params=moved), *args), jit_forward(plain, *args)) > 1e-3
    with pytest.raises(ValueError, match="attention_positions"):
        unet_from_config({**SHARE_SMALL, "attention_positions": "yes"}, key=jax.random.key(0))


def test_position_code_tells_every_token_apart_below_the_grids_nyquist_rate():
    from posealign_jax.models._unet_blocks import position_code

    for h, w, c in ((16, 16, 64), (8, 8, 96), (4, 6, 30)):
        code = position_code(h, w, c)
        assert code.shape == (h * w, c) and np.all(np.abs(code) <= 1)
        d = np.linalg.norm(code[:, None] - code[None], axis=-1)
        assert d[~np.eye(h * w, dtype=bool)].min() > 0.1
        # neighbouring rows differ by at most a quarter cycle in the fastest channel pair
        grid = code[:, : c // 4].reshape(h, w, -1)
        assert np.abs(np.diff(grid, axis=0)).max() <= 2 * np.sin(np.pi / 4) + 1e-6
