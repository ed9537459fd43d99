"""``pipeline.run_job`` and ``python -m posealign_jax.run`` run the same job: the same settings (the tiny bundle's
recommendations applied in both), the same folder, identical meshes — for a random-weights bundle's 2 + 2 steps, and
for the embedded default job at 2 + 2 steps with the shipped tiny priors (the issue's acceptance; ~1 min)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from test_run_cli import PROMPTS, RECOMMENDED, SYSTEMS, args_for, build_bundle, read_obj, write_uv_obj

from posealign_jax import pipeline as pl
from posealign_jax import priors, run


def _same_meshes(a, b, slugs, names=("mesh.obj", "stage1.obj")):
    """Every prompt's meshes in folders a and b are identical (positions, UVs and faces, exactly)."""
    for slug in slugs:
        for name in names:
            for x, y in zip(read_obj(a / slug / name), read_obj(b / slug / name)):
                np.testing.assert_array_equal(x, y, err_msg=f"{slug}/{name}")


def _settings(out):
    cfg = json.loads((out / "config.json").read_text())
    return cfg["fingerprint"], cfg["settings"], cfg["value_origin"]


@pytest.mark.filterwarnings("ignore::posealign_jax.priors.TrialPriorsWarning")  # a random bundle is no trained one
def test_run_job_and_the_cli_give_identical_meshes(tmp_path):
    bundle, mesh = build_bundle(tmp_path / "bundle"), write_uv_obj(tmp_path / "creature.obj")
    cli_out, lib_out = tmp_path / "cli", tmp_path / "lib"
    assert run.main(args_for(bundle, mesh, cli_out), systems=SYSTEMS) == 0
    job = pl.Job(mesh=mesh, prompts=PROMPTS, model=str(bundle), clip="tiny", picture_size=32, turntable_frames=4,
                 score_views=4, evaluator_views=2, checkpoint_every=1)
    result = pl.run_job(job, lib_out, systems=SYSTEMS)
    assert result.status == "done" and result.failures == [] and result.vertices.shape[0] == len(PROMPTS)
    # the bundle's recommendations reach the library's job as they reach the command line's
    s2 = result.config.stage2
    assert (result.config.stage1.steps, s2.steps, s2.views, s2.resolution, s2.guidance_scale) == (
        RECOMMENDED["stage1_steps"], RECOMMENDED["stage2_steps"], RECOMMENDED["stage2_views"], RECOMMENDED["resolution"],
        RECOMMENDED["guidance_scale"])
    assert _settings(lib_out) == _settings(cli_out)
    slugs = pl.prompt_slugs(PROMPTS)
    _same_meshes(cli_out, lib_out, slugs)
    for slug, m in zip(slugs, result.metrics):
        assert json.loads((lib_out / slug / "metrics.json").read_text())["steps_run"] == m["steps_run"] == {"stage1": 2, "stage2": 2}
    # the library's folder is a run folder like any other: the command line resumes it (nothing left to do)
    assert run.main(args_for(bundle, mesh, lib_out, "--resume"), systems=SYSTEMS) == 0
    _same_meshes(cli_out, lib_out, slugs)


def test_bad_input_to_run_job_is_a_job_error_and_touches_nothing(tmp_path):
    out = tmp_path / "out"
    for job, match in ((pl.Job(views=0), "--views 0"), (pl.Job(guidance_scale=-1.0), "--guidance-scale"),
                       (pl.Job(prompts=()), "at least one --prompt"), (pl.Job(preset="nope"), "preset 'nope'")):
        with pytest.raises(pl.JobError, match=match):
            pl.run_job(job, out)
        assert not out.exists()


@pytest.mark.skipif(not (priors.bundle_root("tiny") / priors.MANIFEST).is_file(), reason="the tiny priors are not shipped")
def test_the_default_job_at_2_plus_2_steps_is_the_same_from_the_library_and_the_cli(tmp_path):
    options = dict(picture_size=32, turntable_frames=2, score_views=0, evaluator_views=0)
    flags = ["--stage1-steps", "2", "--stage2-steps", "2", "--picture-size", "32", "--turntable-frames", "2",
             "--score-views", "0", "--evaluator-views", "0", "--quiet"]
    assert run.main([*flags, "--out", str(tmp_path / "cli")], systems=SYSTEMS) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", priors.TrialPriorsWarning)  # the shipped bundle may be a trial one
        result = pl.run_job(pl.Job(stage1_steps=2, stage2_steps=2, **options), tmp_path / "lib", systems=SYSTEMS)
    recommended = json.loads((tmp_path / "cli" / "config.json").read_text())["recommended"]
    assert result.config.stage2.guidance_scale == recommended.get("guidance_scale", pl.Stage2Config().guidance_scale)
    assert _settings(tmp_path / "lib") == _settings(tmp_path / "cli")
    _same_meshes(tmp_path / "cli", tmp_path / "lib", pl.prompt_slugs(pl.DEFAULT_PROMPTS))

