"""Typed, frozen configurations of the two stages and of a run, with the paper's defaults, and the presets.

Defaults (DESIGN §7–8; values the paper does not give are marked as ours):
  * Stage I  — Laplacian coordinates δ, CLIP loss ``1 − cos``, Adam lr 2.0e-5, 200 steps (paper); 8 views per
    step (ours: the paper states 8 for Stage II only), CLIP at its own input size, random backgrounds (TextDeformer).
  * Stage II — Jacobians J, pose-aligned SDS, Adam lr 2.5e-3, 800 steps, 8 views (paper); CFG scale 100 and SDS
    weight 100 (MeshUp); reference at ``t/2`` with the prompt's own states (paper Eq. 8: one prompt ``y``);
    timesteps U(0.02, 0.98)·T; the prompt suffix ", a 3d rendering" for the diffusion prompt (MeshUp).
  * Jacobian regulariser — the paper's ``α Σ_i ‖J_i − I‖_F``, implemented as ``weight · mean_i ‖J_i − I‖_F``
    (``α = weight / F``, so the weight does not depend on the resolution). The paper gives no α; ours is 1e3,
    the value at which its per-face gradient equals that of MeshUp's ``5e4 · mean((J − I)²)`` at a 10 % deviation
    (``2 · 5e4 · 0.1 / 9 ≈ 1.1e3``). The anchors' form ``mean((J − I)²)`` is ``regularizer="anchors"``
    (MeshUp 5e4; TextDeformer 0.5, from its example config as we recall it — not verified here).
    ``J`` starts at ``G V + n nᵀ`` (source normals ``n``): the same vertices, and exactly ``I`` for the source,
    so the regulariser is zero at the identity map.
"""

from __future__ import annotations

import dataclasses
import math

from ..cli import SEEDS
from ..models import Sharing
from ..render import CameraConfig, RasterSettings

REPRESENTATIONS = ("laplacian", "jacobian")
GUIDANCES = ("clip", "sds", "pose_aligned")
REGULARIZERS = ("none", "paper", "anchors")
REFERENCE_PROMPTS = ("same", "base")
CLIP_BACKGROUNDS = ("random", "white", "solid", "noise", "checkerboard")


@dataclasses.dataclass(frozen=True)
class StageConfig:
    """One optimisation stage (hashable: static under ``jit``). Build :class:`Stage1Config` / :class:`Stage2Config`.

    Attributes:
      representation: ``"laplacian"`` (δ, V×3) or ``"jacobian"`` (J, F×3×3).
      guidance: ``"clip"`` (CLIP loss), ``"sds"`` (plain SDS) or ``"pose_aligned"`` (pose-aligned SDS).
      steps: Adam steps. learning_rate: Adam's. views: cameras per step.
      resolution: render size; None = the prior's (CLIP's input size, or ``Priors.resolution`` for diffusion).
      guidance_weight: weight of the guidance loss (SDS: mean over views of ``½‖x − sg(x − ∇)‖²``).
      directional_weight: TextDeformer's directional CLIP term (0 = off; needs ``base_prompt``).
      clip_background: background kind of CLIP renders (diffusion renders are on white).
      guidance_scale: CFG scale s. t_range: timestep fractions. reference_ratio: ``t_ref = ⌊ratio · t⌋``.
      reference_prompt: ``"same"`` (the prompt's states) or ``"base"`` (the run's base prompt) for the reference.
      sharing: the U-Net's reference-sharing options.
      reference_scale: None (the paper's pose-aligned SDS: both CFG halves share with the reference) or a reference
        guidance scale r, ``ε̂ = ε_u + s (ε_c − ε_u) + r (ε_c,ref − ε_c)`` (``guidance.SDSReference.scale``; ours).
      regularizer: ``"none"``, ``"paper"`` (``weight · mean‖J − I‖_F``) or ``"anchors"`` (``weight · mean((J − I)²)``).
      regularizer_weight: its weight.
      rotation_weight: weight of the rotation regulariser ``w · mean_i ‖skew(J_i)‖²_F``, ``skew(J) = (J − Jᵀ)/2``:
        each face's rotation away from the source (to first order; ``J = I`` at the source), leaving stretch free,
        so that parts may change their proportions but not their orientation, i.e. the pose (ours; 0 = off).
      shrink_weight: weight of the shrink regulariser ``w · mean_f Σ_k relu(1 − σ_k)²`` over each face's principal
        stretches σ from the *source* (``geometry.shrink_energy``): it resists faces being compressed, so that a
        guide lengthens the parts that should be longer instead of thinning the body into a stick; stretching is
        free (ours; 0 = off; either representation).
      anisotropy_weight: weight of the anisotropy regulariser ``w · mean_f relu(σ₁/σ₂ − κ)²``, κ =
        ``anisotropy_limit`` (``geometry.anisotropy_energy``): it resists faces stretched into needles (a triangle's
        aspect ratio grows with σ₁/σ₂), leaving uniform growth and moderate lengthening free (ours; 0 = off).
      contact_weight: weight of the contact regulariser ``w · geometry.contact_energy``: vertices apart in the source
        (≥ 2r) pay ``relu(1 − d/r)²`` for coming within r of each other, r = ``contact_radius`` × the source's mean
        edge length, so that a guide cannot fold a limb into the body (self-intersections; ours; 0 = off).
      camera: the camera distribution.
      raster: renderer settings; None = planned with ``plan_capacity`` before the loop.
    """

    representation: str = "laplacian"
    guidance: str = "clip"
    steps: int = 200
    learning_rate: float = 2.0e-5
    views: int = 8
    resolution: int | None = None
    guidance_weight: float = 1.0
    directional_weight: float = 0.0
    clip_background: str = "random"
    guidance_scale: float = 100.0
    t_range: tuple[float, float] = (0.02, 0.98)
    reference_ratio: float = 0.5
    reference_prompt: str = "same"
    sharing: Sharing = Sharing()
    reference_scale: float | None = None
    regularizer: str = "none"
    regularizer_weight: float = 0.0
    rotation_weight: float = 0.0
    shrink_weight: float = 0.0
    anisotropy_weight: float = 0.0
    anisotropy_limit: float = 2.0
    contact_weight: float = 0.0
    contact_radius: float = 1.0
    camera: CameraConfig = CameraConfig()
    raster: RasterSettings | None = None

    def __post_init__(self):
        def choice(name, options):
            if getattr(self, name) not in options:
                raise ValueError(f"{type(self).__name__}.{name}={getattr(self, name)!r} is not one of {options}")

        choice("representation", REPRESENTATIONS)
        choice("guidance", GUIDANCES)
        choice("regularizer", REGULARIZERS)
        choice("reference_prompt", REFERENCE_PROMPTS)
        choice("clip_background", CLIP_BACKGROUNDS)
        if not (isinstance(self.steps, int) and self.steps >= 0):
            raise ValueError(f"{type(self).__name__}.steps must be a non-negative integer, got {self.steps!r}")
        if not (isinstance(self.views, int) and self.views >= 1):
            raise ValueError(f"{type(self).__name__}.views must be a positive integer, got {self.views!r}")
        if self.resolution is not None and not (isinstance(self.resolution, int) and self.resolution >= 1):
            raise ValueError(f"{type(self).__name__}.resolution must be a positive integer or None, got {self.resolution!r}")
        for name in ("learning_rate", "guidance_weight", "guidance_scale"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{type(self).__name__}.{name} must be a positive finite number, got {v!r}")
        for name in ("directional_weight", "regularizer_weight", "rotation_weight", "shrink_weight", "anisotropy_weight", "contact_weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{type(self).__name__}.{name} must be a non-negative finite number, got {v!r}")
        if not (isinstance(self.anisotropy_limit, (int, float)) and math.isfinite(self.anisotropy_limit) and self.anisotropy_limit >= 1):
            raise ValueError(f"{type(self).__name__}.anisotropy_limit must be a finite number >= 1, got {self.anisotropy_limit!r}")
        if not (isinstance(self.contact_radius, (int, float)) and math.isfinite(self.contact_radius) and self.contact_radius > 0):
            raise ValueError(f"{type(self).__name__}.contact_radius must be a positive finite number, got {self.contact_radius!r}")
        lo, hi = self.t_range
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"{type(self).__name__}.t_range must satisfy 0 <= lo <= hi <= 1, got {self.t_range}")
        object.__setattr__(self, "t_range", (float(lo), float(hi)))
        if not 0.0 <= self.reference_ratio <= 1.0:
            raise ValueError(f"{type(self).__name__}.reference_ratio must lie in [0, 1], got {self.reference_ratio}")
        if self.regularizer != "none" and self.representation != "jacobian":
            raise ValueError(f"{type(self).__name__}: regularizer={self.regularizer!r} needs representation='jacobian'")
        if self.rotation_weight > 0 and self.representation != "jacobian":
            raise ValueError(f"{type(self).__name__}: rotation_weight needs representation='jacobian'")
        if self.reference_scale is not None and not (
            isinstance(self.reference_scale, (int, float)) and math.isfinite(self.reference_scale) and self.reference_scale >= 0
        ):
            raise ValueError(f"{type(self).__name__}.reference_scale must be None or a non-negative finite number, got {self.reference_scale!r}")
        if not isinstance(self.sharing, Sharing):
            raise ValueError(f"{type(self).__name__}.sharing must be a Sharing, got {type(self.sharing).__name__}")

    @property
    def uses_diffusion(self) -> bool:
        return self.guidance in ("sds", "pose_aligned")


@dataclasses.dataclass(frozen=True)
class Stage1Config(StageConfig):
    """Stage I: Laplacian coordinates + CLIP loss, Adam lr 2e-5, 200 steps (paper §5.1)."""


@dataclasses.dataclass(frozen=True)
class Stage2Config(StageConfig):
    """Stage II: Jacobians + pose-aligned SDS (s = 100, weight 100) + the paper's regulariser, lr 2.5e-3, 800 steps."""

    representation: str = "jacobian"
    guidance: str = "pose_aligned"
    steps: int = 800
    learning_rate: float = 2.5e-3
    guidance_weight: float = 100.0
    regularizer: str = "paper"
    regularizer_weight: float = 1.0e3


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A whole run: optional Stage I, Stage II, prompts' decoration and the seed.

    Attributes:
      stage1: Stage I's config, or None to skip it. stage2: Stage II's config.
      prompt_suffix: appended to each prompt for the diffusion model (MeshUp's ", a 3d rendering").
      negative_prompt: what CFG steers away from: its unconditional branch reads ``negative_prompt`` (with
        ``prompt_suffix``, as the prompts are read) instead of the empty prompt; "" = the plain unconditional of
        DeepFloyd-IF. Naming the source's species ("a horse") pushes each prompt away from what the mesh already is.
      negative_weight: how far the unconditional branch moves toward ``negative_prompt``, in [0, 1]: its T5 states
        are ``(1 - w) T5("") + w T5(negative_prompt)`` (1 = the negative prompt alone; no extra U-Net pass).
      base_prompt: the base prompt of the directional CLIP term and of ``reference_prompt="base"``.
      seed: per-prompt keys are ``fold_in(PRNGKey(seed), i)`` for prompt i.
    """

    stage1: Stage1Config | None = Stage1Config()
    stage2: Stage2Config = Stage2Config()
    prompt_suffix: str = ", a 3d rendering"
    negative_prompt: str = ""
    negative_weight: float = 1.0
    base_prompt: str = ""
    seed: int = 0

    def __post_init__(self):
        if self.stage1 is not None and not isinstance(self.stage1, StageConfig):
            raise ValueError(f"RunConfig.stage1 must be a Stage1Config or None, got {type(self.stage1).__name__}")
        if not isinstance(self.stage2, StageConfig):
            raise ValueError(f"RunConfig.stage2 must be a Stage2Config, got {type(self.stage2).__name__}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed not in SEEDS:
            raise ValueError(f"RunConfig.seed must be a 64-bit signed integer, got {self.seed!r}")
        if not isinstance(self.negative_prompt, str):
            raise ValueError(f"RunConfig.negative_prompt must be a string, got {self.negative_prompt!r}")
        w = self.negative_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0.0 <= float(w) <= 1.0:
            raise ValueError(f"RunConfig.negative_weight must be a number in [0, 1], got {w!r}")


def _presets() -> dict[str, RunConfig]:
    base = RunConfig()
    s2 = base.stage2
    return {
        "posealign": base,
        # TextDeformer: Jacobians + CLIP + mean((J − I)²), no Stage I (its lr 2.5e-3 is the paper's Stage II lr).
        "textdeformer": dataclasses.replace(
            base, stage1=None,
            stage2=dataclasses.replace(s2, guidance="clip", guidance_weight=1.0, regularizer="anchors", regularizer_weight=0.5),
        ),
        # MeshUp: Jacobians + plain SDS (s = 100, weight 100) + 5e4 · mean((J − I)²), no Stage I.
        "meshup": dataclasses.replace(
            base, stage1=None, stage2=dataclasses.replace(s2, guidance="sds", regularizer="anchors", regularizer_weight=5.0e4)
        ),
        "no_stage1": dataclasses.replace(base, stage1=None),
        "no_sharing": dataclasses.replace(base, stage2=dataclasses.replace(s2, guidance="sds")),
        "reference_at_t": dataclasses.replace(base, stage2=dataclasses.replace(s2, reference_ratio=1.0)),
        "stage1_jacobians": dataclasses.replace(
            base, stage1=dataclasses.replace(base.stage1, representation="jacobian", learning_rate=2.5e-3)
        ),
    }


PRESETS = tuple(_presets())


def preset(name: str) -> RunConfig:
    """The :class:`RunConfig` of a named preset: ``posealign`` (default), baselines and ablations (``PRESETS``)."""
    table = _presets()
    if name not in table:
        raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}")
    return table[name]
