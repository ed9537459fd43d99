"""Held-out metrics of the tiny priors (the issue's acceptance), RESULTS.md's "## Tiny priors" and the shipped bundle.

Metrics, all on ``world.HELD_OUT`` individuals (never trained on):
  * evaluator: single-view species and pose accuracy (and the 8-view vote) on white renders;
  * tiny CLIP: zero-shot species top-1 of single renders (random backgrounds; template-ensembled texts);
  * tiny IF: DDIM (or ancestral DDPM: ``sampler``) samples with CFG for each species prompt
    (``"a giraffe, a 3d rendering"``…), judged by the evaluator — the fraction judged the prompted species, and for
    the biased species (only standing in the priors' data) the fraction judged standing.
A component whose run folder is absent is reported as not measured; shipping needs all three.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float, Int
from . import world
from .._io import write_json
from ._vocab import PROMPT_SUFFIX

THRESHOLDS = {
    "clip_zero_shot_top1": 0.90,
    "evaluator_species_accuracy": 0.95,
    "evaluator_pose_accuracy": 0.95,
    "if_species_accuracy_min_over_species": 0.80,
    "if_biased_standing_rate_min": 0.90,
}
SECTION = "## Tiny priors"


@dataclasses.dataclass(frozen=True)
class EvalPriorsConfig:
    """What ``experiments/eval_priors.py`` measures and writes.

    Attributes:
      evaluator_run, clip_run, if_run: the training run folders (``experiments/train_*.py --out``).
      held_out_white, held_out_random: HELD_OUT datasets (``make_datasets.py``).
      samples_per_species, sample_steps, guidance_scale, seed, sampler: the IF samples (CFG; ``"ddpm"``, ancestral,
        or ``"ddim"``, η = 0). The defaults are the shipped bundle's protocol (DDPM, 100 steps, CFG 7.5: the best of
        the guidance sweep in experiments/RESULTS.md).
      ship: write the bundle (``bundle``) with its MANIFEST; needs all three runs.
      smoke, smoke_images: a small held-out image set written with the bundle, whose metrics (:func:`smoke_metrics`)
        the MANIFEST records and the fast test suite reproduces from the shipped weights.
      results: the RESULTS.md whose "## Tiny priors" section is (re)written.
      stage1_steps, stage1_views, stage2_steps, stage2_views, run_guidance_scale: the run settings recorded as the
        bundle's ``recommended`` (chosen by measuring the default job's wall time on this CPU; see README).
    """

    evaluator_run: str = "experiments/_work/runs/evaluator"
    clip_run: str = "experiments/_work/runs/clip"
    if_run: str = "experiments/_work/runs/tiny_if"
    held_out_white: str = "experiments/_work/data/held_out_white"
    held_out_random: str = "experiments/_work/data/held_out_random"
    samples_per_species: int = 32
    sample_steps: int = 100
    guidance_scale: float = 7.5
    seed: int = 0
    sampler: str = "ddpm"
    ship: bool = False
    bundle: str = "src/posealign_jax/priors/weights/tiny"
    smoke: str = "tests/data/tiny_smoke.npz"
    smoke_images: int = 48
    results: str = "experiments/RESULTS.md"
    stage1_steps: int = 40
    stage1_views: int = 4
    stage2_steps: int = 120
    stage2_views: int = 4
    run_guidance_scale: float = 20.0


def prompt_for(species: str) -> str:
    """The prompt the pipeline gives the tiny IF for a species ("a giraffe" + the prompt suffix)."""
    return world.captions_for(species)[0] + PROMPT_SUFFIX


def if_sample_metrics(unet, schedule, t5, evaluator, *, n: int, steps: int, guidance_scale: float, key,
                      sampler: str = "ddim") -> dict[str, Any]:
    """Sample ``n`` images per species prompt and judge them by the evaluator (species, and pose for biased species).

    ``sampler``: ``"ddim"`` (η = 0) or ``"ddpm"`` (ancestral, diffusers' ``DDPMScheduler``), ``steps`` steps.
    """
    from ._evaluator import classify
    from ._train_diffusion import ddim_sample, ddpm_sample

    samplers = {"ddim": ddim_sample, "ddpm": ddpm_sample}
    if sampler not in samplers:
        raise ValueError(f"sampler must be one of {sorted(samplers)}, got {sampler!r}")

    res = int(unet.config.sample_size if not isinstance(unet.config.sample_size, tuple) else unet.config.sample_size[0])
    ids, mask = t5.tokenize([prompt_for(s) for s in world.SPECIES] + [""])
    states = np.asarray(t5.encode(ids, mask))
    out: dict[str, Any] = {"per_species": {}, "samples_per_species": n, "sample_steps": steps, "guidance_scale": guidance_scale,
                           "sampler": sampler}
    for i, s in enumerate(world.SPECIES):
        x = samplers[sampler](unet, schedule, states[i], states[-1], key=jax.random.fold_in(key, i), n=n, steps=steps,
                        guidance_scale=guidance_scale, resolution=res)
        ls, lp = classify(evaluator, (np.asarray(x) + 1.0) / 2.0)
        row = {"species_accuracy": float(np.mean(ls.argmax(-1) == evaluator.config.species.index(s))),
               "judged_as": {name: float(np.mean(ls.argmax(-1) == j)) for j, name in enumerate(evaluator.config.species)},
               "pose_rates": {name: float(np.mean(lp.argmax(-1) == j)) for j, name in enumerate(evaluator.config.poses)}}
        out["per_species"][s] = row
    accs = [r["species_accuracy"] for r in out["per_species"].values()]
    out["species_accuracy_mean"] = float(np.mean(accs))
    out["species_accuracy_min"] = float(np.min(accs))
    out["biased_standing_rate"] = {s: out["per_species"][s]["pose_rates"]["standing"] for s in world.BIASED_SPECIES}
    return out


def _read(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def measure(config: EvalPriorsConfig) -> dict[str, Any]:
    """Every metric that the present runs allow, with the thresholds and whether each is met."""
    from ._evaluator import load_evaluator
    from ._train_clip import zero_shot
    from ._train_evaluator import held_out_metrics, load_meta_views
    from .data import load_dataset

    m: dict[str, Any] = {"thresholds": THRESHOLDS}
    evaluator = None
    white = load_dataset(config.held_out_white) if Path(config.held_out_white).exists() else None
    if (Path(config.evaluator_run) / "evaluator").exists():
        evaluator = load_evaluator(Path(config.evaluator_run) / "evaluator")
        if white is not None:
            m["evaluator"] = held_out_metrics(evaluator, white, views=load_meta_views(config.held_out_white))
    if (Path(config.clip_run) / "clip").exists():
        from ..models import load_clip

        clip = load_clip(Path(config.clip_run) / "clip")
        m["clip"] = {}
        if Path(config.held_out_random).exists():
            rnd = load_dataset(config.held_out_random)
            m["clip"]["random_background"] = zero_shot(clip, rnd["images"], rnd["species"], pose=rnd.get("pose"))
        if white is not None:
            m["clip"]["white_background"] = zero_shot(clip, white["images"], white["species"], pose=white.get("pose"))
    snap = Path(config.if_run) / "snapshot"
    if snap.exists() and evaluator is not None:
        from ..guidance import load_schedule
        from ..models import load_t5, load_unet

        m["tiny_if"] = if_sample_metrics(load_unet(snap / "unet"), load_schedule(snap), load_t5(snap), evaluator,
                                         n=config.samples_per_species, steps=config.sample_steps,
                                         guidance_scale=config.guidance_scale, key=jax.random.PRNGKey(config.seed),
                                         sampler=config.sampler)
    values = {
        "clip_zero_shot_top1": m.get("clip", {}).get("random_background", {}).get("zero_shot_top1"),
        "evaluator_species_accuracy": m.get("evaluator", {}).get("species_accuracy"),
        "evaluator_pose_accuracy": m.get("evaluator", {}).get("pose_accuracy"),
        "if_species_accuracy_min_over_species": m.get("tiny_if", {}).get("species_accuracy_min"),
        "if_biased_standing_rate_min": (min(m["tiny_if"]["biased_standing_rate"].values()) if "tiny_if" in m else None),
    }
    m["acceptance"] = {k: {"value": v, "threshold": THRESHOLDS[k], "met": None if v is None else bool(v >= THRESHOLDS[k])}
                       for k, v in values.items()}
    m["all_met"] = all(a["met"] for a in m["acceptance"].values())
    for name, run in (("evaluator", config.evaluator_run), ("clip", config.clip_run), ("tiny_if", config.if_run)):
        m.setdefault("runs", {})[name] = {"metrics": _read(Path(run) / "metrics.json"), "command": _read(Path(run) / "command.json"),
                                          "config": _read(Path(run) / "config.json"),
                                          "history": history_summary(_read(Path(run) / "history.json"))}
    return m


def history_summary(history: list[dict] | None) -> dict[str, Any] | None:
    """Loss at each logged step (at most 12, evenly spaced) and the median wall seconds per step between logs."""
    if not history:
        return None
    steps = np.array([r["step"] for r in history])
    secs = np.array([r["seconds"] for r in history])
    rate = np.diff(secs) / np.maximum(np.diff(steps), 1)
    pick = np.unique(np.linspace(0, len(history) - 1, min(12, len(history))).astype(int))
    return {"loss_curve": [[int(history[i]["step"]), round(float(history[i]["loss"]), 4)] for i in pick],
            "median_seconds_per_step": float(np.median(rate[rate > 0])) if np.any(rate > 0) else None,
            "steps_logged": int(steps[-1])}


def results_section(m: dict[str, Any], *, command: str) -> str:
    """The markdown of RESULTS.md's "## Tiny priors" section."""
    fmt = lambda v: "not measured" if v is None else f"{v:.3f}"  # noqa: E731
    lines = [SECTION, "", f"`{command}` — held-out individuals (world.HELD_OUT), see `posealign_jax.priors._eval_priors`.", "",
             "| metric | value | threshold | met |", "|---|---|---|---|"]
    for k, a in m["acceptance"].items():
        met = "—" if a["met"] is None else ("yes" if a["met"] else "**no**")
        lines.append(f"| {k} | {fmt(a['value'])} | {a['threshold']:.2f} | {met} |")
    rb = m.get("clip", {}).get("random_background") or {}
    if rb.get("zero_shot_top1_prior_train_pairs") is not None:
        lines.append(f"\ntiny CLIP zero-shot on the (species, pose) pairs of the biased world (world.PRIOR_TRAIN, the "
                     f"tiny IF's): {rb['zero_shot_top1_prior_train_pairs']:.3f} ({rb['n_images_prior_train_pairs']} "
                     f"renders); on the others ({', '.join(world.BIASED_SPECIES)} not standing): "
                     f"{fmt(rb['zero_shot_top1_other_pairs'])} ({rb['n_images_other_pairs']}); by species: "
                     + ", ".join(f"{k} {v:.2f}" for k, v in rb["by_species"].items()) + ".")
    if "tiny_if" in m:
        t = m["tiny_if"]
        lines.append(f"\ntiny IF sampler: {t.get('sampler', 'ddim')}, {t['sample_steps']} steps, guidance scale "
                     f"{t['guidance_scale']}, {t['samples_per_species']} samples per species.")
    for name, run in m.get("runs", {}).items():
        r, h = run.get("metrics") or {}, run.get("history") or {}
        if r:
            lines.append(f"\n{name}: trained {r.get('step')}/{r.get('steps')} steps on {r.get('n_train_images')} images "
                         f"(`{(run.get('command') or {}).get('command')}`).")
        if h:
            sps = h["median_seconds_per_step"]
            lines.append(f"median {sps:.2f} s/step (wall, between logs); loss by step: "
                         + ", ".join(f"{st}: {lo}" for st, lo in h["loss_curve"]))
    if "tiny_if" in m:
        lines.append("\nTiny IF samples judged by the evaluator (rows: prompted species):\n")
        lines.append("| prompt | judged that species | standing | sitting | lying |")
        lines.append("|---|---|---|---|---|")
        for s, row in m["tiny_if"]["per_species"].items():
            p = row["pose_rates"]
            lines.append(f"| {prompt_for(s)} | {row['species_accuracy']:.2f} | {p['standing']:.2f} | {p['sitting']:.2f} | {p['lying']:.2f} |")
    lines.append("")
    return "\n".join(lines)


def write_section(path: str | os.PathLike, section: str) -> None:
    """Replace (or append) the "## Tiny priors" section of a markdown file, leaving the other sections alone."""
    path = Path(path)
    text = path.read_text(encoding="utf-8") if path.exists() else "# Experiment results\n"
    pattern = re.compile(rf"^{re.escape(SECTION)}\n.*?(?=^## |\Z)", re.S | re.M)
    text = pattern.sub(lambda _: section + "\n", text) if pattern.search(text) else text.rstrip("\n") + "\n\n" + section + "\n"
    path.write_text(text, encoding="utf-8")


def run(config: EvalPriorsConfig, out_dir: str | os.PathLike, *, command: str = "python experiments/eval_priors.py") -> dict:
    """Measure, write ``out_dir/metrics.json`` and RESULTS.md's section; with ``ship`` write the bundle + MANIFEST."""
    m = measure(config)
    write_json(Path(out_dir) / "metrics.json", m)
    write_section(config.results, results_section(m, command=command))
    if config.ship:
        ship(config, m, command=command)
    return m


def make_smoke_set(white: dict[str, np.ndarray], random_bg: dict[str, np.ndarray], n: int, *, seed: int = 0) -> dict[str, np.ndarray]:
    """``n`` held-out white renders and ``n`` random-background renders (uint8) with species/pose labels, seeded."""
    rng = np.random.default_rng(seed)
    iw = np.sort(rng.choice(len(white["images"]), size=min(n, len(white["images"])), replace=False))
    ir = np.sort(rng.choice(len(random_bg["images"]), size=min(n, len(random_bg["images"])), replace=False))
    return {"white": white["images"][iw], "white_species": white["species"][iw].astype(np.int64),
            "white_pose": white["pose"][iw].astype(np.int64), "white_seed": white["seed"][iw].astype(np.int64),
            "random": random_bg["images"][ir], "random_species": random_bg["species"][ir].astype(np.int64),
            "random_seed": random_bg["seed"][ir].astype(np.int64), "noise_seed": np.int64(seed)}


def smoke_metrics(tiny, smoke: dict[str, np.ndarray]) -> dict[str, float]:
    """Metrics of loaded tiny priors on a smoke set: evaluator accuracies, CLIP zero-shot top-1, IF ε-MSE at fixed noise."""
    from ._evaluator import classify
    from ._train_clip import zero_shot

    ls, lp = classify(tiny.evaluator, smoke["white"].astype(np.float32) / 255.0)
    clip = zero_shot(tiny.clip, smoke["random"], smoke["random_species"])
    x0 = jnp.asarray(smoke["white"], jnp.float32) / 127.5 - 1.0
    ids, mask = tiny.text_encoder.tokenize([prompt_for(world.SPECIES[int(i)]) for i in smoke["white_species"]])
    mse = _eps_mse(tiny.unet, tiny.text_encoder, tiny.schedule.alphas_cumprod, jnp.asarray(ids), jnp.asarray(mask), x0,
                   jax.random.PRNGKey(int(smoke["noise_seed"])))
    return {"evaluator_species_accuracy": float(np.mean(ls.argmax(-1) == smoke["white_species"])),
            "evaluator_pose_accuracy": float(np.mean(lp.argmax(-1) == smoke["white_pose"])),
            "clip_zero_shot_top1": clip["zero_shot_top1"],
            "if_eps_mse": float(mse), "n_images": int(x0.shape[0])}


@jax.jit
def _eps_mse(unet, text_encoder, alphas_cumprod: Float[Array, " T"], ids: Int[Array, "n L"], mask: Int[Array, "n L"],
             x0: Float[Array, "n H W 3"], key: Array) -> Float[Array, ""]:
    """The U-Net's ε-MSE on ``x0`` noised at uniform timesteps with noise drawn from ``key`` (one program)."""
    k_t, k_e = jax.random.split(key)
    t = jax.random.randint(k_t, (x0.shape[0],), 0, alphas_cumprod.shape[0])
    eps = jax.random.normal(k_e, x0.shape)
    a = alphas_cumprod[t][:, None, None, None]
    states = text_encoder.encode(ids, mask)
    out = unet(jnp.sqrt(a) * x0 + jnp.sqrt(1.0 - a) * eps, t.astype(jnp.float32), states)[..., :3]
    return jnp.mean((out - eps) ** 2)


def recommended_settings(config: EvalPriorsConfig, *, resolution: int) -> dict[str, Any]:
    """The bundle's ``recommended`` run settings (read by ``python -m posealign_jax.run`` for ``--model tiny``)."""
    return {"resolution": resolution, "stage1_steps": config.stage1_steps, "stage1_views": config.stage1_views,
            "stage2_steps": config.stage2_steps, "stage2_views": config.stage2_views,
            "guidance_scale": config.run_guidance_scale, "sample_steps": config.sample_steps,
            "sample_guidance_scale": config.guidance_scale,
            "sampler": config.sampler}


def ship(config: EvalPriorsConfig, m: dict[str, Any], *, command: str) -> Path:
    """Assemble the bundle from the three runs; its MANIFEST says "trained" only if every threshold is met."""
    from ..guidance import load_schedule  # noqa: F401  (the schedule is copied as its config file)
    from ..models import load_clip, load_t5, load_unet
    from ._bundle import save_bundle
    from ._evaluator import load_evaluator
    from .data import load_dataset

    snap = Path(config.if_run) / "snapshot"
    needed = [Path(config.evaluator_run) / "evaluator", Path(config.clip_run) / "clip", snap]
    missing = [str(p) for p in needed if not p.exists()]
    if missing:
        raise ValueError(f"ship: missing trained components {missing}; train them first")
    status = "trained" if m["all_met"] else "trial"
    notes = [] if status == "trained" else [
        "TRIAL CHECKPOINT: the acceptance thresholds are not met (see held_out_metrics.acceptance); these are not the "
        "trained tiny priors."]
    data = {}
    for run in m["runs"].values():
        cfg = (run.get("config") or {})
        for key in ("data", "held_out"):
            if key in cfg and (Path(cfg[key]) / "dataset.json").exists():
                data[cfg[key]] = json.loads((Path(cfg[key]) / "dataset.json").read_text())["config"]
    training = {name: {"command": (r.get("command") or {}).get("command"), "config": r.get("config")} for name, r in m["runs"].items()}
    training["eval_priors"] = {"command": command, "config": dataclasses.asdict(config)}
    unet_res = load_unet(snap / "unet")
    white, rnd = load_dataset(config.held_out_white), load_dataset(config.held_out_random)
    smoke = make_smoke_set(white, rnd, config.smoke_images)
    Path(config.smoke).parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(config.smoke, **smoke)
    root = save_bundle(
        config.bundle, unet=unet_res, text_encoder=load_t5(snap), clip=load_clip(Path(config.clip_run) / "clip"),
        evaluator=load_evaluator(Path(config.evaluator_run) / "evaluator"),
        scheduler_config=json.loads((snap / "scheduler" / "scheduler_config.json").read_text()), status=status,
        metrics={k: v for k, v in m.items() if k != "runs"}, training=training, data=data,
        recommended=recommended_settings(config, resolution=int(unet_res.config.sample_size)),
        notes=notes,
    )
    # the smoke metrics of the weights as loaded back through the shipped path (priors.load), recorded in the MANIFEST
    import warnings

    from ._bundle import MANIFEST, load, sha256

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tiny = load(root)
    manifest = json.loads((root / MANIFEST).read_text())
    manifest["smoke_metrics"] = {"file": str(config.smoke), "sha256": sha256(Path(config.smoke)), **smoke_metrics(tiny, smoke)}
    write_json(root / MANIFEST, manifest)
    return root

