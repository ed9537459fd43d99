"""Guidance: noise schedules vs diffusers, the CLIP loss, SDS and pose-aligned SDS (exact checks with a fake ε-predictor)."""

import dataclasses
import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posealign_jax.guidance import (
    NoiseSchedule,
    SDSReference,
    clip_image_features,
    clip_loss,
    load_schedule,
    sample_timesteps,
    schedule_from_config,
    sds,
)
from posealign_jax.models import CLIPConfig, CLIPTextConfig, CLIPVisionConfig, Sharing, clip_from_config, unet_from_config

SCHEDULE_ATOL = 1e-6  # float32 cumprod: diffusers (torch) and numpy accumulate in different orders
EXACT = 1e-6

SCHEDULER_CONFIGS = [
    {"_class_name": "DDPMScheduler", "beta_schedule": "squaredcos_cap_v2", "num_train_timesteps": 1000,
     "variance_type": "learned_range", "clip_sample": True, "thresholding": True},  # DeepFloyd-IF's
    {"_class_name": "DDPMScheduler", "beta_schedule": "linear", "num_train_timesteps": 1000},
    {"_class_name": "DDIMScheduler", "beta_schedule": "scaled_linear", "beta_start": 0.00085, "beta_end": 0.012},
    {"_class_name": "DDPMScheduler", "beta_schedule": "linear", "num_train_timesteps": 50, "beta_end": 0.2},
    {"_class_name": "DDIMScheduler", "beta_schedule": "scaled_linear", "beta_start": 0.00085, "beta_end": 0.012,
     "rescale_betas_zero_snr": True, "prediction_type": "v_prediction"},
]


@pytest.mark.parametrize("config", SCHEDULER_CONFIGS, ids=lambda c: f"{c['_class_name']}-{c['beta_schedule']}")
def test_schedule_matches_diffusers(config, tmp_path):
    import diffusers

    cls = getattr(diffusers, config["_class_name"])
    ref = cls(**{k: v for k, v in config.items() if not k.startswith("_")}).alphas_cumprod.numpy()
    (tmp_path / "scheduler").mkdir()
    (tmp_path / "scheduler" / "scheduler_config.json").write_text(json.dumps(config))
    for schedule in (schedule_from_config(config), load_schedule(tmp_path), load_schedule(tmp_path / "scheduler")):
        ours = np.asarray(schedule.alphas_cumprod)
        assert ours.dtype == np.float32 and ours.shape == ref.shape
        np.testing.assert_allclose(ours, ref, rtol=0, atol=SCHEDULE_ATOL)
        assert schedule.prediction_type == config.get("prediction_type", "epsilon")


def test_schedule_bad_configs_are_named(tmp_path):
    with pytest.raises(ValueError, match="beta_schedule='nope'"):
        schedule_from_config({"beta_schedule": "nope"})
    with pytest.raises(ValueError, match="prediction_type='sample'"):
        schedule_from_config({"prediction_type": "sample"})
    with pytest.raises(ValueError, match="_class_name='EulerDiscreteScheduler'"):
        schedule_from_config({"_class_name": "EulerDiscreteScheduler"})
    with pytest.raises(ValueError, match="thresholding must be true or false"):
        schedule_from_config({"thresholding": "yes"})
    with pytest.raises(ValueError, match="dynamic_thresholding_ratio must lie in"):
        schedule_from_config({"thresholding": True, "dynamic_thresholding_ratio": 0.0})
    with pytest.raises(ValueError, match="sample_max_value must be >= 1"):
        schedule_from_config({"sample_max_value": 0.5})
    with pytest.raises(ValueError, match="dynamic_thresholding_ratio must be a finite number"):
        schedule_from_config({"dynamic_thresholding_ratio": None})
    with pytest.raises(ValueError, match="no scheduler_config.json"):
        load_schedule(tmp_path)
    (tmp_path / "scheduler_config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable JSON"):
        load_schedule(tmp_path)


def test_timesteps_cover_the_range_and_only_it():
    t = np.asarray(sample_timesteps(jax.random.PRNGKey(0), 20000, num_train_timesteps=1000))
    assert t.min() == 20 and t.max() == 980
    with pytest.raises(ValueError, match="t_range"):
        sample_timesteps(jax.random.PRNGKey(0), 2, num_train_timesteps=1000, t_range=(0.5, 0.2))


# --- SDS with a fake ε-predictor whose output is a known function of everything it is given ---------------------------


@partial(jax.tree_util.register_dataclass, data_fields=["a"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class FakeEps:
    """ε(x, t, y; ref) = a·x + t/1000 + mean(y) [+ 0.3·x_ref + 0.7·t_ref/1000 when sharing is on]; 6 channels."""

    a: jax.Array

    def __call__(self, x, t, text, *, reference=None, sharing=Sharing()):
        out = self.a * x + (t / 1000.0)[:, None, None, None] + text.mean((1, 2))[:, None, None, None]
        if reference is not None:
            on = jnp.isfinite(sharing.log_bias)
            out = out + jnp.where(on, 0.3 * reference.x + 0.7 * (reference.t / 1000.0)[:, None, None, None], 0.0)
        return jnp.concatenate([out, jnp.full_like(out, 99.0)], axis=-1)  # the variance channels must be ignored


def _fake_expected(a, x, out, schedule, cond, uncond, s, reference=None):
    """w(t)(ε̂ − ε) recomputed from the formulas with the returned t, t_ref and noise."""
    abar = np.asarray(schedule.alphas_cumprod)[np.asarray(out.t)][:, None, None, None]
    noise = np.asarray(out.noise)
    x_t = np.sqrt(abar) * x + np.sqrt(1 - abar) * noise
    tt = np.asarray(out.t, np.float32)[:, None, None, None] / 1000.0

    def eps(text, ref_text):
        e = a * x_t + tt + float(np.mean(text))
        if reference is not None:
            abar_r = np.asarray(schedule.alphas_cumprod)[np.asarray(out.t_ref)][:, None, None, None]
            x0_ref = np.sqrt(abar_r) * reference.x0 + np.sqrt(1 - abar_r) * noise  # the SAME noise
            e = e + 0.3 * x0_ref + 0.7 * np.asarray(out.t_ref, np.float32)[:, None, None, None] / 1000.0
        return e

    eps_c = eps(cond, None if reference is None else reference.cond)
    eps_u = eps(uncond, None if reference is None else reference.uncond)
    return (1 - abar) * (eps_u + s * (eps_c - eps_u) - noise)


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(0)
    schedule = schedule_from_config(SCHEDULER_CONFIGS[0])
    x = rng.uniform(-1, 1, (3, 8, 8, 3)).astype(np.float32)
    x0 = rng.uniform(-1, 1, (3, 8, 8, 3)).astype(np.float32)
    cond, uncond, base = (rng.normal(size=(5, 4)).astype(np.float32) for _ in range(3))
    return schedule, x, x0, cond, uncond, base


@pytest.mark.parametrize("with_reference", [False, True])
def test_sds_gradient_is_exactly_w_times_guided_residual(setup, with_reference):
    schedule, x, x0, cond, uncond, base = setup
    fake, s, key = FakeEps(jnp.float32(0.4)), 7.5, jax.random.PRNGKey(3)
    reference = SDSReference(x0=x0, cond=base, uncond=uncond, ratio=0.5) if with_reference else None
    run = lambda x: sds(fake, schedule, x, key=key, cond=cond, uncond=uncond, guidance_scale=s, reference=reference)  # noqa: E731
    g, out = jax.jit(jax.grad(lambda x: (run(x).loss, run(x)), has_aux=True))(x)
    expected = _fake_expected(0.4, x, out, schedule, cond, uncond, s, reference)
    np.testing.assert_allclose(np.asarray(out.grad), expected, rtol=1e-5, atol=1e-5)
    # ∂L/∂x = ∇ exactly (L = ½‖x − sg(x − ∇)‖²), and L's value is ½‖∇‖².
    np.testing.assert_array_equal(np.asarray(g), np.asarray(out.grad))
    np.testing.assert_allclose(float(out.loss), 0.5 * float(np.sum(np.asarray(out.grad) ** 2)), rtol=1e-5)
    t = np.asarray(out.t)
    assert t.min() >= 20 and t.max() <= 980
    if with_reference:
        np.testing.assert_array_equal(np.asarray(out.t_ref), np.floor(0.5 * t).astype(np.int32))


@pytest.mark.parametrize("ratio", [0.25, 1.0])
def test_reference_ratio_is_honoured(setup, ratio):
    schedule, x, x0, cond, uncond, base = setup
    ref = SDSReference(x0=x0, cond=cond, uncond=uncond, ratio=ratio)
    out = jax.jit(lambda x: sds(FakeEps(jnp.float32(0.4)), schedule, x, key=jax.random.PRNGKey(5), cond=cond, uncond=uncond, reference=ref))(x)
    np.testing.assert_array_equal(np.asarray(out.t_ref), np.floor(ratio * np.asarray(out.t)).astype(np.int32))
    np.testing.assert_allclose(np.asarray(out.grad), _fake_expected(0.4, x, out, schedule, cond, uncond, 100.0, ref), rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="ratio"):
        SDSReference(x0=x0, cond=cond, uncond=uncond, ratio=1.5)


def test_no_gradient_reaches_the_predictor_parameters(setup):
    schedule, x, x0, cond, uncond, base = setup
    ref = SDSReference(x0=x0, cond=base, uncond=uncond)
    g = jax.grad(lambda a: sds(FakeEps(a), schedule, x, key=jax.random.PRNGKey(1), cond=cond, uncond=uncond, reference=ref).loss)(
        jnp.float32(0.4)
    )
    assert float(g) == 0.0


def test_v_prediction_output_is_converted_to_epsilon(setup):
    schedule, x, _, cond, uncond, _ = setup
    v_schedule = dataclasses.replace(schedule, prediction_type="v_prediction")
    fake, key = FakeEps(jnp.float32(0.4)), jax.random.PRNGKey(2)
    out_v = sds(fake, v_schedule, x, key=key, cond=cond, uncond=uncond, guidance_scale=3.0)
    out_e = sds(fake, schedule, x, key=key, cond=cond, uncond=uncond, guidance_scale=3.0)
    abar = np.asarray(schedule.alphas_cumprod)[np.asarray(out_e.t)][:, None, None, None]
    x_t = np.sqrt(abar) * x + np.sqrt(1 - abar) * np.asarray(out_e.noise)
    # ε̂_v = √ᾱ ε̂_model + √(1−ᾱ) x_t (CFG is linear; the x_t terms of the two halves combine to one)
    np.testing.assert_allclose(np.asarray(out_v.eps_hat), np.sqrt(abar) * np.asarray(out_e.eps_hat) + np.sqrt(1 - abar) * x_t, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("with_reference", [False, True])
def test_blended_sds_is_the_weighted_sum_of_the_components_conditional_predictions(setup, with_reference):
    schedule, x, x0, cond, uncond, base = setup
    rng = np.random.default_rng(7)
    conds = np.stack([cond, rng.normal(size=cond.shape).astype(np.float32), rng.normal(size=cond.shape).astype(np.float32)])
    w = np.array([0.5, 0.2, 0.3], np.float32)
    fake, s, key = FakeEps(jnp.float32(0.4)), 7.5, jax.random.PRNGKey(3)
    ref = SDSReference(x0=x0, cond=conds, uncond=uncond) if with_reference else None
    out = jax.jit(lambda x: sds(fake, schedule, x, key=key, cond=conds, uncond=uncond, cond_weights=w, guidance_scale=s,
                                reference=ref))(x)
    # the fake's ε is affine in its text, so the weighted sum of predictions is the prediction of the weighted text
    one_ref = None if ref is None else SDSReference(x0=x0, cond=np.tensordot(w, conds, 1), uncond=uncond)
    expected = _fake_expected(0.4, x, out, schedule, np.tensordot(w, conds, 1), uncond, s, one_ref)
    np.testing.assert_allclose(np.asarray(out.grad), expected, rtol=1e-5, atol=1e-5)
    # a blend with one component of weight 1 (the rest 0) is that prompt's SDS, with the same timesteps and noise
    one = jax.jit(lambda x: sds(fake, schedule, x, key=key, cond=conds, uncond=uncond,
                                cond_weights=jnp.array([0.0, 1.0, 0.0]), guidance_scale=s, reference=ref))(x)
    ref1 = None if ref is None else SDSReference(x0=x0, cond=conds[1], uncond=uncond)
    plain = jax.jit(lambda x: sds(fake, schedule, x, key=key, cond=conds[1], uncond=uncond, guidance_scale=s, reference=ref1))(x)
    np.testing.assert_allclose(np.asarray(one.grad), np.asarray(plain.grad), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(one.t), np.asarray(plain.t))
    with pytest.raises(ValueError, match="cond_weights"):
        sds(fake, schedule, x, key=key, cond=conds, uncond=uncond)
    with pytest.raises(ValueError, match="cond_weights"):
        sds(fake, schedule, x, key=key, cond=conds, uncond=uncond, cond_weights=w[:2])


@pytest.mark.parametrize("blend", [False, True])
def test_reference_scale_guides_over_the_prompt_alone(setup, blend):
    """ε̂ = ε_u + s(ε_c − ε_u) + r(ε_c,ref − ε_c) with unshared ε_u, ε_c; r = 0 is plain SDS."""
    schedule, x, x0, cond, uncond, base = setup
    rng = np.random.default_rng(11)
    fake, s, r, key = FakeEps(jnp.float32(0.4)), 7.5, 3.0, jax.random.PRNGKey(8)
    if blend:
        conds, w = np.stack([cond, rng.normal(size=cond.shape).astype(np.float32)]), np.array([0.25, 0.75], np.float32)
        ref_cond, flat = np.stack([base, base]), np.tensordot(w, conds, 1)
    else:
        conds, w, ref_cond, flat = cond, None, base, cond

    def run(scale):
        ref = SDSReference(x0=x0, cond=ref_cond, uncond=uncond, scale=scale)
        return jax.jit(lambda x: sds(fake, schedule, x, key=key, cond=conds, uncond=uncond, cond_weights=w, guidance_scale=s,
                                     reference=ref))(x)

    out = run(r)
    plain = _fake_expected(0.4, x, out, schedule, flat, uncond, s)
    abar = np.asarray(schedule.alphas_cumprod)[np.asarray(out.t)][:, None, None, None]
    abar_r = np.asarray(schedule.alphas_cumprod)[np.asarray(out.t_ref)][:, None, None, None]
    x0_ref = np.sqrt(abar_r) * x0 + np.sqrt(1 - abar_r) * np.asarray(out.noise)
    shared_minus_plain = 0.3 * x0_ref + 0.7 * np.asarray(out.t_ref, np.float32)[:, None, None, None] / 1000.0
    np.testing.assert_allclose(np.asarray(out.grad), plain + (1 - abar) * r * shared_minus_plain, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(out.t_ref), np.floor(0.5 * np.asarray(out.t)).astype(np.int32))
    zero = run(0.0)
    np.testing.assert_allclose(np.asarray(zero.grad), _fake_expected(0.4, x, zero, schedule, flat, uncond, s), rtol=1e-5, atol=1e-5)
    # the paper's form differs: there both halves share, and the reference's term cancels in ε_c − ε_u
    paper = run(None)
    assert float(np.abs(np.asarray(paper.grad) - np.asarray(out.grad)).max()) > 1e-3
    for bad in (-1.0, float("inf")):
        with pytest.raises(ValueError, match="scale"):
            SDSReference(x0=x0, cond=ref_cond, uncond=uncond, scale=bad)


# --- the same checks with the real (tiny, random) IF U-Net ---------------------------------------------------------

TINY_UNET = {
    "sample_size": 16, "in_channels": 3, "out_channels": 6, "block_out_channels": [16, 32], "layers_per_block": 1,
    "down_block_types": ["ResnetDownsampleBlock2D", "SimpleCrossAttnDownBlock2D"],
    "mid_block_type": "UNetMidBlock2DSimpleCrossAttn",
    "up_block_types": ["SimpleCrossAttnUpBlock2D", "ResnetUpsampleBlock2D"],
    "norm_num_groups": 8, "attention_head_dim": 8, "cross_attention_dim": 32, "encoder_hid_dim": 12,
    "encoder_hid_dim_type": "text_proj", "addition_embed_type": "text", "addition_embed_type_num_heads": 2,
    "cross_attention_norm": "group_norm", "resnet_time_scale_shift": "scale_shift", "act_fn": "gelu",
}


@pytest.fixture(scope="module")
def unet_case():
    unet = unet_from_config(TINY_UNET, key=jax.random.PRNGKey(0))
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (2, 16, 16, 3)).astype(np.float32)
    x0 = rng.uniform(-1, 1, (2, 16, 16, 3)).astype(np.float32)
    cond, uncond = (rng.normal(size=(4, 12)).astype(np.float32) for _ in range(2))
    schedule = schedule_from_config(SCHEDULER_CONFIGS[0])

    @partial(jax.jit, static_argnames=("plain", "scale"))
    def run(unet, x, log_bias, plain, scale=None):
        ref = None if plain else SDSReference(x0=x0, cond=cond, uncond=uncond, ratio=0.5, scale=scale)
        def loss(params, x):
            u = dataclasses.replace(unet, params=params)
            return sds(u, schedule, x, key=jax.random.PRNGKey(4), cond=cond, uncond=uncond, reference=ref,
                       sharing=Sharing(log_bias=log_bias))
        (out, grads) = jax.value_and_grad(lambda p, x: loss(p, x).loss, argnums=(0, 1))(unet.params, x)
        return loss(unet.params, x), grads

    return unet, x, run


def test_unet_sds_has_no_parameter_gradient_and_sharing_off_is_plain_sds(unet_case):
    unet, x, run = unet_case
    (shared, (g_params, g_x)) = run(unet, x, jnp.float32(0.0), False)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree_util.tree_leaves(g_params))
    np.testing.assert_allclose(np.asarray(g_x), np.asarray(shared.grad), rtol=EXACT, atol=EXACT)
    off, _ = run(unet, x, jnp.float32(-jnp.inf), False)
    plain, _ = run(unet, x, jnp.float32(0.0), True)
    # float32 round-off of a U-Net run on a batch of 4 (target + reference) against one on 2: the same 1e-5, relative
    # to the gradient's scale (|grad| reaches 76 here; an absolute 1e-5 failed on one thread, 9.7e-5 off, at LLVM -O2
    # and -O1 alike), four orders below what sharing changes (the last line)
    scale = float(np.abs(np.asarray(plain.grad)).max())
    np.testing.assert_allclose(np.asarray(off.grad), np.asarray(plain.grad), rtol=1e-5, atol=1e-5 * scale)
    np.testing.assert_array_equal(np.asarray(off.noise), np.asarray(plain.noise))
    assert float(jnp.abs(shared.grad - plain.grad).max()) > 1e-4  # sharing changes the prediction
    # with a reference guidance scale (one compilation: the log-bias is traced), sharing off is plain SDS too, and on
    # it moves the prediction (the formula itself is checked against the fake predictor above)
    off_r, _ = run(unet, x, jnp.float32(-jnp.inf), False, 4.0)
    np.testing.assert_allclose(np.asarray(off_r.grad), np.asarray(plain.grad), rtol=1e-5, atol=1e-5 * scale)
    on_r, _ = run(unet, x, jnp.float32(0.0), False, 4.0)
    assert float(jnp.abs(on_r.grad - plain.grad).max()) > 1e-4


# --- the CLIP loss -------------------------------------------------------------------------------------------------

TINY_CLIP = CLIPConfig(
    text=CLIPTextConfig(vocab_size=64, hidden_size=16, intermediate_size=24, num_hidden_layers=1, num_attention_heads=2,
                        max_position_embeddings=8, eos_token_id=63, bos_token_id=62, pad_token_id=1),
    vision=CLIPVisionConfig(hidden_size=16, intermediate_size=24, num_hidden_layers=1, num_attention_heads=2, image_size=16,
                            patch_size=8),
    projection_dim=8,
)


clip_loss_jit = jax.jit(clip_loss, static_argnames="directional_weight")


def test_clip_loss_is_one_minus_cosine_and_directional_term():
    clip = clip_from_config(TINY_CLIP, key=jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    img, src = (rng.uniform(0, 1, (3, 16, 16, 3)).astype(np.float32) for _ in range(2))
    text, base = rng.normal(size=8).astype(np.float32), rng.normal(size=8).astype(np.float32)
    embed = jax.jit(lambda clip, im: clip.encode_image(clip.preprocess(im)))
    e, es = (np.asarray(embed(clip, im), np.float64) for im in (img, src))
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)  # noqa: E731
    cos = unit(e) @ unit(text.astype(np.float64))
    np.testing.assert_allclose(float(clip_loss_jit(clip, img, text)), np.mean(1 - cos), rtol=1e-5)
    d_img, d_txt = unit(e) - unit(es), unit(text.astype(np.float64)) - unit(base.astype(np.float64))
    direct = np.mean(1 - unit(d_img) @ unit(d_txt))
    got = float(clip_loss_jit(clip, img, text, source_images01=src, base_text=base, directional_weight=2.0))
    np.testing.assert_allclose(got, np.mean(1 - cos) + 2.0 * direct, rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(jax.jit(clip_image_features)(clip, img)), axis=-1), 1.0, rtol=1e-5)
    # the directional term at the source itself (Δimage = 0) keeps a finite gradient
    g = jax.jit(jax.grad(lambda im: clip_loss(clip, im, text, source_images01=img, base_text=base, directional_weight=1.0)))(img)
    assert np.isfinite(np.asarray(g)).all()
    with pytest.raises(ValueError, match="directional_weight > 0 needs"):
        clip_loss(clip, img, text, directional_weight=1.0)
    with pytest.raises(ValueError, match=r"\(N, H, W, 3\)"):
        clip_loss(clip, img[0], text)


def test_clip_loss_of_a_blend_is_the_weighted_sum_of_the_components_losses():
    clip = clip_from_config(TINY_CLIP, key=jax.random.PRNGKey(0))
    rng = np.random.default_rng(2)
    img, src = (rng.uniform(0, 1, (3, 16, 16, 3)).astype(np.float32) for _ in range(2))
    texts, base = rng.normal(size=(2, 8)).astype(np.float32), rng.normal(size=8).astype(np.float32)
    w = np.array([0.7, 0.3], np.float32)
    for dw, extra in ((0.0, {}), (0.5, {"source_images01": src, "base_text": base})):
        got = float(clip_loss_jit(clip, img, texts, text_weights=w, directional_weight=dw, **extra))
        each = [float(clip_loss_jit(clip, img, t, directional_weight=dw, **extra)) for t in texts]
        np.testing.assert_allclose(got, 0.7 * each[0] + 0.3 * each[1], rtol=1e-5)
    with pytest.raises(ValueError, match="text_weights"):
        clip_loss(clip, img, texts)
