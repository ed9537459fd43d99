"""Training side of the tiny priors: one step of each prior lowers its loss, resume equals an uninterrupted run,
the scheduler config is diffusers', the DDIM sampler matches diffusers', the bundle round-trips, and the vote."""

from __future__ import annotations

import dataclasses
import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from posealign_jax import priors
from posealign_jax.guidance import load_schedule, schedule_from_config
from posealign_jax.models import clip_from_config
from posealign_jax.pipeline import Priors
from posealign_jax.models._tokenizers import load_clip_tokenizer as _load_clip_tok
from posealign_jax.priors import _train_clip as tc
from posealign_jax.priors import _train_diffusion as td
from posealign_jax.priors import _train_evaluator as te
from posealign_jax.priors import world
from posealign_jax.priors._evaluator import EvaluatorConfig, EvaluatorNet, init_evaluator, load_evaluator, save_evaluator, vote
from posealign_jax.priors._training import batch_indices, init_state, make_train_step
from posealign_jax.priors._vocab import build_clip_tokenizer, build_t5_tokenizer

N, RES = 8, 16
TINY_EVAL = te.EvaluatorTrainConfig(widths=(8, 16), hidden=16, steps=4, batch_size=4, log_every=1, checkpoint_every=2)
TINY_CLIP = tc.ClipTrainConfig(width=32, vision_layers=1, text_layers=1, heads=2, projection_dim=16, steps=2, batch_size=4)
TINY_IF = td.DiffusionTrainConfig(block_out_channels=(16, 32), attention_head_dim=16, cross_attention_dim=32, text_width=16,
                                  text_heads=2, text_ff=32, text_layers=1, max_length=32, steps=2, batch_size=4)


@pytest.fixture(scope="module")
def batch_data():
    """Eight synthetic 16² renders (a dark blob whose size and place depend on the species), labels, captions."""
    rng = np.random.default_rng(0)
    species = (np.arange(N) % len(world.SPECIES)).astype(np.int8)
    pose = (np.arange(N) % len(world.POSES)).astype(np.int8)
    yy, xx = np.mgrid[:RES, :RES]
    images = []
    for s in species:
        r = 2 + s
        blob = ((yy - 8) ** 2 + (xx - 4 - s) ** 2) < r * r
        img = np.where(blob[..., None], 80, 255) + rng.integers(-10, 10, (RES, RES, 3))
        images.append(np.clip(img, 0, 255).astype(np.uint8))
    captions = np.array([world.captions_for(world.SPECIES[s])[i % 12] for i, s in enumerate(species)])
    return {"images": np.stack(images), "species": species, "pose": pose, "caption": captions}


@pytest.fixture(scope="module")
def tokenizers():
    return build_clip_tokenizer(max_length=24), build_t5_tokenizer(max_length=32)


def _one_step_lowers(loss_fn, params, batch, *, lr=1e-3):
    """Loss at the step's own key before and after one Adam step (``lr``) on a fixed batch (the loss jitted: one
    compilation serves both evaluations, a jitted ``loss_fn`` is reused as it is)."""
    opt = optax.adam(lr)
    state = init_state(params, opt, key=jax.random.PRNGKey(3))
    _, sub = jax.random.split(state.key)
    loss_j = loss_fn if hasattr(loss_fn, "lower") else jax.jit(loss_fn)
    before = float(loss_j(params, batch, sub)[0])
    state2, metrics = make_train_step(loss_fn, opt)(state, batch)
    after = float(loss_j(state2.params, batch, sub)[0])
    assert np.isclose(float(metrics["loss"]), before, rtol=1e-5)
    assert int(state2.step) == 1
    return before, after


def test_evaluator_step_lowers_loss(batch_data):
    cfg = EvaluatorConfig(widths=(8, 16), hidden=16, resolution=RES)
    net = EvaluatorNet(cfg)
    params = init_evaluator(cfg, key=jax.random.PRNGKey(0)).params
    batch = {k: jnp.asarray(batch_data[k]) for k in ("images", "species", "pose")}
    before, after = _one_step_lowers(lambda p, b, k: te.evaluator_loss(net, p, b, k, shift=1), params, batch)
    assert after < before - 1e-4, (before, after)


@pytest.mark.parametrize("caption_negatives", [False, True])
def test_clip_step_lowers_loss(batch_data, tokenizers, caption_negatives):
    tok, _ = tokenizers
    arch = tc.tiny_clip_config(TINY_CLIP, resolution=RES, vocab_size=len(tok.vocab), bos=tok.vocab[tok.bos_token],
                               eos=tok.eos_token_id)
    clip = clip_from_config(arch, key=jax.random.PRNGKey(1))
    batch = {"images": jnp.asarray(batch_data["images"]), "ids": jnp.asarray(tok(list(batch_data["caption"]))),
             "species": jnp.asarray(batch_data["species"], jnp.int32)}
    if caption_negatives:  # every caption of the world as the image->text candidates
        every = [(c, i) for i, sp in enumerate(world.SPECIES) for c in world.captions_for(sp)]
        batch["all_ids"] = jnp.asarray(tok([c for c, _ in every]))
        batch["all_species"] = jnp.asarray([i for _, i in every], jnp.int32)
    # Adam's first step moves every parameter by lr; at 1e-3 that overshoots this transformer (3.05 -> 3.04 here,
    # and up on another machine), at 1e-4 it lowers the loss by ~0.4, far outside rounding
    before, after = _one_step_lowers(lambda p, b, k: tc.clip_loss_fn(clip, p, b, k), clip.params, batch, lr=1e-4)
    assert after < before - 1e-4, (before, after)


def test_clip_loss_with_gathered_caption_features_equals_encoding_them(batch_data, tokenizers):
    """``caption_pos`` (each batch caption's row in the world's caption set) gives the same loss and gradient as
    encoding the batch's captions again."""
    tok, _ = tokenizers
    arch = tc.tiny_clip_config(TINY_CLIP, resolution=RES, vocab_size=len(tok.vocab), bos=tok.vocab[tok.bos_token],
                               eos=tok.eos_token_id)
    clip = clip_from_config(arch, key=jax.random.PRNGKey(1))
    every = [(c, i) for i, sp in enumerate(world.SPECIES) for c in world.captions_for(sp)]
    row = {c: j for j, (c, _) in enumerate(every)}
    captions = [str(c) for c in batch_data["caption"]]
    batch = {"images": jnp.asarray(batch_data["images"]), "ids": jnp.asarray(tok(captions)),
             "species": jnp.asarray(batch_data["species"], jnp.int32), "all_ids": jnp.asarray(tok([c for c, _ in every])),
             "all_species": jnp.asarray([i for _, i in every], jnp.int32)}
    gathered = {**batch, "caption_pos": jnp.asarray([row[c] for c in captions], jnp.int32)}
    f = jax.jit(jax.value_and_grad(lambda p, b: tc.clip_loss_fn(clip, p, b, jax.random.PRNGKey(2))[0]))
    (l1, g1), (l2, g2) = f(clip.params, batch), f(clip.params, gathered)
    np.testing.assert_allclose(float(l2), float(l1), rtol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-6)


def test_diffusion_step_lowers_loss(batch_data, tokenizers):
    _, tok = tokenizers
    u_cfg = td.unet_config(TINY_IF, resolution=RES)
    t_cfg = td.t5_config(TINY_IF, vocab_size=int(tok._sp.GetPieceSize()))
    schedule = schedule_from_config(td.scheduler_config(TINY_IF))
    from posealign_jax.models import t5_from_config, unet_from_config

    params = {"unet": unet_from_config(u_cfg, key=jax.random.PRNGKey(0)).params,
              "text_encoder": t5_from_config(t_cfg, key=jax.random.PRNGKey(1)).params}
    ids, mask = tok(list(batch_data["caption"]))
    e_ids, e_mask = tok([""])
    batch = {"images": jnp.asarray(batch_data["images"]), "ids": jnp.asarray(ids), "mask": jnp.asarray(mask)}
    loss = jax.jit(lambda p, b, k: td.diffusion_loss(u_cfg, t_cfg, p, b, k, alphas_cumprod=schedule.alphas_cumprod,
                                                     caption_dropout=0.1, empty_ids=jnp.asarray(e_ids[0]),
                                                     empty_mask=jnp.asarray(e_mask[0])))
    before, after = _one_step_lowers(loss, params, batch)
    assert after < before - 1e-4, (before, after)
    # the high-noise weighting: the same timesteps and noise (same key), so the same unweighted ε-MSE; the weights
    # are ≥ 1, and 1 at a cap of 1 (the plain loss)
    key = jax.random.PRNGKey(5)
    plain, aux = loss(params, batch, key)
    weighted, aux_w = jax.jit(lambda p, b, k: td.diffusion_loss(
        u_cfg, t_cfg, p, b, k, alphas_cumprod=schedule.alphas_cumprod, caption_dropout=0.1,
        empty_ids=jnp.asarray(e_ids[0]), empty_mask=jnp.asarray(e_mask[0]), high_noise_weight_cap=1000.0))(params, batch, key)
    # the weights are exactly 1 at a cap of 1 (test_high_noise_weight_...), so the loss is the plain ε-MSE up to
    # the summation order of two separately fused means
    np.testing.assert_allclose(float(plain), float(aux["eps_mse"]), rtol=1e-6)
    np.testing.assert_allclose(float(aux_w["eps_mse"]), float(plain), rtol=1e-6)
    assert float(weighted) >= float(plain)


def test_high_noise_weight_is_the_x0_weight_below_snr_one_capped():
    a = jnp.asarray([0.99, 0.5, 0.2, 0.01, 1e-5])  # SNR 99, 1, 0.25, 0.0101, 1e-5
    np.testing.assert_allclose(np.asarray(td.high_noise_weight(a, 1000.0)), [1.0, 1.0, 4.0, 99.0, 1000.0], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(td.high_noise_weight(a, 1.0)), np.ones(5))
    with pytest.raises(ValueError, match="high_noise_weight_cap must be >= 1"):
        td.high_noise_weight(a, 0.5)


def test_resume_equals_uninterrupted_run(batch_data, tmp_path):
    full = te.run(TINY_EVAL, tmp_path / "full", data=batch_data, progress=False)
    te.run(TINY_EVAL, tmp_path / "cut", data=batch_data, progress=False, stop_after=2)
    meta = json.loads((tmp_path / "cut" / "checkpoint" / "meta.json").read_text())
    assert meta["step"] == 2 and meta["data_position"] == 2
    resumed = te.run(TINY_EVAL, tmp_path / "cut", data=batch_data, progress=False, resume=True)
    assert full["step"] == resumed["step"] == TINY_EVAL.steps
    a, b = load_evaluator(tmp_path / "full" / "evaluator"), load_evaluator(tmp_path / "cut" / "evaluator")
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    h_full = json.loads((tmp_path / "full" / "history.json").read_text())
    h_cut = json.loads((tmp_path / "cut" / "history.json").read_text())
    assert [r["loss"] for r in h_full] == [r["loss"] for r in h_cut]
    with pytest.raises(ValueError, match="resume"):
        te.run(TINY_EVAL, tmp_path / "full", data=batch_data, progress=False)
    other = te.EvaluatorTrainConfig(**{**TINY_EVAL.__dict__, "learning_rate": 1e-2})
    with pytest.raises(ValueError, match="another config"):
        te.run(other, tmp_path / "full", data=batch_data, progress=False, resume=True)


def test_batches_cover_each_epoch_once():
    idx = np.concatenate([batch_indices(10, 4, s, seed=5) for s in range(5)])  # 20 = two epochs
    assert sorted(idx[:10].tolist()) == list(range(10)) and sorted(idx[10:].tolist()) == list(range(10))
    np.testing.assert_array_equal(batch_indices(10, 4, 3, seed=5), idx[12:16])


def test_scheduler_config_loads_in_diffusers_with_our_alphas(tmp_path):
    from diffusers import DDIMScheduler, DDPMScheduler

    cfg = td.scheduler_config(td.DiffusionTrainConfig())
    (tmp_path / "scheduler").mkdir()
    (tmp_path / "scheduler" / "scheduler_config.json").write_text(json.dumps(cfg))
    ours = load_schedule(tmp_path)
    theirs = DDPMScheduler.from_pretrained(tmp_path, subfolder="scheduler")
    assert theirs.config.beta_schedule == "squaredcos_cap_v2" and theirs.config.prediction_type == "epsilon"
    np.testing.assert_allclose(np.asarray(ours.alphas_cumprod), theirs.alphas_cumprod.numpy(), rtol=1e-5, atol=0)
    DDIMScheduler.from_config(theirs.config)  # the sampler's scheduler reads it too


class _LinearEps:
    """A stand-in ε-model for the sampler test: ε = w · x (+ the text's mean, so that CFG has an effect)."""

    def __init__(self, w):
        self.w = w

    def __call__(self, x, t, text):
        return self.w * x + text.mean(axis=(1, 2))[:, None, None, None]


jax.tree_util.register_pytree_node(_LinearEps, lambda m: ((m.w,), None), lambda _, c: _LinearEps(*c))


#: the x₀ limits the samplers follow: IF stage I's dynamic thresholding, the bundle's clipping (diffusers' default), none
X0_LIMITS = {
    "thresholding": {"thresholding": True, "dynamic_thresholding_ratio": 0.95, "sample_max_value": 1.5},
    "clip": {},
    "none": {"clip_sample": False},
}


@pytest.mark.parametrize("limit", list(X0_LIMITS))
def test_ddim_sampler_matches_diffusers(limit):
    import torch
    from diffusers import DDIMScheduler

    cfg = {**td.scheduler_config(td.DiffusionTrainConfig()), **X0_LIMITS[limit]}
    schedule = schedule_from_config(cfg)
    model = _LinearEps(jnp.float32(0.3))
    cond, uncond = jnp.full((3, 4), 0.2), jnp.zeros((3, 4))
    key = jax.random.PRNGKey(0)
    ours = np.asarray(td.ddim_sample(model, schedule, cond, uncond, key=key, n=2, steps=10, guidance_scale=2.0, resolution=8))
    sched = DDIMScheduler.from_config({**cfg, "_class_name": "DDIMScheduler"}, set_alpha_to_one=True)
    sched.set_timesteps(10)
    x = torch.from_numpy(np.array(jax.random.normal(key, (2, 8, 8, 3)))).double()
    for t in sched.timesteps:
        e_c, e_u = 0.3 * x + 0.2, 0.3 * x
        x = sched.step(e_u + 2.0 * (e_c - e_u), t, x, eta=0.0).prev_sample
    np.testing.assert_allclose(ours, x.numpy(), rtol=1e-4, atol=1e-4)


def test_zero_shot_splits_the_biased_worlds_pairs_from_the_others(batch_data, tokenizers):
    from posealign_jax.models import CLIP

    tok, _ = tokenizers
    arch = tc.tiny_clip_config(TINY_CLIP, resolution=RES, vocab_size=len(tok.vocab), bos=tok.vocab[tok.bos_token],
                               eos=tok.eos_token_id)
    clip = CLIP(params=clip_from_config(arch, key=jax.random.PRNGKey(2)).params, config=arch, tokenizer=tok)
    sp, pose = batch_data["species"], (batch_data["pose"] + 1) % len(world.POSES)  # a sitting giraffe among them
    m = tc.zero_shot(clip, batch_data["images"], sp, pose=pose)
    never = [world.POSES[q] not in world.TRAINING_POSES[world.SPECIES[s]] for s, q in zip(sp, pose)]
    assert any(never) and not all(never)
    assert m["n_images_other_pairs"] == sum(never) and m["n_images_prior_train_pairs"] == len(sp) - sum(never)
    total = (m["zero_shot_top1_prior_train_pairs"] * m["n_images_prior_train_pairs"]
             + m["zero_shot_top1_other_pairs"] * m["n_images_other_pairs"]) / len(sp)
    assert np.isclose(total, m["zero_shot_top1"])
    assert "zero_shot_top1_prior_train_pairs" not in tc.zero_shot(clip, batch_data["images"], sp)


@pytest.mark.parametrize("limit", list(X0_LIMITS))
def test_ddpm_sampler_matches_diffusers(monkeypatch, limit):
    import torch
    from diffusers import DDPMScheduler
    from diffusers.schedulers import scheduling_ddpm

    cfg = {**td.scheduler_config(td.DiffusionTrainConfig()), **X0_LIMITS[limit]}
    schedule = schedule_from_config(cfg)
    model = _LinearEps(jnp.float32(0.3))
    cond, uncond = jnp.full((3, 4), 0.2), jnp.zeros((3, 4))
    key, steps = jax.random.PRNGKey(1), 10
    ours = np.asarray(td.ddpm_sample(model, schedule, cond, uncond, key=key, n=2, steps=steps, guidance_scale=2.0, resolution=8))
    # the same draws as ddpm_sample: the start from the first key, one noise per step from the second
    k0, k_steps = jax.random.split(key)
    noises = [torch.from_numpy(np.array(jax.random.normal(k, (2, 8, 8, 3)))).double() for k in jax.random.split(k_steps, steps)]
    drawn = iter(noises)
    monkeypatch.setattr(scheduling_ddpm, "randn_tensor", lambda *a, **k: next(drawn))
    sched = DDPMScheduler.from_config(cfg)
    sched.set_timesteps(steps)
    x = torch.from_numpy(np.array(jax.random.normal(k0, (2, 8, 8, 3)))).double()
    for t in sched.timesteps:
        e_c, e_u = 0.3 * x + 0.2, 0.3 * x
        x = sched.step(e_u + 2.0 * (e_c - e_u), t, x).prev_sample
    np.testing.assert_allclose(ours, x.numpy(), rtol=1e-4, atol=1e-4)
    assert np.abs(ours - np.asarray(td.ddim_sample(model, schedule, cond, uncond, key=key, n=2, steps=steps,
                                                   guidance_scale=2.0, resolution=8))).max() > 1e-2  # not DDIM
    if limit != "clip":  # the limit is active on this model: the bundle's clipped samples differ
        bundle = schedule_from_config(td.scheduler_config(td.DiffusionTrainConfig()))
        other = td.ddpm_sample(model, bundle, cond, uncond, key=key, n=2, steps=steps, guidance_scale=2.0, resolution=8)
        assert np.abs(ours - np.asarray(other)).max() > 1e-2


def test_vote():
    logits = jnp.log(jnp.array([[0.6, 0.4], [0.6, 0.4], [0.01, 0.99]]))  # two weak votes for 0, one strong for 1
    assert int(vote(logits)) == 1
    assert int(vote(logits, method="majority")) == 0
    tie = jnp.log(jnp.array([[0.9, 0.1], [0.4, 0.6]]))  # one view each: the confident one wins the tie
    assert int(vote(tie, method="majority")) == 0
    stacked = jnp.stack([logits, logits[:, ::-1]])  # (2 objects, 3 views, 2 classes)
    np.testing.assert_array_equal(np.asarray(vote(stacked)), [1, 0])
    with pytest.raises(ValueError, match="method"):
        vote(logits, method="mean")


def test_tokenizers_from_the_captions(tokenizers, tmp_path):
    clip_tok, t5_tok = tokenizers
    for s in world.SPECIES:  # every species word is one token of the BPE vocabulary
        name = world.species_name(s)
        ids = clip_tok([name])[0]
        assert (ids != clip_tok.eos_token_id).sum() == 1 + len(name.split()), (s, ids)
    clip_tok.save(tmp_path)
    assert _load_clip_tok(tmp_path) == clip_tok
    ids, mask = t5_tok(["a 3d rendering of a teddy bear, a 3d rendering", ""])
    assert mask[0].sum() < 32 and mask[1].sum() == 1 and ids[1, 0] == t5_tok.eos_token_id


def _random_bundle(path, tokenizers):
    from posealign_jax.models import CLIP, T5Encoder, t5_from_config, unet_from_config

    clip_tok, t5_tok = tokenizers
    unet = unet_from_config(td.unet_config(TINY_IF, resolution=RES), key=jax.random.PRNGKey(0))
    t5 = t5_from_config(td.t5_config(TINY_IF, vocab_size=int(t5_tok._sp.GetPieceSize())), key=jax.random.PRNGKey(1))
    t5 = T5Encoder(params=t5.params, config=t5.config, tokenizer=t5_tok)
    arch = tc.tiny_clip_config(TINY_CLIP, resolution=RES, vocab_size=len(clip_tok.vocab), bos=clip_tok.vocab[clip_tok.bos_token],
                               eos=clip_tok.eos_token_id)
    clip = clip_from_config(arch, key=jax.random.PRNGKey(2))
    clip = CLIP(params=clip.params, config=arch, tokenizer=clip_tok)
    evaluator = init_evaluator(EvaluatorConfig(widths=(8, 16), hidden=16, resolution=RES), key=jax.random.PRNGKey(3))
    priors.save_bundle(path, unet=unet, text_encoder=t5, clip=clip, evaluator=evaluator,
                       scheduler_config=td.scheduler_config(TINY_IF), status="random", metrics={"note": "random weights"},
                       training={}, data={}, recommended={"resolution": RES, "views": 4, "steps": 100})
    return unet, t5, clip, evaluator


def test_bundle_round_trip_through_the_snapshot_loaders(tmp_path, tokenizers):
    unet, t5, clip, evaluator = _random_bundle(tmp_path / "b", tokenizers)
    with pytest.warns(priors.TrialPriorsWarning, match="acceptance thresholds are not met"):
        tiny = priors.load(tmp_path / "b")
    assert tiny.resolution == RES and tiny.unet.config.out_channels == 3 and tiny.is_trial
    for a, b in ((unet.params, tiny.unet.params), (t5.params, tiny.text_encoder.params), (clip.params, tiny.clip.params),
                 (evaluator.params, tiny.evaluator.params)):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert tiny.tokenizer == t5.tokenizer and tiny.clip.tokenizer == clip.tokenizer
    np.testing.assert_allclose(np.asarray(tiny.schedule.alphas_cumprod),
                               np.asarray(schedule_from_config(td.scheduler_config(TINY_IF)).alphas_cumprod))
    assert tiny.check_prompts(["a giraffe", "a 3d rendering of a pig, a 3d rendering", ""]) == ("giraffe", "pig", "")
    with pytest.raises(ValueError, match="giraffe, pig, dachshund, horse, elephant, teddy bear"):
        tiny.check_prompts(["a zebra"])
    states = Priors.from_tiny(tiny).text_encoder(["a giraffe, a 3d rendering", ""])
    assert states.shape == (2, 32, TINY_IF.text_width)
    with pytest.raises(ValueError, match="tiny priors know"):
        Priors.from_tiny(tiny).text_encoder(["a zebra, a 3d rendering"])
    # the same folder is a DeepFloyd-IF pipeline root for the pipeline's own loader
    from posealign_jax.pipeline import load_priors

    p = load_priors(diffusion=tmp_path / "b", clip=tmp_path / "b" / "clip")
    assert p.resolution == RES and p.unet.config == tiny.unet.config
    # a corrupted file is named; an absent bundle says how to make it
    (tmp_path / "b" / "evaluator" / "config.json").write_text(json.dumps({**evaluator.config.to_dict(), "hidden": 16}) + " ")
    with pytest.raises(ValueError, match="evaluator/config.json"):
        priors.load(tmp_path / "b")
    with pytest.raises(FileNotFoundError, match="have not been trained/shipped yet.*train_tiny_if.py"):
        priors.load(tmp_path / "nothing")


def _other_t5_tokenizer():
    """A SentencePiece model of another corpus (same special ids as the caption vocabulary's)."""
    import io

    import sentencepiece as spm

    from posealign_jax.models._tokenizers import T5Tokenizer

    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(sentence_iterator=iter(["a zebra on a hill", "two zebras", "an okapi"] * 50),
                                   model_writer=buf, vocab_size=40, model_type="unigram", pad_id=0, eos_id=1, unk_id=2,
                                   bos_id=-1, hard_vocab_limit=False, minloglevel=2)
    return T5Tokenizer(model_proto=buf.getvalue(), max_length=32)


def test_tiny_if_warm_starts_from_a_pipeline_root(tmp_path, tokenizers):
    from posealign_jax.models import t5_from_config, unet_from_config
    from posealign_jax.priors._training import adamw

    unet, t5, _, _ = _random_bundle(tmp_path / "b", tokenizers)
    _, tok = tokenizers
    opt = adamw(learning_rate=1e-3, steps=2, warmup=1, weight_decay=0.0)

    def fresh(config):
        params = {"unet": unet_from_config(td.unet_config(config, resolution=RES), key=jax.random.PRNGKey(5)).params,
                  "text_encoder": t5_from_config(td.t5_config(config, vocab_size=int(tok._sp.GetPieceSize())),
                                                 key=jax.random.PRNGKey(6)).params}
        return init_state(params, opt, key=jax.random.PRNGKey(7))

    got = td.warm_start(tmp_path / "b", fresh(TINY_IF), tok)
    for a, b in ((unet.params, got["unet"]), (t5.params, got["text_encoder"])):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    wider = dataclasses.replace(TINY_IF, block_out_channels=(16, 48))
    with pytest.raises(ValueError, match=r"another architecture.*down_blocks_1"):
        td.warm_start(tmp_path / "b", fresh(wider), tok)
    with pytest.raises(ValueError, match="not the caption vocabulary"):
        td.warm_start(tmp_path / "b", fresh(TINY_IF), _other_t5_tokenizer())
    with pytest.raises(ValueError, match="neither a tiny-IF run folder"):
        td.warm_start(tmp_path / "b" / "clip", fresh(TINY_IF), tok)


def test_evaluator_save_load(tmp_path):
    ev = init_evaluator(EvaluatorConfig(widths=(8,), hidden=8, resolution=RES), key=jax.random.PRNGKey(0))
    save_evaluator(tmp_path, ev)
    back = load_evaluator(tmp_path)
    x = jnp.full((2, RES, RES, 3), 0.5)
    np.testing.assert_array_equal(np.asarray(ev(x)[0]), np.asarray(back(x)[0]))
    with pytest.raises(ValueError, match="expected images"):
        back(jnp.zeros((2, 8, 8, 3)))


def test_contrastive_loss_is_clips_with_distinct_labels():
    rng = np.random.default_rng(0)
    img, txt = jnp.asarray(rng.normal(size=(5, 4))), jnp.asarray(rng.normal(size=(5, 4)))
    unit = lambda a: a / jnp.linalg.norm(a, axis=1, keepdims=True)  # noqa: E731
    logits = 10.0 * unit(img) @ unit(txt).T
    ce = lambda lg: optax.softmax_cross_entropy_with_integer_labels(lg, jnp.arange(5)).mean()  # noqa: E731
    expect = 0.5 * (ce(logits) + ce(logits.T))
    got = tc.contrastive_loss(img, txt, jnp.log(10.0), jnp.arange(5))
    np.testing.assert_allclose(float(got), float(expect), rtol=1e-5)
    # with repeated labels every same-label text is a positive: swapping two same-label rows changes nothing
    labels = jnp.array([0, 0, 1, 2, 2])
    a = tc.contrastive_loss(img, txt, jnp.log(10.0), labels)
    b = tc.contrastive_loss(img, txt[jnp.array([1, 0, 2, 4, 3])], jnp.log(10.0), labels)
    np.testing.assert_allclose(float(a), float(b), rtol=1e-5)


def test_caption_set_loss_ranks_every_caption():
    rng = np.random.default_rng(1)
    img, txt = jnp.asarray(rng.normal(size=(5, 4))), jnp.asarray(rng.normal(size=(5, 4)))
    labels = jnp.array([0, 0, 1, 2, 2])
    # with the batch's own captions as the caption set it is the batch loss
    got = tc.caption_set_loss(img, txt, txt, jnp.log(10.0), labels, labels)
    np.testing.assert_allclose(float(got), float(tc.contrastive_loss(img, txt, jnp.log(10.0), labels)), rtol=1e-5)
    # captions of a species absent from the batch are negatives: making one match the images raises the loss
    unit = lambda a: a / jnp.linalg.norm(a, axis=1, keepdims=True)  # noqa: E731
    caps = jnp.concatenate([txt, jnp.mean(unit(img), 0, keepdims=True)])
    worse = tc.caption_set_loss(img, txt, caps, jnp.log(10.0), labels, jnp.array([0, 0, 1, 2, 2, 3]))
    assert float(worse) > float(got)


def test_balanced_indices_draw_species_equally_and_resumably():
    species = np.repeat(np.arange(3), [100, 300, 600])
    idx = np.concatenate([tc.balanced_indices(species, 64, i, seed=3) for i in range(60)])
    freq = np.bincount(species[idx], minlength=3) / len(idx)
    np.testing.assert_allclose(freq, 1 / 3, atol=0.04)  # unbalanced draws would give 0.1 / 0.3 / 0.6
    np.testing.assert_array_equal(tc.balanced_indices(species, 64, 7, seed=3), tc.balanced_indices(species, 64, 7, seed=3))


def test_warm_start_takes_the_parameters_of_another_run(tmp_path):
    from posealign_jax.priors._training import adamw, train_loop, warm_start_params

    opt = adamw(learning_rate=0.1, steps=3, warmup=1, weight_decay=0.0)
    loss = lambda p, b, k: (jnp.sum((p["w"] - b["target"]) ** 2), {})  # noqa: E731
    step = jax.jit(make_train_step(loss, opt))
    start = init_state({"w": jnp.zeros(3)}, opt, key=jax.random.PRNGKey(0))
    trained, _ = train_loop(step, start, lambda i: {"target": np.ones(3, np.float32)}, steps=3, out_dir=tmp_path / "a",
                            fingerprint={"run": "a"}, progress=False)
    assert float(jnp.abs(trained.params["w"]).min()) > 0  # it moved
    got = warm_start_params(tmp_path / "a", start)
    np.testing.assert_array_equal(np.asarray(got["w"]), np.asarray(trained.params["w"]))
    other = init_state({"w": jnp.zeros(4)}, opt, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"\['w'\].*shape"):
        warm_start_params(tmp_path / "a", other)
    with pytest.raises(ValueError, match="no checkpoint"):
        warm_start_params(tmp_path / "missing", start)


def test_train_bpe_by_hand():
    from posealign_jax.models import CLIPTokenizer
    from posealign_jax.priors._vocab import BOS, EOS, train_bpe

    vocab, merges = train_bpe(["ab ab", "abc"])
    # ("a", "b</w>") occurs twice; then ("a", "b") and ("b", "c</w>") tie once each and the smaller pair goes first
    assert merges == (("a", "b</w>"), ("a", "b"), ("ab", "c</w>"))
    assert len(vocab) == 512 + 3 + 2 and vocab["ab</w>"] == 512 and vocab["abc</w>"] == 514
    assert (vocab[BOS], vocab[EOS]) == (515, 516)
    tok = CLIPTokenizer(vocab=vocab, merges=merges, max_length=6, bos_token=BOS, eos_token=EOS, pad_token=EOS, unk_token=EOS)
    np.testing.assert_array_equal(tok(["ABC  ab", "ba"]), [[515, 514, 512, 516, 516, 516],
                                                         [515, vocab["b"], vocab["a</w>"], 516, 516, 516]])
    assert train_bpe(["ab ab", "abc"], max_merges=1)[1] == merges[:1]


def test_clip_tokenizer_is_the_same_in_every_process(tokenizers):
    import subprocess
    import sys

    code = ("from posealign_jax.priors._vocab import build_clip_tokenizer as b; t = b(max_length=24); "
            "print(t._digest, t(['a grey giraffe, a 3d rendering']).tolist())")
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={**__import__("os").environ, "PYTHONHASHSEED": seed}).stdout.strip() for seed in ("1", "2")}
    assert len(outs) == 1, outs  # hash order (the ``tokenizers`` trainer's tie-break) changes nothing
    assert outs.pop().split()[0] == tokenizers[0]._digest


def test_clip_run_keeps_its_tokenizer_across_resume_and_warm_start(batch_data, tokenizers, tmp_path):
    from posealign_jax.models import CLIPTokenizer

    tok = tokenizers[0]
    ids = dict(tok.vocab)  # another valid tokeniser: two word tokens swap ids
    a, b = ids["giraffe</w>"], ids["pig</w>"]
    ids["giraffe</w>"], ids["pig</w>"] = b, a
    other = CLIPTokenizer(vocab=ids, merges=tok.merges, max_length=tok.max_length, bos_token=tok.bos_token,
                          eos_token=tok.eos_token, pad_token=tok.pad_token, unk_token=tok.unk_token)
    cfg = dataclasses.replace(TINY_CLIP, steps=2, checkpoint_every=1, max_length=tok.max_length)
    tc.run(cfg, tmp_path / "a", data=batch_data, progress=False, stop_after=1)
    assert _load_clip_tok(tmp_path / "a" / tc.TOKENIZER) == tok
    other.save(tmp_path / "a" / tc.TOKENIZER)  # the ids the run started with must be the ids it resumes with
    tc.run(cfg, tmp_path / "a", data=batch_data, progress=False, resume=True)
    assert _load_clip_tok(tmp_path / "a" / "clip") == other
    warm = dataclasses.replace(cfg, init_from=str(tmp_path / "a"))
    tc.run(warm, tmp_path / "b", data=batch_data, progress=False)  # a warm start takes the source run's tokeniser
    assert _load_clip_tok(tmp_path / "b" / "clip") == other
    with pytest.raises(ValueError, match="no clip/ snapshot"):
        tc.run(dataclasses.replace(cfg, init_from=str(tmp_path / "missing")), tmp_path / "c", data=batch_data, progress=False)
    # without a checkpoint, the exported snapshot (e.g. a copy of the shipped bundle's CLIP) is the start: the same
    # parameters as the run's final checkpoint, which that snapshot was exported from
    import shutil

    shutil.copytree(tmp_path / "a" / "clip", tmp_path / "snap" / "clip")
    like = tc.init_state(jax.tree.map(jnp.zeros_like, tc.load_clip(tmp_path / "a" / "clip", tokenizer=False).params),
                         tc.adamw(learning_rate=cfg.learning_rate, steps=cfg.steps, warmup=cfg.warmup,
                                  weight_decay=cfg.weight_decay), key=jax.random.PRNGKey(0))
    from_ckpt, from_snap = tc._warm_start(tmp_path / "a", like), tc._warm_start(tmp_path / "snap", like)
    assert jax.tree.all(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), from_ckpt, from_snap))
    assert not jax.tree.all(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), from_ckpt, like.params))
    tc.run(dataclasses.replace(cfg, init_from=str(tmp_path / "snap")), tmp_path / "d", data=batch_data, progress=False)
    assert _load_clip_tok(tmp_path / "d" / "clip") == other
    wider = dataclasses.replace(cfg, width=2 * cfg.width, init_from=str(tmp_path / "snap"))
    with pytest.raises(ValueError, match="another architecture"):
        tc.run(wider, tmp_path / "e", data=batch_data, progress=False)


def test_moving_average_of_the_parameters_steps_and_resumes(tmp_path):
    """``ema ← d·ema + (1 − d)·params`` after each update, from the initial parameters; a checkpoint carries it,
    so a resumed run's average is the uninterrupted run's; a run without one keeps checkpoints without it."""
    from posealign_jax.priors._training import adamw, load_checkpoint, train_loop

    d = 0.75
    opt = adamw(learning_rate=0.1, steps=4, warmup=1, weight_decay=0.0)
    loss = lambda p, b, k: (jnp.sum((p["w"] - b["target"]) ** 2), {})  # noqa: E731
    batch = lambda i: {"target": np.arange(3, dtype=np.float32) + i}  # noqa: E731
    step = make_train_step(loss, opt, ema_decay=d)
    start = init_state({"w": jnp.zeros(3)}, opt, key=jax.random.PRNGKey(0), ema=True)
    state, trajectory = start, [np.zeros(3)]
    for i in range(4):
        state, _ = step(state, {k: jnp.asarray(v) for k, v in batch(i).items()})
        trajectory.append(np.asarray(state.params["w"]))
    expect = trajectory[0]
    for p in trajectory[1:]:
        expect = d * expect + (1 - d) * p
    np.testing.assert_allclose(np.asarray(state.ema["w"]), expect, rtol=1e-6)
    assert not np.allclose(expect, trajectory[-1], rtol=1e-2)  # the average lags the parameters

    full, _ = train_loop(step, start, batch, steps=4, out_dir=tmp_path / "full", fingerprint={"r": 1}, progress=False)
    train_loop(step, start, batch, steps=4, out_dir=tmp_path / "cut", fingerprint={"r": 1}, progress=False, stop_after=2)
    resumed, _ = train_loop(step, start, batch, steps=4, out_dir=tmp_path / "cut", fingerprint={"r": 1}, progress=False,
                            resume=True)
    np.testing.assert_array_equal(np.asarray(full.ema["w"]), np.asarray(resumed.ema["w"]))
    np.testing.assert_array_equal(np.asarray(full.ema["w"]), np.asarray(state.ema["w"]))
    with np.load(tmp_path / "full" / "checkpoint" / "state.npz") as z:
        assert "['ema']['w']" in z.files
    plain = init_state({"w": jnp.zeros(3)}, opt, key=jax.random.PRNGKey(0))
    train_loop(make_train_step(loss, opt), plain, batch, steps=2, out_dir=tmp_path / "plain", fingerprint={"r": 2},
               progress=False)
    with np.load(tmp_path / "plain" / "checkpoint" / "state.npz") as z:
        assert not any("ema" in f for f in z.files)
    assert load_checkpoint(tmp_path / "plain" / "checkpoint", plain)[0].ema is None

    with pytest.raises(ValueError, match=r"ema_decay must be in \[0, 1\)"):
        make_train_step(loss, opt, ema_decay=1.0)
    with pytest.raises(ValueError, match="keeps no moving average"):
        make_train_step(loss, opt, ema_decay=0.5)(plain, {k: jnp.asarray(v) for k, v in batch(0).items()})
    with pytest.raises(ValueError, match="ema_decay must be in"):
        td.DiffusionTrainConfig(ema_decay=1.5)


@pytest.mark.slow  # compiles the tiny IF's training step: ~1 min of this CPU
def test_tiny_if_run_exports_the_moving_average(batch_data, tmp_path):
    """``ema_decay > 0``: snapshot/ is the checkpoint's average, snapshot_raw/ its parameters; resume keeps both."""
    from posealign_jax.models import load_unet

    cfg = dataclasses.replace(TINY_IF, steps=3, checkpoint_every=1, log_every=1, ema_decay=0.5, learning_rate=1e-2,
                              warmup=1)
    td.run(cfg, tmp_path / "full", data=batch_data, progress=False)
    td.run(cfg, tmp_path / "cut", data=batch_data, progress=False, stop_after=1)
    td.run(cfg, tmp_path / "cut", data=batch_data, progress=False, resume=True)

    def leaves(folder):
        flat = jax.tree_util.tree_flatten_with_path(load_unet(folder).params)[0]
        return {jax.tree_util.keystr(k): np.asarray(v) for k, v in flat}

    avg, raw = leaves(tmp_path / "full" / "snapshot" / "unet"), leaves(tmp_path / "full" / "snapshot_raw" / "unet")
    assert any(not np.array_equal(avg[k], raw[k]) for k in avg)
    cut = leaves(tmp_path / "cut" / "snapshot" / "unet")
    with np.load(tmp_path / "full" / "checkpoint" / "state.npz") as z:
        for k in avg:
            np.testing.assert_array_equal(avg[k], cut[k])
            np.testing.assert_array_equal(avg[k], z["['ema']['unet']" + k])
            np.testing.assert_array_equal(raw[k], z["['params']['unet']" + k])
