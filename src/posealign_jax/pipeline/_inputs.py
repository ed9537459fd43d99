"""A job's inputs, loaded and checked: its source mesh, its models named by spec, its prompts.

A *spec* names a model the way the command line does: ``"tiny"`` (the shipped tiny priors), a tiny bundle folder
(one with ``MANIFEST.json``), or a local snapshot (a DeepFloyd-IF pipeline root for the diffusion prior, a
transformers CLIP folder for CLIP). Every failure is a :class:`JobError` whose one line names the spec and what is
wrong with it, in the command line's words (``--model``, ``--clip``, ``--evaluator``).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .. import priors as tiny_priors
from .._io import sha256
from ..guidance import placeholders, token_count
from ._config import RunConfig
from ._priors import Priors, load_priors
from ._prompts import BlendError, parse_prompt

#: The embedded default source: the first held-out individual of this species and pose, meshed to about this many faces.
DEFAULT_SPECIES, DEFAULT_POSE, DEFAULT_FACES = "horse", "sitting", 2500


class JobError(ValueError):
    """Bad input to a job or to a model spec (a file, a model folder, a prompt, a setting), as one line naming it."""


def load_tiny_spec(spec: str | os.PathLike, *, what: str):
    """``priors.load(spec)``, its errors as one-line :class:`JobError`\\ s (``what``: the flag that named it). A trial
    bundle still warns (``priors.TrialPriorsWarning``)."""
    try:
        return tiny_priors.load(spec)
    except (FileNotFoundError, ValueError, OSError) as err:
        raise JobError(f"{what} {spec}: {err}") from None


def load_clip_spec(spec: str, *, what: str = "--clip", dtype: str = "float32"):
    """A CLIP, with its tokenizer, from 'tiny', a tiny bundle folder or a transformers snapshot folder (the latter's
    weights converted to ``dtype``)."""
    root = tiny_priors.bundle_root(spec)
    if root is not None:
        return load_tiny_spec(spec if spec == "tiny" else root, what=what).clip
    from ..models import load_clip

    try:
        clip = load_clip(spec, dtype=dtype)
    except (FileNotFoundError, ValueError, OSError) as err:
        raise JobError(f"{what} {spec}: {err}") from None
    if clip.tokenizer is None:
        raise JobError(f"{what} {spec}: the CLIP snapshot has no tokenizer (vocab.json, merges.txt)")
    return clip


def load_source(mesh_path: str | os.PathLike | None, up: str | None):
    """(Mesh, description) of the source: the file, or the embedded default creature (``mesh_path`` None)."""
    from ..geometry import MeshError, load_mesh

    if mesh_path is None:
        if up is not None:
            raise JobError("--up applies to a --mesh file; the default creature is already y-up")
        from ..priors import world

        seed = world.HELD_OUT.seed_start
        mesh = world.make_creature(DEFAULT_SPECIES, DEFAULT_POSE, seed=seed, target_faces=DEFAULT_FACES)
        desc = {"path": None, "default": {"species": DEFAULT_SPECIES, "pose": DEFAULT_POSE, "seed": seed, "target_faces": DEFAULT_FACES}}
    else:
        mesh_path = Path(mesh_path)
        try:
            mesh = load_mesh(mesh_path, up=up)
        except MeshError as err:
            raise JobError(str(err)) from None
        desc = {"path": str(mesh_path.resolve()), "sha256": sha256(mesh_path)}
    return mesh, {**desc, "up": up, "n_vertices": mesh.n_vertices, "n_faces": mesh.n_faces}


def needs(config: RunConfig) -> tuple[bool, bool]:
    """(whether some stage of ``config`` uses a diffusion prior, whether some stage uses the CLIP loss)."""
    stages = [s for s in (config.stage1, config.stage2) if s is not None]
    return any(s.uses_diffusion for s in stages), any(s.guidance == "clip" for s in stages)


def check_prompts(prompts: Sequence[str], *, tiny: bool) -> None:
    """Non-empty prompts; with the tiny priors, each must name one species of their world (the error lists them),
    except a prompt that names a concept (``<name>``: the concept stands for what it shows)."""
    if not prompts:
        raise JobError("give at least one --prompt")
    for i, p in enumerate(prompts):
        if not p.strip():
            raise JobError(f"prompt {i + 1} is empty: give a text such as 'a giraffe'")
        try:
            texts = parse_prompt(p).texts
        except BlendError as err:
            raise JobError(f"prompt {i + 1}: {err}") from None
        if tiny:
            for text in texts:
                if placeholders(text):
                    continue
                try:
                    tiny_priors.check_prompt(text)
                except ValueError as err:
                    raise JobError(str(err)) from None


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


def check_prompt_lengths(prompts: Sequence[str], priors: Priors, *, config: RunConfig, score_clip=None,
                         concepts=None) -> None:
    """Every prompt fits the context of each text encoder that reads it (JobError saying how many tokens it has and
    which encoder's limit it passes): the diffusion model's T5 reads the prompt with ``config.prompt_suffix``, CLIP (of
    the loss and of the CLIP score) the prompt itself. A longer prompt would be cut off silently, e.g. before its species.
    A placeholder counts as its concept's vectors (``concepts``); CLIP does not read a prompt that names a concept.
    ``config.negative_prompt`` is checked too: only the T5 reads it (CFG's unconditional branch)."""
    stages = [s for s in (config.stage1, config.stage2) if s is not None]
    readers = []  # (name, text suffix, token counter, limit)
    if any(s.uses_diffusion for s in stages):
        encoder = getattr(priors.text_encoder, "t5", priors.text_encoder)  # the tiny priors wrap their T5
        tok = getattr(encoder, "tokenizer", None)
        if tok is not None:
            t5 = ("the diffusion model's T5 text encoder", config.prompt_suffix,
                  lambda t, k=tok: (token_count(k, t, concepts or {}) if placeholders(t) else _t5_token_count(k, t)),
                  int(tok.max_length))
            readers.append(t5)
            neg, (name, suffix, count, limit) = config.negative_prompt, t5
            if neg and (n := count(neg + suffix)) > limit:
                raise JobError(f"--negative-prompt {neg!r} is too long: {n} tokens with the suffix {suffix!r} for {name}, "
                               f"which reads at most {limit}; shorten it")
    clip_toks = []
    for clip in (priors.clip if any(s.guidance == "clip" for s in stages) else None, score_clip):
        tok = None if clip is None else clip.tokenizer
        if tok is not None and tok not in clip_toks:
            clip_toks.append(tok)
    for tok in clip_toks:
        readers.append(("the CLIP text encoder", "", lambda t, k=tok: 0 if placeholders(t) else _clip_token_count(k, t),
                        int(tok.max_length)))
    for i, prompt in enumerate(prompts):
        for p in parse_prompt(prompt).texts:  # a blend's components are read one at a time
            over = []
            for name, suffix, count, limit in readers:
                n = count(p + suffix)
                if n > limit:
                    with_suffix = f" with the suffix {suffix!r}" if suffix else ""
                    over.append(f"{n} tokens{with_suffix} for {name}, which reads at most {limit}")
            if over:
                raise JobError(f"prompt {i + 1} {p!r} is too long: " + "; ".join(over) + " (the rest would never be seen); "
                               "shorten it")


@dataclasses.dataclass(frozen=True)
class Models:
    """A job's ``Priors``, the tiny bundle in use (evaluator, recommendations) and how to find them again."""

    priors: Priors
    tiny: Any
    description: dict[str, Any]
    score_clip: Any = None  # the CLIP of the metrics' CLIP score (the preset's, or one loaded only to score)


def load_models(model: str, clip: str, *, need_diffusion: bool, need_clip: bool, score: bool = False,
                dtype: str = "float32") -> Models:
    """Load the models a preset needs from 'tiny', tiny bundle folders or local snapshots (JobError on failure).

    ``dtype``: the parameter dtype of real snapshots (the tiny priors always run in float32).

    ``score``: also load a CLIP for the CLIP score when the preset optimises without one — the tiny bundle's own CLIP
    when ``model`` is a tiny bundle and ``clip`` is left at 'tiny', or an explicitly given ``clip`` folder.
    """
    bundles: dict[str, Any] = {}

    def bundle(spec: str, what: str):
        if spec not in bundles:
            bundles[spec] = load_tiny_spec(spec, what=what)
        return bundles[spec]

    bundle_root = tiny_priors.bundle_root
    model_root = bundle_root(model)
    model_bundle = None if model_root is None else (model if model == "tiny" else str(model_root))
    diffusion = Priors()
    tiny = None
    if need_diffusion:
        if model_bundle is not None:
            tiny = bundle(model_bundle, "--model")
            diffusion = Priors.from_tiny(tiny)
        else:
            try:
                diffusion = load_priors(diffusion=model, dtype=dtype)
            except (FileNotFoundError, ValueError, OSError) as err:
                raise JobError(f"--model {model}: {err}") from None
    clip_model, clip_path = None, None
    if need_clip:
        clip_bundle = (model_bundle or "tiny") if clip == "tiny" else (str(bundle_root(clip)) if bundle_root(clip) else None)
        if clip_bundle is not None:
            b = bundle(clip_bundle, "--clip")
            clip_model, clip_path, tiny = b.clip, str(b.path), tiny or b
        else:
            clip_model, clip_path = load_clip_spec(clip, dtype=dtype), str(Path(clip).resolve())
    score_clip, score_path = clip_model, clip_path
    if score and not need_clip and (model_bundle is not None or clip != "tiny"):
        if clip == "tiny" or bundle_root(clip) is not None:
            b = bundle(model_bundle if clip == "tiny" else str(bundle_root(clip)), "--clip")
            score_clip, score_path = b.clip, str(b.path)
        else:
            score_clip, score_path = load_clip_spec(clip, dtype=dtype), str(Path(clip).resolve())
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
        "dtype": dtype,
    }
    return Models(priors=priors, tiny=tiny, description=desc, score_clip=score_clip)
