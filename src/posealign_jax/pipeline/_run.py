"""The two stages with their defaults, and a whole run (Stage I then Stage II) for several prompts."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import numpy as np

from ..geometry import Mesh, PoissonSystem, Region, poisson_system
from ._config import RunConfig, Stage1Config, Stage2Config
from ._priors import Priors, PromptEmbeddings, embed_prompts
from ._stage import StageResult, run_stage


def stage1(mesh: Mesh, priors: Priors, prompts: PromptEmbeddings, *, key, config: Stage1Config = Stage1Config(), **options) -> StageResult:
    """Stage I: Laplacian coordinates + CLIP loss (paper defaults); ``options`` as for :func:`run_stage`."""
    return run_stage(mesh, priors, prompts, config=config, key=key, **options)


def stage2(mesh: Mesh, priors: Priors, prompts: PromptEmbeddings, *, key, config: Stage2Config = Stage2Config(), **options) -> StageResult:
    """Stage II: Jacobians + pose-aligned SDS + regulariser (paper defaults); pass Stage I's ``init_vertices``."""
    return run_stage(mesh, priors, prompts, config=config, key=key, **options)


@dataclasses.dataclass(frozen=True)
class RunResult:
    """Both stages' results; ``vertices`` (P, V, 3) are the final meshes in the normalised frame."""

    config: RunConfig
    prompts: PromptEmbeddings
    stage1: StageResult | None
    stage2: StageResult

    @property
    def vertices(self) -> np.ndarray:
        return self.stage2.vertices

    @property
    def failures(self) -> list[str]:
        return (self.stage1.failures if self.stage1 is not None else []) + self.stage2.failures


def stage_key(seed: int, stage: int):
    """The key of stage 1 or 2 of a run with ``seed`` (prompt i then uses ``fold_in(stage_key, i)``)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), stage)


def run(
    mesh: Mesh,
    priors: Priors,
    prompts: Sequence[str] | PromptEmbeddings,
    *,
    config: RunConfig = RunConfig(),
    system: PoissonSystem | None = None,
    devices=None,
    region: Region | None = None,
    concepts=None,
) -> RunResult:
    """Deform ``mesh`` toward every prompt: Stage I (if configured) then Stage II, all prompts in one vmap.

    Prompts are embedded once (:func:`embed_prompts`); one Poisson system serves both stages. A prompt whose
    Stage I hit a non-finite value goes into Stage II from its last good Stage I mesh. ``region``
    (:func:`~posealign_jax.geometry.region_mask`, any preset): only it deforms, in both stages; vertices outside
    it keep their source positions exactly (``system``, when given, must be built with ``fixed=region.fixed``).
    ``concepts`` (name -> ``guidance.Concept``): what each ``<name>`` in the prompts stands for (:func:`embed_prompts`).
    """
    emb = prompts if isinstance(prompts, PromptEmbeddings) else embed_prompts(priors, prompts, config=config, concepts=concepts)
    if system is None:
        system = poisson_system(np.asarray(mesh.vertices, np.float64), mesh.faces, fixed=None if region is None else region.fixed)
    r1 = None
    init = None
    if config.stage1 is not None:
        r1 = stage1(mesh, priors, emb, key=stage_key(config.seed, 1), config=config.stage1, system=system, devices=devices,
                    region=region)
        init = r1.vertices
    r2 = stage2(mesh, priors, emb, key=stage_key(config.seed, 2), config=config.stage2, init_vertices=init, system=system,
                devices=devices, region=region)
    return RunResult(config=config, prompts=emb, stage1=r1, stage2=r2)
