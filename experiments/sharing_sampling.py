"""Can the tiny IF's attention sharing hold a pose? Sampling with a reference branch, judged by the evaluator.

The question behind pose-aligned SDS, asked of the prior directly: when the target's attention layers share with a
render of a source creature (noised with the target's own noise to ``t_ref = ⌊ratio · t⌋``, each CFG half with its
own reference, exactly as ``guidance.sds`` does), do samples of "a <species>" come out in the source's pose?
If sharing cannot hold the pose while *sampling*, an SDS loss built on it cannot either, whatever its settings.

For each prompt species and sharing setting, ``--n`` samples (ancestral DDPM, ``--steps`` steps, CFG ``--cfg``: the
bundle's recommended sampler; the same initial and per-step noise for every setting), sample
i sharing with view i of the source (the pipeline's camera distribution, white background, key ``--seed``). The
evaluator judges each sample's species and pose; "pose = source" is the fraction judged in the source's pose.

    taskset -c 0 .venv/bin/python experiments/sharing_sampling.py --source dachshund:sitting \\
        --species giraffe horse pig --bias none 0 2 4 --out experiments/_work/sharing_sampling.json
"""

from __future__ import annotations

import argparse
import json
import math
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from posealign_jax import priors as ppriors
from posealign_jax import render
from posealign_jax.models import Reference, Sharing
from posealign_jax.priors import world
from posealign_jax.priors import classify, ddpm_step, prompt_for


def source_views(species: str, pose: str, n: int, *, seed: int, resolution: int) -> np.ndarray:
    """(n, r, r, 3) renders in [-1, 1] of the first held-out ``species`` in ``pose`` on white."""
    m = world.make_creature(species, pose, seed=world.HELD_OUT.seed_start)
    V, F = jnp.asarray(m.vertices, jnp.float32), jnp.asarray(m.faces, jnp.int32)
    cams, lights = render.sample_cameras(jax.random.PRNGKey(seed), n)
    settings = render.plan_capacity(V, F, cams, resolution=resolution, headroom=2.0)
    img = render.render(V, F, cams, resolution=resolution, lights=lights, background="white", settings=settings)
    return np.asarray(img.rgb) * 2.0 - 1.0


def make_sampler(unet, schedule, *, steps: int, ratio: float, locality: float | None = None):
    abar = jnp.asarray(schedule.alphas_cumprod, jnp.float32)
    T = int(schedule.num_train_timesteps)
    stride = T // steps
    ts = jnp.arange(steps - 1, -1, -1) * stride

    @partial(jax.jit, static_argnames=("use_ref",))
    def sample(noise, x_ref0, cond, uncond, cfg, log_bias, use_ref, key, ref_scale=0.0):
        n = noise.shape[0]
        texts = jnp.concatenate([jnp.broadcast_to(cond, (n, *cond.shape)), jnp.broadcast_to(uncond, (n, *cond.shape))])

        def body(x, inp):
            t, k = inp
            a = abar[t]
            a_prev = jnp.where(t - stride >= 0, abar[jnp.maximum(t - stride, 0)], 1.0)
            t2 = jnp.full((2 * n,), t, jnp.float32)
            t_ref = jnp.floor(ratio * t.astype(jnp.float32)).astype(jnp.int32)
            ar = abar[t_ref]
            ref_x = jnp.sqrt(ar) * x_ref0 + jnp.sqrt(1.0 - ar) * noise
            ref = Reference(x=jnp.concatenate([ref_x, ref_x]), t=jnp.full((2 * n,), t_ref, jnp.float32), text_states=texts)
            xx = jnp.concatenate([x, x])
            # use_ref is static: a lax.cond between the branches is many times slower on XLA:CPU
            share = Sharing(log_bias=log_bias, locality=locality)
            if use_ref == "dual":
                # two guidance scales: the text's over the unconditional, the reference's over the text alone
                # (e_u + cfg (e_c - e_u) + ref_scale (e_c,ref - e_c)), so that the reference's effect is amplified
                # instead of cancelling between the CFG halves
                e = unet(xx, t2, texts)[..., :3]
                e_cr = unet(x, t2[:n], texts[:n], reference=Reference(x=ref_x, t=ref.t[:n], text_states=texts[:n]), sharing=share)[..., :3]
                e = e[n:] + cfg * (e[:n] - e[n:]) + ref_scale * (e_cr - e[:n])
            else:
                out = unet(xx, t2, texts, reference=ref, sharing=share) if use_ref else unet(xx, t2, texts)
                e = out[..., :3]
                e = e[n:] + cfg * (e[:n] - e[n:])
            return ddpm_step(schedule, x, e, a, a_prev, jax.random.normal(k, x.shape)), None

        x, _ = jax.lax.scan(body, noise, (ts, jax.random.split(key, steps)))
        return x

    return sample


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", default="tiny")
    p.add_argument("--source", default="dachshund:sitting", help="species:pose of the reference creature")
    p.add_argument("--species", nargs="+", default=["giraffe", "horse", "pig"])
    p.add_argument("--bias", nargs="+", default=["none", "0", "2", "4"], help="'none' (no reference) or log-biases")
    p.add_argument("--cfg", type=float, default=7.5)
    p.add_argument("--ratio", type=float, default=0.5)
    p.add_argument("--locality", type=float, default=None, help="Sharing.locality (sigma, in image widths)")
    p.add_argument("--n", type=int, default=16)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    if a.out.exists():
        raise SystemExit(f"error: {a.out} exists")
    tiny = ppriors.load(a.bundle)
    unet, schedule, t5, evaluator = tiny.unet, tiny.schedule, tiny.text_encoder, tiny.evaluator
    res = int(evaluator.config.resolution)
    src_species, src_pose = a.source.split(":")
    x_ref0 = jnp.asarray(source_views(src_species, src_pose, a.n, seed=a.seed + 1, resolution=res))
    noise = jax.random.normal(jax.random.PRNGKey(a.seed), x_ref0.shape)
    ids, mask = t5.tokenize([prompt_for(s) for s in a.species] + [""])
    states = jnp.asarray(t5.encode(ids, mask))
    sample = make_sampler(unet, schedule, steps=a.steps, ratio=a.ratio, locality=a.locality)
    pose_i = evaluator.config.poses.index(src_pose)
    ls, lp = classify(evaluator, (np.asarray(x_ref0) + 1) / 2)
    rows = [{"what": "source renders", "species_judged": evaluator.config.species[int(np.bincount(ls.argmax(-1)).argmax())],
             "pose_is_source": float(np.mean(lp.argmax(-1) == pose_i))}]
    print(json.dumps(rows[0]), flush=True)
    for si, sp in enumerate(a.species):
        for b in a.bias:
            t0 = time.perf_counter()
            use = b != "none"
            x = sample(noise, x_ref0, states[si], states[-1], jnp.float32(a.cfg), jnp.float32(float(b) if use else 0.0), use,
                       jax.random.PRNGKey(a.seed + 7))
            ls, lp = classify(evaluator, (np.asarray(x) + 1.0) / 2.0)
            row = {"species": sp, "sharing_bias": b, "cfg": a.cfg, "locality": a.locality,
                   "species_accuracy": float(np.mean(ls.argmax(-1) == evaluator.config.species.index(sp))),
                   "pose_is_source": float(np.mean(lp.argmax(-1) == pose_i)),
                   "poses": {q: float(np.mean(lp.argmax(-1) == j)) for j, q in enumerate(evaluator.config.poses)},
                   "judged_as": {q: float(np.mean(ls.argmax(-1) == j)) for j, q in enumerate(evaluator.config.species)
                                 if np.any(ls.argmax(-1) == j)},
                   "seconds": round(time.perf_counter() - t0, 1)}
            rows.append(row)
            print(json.dumps(row), flush=True)
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()}, "rows": rows}, indent=1))
            np.save(a.out.with_suffix(f".{sp}_{b}.npy"), np.asarray(x, np.float32))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
