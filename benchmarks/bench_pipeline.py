"""Per-step time of Stage I and Stage II, with a breakdown (render, model, solve, optimiser), 1 vs 3 prompts.

Tiny random models (an IF-topology U-Net and a small CLIP, the configs below) on an icosphere; every part is
jitted, warmed up, timed with ``block_until_ready``, and compile time is reported separately. The breakdown
times each part alone, vmapped over the same prompts as the full step:
  render     — fwd+bwd of the views (Stage II: the deformed mesh fwd+bwd plus the source fwd, the reference);
  model      — CLIP image tower fwd+bwd (Stage I) / the U-Net's CFG + reference forward inside ``sds`` (Stage II);
  solve      — the Poisson solve's value and gradient (host Cholesky through ``pure_callback``);
  optimiser  — the Adam update.
The parts do not add up exactly to the step (fusion, the host callback's overhead, the loss glue).

``--default-job`` replaces the icosphere and the random models by what ``python -m posealign_jax.run`` uses with no
arguments: the default source creature, the shipped tiny priors (``priors.load("tiny")``), the first default prompt
(1 prompt) or all three (3 prompts), embedded by the real text encoders, and the bundle's recommended Stage II
guidance scale.

    .venv/bin/python benchmarks/bench_pipeline.py [--subdivisions 3] [--views 4] [--resolution 32] [--repeats 3]
    .venv/bin/python benchmarks/bench_pipeline.py --default-job --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import trimesh

from posealign_jax import pipeline as pl
from posealign_jax.geometry import mesh_from_arrays, poisson_system
from posealign_jax.guidance import SDSReference, clip_loss, schedule_from_config, sds
from posealign_jax.models import CLIPConfig, CLIPTextConfig, CLIPVisionConfig, clip_from_config, unet_from_config
from posealign_jax.render import backgrounds, render, sample_cameras

UNET = {
    "in_channels": 3, "out_channels": 6, "block_out_channels": [32, 64, 96], "layers_per_block": 1,
    "down_block_types": ["ResnetDownsampleBlock2D", "SimpleCrossAttnDownBlock2D", "SimpleCrossAttnDownBlock2D"],
    "mid_block_type": "UNetMidBlock2DSimpleCrossAttn",
    "up_block_types": ["SimpleCrossAttnUpBlock2D", "SimpleCrossAttnUpBlock2D", "ResnetUpsampleBlock2D"],
    "norm_num_groups": 8, "attention_head_dim": 16, "cross_attention_dim": 64, "encoder_hid_dim": 32,
    "encoder_hid_dim_type": "text_proj", "addition_embed_type": "text", "addition_embed_type_num_heads": 2,
    "cross_attention_norm": "group_norm", "resnet_time_scale_shift": "scale_shift", "act_fn": "gelu",
}
TEXT_LEN = 8


def clip_config(size: int) -> CLIPConfig:
    return CLIPConfig(
        text=CLIPTextConfig(vocab_size=64, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                            max_position_embeddings=TEXT_LEN, eos_token_id=63, bos_token_id=62, pad_token_id=1),
        vision=CLIPVisionConfig(hidden_size=48, intermediate_size=96, num_hidden_layers=2, num_attention_heads=4,
                                image_size=size, patch_size=size // 4),
        projection_dim=32,
    )


def timed(fn, *args, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), compile_s


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subdivisions", type=int, default=3, help="icosphere subdivisions (3: 642 vertices, 1280 faces)")
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--resolution", type=int, default=32, help="render size of both stages (the tiny priors' size)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--default-job", action="store_true",
                    help="the default job: default creature, shipped tiny priors, real prompts (ignores --subdivisions)")
    ap.add_argument("--stages", default="1,2", help="which stages to time: 1, 2 or 1,2")
    ap.add_argument("--prompts", default="1,3", help="prompt counts to time: 1, 3 or 1,3")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows to this JSON file (benchmarks/ab.py)")
    args = ap.parse_args()
    stages = {int(x) for x in args.stages.split(",")}
    prompt_counts = [int(x) for x in args.prompts.split(",")]
    rows = []

    R = args.resolution
    stage2_extra = {}
    if args.default_job:
        import warnings

        from posealign_jax import priors as tiny_priors
        from posealign_jax.pipeline import DEFAULT_PROMPTS, load_source

        mesh = load_source(None, None)[0]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the trial bundle's warning; the timing does not depend on it
            bundle = tiny_priors.load("tiny")
        rec = bundle.manifest.get("recommended", {})
        R = int(rec.get("resolution", R))
        stage2_extra = {"guidance_scale": float(rec["guidance_scale"])} if "guidance_scale" in rec else {}
        priors = pl.Priors.from_tiny(bundle)
        unet, clip, schedule = priors.unet, priors.clip, priors.schedule
    else:
        ico = trimesh.creation.icosphere(args.subdivisions)
        mesh = mesh_from_arrays(ico.vertices * [1.0, 0.8, 0.6], ico.faces)
        unet = unet_from_config({**UNET, "sample_size": R}, key=jax.random.PRNGKey(0))
        clip = clip_from_config(clip_config(R), key=jax.random.PRNGKey(1))
        schedule = schedule_from_config({"beta_schedule": "squaredcos_cap_v2", "variance_type": "learned_range"})
        priors = pl.Priors(unet=unet, schedule=schedule, clip=clip)
    system = poisson_system(mesh.vertices, mesh.faces)
    F = jnp.asarray(mesh.faces, jnp.int32)
    V0 = jnp.asarray(mesh.vertices, jnp.float32)
    rng = np.random.default_rng(0)
    n_params = sum(int(np.prod(a.shape)) for a in jax.tree_util.tree_leaves(unet.params))
    cores = len(os.sched_getaffinity(0))
    print(f"# machine: {os.cpu_count()} CPUs ({cores} usable by this process), load average {os.getloadavg()[0]:.1f}; "
          f"jax {jax.__version__} {jax.default_backend()}")
    print(f"# {'default job, shipped tiny priors' if args.default_job else 'icosphere, random tiny models'}")
    print(f"# mesh {mesh.n_vertices} V / {mesh.n_faces} F; {args.views} views at {R}²; U-Net {n_params / 1e6:.2f} M params")
    print("| stage | prompts | step ms | compile s | render ms | model ms | solve ms | optimiser ms | step ×(3 vs 1) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for number, name, config in (
        (1, "I (δ + CLIP)", pl.Stage1Config(steps=1_000_000, views=args.views)),
        (2, "II (J + pose-aligned SDS)", pl.Stage2Config(steps=1_000_000, views=args.views, **stage2_extra)),
    ):
        if number not in stages:
            continue
        base_step = None
        for P in prompt_counts:
            if args.default_job:
                emb = pl.embed_prompts(priors, DEFAULT_PROMPTS[:P], config=pl.RunConfig())  # both stages' embeddings
            else:
                text = rng.normal(size=(P, 32)).astype(np.float32)
                states = jnp.asarray(rng.normal(size=(P, TEXT_LEN, 32)), jnp.float32)
                emb = pl.PromptEmbeddings(
                    texts=tuple(f"p{i}" for i in range(P)), clip_text=jnp.asarray(text),
                    clip_base=jnp.zeros_like(jnp.asarray(text)), cond=states, reference=states, uncond=jnp.zeros_like(states),
                )
            state, local, system_, V0_32, F_, V_init = pl.setup_stage(
                mesh, emb, config=config, key=jax.random.PRNGKey(2), init_vertices=None, system=system
            )
            settings = pl.plan_stage_raster(config, V_init, np.asarray(mesh.faces), R)
            shared = pl.StageShared(system=system, V0=V0, F=F, priors=priors.for_device())
            step = lambda s: pl.stage_step(s, local, shared, config=config, settings=settings, resolution=R, mesh=None)  # noqa: E731
            t_step, c_step = timed(step, state, repeats=args.repeats)
            keys = jax.random.split(jax.random.PRNGKey(3), P)
            kind = config.representation

            @jax.jit
            def solve(params):
                return jax.vmap(jax.grad(lambda r, r0: jnp.sum(pl.delta_vertices(system, kind, r - r0) ** 2)))(params, local.r0)

            Vs = jnp.broadcast_to(V0, (P, *V0.shape)) + 0.0

            @jax.jit
            def rendering(Vs, keys):
                def one(V, k):
                    cams, lights = sample_cameras(k, config.views, config=config.camera)
                    bg = backgrounds(k, config.views, resolution=R) if config.guidance == "clip" else "white"
                    f = lambda V: jnp.sum(render(V, F, cams, lights=lights, background=bg, resolution=R, settings=settings, on_overflow="flag").rgb)  # noqa: E731
                    g = jax.grad(f)(V)
                    if config.guidance == "pose_aligned":
                        g = g + f(V0)
                    return g
                return jax.vmap(one)(Vs, keys)

            images = jnp.asarray(rng.uniform(0, 1, (P, config.views, R, R, 3)), jnp.float32)
            if config.guidance == "clip":
                model = jax.jit(jax.vmap(jax.grad(lambda im, t: clip_loss(clip, im, t)), in_axes=(0, 0)))
                model_args = (images, emb.clip_text)
            else:
                def one(im, k, c, u):
                    ref = SDSReference(x0=im * 2 - 1, cond=c, uncond=u, ratio=config.reference_ratio)
                    return sds(unet, schedule, im * 2 - 1, key=k, cond=c, uncond=u, reference=ref, sharing=config.sharing).grad
                model = jax.jit(jax.vmap(one))
                model_args = (images, keys, emb.cond, emb.uncond)
            opt = optax.adam(config.learning_rate)
            adam = jax.jit(jax.vmap(lambda g, s, p: optax.apply_updates(p, opt.update(g, s, p)[0])))
            t_solve, _ = timed(solve, state.params, repeats=args.repeats)
            t_render, _ = timed(rendering, Vs, keys, repeats=args.repeats)
            t_model, _ = timed(model, *model_args, repeats=args.repeats)
            t_opt, _ = timed(adam, state.params, state.opt_state, state.params, repeats=args.repeats)
            ratio = "" if base_step is None else f"{t_step / base_step:.2f}"
            base_step = base_step or t_step
            print(f"| {name} | {P} | {1e3 * t_step:.0f} | {c_step:.0f} | {1e3 * t_render:.0f} | {1e3 * t_model:.0f} | "
                  f"{1e3 * t_solve:.1f} | {1e3 * t_opt:.2f} | {ratio} |", flush=True)
            rows.append({"stage": number, "prompts": P, "step_s": t_step, "compile_s": c_step, "render_s": t_render,
                         "model_s": t_model, "solve_s": t_solve, "optimiser_s": t_opt})
    if args.json is not None:
        args.json.write_text(json.dumps({"bench": "pipeline", "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
