"""``python -m posealign_jax.run``: deform a mesh toward text prompts with PoseAlign (Stage I, then Stage II).

Examples::

    python -m posealign_jax.run                 # the embedded default job (below), tiny priors, CPU
    python -m posealign_jax.run --mesh cow.obj --prompt "a giraffe" --prompt "a pig" \\
        --model IF-I-XL-v1.0/ --clip clip-vit-base-patch32/ --out runs/cow

The embedded default job: a **sitting teddy bear** of the tiny world (the first held-out individual,
``world.HELD_OUT.seed_start``, about 2,500 faces) deformed toward "a giraffe", "a horse" and "a pig" with the tiny
priors and the ``posealign`` preset — a pose the priors are biased against (their training data shows giraffes and
horses only standing). All prompts run in one ``jax.vmap`` (``pipeline.run_stage``).

Settings are resolved in this order: the preset (the paper's values, ``pipeline.PRESETS``), then the tiny bundle's
``recommended`` run settings (``resolution``, ``stage{1,2}_steps``, ``stage{1,2}_views``, ``guidance_scale``) when the
tiny priors are used, then the flags. Output folder::

    OUT/config.json                  resolved settings, prompts, seed, models, versions (this tool's marker)
    OUT/source.obj                   the source as loaded (the layout every mesh.obj has)
    OUT/checkpoints/stage{1,2}.npz   optimisation states (``--resume`` continues from them)
    OUT/<prompt slug>/mesh.obj       the final mesh: the source's faces and UVs, in its original frame
                      stage1.obj     the mesh after Stage I (presets with a Stage I)
                      renders.png    source | Stage I | final from four fixed views
                      turntable.gif  the final mesh turning about the vertical axis
                      loss.png       per-step losses of both stages
                      metrics.json   metrics vs the source (as ``python -m posealign_jax.evaluate``), steps, wall time, failures
                      config.json    the prompt, its index and keys, and the resolved settings

An existing non-empty OUT is never reused silently: ``--resume`` continues a run of the same settings,
``--overwrite`` replaces a folder this tool wrote, anything else is refused. A run holds OUT/.lock while it runs; a
second run into the same OUT is refused (naming the first one's pid), a lock left by a dead process is taken over.
config.json's ``status`` is ``running``, then ``done``, ``failed`` (a non-finite stop or an error), ``stopped``
(``--stop-after``) or ``interrupted`` (Ctrl-C). Exit status: 0 when done; 2 for bad
input (one line on stderr) or when a prompt stopped on a non-finite value (its last good mesh is written).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import platform
import re
import shutil
import socket
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .evaluate import USAGE_ERROR, UsageError, bundle_root, compute_metrics, format_table, jsonable, load_clip_spec, load_tiny, write_json

TOOL = "posealign_jax.run"
FORMAT = 1
DEFAULT_PROMPTS = ("a giraffe", "a horse", "a pig")
DEFAULT_SPECIES, DEFAULT_POSE, DEFAULT_FACES = "teddy_bear", "sitting", 2500
DEFAULT_OUT = Path("runs") / "default"
CONFIG, SOURCE, CHECKPOINTS = "config.json", "source.obj", "checkpoints"
#: OUT/LOCK: created with O_CREAT | O_EXCL for the run's lifetime (holding "PID HOST"), so two runs never share an OUT.
LOCK = ".lock"
RECOMMENDED_KEYS = ("resolution", "stage1_steps", "stage1_views", "stage2_steps", "stage2_views", "guidance_scale",
                    "t_range", "reference_ratio", "sharing_log_bias", "stage2_learning_rate", "regularizer_weight",
                    "rotation_weight")
STAGE_NAMES = {1: "Stage I", 2: "Stage II"}
INTERRUPTED = 130


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse would print the usage block and exit itself
        raise UsageError(message)


def _parser() -> argparse.ArgumentParser:
    from .pipeline import PRESETS

    p = _Parser(
        prog="python -m posealign_jax.run",
        description="Deform a mesh toward text prompts with PoseAlign: Stage I (Laplacian coordinates, CLIP loss) then "
        "Stage II (Jacobians, pose-aligned SDS), every prompt in one vmapped run. Without arguments: the embedded default "
        "job, a sitting teddy bear of the tiny world deformed toward 'a giraffe', 'a horse' and 'a pig' with the tiny priors.",
        epilog="Settings: the preset's (the paper's) values, replaced by the tiny bundle's recommended run settings when the "
        "tiny priors are used, replaced by flags. Writes OUT/config.json, OUT/source.obj, OUT/checkpoints/ and per prompt "
        "OUT/<slug>/{mesh.obj, stage1.obj, renders.png, turntable.gif, loss.png, metrics.json, config.json}. "
        "Exit status 0 when done, 2 on bad input or when a prompt stopped on a non-finite value.",
    )
    p.add_argument("--mesh", type=Path, default=None, metavar="PATH",
                   help="source mesh (OBJ, PLY, OFF, STL, GLB) (default: the embedded sitting teddy bear, ~2,500 faces)")
    p.add_argument("--prompt", dest="prompts", action="append", default=[], metavar="TEXT",
                   help="a target prompt; repeatable (default: " + ", ".join(repr(t) for t in DEFAULT_PROMPTS) + ")")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="DIR", help=f"output folder (default: {DEFAULT_OUT})")
    p.add_argument("--preset", choices=PRESETS, default="posealign", metavar="NAME",
                   help="posealign (default), or a baseline/ablation: " + ", ".join(PRESETS[1:]))
    p.add_argument("--model", default="tiny", metavar="tiny|DIR",
                   help="diffusion prior: 'tiny' (the shipped tiny priors), a tiny bundle folder, or a local diffusers "
                   "DeepFloyd-IF pipeline root (unet/, scheduler/, text_encoder/, tokenizer/) (default: tiny)")
    p.add_argument("--clip", default="tiny", metavar="tiny|DIR",
                   help="CLIP of the Stage I loss: 'tiny' (the tiny bundle's: --model's when it is one, else the shipped "
                   "one), a tiny bundle folder, or a transformers CLIP snapshot folder (default: tiny)")
    p.add_argument("--stage1-steps", type=int, default=None, metavar="N",
                   help="Stage I steps (default: the tiny bundle's recommendation, else the paper's 200)")
    p.add_argument("--stage2-steps", type=int, default=None, metavar="N",
                   help="Stage II steps (default: the tiny bundle's recommendation, else the paper's 800)")
    p.add_argument("--views", type=int, default=None, metavar="N",
                   help="cameras per step in both stages (default: the tiny bundle's recommendation, else 8)")
    p.add_argument("--resolution", type=int, default=None, metavar="PX",
                   help="render size of both stages (default: the tiny bundle's recommendation, else each model's input size)")
    p.add_argument("--guidance-scale", type=float, default=None, metavar="S",
                   help="classifier-free guidance scale of the SDS stages (default: the tiny bundle's recommendation, else 100)")
    p.add_argument("--t-range", type=_t_range, default=None, metavar="LO,HI",
                   help="SDS timesteps as fractions of T, drawn uniformly in [LO, HI] (default: the tiny bundle's "
                   "recommendation, else 0.02,0.98)")
    p.add_argument("--reference-ratio", type=float, default=None, metavar="R",
                   help="pose-aligned SDS: the reference branch is noised to floor(R * t) (default: the tiny bundle's "
                   "recommendation, else the paper's 0.5)")
    p.add_argument("--sharing-bias", type=float, default=None, metavar="B",
                   help="pose-aligned SDS: added to the target's attention scores on the reference's keys; > 0 weights the "
                   "reference (the source's pose) more (default: the tiny bundle's recommendation, else 0)")
    p.add_argument("--stage2-lr", type=float, default=None, metavar="LR",
                   help="Stage II's Adam learning rate (default: the tiny bundle's recommendation, else the paper's 2.5e-3)")
    p.add_argument("--regularizer-weight", type=float, default=None, metavar="W",
                   help="weight of Stage II's Jacobian regulariser (default: the tiny bundle's recommendation, else the "
                   "preset's: 1e3 for posealign)")
    p.add_argument("--rotation-weight", type=float, default=None, metavar="W",
                   help="weight of Stage II's rotation regulariser, W * mean |skew(J)|^2 over faces: it resists parts "
                   "turning away from the source's orientation and leaves stretch free (default: the tiny bundle's "
                   "recommendation, else 0 = off)")
    p.add_argument("--seed", type=int, default=0, help="run seed: prompt i of stage n uses fold_in(fold_in(PRNGKey(seed), n), i) (default: 0)")
    p.add_argument("--up", default=None, metavar="AXIS",
                   help="the --mesh file's up axis (x, y, z, -x, -y, -z), re-oriented to +y (default: y)")
    p.add_argument("--devices", default=None, metavar="N|all",
                   help="shard the prompts over N devices, or all (default: one device)")
    p.add_argument("--checkpoint-every", type=int, default=25, metavar="N",
                   help="write OUT/checkpoints every N steps and at the end of each stage (default: 25)")
    p.add_argument("--resume", action="store_true", help="continue the run in OUT (same settings) from its last checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it is a run folder written by this tool")
    p.add_argument("--picture-size", type=int, default=192, metavar="PX", help="pixels per view in renders.png and turntable.gif (default: 192)")
    p.add_argument("--turntable-frames", type=int, default=16, metavar="N", help="frames of turntable.gif (default: 16)")
    p.add_argument("--score-views", type=int, default=180, metavar="N",
                   help="azimuths of the CLIP score in metrics.json, with the preset's CLIP or, for presets without one, the "
                   "tiny bundle's CLIP (or a given --clip folder); 0 skips it (default: 180)")
    p.add_argument("--evaluator-views", type=int, default=16, metavar="N",
                   help="views judged by the tiny evaluator in metrics.json; 0 skips it (default: 16)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)  # testing: interrupt after N steps in all
    return p


# --- small helpers -----------------------------------------------------------------------------------------------------


def _t_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give two fractions LO,HI, e.g. 0.02,0.98") from None
    if not 0.0 <= lo <= hi <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r}: need 0 <= LO <= HI <= 1")
    return lo, hi


def slugify(text: str) -> str:
    """A folder name for a prompt: lower case, runs of other characters as ``_``, at most 60 characters."""
    slug = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:60].strip("_")
    return slug or "prompt"


def prompt_slugs(prompts: Sequence[str]) -> list[str]:
    """One distinct slug per prompt (repeats get ``_2``, ``_3``; the checkpoints folder's name is avoided)."""
    out: list[str] = []
    for p in prompts:
        base = slugify(p)
        base = base + "_prompt" if base == CHECKPOINTS else base
        slug, k = base, 2
        while slug in out:
            slug, k = f"{base}_{k}", k + 1
        out.append(slug)
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def versions() -> dict[str, Any]:
    """Python, package and device versions of this process."""
    from importlib import metadata

    import jax

    from . import __version__

    out: dict[str, Any] = {"python": platform.python_version(), "posealign_jax": __version__}
    for pkg in ("jax", "jaxlib", "flax", "optax", "numpy", "scipy", "trimesh", "pillow"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    out["devices"] = [d.device_kind for d in jax.devices()]
    return out


def _check_flags(args) -> None:
    for name in ("stage1_steps", "stage2_steps", "stop_after"):
        v = getattr(args, name)
        if v is not None and v < 0:
            raise UsageError(f"--{name.replace('_', '-')} {v}: give a non-negative number of steps")
    for name in ("views", "resolution"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise UsageError(f"--{name} {v}: give a positive integer")
    if args.checkpoint_every < 0 or args.score_views < 0 or args.evaluator_views < 0:
        raise UsageError("--checkpoint-every, --score-views and --evaluator-views must be non-negative")
    if args.picture_size < 16 or args.turntable_frames < 1:
        raise UsageError("--picture-size must be at least 16 and --turntable-frames at least 1")
    if args.guidance_scale is not None and not (np.isfinite(args.guidance_scale) and args.guidance_scale > 0):
        raise UsageError(f"--guidance-scale {args.guidance_scale}: give a positive number")
    if args.stage2_lr is not None and not (np.isfinite(args.stage2_lr) and args.stage2_lr > 0):
        raise UsageError(f"--stage2-lr {args.stage2_lr}: give a positive number")
    if args.regularizer_weight is not None and not (np.isfinite(args.regularizer_weight) and args.regularizer_weight >= 0):
        raise UsageError(f"--regularizer-weight {args.regularizer_weight}: give a non-negative number")
    if args.rotation_weight is not None and not (np.isfinite(args.rotation_weight) and args.rotation_weight >= 0):
        raise UsageError(f"--rotation-weight {args.rotation_weight}: give a non-negative number")
    if args.sharing_bias is not None and not np.isfinite(args.sharing_bias):
        raise UsageError(f"--sharing-bias {args.sharing_bias}: give a finite number")
    if args.reference_ratio is not None and not 0.0 <= args.reference_ratio <= 1.0:
        raise UsageError(f"--reference-ratio {args.reference_ratio}: give a number in [0, 1]")


def _devices(spec: str | None):
    if spec is None:
        return None
    import jax

    if spec == "all":
        return "all"
    if not spec.isdigit() or int(spec) < 1:
        raise UsageError(f"--devices {spec!r}: give a positive number of devices or 'all'")
    if int(spec) > jax.device_count():
        raise UsageError(f"--devices {spec}: only {jax.device_count()} device(s) are available")
    return int(spec)


# --- the output folder -------------------------------------------------------------------------------------------------


def _read_marker(out: Path) -> dict[str, Any] | None:
    """The config.json this tool wrote into ``out``, or None."""
    try:
        cfg = json.loads((out / CONFIG).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return cfg if isinstance(cfg, dict) and cfg.get("tool") == TOOL else None


@dataclasses.dataclass
class Claim:
    """This run's hold on OUT: its lock file, what it holds, and the folders the claim created (deepest first)."""

    lock: Path
    owner: str
    created: list[Path]

    def release(self) -> None:
        """Remove the lock (if it is still ours), then the created folders that are still empty."""
        try:
            if self.lock.read_text(encoding="utf-8") == self.owner:
                self.lock.unlink()
        except OSError:
            pass
        for folder in self.created:
            try:
                folder.rmdir()
            except OSError:
                break  # not empty: the run wrote into it


def _lock_holder(lock: Path) -> tuple[int | None, str | None, bool]:
    """(pid, host, alive) of an existing lock file; unreadable or half-written locks count as alive."""
    try:
        pid_text, host = lock.read_text(encoding="utf-8").split()
        pid = int(pid_text)
    except (OSError, ValueError):
        return None, None, True
    if host != socket.gethostname() or pid == os.getpid():
        return pid, host, True  # another machine's process cannot be checked; this process is alive
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return pid, host, False
    except OSError:  # e.g. PermissionError: it exists under another user
        pass
    return pid, host, True


def claim_out(out: Path) -> Claim:
    """Create ``out`` (and missing parents) and claim it with OUT/.lock; UsageError if it cannot be created or written,
    or if another live run holds it. Done before any model loads, so a bad --out fails at once."""
    missing, p = [], out
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    if not p.is_dir():
        where = "exists and is not a folder" if p == out else f"cannot be created: {p} is a file, not a folder"
        raise UsageError(f"--out {out} {where}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"--out {out} cannot be created ({err.strerror or err})") from None
    claim = Claim(lock=out / LOCK, owner=f"{os.getpid()} {socket.gethostname()}", created=missing)
    for _ in range(2):
        try:
            fd = os.open(claim.lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            pid, host, alive = _lock_holder(claim.lock)
            if alive:
                where = "" if host in (None, socket.gethostname()) else f" on {host}"
                who = "another run" if pid is None else f"another run (pid {pid}{where})"
                raise UsageError(f"--out {out} is in use by {who}: wait for it to end or choose another --out "
                                 f"(if that run is gone, remove {claim.lock})") from None
            try:  # a stale lock of a dead process: take it over
                claim.lock.unlink()
            except FileNotFoundError:
                pass
            continue
        except OSError as err:
            claim.release()
            raise UsageError(f"--out {out} cannot be written ({err.strerror or err})") from None
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(claim.owner)
        except BaseException:  # e.g. Ctrl-C here: leave no half-written lock that would look held
            claim.lock.unlink(missing_ok=True)
            claim.release()
            raise
        return claim
    raise UsageError(f"--out {out} is in use by another run (its lock {claim.lock} keeps coming back)")


def inspect_out(out: Path, *, overwrite: bool, resume: bool) -> tuple[str, dict[str, Any] | None]:
    """What to do with ``out``: ``"new"``, ``"resume"`` or ``"replace"`` (and its previous config); UsageError otherwise."""
    if overwrite and resume:
        raise UsageError("--overwrite and --resume contradict each other: give one of them")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder")
    if not out.exists() or not any(p.name != LOCK for p in out.iterdir()):  # our own lock is no content
        return "new", None
    previous = _read_marker(out)
    if resume:
        if previous is None:
            raise UsageError(f"--resume: {out} is not a run folder of {TOOL} (no {CONFIG} with its marker)")
        return "resume", previous
    if overwrite:
        if previous is None:
            raise UsageError(f"--overwrite: {out} was not created by {TOOL} (no {CONFIG} with its marker); refusing to "
                             "replace it: remove it yourself or choose another --out")
        own = {CONFIG, SOURCE, CHECKPOINTS, LOCK, *(p.get("slug") for p in previous.get("prompts", []))}
        foreign = sorted(p.name for p in out.iterdir() if p.name not in own)
        if foreign:
            raise UsageError(f"--overwrite: {out} holds files {TOOL} did not write ({', '.join(foreign[:5])}); refusing to replace it")
        return "replace", previous
    raise UsageError(f"--out {out} already exists and is not empty; pass --overwrite to replace a run of this tool, or "
                     "--resume to continue it")


# --- inputs ------------------------------------------------------------------------------------------------------------


def load_source(mesh_path: Path | None, up: str | None):
    """(Mesh, description) of the source: the file, or the embedded default creature."""
    from .geometry import MeshError, load_mesh

    if mesh_path is None:
        if up is not None:
            raise UsageError("--up applies to a --mesh file; the default creature is already y-up")
        from .priors import world

        seed = world.HELD_OUT.seed_start
        mesh = world.make_creature(DEFAULT_SPECIES, DEFAULT_POSE, seed=seed, target_faces=DEFAULT_FACES)
        desc = {"path": None, "default": {"species": DEFAULT_SPECIES, "pose": DEFAULT_POSE, "seed": seed, "target_faces": DEFAULT_FACES}}
    else:
        try:
            mesh = load_mesh(mesh_path, up=up)
        except MeshError as err:
            raise UsageError(str(err)) from None
        desc = {"path": str(mesh_path.resolve()), "sha256": _sha256(mesh_path)}
    return mesh, {**desc, "up": up, "n_vertices": mesh.n_vertices, "n_faces": mesh.n_faces}


def _needs(config) -> tuple[bool, bool]:
    stages = [s for s in (config.stage1, config.stage2) if s is not None]
    return any(s.uses_diffusion for s in stages), any(s.guidance == "clip" for s in stages)


def check_prompts(prompts: Sequence[str], *, tiny: bool) -> None:
    """Non-empty prompts; with the tiny priors, each must name one species of their world (the error lists them)."""
    if not prompts:
        raise UsageError("give at least one --prompt")
    for i, p in enumerate(prompts):
        if not p.strip():
            raise UsageError(f"prompt {i + 1} is empty: give a text such as 'a giraffe'")
    if tiny:
        from . import priors

        for p in prompts:
            try:
                priors.check_prompt(p)
            except ValueError as err:
                raise UsageError(str(err)) from None


def _t5_token_count(tokenizer, text: str) -> int:
    """Tokens the T5 would read of ``text`` untruncated: its pieces and ``</s>``."""
    # a piece is at least one byte or a word's "▁" marker: 2 per byte is more than enough room
    _, mask = tokenizer([text], max_length=2 * len(text.encode("utf-8")) + 2)
    return int(mask.sum())


def _clip_token_count(tokenizer, text: str) -> int:
    """Tokens CLIP would read of ``text`` untruncated: bos, its BPE tokens, eos (the tokenizer truncates silently)."""
    from tokenizers import Tokenizer

    backend = Tokenizer.from_str(tokenizer._backend.to_str())
    backend.no_truncation()
    backend.no_padding()
    return len(backend.encode(text).ids)


def check_prompt_lengths(prompts: Sequence[str], priors, *, config, score_clip=None) -> None:
    """Every prompt fits the context of each text encoder that reads it (UsageError saying how many tokens it has and
    which encoder's limit it passes): the diffusion model's T5 reads the prompt with ``config.prompt_suffix``, CLIP (of
    the loss and of the CLIP score) the prompt itself. A longer prompt would be cut off silently, e.g. before its species."""
    stages = [s for s in (config.stage1, config.stage2) if s is not None]
    readers = []  # (name, text suffix, token counter, limit)
    if any(s.uses_diffusion for s in stages):
        encoder = getattr(priors.text_encoder, "t5", priors.text_encoder)  # the tiny priors wrap their T5
        tok = getattr(encoder, "tokenizer", None)
        if tok is not None:
            readers.append(("the diffusion model's T5 text encoder", config.prompt_suffix, lambda t, k=tok: _t5_token_count(k, t),
                            int(tok.max_length)))
    clip_toks = []
    for clip in (priors.clip if any(s.guidance == "clip" for s in stages) else None, score_clip):
        tok = None if clip is None else clip.tokenizer
        if tok is not None and tok not in clip_toks:
            clip_toks.append(tok)
    for tok in clip_toks:
        readers.append(("the CLIP text encoder", "", lambda t, k=tok: _clip_token_count(k, t), int(tok.max_length)))
    for i, p in enumerate(prompts):
        over = []
        for name, suffix, count, limit in readers:
            n = count(p + suffix)
            if n > limit:
                with_suffix = f" with the suffix {suffix!r}" if suffix else ""
                over.append(f"{n} tokens{with_suffix} for {name}, which reads at most {limit}")
        if over:
            raise UsageError(f"prompt {i + 1} {p!r} is too long: " + "; ".join(over) + " (the rest would never be seen); "
                             "shorten it")


@dataclasses.dataclass(frozen=True)
class Models:
    """The run's ``pipeline.Priors``, the tiny bundle in use (evaluator, recommendations) and how to find them again."""

    priors: Any
    tiny: Any
    description: dict[str, Any]
    score_clip: Any = None  # the CLIP of the metrics' CLIP score (the preset's, or one loaded only to score)


def load_models(model: str, clip: str, *, need_diffusion: bool, need_clip: bool, score: bool = False) -> Models:
    """Load the models a preset needs from 'tiny', tiny bundle folders or local snapshots (UsageError on failure).

    ``score``: also load a CLIP for the CLIP score when the preset optimises without one — the tiny bundle's own CLIP
    when ``--model`` is a tiny bundle and ``--clip`` is left at 'tiny', or an explicitly given ``--clip`` folder.
    """
    from .pipeline import Priors, load_priors

    bundles: dict[str, Any] = {}

    def bundle(spec: str, what: str):
        if spec not in bundles:
            bundles[spec] = load_tiny(spec, what=what, prog="run")
        return bundles[spec]

    model_root = bundle_root(model)
    model_bundle = None if model_root is None else (model if model == "tiny" else str(model_root))
    diffusion = Priors()
    tiny = None
    if need_diffusion:
        if model_bundle is not None:
            tiny = bundle(model_bundle, "--model")
            diffusion = tiny.as_priors()
        else:
            try:
                diffusion = load_priors(diffusion=model)
            except (FileNotFoundError, ValueError, OSError) as err:
                raise UsageError(f"--model {model}: {err}") from None
    clip_model, clip_path = None, None
    if need_clip:
        clip_bundle = (model_bundle or "tiny") if clip == "tiny" else (str(bundle_root(clip)) if bundle_root(clip) else None)
        if clip_bundle is not None:
            b = bundle(clip_bundle, "--clip")
            clip_model, clip_path, tiny = b.clip, str(b.path), tiny or b
        else:
            clip_model, clip_path = load_clip_spec(clip, prog="run"), str(Path(clip).resolve())
    score_clip, score_path = clip_model, clip_path
    if score and not need_clip and (model_bundle is not None or clip != "tiny"):
        if clip == "tiny" or bundle_root(clip) is not None:
            b = bundle(model_bundle if clip == "tiny" else str(bundle_root(clip)), "--clip")
            score_clip, score_path = b.clip, str(b.path)
        else:
            score_clip, score_path = load_clip_spec(clip, prog="run"), str(Path(clip).resolve())
    priors = Priors(unet=diffusion.unet, schedule=diffusion.schedule, clip=clip_model, text_encoder=diffusion.text_encoder,
                    resolution=diffusion.resolution)
    desc = {
        "model_spec": model,
        "clip_spec_given": clip,
        "diffusion": None if not need_diffusion else (str(tiny.path) if model_bundle is not None else str(Path(model).resolve())),
        "clip": clip_path,
        "clip_spec": clip_path or "none",
        "tiny_bundle": None if tiny is None else str(tiny.path),
        "tiny_status": None if tiny is None else tiny.manifest.get("status"),
        "evaluator_spec": "none" if tiny is None else str(tiny.path),
        "score_clip": score_path,
    }
    return Models(priors=priors, tiny=tiny, description=desc, score_clip=score_clip)


def resolve_config(preset: str, args, recommended: dict[str, Any]):
    """(RunConfig, where each value came from, unused recommendations): preset < tiny recommendations < flags."""
    from . import pipeline as pl

    base = pl.preset(preset)
    origin: dict[str, str] = {}

    def pick(flag, key: str, default, name: str):
        if flag is not None:
            origin[name] = "flag"
            return flag
        if recommended.get(key) is not None:
            origin[name] = "recommended"
            return recommended[key]
        origin[name] = "preset"
        return default

    stages = {}
    for n in (1, 2):
        st = getattr(base, f"stage{n}")
        if st is None:
            if getattr(args, f"stage{n}_steps") is not None:
                raise UsageError(f"--stage{n}-steps: preset {preset!r} has no {STAGE_NAMES[n]}")
            continue
        changes = {
            "steps": pick(getattr(args, f"stage{n}_steps"), f"stage{n}_steps", st.steps, f"stage{n}.steps"),
            "views": pick(args.views, f"stage{n}_views", st.views, f"stage{n}.views"),
            "resolution": pick(args.resolution, "resolution", st.resolution, f"stage{n}.resolution"),
        }
        if st.uses_diffusion:
            changes["guidance_scale"] = pick(args.guidance_scale, "guidance_scale", st.guidance_scale, f"stage{n}.guidance_scale")
            t_range = pick(args.t_range, "t_range", st.t_range, f"stage{n}.t_range")
            changes["t_range"] = tuple(float(x) for x in t_range)
            changes["reference_ratio"] = pick(args.reference_ratio, "reference_ratio", st.reference_ratio, f"stage{n}.reference_ratio")
            bias = pick(args.sharing_bias, "sharing_log_bias", st.sharing.log_bias, f"stage{n}.sharing.log_bias")
            changes["sharing"] = dataclasses.replace(st.sharing, log_bias=float(bias))
        if n == 2:
            changes["learning_rate"] = pick(args.stage2_lr, "stage2_learning_rate", st.learning_rate, "stage2.learning_rate")
            if st.regularizer != "none":
                changes["regularizer_weight"] = pick(args.regularizer_weight, "regularizer_weight", st.regularizer_weight,
                                                     "stage2.regularizer_weight")
            elif args.regularizer_weight is not None:
                raise UsageError(f"--regularizer-weight: preset {preset!r} has no Jacobian regulariser")
            if st.representation == "jacobian":
                changes["rotation_weight"] = pick(args.rotation_weight, "rotation_weight", st.rotation_weight, "stage2.rotation_weight")
            elif args.rotation_weight is not None:
                raise UsageError(f"--rotation-weight: preset {preset!r} optimises no Jacobians in Stage II")
        try:
            stages[n] = dataclasses.replace(st, **changes)
        except ValueError as err:
            where = "the tiny bundle's recommended settings (MANIFEST.json)" if "recommended" in origin.values() else "the flags"
            raise UsageError(f"{err} (from {where})") from None
    config = dataclasses.replace(base, stage1=stages.get(1), stage2=stages[2], seed=args.seed)
    unused = sorted(k for k in recommended if k not in RECOMMENDED_KEYS)
    return config, origin, unused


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


def run_one_stage(n: int, mesh, priors, emb, active: list[int], init: np.ndarray, *, config, seed: int, system, out: Path,
                  resume: bool, stop_after: int | None, checkpoint_every: int, devices, quiet: bool) -> StageOutcome:
    """Run stage ``n`` for the ``active`` prompts (one vmap), with a progress bar and checkpoints in OUT/checkpoints."""
    from tqdm import tqdm

    from . import pipeline as pl

    P = emb.n_prompts
    outcome = StageOutcome(vertices=init.copy(), history=[None] * P, steps=[0] * P, failures=[None] * P, wall_time=0.0)
    if not active or config.steps == 0:
        return outcome  # zero steps: every mesh is its input, exactly
    ckpt = out / CHECKPOINTS / f"stage{n}.npz"
    idx = np.asarray(active)
    keys = pl.prompt_keys(pl.stage_key(seed, n), P)[idx]
    bar = tqdm(total=config.steps, desc=f"{STAGE_NAMES[n]}, {len(active)} prompt(s)", unit="step", disable=quiet,
               file=sys.stderr, dynamic_ncols=True)

    def on_step(step: int, losses: np.ndarray) -> None:
        bar.update(step - bar.n)
        bar.set_postfix_str("loss " + " ".join(f"{x:.4g}" for x in losses))

    sub = emb.take(active)
    state = None
    if resume and ckpt.is_file():
        like = pl.initial_state(mesh, sub, config=config, key=keys, init_vertices=init[idx], system=system)
        try:
            state = pl.load_state(ckpt, like=like)
        except ValueError as err:  # a corrupt (e.g. truncated) file or one of another state's layout
            why = str(err).removeprefix(f"{ckpt}: ")
            raise UsageError(f"--resume: cannot continue from {ckpt}: {why}; use --overwrite to start again") from None
    try:
        result = pl.run_stage(
            mesh, priors, sub, config=config, key=keys, init_vertices=init[idx], system=system, state=state,
            stop_after=stop_after, checkpoint_every=checkpoint_every, on_checkpoint=lambda s: pl.save_state(ckpt, s),
            on_step=on_step, devices=devices,
        )
    finally:
        bar.close()
    messages = {i: m for i, m in zip(active, _failure_lines(result))}
    for j, i in enumerate(active):
        outcome.vertices[i] = result.vertices[j]
        outcome.history[i] = result.history[j]
        outcome.steps[i] = int(result.state.step[j])
        outcome.failures[i] = messages.get(i)
    outcome.wall_time = result.wall_time
    failed = result.failed_step >= 0
    outcome.stopped = stop_after is not None and stop_after < config.steps and not failed.all()
    return outcome


def _failure_lines(result) -> list:
    """Per prompt of a StageResult: its failure message or None."""
    lines = iter(result.failures)
    return [next(lines) if s >= 0 else None for s in result.failed_step.tolist()]


# --- outputs -----------------------------------------------------------------------------------------------------------


def write_outputs(out: Path, mesh, prompts: Sequence[str], slugs: Sequence[str], s1: StageOutcome | None, s2: StageOutcome,
                  finals: np.ndarray, *, metrics: list[dict[str, Any]], prompt_docs: list[dict[str, Any]], args) -> None:
    """Every prompt's folder: meshes, pictures, metrics.json and config.json."""
    from .geometry import save_mesh
    from .pipeline import HISTORY_COLUMNS, grid_views, loss_plot, picture_radius, picture_settings, render_grid, turntable_gif

    V0, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    shown = [V0, *finals] + ([] if s1 is None else list(s1.vertices))
    radius = picture_radius(*shown)
    pic = dict(radius=radius, size=args.picture_size)
    pic["settings"] = picture_settings(shown, F, frames=args.turntable_frames, **pic)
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
        turntable_gif(folder / "turntable.gif", finals[i], F, frames=args.turntable_frames, **pic)
        stages = ([] if s1 is None else [(1, s1)]) + [(2, s2)]
        panels = [(STAGE_NAMES[n], st.history[i], None if st.failures[i] is None else f"non-finite at step {st.steps[i]}: stopped")
                  for n, st in stages]
        loss_plot(folder / "loss.png", panels, columns=HISTORY_COLUMNS, title=f"losses: {prompt!r}")
        write_json(folder / "metrics.json", metrics[i])
        write_json(folder / CONFIG, prompt_docs[i])


# --- the run -----------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Summary:
    """What a run did: its folder, per-prompt metrics, failure lines, and whether --stop-after stopped it."""

    out: Path
    metrics: list
    failures: list
    stopped_after: int | None = None


def _poisson_system(mesh, systems: dict | None):
    """The mesh's Poisson system, reused from ``systems`` (a caller-owned dict keyed by the mesh's bytes) when given.

    Jitted steps treat the host factorisation as static (hashed by identity), so callers that run several jobs on one
    mesh in one process (the tests) pass the same dict to compile each stage once.
    """
    from .geometry import poisson_system

    V, F = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    if systems is None:
        return poisson_system(V, F)
    key = hashlib.sha256(V.tobytes() + F.tobytes()).hexdigest()
    if key not in systems:
        systems[key] = poisson_system(V, F)
    return systems[key]


def execute(args: argparse.Namespace, *, systems: dict | None = None) -> Summary:
    """Validate, load, optimise, write; returns the summary (UsageError on bad input). ``systems``: see _poisson_system.

    OUT is claimed (OUT/.lock) before anything loads and released at the end whatever happens; once config.json says
    "running", an error or Ctrl-C marks it "failed" or "interrupted" before it propagates.
    """
    t_start = time.perf_counter()
    _check_flags(args)
    claim = claim_out(args.out)
    written: dict[str, Any] = {}
    try:
        return _execute(args, systems=systems, t_start=t_start, written=written)
    except BaseException as exc:
        if "run_doc" in written:
            _mark_ended(args.out, written["run_doc"], exc)
        raise
    finally:
        claim.release()


def _mark_ended(out: Path, run_doc: dict[str, Any], exc: BaseException) -> None:
    """Record in OUT/config.json that the run ended early: "interrupted" after Ctrl-C, else "failed" with the error."""
    interrupted = isinstance(exc, KeyboardInterrupt)
    error = "interrupted" if interrupted else (str(exc) if isinstance(exc, UsageError) else f"{type(exc).__name__}: {exc}")
    run_doc.update(status="interrupted" if interrupted else "failed", error=error.splitlines()[0] if error else type(exc).__name__,
                   finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    try:
        write_json(out / CONFIG, run_doc)
    except OSError:
        pass  # the original error matters more than the status


def _execute(args: argparse.Namespace, *, systems: dict | None, t_start: float, written: dict[str, Any]) -> Summary:
    """The run in a claimed OUT; ``written["run_doc"]`` is set once OUT/config.json says "running"."""
    from . import pipeline as pl

    prompts = list(args.prompts) or list(DEFAULT_PROMPTS)
    mode, previous = inspect_out(args.out, overwrite=args.overwrite, resume=args.resume)
    base = pl.preset(args.preset)
    if base.stage1 is None and args.stage1_steps is not None:
        raise UsageError(f"--stage1-steps: preset {args.preset!r} has no Stage I")
    need_diffusion, need_clip = _needs(base)
    tiny_used = (need_diffusion and bundle_root(args.model) is not None) or (
        need_clip and (args.clip == "tiny" or bundle_root(args.clip) is not None))
    check_prompts(prompts, tiny=tiny_used)
    devices = _devices(args.devices)
    uses_shipped = (need_diffusion and args.model == "tiny") or (
        need_clip and args.clip == "tiny" and (args.model == "tiny" or bundle_root(args.model) is None))
    if uses_shipped and not (bundle_root("tiny") / "MANIFEST.json").is_file():
        load_tiny("tiny", what="--model" if args.model == "tiny" else "--clip", prog="run")  # raises the loader's message, early
    mesh, mesh_desc = load_source(args.mesh, args.up)
    models = load_models(args.model, args.clip, need_diffusion=need_diffusion, need_clip=need_clip, score=args.score_views > 0)
    recommended = dict(models.tiny.recommended) if models.tiny is not None else {}
    config, origin, unused = resolve_config(args.preset, args, recommended)
    check_prompt_lengths(prompts, models.priors, config=config, score_clip=models.score_clip)
    try:
        emb = pl.embed_prompts(models.priors, prompts, config=config)
    except ValueError as err:
        raise UsageError(str(err)) from None
    slugs = prompt_slugs(prompts)
    settings_doc = {
        "format": FORMAT,
        "preset": args.preset,
        "prompts": list(prompts),
        "seed": args.seed,
        "mesh": {k: v for k, v in mesh_desc.items() if k in ("path", "sha256", "default", "up")},
        "models": {k: models.description[k] for k in ("diffusion", "clip")},
        "run_config": dataclasses.asdict(config),
    }
    fingerprint = hashlib.sha256(json.dumps(jsonable(settings_doc), sort_keys=True).encode()).hexdigest()
    if mode == "resume" and previous.get("fingerprint") != fingerprint:
        old = previous.get("settings", {})
        differ = [k for k in settings_doc if jsonable(settings_doc[k]) != old.get(k)] or ["format"]
        raise UsageError(f"--resume: {args.out} was run with other settings ({', '.join(differ)} differ); use the same flags, "
                         "or --overwrite to start again")
    out = args.out
    if mode == "replace":  # everything but this run's lock
        for item in out.iterdir():
            if item.name == LOCK:
                continue
            if item.is_dir() and not item.is_symlink():
                shutil.rmtree(item)
            else:
                item.unlink()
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
        "options": {"devices": args.devices, "checkpoint_every": args.checkpoint_every, "picture_size": args.picture_size,
                    "turntable_frames": args.turntable_frames, "score_views": args.score_views,
                    "evaluator_views": args.evaluator_views},
        "command": ["python", "-m", TOOL, *(sys.argv[1:] if getattr(args, "argv", None) is None else args.argv)],
        "resumed": mode == "resume",
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "versions": versions(),
    }
    write_json(out / CONFIG, run_doc)
    written["run_doc"] = run_doc
    from .geometry import save_mesh

    save_mesh(out / SOURCE, mesh, overwrite=True)
    if mode == "resume":
        print(f"resuming {out} from {out / CHECKPOINTS}", file=sys.stderr)
    elif args.resume:
        print(f"nothing to resume in {out}: starting the run", file=sys.stderr)

    system = _poisson_system(mesh, systems)
    V0 = np.broadcast_to(np.asarray(mesh.vertices, np.float64), (len(prompts), mesh.n_vertices, 3)).copy()
    common = dict(seed=config.seed, system=system, out=out, resume=mode == "resume", checkpoint_every=args.checkpoint_every,
                  devices=devices, quiet=args.quiet)
    remaining = args.stop_after
    everyone = list(range(len(prompts)))
    s1 = None
    if config.stage1 is not None:
        s1 = run_one_stage(1, mesh, models.priors, emb, everyone, V0, config=config.stage1, stop_after=remaining, **common)
        if s1.stopped:
            return _stopped(out, run_doc, args.stop_after)
        remaining = None if remaining is None else remaining - config.stage1.steps
    init = V0 if s1 is None else s1.vertices
    survivors = everyone if s1 is None else [i for i in everyone if s1.failures[i] is None]
    if remaining is not None and remaining <= 0 < config.stage2.steps:
        return _stopped(out, run_doc, args.stop_after)
    s2 = run_one_stage(2, mesh, models.priors, emb, survivors, init, config=config.stage2, stop_after=remaining, **common)
    if s2.stopped:
        return _stopped(out, run_doc, args.stop_after)
    finals = s2.vertices

    failures = []
    for i, p in enumerate(prompts):
        for n, st in ((1, s1), (2, s2)):
            if st is not None and st.failures[i] is not None:
                failures.append(f"{STAGE_NAMES[n]}: {st.failures[i]}; its last good mesh is in {out / slugs[i] / 'mesh.obj'}")
    tiny = models.tiny
    metric_rows = compute_metrics(
        np.asarray(mesh.vertices), list(finals), np.asarray(mesh.faces), prompts, clip=models.score_clip,
        evaluator=None if tiny is None else tiny.evaluator, clip_views=args.score_views, evaluator_views=args.evaluator_views,
        text_features=None if emb.clip_text is None else np.asarray(emb.clip_text),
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
        })
        prompt_docs.append({
            "tool": TOOL, "prompt": p, "slug": slug, "index": i, "run_config": "../config.json",
            "keys": {f"stage{n}": f"fold_in(fold_in(PRNGKey({config.seed}), {n}), {i})" for n in (1, 2)},
            "settings": run_doc["settings"], "models": models.description,
        })
    write_outputs(out, mesh, prompts, slugs, s1, s2, finals, metrics=metrics, prompt_docs=prompt_docs, args=args)
    run_doc.update(status="failed" if failures else "done", failures=failures, finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                   wall_time_s=time.perf_counter() - t_start)
    write_json(out / CONFIG, run_doc)
    return Summary(out=out, metrics=metrics, failures=failures)


def _stopped(out: Path, run_doc: dict[str, Any], n: int) -> Summary:
    run_doc.update(status="stopped", stopped_after=n)
    write_json(out / CONFIG, run_doc)
    return Summary(out=out, metrics=[], failures=[], stopped_after=n)


def main(argv: list[str] | None = None, *, systems: dict | None = None) -> int:
    """Entry point; returns the exit status (0; 2 after a one-line error on stderr or a non-finite stop; 130 interrupted).

    ``systems``: an optional dict in which Poisson systems are kept between calls in one process (see _poisson_system).
    """
    try:
        args = _parser().parse_args(argv)
        args.argv = argv
        summary = execute(args, systems=systems)
    except UsageError as exc:
        print(f"run: error: {exc}", file=sys.stderr)
        return USAGE_ERROR
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except KeyboardInterrupt:
        print("run: interrupted; continue with --resume (checkpoints are in OUT/checkpoints)", file=sys.stderr)
        return INTERRUPTED
    if summary.stopped_after is not None:
        print(f"stopped after {summary.stopped_after} steps (--stop-after); continue with --resume", file=sys.stderr)
        return 0
    print(format_table(summary.metrics))
    print(f"wrote {summary.out}")
    if summary.failures:
        print(f"run: error: {len(summary.failures)} prompt stage(s) stopped on a non-finite value: " + " | ".join(summary.failures),
              file=sys.stderr)
        return USAGE_ERROR
    return 0


if __name__ == "__main__":
    sys.exit(main())
