"""Training the tiny IF: the IF-topology U-Net at a small width, with a tiny T5 encoder trained jointly, as a DDPM.

Choices (DESIGN §9, §11):
  * 32×32, block_out_channels (32, 64, 96), one layer per block: 2.4 M parameters — DESIGN §11's 2.3 M budget point,
    at which Stage II (4 U-Net passes per view per step) costs ≈ 3.4 min per prompt on this CPU at 4 views.
  * ε-prediction only: ``out_channels = 3`` (IF's learned-variance half is not trained); the scheduler config says
    ``variance_type = "fixed_small"``, and ``guidance.sds`` accepts a C-channel output as ε.
  * Text states from a tiny T5 encoder (the same ``T5Encoder`` module as IF's T5-XXL, 2 layers of width 64) trained
    jointly with the U-Net, with a SentencePiece vocabulary of the captions: IF's own arrangement, so the pipeline
    loads the tiny IF as a DeepFloyd-IF pipeline root (unet/, scheduler/, text_encoder/, tokenizer/).
  * Caption dropout (10%: the caption becomes "", the pipeline's negative prompt) for classifier-free guidance.
  * IF's cosine schedule (``squaredcos_cap_v2``, 1000 steps), written as a diffusers ``scheduler_config.json``.
"""

from __future__ import annotations

import dataclasses
import os
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float
from ..guidance import NoiseSchedule, limit_x0, schedule_from_config
from ..models import T5Config, T5Encoder, UNet, UNetConfig, save_t5, save_unet, t5_from_config, unet_from_config
from ..models import T5EncoderModule
from .._io import write_json
from ._training import (
    CHECKPOINT,
    TrainState,
    adamw,
    balanced_indices,
    batch_indices,
    init_state,
    make_train_step,
    params_like,
    train_loop,
    warm_start_params,
)
from ._vocab import build_t5_tokenizer

DIFFUSERS_VERSION = "0.43.0"


@dataclasses.dataclass(frozen=True)
class DiffusionTrainConfig:
    """How the tiny IF is built and trained (CLI flags of ``experiments/train_tiny_if.py``).

    Attributes:
      data: PRIOR_TRAIN renders on white (the bias applies: giraffes and horses only standing).
      block_out_channels, layers_per_block, attention_head_dim, cross_attention_dim: the U-Net (IF block types).
      text_width, text_layers, text_heads, text_ff, max_length: the tiny T5 encoder.
      num_train_timesteps, beta_schedule: the noise schedule. caption_dropout: P(caption → "").
      steps, batch_size, learning_rate, warmup, weight_decay: AdamW with warm-up and cosine decay.
      seed: initialisation, batch order, noise, timesteps and dropout.
      init_from: optional warm start with the same architecture: an earlier tiny-IF run folder (its
        checkpoint's parameters) or a pipeline root / tiny-priors bundle (``unet/``, ``text_encoder/``,
        ``tokenizer/``, e.g. the shipped ``priors/weights/tiny``). Its parameters replace the random
        initialisation; the optimiser, schedule and batch order start afresh. Part of the fingerprint, so a resume
        needs the same value.
      balance_species: batches drawn with every species equally likely (with replacement, seeded per step)
        instead of epochs over the images. The world's bias leaves giraffes and horses a third of the images of
        the other species (one pose of three); this evens the species without changing which poses are seen.
      high_noise_weight_cap: each sample's ε-MSE is weighted by ``clip((1 − ᾱ_t)/ᾱ_t, 1, cap)``: 1 where the
        signal-to-noise ratio is ≥ 1, and where it is below, the weight that makes the ε-MSE equal the MSE of the
        x₀ it implies (x₀ = (x_t − √(1−ᾱ)ε)/√ᾱ), capped. The plain ε-MSE barely penalises a bad x₀ at the
        highest timesteps (an x₀ error e costs ᾱ/(1−ᾱ)·e², 2.4e-4·e² at t = 990), where ancestral sampling decides
        the layout. 1 (the default) is the plain ε-MSE.
      ema_decay: d > 0 keeps an exponential moving average of the parameters, ``ema ← d·ema + (1 − d)·params``
        after every step, starting at the initial (or warm-start) parameters; the exported ``snapshot/`` then holds
        the average and ``snapshot_raw/`` the last step's parameters. 0 (the default): no average, ``snapshot/``
        holds the last step's parameters. Diffusion models are usually sampled from such an average (DDPM,
        IF); the tiny IF's held-out samples swung by up to 0.5 per prompt between checkpoints 250 steps apart
        (experiments/RESULTS.md, "a high-noise loss weighting"), which an average over ~1/(1 − d) steps damps.
    """

    data: str = "experiments/_work/data/prior_white"
    block_out_channels: tuple[int, ...] = (32, 64, 96)
    layers_per_block: int = 1
    attention_head_dim: int = 32
    cross_attention_dim: int = 96
    text_width: int = 64
    text_layers: int = 2
    text_heads: int = 4
    text_ff: int = 128
    max_length: int = 32
    num_train_timesteps: int = 1000
    beta_schedule: str = "squaredcos_cap_v2"
    caption_dropout: float = 0.1
    steps: int = 30000
    batch_size: int = 64
    learning_rate: float = 5e-4
    warmup: int = 500
    weight_decay: float = 0.0
    seed: int = 2024
    checkpoint_every: int = 250
    log_every: int = 10
    init_from: str = ""
    balance_species: bool = False
    high_noise_weight_cap: float = 1.0
    ema_decay: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"DiffusionTrainConfig.ema_decay must be in [0, 1) (0: no moving average), got {self.ema_decay}")


def unet_config(config: DiffusionTrainConfig, *, resolution: int) -> UNetConfig:
    """The diffusers ``UNet2DConditionModel`` config of the tiny IF (IF-I's block types and options)."""
    n = len(config.block_out_channels)
    return UNetConfig.from_diffusers({
        "sample_size": resolution,
        "in_channels": 3,
        "out_channels": 3,  # ε only: IF's variance half is not trained (scheduler: variance_type fixed_small)
        "block_out_channels": list(config.block_out_channels),
        "layers_per_block": config.layers_per_block,
        "down_block_types": ["ResnetDownsampleBlock2D"] + ["SimpleCrossAttnDownBlock2D"] * (n - 1),
        "mid_block_type": "UNetMidBlock2DSimpleCrossAttn",
        "up_block_types": ["SimpleCrossAttnUpBlock2D"] * (n - 1) + ["ResnetUpsampleBlock2D"],
        "norm_num_groups": 16,
        "attention_head_dim": config.attention_head_dim,
        "cross_attention_dim": config.cross_attention_dim,
        "encoder_hid_dim": config.text_width,
        "encoder_hid_dim_type": "text_proj",
        "addition_embed_type": "text",
        "addition_embed_type_num_heads": config.text_heads,
        "cross_attention_norm": "group_norm",
        "resnet_time_scale_shift": "scale_shift",
        "act_fn": "gelu",
    })


def t5_config(config: DiffusionTrainConfig, *, vocab_size: int) -> T5Config:
    """The tiny T5 encoder's config (T5 v1.1's gated-GELU feed-forward)."""
    return T5Config(vocab_size=vocab_size, d_model=config.text_width, d_kv=config.text_width // config.text_heads,
                    d_ff=config.text_ff, num_layers=config.text_layers, num_heads=config.text_heads,
                    feed_forward_proj="gated-gelu", relative_attention_max_distance=64)


def scheduler_config(config: DiffusionTrainConfig) -> dict[str, Any]:
    """The diffusers ``DDPMScheduler`` ``scheduler_config.json`` of the training schedule."""
    return {
        "_class_name": "DDPMScheduler",
        "_diffusers_version": DIFFUSERS_VERSION,
        "num_train_timesteps": config.num_train_timesteps,
        "beta_schedule": config.beta_schedule,
        "beta_start": 0.0001,
        "beta_end": 0.02,
        "trained_betas": None,
        "prediction_type": "epsilon",
        "variance_type": "fixed_small",
        "clip_sample": True,
        "clip_sample_range": 1.0,
        # x₀ clipped at ±1, not IF stage I's dynamic thresholding (thresholding, 0.95, 1.5): on the tiny IF (32
        # held-out samples per prompt, DDPM 100, CFG 7.5) thresholding lowered the species mean on both weights
        # tried (0.85 → 0.81 and 0.85 → 0.80; experiments/RESULTS.md, "IF's dynamic thresholding")
        "thresholding": False,
        "dynamic_thresholding_ratio": 0.995,
        "sample_max_value": 1.0,
        "timestep_spacing": "leading",
        "steps_offset": 0,
        "rescale_betas_zero_snr": False,
    }


def high_noise_weight(alpha_bar: Float[Array, "*b"], cap: float) -> Float[Array, "*b"]:
    """The per-sample loss weight ``clip((1 − ᾱ)/ᾱ, 1, cap)``: 1 at SNR ≥ 1, the x₀-MSE weight 1/SNR below, capped."""
    if cap < 1.0:
        raise ValueError(f"high_noise_weight_cap must be >= 1 (1: the plain ε-MSE), got {cap}")
    return jnp.clip((1.0 - alpha_bar) / alpha_bar, 1.0, cap)


def diffusion_loss(unet_cfg: UNetConfig, t5_cfg: T5Config, params: Any, batch: dict, key: Array, *,
                   alphas_cumprod: Float[Array, " T"], caption_dropout: float, empty_ids: Array, empty_mask: Array,
                   high_noise_weight_cap: float = 1.0) -> tuple[Array, dict]:
    """ε-prediction MSE at uniform timesteps, the caption replaced by "" with probability ``caption_dropout``;
    each sample weighted by ``clip((1 − ᾱ)/ᾱ, 1, high_noise_weight_cap)`` (1: the plain ε-MSE). Aux: the
    unweighted ``eps_mse``."""
    x0 = batch["images"].astype(jnp.float32) / 127.5 - 1.0
    B = x0.shape[0]
    k_flip, k_t, k_eps, k_drop = jax.random.split(key, 4)
    flip = jax.random.bernoulli(k_flip, 0.5, (B,))
    x0 = jnp.where(flip[:, None, None, None], x0[:, :, ::-1], x0)  # the creatures are mirror-symmetric
    t = jax.random.randint(k_t, (B,), 0, alphas_cumprod.shape[0])
    eps = jax.random.normal(k_eps, x0.shape)
    a = alphas_cumprod[t][:, None, None, None]
    x_t = jnp.sqrt(a) * x0 + jnp.sqrt(1.0 - a) * eps
    drop = jax.random.bernoulli(k_drop, caption_dropout, (B,))
    ids = jnp.where(drop[:, None], empty_ids[None], batch["ids"])
    mask = jnp.where(drop[:, None], empty_mask[None], batch["mask"])
    states = T5EncoderModule(t5_cfg).apply({"params": params["text_encoder"]}, ids, mask)
    out = UNet(unet_cfg, params["unet"])(x_t, t.astype(jnp.float32), states)
    per_sample = jnp.mean((out[..., :3] - eps) ** 2, axis=(1, 2, 3))
    w = high_noise_weight(a[:, 0, 0, 0], high_noise_weight_cap)  # exactly 1 at a cap of 1
    return jnp.mean(w * per_sample), {"eps_mse": jnp.mean(per_sample)}


def _sampling_setup(unet: UNet, schedule: NoiseSchedule, cond, uncond, *, n: int, steps: int, guidance_scale):
    """What both samplers share: ᾱ, the stride and descending "leading" timesteps ``i · ⌊T/steps⌋``, and the
    classifier-free-guided ε ``ε_u + s (ε_c − ε_u)`` of ``n`` images at one timestep (one doubled batch)."""
    abar = schedule.alphas_cumprod
    stride = abar.shape[0] // steps
    ts = jnp.arange(steps)[::-1] * stride
    texts = jnp.concatenate([jnp.broadcast_to(cond, (n, *cond.shape)), jnp.broadcast_to(uncond, (n, *uncond.shape))])

    def guided(x, t):
        out = unet(jnp.concatenate([x, x]), jnp.full((2 * n,), t, jnp.float32), texts)[..., :3]
        return out[n:] + guidance_scale * (out[:n] - out[n:])

    return abar, stride, ts, guided


@partial(jax.jit, static_argnames=("n", "steps", "resolution"))
def ddim_sample(unet: UNet, schedule: NoiseSchedule, cond: Float[Array, "L D"], uncond: Float[Array, "L D"], *,
                key: Array, n: int, steps: int = 50, guidance_scale: float = 4.0, resolution: int = 32
                ) -> Float[Array, "n H W 3"]:
    """``n`` DDIM (η = 0) samples in [-1, 1] with classifier-free guidance ``ε_u + s (ε_c − ε_u)``.

    Follows diffusers' ``DDIMScheduler`` (η = 0, ``set_alpha_to_one``): "leading" timesteps ``t_i = i · ⌊T/steps⌋``;
    ``x0 = limit((x − √(1−ᾱ) ε)/√ᾱ)`` (the schedule's clipping or dynamic thresholding, :func:`limit_x0`),
    ``x ← √ᾱ_prev x0 + √(1−ᾱ_prev) ε`` (the guided ε).
    """
    abar, stride, ts, guided = _sampling_setup(unet, schedule, cond, uncond, n=n, steps=steps, guidance_scale=guidance_scale)
    x = jax.random.normal(key, (n, resolution, resolution, 3))

    def body(x, t):
        a = abar[t]
        a_prev = jnp.where(t - stride >= 0, abar[jnp.maximum(t - stride, 0)], 1.0)
        e = guided(x, t)
        x0 = limit_x0(schedule, (x - jnp.sqrt(1.0 - a) * e) / jnp.sqrt(a))
        return jnp.sqrt(a_prev) * x0 + jnp.sqrt(1.0 - a_prev) * e, None

    x, _ = jax.lax.scan(body, x, ts)
    return x


def ddpm_step(schedule: NoiseSchedule, x: Float[Array, "n H W C"], eps: Float[Array, "n H W C"], a: Float[Array, ""],
              a_prev: Float[Array, ""], z: Float[Array, "n H W C"]) -> Float[Array, "n H W C"]:
    """One ancestral step of diffusers' ``DDPMScheduler`` (``fixed_small`` variance; x₀ limited by the schedule's
    clipping or dynamic thresholding, :func:`limit_x0`) from a timestep with ``ᾱ = a`` to one with ``ᾱ = a_prev``
    (1 after the last), with the step's noise ``z`` given."""
    beta = 1.0 - a / a_prev
    x0 = limit_x0(schedule, (x - jnp.sqrt(1.0 - a) * eps) / jnp.sqrt(a))
    mean = (jnp.sqrt(a_prev) * beta / (1.0 - a)) * x0 + (jnp.sqrt(1.0 - beta) * (1.0 - a_prev) / (1.0 - a)) * x
    var = jnp.maximum((1.0 - a_prev) / (1.0 - a) * beta, 1e-20)
    return mean + jnp.where(a_prev < 1.0, jnp.sqrt(var), 0.0) * z


@partial(jax.jit, static_argnames=("n", "steps", "resolution"))
def ddpm_sample(unet: UNet, schedule: NoiseSchedule, cond: Float[Array, "L D"], uncond: Float[Array, "L D"], *,
                key: Array, n: int, steps: int = 250, guidance_scale: float = 4.0, resolution: int = 32
                ) -> Float[Array, "n H W 3"]:
    """``n`` ancestral DDPM samples in [-1, 1] with classifier-free guidance, on diffusers' "leading" timesteps
    ``t_i = i · ⌊T/steps⌋`` (:func:`ddpm_step` at each; no noise is added at the last step)."""
    abar, stride, ts, guided = _sampling_setup(unet, schedule, cond, uncond, n=n, steps=steps, guidance_scale=guidance_scale)
    k0, k_steps = jax.random.split(key)
    x = jax.random.normal(k0, (n, resolution, resolution, 3))

    def body(x, inp):
        t, k = inp
        a = abar[t]
        a_prev = jnp.where(t - stride >= 0, abar[jnp.maximum(t - stride, 0)], 1.0)
        return ddpm_step(schedule, x, guided(x, t), a, a_prev, jax.random.normal(k, x.shape)), None

    x, _ = jax.lax.scan(body, x, (ts, jax.random.split(k_steps, steps)))
    return x


def save_snapshot(folder: str | os.PathLike, unet: UNet, t5: T5Encoder, scheduler: dict[str, Any]) -> Path:
    """Write a DeepFloyd-IF-style pipeline root: ``unet/``, ``scheduler/``, ``text_encoder/``, ``tokenizer/``."""
    root = Path(folder)
    save_unet(root / "unet", unet)
    write_json(root / "scheduler" / "scheduler_config.json", scheduler)
    save_t5(root / "text_encoder", t5.replace(tokenizer=None))
    (root / "tokenizer").mkdir(parents=True, exist_ok=True)
    t5.tokenizer.save(root / "tokenizer")
    return root


def run(config: DiffusionTrainConfig, out_dir: str | os.PathLike, *, resume: bool = False, stop_after: int | None = None,
        data: dict | None = None, progress: bool = True) -> dict[str, Any]:
    """Train the tiny IF into ``out_dir`` (checkpoint/, snapshot/ pipeline root, metrics.json, history.json)."""
    from .data import load_dataset

    out = Path(out_dir)
    train = data if data is not None else load_dataset(config.data)
    images = train["images"]
    resolution = int(images.shape[1])
    tok = build_t5_tokenizer(max_length=config.max_length)
    u_cfg = unet_config(config, resolution=resolution)
    t_cfg = t5_config(config, vocab_size=int(tok._sp.GetPieceSize()))
    schedule = schedule_from_config(scheduler_config(config))
    key = jax.random.PRNGKey(config.seed)
    k_unet, k_t5, k_loop = jax.random.split(key, 3)
    params = {"unet": unet_from_config(u_cfg, key=k_unet).params, "text_encoder": t5_from_config(t_cfg, key=k_t5).params}
    captions = [str(c) for c in train["caption"]]
    uniq = sorted(set(captions))
    uniq_ids, uniq_mask = tok(uniq)
    cap_index = np.array([uniq.index(c) for c in captions])
    e_ids, e_mask = tok([""])
    optimizer = adamw(learning_rate=config.learning_rate, steps=config.steps, warmup=config.warmup,
                      weight_decay=config.weight_decay)
    loss = partial(diffusion_loss, u_cfg, t_cfg, alphas_cumprod=schedule.alphas_cumprod,
                   caption_dropout=config.caption_dropout, empty_ids=jnp.asarray(e_ids[0]), empty_mask=jnp.asarray(e_mask[0]),
                   high_noise_weight_cap=config.high_noise_weight_cap)
    keep_ema = config.ema_decay > 0.0
    step = make_train_step(loss, optimizer, ema_decay=config.ema_decay if keep_ema else None)
    n = len(images)
    train_species = np.asarray(train["species"]).astype(np.int32) if config.balance_species else None

    def batch_fn(i: int) -> dict:
        if train_species is not None:
            idx = balanced_indices(train_species, config.batch_size, i, seed=config.seed)
        else:
            idx = batch_indices(n, config.batch_size, i, seed=config.seed)
        return {"images": images[idx], "ids": uniq_ids[cap_index[idx]], "mask": uniq_mask[cap_index[idx]]}

    if config.init_from:
        params = warm_start(config.init_from, init_state(params, optimizer, key=k_loop), tok)
    # the average (when kept) starts at the parameters the run starts from, random or warm-started
    state = init_state(params, optimizer, key=k_loop, ema=keep_ema)
    state, history = train_loop(step, state, batch_fn, steps=config.steps, out_dir=out, fingerprint=config,
                                checkpoint_every=config.checkpoint_every, log_every=config.log_every, resume=resume,
                                stop_after=stop_after, desc="tiny IF", progress=progress)
    write_json(out / "history.json", history)
    exported = state.ema if keep_ema else state.params
    unet = UNet(u_cfg, exported["unet"])
    t5 = T5Encoder(params=exported["text_encoder"], config=t_cfg, tokenizer=tok)
    result: dict[str, Any] = {
        "step": int(state.step), "steps": config.steps, "n_train_images": n,
        "snapshot": "moving average of the parameters" if keep_ema else "the last step's parameters",
        "unet_parameters": int(sum(np.size(x) for x in jax.tree_util.tree_leaves(state.params["unet"]))),
        "text_encoder_parameters": int(sum(np.size(x) for x in jax.tree_util.tree_leaves(state.params["text_encoder"]))),
        "final_loss_mean_last_100_steps": _tail_mean(history, 100),
    }
    save_snapshot(out / "snapshot", unet, t5, scheduler_config(config))
    if keep_ema:
        save_snapshot(out / "snapshot_raw", UNet(u_cfg, state.params["unet"]),
                      T5Encoder(params=state.params["text_encoder"], config=t_cfg, tokenizer=tok), scheduler_config(config))
    write_json(out / "metrics.json", result)
    write_json(out / "config.json", config)
    return result


def warm_start(path: str | os.PathLike, like: TrainState, tokenizer) -> dict[str, Any]:
    """``{"unet", "text_encoder"}`` parameters from a tiny-IF run folder or a pipeline root, shaped like ``like``.

    A pipeline root (the shipped bundle, a run's ``snapshot/``) goes through the snapshot loaders; its tokenizer
    must be the one this run builds, since the text encoder's embeddings are indexed by its pieces.

    Raises:
      ValueError: neither layout is there, the tokenizers differ, or the architectures differ (names the first
        mismatched array).
    """
    from ..models import load_t5, load_unet

    root = Path(path)
    if (root / CHECKPOINT).is_dir():
        return warm_start_params(root, like)
    if not ((root / "unet").is_dir() and (root / "text_encoder").is_dir()):
        raise ValueError(f"init_from {root}: neither a tiny-IF run folder ({CHECKPOINT}/) nor a pipeline root "
                         "(unet/, text_encoder/, tokenizer/)")
    unet, t5 = load_unet(root / "unet"), load_t5(root)
    if t5.tokenizer is None or t5.tokenizer.model_proto != tokenizer.model_proto:
        raise ValueError(f"init_from {root}: tokenizer/spiece.model is missing or is not the caption vocabulary "
                         "this run builds; its text encoder cannot be warm-started")
    return params_like({"unet": unet.params, "text_encoder": t5.params}, like.params, source=str(root))


def _tail_mean(history: list[dict], steps: int) -> float | None:
    if not history:
        return None
    last = history[-1]["step"]
    vals = [r["loss"] for r in history if r["step"] > last - steps]
    return float(np.mean(vals))

