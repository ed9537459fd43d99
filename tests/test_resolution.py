"""A stage's step moves vertices by the same amount whatever the mesh's resolution (Stage I's mass-normalised
Laplacian coordinates; Stage II's Jacobians): the same ellipsoid at 2,562 and 40,962 vertices, one step."""

import jax
import numpy as np
import pytest
import trimesh

from posealign_jax import pipeline as pl
from posealign_jax.geometry import mesh_from_arrays
from test_pipeline import snapshots  # noqa: F401  (the module fixture: tiny random snapshots written by torch)

RATIO_MAX = 2.0  # acceptance: per-step motion within 2x between ~2k and ~40k vertices


@pytest.fixture(scope="module")
def priors(snapshots):  # noqa: F811
    root, clip_dir = snapshots
    return pl.load_priors(diffusion=root, clip=clip_dir)


def _motion(priors, subdivisions: int, stage: int) -> float:
    ico = trimesh.creation.icosphere(subdivisions)
    mesh = mesh_from_arrays(ico.vertices * [1.0, 0.8, 0.6], ico.faces)
    s1, s2 = pl.Stage1Config(steps=1, views=2), pl.Stage2Config(steps=1, views=2)
    emb = pl.embed_prompts(priors, ["a giraffe"], config=pl.RunConfig(stage1=s1, stage2=s2, base_prompt="an animal"))
    out = pl.run_stage(mesh, priors, emb, config=s1 if stage == 1 else s2, key=jax.random.PRNGKey(3))
    return float(np.linalg.norm(out.vertices[0] - mesh.vertices, axis=1).max())


@pytest.mark.parametrize("stage", [1, 2])
def test_one_step_moves_a_coarse_and_a_fine_mesh_alike(priors, stage):
    coarse, fine = _motion(priors, 4, stage), _motion(priors, 6, stage)
    assert coarse > 0 and fine > 0
    assert max(coarse, fine) / min(coarse, fine) <= RATIO_MAX, (coarse, fine)


def test_mass_scale_is_one_on_average_at_the_reference_size():
    from posealign_jax.geometry import poisson_system

    ico = trimesh.creation.icosphere(3)
    system = poisson_system(ico.vertices, ico.faces)
    scale = np.asarray(pl.laplacian_mass_scale(system))
    np.testing.assert_allclose(scale.mean(), pl.LAPLACIAN_REFERENCE_VERTICES / system.n_vertices, rtol=1e-5)
    assert (scale > 0).all()
