"""The main job as a library call: ``run_job(Job(...), out_dir)`` loads, optimises, checkpoints and writes a run folder.

``python -m posealign_jax.run`` is a parser over this module: a job run from Python and one run from the command line
with the same settings write the same folder and the same meshes.

Settings are resolved in this order: the preset (the paper's values, ``PRESETS``), then the tiny bundle's
``recommended`` run settings (MANIFEST.json; :data:`RECOMMENDED_SETTINGS` maps its keys onto stage fields) when a
tiny bundle is in use, then the :class:`Job`'s own values (None = not given). config.json's ``value_origin`` says
which of the three set each value.

The run folder (see ``_folder.py`` for its policy)::

    OUT/config.json                  resolved settings, prompts, seed, models, versions; status
    OUT/source.obj                   the source as loaded (the layout every mesh.obj has)
    OUT/checkpoints/stage{1,2}.npz   optimisation states (``resume=True`` continues from them)
    OUT/<prompt slug>/mesh.obj       the final mesh: the source's faces and UVs, in its original frame
                      stage1.obj     the mesh after Stage I (presets with a Stage I)
                      renders.png    source | Stage I | final from four fixed views
                      turntable.gif  the final mesh turning about the vertical axis
                      loss.png       per-step losses of both stages
                      metrics.json   ``metrics.compute_metrics`` against the source, steps, wall time, failures
                      config.json    the prompt, its index and keys, and the resolved settings
    OUT/index.html, OUT/_report/     the report page of every prompt (``_report.py``), written last

config.json's ``status`` is ``running``, then ``done``, ``failed`` (a non-finite stop or an error), ``stopped``
(``stop_after``) or ``interrupted`` (Ctrl-C). A prompt whose stage meets a non-finite value stops there: its last
good mesh is written and the others go on.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import shutil
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .. import metrics as _metrics
from .. import priors as tiny_priors
from ..cli import SEEDS
from .._io import jsonable, write_json
from ._config import PRESETS, RunConfig, preset
from ._folder import CHECKPOINTS, CONFIG, LOCK, REPORT, SOURCE, TOOL, claim_out, inspect_out, prompt_slugs
from ._inputs import DEFAULT_SPECIES, JobError, check_prompt_lengths, check_prompts, load_models, load_source, load_tiny_spec, needs
from ._priors import PromptEmbeddings, blended_clip_text, embed_prompts
from ._prompts import BlendError, parse_prompt
from ._report import ReportWarning, write_report

FORMAT = 1
DEFAULT_PROMPTS = ("a giraffe", "an elephant", "a dachshund")
#: The default job's negative prompt: the embedded source's species (``Job.negative_prompt`` None with no ``mesh``).
DEFAULT_NEGATIVE_PROMPT = "a " + DEFAULT_SPECIES

#: the largest --resolution a job takes (renders larger than this overflow XLA's 32-bit sizes long before memory runs out)
MAX_RESOLUTION = 8192

STAGE_NAMES = {1: "Stage I", 2: "Stage II"}
DTYPES = ("float32", "float16", "bfloat16")


@dataclasses.dataclass(frozen=True)
class Job:
    """One run: a source mesh, its prompts, the preset, the models, and the settings that replace the preset's.

    Every setting left at None takes the tiny bundle's recommendation when a tiny bundle is in use, else the
    preset's value. The field names follow the command line's flags (``stage2_lr`` is ``--stage2-lr``).

    Attributes:
      mesh: the source mesh file (OBJ, PLY, OFF, STL, GLB); None = the embedded sitting horse (~2,500 faces).
      prompts: the target prompts (one vmapped run). preset: a name of ``PRESETS``.
      model: the diffusion prior: ``"tiny"`` (the shipped tiny priors), a tiny bundle folder, or a local
        DeepFloyd-IF pipeline root. clip: CLIP of the Stage I loss: ``"tiny"`` (the tiny bundle's: ``model``'s when
        it is one, else the shipped one), a tiny bundle folder, or a transformers CLIP snapshot folder.
      seed: prompt i of stage n uses ``fold_in(fold_in(PRNGKey(seed), n), i)``. up: the mesh file's up axis.
      stage1_steps, stage2_steps: Adam steps. views: cameras per step (both stages). stage1_views, stage2_views:
        one stage's cameras per step, before ``views``. resolution: render size.
      guidance_scale, t_range, reference_ratio, sharing_bias: the SDS stages' CFG scale, timestep fractions
        (lo, hi), reference noise ratio and log-bias on the reference's keys. sharing_locality: σ of the spatial
        prior on the reference's keys (``models.Sharing.locality``), in image widths. reference_scale: the
        pose-aligned reference's own guidance scale (``StageConfig.reference_scale``; None: the paper's form).
      stage1_lr: Stage I's learning rate. stage2_lr, regularizer_weight, rotation_weight: Stage II's learning
        rate and regulariser weights. stage1_shrink_weight, stage2_shrink_weight: each stage's shrink regulariser
        (``StageConfig.shrink_weight``). stage1_anisotropy_weight, stage2_anisotropy_weight: each stage's anisotropy
        regulariser (``StageConfig.anisotropy_weight``). stage1_contact_weight, stage2_contact_weight: each stage's
        contact regulariser (``StageConfig.contact_weight``). stage1_directional_weight: the weight of
        TextDeformer's directional CLIP term in Stage I (``StageConfig.directional_weight``; 0 = off): the change of
        the renders' CLIP embedding from the source's is aimed along the text direction from ``base_prompt`` to the
        prompt.
      base_prompt: what the source is ("a horse"), the directional term's start (``RunConfig.base_prompt``); None =
        the default job's :data:`DEFAULT_NEGATIVE_PROMPT` without ``mesh`` when the directional term is on, else "".
      devices: shard the prompts over this many devices, or ``"all"``; None = one device.
      checkpoint_every: write OUT/checkpoints every N steps (and at each stage's end).
      picture_size, turntable_frames: pixels per view of renders.png/turntable.gif, and the GIF's frames.
      score_views, evaluator_views: views of the CLIP score and of the tiny evaluator in metrics.json (0 skips).
      dtype: the parameters' dtype for real snapshots, ``"float32"``, ``"float16"`` or ``"bfloat16"`` (the tiny
        priors run in float32).
      region: deform only this region of the mesh (``geometry.load_region``): an ``.npy`` of one weight in [0, 1] per
        vertex of the mesh file, or a text file of 0-based vertex indices, in the file's own vertex order; vertices
        outside it keep their source positions exactly. None = the whole mesh.
      region_rings: vertex rings over which the region's masks ramp up from its border (None: ``REGION_RINGS``, 2).
      concepts: ``(name, file)`` pairs (or a mapping): the concept file (``python -m posealign_jax.invert``) each
        ``<name>`` of the prompts stands for. Stage II reads such a prompt with the concept's T5 vectors, Stage I's
        CLIP loss (and the CLIP score) aims at the concept's reference image embedding.
      negative_prompt: what the SDS stages' CFG steers away from (``RunConfig.negative_prompt``); None = the
        default job's :data:`DEFAULT_NEGATIVE_PROMPT` (the embedded source's species) without ``mesh``, else "" (none).
      negative_weight: how far CFG's unconditional branch moves toward the negative prompt, in [0, 1]
        (``RunConfig.negative_weight``; None: the tiny bundle's recommendation, else 1).
    """

    mesh: str | os.PathLike | None = None
    prompts: Sequence[str] = DEFAULT_PROMPTS
    preset: str = "posealign"
    model: str = "tiny"
    clip: str = "tiny"
    seed: int = 0
    up: str | None = None
    stage1_steps: int | None = None
    stage2_steps: int | None = None
    views: int | None = None
    stage1_views: int | None = None
    stage2_views: int | None = None
    resolution: int | None = None
    guidance_scale: float | None = None
    t_range: tuple[float, float] | None = None
    reference_ratio: float | None = None
    sharing_bias: float | None = None
    sharing_locality: float | None = None
    reference_scale: float | None = None
    stage1_lr: float | None = None
    stage2_lr: float | None = None
    regularizer_weight: float | None = None
    rotation_weight: float | None = None
    stage1_shrink_weight: float | None = None
    stage2_shrink_weight: float | None = None
    stage1_anisotropy_weight: float | None = None
    stage2_anisotropy_weight: float | None = None
    stage1_contact_weight: float | None = None
    stage2_contact_weight: float | None = None
    stage1_directional_weight: float | None = None
    base_prompt: str | None = None
    devices: int | str | None = None
    checkpoint_every: int = 25
    picture_size: int = 192
    turntable_frames: int = 16
    score_views: int = _metrics.CLIP_SCORE_VIEWS
    evaluator_views: int = _metrics.EVALUATOR_VIEWS
    dtype: str = "float32"
    region: str | os.PathLike | None = None
    region_rings: int | None = None
    concepts: Sequence[tuple[str, str | os.PathLike]] = ()
    negative_prompt: str | None = None
    negative_weight: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "prompts", tuple(self.prompts))
        pairs = self.concepts.items() if isinstance(self.concepts, Mapping) else self.concepts
        object.__setattr__(self, "concepts", tuple((str(n), str(f)) for n, f in pairs))
        object.__setattr__(self, "model", str(self.model))
        object.__setattr__(self, "clip", str(self.clip))


@dataclasses.dataclass(frozen=True)
class JobResult:
    """What a job did.

    Attributes:
      out: its folder. status: ``"done"``, ``"failed"`` (a prompt stopped on a non-finite value) or ``"stopped"``.
      config: the resolved ``RunConfig``. metrics: per prompt, its metrics.json (empty when stopped).
      failures: one line per prompt stage that stopped on a non-finite value. stopped_after: ``stop_after`` if it
      stopped the job. vertices: (P, V, 3) the final meshes in the source's normalised frame (None when stopped).
    """

    out: Path
    status: str
    config: RunConfig
    metrics: list
    failures: list
    stopped_after: int | None = None
    vertices: np.ndarray | None = None


#: How a tiny bundle's ``recommended`` run settings map onto the stages: (Job field, MANIFEST key, stages, stage
#: field, when it applies). ``applies``: "always", "diffusion" (SDS stages; ignored elsewhere), "regularizer" /
#: "jacobian" (Stage II with a Jacobian regulariser / Jacobians; a Job value elsewhere is refused). A new key is
#: one row here.
RECOMMENDED_SETTINGS = (
    ("stage1_steps", "stage1_steps", (1,), "steps", "always"),
    ("stage2_steps", "stage2_steps", (2,), "steps", "always"),
    ("stage1_views", "stage1_views", (1,), "views", "always"),
    ("stage2_views", "stage2_views", (2,), "views", "always"),
    ("resolution", "resolution", (1, 2), "resolution", "always"),
    ("guidance_scale", "guidance_scale", (1, 2), "guidance_scale", "diffusion"),
    ("t_range", "t_range", (1, 2), "t_range", "diffusion"),
    ("reference_ratio", "reference_ratio", (1, 2), "reference_ratio", "diffusion"),
    ("sharing_bias", "sharing_log_bias", (1, 2), "sharing.log_bias", "diffusion"),
    ("sharing_locality", "sharing_locality", (1, 2), "sharing.locality", "diffusion"),
    ("reference_scale", "reference_scale", (1, 2), "reference_scale", "diffusion"),
    ("stage1_lr", "stage1_learning_rate", (1,), "learning_rate", "always"),
    ("stage2_lr", "stage2_learning_rate", (2,), "learning_rate", "always"),
    ("regularizer_weight", "regularizer_weight", (2,), "regularizer_weight", "regularizer"),
    ("rotation_weight", "rotation_weight", (2,), "rotation_weight", "jacobian"),
    ("stage1_shrink_weight", "stage1_shrink_weight", (1,), "shrink_weight", "always"),
    ("stage2_shrink_weight", "stage2_shrink_weight", (2,), "shrink_weight", "always"),
    ("stage1_anisotropy_weight", "stage1_anisotropy_weight", (1,), "anisotropy_weight", "always"),
    ("stage2_anisotropy_weight", "stage2_anisotropy_weight", (2,), "anisotropy_weight", "always"),
    ("stage1_contact_weight", "stage1_contact_weight", (1,), "contact_weight", "always"),
    ("stage2_contact_weight", "stage2_contact_weight", (2,), "contact_weight", "always"),
    ("stage1_directional_weight", "stage1_directional_weight", (1,), "directional_weight", "clip"),
)
#: Job fields that fall back on another when None (a stage's views on ``views``).
_FALLBACK = {"stage1_views": "views", "stage2_views": "views"}
#: Recommended settings of the whole run rather than of a stage: (Job field, MANIFEST key, RunConfig field).
RECOMMENDED_RUN_SETTINGS = (("negative_weight", "negative_weight", "negative_weight"),)
RECOMMENDED_KEYS = tuple(dict.fromkeys([row[1] for row in RECOMMENDED_SETTINGS] + [row[1] for row in RECOMMENDED_RUN_SETTINGS]))
_APPLIES = {
    "always": lambda st: True,
    "diffusion": lambda st: st.uses_diffusion,
    "regularizer": lambda st: st.regularizer != "none",
    "jacobian": lambda st: st.representation == "jacobian",
    "clip": lambda st: st.guidance == "clip",
}
_NO_BASE_PROMPT = ("--stage1-directional-weight: give --base-prompt TEXT, what the source mesh is (e.g. 'a horse'), the "
                   "start of the term's text direction")
_REFUSED = {
    "regularizer": "--regularizer-weight: preset {preset!r} has no Jacobian regulariser",
    "jacobian": "--rotation-weight: preset {preset!r} optimises no Jacobians in Stage II",
    "clip": "--stage1-directional-weight: preset {preset!r} has no CLIP loss in Stage I",
}


def _stage_field(stage, field: str) -> Any:
    """The stage config's value of a row's ``field`` (dotted: a field of a field)."""
    for part in field.split("."):
        stage = getattr(stage, part)
    return stage


def _stage_value(field: str, value: Any, stage, changes: dict[str, Any]) -> tuple[str, Any]:
    """(the stage's field to replace, its value) for a row's ``field``; ``sharing.*`` rows replace ``sharing``,
    each on top of the rows before it (``changes``)."""
    if field.startswith("sharing."):
        name = field.partition(".")[2]
        value = None if value is None else float(value)
        return "sharing", dataclasses.replace(changes.get("sharing", stage.sharing), **{name: value})
    if field == "t_range":
        return field, tuple(float(x) for x in value)
    return field, value


def resolve_config(job: Job, recommended: dict[str, Any]) -> tuple[RunConfig, dict[str, str], list[str]]:
    """(RunConfig, where each value came from, unused recommendations): preset < the bundle's recommendations < job."""
    base = preset(job.preset)
    origin: dict[str, str] = {}
    stages = {}
    for n in (1, 2):
        st = getattr(base, f"stage{n}")
        if st is None:
            for what in ("steps", "views", "directional_weight"):
                if getattr(job, f"stage{n}_{what}", None) is not None:
                    raise JobError(f"--stage{n}-{what.replace('_', '-')}: preset {job.preset!r} has no {STAGE_NAMES[n]}")
            continue
        changes = {}
        for attr, key, which, field, applies in RECOMMENDED_SETTINGS:
            if n not in which:
                continue
            given = getattr(job, attr)
            if given is None and attr in _FALLBACK:
                given = getattr(job, _FALLBACK[attr])
            if not _APPLIES[applies](st):
                if given is not None and applies in _REFUSED:
                    raise JobError(_REFUSED[applies].format(preset=job.preset))
                continue
            name = f"stage{n}.{field}"
            if given is not None:
                origin[name], value = "flag", given
            elif recommended.get(key) is not None:
                origin[name], value = "recommended", recommended[key]
            else:
                origin[name], value = "preset", _stage_field(st, field)
            target, value = _stage_value(field, value, st, changes)
            changes[target] = value
        try:
            stages[n] = dataclasses.replace(st, **changes)
        except ValueError as err:
            where = "the tiny bundle's recommended settings (MANIFEST.json)" if "recommended" in origin.values() else "the flags"
            raise JobError(f"{err} (from {where})") from None
    run = {"negative_prompt": job.negative_prompt if job.negative_prompt is not None
           else (DEFAULT_NEGATIVE_PROMPT if job.mesh is None else base.negative_prompt)}
    origin["negative_prompt"] = "flag" if job.negative_prompt is not None else ("default job" if job.mesh is None else "preset")
    directional = stages.get(1) is not None and stages[1].directional_weight > 0
    if job.base_prompt is not None:
        run["base_prompt"], origin["base_prompt"] = job.base_prompt, "flag"
    elif directional and job.mesh is None:
        run["base_prompt"], origin["base_prompt"] = DEFAULT_NEGATIVE_PROMPT, "default job"
    if directional and not run.get("base_prompt", base.base_prompt).strip():
        raise JobError(_NO_BASE_PROMPT)
    for attr, key, field in RECOMMENDED_RUN_SETTINGS:
        if getattr(job, attr) is not None:
            origin[field], run[field] = "flag", getattr(job, attr)
        elif recommended.get(key) is not None:
            origin[field], run[field] = "recommended", recommended[key]
        else:
            origin[field], run[field] = "preset", getattr(base, field)
    try:
        config = dataclasses.replace(base, stage1=stages.get(1), stage2=stages[2], seed=job.seed, **run)
    except ValueError as err:
        where = "the tiny bundle's recommended settings (MANIFEST.json)" if origin.get("negative_weight") == "recommended" else "the flags"
        raise JobError(f"{err} (from {where})") from None
    unused = sorted(k for k in recommended if k not in RECOMMENDED_KEYS)
    return config, origin, unused


def _finite(x: float, ok) -> bool:
    return bool(np.isfinite(x) and ok(x))


def check_job(job: Job) -> None:
    """The job's own values are in range (JobError naming the flag otherwise); done before OUT is touched."""
    if job.preset not in PRESETS:
        raise JobError(f"preset {job.preset!r} is not one of {', '.join(PRESETS)}")
    for i, p in enumerate(job.prompts):
        try:
            parse_prompt(p)
        except BlendError as err:
            raise JobError(f"prompt {i + 1}: {err}") from None
    _check_concept_names(job)
    for name in ("stage1_steps", "stage2_steps"):
        v = getattr(job, name)
        if v is not None and v < 0:
            raise JobError(f"--{name.replace('_', '-')} {v}: give a non-negative number of steps")
    for name in ("views", "stage1_views", "stage2_views", "resolution"):
        v = getattr(job, name)
        if v is not None and v < 1:
            raise JobError(f"--{name.replace('_', '-')} {v}: give a positive integer")
    if job.resolution is not None and job.resolution > MAX_RESOLUTION:
        raise JobError(f"--resolution {job.resolution}: at most {MAX_RESOLUTION} pixels a side")
    if job.seed not in SEEDS:
        raise JobError(f"--seed {job.seed}: a seed is a 64-bit signed integer (|seed| < 2**63)")
    if job.checkpoint_every < 0 or job.score_views < 0 or job.evaluator_views < 0:
        raise JobError("--checkpoint-every, --score-views and --evaluator-views must be non-negative")
    if job.picture_size < 16 or job.turntable_frames < 1:
        raise JobError("--picture-size must be at least 16 and --turntable-frames at least 1")
    positive, non_negative = (lambda x: x > 0), (lambda x: x >= 0)
    checks = (("guidance_scale", "--guidance-scale", positive, "a positive number"),
              ("stage1_lr", "--stage1-lr", positive, "a positive number"),
              ("stage2_lr", "--stage2-lr", positive, "a positive number"),
              ("regularizer_weight", "--regularizer-weight", non_negative, "a non-negative number"),
              ("rotation_weight", "--rotation-weight", non_negative, "a non-negative number"),
              ("stage1_shrink_weight", "--stage1-shrink-weight", non_negative, "a non-negative number"),
              ("stage2_shrink_weight", "--stage2-shrink-weight", non_negative, "a non-negative number"),
              ("stage1_anisotropy_weight", "--stage1-anisotropy-weight", non_negative, "a non-negative number"),
              ("stage2_anisotropy_weight", "--stage2-anisotropy-weight", non_negative, "a non-negative number"),
              ("stage1_contact_weight", "--stage1-contact-weight", non_negative, "a non-negative number"),
              ("stage2_contact_weight", "--stage2-contact-weight", non_negative, "a non-negative number"),
              ("stage1_directional_weight", "--stage1-directional-weight", non_negative, "a non-negative number"),
              ("sharing_bias", "--sharing-bias", lambda x: True, "a finite number"),
              ("sharing_locality", "--sharing-locality", positive, "a positive number"),
              ("reference_scale", "--reference-scale", non_negative, "a non-negative number"))
    for attr, flag, ok, what in checks:
        v = getattr(job, attr)
        if v is not None and not _finite(v, ok):
            raise JobError(f"{flag} {v}: give {what}")
    if job.negative_weight is not None and not _finite(job.negative_weight, lambda x: 0.0 <= x <= 1.0):
        raise JobError(f"--negative-weight {job.negative_weight}: give a number in [0, 1]")
    if job.negative_prompt is not None and not isinstance(job.negative_prompt, str):
        raise JobError(f"--negative-prompt {job.negative_prompt!r}: give a text")
    if job.base_prompt is not None and not isinstance(job.base_prompt, str):
        raise JobError(f"--base-prompt {job.base_prompt!r}: give a text")
    if job.stage1_directional_weight and job.mesh is not None and not (job.base_prompt or "").strip():
        raise JobError(_NO_BASE_PROMPT)
    if job.dtype not in DTYPES:
        raise JobError(f"--dtype {job.dtype!r}: choose one of {', '.join(DTYPES)}")
    if job.reference_ratio is not None and not 0.0 <= job.reference_ratio <= 1.0:
        raise JobError(f"--reference-ratio {job.reference_ratio}: give a number in [0, 1]")
    if job.t_range is not None and not (len(job.t_range) == 2 and 0.0 <= job.t_range[0] <= job.t_range[1] <= 1.0):
        raise JobError(f"--t-range {job.t_range}: need 0 <= LO <= HI <= 1")


def _check_concept_names(job: Job) -> None:
    """The ``--concept`` names are valid and distinct, and every ``<name>`` in a prompt has one (JobError)."""
    from ..guidance import ConceptError, check_name, placeholders

    seen: dict[str, str] = {}
    for name, path in job.concepts:
        try:
            check_name(name)
        except ConceptError as err:
            raise JobError(f"--concept {name}={path}: {err}") from None
        if name in seen:
            raise JobError(f"--concept {name}: given twice ({seen[name]} and {path})")
        seen[name] = path
    for i, p in enumerate(job.prompts):
        try:
            names = [n for text in parse_prompt(p).texts for n in placeholders(text)]
        except ConceptError as err:
            raise JobError(f"prompt {i + 1}: {err}") from None
        for n in names:
            if n not in seen:
                raise JobError(f"prompt {i + 1} {p!r} uses <{n}>, but no --concept {n}=FILE is given")


def _load_concepts(job: Job, models) -> tuple[dict[str, Any], dict[str, Any]]:
    """(name -> ``guidance.Concept``, their description for config.json: path, sha256, the file's own name), each
    checked against the models it will be used with: the diffusion prior's T5, the CLIP loss's and the CLIP score's
    CLIP (JobError naming the flag)."""
    from .._io import sha256
    from ..guidance import ConceptError, check_concept, load_concept

    t5 = getattr(models.priors.text_encoder, "t5", models.priors.text_encoder)
    clips = [c for c in (models.priors.clip, models.score_clip) if c is not None]
    concepts, desc = {}, {}
    for name, path in job.concepts:
        try:
            c = check_concept(load_concept(path), text_encoder=t5)
            for clip in clips:
                check_concept(c, clip=clip)
        except ConceptError as err:
            raise JobError(f"--concept {name}={path}: {err}") from None
        concepts[name] = c
        desc[name] = {"path": str(Path(path).resolve()), "sha256": sha256(path), "name_in_file": c.name}
    return concepts, desc


def _devices(spec: int | str | None):
    if spec is None or spec == "all":
        return spec
    import jax

    text = str(spec)
    if not text.isdigit() or int(text) < 1:
        raise JobError(f"--devices {spec!r}: give a positive number of devices or 'all'")
    if int(text) > jax.device_count():
        raise JobError(f"--devices {spec}: only {jax.device_count()} device(s) are available")
    return int(text)


def versions() -> dict[str, Any]:
    """Python, package and device versions of this process."""
    from importlib import metadata

    import jax

    from .. import __version__

    out: dict[str, Any] = {"python": platform.python_version(), "posealign_jax": __version__}
    for pkg in ("jax", "jaxlib", "flax", "optax", "numpy", "scipy", "trimesh", "pillow"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    out["devices"] = [d.device_kind for d in jax.devices()]
    return out


def _poisson_system(mesh, systems: dict | None, fixed: np.ndarray | None = None):
    """The mesh's Poisson system (with ``fixed`` Dirichlet vertices: a region's), reused from ``systems`` (a
    caller-owned dict keyed by the mesh's and the fixed set's bytes) when given.

    Jitted steps treat the host factorisation as static (hashed by identity), so callers that run several jobs on one
    mesh in one process (the tests) pass the same dict to compile each stage once.
    """
    from ..geometry import poisson_system

    V, F = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    if systems is None:
        return poisson_system(V, F, fixed=fixed)
    key = hashlib.sha256(V.tobytes() + F.tobytes() + (b"" if fixed is None else b"fixed" + np.packbits(fixed).tobytes())).hexdigest()
    if key not in systems:
        systems[key] = poisson_system(V, F, fixed=fixed)
    return systems[key]


def _load_region(job: Job, mesh):
    """(the job's ``geometry.Region`` or None, its description for config.json); JobError naming ``--region``."""
    from .._io import sha256
    from ..geometry import REGION_RINGS, RegionError, load_region

    rings = job.region_rings
    if rings is not None and job.region is None:
        raise JobError(f"--region-rings {rings}: applies with --region")
    if rings is not None and not (isinstance(rings, int) and rings >= 0):
        raise JobError(f"--region-rings {rings}: give a non-negative number of vertex rings")
    if job.region is None:
        return None, None
    rings = REGION_RINGS if rings is None else rings
    try:
        region = load_region(job.region, mesh, rings=rings)
    except RegionError as err:
        raise JobError(f"--region {err}") from None
    path = Path(job.region)
    return region, {"path": str(path.resolve()), "sha256": sha256(path), "rings": rings, "free_vertices": region.n_free}


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def run_job(job: Job, out_dir: str | os.PathLike, *, resume: bool = False, overwrite: bool = False, progress: bool = False,
            log: Callable[[str], None] | None = None, command: Sequence[str] | None = None, systems: dict | None = None,
            stop_after: int | None = None, force: bool = False) -> JobResult:
    """Run ``job`` into the folder ``out_dir``: Stage I (if the preset has one), then Stage II, every prompt in one vmap;
    then each prompt's meshes, pictures and metrics (the folder is described in this module's docstring).

    Args:
      job: what to run. out_dir: its folder; an existing non-empty one is refused unless ``resume`` (continue a run of
        the same settings from its checkpoints) or ``overwrite`` (replace a folder a run wrote).
      progress: show progress bars on stderr. log: called with a line for each note to the user (resuming...).
      command: the command line recorded in config.json. systems: a dict in which Poisson systems are kept between
        jobs on one mesh in one process (each stage then compiles once). stop_after: end the job (status "stopped")
        after this many steps of both stages together, as an interruption would. force: skip the up-front memory
        check (``_memory.py``) that refuses a step which cannot fit.

    Returns:
      a :class:`JobResult`; a prompt that stopped on a non-finite value is in ``failures`` (status "failed").

    Raises:
      JobError: bad input (a setting, the mesh, a model, a prompt, the folder), before any optimisation; nothing is
        written unless the folder was claimed. An error or Ctrl-C after config.json says "running" marks it
        "failed" or "interrupted" before it propagates. OUT/.lock is released whatever happens.
    """
    t_start = time.perf_counter()
    check_job(job)
    out = Path(out_dir)
    claim = claim_out(out)
    written: dict[str, Any] = {}
    try:
        return _run_job(job, out, resume=resume, overwrite=overwrite, progress=progress, log=log or (lambda line: None),
                        command=command, systems=systems, stop_after=stop_after, t_start=t_start, written=written,
                        force=force)
    except BaseException as exc:
        if "run_doc" in written:
            _mark_ended(out, written["run_doc"], exc)
        raise
    finally:
        claim.release()


def _mark_ended(out: Path, run_doc: dict[str, Any], exc: BaseException) -> None:
    """Record in OUT/config.json that the run ended early: "interrupted" after Ctrl-C, else "failed" with the error."""
    interrupted = isinstance(exc, KeyboardInterrupt)
    error = "interrupted" if interrupted else (str(exc) if isinstance(exc, JobError) else f"{type(exc).__name__}: {exc}")
    run_doc.update(status="interrupted" if interrupted else "failed", error=error.splitlines()[0] if error else type(exc).__name__,
                   finished=_now())
    try:
        write_json(out / CONFIG, run_doc)
    except OSError:
        pass  # the original error matters more than the status


def _clear(out: Path) -> None:
    """Remove everything in ``out`` but this run's lock."""
    for item in out.iterdir():
        if item.name == LOCK:
            continue
        if item.is_dir() and not item.is_symlink():
            shutil.rmtree(item)
        else:
            item.unlink()


def _check_resolution(config: RunConfig, priors) -> None:
    """JobError when an SDS stage renders at a size the U-Net cannot take (a multiple of its downsampling factor)."""
    from ._stage import _resolution as stage_resolution

    for i, st in ((1, config.stage1), (2, config.stage2)):
        if st is None or st.steps == 0 or not st.uses_diffusion:
            continue
        res, f = stage_resolution(st, priors), int(priors.unet.config.downsampling_factor)
        if res % f:
            flag = "--resolution" if st.resolution is not None else "the bundle's resolution"
            near = sorted({max(f, res // f * f), res // f * f + f})
            raise JobError(f"{flag} {res}: {STAGE_NAMES[i]}'s U-Net takes images whose size is a multiple of {f}, e.g. "
                           + " or ".join(map(str, near)))


def _check_memory(config: RunConfig, priors, emb: PromptEmbeddings, n_faces: int, n_prompts: int, devices) -> None:
    """JobError when a stage's step cannot fit the memory (``_memory.py``: lower bounds, before any compile)."""
    from ._memory import available_memory, check_memory, stage_memory
    from ._stage import _resolution as stage_resolution

    import jax

    n_devices = jax.device_count() if devices == "all" else (devices or 1)
    per_device = -(-n_prompts // n_devices)
    text_shape = None if emb.cond is None else tuple(emb.cond.shape[-2:])
    components = 1 if emb.weights is None else int(emb.weights.shape[1])
    estimates = [stage_memory(st, priors, stage=i, n_faces=n_faces, n_prompts=per_device,
                              resolution=stage_resolution(st, priors), text_shape=text_shape, components=components)
                 for i, st in ((1, config.stage1), (2, config.stage2)) if st is not None and st.steps > 0]
    message = check_memory(estimates, available_memory())
    if message:
        raise JobError(message)


def _check_model_memory(job: Job, need_diffusion: bool, need_clip: bool) -> None:
    """JobError, before any weight is read, when the models' parameters alone (computed from their config files)
    exceed the memory available; a folder whose configs cannot be read is left to the loaders' own errors."""
    from ._memory import available_memory, format_bytes as gib
    from ._plan import abstract_priors

    budget = available_memory()
    if budget is None:
        return
    try:
        _, sizes, _ = abstract_priors(job.model, job.clip, dtype=job.dtype, need_diffusion=need_diffusion, need_clip=need_clip)
    except JobError:
        return
    if sum(sizes.values()) > budget:
        raise JobError(f"the models' {job.dtype} parameters need {gib(sum(sizes.values()))} ("
                       + ", ".join(f"{k} {gib(v)}" for k, v in sizes.items()) + f"), more than the {gib(budget)} "
                       "available: try --dtype float16, or plan the run first with --plan")


def _check_step_plans(config: RunConfig, priors, emb: PromptEmbeddings, mesh, system, devices, log) -> None:
    """JobError when a stage's planned peak (``_plan.py``: every resident model, the step's state, XLA's temporaries
    and outputs for one device's prompts) exceeds the memory available. Costs one extra compile per stage (XLA's
    jit does not reuse an ahead-of-time compile), which is why only runs with real snapshots do it."""
    import jax

    from ._memory import available_memory, format_bytes
    from ._plan import _nbytes, _stage_plan

    budget = available_memory()
    if budget is None:
        return
    n_devices = jax.device_count() if devices == "all" else (devices or 1)
    per_device = emb.take(list(range(-(-emb.n_prompts // n_devices))))
    resident = sum(_nbytes(m.params) for m in (priors.unet, priors.clip) if m is not None)
    for n, st in ((1, config.stage1), (2, config.stage2)):
        if st is None or st.steps == 0:
            continue
        peak = _stage_plan(n, st, mesh, system, priors, per_device, resident, log)["memory"]["peak"]
        if peak > budget:
            raise JobError(f"{STAGE_NAMES[n]}'s step is planned at {format_bytes(peak)}, more than the "
                           f"{format_bytes(budget)} available: see --plan for what to change, or pass --force")


def _run_job(job: Job, out: Path, *, resume: bool, overwrite: bool, progress: bool, log, command, systems, stop_after,
             t_start: float, written: dict[str, Any], force: bool = False) -> JobResult:
    """The job in a claimed OUT; ``written["run_doc"]`` is set once OUT/config.json says "running"."""
    prompts = list(job.prompts)
    mode, previous = inspect_out(out, overwrite=overwrite, resume=resume)
    base = preset(job.preset)
    for what in ("steps", "views", "directional_weight"):
        if base.stage1 is None and getattr(job, f"stage1_{what}") is not None:
            raise JobError(f"--stage1-{what.replace('_', '-')}: preset {job.preset!r} has no Stage I")
    need_diffusion, need_clip = needs(base)
    bundle_root = tiny_priors.bundle_root
    tiny_used = (need_diffusion and bundle_root(job.model) is not None) or (
        need_clip and (job.clip == "tiny" or bundle_root(job.clip) is not None))
    check_prompts(prompts, tiny=tiny_used)
    devices = _devices(job.devices)
    uses_shipped = (need_diffusion and job.model == "tiny") or (
        need_clip and job.clip == "tiny" and (job.model == "tiny" or bundle_root(job.model) is None))
    if uses_shipped and not (bundle_root("tiny") / tiny_priors.MANIFEST).is_file():
        load_tiny_spec("tiny", what="--model" if job.model == "tiny" else "--clip")  # raises the loader's message, early
    if job.dtype != "float32" and tiny_used:
        raise JobError(f"--dtype {job.dtype}: applies to real snapshots; the tiny priors run in float32")
    mesh, mesh_desc = load_source(job.mesh, job.up)
    region, region_desc = _load_region(job, mesh)
    if not force:
        _check_model_memory(job, need_diffusion, need_clip)
    models = load_models(job.model, job.clip, need_diffusion=need_diffusion, need_clip=need_clip, score=job.score_views > 0,
                         dtype=job.dtype)
    recommended = dict(models.tiny.recommended) if models.tiny is not None else {}
    config, origin, unused = resolve_config(job, recommended)
    concepts, concepts_desc = _load_concepts(job, models)
    if config.negative_prompt and need_diffusion and bundle_root(job.model) is not None:
        try:
            tiny_priors.check_prompt(config.negative_prompt)
        except ValueError as err:
            raise JobError(f"--negative-prompt: {err}") from None
    if config.base_prompt and config.stage1 is not None and config.stage1.directional_weight > 0 and tiny_used:
        try:
            tiny_priors.check_prompt(config.base_prompt)
        except ValueError as err:
            raise JobError(f"--base-prompt: {err}") from None
    check_prompt_lengths(prompts, models.priors, config=config, score_clip=models.score_clip, concepts=concepts)
    try:
        emb = embed_prompts(models.priors, prompts, config=config, concepts=concepts)
    except ValueError as err:
        raise JobError(str(err)) from None
    # the prompts are embedded: the text encoder (T5-XXL: 9.5 GB in half precision) is not needed again
    models = dataclasses.replace(models, priors=dataclasses.replace(models.priors, text_encoder=None))
    _check_resolution(config, models.priors)
    if not force:
        _check_memory(config, models.priors, emb, mesh.n_faces, len(prompts), devices)
        real_used = (need_diffusion and bundle_root(job.model) is None) or (
            need_clip and job.clip != "tiny" and bundle_root(job.clip) is None)
        if real_used:  # real snapshots: the whole plan of each step, as --plan computes it
            if systems is None:
                systems = {}  # this job's own: the run below reuses the factorisation
            _check_step_plans(config, models.priors, emb, mesh, _poisson_system(mesh, systems), devices, log)
    slugs = prompt_slugs(prompts)
    settings_doc = {
        "format": FORMAT,
        "preset": job.preset,
        "prompts": list(prompts),
        "seed": job.seed,
        "mesh": {k: v for k, v in mesh_desc.items() if k in ("path", "sha256", "default", "up")},
        "models": {k: models.description[k] for k in ("diffusion", "clip")}
        | ({"dtype": job.dtype} if job.dtype != "float32" else {}),  # float32 runs keep their earlier fingerprint
        "run_config": dataclasses.asdict(config),
    } | ({"region": region_desc} if region is not None else {}) | (  # runs without them keep their fingerprint
        {"concepts": concepts_desc} if concepts else {})
    fingerprint = hashlib.sha256(json.dumps(jsonable(settings_doc), sort_keys=True).encode()).hexdigest()
    if mode == "resume" and previous.get("fingerprint") != fingerprint:
        old = previous.get("settings", {})
        differ = [k for k in settings_doc if jsonable(settings_doc[k]) != old.get(k)] or ["format"]
        raise JobError(f"--resume: {out} was run with other settings ({', '.join(differ)} differ); use the same flags, "
                       "or --overwrite to start again")
    if mode == "replace":
        _clear(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / CHECKPOINTS).mkdir(exist_ok=True)
    run_doc = {
        "tool": TOOL,
        "status": "running",
        "fingerprint": fingerprint,
        "settings": jsonable(settings_doc),
        "prompts": [{"text": p, "slug": s, "index": i} for i, (p, s) in enumerate(zip(prompts, slugs))],
        "mesh": mesh_desc,
        "models": models.description,
        "value_origin": origin,
        "recommended": recommended,
        "recommended_unused": unused,
        "options": {"devices": job.devices, "checkpoint_every": job.checkpoint_every, "picture_size": job.picture_size,
                    "turntable_frames": job.turntable_frames, "score_views": job.score_views,
                    "evaluator_views": job.evaluator_views},
        "command": None if command is None else list(command),
        "resumed": mode == "resume",
        "started": _now(),
        "versions": versions(),
    }
    write_json(out / CONFIG, run_doc)
    written["run_doc"] = run_doc
    from ..geometry import save_mesh

    save_mesh(out / SOURCE, mesh, overwrite=True)
    if mode == "resume":
        log(f"resuming {out} from {out / CHECKPOINTS}")
    elif resume:
        log(f"nothing to resume in {out}: starting the run")

    def stopped() -> JobResult:
        run_doc.update(status="stopped", stopped_after=stop_after)
        write_json(out / CONFIG, run_doc)
        return JobResult(out=out, status="stopped", config=config, metrics=[], failures=[], stopped_after=stop_after)

    system = _poisson_system(mesh, systems, None if region is None else region.fixed)
    V0 = np.broadcast_to(np.asarray(mesh.vertices, np.float64), (len(prompts), mesh.n_vertices, 3)).copy()
    common = dict(seed=config.seed, system=system, out=out, resume=mode == "resume", checkpoint_every=job.checkpoint_every,
                  devices=devices, progress=progress, region=region)
    remaining = stop_after
    everyone = list(range(len(prompts)))
    s1 = None
    if config.stage1 is not None:
        s1 = run_one_stage(1, mesh, models.priors, emb, everyone, V0, config=config.stage1, stop_after=remaining, **common)
        if s1.stopped:
            return stopped()
        remaining = None if remaining is None else remaining - config.stage1.steps
    init = V0 if s1 is None else s1.vertices
    survivors = everyone if s1 is None else [i for i in everyone if s1.failures[i] is None]
    if remaining is not None and remaining <= 0 < config.stage2.steps:
        return stopped()
    s2 = run_one_stage(2, mesh, models.priors, emb, survivors, init, config=config.stage2, stop_after=remaining, **common)
    if s2.stopped:
        return stopped()
    finals = s2.vertices

    failures = []
    for i in everyone:
        for n, st in ((1, s1), (2, s2)):
            if st is not None and st.failures[i] is not None:
                failures.append(f"{STAGE_NAMES[n]}: {st.failures[i]}; its last good mesh is in {out / slugs[i] / 'mesh.obj'}")
    tiny = models.tiny
    metric_rows = _metrics.compute_metrics(
        np.asarray(mesh.vertices), list(finals), np.asarray(mesh.faces), prompts, clip=models.score_clip,
        evaluator=None if tiny is None else tiny.evaluator, clip_views=job.score_views, evaluator_views=job.evaluator_views,
        text_features=blended_clip_text(emb), concepts=concepts,
    )
    metrics, prompt_docs = [], []
    for i, (p, slug) in enumerate(zip(prompts, slugs)):
        stage_fail = [f"{STAGE_NAMES[n]}: {st.failures[i]}" for n, st in ((1, s1), (2, s2)) if st is not None and st.failures[i]]
        metrics.append({
            "prompt": p, "slug": slug, **{k: v for k, v in metric_rows[i].items() if k != "prompt"},
            "steps_run": {"stage1": None if s1 is None else s1.steps[i], "stage2": s2.steps[i]},
            "steps_planned": {"stage1": None if config.stage1 is None else config.stage1.steps, "stage2": config.stage2.steps},
            "wall_time_s": {"stage1": None if s1 is None else s1.wall_time, "stage2": s2.wall_time,
                            "note": f"stage times are shared by the {len(prompts)} prompts of one vmapped run"
                                    + ("; this invocation only (resumed)" if mode == "resume" else "")},
            "failures": stage_fail,
            "failed": bool(stage_fail),
        } | _concepts_used(p, concepts_desc))
        prompt_docs.append({
            "tool": TOOL, "prompt": p, "slug": slug, "index": i, "run_config": "../config.json",
            "keys": {f"stage{n}": f"fold_in(fold_in(PRNGKey({config.seed}), {n}), {i})" for n in (1, 2)},
            "settings": run_doc["settings"], "models": models.description,
        })
    write_outputs(out, mesh, prompts, slugs, s1, s2, finals, metrics=metrics, prompt_docs=prompt_docs,
                  picture_size=job.picture_size, turntable_frames=job.turntable_frames)
    status = "failed" if failures else "done"
    run_doc.update(status=status, failures=failures, finished=_now(), wall_time_s=time.perf_counter() - t_start)
    write_json(out / CONFIG, run_doc)
    try:  # the page of the finished folder; the run's work is done, so a report that cannot be written only warns
        write_report(out)
    except Exception as err:
        warnings.warn(f"{out / REPORT}: the report page could not be written ({type(err).__name__}: {err}); the run's "
                      "outputs are complete; pipeline.write_report(OUT) writes it again", ReportWarning, stacklevel=2)
    return JobResult(out=out, status=status, config=config, metrics=metrics, failures=failures, vertices=np.asarray(finals))


def _concepts_used(prompt: str, concepts_desc: dict[str, Any]) -> dict[str, Any]:
    """``{"concepts": {name: sha256}}`` of the concept files a prompt reads, or {} (metrics.json)."""
    from ..guidance import placeholders

    names = dict.fromkeys(n for text in parse_prompt(prompt).texts for n in placeholders(text))
    return {"concepts": {n: concepts_desc[n]["sha256"] for n in names}} if names else {}


# --- the stages --------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class StageOutcome:
    """One stage for every prompt of the run (prompts that did not enter it keep their input)."""

    vertices: np.ndarray  # (P, V, 3) normalised-frame mesh of each prompt after the stage
    history: list  # per prompt: (S, 3) per-step losses, or None when it did not run this stage
    steps: list[int]  # per prompt: steps applied
    failures: list  # per prompt: the failure message, or None
    wall_time: float
    stopped: bool = False


def run_one_stage(n: int, mesh, priors, emb: PromptEmbeddings, active: list[int], init: np.ndarray, *, config, seed: int,
                  system, out: Path, resume: bool, stop_after: int | None, checkpoint_every: int, devices,
                  progress: bool, region=None) -> StageOutcome:
    """Run stage ``n`` for the ``active`` prompts (one vmap), with a progress bar and checkpoints in OUT/checkpoints."""
    from tqdm import tqdm

    from ._run import stage_key
    from ._stage import initial_state, load_state, prompt_keys, run_stage, save_state

    P = emb.n_prompts
    outcome = StageOutcome(vertices=init.copy(), history=[None] * P, steps=[0] * P, failures=[None] * P, wall_time=0.0)
    if not active or config.steps == 0:
        return outcome  # zero steps: every mesh is its input, exactly
    ckpt = out / CHECKPOINTS / f"stage{n}.npz"
    idx = np.asarray(active)
    keys = prompt_keys(stage_key(seed, n), P)[idx]
    bar = tqdm(total=config.steps, desc=f"{STAGE_NAMES[n]}, {len(active)} prompt(s)", unit="step", disable=not progress,
               file=sys.stderr, dynamic_ncols=True)

    def on_step(step: int, losses: np.ndarray) -> None:
        bar.update(step - bar.n)
        bar.set_postfix_str("loss " + " ".join(f"{x:.4g}" for x in losses))

    sub = emb.take(active)
    state = None
    if resume and ckpt.is_file():
        like = initial_state(mesh, sub, config=config, key=keys, init_vertices=init[idx], system=system)
        try:
            state = load_state(ckpt, like=like)
        except ValueError as err:  # a corrupt (e.g. truncated) file or one of another state's layout
            why = str(err).removeprefix(f"{ckpt}: ")
            raise JobError(f"--resume: cannot continue from {ckpt}: {why}; use --overwrite to start again") from None
    try:
        result = run_stage(
            mesh, priors, sub, config=config, key=keys, init_vertices=init[idx], system=system, state=state,
            stop_after=stop_after, checkpoint_every=checkpoint_every, on_checkpoint=lambda s: save_state(ckpt, s),
            on_step=on_step, devices=devices, region=region,
        )
    finally:
        bar.close()
    lines = iter(result.failures)
    messages = {i: (next(lines) if s >= 0 else None) for i, s in zip(active, result.failed_step.tolist())}
    for j, i in enumerate(active):
        outcome.vertices[i] = result.vertices[j]
        outcome.history[i] = result.history[j]
        outcome.steps[i] = int(result.state.step[j])
        outcome.failures[i] = messages.get(i)
    outcome.wall_time = result.wall_time
    failed = result.failed_step >= 0
    outcome.stopped = stop_after is not None and stop_after < config.steps and not failed.all()
    return outcome


# --- outputs -----------------------------------------------------------------------------------------------------------


def write_outputs(out: Path, mesh, prompts: Sequence[str], slugs: Sequence[str], s1: StageOutcome | None, s2: StageOutcome,
                  finals: np.ndarray, *, metrics: list[dict[str, Any]], prompt_docs: list[dict[str, Any]], picture_size: int,
                  turntable_frames: int) -> None:
    """Every prompt's folder: meshes, pictures, metrics.json and config.json."""
    from ..geometry import save_mesh
    from ._outputs import grid_views, loss_plot, picture_radius, picture_settings, render_grid, turntable_gif
    from ._stage import HISTORY_COLUMNS

    V0, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    shown = [V0, *finals] + ([] if s1 is None else list(s1.vertices))
    radius = picture_radius(*shown)
    pic = dict(radius=radius, size=picture_size)
    pic["settings"] = picture_settings(shown, F, frames=turntable_frames, **pic)
    source_views = grid_views(V0, F, **pic)
    for i, (prompt, slug) in enumerate(zip(prompts, slugs)):
        folder = out / slug
        folder.mkdir(parents=True, exist_ok=True)
        save_mesh(folder / "mesh.obj", mesh, finals[i], overwrite=True)
        rows = [("source", source_views)]
        if s1 is not None:
            save_mesh(folder / "stage1.obj", mesh, s1.vertices[i], overwrite=True)
            rows.append(("Stage I", grid_views(s1.vertices[i], F, **pic)))
        rows.append(("final", grid_views(finals[i], F, **pic)))
        render_grid(rows, title=f"{prompt!r}").save(folder / "renders.png")
        turntable_gif(folder / "turntable.gif", finals[i], F, frames=turntable_frames, **pic)
        stages = ([] if s1 is None else [(1, s1)]) + [(2, s2)]
        panels = [(STAGE_NAMES[n], st.history[i], None if st.failures[i] is None else f"non-finite at step {st.steps[i]}: stopped")
                  for n, st in stages]
        loss_plot(folder / "loss.png", panels, columns=HISTORY_COLUMNS, title=f"losses: {prompt!r}")
        write_json(folder / "metrics.json", metrics[i])
        write_json(folder / CONFIG, prompt_docs[i])
