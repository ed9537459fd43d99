"""A lower bound on the memory of a stage's step, checked before a job compiles, renders or writes anything.

A run whose step cannot fit should fail in seconds with the figure, not after minutes of planning and compiling
with ``RESOURCE_EXHAUSTED`` (``--resolution 4096`` with the tiny priors asked XLA for hundreds of GB). Two terms,
both lower bounds of what the step really holds at once, so a refusal is never wrong:

- **renderer**: the default (face, pixel) pair capacity of each view, ``12 F + 4 H W`` pairs
  (:meth:`~posealign_jax.render.RasterSettings.pairs`), at ``RENDER_BYTES_PER_PAIR`` bytes each, for every view
  of every prompt, once per mesh the step renders (the deformed mesh; the source too for pose-aligned SDS);
- **model**: XLA's own memory analysis (temporaries and outputs) of one forward pass of the stage's guidance model
  on the step's batch (``views · prompts`` images for CLIP; twice that for SDS's two CFG halves), compiled
  abstractly (no weights touched, nothing run). A compile costs seconds, so it is done only where the render size
  exceeds ``MODEL_CHECK_FACTOR`` × the model's own input size; below that the model term is 0 (still a bound).

The budget is the accelerator's ``bytes_limit`` when it reports one, else the host's available memory
(``MemAvailable`` of /proc/meminfo).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp

from ..render import RasterSettings
from ._config import StageConfig
from ._priors import Priors

#: Bytes a (face, pixel) pair takes at least: its face index, pixel index, coverage and depth weight (4 × 4 B).
RENDER_BYTES_PER_PAIR = 16
#: The model term is computed when the render size exceeds this multiple of the model's input size.
MODEL_CHECK_FACTOR = 2


@dataclasses.dataclass(frozen=True)
class MemoryEstimate:
    """Lower bounds, in bytes, of what one step of a stage holds at once."""

    stage: int
    render_bytes: int
    model_bytes: int

    @property
    def total(self) -> int:
        return self.render_bytes + self.model_bytes


def available_memory() -> int | None:
    """Bytes the step may use: the default device's ``bytes_limit``, else the host's MemAvailable; None: unknown."""
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # a backend without memory statistics (XLA:CPU)
        stats = {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"])
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _model_bytes(config: StageConfig, priors: Priors, batch: int, resolution: int, text_shape, components: int = 1) -> int:
    x = jax.ShapeDtypeStruct((batch, resolution, resolution, 3), jnp.float32)
    if config.uses_diffusion:
        unet = priors.unet
        native = unet.config.sample_size if isinstance(unet.config.sample_size, int) else unet.config.sample_size[0]
        if resolution <= MODEL_CHECK_FACTOR * int(native) or text_shape is None:
            return 0
        b = (components + 1) * batch  # a conditional pass per blend component and the unconditional one
        text = jax.ShapeDtypeStruct((b, *text_shape), jnp.float32)
        x2 = jax.ShapeDtypeStruct((b, resolution, resolution, 3), jnp.float32)
        t = jax.ShapeDtypeStruct((b,), jnp.float32)
        compiled = jax.jit(lambda x, t, s: unet(x, t, s)).lower(x2, t, text).compile()
    else:
        from ..guidance import clip_image_features

        native = int(priors.clip.config.vision.image_size)
        if resolution <= MODEL_CHECK_FACTOR * native:
            return 0
        compiled = jax.jit(lambda x: clip_image_features(priors.clip, x)).lower(x).compile()
    m = compiled.memory_analysis()
    return 0 if m is None else int(m.temp_size_in_bytes + m.output_size_in_bytes)


def stage_memory(config: StageConfig, priors: Priors, *, stage: int, n_faces: int, n_prompts: int,
                 resolution: int, text_shape: tuple[int, int] | None = None, components: int = 1) -> MemoryEstimate:
    """The :class:`MemoryEstimate` of one step of ``config`` for ``n_prompts`` prompts on an ``n_faces`` mesh
    (``text_shape``: the (L, D) of the U-Net's text states, for SDS stages; ``components``: of a blended prompt)."""
    raster = config.raster or RasterSettings()
    renders = 2 if (config.guidance == "pose_aligned" or config.directional_weight) else 1
    pairs = raster.pairs(n_faces, (resolution, resolution))
    render = renders * n_prompts * config.views * pairs * RENDER_BYTES_PER_PAIR
    model = _model_bytes(config, priors, n_prompts * config.views, resolution, text_shape, components)
    return MemoryEstimate(stage=stage, render_bytes=int(render), model_bytes=model)


def format_bytes(b: float) -> str:
    """Bytes in GiB (MiB below 1 GiB), one decimal."""
    return f"{b / 2**30:.1f} GiB" if b >= 2**30 else f"{b / 2**20:.1f} MiB"


def check_memory(estimates, budget: int | None) -> str | None:
    """None when every estimate fits ``budget``; else the message that refuses the run, with what to change."""
    if budget is None:
        return None
    for e in estimates:
        if e.total > budget:
            gib = format_bytes
            return (f"Stage {e.stage}'s step needs at least {gib(e.total)} (renderer {gib(e.render_bytes)}, model "
                    f"{gib(e.model_bytes)}), more than the {gib(budget)} available: lower --resolution, --views or the "
                    "number of prompts, or shard the prompts with --devices")
    return None
