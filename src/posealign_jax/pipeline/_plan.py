"""Plan a run before running it: each stage's memory and FLOPs from the models' configurations, and the time it
would take on a named accelerator (``python -m posealign_jax.run --plan``).

Nothing reads a weight file. The U-Net, T5 and CLIP are built abstractly from their ``config.json`` files
(``models.abstract_unet`` etc.: parameters as ``jax.ShapeDtypeStruct``), each stage's step is lowered exactly as
:func:`~posealign_jax.pipeline.run_stage` would compile it (``_stage.lower_step``: the same renderer buffers, Poisson
system, batch and sharing), and XLA compiles it for this machine's backend without running it. From that compile:

- **memory**: XLA's buffer assignment (``memory_analysis``): arguments (the parameters the step reads, its
  state), temporaries and outputs. A stage's peak is every model resident while it runs (the U-Net and CLIP; the
  T5 encoder is freed once the prompts are embedded, as ``run_job`` does), plus the step's state, temporaries and
  outputs, less the aliased bytes. Loading holds every model at once, which is the run's other peak;
- **FLOPs and bytes accessed** per step (``cost_analysis``);
- **time**: a roofline, ``max(FLOPs / (peak FLOP/s · e), bytes / (bandwidth · e))`` per step with the efficiency
  ``e`` = :data:`EFFICIENCY`, times the stage's steps. Half precision uses the card's dense tensor-core rate, float32
  its TF32 rate (XLA's default matmul precision on such GPUs).

The compile is this machine's (XLA:CPU here): an accelerator's compiler fuses differently, so temporaries and bytes
accessed are estimates. ``benchmarks/RESULTS.md`` compares the plan with measured peaks.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from .. import priors as tiny_priors
from ..geometry import poisson_system
from ..guidance import schedule_from_config
from ..models import CLIPConfig, T5Config, abstract_clip, abstract_t5, abstract_unet, clip_config_from_dict, t5_config_from_dict
from ._config import RunConfig, StageConfig
from ._inputs import JobError, load_source, needs
from ._priors import Priors, PromptEmbeddings
from ._prompts import blend_table
from ._stage import _step, step_inputs

__all__ = ["ACCELERATORS", "Accelerator", "EFFICIENCY", "PLAN_FILE", "REFERENCE_MODELS", "check_plan_target", "format_plan", "plan_job", "write_plan"]

#: Fraction of the peak FLOP/s and bandwidth a step reaches in the roofline (a stated assumption, not a measurement).
EFFICIENCY = 0.4
#: Bytes the runtime keeps for itself on an accelerator (CUDA context, cuDNN/cuBLAS workspaces), not usable by XLA.
RUNTIME_RESERVE = 2 * 2**30
PLAN_FILE = "plan.json"
_TOOL = "posealign_jax.run --plan"


@dataclasses.dataclass(frozen=True)
class Accelerator:
    """Published figures of one card: memory, dense half-precision and TF32 tensor FLOP/s, memory bandwidth."""

    name: str
    memory_gb: float
    half_tflops: float
    tf32_tflops: float
    bandwidth_gbs: float

    def flops(self, dtype: str) -> float:
        return 1e12 * (self.tf32_tflops if dtype == "float32" else self.half_tflops)


#: Vendor datasheet figures (dense, no sparsity).
ACCELERATORS: dict[str, Accelerator] = {
    "h100-sxm": Accelerator("NVIDIA H100 SXM 80 GB", 80, 989, 495, 3350),
    "a100-80gb": Accelerator("NVIDIA A100 SXM 80 GB", 80, 312, 156, 2039),
    "rtx-6000-ada": Accelerator("NVIDIA RTX 6000 Ada 48 GB", 48, 364, 182, 960),
    "l4": Accelerator("NVIDIA L4 24 GB", 24, 121, 60, 300),
}

_REFERENCE = Path(__file__).parent / "reference"
#: ``--model`` / ``--clip`` names the plan builds from the configurations shipped in the package (no snapshot needed).
REFERENCE_MODELS = {"if-i-xl": "DeepFloyd IF-I-XL v1.0 (U-Net) + T5-v1.1-XXL encoder", "clip-vit-b32": "openai/clip-vit-base-patch32"}
#: IF's prompt length: its pipeline pads the T5 prompt to 77 tokens.
IF_TEXT_LENGTH = 77


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise JobError(f"{what}: {path} is missing (the plan needs the snapshot's config files, not its weights)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise JobError(f"{what}: {path} is not a readable JSON file ({err})") from None
    if not isinstance(value, dict):
        raise JobError(f"{what}: {path} must hold a JSON object")
    return value


def _diffusion_configs(spec: str) -> dict[str, Any]:
    """U-Net, scheduler and T5 configs and the prompt length of ``--model`` (a name, a tiny bundle, a snapshot root)."""
    if spec == "if-i-xl":
        root, length = _REFERENCE / "if-i-xl", IF_TEXT_LENGTH
        t5: dict[str, Any] = dataclasses.asdict(T5Config())  # the port's defaults are T5-v1.1-XXL's
    else:
        bundle = tiny_priors.bundle_root(spec)
        root = bundle if bundle is not None else Path(spec)
        if not root.is_dir():
            raise JobError(f"--model {spec}: not a folder, 'tiny' or one of {', '.join(REFERENCE_MODELS)}")
        t5 = _read_json(root / "text_encoder" / "config.json", f"--model {spec}")
        tok = root / "tokenizer" / "tokenizer_config.json"
        length = _read_json(tok, f"--model {spec}").get("model_max_length") if tok.is_file() else None
        length = IF_TEXT_LENGTH if not isinstance(length, int) or length > 4096 else length
    return {"unet": _read_json(root / "unet" / "config.json", f"--model {spec}"),
            "scheduler": _read_json(root / "scheduler" / "scheduler_config.json", f"--model {spec}"),
            "text_encoder": t5, "text_length": int(length), "source": str(root)}


def _clip_config(spec: str, model_spec: str) -> tuple[dict[str, Any], str]:
    if spec == "clip-vit-b32":
        return CLIPConfig().to_dict(), "clip-vit-b32"
    if spec == "tiny":
        bundle = tiny_priors.bundle_root(model_spec) or tiny_priors.bundle_root("tiny")
        return _read_json(bundle / "clip" / "config.json", "--clip tiny"), str(bundle / "clip")
    root = tiny_priors.bundle_root(spec)
    folder = root / "clip" if root is not None else Path(spec)
    return _read_json(folder / "config.json", f"--clip {spec}"), str(folder)


def _nbytes(tree) -> int:
    return int(sum(int(np.prod(a.shape)) * np.dtype(a.dtype).itemsize for a in jax.tree_util.tree_leaves(tree)))


def abstract_priors(model: str, clip: str, *, dtype: str, need_diffusion: bool, need_clip: bool):
    """(abstract :class:`Priors`, parameter bytes per model, the U-Net's text-state shape (L, D), CLIP's width)."""
    unet = schedule = t5 = clip_model = None
    text_shape = None
    sizes: dict[str, int] = {}
    try:
        if need_diffusion:
            cfg = _diffusion_configs(model)
            unet = abstract_unet(cfg["unet"], dtype=dtype)
            schedule = schedule_from_config(cfg["scheduler"], where=f"--model {model}")
            t5c = t5_config_from_dict(cfg["text_encoder"], where=f"--model {model}")
            t5 = abstract_t5(t5c, dtype=dtype)
            sizes["unet"], sizes["text_encoder"] = _nbytes(unet.params), _nbytes(t5.params)
            text_shape = (cfg["text_length"], int(t5c.d_model))
        if need_clip:
            raw, _ = _clip_config(clip, model)
            clip_model = abstract_clip(clip_config_from_dict(raw, where=f"--clip {clip}"), dtype=dtype)
            sizes["clip"] = _nbytes(clip_model.params)
    except ValueError as err:  # config parsers (CheckpointError is a ValueError)
        raise JobError(str(err)) from None
    return Priors(unet=unet, schedule=schedule, clip=clip_model), sizes, text_shape


def _embeddings(n: int, text_shape, clip_width: int | None, components: int = 1) -> PromptEmbeddings:
    """Zero embeddings of ``n`` prompts of the given shapes; ``components`` > 1: blends of that many (``_prompts.py``)."""
    texts = tuple(f"prompt {i}" for i in range(n))
    k = () if components == 1 else (components,)
    z = None if text_shape is None else np.zeros((n, *text_shape), np.float32)
    zk = None if text_shape is None else np.zeros((n, *k, *text_shape), np.float32)
    c = None if clip_width is None else np.zeros((n, clip_width), np.float32)
    ck = None if clip_width is None else np.zeros((n, *k, clip_width), np.float32)
    w = None if components == 1 else np.full((n, components), 1.0 / components, np.float32)
    return PromptEmbeddings(texts, cond=zk, reference=zk, uncond=z, clip_text=ck, clip_base=c, weights=w)


def _stage_plan(n: int, st: StageConfig, mesh, system, priors: Priors, emb: PromptEmbeddings, resident: int,
                log) -> dict[str, Any]:
    t0 = time.perf_counter()
    (state, local, shared), static = step_inputs(mesh, priors, emb, config=st, system=system)
    compiled = _step.lower(state, local, shared, **static).compile()
    step_state = _nbytes((state, local, dataclasses.replace(shared, priors=None)))
    m = compiled.memory_analysis()
    cost = compiled.cost_analysis()
    cost = (cost[0] if cost else {}) if isinstance(cost, (list, tuple)) else (cost or {})
    args, temp, out, alias = (int(getattr(m, f"{k}_size_in_bytes", 0)) for k in ("argument", "temp", "output", "alias"))
    log(f"Stage {n}: step compiled for planning in {time.perf_counter() - t0:.0f} s")
    return {"steps": st.steps, "views": st.views, "guidance": st.guidance,
            "memory": {"arguments": args, "temporaries": temp, "outputs": out, "aliased": alias,
                       "models_resident": resident, "step_state": step_state,
                       "peak": resident + step_state + temp + out - alias},
            "flops_per_step": float(cost.get("flops", 0.0)), "bytes_per_step": float(cost.get("bytes accessed", 0.0)),
            "compile_s": round(time.perf_counter() - t0, 1)}


def _roofline(stage: dict[str, Any], card: Accelerator, dtype: str) -> dict[str, float]:
    """Seconds a step and the stage take on ``card``: the larger of the compute and the memory-traffic times."""
    compute = stage["flops_per_step"] / (card.flops(dtype) * EFFICIENCY)
    memory = stage["bytes_per_step"] / (card.bandwidth_gbs * 1e9 * EFFICIENCY)
    step = max(compute, memory)
    return {"step_s": step, "bound": "compute" if compute >= memory else "memory", "stage_s": step * stage["steps"]}


def plan_job(job, *, accelerator: str = "h100-sxm", dtype: str | None = None, log=lambda line: None) -> dict[str, Any]:
    """The plan of ``job`` (a :class:`~posealign_jax.pipeline.Job`) on ``accelerator`` (a key of
    :data:`ACCELERATORS`) with parameters in ``dtype`` (None: ``job.dtype``), as a JSON-ready dict; ``fits`` and
    ``suggestions`` say whether and how it can run.

    Raises:
      JobError: an unknown accelerator or dtype, a missing or unreadable config file, a bad mesh or setting.
    """
    from ._job import DTYPES, STAGE_NAMES, _check_resolution, check_job, resolve_config
    from ._config import preset

    if accelerator not in ACCELERATORS:
        raise JobError(f"--accelerator {accelerator!r}: choose one of {', '.join(ACCELERATORS)}")
    dtype = job.dtype if dtype is None else dtype
    if dtype not in DTYPES:
        raise JobError(f"--dtype {dtype!r}: choose one of {', '.join(DTYPES)}")
    check_job(job)
    card = ACCELERATORS[accelerator]
    base = preset(job.preset)
    need_diffusion, need_clip = needs(base)
    recommended: dict[str, Any] = {}
    bundle = tiny_priors.bundle_root(job.model) if need_diffusion else None
    if bundle is not None:
        recommended = dict(_read_json(bundle / tiny_priors.MANIFEST, f"--model {job.model}").get("recommended", {}))
    config, _, _ = resolve_config(job, recommended)
    priors, sizes, text_shape = abstract_priors(job.model, job.clip, dtype=dtype, need_diffusion=need_diffusion,
                                                need_clip=need_clip)
    mesh, desc = load_source(job.mesh, job.up)
    t0 = time.perf_counter()
    system = poisson_system(np.asarray(mesh.vertices, np.float64), mesh.faces)
    factor, build_s = _factor_bytes(system), time.perf_counter() - t0
    n_devices = _device_count(job.devices)
    prompts = len(job.prompts)
    per_device = -(-prompts // n_devices)
    clip_width = None if priors.clip is None else int(priors.clip.config.projection_dim)
    emb = _embeddings(per_device, text_shape, clip_width, components=len(blend_table(job.prompts)[0][0]))
    resident = sizes.get("unet", 0) + sizes.get("clip", 0)  # T5 freed after embedding
    _check_resolution(config, priors)
    stages = {}
    for n, st in ((1, config.stage1), (2, config.stage2)):
        if st is not None and st.steps > 0:
            try:
                stages[f"stage{n}"] = _stage_plan(n, st, mesh, system, priors, emb, resident, log)
            except jax.errors.JaxRuntimeError as err:
                if "RESOURCE_EXHAUSTED" not in str(err):
                    raise
                # the raster plan renders the step's views at full size on this machine: that alone did not fit
                raise JobError(f"--plan: {STAGE_NAMES[n]}'s renders at {st.resolution or 'the default'} pixels a side do "
                               "not fit this machine's memory even to plan them: lower --resolution or --views") from None
    usable = int(card.memory_gb * 1e9) - RUNTIME_RESERVE
    load_peak = sum(sizes.values())  # every model held at once while loading and embedding the prompts
    peak = max([load_peak] + [s["memory"]["peak"] for s in stages.values()])
    for s in stages.values():
        s["time"] = _roofline(s, card, dtype)
    total_s = sum(s["time"]["stage_s"] for s in stages.values())
    plan = {
        "tool": _TOOL,
        "accelerator": {"key": accelerator, **dataclasses.asdict(card)},
        "dtype": dtype, "efficiency": EFFICIENCY, "compiled_on": jax.default_backend(),
        "mesh": {"vertices": mesh.n_vertices, "faces": mesh.n_faces, "path": desc.get("path")},
        "prompts": prompts, "devices": n_devices, "prompts_per_device": per_device,
        "models": {"diffusion": job.model if need_diffusion else None, "clip": job.clip if need_clip else None},
        "parameter_bytes": sizes,
        "poisson": {"vertices": mesh.n_vertices, "factor_bytes": factor, "build_s": round(build_s, 2)},
        "stages": stages,
        "peak_bytes": {"loading": load_peak, "run": peak},
        "usable_bytes": usable,
        "fits": peak <= usable,
        "projected_s": {"run": total_s, "per_prompt": total_s * n_devices / prompts},
    }
    plan["suggestions"] = [] if plan["fits"] else _suggestions(plan, job, dtype)
    return plan


def _factor_bytes(system) -> int:
    """Bytes of the Poisson solve's factor: the dense factor, or (host Cholesky) an estimate from the Laplacian's
    non-zeros — a sparse Cholesky of a mesh Laplacian under a fill-reducing order keeps ~5-10× them; 10× is used."""
    if system.dense_factor is not None:
        return int(system.dense_factor.size * system.dense_factor.dtype.itemsize)
    return int(10 * system.L.nse * 12)  # value (8 B) + row index (4 B) per non-zero


def _device_count(spec) -> int:
    """Devices the prompts are sharded over on the planned machine (``--devices N``; ``all`` means this one's)."""
    if spec is None:
        return 1
    if spec == "all":
        return jax.device_count()
    text = str(spec)
    if not text.isdigit() or int(text) < 1:
        raise JobError(f"--devices {spec!r}: give a positive number of devices or 'all'")
    return int(text)


def _suggestions(plan: dict[str, Any], job, dtype: str) -> list[str]:
    out = []
    if dtype == "float32":
        out.append("--dtype float16 (or bfloat16) halves the parameters and most activations")
    stage2 = plan["stages"].get("stage2") or plan["stages"].get("stage1")
    if stage2 and stage2["views"] > 1:
        out.append(f"fewer views per step (--views {max(1, stage2['views'] // 2)}): the step's activations scale with them")
    if plan["prompts_per_device"] > 1:
        out.append("fewer prompts per device: run fewer --prompt per job, or shard them with --devices N")
    if plan["peak_bytes"]["loading"] > plan["usable_bytes"]:
        out.append("the models alone exceed the card: use a card with more memory")
    return out


def format_plan(plan: dict[str, Any]) -> str:
    """The plan as a short human-readable report."""
    def gb(b: float) -> str:
        return f"{b / 1e9:.1f} GB" if b >= 1e9 else f"{b / 1e6:.1f} MB"

    card = plan["accelerator"]
    lines = [f"plan for {card['name']} ({plan['dtype']}; {plan['prompts']} prompt(s) on {plan['devices']} device(s); "
             f"{plan['mesh']['faces']} faces), compiled on {plan['compiled_on']}:"]
    lines.append("  parameters: " + ", ".join(f"{k} {gb(v)}" for k, v in plan["parameter_bytes"].items())
                 + f"; Poisson factor ~{gb(plan['poisson']['factor_bytes'])}")
    for name, s in plan["stages"].items():
        m, t = s["memory"], s["time"]
        lines.append(f"  {name}: {s['steps']} steps × {s['views']} views: peak {gb(m['peak'])} (arguments "
                     f"{gb(m['arguments'])}, temporaries {gb(m['temporaries'])}); {s['flops_per_step'] / 1e9:,.0f} GFLOP "
                     f"a step, {t['step_s']:.3g} s a step ({t['bound']}-bound), {t['stage_s'] / 60:.3g} min")
    lines.append(f"  peak {gb(plan['peak_bytes']['run'])} (loading: {gb(plan['peak_bytes']['loading'])}) of "
                 f"{gb(plan['usable_bytes'])} usable; projected {plan['projected_s']['run'] / 60:.3g} min for the run "
                 f"(roofline at {plan['efficiency']:.0%} of peak)")
    if plan["fits"]:
        lines.append("  fits")
    else:
        lines.append("  does not fit; try: " + "; ".join(plan["suggestions"]))
    return "\n".join(lines)


def check_plan_target(out: str | Path) -> Path:
    """``out/plan.json`` if a plan may be written there (JobError otherwise): ``out`` is a folder or absent, and any
    plan.json in it was written by a plan (nothing else a user made is replaced)."""
    out = Path(out)
    target = out / PLAN_FILE
    if out.exists() and not out.is_dir():
        raise JobError(f"--out {out}: exists and is not a folder")
    if target.exists():
        try:
            ours = json.loads(target.read_text(encoding="utf-8")).get("tool") == _TOOL
        except (OSError, ValueError, AttributeError):
            ours = False
        if not ours:
            raise JobError(f"{target} exists and was not written by --plan; choose another --out")
    return target


def write_plan(out: str | Path, plan: dict[str, Any]) -> Path:
    """Write ``out/plan.json`` (``out`` created if needed), after :func:`check_plan_target`."""
    from .._io import write_json

    out = Path(out)
    target = check_plan_target(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_json(target, plan)
    except OSError as err:
        raise JobError(f"--out {out}: cannot write {PLAN_FILE} ({err.strerror or err})") from None
    return target
