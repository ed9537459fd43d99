"""``python -m posealign_jax.evaluate`` in-process: a run folder (metrics finite, equal to the run's own metrics.json),
explicit meshes against hand-computed values (volume of a scaled copy, curvature of a similar mesh), the error policy,
LPIPS from a weights file (zero for an identical mesh, positive for a moved one), ``--help``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_run_cli import PROMPTS, SYSTEMS, args_for, build_bundle, read_obj, write_uv_obj

from posealign_jax import evaluate, metrics, run


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A random tiny bundle, a UV creature OBJ and a zero-step run folder of it (no optimisation to compile)."""
    root = tmp_path_factory.mktemp("evaluate_cli")
    bundle, mesh = build_bundle(root / "bundle"), write_uv_obj(root / "creature.obj")
    out = root / "run"
    assert run.main(args_for(bundle, mesh, out, "--stage1-steps", "0", "--stage2-steps", "0"), systems=SYSTEMS) == 0
    return {"bundle": bundle, "mesh": mesh, "run": out, "root": root}


def write_moved_copy(path, source, *, scale: float, shift, permute: bool = True):
    """The source OBJ scaled by ``scale`` about the origin and moved by ``shift``, its vertex lines permuted (faces
    re-indexed), so that only the face corners tie it to the source."""
    v, uv, f = read_obj(source)
    order = np.random.default_rng(0).permutation(len(v)) if permute else np.arange(len(v))
    inverse = np.argsort(order)
    v2 = (v * scale + np.asarray(shift))[order]
    lines = [f"v {x:.12g} {y:.12g} {z:.12g}\n" for x, y, z in v2] + [f"vt {a:.9g} {b:.9g}\n" for a, b in uv[order]]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}\n" for a, b, c in inverse[f] + 1]
    path.write_text("".join(lines))
    return path


def test_evaluate_a_run_folder(files, tmp_path, capsys):
    out_json = tmp_path / "eval.json"
    argv = ["--run", str(files["run"]), "--views", "4", "--evaluator-views", "2", "--json", str(out_json)]
    assert evaluate.main(argv) == 0
    doc = json.loads(out_json.read_text())
    assert [r["prompt"] for r in doc["results"]] == PROMPTS and doc["lpips"] is None
    assert any("LPIPS skipped" in n and "--lpips FILE" in n for n in doc["notes"])
    for r in doc["results"]:
        for key in ("clip_score", "clip_score_source", "gaussian_curvature_similarity", "mean_aspect_ratio",
                    "self_intersection_ratio", "volume_ratio", "species_accuracy", "pose_kept"):
            assert r[key] is not None and np.isfinite(r[key]), key
        # zero steps: the deformed mesh is the source
        np.testing.assert_allclose([r["gaussian_curvature_similarity"], r["volume_ratio"]], [1.0, 1.0], atol=1e-6)
        np.testing.assert_allclose(r["clip_score"], r["clip_score_source"], atol=1e-5)
        # the run wrote the same metrics (one implementation, the same cameras)
        m = json.loads((files["run"] / run.slugify(r["prompt"]) / "metrics.json").read_text())
        for key in ("clip_score", "volume_ratio", "mean_aspect_ratio", "species_accuracy", "pose_kept"):
            np.testing.assert_allclose(r[key], m[key], atol=1e-4, err_msg=key)
    table = capsys.readouterr().out
    assert "curv.sim" in table and "a giraffe" in table and "a pig" in table
    # the JSON is never overwritten silently
    assert evaluate.main(argv) == 2
    assert "already exists" in capsys.readouterr().err


def test_evaluate_explicit_meshes_against_hand_computed_values(files, tmp_path, capsys):
    scaled = write_moved_copy(tmp_path / "scaled.obj", files["mesh"], scale=1.1, shift=(0.5, -2.0, 1.0))
    same = write_moved_copy(tmp_path / "same.obj", files["mesh"], scale=1.0, shift=(0.0, 0.0, 0.0))
    argv = ["--source", str(files["mesh"]), "--mesh", str(scaled), "--prompt", "a giraffe", "--deformed", str(same),
            "--prompt", "a pig", "--clip", "none", "--evaluator", "none", "--json", str(tmp_path / "e.json")]
    assert evaluate.main(argv) == 0
    big, ident = json.loads((tmp_path / "e.json").read_text())["results"]
    np.testing.assert_allclose(big["volume_ratio"], 1.1**3, rtol=1e-6)  # a similar copy: volume × s³, curvature kept
    np.testing.assert_allclose(big["gaussian_curvature_similarity"], 1.0, atol=1e-9)
    np.testing.assert_allclose(big["mean_aspect_ratio"], big["source_mean_aspect_ratio"], rtol=1e-6)
    np.testing.assert_allclose(ident["volume_ratio"], 1.0, rtol=1e-9)
    assert big["self_intersection_ratio"] == big["source_self_intersection_ratio"] == 0.0
    assert big.get("clip_score") is None and big.get("species_accuracy") is None
    # a similar copy is as clean as the source; its volume gate uses the source (no evaluator here)
    assert big["gates"]["clean"] and big["gates"]["volume_reference"] == "source"
    np.testing.assert_allclose(big["normalized_volume_ratio"], 1.0, rtol=1e-6)
    v0 = metrics.signed_volume(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]), np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    np.testing.assert_allclose(v0, 1 / 6)  # the unit tetrahedron, outward-oriented


def test_evaluate_bad_input_is_one_line_and_exit_2(files, tmp_path, capsys):
    import trimesh

    other = tmp_path / "sphere.obj"
    trimesh.creation.icosphere(2).export(other)
    not_run = tmp_path / "not_run"
    not_run.mkdir()
    cases = [
        (["--source", str(files["mesh"]), "--mesh", str(other), "--mesh", str(other), "--prompt", "a pig"], "one prompt per mesh"),
        (["--source", str(tmp_path / "nope.obj"), "--mesh", str(other), "--prompt", "a pig"], "file not found"),
        (["--source", str(files["mesh"]), "--mesh", str(other), "--prompt", "a pig", "--clip", "none"], "not a deformation of the source"),
        (["--source", str(files["mesh"]), "--mesh", str(files["mesh"]), "--prompt", ""], "prompt 1 is empty"),
        (["--run", str(not_run)], "config.json"),
        (["--run", str(files["run"]), "--source", str(files["mesh"])], "not both"),
        (["--source", str(files["mesh"]), "--mesh", str(files["mesh"]), "--prompt", "a pig", "--clip", str(not_run)], "--clip"),
        (["--source", str(files["mesh"]), "--mesh", str(files["mesh"]), "--prompt", "a pig", "--clip", "none",
          "--evaluator", str(not_run)], "not a tiny bundle"),
    ]
    for argv, expected in cases:
        assert evaluate.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("evaluate: error:") and expected in err, (argv, err)


def test_evaluate_an_unwritable_json_is_refused_before_any_work(files, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(evaluate, "compute_metrics", lambda *a, **k: pytest.fail("metrics computed before --json was checked"))
    plain = tmp_path / "plain.txt"
    plain.write_text("mine")
    (tmp_path / "folder").mkdir()
    base = ["--source", str(files["mesh"]), "--mesh", str(files["mesh"]), "--prompt", "a pig", "--clip", "none", "--evaluator", "none"]
    for target in (Path("/proc/x/e.json"), plain / "e.json", plain / "sub" / "e.json", tmp_path / "folder"):
        assert evaluate.main([*base, "--json", str(target), "--overwrite"]) == 2, target
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("evaluate: error:") and f"--json {target}" in err, err
    assert plain.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["folder", "plain.txt"]
    assert not any((tmp_path / "folder").iterdir())
    # folders missing above a writable --json are created; on a later error the empty ones are removed again
    deep = tmp_path / "new" / "deeper" / "e.json"
    assert evaluate.main(["--source", str(tmp_path / "nope.obj"), "--mesh", str(files["mesh"]), "--prompt", "a pig",
                          "--json", str(deep)]) == 2
    assert "file not found" in capsys.readouterr().err and not (tmp_path / "new").exists()


def test_evaluate_notes_a_prompt_outside_the_tiny_world(files, tmp_path, capsys):
    """run refuses "a cat" with the tiny priors; evaluate measures its other metrics and says why species/pose are not."""
    mesh = str(files["mesh"])
    argv = ["--source", mesh, "--mesh", mesh, "--prompt", "a cat", "--mesh", mesh, "--prompt", "a pig", "--clip", "none",
            "--evaluator", str(files["bundle"]), "--evaluator-views", "2", "--json", str(tmp_path / "e.json")]
    assert evaluate.main(argv) == 0
    out = capsys.readouterr().out
    notes = [line for line in out.splitlines() if line.startswith("note: species and pose not measured")]
    assert len(notes) == 1 and "prompt 1" in notes[0] and "'a cat'" in notes[0] and "giraffe" in notes[0], out
    cat, pig = json.loads((tmp_path / "e.json").read_text())["results"]
    assert cat["species"] is None and cat.get("species_accuracy") is None and np.isfinite(cat["volume_ratio"])
    assert pig["species"] == "pig" and pig["species_accuracy"] is not None


def _random_lpips_weights(path, *, seed: int = 0):
    """Random AlexNet-trunk LPIPS weights in lpips.LPIPS's state-dict layout (non-negative linear layers)."""
    from safetensors.numpy import save_file

    from posealign_jax.models._lpips import _expected

    rng = np.random.default_rng(seed)
    sd = {}
    for k, shape in _expected("alex").items():
        fan_in = int(np.prod(shape[1:])) if len(shape) > 1 else 1
        w = rng.normal(0, (2.0 / fan_in) ** 0.5, shape) if k.startswith("net.") else rng.uniform(0, 0.1, shape)
        sd[k] = (np.abs(w) if k.startswith("lin") else w).astype(np.float32)
    save_file(sd, str(path))
    return path


def test_evaluate_lpips_from_a_weights_file(files, tmp_path, capsys):
    weights = _random_lpips_weights(tmp_path / "lpips_alex.safetensors")
    moved = write_moved_copy(tmp_path / "moved.obj", files["mesh"], scale=1.0, shift=(0.0, 0.0, 0.0))
    v, uv, f = read_obj(moved)
    v[:, 1] += 0.3 * np.sin(3.0 * v[:, 0])  # a bend: the renders differ
    moved.write_text("".join([f"v {x:.12g} {y:.12g} {z:.12g}\n" for x, y, z in v] + [f"vt {a:.9g} {b:.9g}\n" for a, b in uv]
                             + [f"f {a}/{a} {b}/{b} {c}/{c}\n" for a, b, c in f + 1]))
    base = ["--source", str(files["mesh"]), "--mesh", str(files["mesh"]), "--prompt", "a pig", "--mesh", str(moved), "--prompt",
            "a giraffe", "--clip", "none", "--evaluator", "none", "--lpips", str(weights), "--lpips-views", "3", "--lpips-size", "64"]
    assert evaluate.main([*base, "--json", str(tmp_path / "l.json")]) == 0
    doc = json.loads((tmp_path / "l.json").read_text())
    same, bent = doc["results"]
    assert doc["lpips"] == {"weights": str(weights), "net": "alex", "views": 3, "size": 64}
    assert not any("LPIPS skipped" in n for n in doc["notes"])
    assert abs(same["lpips"]) < 1e-6 and bent["lpips"] > 1e-4 and same["lpips_views"] == 3
    assert "LPIPS" in capsys.readouterr().out
    assert evaluate.main([*base, "--lpips-size", "16"]) == 2
    assert "at least 32 px" in capsys.readouterr().err
    pickled = tmp_path / "alex.pth"
    pickled.write_bytes(b"x")
    assert evaluate.main([*base[:-6], "--lpips", str(pickled)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pickled torch file" in err and "save_model" in err


def test_evaluate_help_names_lpips(capsys):
    assert evaluate.main(["--help"]) == 0
    text = capsys.readouterr().out
    assert "--lpips FILE" in text and "none are shipped" in text and "--run" in text and "(default 180)" in text


def test_clean_mesh_gates_fail_each_on_its_own_figure():
    from posealign_jax.priors import world

    m = world.make_creature("pig", "standing", seed=world.HELD_OUT.seed_start, target_faces=800)
    V0, F = np.asarray(m.vertices, np.float64), np.asarray(m.faces)
    gates = lambda V, **kw: metrics.clean_mesh_gates(metrics.quality_metrics(V0, V, F), **kw)  # noqa: E731
    assert gates(V0)["clean"] and gates(V0 * 3.0)["clean"]  # a scaled copy: same shape, same normalised volume
    # a 6x stretch along the longest side: the faces' aspect ratios grow, and the normalised volume shrinks ~36x
    stretch = np.ones(3)
    stretch[np.argmax(np.ptp(V0, axis=0))] = 6.0
    stretched = gates(V0 * stretch)
    assert not stretched["aspect"] and not stretched["volume"] and stretched["self_intersection"] and not stretched["clean"]
    # the mesh folded through itself: the x > 0 half mirrored onto the x < 0 side
    folded = V0.copy()
    folded[:, 0] = -np.abs(folded[:, 0]) * 0.5
    g = gates(folded)
    assert not g["self_intersection"] and not g["clean"]
    # the volume band is about the given reference: the source is a good result only if the reference is near 1
    assert gates(V0, reference_volume_ratio=1.9, reference="world")["volume"]
    assert not gates(V0, reference_volume_ratio=2.1, reference="world")["volume"]
    assert gates(V0, reference_volume_ratio=2.1, reference="world")["volume_reference"] == "world"


def test_world_volume_reference_is_held_out_creatures_of_the_species_and_pose():
    from posealign_jax.priors import world

    src = world.make_creature("dachshund", "sitting", seed=world.HELD_OUT.seed_start, target_faces=800)
    v0 = metrics.signed_volume(metrics._unit_box(src.vertices), np.asarray(src.faces))
    pig, giraffe = (metrics.world_volume_ratio(s, "sitting", v0, n=2) for s in ("pig", "giraffe"))
    assert pig > giraffe > 1.0  # a pig fills its box more than a giraffe, and both more than a dachshund
