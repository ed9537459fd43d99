"""``python -m posealign_jax.invert``: learn a concept (textual inversion) from reference images, for ``run --concept``.

Examples::

    python -m posealign_jax.invert --image elephant_0.png --image elephant_1.png --name elephant-ref \\
        --out elephant-ref.safetensors
    python -m posealign_jax.run --prompt "a <elephant-ref>" --concept elephant-ref=elephant-ref.safetensors

The images (PNG, JPEG; an alpha channel or a white background marks the object) are composited onto white at the
prior's resolution. A new placeholder embedding of the prior's T5 is learned by the diffusion model's denoising
loss on them (``guidance.invert``: the U-Net and the T5 frozen, Adam), starting from ``--init-word``. The file also
holds the references' mean CLIP image embedding (of ``--clip``), Stage I's target for a prompt naming the concept,
and the identities of both models: a run with another prior refuses it.

Exit status: 0 when written; 2 for bad input (one line on stderr: an unreadable image, a bad name, a bad model
folder, an existing ``--out`` without ``--overwrite``); 130 after Ctrl-C.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from . import cli
from .guidance import ConceptError, InversionConfig, ReferenceImageError
from .pipeline import JobError
from .priors import TrialPriorsWarning

PROG, TOOL = "invert", "posealign_jax.invert"
_DEFAULTS = InversionConfig()


def _parser() -> argparse.ArgumentParser:
    p = cli.Parser(
        prog="python -m posealign_jax.invert",
        description="Learn a concept <NAME> of the diffusion prior's T5 from reference images (textual inversion), for "
        "python -m posealign_jax.run --prompt 'a <NAME>' --concept NAME=FILE.",
        epilog="Writes one safetensors file: the learned vector(s), the name, the references' mean CLIP image embedding "
        "and both models' identities. Exit status 0 when written, 2 on bad input.",
    )
    add = p.add_argument
    add("--image", dest="images", action="append", type=Path, default=[], required=True, metavar="PATH",
        help="a reference image (PNG, JPEG; alpha or a white background marks the object); repeatable")
    add("--name", required=True, help="the placeholder's name: <NAME> in a prompt (letters, digits, '_', '.', '-')")
    add("--out", type=Path, required=True, metavar="FILE", help="the concept file to write (.safetensors)")
    add("--model", default="tiny", metavar="tiny|DIR",
        help="diffusion prior: 'tiny', a tiny bundle folder, or a DeepFloyd-IF pipeline root (default: tiny)")
    add("--clip", default="tiny", metavar="tiny|DIR",
        help="CLIP for the references' image embedding: 'tiny' (the tiny bundle's), a tiny bundle folder, or a "
        "transformers CLIP folder; give it with a real --model (default: tiny)")
    add("--steps", type=int, default=_DEFAULTS.steps, metavar="N", help=f"Adam steps (default: {_DEFAULTS.steps})")
    add("--lr", type=float, default=_DEFAULTS.learning_rate, help=f"Adam's learning rate (default: {_DEFAULTS.learning_rate})")
    add("--batch-size", type=int, default=_DEFAULTS.batch_size, metavar="N",
        help=f"references per step, drawn with replacement (default: {_DEFAULTS.batch_size})")
    add("--init-word", default=_DEFAULTS.init_word, metavar="WORD",
        help=f"the vector starts at this word's T5 embedding (default: {_DEFAULTS.init_word})")
    add("--vectors", type=int, default=_DEFAULTS.num_vectors, metavar="N",
        help=f"vectors (token positions) the placeholder stands for (default: {_DEFAULTS.num_vectors})")
    add("--template", dest="templates", action="append", default=[], metavar="TEXT",
        help="a prompt template, {} marking the placeholder (the run's suffix ', a 3d rendering' is appended); "
        "repeatable (default: " + ", ".join(repr(t) for t in _DEFAULTS.templates) + ")")
    add("--seed", type=cli.seed_arg, default=0, help="PRNG seed of the batches, timesteps and noise (default: 0)")
    add("--overwrite", action="store_true", help="replace --out if it exists")
    add("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0; 2 after a one-line error on stderr; 130 interrupted)."""

    def body() -> int:
        args = _parser().parse_args(argv)
        command = ["python", "-m", TOOL, *(sys.argv[1:] if argv is None else argv)]
        with cli.print_warnings(PROG, TrialPriorsWarning):
            return _invert(args, command)

    # FloatingPointError: the loss became non-finite (a learning rate too large), reported as one line too
    return cli.run_main(PROG, body, errors=(JobError, ConceptError, ReferenceImageError, FloatingPointError),
                        interrupted="interrupted; nothing written")


def _invert(args, command: list[str]) -> int:
    import jax
    import numpy as np
    from tqdm import tqdm

    from ._io import sha256
    from .guidance import check_name, invert, load_reference_images, save_concept
    from .pipeline import load_models

    check_name(args.name)
    for flag, value, least in (("--steps", args.steps, 0), ("--batch-size", args.batch_size, 1), ("--vectors", args.vectors, 1)):
        if value < least:
            raise cli.UsageError(f"{flag} {value}: give an integer of at least {least}")
    if not math.isfinite(args.lr) or args.lr <= 0:
        raise cli.UsageError(f"--lr {args.lr}: give a positive number")
    try:
        config = InversionConfig(steps=args.steps, learning_rate=args.lr, batch_size=args.batch_size,
                                 init_word=args.init_word, num_vectors=args.vectors,
                                 templates=tuple(args.templates) or _DEFAULTS.templates)
    except ValueError as err:
        raise cli.UsageError(str(err).removeprefix("InversionConfig: ")) from None
    if args.out.is_dir():
        raise cli.UsageError(f"--out {args.out} is a folder: give a file name")
    if args.out.exists() and not args.overwrite:
        raise cli.UsageError(f"--out {args.out} already exists: choose another file or pass --overwrite")
    if not args.out.parent.exists() and args.out.parent != Path(""):
        raise cli.UsageError(f"--out {args.out}: the folder {args.out.parent} does not exist")
    # the images first: a bad one is reported before any model loads
    load_reference_images(args.images, resolution=8)
    models = load_models(args.model, args.clip, need_diffusion=True, need_clip=True)
    p = models.priors
    t5 = getattr(p.text_encoder, "t5", p.text_encoder)
    refs = load_reference_images(args.images, resolution=p.resolution)
    clip_refs = load_reference_images(args.images, resolution=int(p.clip.config.vision.image_size))
    bar = tqdm(total=config.steps, desc=f"inverting <{args.name}>", unit="step", disable=args.quiet, file=sys.stderr,
               dynamic_ncols=True)

    def on_step(step: int, loss: float) -> None:
        bar.update(step - bar.n)
        bar.set_postfix_str(f"loss {loss:.4g}")

    t0 = time.perf_counter()
    try:
        concept = invert(p.unet, p.schedule, t5, refs, name=args.name, key=jax.random.PRNGKey(args.seed), config=config,
                         clip=p.clip, clip_references=clip_refs, on_step=on_step,
                         info={"seed": args.seed, "model": models.description["diffusion"], "clip": models.description["clip"],
                               "images": [{"path": str(f), "sha256": sha256(f)} for f in args.images],
                               "command": command})
    finally:
        bar.close()
    save_concept(args.out, concept)
    info = concept.info
    print(f"<{args.name}>: {len(args.images)} image(s), {config.steps} steps in {time.perf_counter() - t0:.0f} s, loss "
          f"{info['loss_first']:.4g} (first tenth) -> {info['loss_last']:.4g} (last tenth), |v| "
          f"{float(np.linalg.norm(concept.vectors, axis=-1).mean()):.3g}" if config.steps else f"<{args.name}>: 0 steps")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
