"""A quick test of one prior recipe: does fine-tuning the tiny IF *with the reference branch* make sharing hold a pose?

``experiments/sharing_sampling.py`` found that the shipped tiny IF's attention sharing barely moves its samples
toward the reference's pose. This probe fine-tunes the shipped U-Net for a few hundred steps on pairs that teach the
mechanism PoseAlign relies on: the target is a render of creature A (text: A's caption) and the reference branch a
render of a creature B of *another species in the same pose, from the same camera*, noised with the target's noise
to ``⌊t/2⌋`` and run with A's text states, as pose-aligned SDS does. Half of the steps run without a reference (the
plain ε-MSE), so that the prior stays a text-to-image model. The world's bias is kept: giraffes and horses appear
only standing, as targets and as references, so "a sitting giraffe" is never seen.

It then samples as ``sharing_sampling.py`` does (ancestral DDPM, the same seeds) with the fine-tuned U-Net and
prints the same rows. It is a probe, not a shipped recipe: small data (``--seeds`` individuals per species × pose,
8 views), a few minutes of training on one core.

    taskset -c 0 .venv/bin/python experiments/sharing_probe_finetune.py --steps 300 --out experiments/_work/probe1
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from posealign_jax import priors as ppriors
from posealign_jax import render
from posealign_jax.models import Reference
from posealign_jax.priors import world
from posealign_jax.priors import classify, prompt_for

import sharing_sampling as ss  # noqa: E402  (this folder)


def render_set(seeds: int, views: int, res: int, key):
    """{(species, pose): (seeds, views, r, r, 3)} renders in [-1, 1] of PRIOR_TRAIN individuals in their training
    poses; view j of seed i uses the same camera for every species (so that pairs share cameras)."""
    out = {}
    cams_of = [render.sample_cameras(jax.random.fold_in(key, i), views) for i in range(seeds)]
    for sp in world.SPECIES:
        for pose in world.PRIOR_TRAIN.poses_of(sp):
            imgs = []
            for i in range(seeds):
                m = world.make_creature(sp, pose, seed=world.PRIOR_TRAIN.seed_start + i, target_faces=2500)
                V, F = jnp.asarray(m.vertices, jnp.float32), jnp.asarray(m.faces, jnp.int32)
                cams, lights = cams_of[i]
                st = render.plan_capacity(V, F, cams, resolution=res, headroom=2.0)
                imgs.append(np.asarray(render.render(V, F, cams, resolution=res, lights=lights, background="white", settings=st).rgb) * 2 - 1)
            out[(sp, pose)] = np.stack(imgs).astype(np.float32)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--reference-fraction", type=float, default=0.5)
    p.add_argument("--eval-n", type=int, default=16)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=False)
    tiny = ppriors.load("tiny")
    unet, schedule, t5, evaluator = tiny.unet, tiny.schedule, tiny.text_encoder, tiny.evaluator
    res = int(evaluator.config.resolution)
    t0 = time.perf_counter()
    data = render_set(a.seeds, a.views, res, jax.random.PRNGKey(123))
    print(f"rendered {sum(v.shape[0] * v.shape[1] for v in data.values())} images in {time.perf_counter() - t0:.0f} s", flush=True)
    # captions: every template of every species (T5 frozen, states computed once)
    caps = {sp: list(world.captions_for(sp)) for sp in world.SPECIES}
    flat = [c for sp in world.SPECIES for c in caps[sp]] + [""]
    ids, mask = t5.tokenize(flat)
    states = np.asarray(t5.encode(ids, mask))
    ncap = len(caps[world.SPECIES[0]])
    empty = states[-1]
    pairs_by_pose = {pose: [sp for sp in world.SPECIES if (sp, pose) in data] for pose in world.POSES}
    targets = list(data)
    rng = np.random.default_rng(0)
    abar = jnp.asarray(schedule.alphas_cumprod, jnp.float32)
    T = int(schedule.num_train_timesteps)

    def batch(step):
        r = np.random.default_rng([0, step])
        x, xr, txt = [], [], []
        for _ in range(a.batch):
            sp, pose = targets[r.integers(len(targets))]
            others = [s for s in pairs_by_pose[pose] if s != sp]
            ref_sp = others[r.integers(len(others))]
            i, j, k = r.integers(a.seeds), r.integers(a.views), r.integers(a.seeds)
            x.append(data[(sp, pose)][i, j])
            xr.append(data[(ref_sp, pose)][k, j])
            c = states[world.SPECIES.index(sp) * ncap + r.integers(ncap)] if r.random() > 0.1 else empty
            txt.append(c)
        return jnp.asarray(np.stack(x)), jnp.asarray(np.stack(xr)), jnp.asarray(np.stack(txt))

    opt = optax.adam(a.lr)
    params = unet.params
    opt_state = opt.init(params)

    def loss_fn(params, x, xr, txt, key, use_ref):
        k1, k2 = jax.random.split(key)
        B = x.shape[0]
        t = jax.random.randint(k1, (B,), 0, T)
        eps = jax.random.normal(k2, x.shape)
        a_t = abar[t][:, None, None, None]
        x_t = jnp.sqrt(a_t) * x + jnp.sqrt(1 - a_t) * eps
        t_ref = t // 2
        a_r = abar[t_ref][:, None, None, None]
        xr_t = jnp.sqrt(a_r) * xr + jnp.sqrt(1 - a_r) * eps
        net = dataclasses.replace(unet, params=params)
        # use_ref is static: a lax.cond between the two branches made the step 15-30x slower on XLA:CPU
        ref = Reference(x=xr_t, t=t_ref.astype(jnp.float32), text_states=txt) if use_ref else None
        out = net(x_t, t.astype(jnp.float32), txt, reference=ref)
        return jnp.mean((out[..., :3] - eps) ** 2)

    @partial(jax.jit, static_argnames=("use_ref",))
    def step_fn(params, opt_state, x, xr, txt, key, use_ref):
        loss, g = jax.value_and_grad(loss_fn)(params, x, xr, txt, key, use_ref)
        upd, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, upd), opt_state, loss

    hist = []
    t0 = time.perf_counter()
    for s in range(a.steps):
        x, xr, txt = batch(s)
        use_ref = bool(rng.random() < a.reference_fraction)
        params, opt_state, loss = step_fn(params, opt_state, x, xr, txt, jax.random.PRNGKey(s), use_ref)
        hist.append((float(loss), use_ref))
        if (s + 1) % 25 == 0:
            print(f"step {s + 1}: loss {np.mean([h[0] for h in hist[-25:]]):.4f} ({(time.perf_counter() - t0) / (s + 1):.2f} s/step)", flush=True)
    tuned = dataclasses.replace(unet, params=params)
    np.save(a.out / "history.npy", np.asarray([h[0] for h in hist]))
    from flax import serialization
    (a.out / "unet_params.msgpack").write_bytes(serialization.to_bytes(jax.device_get(params)))

    # the sharing test of sharing_sampling.py, shipped vs fine-tuned
    x_ref0 = jnp.asarray(ss.source_views("dachshund", "sitting", a.eval_n, seed=1, resolution=res))
    noise = jax.random.normal(jax.random.PRNGKey(0), x_ref0.shape)
    species = ["pig", "horse", "giraffe"]
    ids, mask = t5.tokenize([prompt_for(s) for s in species] + [""])
    st = jnp.asarray(t5.encode(ids, mask))
    rows = []
    pose_i = evaluator.config.poses.index("sitting")
    for name, net in (("tuned", tuned),):
        sample = ss.make_sampler(net, schedule, steps=100, ratio=0.5)
        for si, sp in enumerate(species):
            for b in ("none", "0", "2"):
                use = b != "none"
                xs = sample(noise, x_ref0, st[si], st[-1], jnp.float32(7.5), jnp.float32(float(b) if use else 0.0), use, jax.random.PRNGKey(7))
                ls, lp = classify(evaluator, (np.asarray(xs) + 1) / 2)
                row = {"unet": name, "species": sp, "sharing_bias": b,
                       "species_accuracy": float(np.mean(ls.argmax(-1) == evaluator.config.species.index(sp))),
                       "pose_is_source": float(np.mean(lp.argmax(-1) == pose_i)),
                       "poses": {q: float(np.mean(lp.argmax(-1) == j)) for j, q in enumerate(evaluator.config.poses)}}
                rows.append(row)
                print(json.dumps(row), flush=True)
                (a.out / "sharing.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()}, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
