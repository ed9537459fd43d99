"""Fine-tune the tiny IF to use its reference branch (the sharing probe, checkpointed and resumable).

Each step draws a batch of renders of PRIOR_TRAIN creatures (species A, one of A's training poses) with A's
caption (10 % empty). With probability ``--reference-fraction`` the step also runs the reference branch the way
pose-aligned SDS does: a render of a creature of *another* species B in the same pose, from the same camera, noised
with the target's noise to ``⌊ratio · t⌋`` and run with A's text states; the other steps are the plain ε-MSE, so
that the prior stays a text-to-image model. The world's pose bias is kept (giraffes and horses only standing, as
targets and as references), so "a sitting giraffe" is never seen: what the prior can learn is to take the layout
from the reference and the species from the text, which is what PoseAlign asks of a large prior.

The renders are made once (``OUT/data.npz``); the state (parameters, Adam, an EMA of the parameters, the step) is
written to ``OUT/checkpoint.msgpack`` every ``--checkpoint-every`` steps and at the end, and ``--resume`` continues
from it; the training flags are recorded in ``OUT/args.json`` and a ``--resume`` with other ones is refused.
``--keep-every K`` also keeps every K-th step's EMA (``OUT/ema_stepN.msgpack``, for ``--snapshot DIR --step N``).
At the end the EMA weights are written as a bundle folder (``OUT/bundle``: the base bundle with this U-Net)
and, unless ``--eval-n 0``, the sharing-while-sampling rows of ``sharing_sampling.py`` are written to
``OUT/sharing.json``.

    taskset -c 1 .venv/bin/python experiments/train_sharing.py --steps 1000 --out experiments/_work/share1
    taskset -c 1 .venv/bin/python experiments/train_sharing.py --steps 2000 --out experiments/_work/share1 --resume
    .venv/bin/python experiments/train_sharing.py --out experiments/_work/share1 --snapshot experiments/_work/share1_now
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from posealign_jax import priors as ppriors
from posealign_jax import render
from posealign_jax.models import Reference, Sharing, with_attention_positions

import probe_bundle  # noqa: E402  (this folder)
import sharing_sampling as ss  # noqa: E402
from posealign_jax.priors import world


def render_set(seeds: int, views: int, res: int, key, *, seed_start: int = world.PRIOR_TRAIN.seed_start):
    """{(species, pose): (seeds, views, r, r, 3)} renders in [-1, 1] of the individuals ``seed_start + i`` (default:
    PRIOR_TRAIN's) in PRIOR_TRAIN's poses; view j of seed i uses the same camera for every species (so that pairs
    share cameras)."""
    out = {}
    cams_of = [render.sample_cameras(jax.random.fold_in(key, i), views) for i in range(seeds)]
    for sp in world.SPECIES:
        for pose in world.PRIOR_TRAIN.poses_of(sp):
            imgs = []
            for i in range(seeds):
                m = world.make_creature(sp, pose, seed=seed_start + i, target_faces=2500)
                V, F = jnp.asarray(m.vertices, jnp.float32), jnp.asarray(m.faces, jnp.int32)
                cams, lights = cams_of[i]
                st = render.plan_capacity(V, F, cams, resolution=res, headroom=2.0)
                imgs.append(np.asarray(render.render(V, F, cams, resolution=res, lights=lights, background="white", settings=st).rgb) * 2 - 1)
                # every creature has its own face count, so its own compiled renderer: without clearing, a few
                # hundred of them exhaust the process's memory maps (LLVM "Cannot allocate memory")
                jax.clear_caches()
            out[(sp, pose)] = np.stack(imgs).astype(np.float32)
    return out


def scratch_unet(config, pos_init: float, *, seed: int):
    """A random U-Net: ``config`` with attention at every level and position terms, the query and key position
    projections of each layer drawn equal (N(0, pos_init²)), so that a token's score on a key at its own place
    starts above its score elsewhere."""
    from posealign_jax.models import unet_from_config

    d = config.to_diffusers()
    n = len(d["block_out_channels"])
    d["down_block_types"] = ["SimpleCrossAttnDownBlock2D"] * n
    d["up_block_types"] = ["SimpleCrossAttnUpBlock2D"] * n
    d["attention_positions"] = True
    net = unet_from_config(d, key=jax.random.PRNGKey(seed))
    rng = np.random.default_rng(seed)

    def tie(tree):
        out = {}
        for k, v in tree.items():
            if isinstance(v, dict) or hasattr(v, "items"):
                v = dict(v)
                if "to_q_pos" in v:
                    w = jnp.asarray(rng.normal(0.0, pos_init, v["to_q_pos"]["kernel"].shape), jnp.float32)
                    v["to_q_pos"], v["to_k_pos"] = {"kernel": w}, {"kernel": w}
                out[k] = tie(v)
            else:
                out[k] = v
        return out

    import flax

    return dataclasses.replace(net, params=flax.core.freeze(tie(flax.core.unfreeze(net.params))))


def full_attention_unet(unet):
    """``unet`` with attention at every level (the shipped U-Net has none at full resolution): every weight kept,
    each new attention layer drawn at random with its output projection zero, so the result computes exactly what
    ``unet`` computes until the new layers are trained."""
    import flax

    from posealign_jax.models import unet_from_config

    d = unet.config.to_diffusers()
    n = len(d["block_out_channels"])
    d["down_block_types"] = ["SimpleCrossAttnDownBlock2D"] * n
    d["up_block_types"] = ["SimpleCrossAttnUpBlock2D"] * n
    fresh = unet_from_config(d, key=jax.random.PRNGKey(0))
    old = flax.traverse_util.flatten_dict(flax.core.unfreeze(unet.params))
    new = flax.traverse_util.flatten_dict(flax.core.unfreeze(fresh.params))
    out = {}
    for path, leaf in new.items():
        if path in old:
            assert old[path].shape == leaf.shape, path
            out[path] = old[path]
        else:
            out[path] = jnp.zeros_like(leaf) if "to_out_0" in path else leaf
    missing = set(old) - set(new)
    assert not missing, sorted(missing)[:5]
    return dataclasses.replace(fresh, params=flax.core.freeze(flax.traverse_util.unflatten_dict(out)))


def draw_pair(r: np.random.Generator, data: dict, *, with_index: bool = False, weights: dict | None = None):
    """(species A, pose, A's render, the reference's render): a (species, training pose) of ``data``, another species
    B with that pose, and view j of individual i of both. View j of individual i has the same camera in every
    species and pose (``render_set``), so the pair shares its layout; another individual would be another camera.
    ``with_index`` also returns (i, j). ``weights``: {(species, pose): w} for A's draw, 1 where absent (None: uniform,
    the draw every earlier run made)."""
    keys = sorted(data)
    if weights:
        w = np.array([weights.get(k, 1.0) for k in keys], np.float64)
        sp, pose = keys[r.choice(len(keys), p=w / w.sum())]
    else:
        sp, pose = keys[r.integers(len(keys))]
    others = [s for s in world.SPECIES if s != sp and (s, pose) in data]
    ref_sp = others[r.integers(len(others))]
    n_seeds, views = data[(sp, pose)].shape[:2]
    i, j = r.integers(n_seeds), r.integers(views)
    pair = (sp, pose, data[(sp, pose)][i, j], data[(ref_sp, pose)][i, j])
    return pair + (i, j) if with_index else pair


def _pair_weights(items: list[str], p: argparse.ArgumentParser) -> dict:
    """``["species:pose=w", ...]`` as {(species, pose): w}; every pair must be a training pair (those ``render_set``
    renders) and w finite, >= 0. w = 0 drops the pair from the data (``_drop_pairs``): it is then neither a target nor
    a reference. Each species keeps at least one pair. Checked before the renders are made."""
    pairs = {(sp, pose) for sp in world.SPECIES for pose in world.PRIOR_TRAIN.poses_of(sp)}
    out = {}
    for item in items:
        key, _, w = item.partition("=")
        sp, _, pose = key.partition(":")
        try:
            weight = float(w)
        except ValueError:
            p.error(f"--pair-weights {item!r}: the weight after '=' must be a number")
        if (sp, pose) not in pairs:
            p.error(f"--pair-weights {item!r}: ({sp}, {pose}) is not a training pair; they are "
                    + ", ".join(f"{s}:{q}" for s, q in sorted(pairs)))
        if not (weight >= 0 and np.isfinite(weight)):
            p.error(f"--pair-weights {item!r}: the weight must be a finite number >= 0")
        out[(sp, pose)] = weight
    for sp in world.SPECIES:
        if all(out.get((sp, q), 1.0) == 0 for q in world.PRIOR_TRAIN.poses_of(sp)):
            p.error(f"--pair-weights: every pose of {sp} has weight 0; keep at least one")
    return out


def _drop_pairs(data: dict, weights: dict) -> dict:
    """``data`` without the (species, pose) pairs of weight 0."""
    return {k: v for k, v in data.items() if weights.get(k, 1.0) > 0}


def _save(path: Path, tree) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(serialization.to_bytes(jax.device_get(tree)))
    os.replace(tmp, path)


#: the held-out individuals of ``--held-out`` (past the sitting dachshund, seed 900000, of the sampling test)
HELD_OUT_START = world.HELD_OUT.seed_start + 16


def _data(a, res, *, held_out: bool = False):
    path = a.out / ("data_held_out.npz" if held_out else "data.npz")
    if path.exists():
        z = np.load(path)
        return {tuple(k.split("|")): z[k] for k in z.files}
    t0 = time.perf_counter()
    if held_out:  # 2 individuals never trained on, other cameras
        data = render_set(2, a.views, res, jax.random.PRNGKey(a.data_seed + 1), seed_start=HELD_OUT_START)
    else:
        data = render_set(a.seeds, a.views, res, jax.random.PRNGKey(a.data_seed))
    np.savez(path, **{f"{sp}|{pose}": v for (sp, pose), v in data.items()})
    print(f"rendered {sum(v.shape[0] * v.shape[1] for v in data.values())} images in {time.perf_counter() - t0:.0f} s", flush=True)
    return data


# Flags that change what a run trains; a --resume must repeat them (OUT/args.json records them at the start).
_NOT_TRAINING = {"steps", "resume", "checkpoint_every", "keep_every", "eval_n", "eval_species", "eval_bias", "eval_cfg",
                 "eval_only", "eval_paired", "held_out", "snapshot", "step", "out"}


def _check_flags(a, p: argparse.ArgumentParser) -> None:
    """Make OUT and record the training flags in OUT/args.json; on --resume of a checkpoint, refuse (exit 2) flags
    that differ from the recorded ones. A run from before args.json existed is resumed unchecked and recorded."""
    flags = {k: (str(v) if isinstance(v, Path) else v) for k, v in sorted(vars(a).items()) if k not in _NOT_TRAINING}
    path = a.out / "args.json"
    if a.resume and (a.out / "checkpoint.msgpack").exists() and path.exists():
        old = json.loads(path.read_text())
        diff = [k for k in sorted(set(old) | set(flags)) if old.get(k) != flags.get(k)]
        if diff:
            p.error(f"--resume of {a.out} with other flags than its run's (OUT/args.json): "
                    + "; ".join(f"--{k.replace('_', '-')} {flags.get(k)!r}, the run's {old.get(k)!r}" for k in diff))
        return
    a.out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(flags, indent=1) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000, help="total steps (a resumed run continues to this count)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--ema", type=float, default=0.99, help="EMA decay of the weights (the bundle gets the EMA)")
    p.add_argument("--seeds", type=int, default=6, help="PRIOR_TRAIN individuals per species and pose")
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--data-seed", type=int, default=123)
    p.add_argument("--reference-fraction", type=float, default=0.5)
    p.add_argument("--ratio", type=float, default=0.5, help="the reference is noised to floor(ratio * t)")
    p.add_argument("--scratch", action="store_true",
                   help="train a new U-Net from random weights instead of fine-tuning the shipped one: the shipped "
                        "config with attention at every level (32² too) and attention position terms, whose query "
                        "and key projections start equal (--pos-init), so that attention starts local; the shipped "
                        "T5 stays frozen")
    p.add_argument("--full-attention", action="store_true",
                   help="fine-tune the shipped U-Net with attention added at every level (new layers' output zero)")
    p.add_argument("--pos-init", type=float, default=0.18,
                   help="--scratch: std of the (tied) initial position projections; 0.18 gives a same-place score "
                        "of about 3 at the 32-channel level")
    p.add_argument("--warmup", type=int, default=0, help="linear learning-rate warm-up steps")
    p.add_argument("--flip", action="store_true",
                   help="mirror target and reference together with probability 1/2 (the creatures are symmetric)")
    p.add_argument("--positions", action="store_true",
                   help="switch on the U-Net's attention position terms (zero at the start) and train them too")
    p.add_argument("--pos-lr", type=float, default=1e-3, help="learning rate of the attention position terms")
    p.add_argument("--locality", type=float, default=None,
                   help="Sharing.locality (sigma, in image widths) in the reference branch, in training and in the sharing rows")
    p.add_argument("--train-bias", type=float, default=0.0,
                   help="log-bias on the reference's keys in training (Sharing.log_bias; --eval-paired uses it, pass it to "
                   "--eval-bias to sample with it): > 0 opens the route from the reference before the attention has learned to use it")
    p.add_argument("--weighting", choices=("eps", "x0"), default="eps",
                   help="per-sample loss weight: 'eps' the plain ε-MSE; 'x0' max(1, min(1/SNR, --x0-clip)), which puts the "
                        "loss at high noise, where the layout is decided and a reference's layout helps")
    p.add_argument("--x0-clip", type=float, default=10.0)
    p.add_argument("--eval-species", nargs="+", default=["pig", "horse", "giraffe"])
    p.add_argument("--eval-bias", nargs="+", default=["none", "0", "2"],
                   help="sharing rows: 'none', a log-bias B, or 'dual:B:S' (log-bias B with a reference guidance scale S)")
    p.add_argument("--pair-weights", nargs="+", default=[], metavar="SPECIES:POSE=W",
                   help="weight of a (species, training pose) in the draw of a batch's targets (1 where not named), e.g. "
                        "dachshund:sitting=3: the prior then sees that species in that pose W times as often; W = 0 "
                        "drops the pair (neither a target nor a reference)")
    p.add_argument("--checkpoint-every", type=int, default=50)
    p.add_argument("--keep-every", type=int, default=0, metavar="K",
                   help="also keep the EMA weights of every K-th step as OUT/ema_stepN.msgpack (0: none), for --snapshot --step N")
    p.add_argument("--eval-n", type=int, default=16)
    p.add_argument("--eval-cfg", type=float, default=7.5, help="CFG scale of the sharing-while-sampling rows")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--held-out", action="store_true",
                   help="with --eval-paired: pairs of 2 held-out individuals (HELD_OUT seeds from 900016, other cameras; "
                        "rendered once to OUT/data_held_out.npz) instead of the training pairs")
    p.add_argument("--eval-paired", action="store_true",
                   help="only the paired x0-MSE of OUT/checkpoint.msgpack's EMA weights (paired_x0), into OUT/paired_stepN.json "
                        "(OUT/paired_held_out_stepN.json with --held-out)")
    p.add_argument("--eval-only", action="store_true",
                   help="only write the sharing rows of the run's latest checkpoint (its EMA weights) to "
                        "OUT/sharing_step<N>.json, while the run goes on in another process")
    p.add_argument("--snapshot", type=Path, default=None, metavar="DIR",
                   help="only write a bundle folder DIR (new) with the EMA weights of the run's latest checkpoint, for "
                        "python -m posealign_jax.run --model DIR, while the run goes on in another process")
    p.add_argument("--step", type=int, default=None, metavar="N",
                   help="with --snapshot: the EMA weights kept at step N (--keep-every) instead of the latest checkpoint's")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    if a.step is not None and a.snapshot is None:
        p.error("--step goes with --snapshot")
    if a.keep_every < 0:
        p.error("--keep-every must be >= 0")
    pair_weights = _pair_weights(a.pair_weights, p)
    if a.out.exists() and not (a.resume or a.eval_only or a.eval_paired or a.snapshot):
        p.error(f"{a.out} exists (pass --resume to continue it)")
    if a.snapshot is not None:
        if a.snapshot.exists():
            p.error(f"{a.snapshot} exists")
        if a.step is not None:
            params, step = a.out / f"ema_step{a.step}.msgpack", a.step
            if not params.exists():
                kept = sorted(int(q.stem.removeprefix("ema_step")) for q in a.out.glob("ema_step*.msgpack"))
                p.error(f"{params} does not exist; the steps kept in {a.out} are: {', '.join(map(str, kept)) or 'none'}")
        else:
            if not (a.out / "checkpoint.msgpack").exists():
                p.error(f"{a.out / 'checkpoint.msgpack'} does not exist: --snapshot needs a run's checkpoint")
            raw = serialization.msgpack_restore((a.out / "checkpoint.msgpack").read_bytes())
            step = int(raw["step"])
            params = a.out / f"ema_step{step}.msgpack"
            params.write_bytes(serialization.msgpack_serialize(raw["ema"]))
        return probe_bundle.main(["--params", str(params), "--out", str(a.snapshot),
                                  "--note", f"train_sharing.py --snapshot of {a.out} at step {step} (EMA)"])
    if a.eval_only or a.eval_paired:
        return eval_checkpoint(a)
    _check_flags(a, p)
    tiny = ppriors.load("tiny")
    unet, schedule, t5, evaluator = tiny.unet, tiny.schedule, tiny.text_encoder, tiny.evaluator
    if a.scratch:
        unet = scratch_unet(unet.config, a.pos_init, seed=a.data_seed)
        (a.out / "unet_config.json").write_text(json.dumps(unet.config.to_diffusers(), indent=1))
    elif a.full_attention:
        unet = full_attention_unet(unet)
        (a.out / "unet_config.json").write_text(json.dumps(unet.config.to_diffusers(), indent=1))
    elif a.positions:
        unet = with_attention_positions(unet)
    res = int(evaluator.config.resolution)
    data = _drop_pairs(_data(a, res), pair_weights)
    caps = {sp: list(world.captions_for(sp)) for sp in world.SPECIES}
    ids, mask = t5.tokenize([c for sp in world.SPECIES for c in caps[sp]] + [""])
    states = np.asarray(t5.encode(ids, mask))
    ncap, empty = len(caps[world.SPECIES[0]]), states[-1]
    abar = jnp.asarray(schedule.alphas_cumprod, jnp.float32)
    T = int(schedule.num_train_timesteps)

    def batch(step):
        r = np.random.default_rng([a.data_seed, step])
        x, xr, txt = [], [], []
        for _ in range(a.batch):
            sp, pose, xi, xri = draw_pair(r, data, weights=pair_weights)
            if a.flip and r.random() < 0.5:
                xi, xri = xi[:, ::-1], xri[:, ::-1]
            x.append(xi)
            xr.append(xri)
            txt.append(states[world.SPECIES.index(sp) * ncap + r.integers(ncap)] if r.random() > 0.1 else empty)
        return jnp.asarray(np.stack(x)), jnp.asarray(np.stack(xr)), jnp.asarray(np.stack(txt)), bool(r.random() < a.reference_fraction)

    def label(path, _):
        return "pos" if any(getattr(k, "key", None) in ("to_q_pos", "to_k_pos") for k in path) else "rest"

    labels = jax.tree_util.tree_map_with_path(label, unet.params)
    def sched(lr):
        return optax.linear_schedule(0.0, lr, a.warmup) if a.warmup else lr

    opt = optax.multi_transform({"rest": optax.adam(sched(a.lr)), "pos": optax.adam(sched(a.pos_lr))}, labels)
    state = {"params": unet.params, "opt": opt.init(unet.params), "ema": unet.params, "step": 0}
    ckpt = a.out / "checkpoint.msgpack"
    if a.resume and ckpt.exists():
        state = serialization.from_bytes(state, ckpt.read_bytes())
        print(f"resumed at step {int(state['step'])}", flush=True)
    hist_path = a.out / "history.json"
    hist = json.loads(hist_path.read_text()) if a.resume and hist_path.exists() else []

    def loss_fn(params, x, xr, txt, key, use_ref):
        k1, k2 = jax.random.split(key)
        B = x.shape[0]
        t = jax.random.randint(k1, (B,), 0, T)
        eps = jax.random.normal(k2, x.shape)
        a_t = abar[t][:, None, None, None]
        x_t = jnp.sqrt(a_t) * x + jnp.sqrt(1 - a_t) * eps
        t_ref = jnp.floor(a.ratio * t.astype(jnp.float32)).astype(jnp.int32)
        a_r = abar[t_ref][:, None, None, None]
        xr_t = jnp.sqrt(a_r) * xr + jnp.sqrt(1 - a_r) * eps
        net = dataclasses.replace(unet, params=params)
        # use_ref is static: a lax.cond between the two branches made the step 15-30x slower on XLA:CPU
        if use_ref:
            ref = Reference(x=xr_t, t=t_ref.astype(jnp.float32), text_states=txt)
            out = net(x_t, t.astype(jnp.float32), txt, reference=ref, sharing=Sharing(log_bias=a.train_bias, locality=a.locality))
        else:
            out = net(x_t, t.astype(jnp.float32), txt)
        per = jnp.mean((out[..., :3] - eps) ** 2, axis=(1, 2, 3))
        if a.weighting == "x0":
            w = jnp.clip((1 - abar[t]) / abar[t], 1.0, a.x0_clip)
        else:
            w = jnp.ones_like(per)
        high = t >= T // 2
        # the MSE of the x₀ the prediction implies, where a layout shows: t in [T/2, 0.9 T) (above, 1/ᾱ reaches 10⁴
        # and a few samples would make the mean)
        x0_err = per * (1 - abar[t]) / abar[t]
        mid = high & (t < int(0.9 * T))
        # the weighted loss; the batch's plain ε-MSE, that of its high-noise half and the x₀-MSE (logged)
        n_high = jnp.maximum(high.sum(), 1)
        return jnp.mean(w * per), (per.mean(), jnp.sum(per * high) / n_high, jnp.sum(x0_err * mid) / jnp.maximum(mid.sum(), 1))

    @partial(jax.jit, static_argnames=("use_ref",))
    def step_fn(st, x, xr, txt, key, use_ref):
        (_, (loss, high, x0h)), g = jax.value_and_grad(loss_fn, has_aux=True)(st["params"], x, xr, txt, key, use_ref)
        upd, opt_state = opt.update(g, st["opt"], st["params"])
        params = optax.apply_updates(st["params"], upd)
        ema = jax.tree_util.tree_map(lambda e, q: a.ema * e + (1 - a.ema) * q, st["ema"], params)
        return {"params": params, "opt": opt_state, "ema": ema, "step": st["step"] + 1}, (loss, high, x0h)

    t0, start = time.perf_counter(), int(state["step"])
    while int(state["step"]) < a.steps:
        s = int(state["step"])
        x, xr, txt, use_ref = batch(s)
        state, (loss, high, x0h) = step_fn(state, x, xr, txt, jax.random.PRNGKey(s), use_ref)
        hist.append([s, float(loss), use_ref, float(high), float(x0h)])
        done = int(state["step"])
        if done % 25 == 0:
            rec = hist[-50:]
            def mean(col, ref):
                v = [h[col] for h in rec if h[2] == ref and len(h) > col]
                return np.mean(v) if v else float("nan")
            print(f"step {done}: loss {np.mean([h[1] for h in rec[-25:]]):.4f}; last 50, with / without the reference: "
                  f"all t {mean(1, True):.4f} / {mean(1, False):.4f}, t >= T/2 {mean(3, True):.4f} / {mean(3, False):.4f} "
                  f"(x0-MSE at T/2 <= t < 0.9 T {mean(4, True):.4f} / {mean(4, False):.4f}) "
                  f"({(time.perf_counter() - t0) / (done - start):.2f} s/step)", flush=True)
        if a.keep_every and done % a.keep_every == 0:
            _save(a.out / f"ema_step{done}.msgpack", state["ema"])
        if done % a.checkpoint_every == 0 or done == a.steps:
            _save(ckpt, state)
            hist_path.write_text(json.dumps(hist))
    _save(a.out / "ema_params.msgpack", state["ema"])
    bundle = a.out / "bundle"
    if bundle.exists():
        import shutil

        shutil.rmtree(bundle)
    probe_bundle.main(["--params", str(a.out / "ema_params.msgpack"), "--out", str(bundle),
                       "--note", f"train_sharing.py {' '.join(argv or [])} (EMA {a.ema}), step {int(state['step'])}"])
    if a.eval_n:
        tuned = dataclasses.replace(unet, params=state["ema"])
        rows = ss_rows(tuned, schedule, t5, evaluator, res, a.eval_n, tuple(a.eval_species), tuple(a.eval_bias), a.locality)
        (a.out / "sharing.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()}, "rows": rows}, indent=1))
    return 0


def eval_checkpoint(a) -> int:
    """The sharing rows of OUT/checkpoint.msgpack's EMA weights (the architecture of OUT/unet_config.json if any)."""
    tiny = ppriors.load("tiny")
    unet = tiny.unet
    cfg = a.out / "unet_config.json"
    if cfg.exists():
        from posealign_jax.models import unet_from_config

        unet = unet_from_config(json.loads(cfg.read_text()), key=jax.random.PRNGKey(0))
    elif a.positions:
        unet = with_attention_positions(unet)
    raw = serialization.msgpack_restore((a.out / "checkpoint.msgpack").read_bytes())
    step = int(raw["step"])
    params = serialization.from_state_dict(unet.params, raw["ema"])
    net = dataclasses.replace(unet, params=params)
    res = int(tiny.evaluator.config.resolution)
    if a.eval_paired:
        data = _data(a, res, held_out=a.held_out)
        row = {"step": step, "pairs": "held_out" if a.held_out else "training",
               **paired_x0(net, tiny.schedule, tiny.text_encoder, data, Sharing(log_bias=a.train_bias, locality=a.locality))}
        print(json.dumps(row), flush=True)
        (a.out / f"paired{'_held_out' if a.held_out else ''}_step{step}.json").write_text(json.dumps(row, indent=1))
        return 0
    rows = ss_rows(net, tiny.schedule, tiny.text_encoder, tiny.evaluator, res, a.eval_n, tuple(a.eval_species),
                   tuple(a.eval_bias), a.locality, cfg=a.eval_cfg)
    (a.out / f"sharing_step{step}{'' if a.eval_cfg == 7.5 else f'_cfg{a.eval_cfg:g}'}.json").write_text(json.dumps({"step": step, "rows": rows}, indent=1))
    return 0


def paired_x0(net, schedule, t5, data, sharing, *, n: int = 128, seed: int = 5) -> dict:
    """The x₀-MSE (implied by the ε-prediction) on ``n`` fixed pairs of ``data`` at t uniform in [T/2, 0.9 T), one
    noise draw: without a reference, with the pair's reference (another species, same pose and camera) and with the
    target's own render as its reference (an oracle: at t and ⌊t/2⌋ with the same noise the two images fix x₀
    exactly, so it bounds what the reference path can carry); with a render from the same camera of another species
    in *another* pose (the framing without the pose: its excess over the pair's reference is what the pose is worth);
    and the fractions of pairs the reference helps and where the right pose beats the wrong one."""
    caps = {sp: list(world.captions_for(sp)) for sp in world.SPECIES}
    ids, mask = t5.tokenize([caps[sp][0] for sp in world.SPECIES])
    states = np.asarray(t5.encode(ids, mask))
    r = np.random.default_rng(seed)
    abar = jnp.asarray(schedule.alphas_cumprod, jnp.float32)
    T = int(schedule.num_train_timesteps)
    x, xr, xp, txt = [], [], [], []
    r_pose = np.random.default_rng(seed + 1)  # its own stream: the other draws are those of earlier rows
    for _ in range(n):
        sp, pose, xi, xri, i, j = draw_pair(r, data, with_index=True)
        x.append(xi)
        xr.append(xri)
        txt.append(states[world.SPECIES.index(sp)])
        # the same camera (view j of individual i), another species in another pose
        alts = sorted(k for k in data if k[0] != sp and k[1] != pose)
        xp.append(data[alts[r_pose.integers(len(alts))]][i, j])
    x, xr, xp, txt = (jnp.asarray(np.stack(v)) for v in (x, xr, xp, txt))
    t = jnp.asarray(r.integers(T // 2, int(0.9 * T), size=n))
    eps = jax.random.normal(jax.random.PRNGKey(seed), x.shape)
    a_t = abar[t][:, None, None, None]
    x_t = jnp.sqrt(a_t) * x + jnp.sqrt(1 - a_t) * eps
    t_ref = jnp.floor(0.5 * t).astype(jnp.int32)
    a_r = abar[t_ref][:, None, None, None]

    def x0_mse(refs):
        out = []
        for b in range(0, n, 16):
            s = slice(b, b + 16)
            if refs is None:
                e = net(x_t[s], t[s].astype(jnp.float32), txt[s])
            else:
                ref = Reference(x=jnp.sqrt(a_r[s]) * refs[s] + jnp.sqrt(1 - a_r[s]) * eps[s], t=t_ref[s].astype(jnp.float32), text_states=txt[s])
                e = net(x_t[s], t[s].astype(jnp.float32), txt[s], reference=ref, sharing=sharing)
            out.append(e[..., :3])
        per = jnp.mean((jnp.concatenate(out) - eps) ** 2, axis=(1, 2, 3)) * (1 - abar[t]) / abar[t]
        return np.asarray(per)

    none, other, same, other_pose = x0_mse(None), x0_mse(xr), x0_mse(x), x0_mse(xp)
    return {"x0_mse_no_reference": float(none.mean()), "x0_mse_other_species": float(other.mean()),
            "x0_mse_same_image": float(same.mean()), "x0_mse_other_pose": float(other_pose.mean()),
            "fraction_helped": float(np.mean(other < none)), "fraction_pose_matters": float(np.mean(other < other_pose))}


def silhouette_iou(xs: np.ndarray, refs: np.ndarray, threshold: float = 0.8) -> float:
    """Mean IoU of the object masks (any channel below ``threshold`` in [-1, 1]; the background is white) of sample i
    and reference view i: how closely the samples follow the reference's layout, whatever their species."""
    a, b = (xs < threshold).any(-1), (refs < threshold).any(-1)
    inter, union = (a & b).sum((1, 2)), (a | b).sum((1, 2))
    return float(np.mean(inter / np.maximum(union, 1)))


def ss_rows(net, schedule, t5, evaluator, res, n, species=("pig", "horse", "giraffe"), biases=("none", "0", "2"), locality=None,
            cfg: float = 7.5):
    """The sharing-while-sampling rows (sitting dachshund reference, DDPM 100 steps, CFG ``cfg``)."""
    from posealign_jax.priors import classify, prompt_for

    x_ref0 = jnp.asarray(ss.source_views("dachshund", "sitting", n, seed=1, resolution=res))
    noise = jax.random.normal(jax.random.PRNGKey(0), x_ref0.shape)
    ids, mask = t5.tokenize([prompt_for(s) for s in species] + [""])
    st = jnp.asarray(t5.encode(ids, mask))
    sample = ss.make_sampler(net, schedule, steps=100, ratio=0.5, locality=locality)
    pose_i = evaluator.config.poses.index("sitting")
    rows = []
    for si, sp in enumerate(species):
        for b in biases:
            # "none", a log-bias, or "dual:B:S" (the log-bias B with a reference guidance scale S, ss.make_sampler)
            use = "dual" if b.startswith("dual:") else b != "none"
            bias, ref_scale = (float(b.split(":")[1]), float(b.split(":")[2])) if use == "dual" else (float(b) if use else 0.0, 0.0)
            xs = sample(noise, x_ref0, st[si], st[-1], jnp.float32(cfg), jnp.float32(bias), use, jax.random.PRNGKey(7),
                        jnp.float32(ref_scale))
            ls, lp = classify(evaluator, (np.asarray(xs) + 1) / 2)
            row = {"species": sp, "sharing_bias": b, "locality": locality, "cfg": cfg,
                   "species_accuracy": float(np.mean(ls.argmax(-1) == evaluator.config.species.index(sp))),
                   "pose_is_source": float(np.mean(lp.argmax(-1) == pose_i)),
                   "poses": {q: float(np.mean(lp.argmax(-1) == j)) for j, q in enumerate(evaluator.config.poses)},
                   "silhouette_iou": silhouette_iou(np.asarray(xs), np.asarray(x_ref0))}
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
