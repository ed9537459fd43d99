"""Reachability of (source creature, target species) pairs by a smooth, clean Jacobian deformation.

Instead of the diffusion prior, the source's per-face Jacobians J (Stage II's parameterisation: init
``G V0 + n nᵀ`` = I, vertices ``V0 + S(J − J0)`` through the pre-factorised Poisson solve) are fitted directly to
renders of a *target*: a different held-out individual of the target species in the source's pose
(``world.make_creature(target, source_pose, seed=world.HELD_OUT.seed_start + 1)``), same normalised frame.

Per step: 4 cameras + lights from ``render.sample_cameras`` (a new key each step), both meshes rendered at 32² on
white (``on_overflow="flag"``; buffers planned once with ``plan_capacity`` headroom 3.0; a flagged step is
discarded, the buffers doubled and the step retried), loss

    fit = FIT_SCALE · (mean((rgb − rgb_t)²) + alpha_weight · mean((alpha − alpha_t)²))  +  regulariser(J)

``FIT_SCALE = guidance_weight · 2 · 3 · H · W`` (= 614,400 at 32²) makes the fit term exactly Stage II's SDS loss
``guidance_weight · mean_views ½‖x − sg(x − ∇)‖²`` (x in [−1, 1], summed over pixels) with the target render in
place of the denoised estimate (∇ = x − x_target), so the project's regulariser at its configured weight has the
same relative strength as in Stage II. Adam at Stage II's learning rate (``Stage2Config().learning_rate``).

Regularisers (``--reg``, repeatable, ``form:weight``): ``paper:W`` = W · mean‖J − I‖_F (the project's
``_regularizer``; default 1e3 = Stage2Config's), ``anchors:W`` = W · mean((J − I)²), and ``conformal:W`` =
paper default + W · mean‖JₜᵀJₜ − (tr/2) I‖² on the tangent-plane restriction Jₜ (penalises in-plane shear /
anisotropy, i.e. what degrades triangle aspect ratios; it lets faces grow or shrink uniformly).

At each checkpoint step (``--checkpoints``, default 120 300 800) the mesh is judged with the shipped evaluator
(``priors.evaluate_meshes``, 16 views, key PRNGKey(0); the mesh is passed ``--eval-repeats`` times, each
copy gets its own 16 views, so species accuracy and pose kept are fractions of repeats; copy 0 is exactly the
single-mesh call) and with ``metrics.quality_metrics``. Gates: mean aspect ≤ 2 × the source's, self-intersection
≤ 0.02, volume ratio within 0.5–2 × (target volume / source volume). Pass: species ≥ 0.99, pose kept ≥ 0.75, gates.

Writes one JSON per (pair, regulariser) under experiments/_work/reach/ and prints a markdown table.

Commands used (one core; 800 steps would have taken > 4 min per pair on this machine, so 120 / 300 / 500):

    P="taskset -c 1 .venv/bin/python experiments/reachability.py"
    $P --source teddy_bear:sitting --targets giraffe pig horse --checkpoints 120 300 500
    $P --source teddy_bear:sitting --targets elephant dachshund --checkpoints 120 300
    $P --source teddy_bear:sitting --targets pig --reg paper:1e4 --reg conformal:1e4 --checkpoints 120 300 500
    $P --source teddy_bear:sitting --targets giraffe --reg conformal:1e4 --checkpoints 120 300 500
    for SRC in pig:sitting dachshund:sitting elephant:sitting pig:lying; do
        $P --source $SRC --targets giraffe horse --checkpoints 120 300; done
    $P --table        # the table of every JSON under experiments/_work/reach/
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from posealign_jax import metrics as pev
from posealign_jax import priors as ppriors
from posealign_jax import render as prender
from posealign_jax.geometry import face_jacobians, face_normals, poisson_system
from posealign_jax.cli import jsonable
from posealign_jax.pipeline import DEFAULT_FACES, DEFAULT_POSE, DEFAULT_SPECIES, Stage2Config, delta_vertices
from posealign_jax.priors import world

OUT = Path(__file__).resolve().parent / "_work" / "reach"
RES, VIEWS, HEADROOM = 32, 4, 3.0


def parse_reg(spec: str) -> tuple[str, float]:
    form, _, w = spec.partition(":")
    if form not in ("paper", "anchors", "conformal") or not w:
        raise argparse.ArgumentTypeError(f"--reg {spec!r}: use paper:W, anchors:W or conformal:W")
    return form, float(w)


def regularizer(J, normals, form: str, weight: float, paper_weight: float):
    d = J - jnp.eye(3, dtype=J.dtype)
    if form == "anchors":
        return weight * jnp.mean(d * d)
    n2 = jnp.sum(d * d, axis=(-2, -1))
    pos = n2 > 0
    paper = jnp.mean(jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0))
    if form == "paper":
        return weight * paper
    # conformal: tangent-plane restriction Jt = J P, P = I − n nᵀ; penalise JtᵀJt's deviation from (tr/2) P.
    P = jnp.eye(3, dtype=J.dtype) - normals[:, :, None] * normals[:, None, :]
    Jt = J @ P
    C = jnp.swapaxes(Jt, -1, -2) @ Jt
    tr = jnp.trace(C, axis1=-2, axis2=-1)
    dev = C - 0.5 * tr[:, None, None] * P
    return paper_weight * paper + weight * jnp.mean(jnp.sum(dev * dev, axis=(-2, -1)))


def reg_name(form: str, weight: float) -> str:
    return f"{form}:{weight:g}"


_STEPS: dict = {}


@jax.jit
def _cameras(key):
    return prender.sample_cameras(key, VIEWS)


@partial(jax.jit, static_argnames=("settings",))
def _target_images(Vt, Ft, cams, lights, *, settings):
    img = prender.render(Vt, Ft, cams, lights=lights, resolution=RES, background="white", settings=settings, on_overflow="flag")
    return img.rgb, img.alpha, jnp.any(img.overflow)


def make_step(lr: float, fit_scale: float, alpha_weight: float, form: str, weight: float, paper_weight: float):
    """(optimizer, jitted step); the step is cached per setting so each source compiles once, not once per target."""
    ident = (lr, fit_scale, alpha_weight, form, weight, paper_weight)
    if ident in _STEPS:
        return _STEPS[ident]
    opt = optax.adam(lr)

    @partial(jax.jit, static_argnames=("settings_s",))
    def step(J, opt_state, cams, lights, rgb_t, alpha_t, V0, J0, F, normals, system, *, settings_s):
        def loss(J):
            V = V0 + delta_vertices(system, "jacobian", J - J0)
            img = prender.render(V, F, cams, lights=lights, resolution=RES, background="white", settings=settings_s, on_overflow="flag")
            mse = jnp.mean((img.rgb - rgb_t) ** 2)
            sil = jnp.mean((img.alpha - alpha_t) ** 2)
            r = regularizer(J, normals, form, weight, paper_weight)
            return fit_scale * (mse + alpha_weight * sil) + r, (mse, sil, r, jnp.any(img.overflow))

        (total, (mse, sil, r, ovf)), g = jax.value_and_grad(loss, has_aux=True)(J)
        upd, opt_state2 = opt.update(g, opt_state, J)
        return optax.apply_updates(J, upd), opt_state2, total, mse, sil, r, ovf

    _STEPS[ident] = (opt, step)
    return opt, step


def judge(evaluator, V, F, species: str, pose: str, repeats: int) -> dict:
    V, F = np.asarray(V, np.float32), np.asarray(F, np.int32)
    r = ppriors.evaluate_meshes(evaluator, [(V, F)] * repeats, species=[species] * repeats, poses=[pose] * repeats,
                                   key=jax.random.PRNGKey(0), views=16)
    return {"species_accuracy": r["species_accuracy"], "pose_kept": r["pose_kept"],
            "view_species_accuracy": r["view_species_accuracy"], "species_votes": r["species_votes"],
            "pose_votes": r["pose_votes"], "single_call": {"species": r["species_votes"][0] == species,
                                                           "pose": r["pose_votes"][0] == pose}}


def fit_pair(src_species, src_pose, tgt_species, form, weight, *, steps_ck, alpha_weight, repeats, evaluator, cache) -> dict:
    cfg = Stage2Config()
    lr = cfg.learning_rate
    fit_scale = cfg.guidance_weight * 2.0 * 3 * RES * RES
    key_src = (src_species, src_pose)
    if key_src not in cache:
        mesh = world.make_creature(src_species, src_pose, seed=world.HELD_OUT.seed_start, target_faces=DEFAULT_FACES)
        V0n = np.asarray(mesh.vertices, np.float64)
        Fn = np.asarray(mesh.faces, np.int64)
        system = poisson_system(V0n, Fn)
        V0 = jnp.asarray(V0n, jnp.float32)
        F = jnp.asarray(Fn, jnp.int32)
        normals = face_normals(V0, F)
        J0 = face_jacobians(system, V0) + normals[:, :, None] * normals[:, None, :]
        src_judged = judge(evaluator, V0n, Fn, src_species, src_pose, repeats)
        cache[key_src] = dict(V0n=V0n, Fn=Fn, system=system, V0=V0, F=F, normals=normals, J0=J0, judged=src_judged)
    s = cache[key_src]
    tmesh = world.make_creature(tgt_species, src_pose, seed=world.HELD_OUT.seed_start + 1, target_faces=DEFAULT_FACES)
    Vtn, Ftn = np.asarray(tmesh.vertices, np.float64), np.asarray(tmesh.faces, np.int64)
    Vt, Ft = jnp.asarray(Vtn, jnp.float32), jnp.asarray(Ftn, jnp.int32)
    tgt_judged = judge(evaluator, Vtn, Ftn, tgt_species, src_pose, repeats)
    vol_s, vol_t = pev.signed_volume(s["V0n"], s["Fn"]), pev.signed_volume(Vtn, Ftn)
    vol_target_ratio = vol_t / vol_s

    plan_cams, _ = prender.sample_cameras(jax.random.PRNGKey(0), 32)
    settings_s = prender.plan_capacity(s["V0"], s["F"], plan_cams, resolution=RES, headroom=HEADROOM)
    settings_t = prender.plan_capacity(Vt, Ft, plan_cams, resolution=RES, headroom=1.5)
    opt, step = make_step(lr, fit_scale, alpha_weight, form, weight, Stage2Config().regularizer_weight)
    J = s["J0"]
    opt_state = opt.init(J)
    key = jax.random.PRNGKey(1)
    hist, checkpoints, overflows = [], [], 0
    t_loop, t_eval, compile_s = 0.0, 0.0, None
    n = 0
    nsteps = max(steps_ck)
    while n < nsteps:
        k = jax.random.fold_in(key, n)
        t0 = time.perf_counter()
        cams, lights = _cameras(k)
        rgb_t, alpha_t, ovf_t = _target_images(Vt, Ft, cams, lights, settings=settings_t)
        out = step(J, opt_state, cams, lights, rgb_t, alpha_t, s["V0"], s["J0"], s["F"], s["normals"], s["system"], settings_s=settings_s)
        J2, opt2, total, mse, sil, r, ovf = out
        ovf = bool(ovf) or bool(ovf_t)
        dt = time.perf_counter() - t0
        if ovf:
            overflows += 1
            settings_s = dataclasses.replace(settings_s, pair_capacity=2 * settings_s.pair_capacity)
            settings_t = dataclasses.replace(settings_t, pair_capacity=2 * settings_t.pair_capacity)
            continue
        if n == 0:
            compile_s = dt
        else:
            t_loop += dt
        if not (np.isfinite(float(total)) and bool(jnp.all(jnp.isfinite(J2)))):
            hist.append([float(total), float(mse), float(sil), float(r)])
            print(f"  non-finite at step {n}; stopping", flush=True)
            break
        J, opt_state = J2, opt2
        hist.append([float(total), float(mse), float(sil), float(r)])
        n += 1
        if n in steps_ck:
            te = time.perf_counter()
            V = np.asarray(s["V0"] + delta_vertices(s["system"], "jacobian", J - s["J0"]), np.float64)
            q = pev.quality_metrics(s["V0n"], V, s["Fn"])
            j = judge(evaluator, V, s["Fn"], tgt_species, src_pose, repeats)
            d = J - jnp.eye(3)
            jn = np.asarray(jnp.sqrt(jnp.sum(d * d, axis=(-2, -1))))
            ck = _gates(n, j, q, vol_target_ratio)
            ck.update(mean_J_dev=float(jn.mean()), max_J_dev=float(jn.max()), loss=hist[-1])
            checkpoints.append(ck)
            t_eval += time.perf_counter() - te
            np.save(OUT / f"{_stem(src_species, src_pose, tgt_species, form, weight, alpha_weight)}_step{n}.npy", V.astype(np.float32))
            print(f"  step {n}: species {j['species_accuracy']:.2f} (views {j['view_species_accuracy']:.2f}, votes {j['species_votes']}) "
                  f"pose {j['pose_kept']:.2f} {j['pose_votes']} aspect {ck['mean_aspect_ratio']:.2f}/{ck['source_mean_aspect_ratio']:.2f} "
                  f"selfint {ck['self_intersection_ratio']:.4f} vol/target {ck['volume_vs_target']:.2f} mse {hist[-1][1]:.4f} "
                  f"pass {ck['pass']} [{t_loop / max(n - 1, 1) * 1e3:.0f} ms/step]", flush=True)
    return {
        "source": {"species": src_species, "pose": src_pose, "seed": world.HELD_OUT.seed_start, "target_faces": DEFAULT_FACES,
                   "n_faces": int(s["Fn"].shape[0]), "judged": s["judged"]},
        "target": {"species": tgt_species, "pose": src_pose, "seed": world.HELD_OUT.seed_start + 1, "n_faces": int(Ftn.shape[0]),
                   "judged": tgt_judged, "volume": vol_t, "source_volume": vol_s, "volume_ratio_target_over_source": vol_target_ratio,
                   "mean_aspect_ratio": pev.quality_metrics(Vtn, Vtn, Ftn)["mean_aspect_ratio"]},
        "regularizer": reg_name(form, weight), "alpha_weight": alpha_weight, "learning_rate": lr, "fit_scale": fit_scale,
        "views": VIEWS, "resolution": RES, "eval_repeats": repeats, "steps_run": n, "overflow_retries": overflows,
        "pair_capacity": [settings_s.pair_capacity, settings_t.pair_capacity],
        "compile_plus_first_step_s": compile_s, "ms_per_step": 1e3 * t_loop / max(n - 1, 1), "eval_s": t_eval,
        "checkpoints": checkpoints, "history": hist,
    }


def _gates(n, j, q, vol_target_ratio) -> dict:
    aspect_ok = q["mean_aspect_ratio"] is not None and q["mean_aspect_ratio"] <= 2.0 * q["source_mean_aspect_ratio"]
    si_ok = q["self_intersection_ratio"] <= 0.02
    vvt = q["volume_ratio"] / vol_target_ratio if q["volume_ratio"] is not None else float("nan")
    vol_ok = 0.5 <= vvt <= 2.0
    sp_ok, pose_ok = j["species_accuracy"] >= 0.99, j["pose_kept"] >= 0.75
    return {"step": n, **j, **{k: q[k] for k in ("mean_aspect_ratio", "source_mean_aspect_ratio", "self_intersection_ratio",
                                                 "volume_ratio", "gaussian_curvature_similarity")},
            "volume_vs_target": vvt, "gates": {"species": sp_ok, "pose": pose_ok, "aspect": aspect_ok, "self_intersection": si_ok,
                                               "volume": vol_ok},
            "pass": bool(sp_ok and pose_ok and aspect_ok and si_ok and vol_ok)}


def _stem(src, pose, tgt, form, weight, alpha_weight) -> str:
    a = f"_alpha{alpha_weight:g}" if alpha_weight else ""
    return f"{src}-{pose}__{tgt}__{form}{weight:g}{a}"


def table(rows: list[dict]) -> str:
    head = ("| source | target | regulariser | α | steps | species acc (views) | pose kept | aspect (source) | self-int | "
            "vol ratio / target's | failed gates | pass |")
    lines = [head, "|" + "---|" * 12]
    for d in rows:
        for ck in d["checkpoints"]:
            failed = [g for g, ok in ck["gates"].items() if not ok]
            lines.append(
                f"| {d['source']['species']} {d['source']['pose']} | {d['target']['species']} | {d['regularizer']} | {d['alpha_weight']:g} | "
                f"{ck['step']} | {ck['species_accuracy']:.2f} ({ck['view_species_accuracy']:.2f}) | {ck['pose_kept']:.2f} | "
                f"{ck['mean_aspect_ratio']:.2f} ({ck['source_mean_aspect_ratio']:.2f}) | {ck['self_intersection_ratio']:.4f} | "
                f"{ck['volume_vs_target']:.2f} | {', '.join(failed) or '—'} | {'yes' if ck['pass'] else 'no'} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--source", default=f"{DEFAULT_SPECIES}:{DEFAULT_POSE}", help="species:pose (default: the default job's)")
    p.add_argument("--targets", nargs="+", default=["giraffe", "horse", "pig", "elephant", "dachshund"])
    p.add_argument("--reg", type=parse_reg, action="append", default=None, help="form:weight, repeatable (default paper:1e3)")
    p.add_argument("--alpha-weight", type=float, action="append", default=None,
                   help="weight of the silhouette term mean((alpha − alpha_t)²) relative to the RGB MSE; repeatable (default 0)")
    p.add_argument("--checkpoints", type=int, nargs="+", default=[120, 300, 800])
    p.add_argument("--eval-repeats", type=int, default=4)
    p.add_argument("--table", action="store_true", help="only print the table of every JSON under experiments/_work/reach/")
    args = p.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    if args.table:
        rows = [json.loads(f.read_text()) for f in sorted(OUT.glob("*.json"))]
        print(table(rows))
        return 0
    src_species, src_pose = args.source.split(":")
    regs = args.reg or [("paper", Stage2Config().regularizer_weight)]
    alphas = args.alpha_weight or [0.0]
    evaluator = ppriors.load("tiny").evaluator
    cache, rows = {}, []
    for tgt in args.targets:
        for form, weight in regs:
            for aw in alphas:
                print(f"{src_species} {src_pose} -> {tgt}  reg {reg_name(form, weight)} alpha {aw:g}", flush=True)
                t0 = time.perf_counter()
                d = fit_pair(src_species, src_pose, tgt, form, weight, steps_ck=sorted(args.checkpoints), alpha_weight=aw,
                             repeats=args.eval_repeats, evaluator=evaluator, cache=cache)
                d["wall_s"] = time.perf_counter() - t0
                print(f"  source judged {d['source']['judged']['species_votes']} {d['source']['judged']['pose_votes']}; target judged "
                      f"{d['target']['judged']['species_votes']} {d['target']['judged']['pose_votes']}; vol target/source "
                      f"{d['target']['volume_ratio_target_over_source']:.2f}; {d['ms_per_step']:.0f} ms/step, "
                      f"compile {d['compile_plus_first_step_s']:.1f} s, wall {d['wall_s']:.0f} s", flush=True)
                (OUT / f"{_stem(src_species, src_pose, tgt, form, weight, aw)}.json").write_text(json.dumps(jsonable(d), indent=1))
                rows.append(d)
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
