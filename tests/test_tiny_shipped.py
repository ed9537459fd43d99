"""The shipped tiny priors: they load through ``priors.load("tiny")`` and reproduce their recorded smoke metrics."""

import json
import warnings

import numpy as np
import pytest

from posealign_jax import priors
from posealign_jax.priors import _bundle, world
from posealign_jax.priors._eval_priors import smoke_metrics

from conftest import REPO


@pytest.fixture(scope="module")
def tiny():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", priors.TrialPriorsWarning)
        return priors.load("tiny")


def test_shipped_bundle_is_complete_and_small(tiny):
    root = _bundle.SHIPPED / "tiny"
    manifest = json.loads((root / _bundle.MANIFEST).read_text())
    assert manifest["status"] in ("trained", "trial")
    assert set(manifest["files"]) == set(_bundle.bundle_files(root))
    total = sum((root / f).stat().st_size for f in manifest["files"])
    assert total <= 30 * 2**20, f"the shipped bundle is {total / 2**20:.1f} MB (limit 30 MB)"
    for key in ("training", "data", "held_out_metrics", "recommended", "smoke_metrics"):
        assert manifest[key], key
    assert tiny.resolution == manifest["recommended"]["resolution"]
    assert tiny.is_trial == (manifest["status"] != "trained")
    with pytest.raises(ValueError, match="giraffe, pig, dachshund, horse, elephant, teddy bear"):
        tiny.check_prompts(["a zebra"])


def test_shipped_weights_reproduce_the_recorded_smoke_metrics(tiny):
    manifest = tiny.manifest
    rec = manifest["smoke_metrics"]
    path = REPO / rec["file"]
    assert _bundle.sha256(path) == rec["sha256"], f"{path} differs from the one the MANIFEST's metrics were measured on"
    with np.load(path) as z:
        smoke = {k: z[k] for k in z.files}
    got = smoke_metrics(tiny, smoke)
    n = rec["n_images"]
    for k in ("evaluator_species_accuracy", "evaluator_pose_accuracy", "clip_zero_shot_top1"):
        assert abs(got[k] - rec[k]) <= 1.0 / n + 1e-9, (k, got[k], rec[k])  # at most one image flips (float noise)
    np.testing.assert_allclose(got["if_eps_mse"], rec["if_eps_mse"], rtol=1e-3)
    # the smoke set is held out: its individuals' seeds are HELD_OUT seeds, outside every training split
    held = set(world.HELD_OUT.seeds)
    assert set(smoke["white_seed"].tolist()) <= held and set(smoke["random_seed"].tolist()) <= held
    assert not held & (set(world.PRIOR_TRAIN.seeds) | set(world.EVALUATOR_TRAIN.seeds) | set(world.CLIP_TRAIN.seeds))
