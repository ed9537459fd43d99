"""Pipeline: presets, Stage I/II loops on tiny random models loaded from torch-saved snapshots, multi-prompt vmap
equivalence, zero steps, no recompilation, non-finite handling, checkpoint/resume, 4-device sharding."""

import dataclasses
import io
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from conftest import REPO
from posealign_jax import pipeline as pl
from posealign_jax.geometry import load_mesh, mesh_from_arrays, poisson_system, save_mesh
from posealign_jax.pipeline._stage import _step
from posealign_jax.priors._vocab import train_bpe
from posealign_jax.render import RasterSettings

VMAP_TOL = 1e-4  # acceptance: P prompts in one vmap == P single runs
ZERO_STEP_RTOL = 1e-6  # acceptance: zero steps give back the input mesh
SHARD_TOL = VMAP_TOL  # the vmap criterion; batch sizes differ per device (2 vs 6), see the report

# IF's topology (ResnetDownsample + SimpleCrossAttn blocks, text_proj, text pooling, group-norm cross norm,
# scale-shift, 6 output channels) at a tiny width, 16×16.
TINY_UNET = {
    "sample_size": 16, "in_channels": 3, "out_channels": 6, "block_out_channels": [16, 32], "layers_per_block": 1,
    "down_block_types": ["ResnetDownsampleBlock2D", "SimpleCrossAttnDownBlock2D"],
    "mid_block_type": "UNetMidBlock2DSimpleCrossAttn",
    "up_block_types": ["SimpleCrossAttnUpBlock2D", "ResnetUpsampleBlock2D"],
    "norm_num_groups": 8, "attention_head_dim": 8, "cross_attention_dim": 32, "encoder_hid_dim": 12,
    "encoder_hid_dim_type": "text_proj", "addition_embed_type": "text", "addition_embed_type_num_heads": 2,
    "cross_attention_norm": "group_norm", "resnet_time_scale_shift": "scale_shift", "act_fn": "gelu",
}
SENTENCES = ["a giraffe", "a pig", "a horse standing", "a 3d rendering of an elephant", "a teddy bear sitting", "a dachshund"]
PROMPTS = ["a giraffe", "a pig", "a horse"]
TEXT_LEN = 8


def _spiece(folder):
    import sentencepiece

    buf = io.BytesIO()
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(SENTENCES * 8), model_writer=buf, vocab_size=28, model_type="unigram",
        pad_id=0, eos_id=1, unk_id=2, bos_id=-1, character_coverage=1.0, minloglevel=2,
    )
    (folder / "spiece.model").write_bytes(buf.getvalue())
    (folder / "tokenizer_config.json").write_text(json.dumps({"model_max_length": TEXT_LEN, "extra_ids": 0}))


def _clip_bpe(folder) -> dict:
    # The package's deterministic BPE, not the `tokenizers` trainer: that one breaks ties in hash order, so its
    # vocabulary — and with it every embedding and loss below — changed from one process to the next: the likely
    # reason one full suite in several put test_three_prompts_in_one_vmap_equal_three_single_runs[2] past VMAP_TOL
    # (1.79e-4; see the test).
    vocab, merges = train_bpe(SENTENCES)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n")
    (folder / "tokenizer_config.json").write_text(json.dumps({"model_max_length": TEXT_LEN}))
    return vocab


@pytest.fixture(scope="module")
def snapshots(tmp_path_factory):
    """Tiny random snapshots written by torch: an IF-style pipeline root (unet, scheduler, T5 + tokenizer) and a CLIP."""
    import diffusers
    import torch
    import transformers

    root = tmp_path_factory.mktemp("if_tiny")
    torch.manual_seed(0)
    diffusers.UNet2DConditionModel(**TINY_UNET).save_pretrained(root / "unet")
    diffusers.DDPMScheduler(beta_schedule="squaredcos_cap_v2", variance_type="learned_range").save_pretrained(root / "scheduler")
    t5 = transformers.T5EncoderModel(transformers.T5Config(
        vocab_size=64, d_model=12, d_kv=4, d_ff=16, num_layers=1, num_heads=3, feed_forward_proj="gated-gelu",
        dropout_rate=0.0, is_encoder_decoder=False, use_cache=False))
    t5.save_pretrained(root / "text_encoder")
    (root / "tokenizer").mkdir()
    _spiece(root / "tokenizer")
    clip_dir = tmp_path_factory.mktemp("clip_tiny")
    vocab = _clip_bpe(clip_dir)
    eos = vocab["<|endoftext|>"]
    config = transformers.CLIPConfig(
        text_config=dict(vocab_size=len(vocab), hidden_size=16, intermediate_size=24, num_hidden_layers=1, num_attention_heads=2,
                         max_position_embeddings=TEXT_LEN, bos_token_id=vocab["<|startoftext|>"], eos_token_id=eos, pad_token_id=eos),
        vision_config=dict(hidden_size=16, intermediate_size=24, num_hidden_layers=1, num_attention_heads=2, image_size=16, patch_size=8),
        projection_dim=8,
    )
    transformers.CLIPModel(config).eval().save_pretrained(clip_dir)
    return root, clip_dir


@pytest.fixture(scope="module")
def world(snapshots):
    root, clip_dir = snapshots
    priors = pl.load_priors(diffusion=root, clip=clip_dir)
    ico = trimesh.creation.icosphere(2)  # 162 vertices, 320 faces
    mesh = mesh_from_arrays(ico.vertices * [1.0, 0.8, 0.6], ico.faces)
    system = poisson_system(mesh.vertices, mesh.faces)
    raster = RasterSettings(pair_capacity=8192)
    s1 = pl.Stage1Config(steps=2, views=2, raster=raster)
    s2 = pl.Stage2Config(steps=2, views=2, raster=raster)
    config = pl.RunConfig(stage1=s1, stage2=s2, base_prompt="an animal")
    emb = pl.embed_prompts(priors, PROMPTS, config=config)
    keys = pl.prompt_keys(jax.random.PRNGKey(7), len(PROMPTS))
    return dict(priors=priors, mesh=mesh, system=system, s1=s1, s2=s2, config=config, emb=emb, keys=keys, results={})


def _run(world, stage, idx, **options):
    """Stage ``stage`` for the prompts ``idx`` (each with its own key from ``world['keys']``)."""
    idx = list(idx)
    emb = world["emb"].take(idx)
    keys = world["keys"][np.asarray(idx)]
    config = world["s1"] if stage == 1 else world["s2"]
    init = None
    if stage == 2:
        init = _stage1_all(world).vertices[np.asarray(idx)]
    return pl.run_stage(world["mesh"], world["priors"], emb, config=config, key=keys, init_vertices=init, system=world["system"], **options)


def _stage1_all(world):
    if "s1_all" not in world["results"]:
        world["results"]["s1_all"] = _run(world, 1, range(3))
    return world["results"]["s1_all"]


# --- configs ------------------------------------------------------------------------------------------------------


def test_presets_and_defaults():
    p = pl.preset("posealign")
    assert p == pl.RunConfig()
    assert (p.stage1.representation, p.stage1.guidance, p.stage1.steps, p.stage1.learning_rate) == ("laplacian", "clip", 200, 2e-5)
    s2 = p.stage2
    assert (s2.representation, s2.guidance, s2.steps, s2.learning_rate, s2.views) == ("jacobian", "pose_aligned", 800, 2.5e-3, 8)
    assert (s2.guidance_scale, s2.guidance_weight, s2.reference_ratio, s2.t_range) == (100.0, 100.0, 0.5, (0.02, 0.98))
    td, mu = pl.preset("textdeformer"), pl.preset("meshup")
    assert td.stage1 is None and td.stage2.guidance == "clip" and td.stage2.representation == "jacobian"
    assert mu.stage1 is None and mu.stage2.guidance == "sds" and mu.stage2.regularizer_weight == 5e4
    assert pl.preset("no_stage1").stage1 is None and pl.preset("no_stage1").stage2 == s2
    assert pl.preset("no_sharing").stage2.guidance == "sds"
    assert pl.preset("reference_at_t").stage2.reference_ratio == 1.0
    assert pl.preset("stage1_jacobians").stage1.representation == "jacobian"
    assert set(pl.PRESETS) == {"posealign", "textdeformer", "meshup", "no_stage1", "no_sharing", "reference_at_t", "stage1_jacobians"}
    with pytest.raises(ValueError, match="valid presets: posealign, textdeformer, meshup"):
        pl.preset("dreamfusion")
    with pytest.raises(ValueError, match="regularizer='paper' needs representation='jacobian'"):
        pl.Stage1Config(regularizer="paper")
    with pytest.raises(ValueError, match="guidance='nope'"):
        pl.Stage2Config(guidance="nope")


def test_rotation_regularizer_charges_rotation_and_not_stretch():
    from posealign_jax.pipeline._stage import _regularizer

    cfg = pl.Stage2Config(regularizer="none", rotation_weight=3.0)
    th = 0.4
    c, s = np.cos(th), np.sin(th)
    rot = jnp.asarray([[[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]], jnp.float32)
    stretch = jnp.asarray([np.diag([2.0, 0.5, 1.3])], jnp.float32)
    # ‖skew(R)‖² = 2 sin²θ for a rotation by θ; a symmetric stretch has no skew part
    np.testing.assert_allclose(_regularizer(rot, cfg), 3.0 * 2 * s**2, rtol=1e-6)
    assert float(_regularizer(stretch, cfg)) == 0.0 and float(_regularizer(jnp.eye(3)[None], cfg)) == 0.0
    # it adds to the paper's term; finite differences agree with its gradient
    both = pl.Stage2Config(rotation_weight=3.0, regularizer_weight=2.0)
    J = jnp.asarray(np.random.default_rng(0).normal(size=(5, 3, 3)) * 0.2 + np.eye(3), jnp.float64 if jax.config.x64_enabled else jnp.float32)
    paper = pl.Stage2Config(regularizer_weight=2.0)
    np.testing.assert_allclose(_regularizer(J, both), _regularizer(J, paper) + _regularizer(J, cfg), rtol=1e-6)
    g = jax.grad(lambda j: _regularizer(j, cfg))(J)
    np.testing.assert_allclose(g, 3.0 * (J - jnp.swapaxes(J, -1, -2)) / 5, rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="rotation_weight needs representation='jacobian'"):
        pl.Stage1Config(rotation_weight=1.0)


def test_bad_prompts_are_rejected(world):
    with pytest.raises(ValueError, match="prompt 1 is empty"):
        pl.embed_prompts(world["priors"], ["a pig", "  "], config=world["config"])
    with pytest.raises(ValueError, match="non-empty sequence"):
        pl.embed_prompts(world["priors"], "a pig", config=world["config"])
    with pytest.raises(ValueError, match="needs Priors.clip"):
        pl.embed_prompts(dataclasses.replace(world["priors"], clip=None), ["a pig"], config=world["config"])


def test_negative_prompt_moves_only_the_unconditional_states_by_its_weight(world):
    priors, config = world["priors"], world["config"]
    plain = pl.embed_prompts(priors, PROMPTS, config=config)
    neg = {w: pl.embed_prompts(priors, PROMPTS, config=dataclasses.replace(config, negative_prompt="a horse", negative_weight=w))
           for w in (0.0, 0.25, 1.0)}
    for e in neg.values():  # the prompts' own states, the reference's and CLIP's targets do not change
        for name in ("cond", "reference", "clip_text", "clip_base"):
            np.testing.assert_array_equal(np.asarray(getattr(e, name)), np.asarray(getattr(plain, name)), err_msg=name)
    np.testing.assert_array_equal(np.asarray(neg[0.0].uncond), np.asarray(plain.uncond))
    horse = pl.embed_prompts(priors, ["a horse"], config=config).cond[0]  # read with the suffix, as a prompt
    np.testing.assert_allclose(np.asarray(neg[1.0].uncond), np.broadcast_to(np.asarray(horse), plain.uncond.shape), atol=1e-6)
    np.testing.assert_allclose(np.asarray(neg[0.25].uncond), 0.75 * np.asarray(plain.uncond) + 0.25 * np.asarray(neg[1.0].uncond),
                               atol=1e-6)
    assert np.abs(np.asarray(neg[1.0].uncond) - np.asarray(plain.uncond)).max() > 1e-3
    for bad in (-0.1, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match="negative_weight"):
            dataclasses.replace(config, negative_prompt="a horse", negative_weight=bad)


def test_the_default_job_steers_away_from_its_source_species_and_a_given_mesh_from_nothing():
    cfg, origin, unused = pl.resolve_config(pl.Job(), {"negative_weight": 0.25})
    assert (cfg.negative_prompt, cfg.negative_weight) == ("a " + pl.DEFAULT_SPECIES, 0.25) and not unused
    assert origin["negative_prompt"] == "default job" and origin["negative_weight"] == "recommended"
    cfg, origin, _ = pl.resolve_config(pl.Job(mesh="mine.obj"), {})
    assert (cfg.negative_prompt, cfg.negative_weight) == ("", 1.0) and origin["negative_weight"] == "preset"
    cfg, origin, _ = pl.resolve_config(pl.Job(negative_prompt="", negative_weight=0.5), {"negative_weight": 0.25})
    assert (cfg.negative_prompt, cfg.negative_weight) == ("", 0.5) and origin["negative_weight"] == "flag"
    with pytest.raises(pl.JobError, match="negative_weight.*MANIFEST"):
        pl.resolve_config(pl.Job(), {"negative_weight": 2.0})


def test_a_stage_s_views_come_before_views_and_views_before_the_bundle():
    rec = {"stage1_views": 4, "stage2_views": 4}
    cfg, origin, _ = pl.resolve_config(pl.Job(), rec)
    assert (cfg.stage1.views, cfg.stage2.views) == (4, 4) and origin["stage2.views"] == "recommended"
    cfg, origin, _ = pl.resolve_config(pl.Job(views=2), rec)
    assert (cfg.stage1.views, cfg.stage2.views) == (2, 2) and origin["stage1.views"] == origin["stage2.views"] == "flag"
    cfg, origin, _ = pl.resolve_config(pl.Job(views=2, stage2_views=8), rec)
    assert (cfg.stage1.views, cfg.stage2.views) == (2, 8)
    cfg, origin, _ = pl.resolve_config(pl.Job(stage1_views=6), rec)
    assert (cfg.stage1.views, cfg.stage2.views) == (6, 4) and origin["stage2.views"] == "recommended"
    with pytest.raises(pl.JobError, match="--stage1-views: preset 'meshup' has no Stage I"):
        pl.resolve_config(pl.Job(preset="meshup", stage1_views=2), rec)


def test_stage1_s_directional_term_starts_from_the_base_prompt_the_default_job_s_source_by_default():
    cfg, origin, _ = pl.resolve_config(pl.Job(), {})
    assert cfg.stage1.directional_weight == 0 and cfg.base_prompt == ""  # off: the default job's text batch unchanged
    cfg, origin, _ = pl.resolve_config(pl.Job(stage1_directional_weight=0.5), {})
    assert (cfg.stage1.directional_weight, cfg.base_prompt) == (0.5, pl.DEFAULT_NEGATIVE_PROMPT)
    assert origin["stage1.directional_weight"] == "flag" and origin["base_prompt"] == "default job"
    assert cfg.stage2.directional_weight == 0  # Stage I's only
    cfg, origin, _ = pl.resolve_config(pl.Job(mesh="mine.obj", base_prompt="a pig"), {"stage1_directional_weight": 1.0})
    assert (cfg.stage1.directional_weight, cfg.base_prompt) == (1.0, "a pig") and origin["stage1.directional_weight"] == "recommended"
    with pytest.raises(pl.JobError, match="--stage1-directional-weight: give --base-prompt TEXT"):
        pl.resolve_config(pl.Job(mesh="mine.obj", stage1_directional_weight=1.0), {})
    with pytest.raises(pl.JobError, match="--stage1-directional-weight: give --base-prompt TEXT"):
        pl.resolve_config(pl.Job(mesh="mine.obj", stage1_directional_weight=1.0, base_prompt="  "), {})
    with pytest.raises(pl.JobError, match="--stage1-directional-weight: preset 'meshup' has no Stage I"):
        pl.resolve_config(pl.Job(preset="meshup", stage1_directional_weight=1.0), {})


# --- zero steps ---------------------------------------------------------------------------------------------------


def test_zero_steps_give_back_the_input_mesh_in_its_frame(world, tmp_path):
    ico = trimesh.creation.icosphere(2)
    raw = ico.vertices * [3.0, 2.0, 1.5] + [10.0, -4.0, 2.0]
    src = tmp_path / "in.obj"
    trimesh.Trimesh(raw, ico.faces, process=False).export(src)
    mesh = load_mesh(src)
    config = dataclasses.replace(
        world["config"], stage1=dataclasses.replace(world["s1"], steps=0), stage2=dataclasses.replace(world["s2"], steps=0)
    )
    result = pl.run(mesh, world["priors"], world["emb"], config=config)
    assert result.vertices.shape == (3, mesh.n_vertices, 3)
    for i, V in enumerate(result.vertices):
        out = tmp_path / f"out{i}.obj"
        save_mesh(out, mesh, vertices=V)
        back = trimesh.load(out, process=False)
        np.testing.assert_array_equal(np.asarray(back.faces), ico.faces)
        rel = np.abs(np.asarray(back.vertices) - raw).max() / np.abs(raw).max()
        assert rel <= ZERO_STEP_RTOL, rel
    assert result.stage1.steps_run == 0 and result.stage2.steps_run == 0 and result.stage2.history.shape == (3, 0, 3)


# --- one vmap over prompts == single runs; no recompilation --------------------------------------------------------


# The batched and single programs round differently (measured: 2e-9 to 2e-8 x scale apart here). Two Adam steps
# from the tiny random models are sensitive to the last bit of their input: 1-ulp perturbations of the Stage II start
# moved prompt 1's result by 6e-5 x scale in 3 of 8 tries (1e-7 in the others; up to 1.5e-4 under an earlier
# process's vocabulary). With the hash-order vocabulary each process tested other inputs, likely why one suite in
# several failed here; the inputs are now the same in every process (see _clip_bpe).
@pytest.mark.parametrize("stage", [1, 2])
def test_three_prompts_in_one_vmap_equal_three_single_runs(world, stage):
    before = _step._cache_size()
    together = _stage1_all(world) if stage == 1 else _run(world, 2, range(3))
    assert together.compiles == 1 and together.steps_run == 2
    assert _step._cache_size() - before <= 1  # one compilation for the whole 2-step run: no recompilation
    world["results"][f"s{stage}_all"] = together
    singles = [_run(world, stage, [i]) for i in range(3)]
    mid = _step._cache_size()
    singles.append(_run(world, stage, [0]))  # a further run of the same shapes compiles nothing
    assert _step._cache_size() == mid
    for i in range(3):
        scale = np.abs(together.vertices[i]).max()
        assert np.abs(singles[i].vertices[0] - together.vertices[i]).max() <= VMAP_TOL * scale
        np.testing.assert_allclose(singles[i].losses[0], together.losses[i], rtol=VMAP_TOL)
    assert np.isfinite(together.losses).all() and (together.failed_step == -1).all()
    moved = np.abs(together.vertices - (_stage1_all(world).vertices if stage == 2 else world["mesh"].vertices)).max()
    assert moved > 0  # the optimiser moved the mesh
    world["results"][f"s{stage}_single0"] = singles[0]


def test_another_guidance_scale_reuses_the_compiled_step_and_changes_the_result(world):
    """The CFG scale is traced: a second scale compiles nothing, and it is the scale that was asked for."""
    init = _stage1_all(world).vertices[:1]
    run = lambda cfg: pl.run_stage(world["mesh"], world["priors"], world["emb"].take([0]), config=cfg,  # noqa: E731
                                   key=world["keys"][:1], init_vertices=init, system=world["system"])
    a = run(dataclasses.replace(world["s2"], guidance_scale=3.0))
    before = _step._cache_size()
    b = run(dataclasses.replace(world["s2"], guidance_scale=30.0))
    assert _step._cache_size() == before
    again = run(dataclasses.replace(world["s2"], guidance_scale=3.0))
    np.testing.assert_array_equal(again.vertices, a.vertices)  # the same scale, the same result
    assert np.abs(b.vertices - a.vertices).max() > 0  # a different scale acts


# --- non-finite values --------------------------------------------------------------------------------------------


def test_non_finite_loss_freezes_that_prompt_and_keeps_its_last_good_state(world):
    good = _stage1_all(world)
    emb = world["emb"]
    bad = dataclasses.replace(emb, clip_text=emb.clip_text.at[1].set(jnp.nan))
    result = pl.run_stage(world["mesh"], world["priors"], bad, config=world["s1"], key=world["keys"], system=world["system"])
    np.testing.assert_array_equal(result.failed_step, [-1, 0, -1])
    assert result.failures == ["prompt 'a pig': non-finite loss, gradient or parameters at step 0; kept the starting state"]
    np.testing.assert_array_equal(result.vertices[1], world["mesh"].vertices)  # the last good state: the start
    np.testing.assert_allclose(result.vertices[[0, 2]], good.vertices[[0, 2]], rtol=0, atol=1e-6)
    assert np.isnan(result.losses[1, 0])


def test_all_prompts_failing_stops_the_loop(world):
    emb = world["emb"].take([0])
    bad = dataclasses.replace(emb, clip_text=emb.clip_text * jnp.nan)
    result = pl.run_stage(world["mesh"], world["priors"], bad, config=world["s1"], key=world["keys"][:1], system=world["system"])
    assert result.steps_run == 1 and result.failed_step.tolist() == [0]


# --- checkpoint / resume --------------------------------------------------------------------------------------------


def test_resume_from_a_checkpoint_ends_where_an_uninterrupted_run_does(world, tmp_path):
    full = world["results"].get("s2_single0") or _run(world, 2, [0])
    saved = []
    part = _run(world, 2, [0], stop_after=1, on_checkpoint=lambda s: saved.append(pl.save_state(tmp_path / "ckpt.npz", s)))
    assert part.steps_run == 1 and saved
    assert np.isnan(part.losses[0, 1]) and np.isfinite(part.losses[0, 0])
    resumed = _run(world, 2, [0], state=tmp_path / "ckpt.npz")
    assert resumed.steps_run == 1
    np.testing.assert_array_equal(resumed.vertices, full.vertices)
    np.testing.assert_array_equal(resumed.losses, full.losses)
    for a, b in zip(jax.tree_util.tree_leaves(resumed.state), jax.tree_util.tree_leaves(full.state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="state leaf 0: shape"):
        _run(world, 2, [0, 1], state=tmp_path / "ckpt.npz")


# --- the real-weights path ------------------------------------------------------------------------------------------


def test_snapshots_through_the_loaders_run_both_stages(world):
    """``load_priors`` on torch-saved diffusers/transformers snapshots, prompts embedded by T5 and CLIP, 2 + 2 steps."""
    priors = world["priors"]
    assert priors.unet.config.out_channels == 6 and priors.schedule.variance_type == "learned_range"
    assert priors.resolution == 16 and priors.clip.tokenizer is not None
    result = pl.run(world["mesh"], priors, ["a giraffe"], config=world["config"], system=world["system"])
    assert result.stage1.steps_run == 2 and result.stage2.steps_run == 2 and not result.failures
    assert np.isfinite(result.vertices).all() and np.abs(result.vertices[0] - world["mesh"].vertices).max() > 0
    assert result.prompts.cond.shape == (1, TEXT_LEN, 12)


# --- sharding over 4 (forced host) devices ---------------------------------------------------------------------------

SHARD_SCRIPT = textwrap.dedent(
    """
    import numpy as np, jax, jax.numpy as jnp, trimesh
    from posealign_jax import pipeline as pl
    from posealign_jax.geometry import mesh_from_arrays, poisson_system
    from posealign_jax.models import CLIPConfig, CLIPTextConfig, CLIPVisionConfig, clip_from_config
    from posealign_jax.render import RasterSettings
    assert jax.device_count() == 4, jax.devices()
    clip = clip_from_config(CLIPConfig(
        text=CLIPTextConfig(vocab_size=64, hidden_size=16, intermediate_size=24, num_hidden_layers=1, num_attention_heads=2,
                            max_position_embeddings=8, eos_token_id=63, bos_token_id=62, pad_token_id=1),
        vision=CLIPVisionConfig(hidden_size=16, intermediate_size=24, num_hidden_layers=1, num_attention_heads=2, image_size=16, patch_size=8),
        projection_dim=8), key=jax.random.PRNGKey(0))
    ico = trimesh.creation.icosphere(2)
    mesh = mesh_from_arrays(ico.vertices * [1.0, 0.8, 0.6], ico.faces)
    rng = np.random.default_rng(0)
    text = rng.normal(size=(6, 8)).astype(np.float32)
    emb = pl.PromptEmbeddings(texts=tuple("abcdef"), clip_text=jnp.asarray(text / np.linalg.norm(text, axis=1, keepdims=True)),
                              clip_base=jnp.zeros((6, 8)))
    config = pl.Stage1Config(steps=2, views=2, raster=RasterSettings(pair_capacity=8192))
    priors = pl.Priors(clip=clip)
    system = poisson_system(mesh.vertices, mesh.faces)
    plain = pl.run_stage(mesh, priors, emb, config=config, key=jax.random.PRNGKey(3), system=system)
    sharded = pl.run_stage(mesh, priors, emb, config=config, key=jax.random.PRNGKey(3), system=system, devices=4)
    err = float(np.abs(plain.vertices - sharded.vertices).max() / np.abs(plain.vertices).max())
    moved = float(np.abs(plain.vertices - mesh.vertices).max())
    print("RESULT", err, moved, float(np.abs(plain.losses - sharded.losses).max()), sharded.compiles)
    """
)


def test_four_device_sharded_run_equals_the_unsharded_one():
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()  # keeps conftest's -O1
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], env=env, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")][-1]
    err, moved, loss_err, compiles = map(float, line.split()[1:])
    assert moved > 0 and err <= SHARD_TOL and loss_err <= 1e-5 and compiles == 1, line


DISTRIBUTED_SCRIPT = SHARD_SCRIPT.replace(
    "assert jax.device_count() == 4, jax.devices()",
    "import sys; pl.initialize_distributed(coordinator_address=sys.argv[2], num_processes=2, process_id=int(sys.argv[1]))\n"
    "assert jax.device_count() == 4 and jax.local_device_count() == 2, jax.devices()",
).replace("devices=4)", 'devices="all")')


def distributed_setup() -> tuple[str, dict[str, str]]:
    """A free localhost port for a jax.distributed coordinator, and the environment of a process with 2 CPU devices."""
    import socket

    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        address = f"localhost:{sock.getsockname()[1]}"
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    return address, {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}


@pytest.mark.slow  # two processes compiling at once: about 2 minutes of both cores
def test_two_processes_joined_by_jax_distributed_give_the_single_process_result():
    """Two processes on localhost (2 CPU devices each) joined by ``pl.initialize_distributed``: the prompt axis sharded
    over all 4 devices gives what one process gives unsharded, and both processes hold the whole result."""
    address, env = distributed_setup()
    procs = [subprocess.Popen([sys.executable, "-c", DISTRIBUTED_SCRIPT, str(i), address], env=env, cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = [p.communicate(timeout=900) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-4000:]
    results = [[float(v) for v in [ln for ln in out.splitlines() if ln.startswith("RESULT")][-1].split()[1:]] for out, _ in outs]
    for err, moved, loss_err, compiles in results:
        assert moved > 0 and err <= SHARD_TOL and loss_err <= 1e-5 and compiles == 1, results
    assert results[0] == results[1]  # each process compared the same gathered result with the same unsharded one


def test_real_snapshots_load_and_run_in_half_precision(world, snapshots, tmp_path):
    """``--dtype float16``: ``load_models`` converts real snapshots' weights; both stages run on them."""
    root, clip_dir = snapshots
    models = pl.load_models(str(root), str(clip_dir), need_diffusion=True, need_clip=True, dtype="float16")
    p16 = models.priors
    assert p16.unet.dtype == np.float16 and models.description["dtype"] == "float16"
    assert {a.dtype for a in jax.tree_util.tree_leaves(p16.clip.params)} == {np.dtype(np.float16)}
    emb = pl.embed_prompts(p16, ["a giraffe"], config=world["config"])
    result = pl.run(world["mesh"], p16, ["a giraffe"], config=world["config"], system=world["system"])
    assert result.stage2.steps_run == 2 and not result.failures and np.isfinite(result.vertices).all()
    assert np.abs(result.vertices[0] - world["mesh"].vertices).max() > 0 and emb.cond.dtype == np.float32
    with pytest.raises(pl.JobError, match="the tiny priors run in float32"):
        pl.run_job(pl.Job(dtype="float16"), tmp_path / "tiny16")
    with pytest.raises(pl.JobError, match="--dtype 'float8'"):
        pl.run_job(pl.Job(dtype="float8"), tmp_path / "bad")


def test_a_real_snapshot_job_whose_planned_step_cannot_fit_is_refused_unless_forced(snapshots, tmp_path, monkeypatch):
    """With real snapshots ``run_job`` plans each step (every resident model, XLA's temporaries) before it writes
    anything, and refuses one that does not fit; ``force=True`` runs it."""
    import shutil

    from posealign_jax.pipeline import _memory, _plan
    from posealign_jax.priors import world as tiny_world

    root, clip_dir = snapshots
    model = tmp_path / "if_long"  # the same snapshot, reading prompts with the preset's suffix (", a 3d rendering")
    shutil.copytree(root, model)
    (model / "tokenizer" / "tokenizer_config.json").write_text(json.dumps({"model_max_length": 24, "extra_ids": 0}))
    mesh = save_mesh(tmp_path / "pig.obj", tiny_world.make_creature("pig", "standing", seed=900000, target_faces=500))
    job = pl.Job(mesh=mesh, prompts=("a cow",), model=str(model), clip=str(clip_dir), stage1_steps=1, stage2_steps=1,
                 views=1, picture_size=32, turntable_frames=1, score_views=0, evaluator_views=0)
    planned = []
    real_stage_plan = _plan._stage_plan
    monkeypatch.setattr(_plan, "_stage_plan", lambda *a, **k: planned.append(real_stage_plan(*a, **k)) or planned[-1])
    from posealign_jax.pipeline import _job

    monkeypatch.setattr(_memory, "available_memory", lambda: 2**20)  # 1 MiB: the models fit, a step does not
    monkeypatch.setattr(_job, "_check_memory", lambda *a, **k: None)  # (the lower bounds: tested in test_run_cli)
    with pytest.raises(pl.JobError, match=r"Stage I's step is planned at .* more than the 1.0 MiB available"):
        pl.run_job(job, tmp_path / "refused")
    assert not (tmp_path / "refused" / "config.json").exists() and len(planned) == 1
    peak = planned[0]["memory"]
    assert peak["peak"] > 2**20 and peak["models_resident"] > 0 and peak["temporaries"] > 0
    result = pl.run_job(job, tmp_path / "forced", force=True)
    assert result.status == "done" and np.isfinite(result.vertices).all() and len(planned) == 1  # no plan when forced
