"""Textual inversion in the tiny world: does a concept learned from 8 renders of one elephant stand for "elephant"?

    taskset -c 0 nice -n 5 .venv/bin/python experiments/inversion_experiment.py --out experiments/_work/inversion

Parts, each written once into ``--out`` and skipped when its file exists (rerun to continue):

1. ``refs/ref_*.png``: ``n_refs`` renders (32², white, the pipeline's camera distribution, key ``camera_seed``) of
   one held-out elephant (``world.HELD_OUT.seed_start + reference_offset``, ``reference_pose``: a world pose, or
   ``"mixed"`` for the poses in turn), and ``held_out/*.png``:
   one render each of ``n_held_out`` other held-out elephants (the next seeds, the poses in turn).
2. ``elephant-ref.safetensors``: ``python -m posealign_jax.invert`` on the references (``--steps``, ``--lr``,
   ``--init-word``, ``--vectors``, ``--seed``).
3. ``loss.json``: the ε-MSE of "a <elephant-ref>, a 3d rendering" with the learned vector, with the initial vector (the
   init word's embedding) and of the words "an elephant, a 3d rendering", on the held-out renders and on the
   references, at the same ``loss_draws`` (t, ε) per image for all three.
4. ``samples.json``: ``samples`` ancestral DDPM samples (``sample_steps`` steps, CFG ``cfg``, the same noise) of the
   tiny IF for each of the three conditionings, judged by the evaluator.
5. ``job_<seed>/``: the default job (``python -m posealign_jax.run``, default mesh and bundle settings) with
   ``--prompt "a <elephant-ref>" --prompt "an elephant" --concept elephant-ref=...`` (one vmap), per seed.
6. ``table.md``: the tables of all parts (what experiments/RESULTS.md "Textual inversion" quotes).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from posealign_jax import cli, guidance as g, invert, pipeline, priors, render, run
from posealign_jax.priors import classify, ddpm_sample, world

NAME = "elephant-ref"
SUFFIX = ", a 3d rendering"


@dataclasses.dataclass(frozen=True)
class InversionExperiment:
    """What to run (the defaults are the issue's acceptance setting)."""

    reference_offset: int = 1
    reference_pose: str = "standing"
    n_refs: int = 8
    n_held_out: int = 8
    camera_seed: int = 1
    steps: int = 500
    lr: float = 5e-3
    init_word: str = "animal"
    vectors: int = 3  # with fewer, the default job moves toward elephant less than with the word (RESULTS.md)
    seed: int = 0
    loss_draws: int = 32
    samples: int = 32
    sample_steps: int = 100
    cfg: float = 7.5
    job_seeds: tuple[int, ...] = (0, 1, 2)
    bundle: str = "tiny"


def views(species: str, pose: str, seed: int, n: int, *, key: int, resolution: int) -> np.ndarray:
    """(n, r, r, 3) renders in [0, 1] of one world creature on white, cameras of the pipeline's distribution."""
    m = world.make_creature(species, pose, seed=seed)
    V, F = jnp.asarray(m.vertices, jnp.float32), jnp.asarray(m.faces, jnp.int32)
    cams, lights = render.sample_cameras(jax.random.PRNGKey(key), n)
    settings = render.plan_capacity(V, F, cams, resolution=resolution, headroom=2.0)
    img = render.render(V, F, cams, resolution=resolution, lights=lights, background="white", settings=settings)
    return np.asarray(img.rgb)


def save_png(path: Path, im: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.round(np.clip(im, 0, 1) * 255).astype(np.uint8)).save(path)


def make_images(c: InversionExperiment, out: Path, res: int) -> tuple[list[Path], list[Path]]:
    refs = sorted((out / "refs").glob("ref_*.png"))
    held = sorted((out / "held_out").glob("*.png"))
    if len(refs) == c.n_refs and len(held) == c.n_held_out:
        return refs, held
    start = world.HELD_OUT.seed_start
    if c.reference_pose == "mixed":  # the same individual and cameras, reference i in pose POSES[i % 3]
        per_pose = {p: views("elephant", p, start + c.reference_offset, c.n_refs, key=c.camera_seed, resolution=res) for p in world.POSES}
        ref_images = [per_pose[world.POSES[i % len(world.POSES)]][i] for i in range(c.n_refs)]
    else:
        ref_images = views("elephant", c.reference_pose, start + c.reference_offset, c.n_refs, key=c.camera_seed, resolution=res)
    for i, im in enumerate(ref_images):
        save_png(out / "refs" / f"ref_{i}.png", im)
    for i in range(c.n_held_out):
        seed, pose = start + c.reference_offset + 1 + i, world.POSES[i % len(world.POSES)]
        save_png(out / "held_out" / f"{seed}_{pose}.png", views("elephant", pose, seed, 1, key=c.camera_seed + 100 + i, resolution=res)[0])
    return sorted((out / "refs").glob("ref_*.png")), sorted((out / "held_out").glob("*.png"))


def conditionings(tiny, concept: g.Concept) -> dict[str, np.ndarray]:
    """(L, D) T5 states: the learned token, the initial token (the init word's embedding), the word "elephant"."""
    t5 = tiny.text_encoder
    init = dataclasses.replace(concept, vectors=np.repeat(g.init_vector(t5, concept.info["init_word"])[None], concept.n_vectors, 0))
    prompt = f"a <{NAME}>{SUFFIX}"
    states = {"learned": g.encode_texts(t5, [prompt], {NAME: concept})[0],
              "initial": g.encode_texts(t5, [prompt], {NAME: init})[0]}
    ids, mask = t5.tokenize([priors.prompt_for("elephant"), ""])
    words = np.asarray(jax.jit(lambda t, i, m: t.encode(i, m))(t5, ids, mask))
    return {**states, "word": words[0], "uncond": words[1]}


def eps_mse(tiny, x01: np.ndarray, cond: np.ndarray, *, draws: int, key: int) -> np.ndarray:
    """(n, draws) ε-MSE of each image at ``draws`` (t, ε) fixed by ``key`` (the same for every conditioning)."""
    abar = jnp.asarray(tiny.schedule.alphas_cumprod, jnp.float32)
    x0 = jnp.repeat(jnp.asarray(x01 * 2.0 - 1.0, jnp.float32), draws, 0)
    k_t, k_e = jax.random.split(jax.random.PRNGKey(key))
    t = jax.random.randint(k_t, (x0.shape[0],), 0, abar.shape[0])
    eps = jax.random.normal(k_e, x0.shape)

    @jax.jit
    def mse(unet, x0, t, eps, cond):
        a = abar[t][:, None, None, None]
        out = unet(jnp.sqrt(a) * x0 + jnp.sqrt(1 - a) * eps, t.astype(jnp.float32), jnp.broadcast_to(cond, (x0.shape[0], *cond.shape)))
        return jnp.mean((out[..., :3] - eps) ** 2, axis=(1, 2, 3))

    parts = [mse(tiny.unet, x0[i:i + 64], t[i:i + 64], eps[i:i + 64], jnp.asarray(cond)) for i in range(0, x0.shape[0], 64)]
    return np.asarray(jnp.concatenate(parts)).reshape(len(x01), draws)


def loss_part(c: InversionExperiment, tiny, concept, refs, held) -> dict:
    res = tiny.resolution
    conds = conditionings(tiny, concept)
    out = {}
    for split, files in (("held_out", held), ("references", refs)):
        x = g.load_reference_images(files, resolution=res)
        per = {k: eps_mse(tiny, x, conds[k], draws=c.loss_draws, key=c.seed + 11) for k in ("learned", "initial", "word")}
        diff = (per["learned"] - per["initial"]).mean(1)
        out[split] = {k: float(v.mean()) for k, v in per.items()} | {
            "learned_minus_initial_per_image": [float(d) for d in diff],
            "learned_below_initial_images": int(np.sum(diff < 0)), "images": len(files), "draws": c.loss_draws}
    return out


def sample_part(c: InversionExperiment, tiny, concept, out: Path) -> dict:
    conds = conditionings(tiny, concept)
    sp = tiny.evaluator.config.species
    rows = {}
    for k in ("learned", "word", "initial"):
        x = _ddpm(tiny, conds[k], conds["uncond"], c)
        ls, _ = classify(tiny.evaluator, (np.asarray(x) + 1.0) / 2.0)
        judged = ls.argmax(-1)
        rows[k] = {"elephant": float(np.mean(judged == sp.index("elephant"))),
                  "judged_as": {s: float(np.mean(judged == j)) for j, s in enumerate(sp) if np.any(judged == j)}}
        np.save(out / f"samples_{k}.npy", np.asarray(x, np.float32))
    return rows | {"samples": c.samples, "steps": c.sample_steps, "cfg": c.cfg}


def _ddpm(tiny, cond, uncond, c: InversionExperiment):
    """``c.samples`` ancestral DDPM samples in [-1, 1] with CFG (``priors.ddpm_sample``, the bundle's sampler), key
    ``c.seed + 7``: the same noise for every conditioning."""
    return ddpm_sample(tiny.unet, tiny.schedule, jnp.asarray(cond), jnp.asarray(uncond), key=jax.random.PRNGKey(c.seed + 7),
                       n=c.samples, steps=c.sample_steps, guidance_scale=c.cfg, resolution=tiny.resolution)


def job_part(c: InversionExperiment, out: Path, concept_file: Path, seed: int) -> dict:
    folder = out / f"job_{seed}"
    prompts = [f"a <{NAME}>", "an elephant"]
    if not (folder / "config.json").is_file() or json.loads((folder / "config.json").read_text()).get("status") != "done":
        argv = [a for p in prompts for a in ("--prompt", p)] + ["--concept", f"{NAME}={concept_file}", "--seed", str(seed),
                                                                  "--out", str(folder), "--quiet"]
        argv += ["--resume"] if folder.exists() else []
        assert run.main(argv) == 0, f"the job of seed {seed} failed"
    rows = {}
    for p in prompts:
        m = json.loads((folder / run.slugify(p) / "metrics.json").read_text())
        rows[p] = {k: m.get(k) for k in ("species_accuracy", "pose_kept", "voted_species", "voted_pose", "clip_score",
                                          "clip_score_source", "volume_ratio", "mean_aspect_ratio", "self_intersection_ratio")}
        rows[p]["p_elephant"] = m["species_probabilities"]["elephant"]
        rows[p]["gates"] = {k: m["gates"][k] for k in ("aspect", "self_intersection", "volume", "clean", "volume_vs_reference")}
        rows[p]["wall_time_s"] = {k: m["wall_time_s"][k] for k in ("stage1", "stage2")}
    return rows


def table(c: InversionExperiment, results: dict) -> str:
    lines = []
    if "loss" in results:
        lines += ["ε-MSE of the tiny IF (mean over images × the same (t, ε) draws; lower is better):", "",
                  "| images | learned `<elephant-ref>` | initial token (init word) | the words \"an elephant\" | learned < initial |",
                  "|---|---:|---:|---:|---:|"]
        for split in ("held_out", "references"):
            r = results["loss"][split]
            lines.append(f"| {split.replace('_', '-')} ({r['images']} × {r['draws']}) | {r['learned']:.5f} | {r['initial']:.5f} | "
                         f"{r['word']:.5f} | {r['learned_below_initial_images']}/{r['images']} images |")
        lines.append("")
    if "samples" in results:
        s = results["samples"]
        lines += [f"Tiny-IF samples judged by the evaluator ({s['samples']} ancestral DDPM samples, {s['steps']} steps, CFG "
                  f"{s['cfg']}, the same noise for each row):", "", "| conditioning | judged elephant | judged as |", "|---|---:|---|"]
        for k, label in (("learned", "learned `<elephant-ref>`"), ("word", "\"an elephant\""), ("initial", "initial token")):
            r = s[k]
            lines.append(f"| {label} | {r['elephant']:.3f} | " + ", ".join(f"{a} {v:.2f}" for a, v in sorted(r["judged_as"].items(), key=lambda x: -x[1])) + " |")
        lines.append("")
    if results.get("jobs"):
        source = f"a {pipeline.DEFAULT_POSE} {pipeline.DEFAULT_SPECIES.replace('_', ' ')}"
        lines += [f"The default job ({source}, bundle settings), both prompts in one vmap:", "",
                  f"| seed | prompt | species acc. | P(elephant) | pose kept | voted species, pose | volume / {pipeline.DEFAULT_POSE} elephant | clean mesh (aspect / self-int. / volume) | CLIP score (its target) |",
                  "|---|---|---:|---:|---:|---|---:|---|---:|"]
        for seed, rows in sorted(results["jobs"].items()):
            for p, r in rows.items():
                gt = r["gates"]
                gates = ("yes" if gt["clean"] else "no") + f" ({'/'.join('✓' if gt[k] else '✗' for k in ('aspect', 'self_intersection', 'volume'))})"
                lines.append(f"| {seed} | {p} | {r['species_accuracy']:.3f} | {r['p_elephant']:.3f} | {r['pose_kept']:.3f} | "
                             f"{r['voted_species']}, {r.get('voted_pose')} | {gt.get('volume_vs_reference', float('nan')):.2f} | "
                             f"{gates} | {r['clip_score']:.3f} (source {r['clip_score_source']:.3f}) |")
        accs = {p: [rows[p]["species_accuracy"] for rows in results["jobs"].values()] for p in next(iter(results["jobs"].values()))}
        clean = {p: sum(rows[p]["gates"]["clean"] for rows in results["jobs"].values()) for p in accs}
        lines += ["", "Mean species accuracy over seeds: " + "; ".join(f"{p!r} {np.mean(v):.3f}" for p, v in accs.items())
                  + "; clean meshes: " + "; ".join(f"{p!r} {n}/{len(results['jobs'])}" for p, n in clean.items())]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    config, ns = cli.parse_config(InversionExperiment, argv, description=__doc__,
                                  extra=[("--out", {"type": Path, "required": True}), ("--parts", {"default": "invert,loss,samples,jobs"})])
    out: Path = ns.out
    out.mkdir(parents=True, exist_ok=True)
    parts = set(ns.parts.split(","))
    (out / "experiment_config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2))
    tiny = priors.load(config.bundle)
    refs, held = make_images(config, out, tiny.resolution)
    concept_file = out / f"{NAME}.safetensors"
    if not concept_file.is_file():
        argv_inv = [a for p in refs for a in ("--image", str(p))] + [
            "--name", NAME, "--out", str(concept_file), "--model", config.bundle, "--steps", str(config.steps), "--lr",
            str(config.lr), "--init-word", config.init_word, "--vectors", str(config.vectors), "--seed", str(config.seed)]
        print("python -m posealign_jax.invert " + " ".join(argv_inv), flush=True)
        assert invert.main(argv_inv) == 0
    concept = g.load_concept(concept_file)
    results_path = out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    results["inversion"] = dict(concept.info)
    if "loss" in parts and "loss" not in results:
        results["loss"] = loss_part(config, tiny, concept, refs, held)
        results_path.write_text(json.dumps(results, indent=1))
    if "samples" in parts and "samples" not in results:
        results["samples"] = sample_part(config, tiny, concept, out)
        results_path.write_text(json.dumps(results, indent=1))
    if "jobs" in parts:
        results.setdefault("jobs", {})
        for seed in config.job_seeds:
            if str(seed) not in results["jobs"]:
                results["jobs"][str(seed)] = job_part(config, out, concept_file, seed)
                results_path.write_text(json.dumps(results, indent=1))
    results_path.write_text(json.dumps(results, indent=1))
    text = table(config, results)
    (out / "table.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
