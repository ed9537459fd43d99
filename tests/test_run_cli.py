"""``python -m posealign_jax.run`` in-process (one JAX compilation shared by every test): outputs, zero steps, resume,
the output-folder policy, bad input and non-finite values (one line on stderr, exit 2), ``--help``.

The priors are a random-weights tiny bundle at 16² whose MANIFEST recommends 2 + 2 steps at 1 view, and the mesh a
~600-face creature written as a UV-textured OBJ in a frame other than the normalised one.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from posealign_jax import metrics, priors, run
from posealign_jax.pipeline import _job as job_module  # the job's own module: its load_models is replaced below
from posealign_jax.priors import world

RES = 16
RECOMMENDED = {"resolution": RES, "stage1_steps": 2, "stage2_steps": 2, "stage1_views": 1, "stage2_views": 1, "guidance_scale": 10.0}
PROMPTS = ["a giraffe", "a pig"]
ZERO_STEP_RTOL = 1e-6  # acceptance: zero steps give back the input mesh (original frame)
RESUME_TOL = 1e-5  # acceptance: resumed == uninterrupted
# One Poisson system per mesh for every in-process run: jitted steps hash the host factorisation by identity, so a
# fresh system per call would recompile both stages each time.
SYSTEMS: dict = {}


def main(argv) -> int:
    return run.main(argv, systems=SYSTEMS)


def _own_tokens(tokenize, prompt: str) -> list[int]:
    """Token ids of ``prompt`` that no other prompt of the run (nor the empty or base prompt) uses."""
    ids = lambda texts: set(np.asarray(tokenize(texts)).ravel().tolist())  # noqa: E731
    own = ids([prompt, prompt + ", a 3d rendering"])
    others = ids([p for p in PROMPTS if p != prompt] + [p + ", a 3d rendering" for p in PROMPTS if p != prompt] + ["", ", a 3d rendering"])
    assert own - others, f"{prompt!r} has no token of its own"
    return sorted(own - others)


def build_bundle(path, *, nan_in: str | None = None, nan_prompt: str = "a pig"):
    """A random tiny bundle (the layout ``priors.load`` reads). ``nan_in="clip"`` / ``"t5"``: the embeddings of
    ``nan_prompt``'s own tokens are NaN in CLIP (its Stage I loss is NaN) or in the T5 (its Stage II SDS is NaN)."""
    from posealign_jax.models import CLIP, T5Encoder, clip_from_config, t5_from_config, unet_from_config
    from posealign_jax.priors import _train_clip as tc
    from posealign_jax.priors import _train_diffusion as td
    from posealign_jax.priors._evaluator import EvaluatorConfig, init_evaluator
    from posealign_jax.priors._vocab import build_clip_tokenizer, build_t5_tokenizer

    def poison(params, keys, rows):
        if not keys:
            return {**params, "embedding": params["embedding"].at[jnp.asarray(rows)].set(jnp.nan)}
        return {**params, keys[0]: poison(params[keys[0]], keys[1:], rows)}

    clip_cfg = tc.ClipTrainConfig(width=32, vision_layers=1, text_layers=1, heads=2, projection_dim=16)
    if_cfg = td.DiffusionTrainConfig(block_out_channels=(16, 32), attention_head_dim=16, cross_attention_dim=32, text_width=16,
                                     text_heads=2, text_ff=32, text_layers=1, max_length=32)
    clip_tok, t5_tok = build_clip_tokenizer(max_length=24), build_t5_tokenizer(max_length=32)
    unet = unet_from_config(td.unet_config(if_cfg, resolution=RES), key=jax.random.PRNGKey(0))
    t5 = t5_from_config(td.t5_config(if_cfg, vocab_size=int(t5_tok._sp.GetPieceSize())), key=jax.random.PRNGKey(1))
    t5_params = t5.params
    if nan_in == "t5":
        t5_params = poison(t5_params, ["shared"], _own_tokens(lambda t: t5_tok(t)[0], nan_prompt))
    t5 = T5Encoder(params=t5_params, config=t5.config, tokenizer=t5_tok)
    arch = tc.tiny_clip_config(clip_cfg, resolution=RES, vocab_size=len(clip_tok.vocab), bos=clip_tok.vocab[clip_tok.bos_token],
                               eos=clip_tok.eos_token_id)
    clip_params = clip_from_config(arch, key=jax.random.PRNGKey(2)).params
    if nan_in == "clip":
        clip_params = poison(clip_params, ["text_model", "embeddings", "token_embedding"], _own_tokens(clip_tok, nan_prompt))
    clip = CLIP(params=clip_params, config=arch, tokenizer=clip_tok)
    evaluator = init_evaluator(EvaluatorConfig(widths=(8,), hidden=8, resolution=RES), key=jax.random.PRNGKey(3))
    priors.save_bundle(path, unet=unet, text_encoder=t5, clip=clip, evaluator=evaluator, scheduler_config=td.scheduler_config(if_cfg),
                       status="random", metrics={"note": "random weights"}, training={}, data={}, recommended=RECOMMENDED)
    return path


def write_uv_obj(path, *, faces: int = 600):
    """A small creature as an OBJ with per-vertex UVs, scaled and moved out of the normalised frame; returns the path."""
    mesh = world.make_creature("teddy_bear", "sitting", seed=world.HELD_OUT.seed_start, target_faces=faces)
    V = np.asarray(mesh.vertices) * 2.5 + np.array([0.3, -1.0, 4.0])
    uv = (V[:, [0, 2]] - V[:, [0, 2]].min(0)) / np.ptp(V[:, [0, 2]], axis=0)
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in V] + [f"vt {u:.9g} {w:.9g}\n" for u, w in uv]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}\n" for a, b, c in np.asarray(mesh.faces) + 1]
    path.write_text("".join(lines))
    return path


def read_obj(path):
    """(positions (n, 3), uvs (m, 2), faces (F, 3) 0-based position indices) of a triangle OBJ."""
    v, vt, f = [], [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            v.append([float(x) for x in parts[1:4]])
        elif parts[0] == "vt":
            vt.append([float(x) for x in parts[1:3]])
        elif parts[0] == "f":
            f.append([int(c.split("/")[0]) - 1 for c in parts[1:4]])
    return np.array(v), np.array(vt), np.array(f)


def corners(path):
    """(F, 3, 3) face-corner positions of an OBJ (independent of its vertex order)."""
    v, _, f = read_obj(path)
    return v[f]


def args_for(bundle, mesh, out, *extra, prompts=PROMPTS):
    return ["--mesh", str(mesh), "--out", str(out), "--model", str(bundle), "--clip", "tiny",
            *[a for p in prompts for a in ("--prompt", p)], "--picture-size", "32", "--turntable-frames", "4",
            "--score-views", "4", "--evaluator-views", "2", "--checkpoint-every", "1", "--quiet", *extra]


def one_error_line(err: str) -> str:
    """The stderr of a failed call: exactly one ``run: error:`` line, no traceback; returns it."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("run: error:")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("run_cli")
    return {"bundle": build_bundle(root / "bundle"), "mesh": write_uv_obj(root / "creature.obj"), "root": root}


# The fast tests optimise Stage I only (--stage2-steps 0: Stage II is then the identity and never compiles); the slow
# test at the end runs both stages (the bundle's recommended 2 + 2 steps) through the same checks.
STAGE1_ONLY = ("--stage2-steps", "0")


@pytest.fixture(scope="module")
def stage1_run(files):
    """An uninterrupted run: 2 prompts, 2 Stage I steps at 1 view (the bundle's recommendation), no Stage II steps."""
    out = files["root"] / "stage1"
    assert main(args_for(files["bundle"], files["mesh"], out, *STAGE1_ONLY)) == 0
    return out


def check_outputs(out, files, *, steps):
    """Every file of a finished run exists and is valid; returns the parsed metrics per prompt."""
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["tool"] == "posealign_jax.run" and cfg["status"] == "done" and cfg["failures"] == []
    assert cfg["settings"]["prompts"] == PROMPTS and cfg["settings"]["preset"] == "posealign" and "jax" in cfg["versions"]
    s1, s2 = cfg["settings"]["run_config"]["stage1"], cfg["settings"]["run_config"]["stage2"]
    assert (s1["steps"], s2["steps"]) == steps
    assert (s1["views"], s1["resolution"], s2["views"], s2["resolution"], s2["guidance_scale"]) == (1, RES, 1, RES, 10.0)
    assert cfg["value_origin"]["stage1.steps"] == "recommended" and cfg["value_origin"]["stage2.views"] == "recommended"
    assert (out / "source.obj").is_file() and (out / "checkpoints" / "stage1.npz").is_file()
    src_v, src_uv, src_f = read_obj(files["mesh"])
    metrics = {}
    for slug, prompt in zip(("a_giraffe", "a_pig"), PROMPTS):
        folder = out / slug
        v, uv, f = read_obj(folder / "mesh.obj")
        assert f.shape == src_f.shape and uv.shape == src_uv.shape
        np.testing.assert_allclose(uv[f], src_uv[src_f], atol=1e-8)  # UVs kept, corner for corner
        assert np.isfinite(v).all() and np.abs(corners(folder / "mesh.obj") - corners(files["mesh"])).max() > 0
        assert corners(folder / "stage1.obj").shape == src_v[src_f].shape
        for name, size in (("renders.png", (96 + 4 * 32, 36 + 3 * 32)), ("loss.png", None)):
            with Image.open(folder / name) as img:
                img.verify()
            with Image.open(folder / name) as img:
                assert img.format == "PNG" and (size is None or img.size == size)
        with Image.open(folder / "turntable.gif") as gif:
            assert gif.format == "GIF" and gif.n_frames == 4 and gif.size == (32, 32)
        m = json.loads((folder / "metrics.json").read_text())
        assert m["prompt"] == prompt and m["failed"] is False and m["steps_run"] == dict(zip(("stage1", "stage2"), steps))
        for key in ("gaussian_curvature_similarity", "mean_aspect_ratio", "self_intersection_ratio", "volume_ratio", "clip_score",
                    "clip_score_source"):
            assert np.isfinite(m[key]), key
        assert m["species"] == world.parse_species(prompt) and 0 <= m["species_accuracy"] <= 1 and 0 <= m["pose_kept"] <= 1
        assert m["source_pose"] in world.POSES and m["wall_time_s"]["stage1"] > 0
        assert json.loads((folder / "config.json").read_text())["prompt"] == prompt
        metrics[slug] = m
    return metrics


def test_run_writes_every_output(stage1_run, files):
    check_outputs(stage1_run, files, steps=(2, 0))
    # Stage II ran no step: the final mesh is Stage I's
    np.testing.assert_allclose(corners(stage1_run / "a_pig" / "mesh.obj"), corners(stage1_run / "a_pig" / "stage1.obj"), atol=1e-7)


def test_zero_steps_give_back_the_input_mesh(files, capsys):
    out = files["root"] / "zero"
    zero = ("--stage1-steps", "0", "--stage2-steps", "0")
    assert main(args_for(files["bundle"], files["mesh"], out, *zero)) == 0
    src = corners(files["mesh"])
    scale = np.ptp(src.reshape(-1, 3), axis=0).max()
    for name in ("mesh.obj", "stage1.obj"):
        got = corners(out / "a_pig" / name)
        assert np.abs(got - src).max() <= ZERO_STEP_RTOL * scale, name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["value_origin"]["stage1.steps"] == "flag" and cfg["settings"]["run_config"]["stage1"]["steps"] == 0
    # zero steps: the mesh is the source, so its triangles pass; its volume is judged against the prompted species'
    # held-out creatures in the pose the evaluator voted for the source
    for slug in ("a_giraffe", "a_pig"):
        gates = json.loads((out / slug / "metrics.json").read_text())["gates"]
        assert gates["aspect"] and gates["self_intersection"], gates
        assert gates["volume_reference"].startswith("world:" + slug[2:] + "/"), gates
        np.testing.assert_allclose(gates["volume_vs_reference"], 1.0 / gates["reference_volume_ratio"], rtol=1e-6)
        assert gates["volume"] == (0.5 <= gates["volume_vs_reference"] <= 2.0) and gates["clean"] == gates["volume"]
    # Stage II's SDS settings are flags, recorded in the resolved config
    sds = ("--t-range", "0.1,0.5", "--reference-ratio", "0.25", "--sharing-bias", "1.5", "--stage2-lr", "1e-3",
           "--regularizer-weight", "7", "--rotation-weight", "40", "--stage1-lr", "3e-5", "--stage1-shrink-weight", "2",
           "--stage2-shrink-weight", "5", "--stage1-anisotropy-weight", "3", "--stage2-anisotropy-weight", "9",
           "--reference-scale", "6", "--stage1-contact-weight", "4", "--stage2-contact-weight", "8",
           "--negative-prompt", "a horse", "--negative-weight", "0.3")
    out2 = files["root"] / "zero_sds_flags"
    assert main(args_for(files["bundle"], files["mesh"], out2, *zero, *sds)) == 0
    rc = json.loads((out2 / "config.json").read_text())["settings"]["run_config"]
    s2 = rc["stage2"]
    assert rc["stage1"]["learning_rate"] == 3e-5 and rc["stage1"]["shrink_weight"] == 2.0 and s2["shrink_weight"] == 5.0
    assert rc["stage1"]["anisotropy_weight"] == 3.0 and s2["anisotropy_weight"] == 9.0 and s2["anisotropy_limit"] == 2.0
    assert s2["t_range"] == [0.1, 0.5] and s2["reference_ratio"] == 0.25 and s2["sharing"]["log_bias"] == 1.5
    assert s2["reference_scale"] == 6.0 and rc["stage1"]["contact_weight"] == 4.0 and s2["contact_weight"] == 8.0
    assert s2["learning_rate"] == 1e-3 and s2["regularizer_weight"] == 7.0 and s2["rotation_weight"] == 40.0
    assert rc["negative_prompt"] == "a horse" and rc["negative_weight"] == 0.3
    # a mesh of one's own has no negative prompt unless one is given
    assert json.loads((out / "config.json").read_text())["settings"]["run_config"]["negative_prompt"] == ""
    # the folder policy on a folder this tool wrote: refused without a flag, replaced with --overwrite
    capsys.readouterr()
    assert main(args_for(files["bundle"], files["mesh"], out, *zero)) == 2
    assert "already exists" in one_error_line(capsys.readouterr().err)
    stale = out / "a_pig" / "stale.txt"
    stale.write_text("x")  # inside a prompt folder: part of the run, replaced with it
    assert main(args_for(files["bundle"], files["mesh"], out, *zero, "--overwrite")) == 0
    assert not stale.exists() and (out / "a_pig" / "mesh.obj").is_file()
    # --resume with other settings is refused, naming what differs
    assert main(args_for(files["bundle"], files["mesh"], out, *zero, "--resume", "--seed", "3")) == 2
    assert "seed" in one_error_line(capsys.readouterr().err)
    # a file the tool did not write at the top level: --overwrite refuses
    (out / "notes.txt").write_text("mine")
    assert main(args_for(files["bundle"], files["mesh"], out, *zero, "--overwrite")) == 2
    assert "notes.txt" in one_error_line(capsys.readouterr().err) and (out / "notes.txt").read_text() == "mine"


def test_a_preset_without_clip_is_still_clip_scored_with_its_bundles_clip(files):
    out = files["root"] / "meshup_zero"
    assert main(args_for(files["bundle"], files["mesh"], out, "--preset", "meshup", "--stage2-steps", "0")) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["models"]["clip"] is None and cfg["models"]["score_clip"] is not None  # optimised without CLIP, scored with it
    for slug in ("a_giraffe", "a_pig"):
        m = json.loads((out / slug / "metrics.json").read_text())
        assert m["clip_views"] == 4 and np.isfinite(m["clip_score"])
        np.testing.assert_allclose(m["clip_score"], m["clip_score_source"], atol=1e-5)  # zero steps: the source
    from posealign_jax import evaluate  # evaluate --run scores with the same CLIP by default

    assert evaluate.main(["--run", str(out), "--views", "4", "--evaluator-views", "0", "--json", str(files["root"] / "meshup_eval.json")]) == 0
    for r in json.loads((files["root"] / "meshup_eval.json").read_text())["results"]:
        m = json.loads((out / run.slugify(r["prompt"]) / "metrics.json").read_text())
        np.testing.assert_allclose(r["clip_score"], m["clip_score"], atol=1e-4)


def test_never_overwrites_a_foreign_folder(files, capsys):
    out = files["root"] / "foreign"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    assert main(args_for(files["bundle"], files["mesh"], out)) == 2
    assert "already exists and is not empty" in one_error_line(capsys.readouterr().err)
    assert main(args_for(files["bundle"], files["mesh"], out, "--overwrite")) == 2
    assert "not created by posealign_jax.run" in one_error_line(capsys.readouterr().err)
    assert main(args_for(files["bundle"], files["mesh"], out, "--resume")) == 2
    assert "not a run folder" in one_error_line(capsys.readouterr().err)
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"] and (out / "thesis.tex").read_text() == "precious"


def interrupt_and_resume(files, out, reference, *stops, extra=()):
    """Run with each ``--stop-after`` of ``stops`` (resuming from the second on), then resume to the end; the meshes
    must equal the uninterrupted ``reference`` run's."""
    for k, stop in enumerate(stops):
        argv = args_for(files["bundle"], files["mesh"], out, *extra, "--stop-after", str(stop), *(("--resume",) if k else ()))
        assert main(argv) == 0
        assert json.loads((out / "config.json").read_text())["status"] == "stopped" and not (out / "a_pig" / "mesh.obj").exists()
    assert main(args_for(files["bundle"], files["mesh"], out, *extra, "--resume")) == 0
    for slug in ("a_giraffe", "a_pig"):
        for name in ("stage1.obj", "mesh.obj"):
            np.testing.assert_allclose(corners(out / slug / name), corners(reference / slug / name), atol=RESUME_TOL, err_msg=f"{slug}/{name}")


def test_resume_ends_where_an_uninterrupted_run_ends(stage1_run, files):
    interrupt_and_resume(files, files["root"] / "cut", stage1_run, 1, extra=STAGE1_ONLY)  # stopped inside Stage I


def test_non_finite_values_stop_that_prompt_keep_its_last_good_mesh_and_exit_2(files, capsys):
    """CLIP embeds 'a pig' as NaN: its Stage I stops at step 0 (kept: the source) while 'a giraffe' runs on."""
    out = files["root"] / "nan_clip"
    assert main(args_for(build_bundle(files["root"] / "nan_clip_bundle", nan_in="clip"), files["mesh"], out, *STAGE1_ONLY)) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "Stage I:" in line and "'a pig'" in line and "non-finite" in line and "giraffe" not in line
    pig = json.loads((out / "a_pig" / "metrics.json").read_text())
    giraffe = json.loads((out / "a_giraffe" / "metrics.json").read_text())
    assert pig["failed"] and pig["steps_run"] == {"stage1": 0, "stage2": 0} and "step 0" in pig["failures"][0]
    assert not giraffe["failed"] and giraffe["steps_run"] == {"stage1": 2, "stage2": 0}
    src = corners(files["mesh"])
    assert np.abs(corners(out / "a_pig" / "mesh.obj") - src).max() <= ZERO_STEP_RTOL * np.ptp(src.reshape(-1, 3), axis=0).max()
    assert np.abs(corners(out / "a_giraffe" / "mesh.obj") - src).max() > 0
    assert json.loads((out / "config.json").read_text())["status"] == "failed"


ZERO_STEPS = ("--stage1-steps", "0", "--stage2-steps", "0")


def test_an_out_in_use_by_another_run_is_refused_and_a_stale_lock_taken_over(files, capsys):
    """Two runs into one OUT: the second is refused while the first holds OUT/.lock (here: this process)."""
    out = files["root"] / "locked"
    out.mkdir()
    lock = out / ".lock"
    held = f"{os.getpid()} {socket.gethostname()}"
    lock.write_text(held)
    for extra in ((), ("--overwrite",), ("--resume",)):
        assert main(args_for(files["bundle"], files["mesh"], out, *ZERO_STEPS, *extra)) == 2
        line = one_error_line(capsys.readouterr().err)
        assert "in use by another run" in line and f"pid {os.getpid()}" in line, line
        assert [p.name for p in out.iterdir()] == [".lock"] and lock.read_text() == held  # nothing written, lock kept
    # the lock of a process that has ended is stale: the run takes it over and releases it at the end
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock.write_text(f"{dead.pid} {socket.gethostname()}")
    assert main(args_for(files["bundle"], files["mesh"], out, *ZERO_STEPS)) == 0
    assert not lock.exists() and json.loads((out / "config.json").read_text())["status"] == "done"


def test_an_out_that_cannot_be_created_is_refused_before_any_model_loads(files, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(job_module, "load_models", lambda *a, **k: pytest.fail("models loaded before --out was checked"))
    plain = tmp_path / "plain.txt"
    plain.write_text("mine")
    for out in (Path("/proc/x"), plain / "sub", plain / "sub" / "deeper", plain):
        assert main(args_for(files["bundle"], files["mesh"], out)) == 2
        line = one_error_line(capsys.readouterr().err)
        assert f"--out {out}" in line, line
    assert plain.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["plain.txt"]


def test_a_step_that_cannot_fit_the_memory_is_refused_before_any_compile_or_write(files, tmp_path, capsys, monkeypatch):
    """--resolution 4096 once ran minutes and died with RESOURCE_EXHAUSTED; now a lower bound refuses it at once."""
    from posealign_jax.pipeline import _memory

    monkeypatch.setattr(_memory, "available_memory", lambda: 4 * 2**30)
    out = tmp_path / "huge"
    assert main(args_for(files["bundle"], files["mesh"], out, "--resolution", "4096")) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "needs at least" in line and "GiB" in line and "4.0 GiB available" in line and "--resolution" in line, line
    assert not out.exists()  # nothing written
    # the estimate is a lower bound: the renderer's default pair capacity, and XLA's analysis of the model's forward
    from posealign_jax import pipeline as pl

    bundle = pl.Priors.from_tiny(priors.load(files["bundle"]))
    st = pl.Stage2Config(views=2)
    e = _memory.stage_memory(st, bundle, stage=2, n_faces=100, n_prompts=3, resolution=32)
    assert e.model_bytes == 0 and e.render_bytes == 2 * 3 * 2 * (12 * 100 + 4 * 32 * 32) * _memory.RENDER_BYTES_PER_PAIR
    assert _memory.check_memory([e], e.total) is None and "Stage 2" in _memory.check_memory([e], e.total - 1)


def test_force_runs_past_the_up_front_memory_check(files, tmp_path, capsys, monkeypatch):
    from posealign_jax.pipeline import _memory

    monkeypatch.setattr(_memory, "available_memory", lambda: 2**20)  # 1 MiB: every step is refused
    args = args_for(files["bundle"], files["mesh"], tmp_path / "forced", *STAGE1_ONLY, "--stop-after", "0")
    assert main(args) == 2 and "more than the 1.0 MiB available" in one_error_line(capsys.readouterr().err)
    assert main([*args, "--force"]) == 0
    assert json.loads((tmp_path / "forced" / "config.json").read_text())["status"] == "stopped"


def test_a_corrupt_checkpoint_is_refused_on_resume(stage1_run, files, capsys):
    out = files["root"] / "corrupt_checkpoint"
    shutil.copytree(stage1_run, out)
    ckpt = out / "checkpoints" / "stage1.npz"
    data = ckpt.read_bytes()
    ckpt.write_bytes(data[: len(data) // 2])  # truncated, as by a full disk or a killed copy
    assert main(args_for(files["bundle"], files["mesh"], out, *STAGE1_ONLY, "--resume")) == 2
    line = one_error_line(capsys.readouterr().err)
    assert str(ckpt) in line and "not a readable checkpoint" in line and "--overwrite" in line, line
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["status"] == "failed" and str(ckpt) in cfg["error"]


def test_a_prompt_longer_than_the_text_encoders_context_is_refused(files, capsys):
    """The species check passes ("pig" is named), but past 32 T5 / 24 CLIP tokens the encoders never see it."""
    from posealign_jax.priors._vocab import build_clip_tokenizer, build_t5_tokenizer

    long = "a " + "very " * 40 + "big pig"
    t5_tokens = len(build_t5_tokenizer(max_length=32)._sp.EncodeAsIds(long + ", a 3d rendering")) + 1  # + </s>
    clip = build_clip_tokenizer(max_length=24)._backend
    clip.no_truncation()
    clip.no_padding()
    clip_tokens = len(clip.encode(long).ids)  # with bos and eos
    out = files["root"] / "long_prompt"
    assert main(args_for(files["bundle"], files["mesh"], out, "--prompt", long)) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "prompt 3" in line and "too long" in line, line
    assert f"{t5_tokens} tokens with the suffix ', a 3d rendering' for the diffusion model's T5 text encoder, which reads at most 32" in line
    assert f"{clip_tokens} tokens for the CLIP text encoder, which reads at most 24" in line
    assert not out.exists()
    # a prompt that fits both passes this check (here: up to the zero-step run's end)
    assert main(args_for(files["bundle"], files["mesh"], out, "--prompt", "a very big pig", *ZERO_STEPS)) == 0


def test_a_run_that_ends_early_is_marked_and_overwrite_accepts_it(files, monkeypatch):
    out = files["root"] / "ended_early"
    real = metrics.compute_metrics

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(metrics, "compute_metrics", interrupt)
    assert main(args_for(files["bundle"], files["mesh"], out, *ZERO_STEPS)) == run.INTERRUPTED
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["status"] == "interrupted" and not (out / ".lock").exists()

    def boom(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(metrics, "compute_metrics", boom)
    with pytest.raises(RuntimeError, match="boom"):
        main(args_for(files["bundle"], files["mesh"], out, *ZERO_STEPS, "--overwrite"))
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["status"] == "failed" and cfg["error"] == "RuntimeError: boom" and not (out / ".lock").exists()
    monkeypatch.setattr(metrics, "compute_metrics", real)
    assert main(args_for(files["bundle"], files["mesh"], out, *ZERO_STEPS, "--overwrite")) == 0
    assert json.loads((out / "config.json").read_text())["status"] == "done"


@pytest.fixture(scope="module")
def full_run(files):
    """Both stages, the bundle's recommended 2 + 2 steps, the two PROMPTS."""
    full = files["root"] / "full"
    assert main(args_for(files["bundle"], files["mesh"], full)) == 0
    return full


@pytest.mark.slow
def test_two_stage_job_outputs_resume_and_non_finite(files, full_run, capsys):
    """Both stages (recommended 2 + 2 steps): outputs, a resume stopped inside each stage, a NaN in Stage II only."""
    full = full_run
    check_outputs(full, files, steps=(2, 2))
    assert (full / "checkpoints" / "stage2.npz").is_file()
    assert np.abs(corners(full / "a_pig" / "mesh.obj") - corners(full / "a_pig" / "stage1.obj")).max() > 0
    interrupt_and_resume(files, files["root"] / "cut2", full, 1, 3)  # inside Stage I, then inside Stage II
    out = files["root"] / "nan_t5"
    capsys.readouterr()
    assert main(args_for(build_bundle(files["root"] / "nan_t5_bundle", nan_in="t5"), files["mesh"], out)) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "Stage II:" in line and "'a pig'" in line and "giraffe" not in line
    pig = json.loads((out / "a_pig" / "metrics.json").read_text())
    assert pig["failed"] and pig["steps_run"] == {"stage1": 2, "stage2": 0}
    assert json.loads((out / "a_giraffe" / "metrics.json").read_text())["steps_run"] == {"stage1": 2, "stage2": 2}
    # the pig's last good mesh is its Stage I result
    np.testing.assert_allclose(corners(out / "a_pig" / "mesh.obj"), corners(out / "a_pig" / "stage1.obj"), atol=1e-7)


def _check_blend_run(files, plain_run, name, *extra):
    """Blends in one vmap: "1 a giraffe + 0 a horse" is "a giraffe" (CLIP loss and noise prediction weighted 1 and 0),
    in the slot and with the keys the plain run gave it; metrics name the blend."""
    out = files["root"] / name
    blends = ["1 a giraffe + 0 a horse", "0 a horse + 1 a pig"]
    assert main(args_for(files["bundle"], files["mesh"], out, *extra, prompts=blends)) == 0
    full_run = plain_run
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["status"] == "done" and cfg["settings"]["prompts"] == blends
    for plain, blend in zip(("a_giraffe", "a_pig"), [run.slugify(b) for b in blends]):
        np.testing.assert_allclose(corners(out / blend / "mesh.obj"), corners(full_run / plain / "mesh.obj"), rtol=1e-4, atol=1e-5)
        m = json.loads((out / blend / "metrics.json").read_text())
        assert m["species"] is None and set(m["blend"]) == {"a horse", "a giraffe" if plain == "a_giraffe" else "a pig"}
        assert sum(m["species_probabilities"].values()) == pytest.approx(1.0, abs=1e-5)
        assert json.loads((full_run / plain / "metrics.json").read_text())["clip_score"] == pytest.approx(m["clip_score"], abs=1e-4)


def test_a_blend_with_all_its_weight_on_one_prompt_runs_that_prompt_in_stage1(files, stage1_run):
    _check_blend_run(files, stage1_run, "blend1", *STAGE1_ONLY)


@pytest.mark.slow
def test_a_blend_with_all_its_weight_on_one_prompt_runs_that_prompt_in_both_stages(files, full_run):
    _check_blend_run(files, full_run, "blend2")


@pytest.fixture
def no_shipped_tiny(tmp_path, monkeypatch):
    """As if the tiny priors had not been shipped (whatever the checkout holds)."""
    from posealign_jax.priors import _bundle

    monkeypatch.setattr(_bundle, "SHIPPED", tmp_path / "no_weights")


def _bad_cases(files, tmp_path):
    garbage = tmp_path / "garbage.obj"
    garbage.write_text("this is not a mesh\n")
    corrupt = tmp_path / "corrupt"
    shutil.copytree(files["bundle"], corrupt)
    (corrupt / "unet" / "config.json").write_text("{}")
    (tmp_path / "empty").mkdir()
    n_file = sum(line.startswith("v ") for line in files["mesh"].read_text().splitlines())  # --region's vertex count
    for name, weights in (("short", np.ones(3)), ("above", np.full(n_file, 1.5)), ("nan", np.r_[np.ones(n_file - 1), np.nan])):
        np.save(tmp_path / f"{name}.npy", weights)
    (tmp_path / "garbage.npy").write_text("not an array")
    (tmp_path / "far.txt").write_text(f"0, 1, {n_file}")
    (tmp_path / "none.txt").write_text("\n")
    mesh, bundle = str(files["mesh"]), str(files["bundle"])
    region = lambda name: ["--mesh", mesh, "--model", bundle, "--region", str(tmp_path / name)]  # noqa: E731
    return {
        "missing mesh": (["--mesh", str(tmp_path / "nope.obj"), "--model", bundle], "file not found"),
        "unreadable mesh": (["--mesh", str(garbage), "--model", bundle], "garbage.obj"),
        "empty prompt": (["--mesh", mesh, "--model", bundle, "--prompt", " "], "prompt 1 is empty"),
        "unknown species": (["--mesh", mesh, "--model", bundle, "--prompt", "a zebra"], "giraffe, pig, dachshund, horse, elephant, teddy bear"),
        "weights folder without weights": (["--mesh", mesh, "--model", str(tmp_path / "empty"), "--clip", bundle], "--model"),
        "corrupted bundle": (["--mesh", mesh, "--model", str(corrupt)], "unet/config.json"),
        "bad CLIP folder": (["--mesh", mesh, "--model", bundle, "--clip", str(tmp_path / "empty")], "--clip"),
        "tiny priors absent": (["--mesh", mesh], "have not been trained/shipped yet"),
        "too many devices": (["--mesh", mesh, "--model", bundle, "--devices", "64"], "device"),
        "zero views": (["--mesh", mesh, "--model", bundle, "--views", "0"], "--views"),
        "seed out of range": (["--mesh", mesh, "--model", bundle, "--seed", str(2**63)], "--seed: 9223372036854775808 is out of range"),
        "resolution off the U-Net's grid": (["--mesh", mesh, "--model", bundle, "--resolution", str(RES + 1)],
                                            f"--resolution {RES + 1}: Stage II's U-Net takes images whose size is a multiple of"),
        "resolution too large": (["--mesh", mesh, "--model", bundle, "--resolution", "100000"], "at most 8192 pixels"),
        "zero Stage II views": (["--mesh", mesh, "--model", bundle, "--stage2-views", "0"], "--stage2-views 0: give a positive integer"),
        "Stage I views without a Stage I": (["--mesh", mesh, "--model", bundle, "--preset", "meshup", "--stage1-views", "2"],
                                            "--stage1-views: preset 'meshup' has no Stage I"),
        "preset without Stage I": (["--mesh", mesh, "--model", bundle, "--preset", "meshup", "--stage1-steps", "3"], "no Stage I"),
        "unknown preset": (["--preset", "nope"], "invalid choice"),
        "reversed t range": (["--mesh", mesh, "--model", bundle, "--t-range", "0.9,0.1"], "LO <= HI"),
        "reference ratio above 1": (["--mesh", mesh, "--model", bundle, "--reference-ratio", "1.5"], "--reference-ratio"),
        "zero learning rate": (["--mesh", mesh, "--model", bundle, "--stage2-lr", "0"], "--stage2-lr"),
        "negative Stage I learning rate": (["--mesh", mesh, "--model", bundle, "--stage1-lr", "-1"], "--stage1-lr"),
        "negative regulariser weight": (["--mesh", mesh, "--model", bundle, "--regularizer-weight", "-1"], "--regularizer-weight"),
        "negative reference scale": (["--mesh", mesh, "--model", bundle, "--reference-scale", "-2"], "--reference-scale -2.0"),
        "negative blend weight": (["--mesh", mesh, "--model", bundle, "--prompt", "-0.5 a giraffe + 1.5 a pig"], "negative"),
        "NaN blend weight": (["--mesh", mesh, "--model", bundle, "--prompt", "nan a giraffe + 1 a pig"], "not a finite number"),
        "blend part without text": (["--mesh", mesh, "--model", bundle, "--prompt", "0.5 + 0.5 a pig"], "no text"),
        "blend of an unknown species": (["--mesh", mesh, "--model", bundle, "--prompt", "0.5 a zebra + 0.5 a pig"], "teddy bear"),
        "missing region file": (region("nope.txt"), "no such file"),
        "unreadable region file": (region("garbage.npy"), "not a readable .npy file"),
        "region of the wrong length": (region("short.npy"), f"has shape (3,); {mesh} has {n_file} vertices"),
        "region weight above 1": (region("above.npy"), "weights must lie in [0, 1]"),
        "non-finite region weight": (region("nan.npy"), "is not finite"),
        "region index out of range": (region("far.txt"), f"vertex {n_file} is out of range"),
        "empty region": (region("none.txt"), "the region is empty"),
        "region rings without a region": (["--mesh", mesh, "--model", bundle, "--region-rings", "3"], "applies with --region"),
        "negative weight above 1": (["--mesh", mesh, "--model", bundle, "--negative-prompt", "a horse", "--negative-weight", "1.5"],
                                    "--negative-weight 1.5: give a number in [0, 1]"),
        "negative prompt of an unknown species": (["--mesh", mesh, "--model", bundle, "--negative-prompt", "a zebra"],
                                                  "--negative-prompt:"),
        "negative prompt too long": (["--mesh", mesh, "--model", bundle, "--negative-prompt", "a pig " * 40], "is too long"),
        "directional term without a base prompt": (["--mesh", mesh, "--model", bundle, "--stage1-directional-weight", "1"],
                                                   "--stage1-directional-weight: give --base-prompt TEXT"),
        "negative directional weight": (["--mesh", mesh, "--model", bundle, "--stage1-directional-weight", "-1", "--base-prompt", "a pig"],
                                        "--stage1-directional-weight -1.0: give a non-negative number"),
        "base prompt of an unknown species": (["--mesh", mesh, "--model", bundle, "--stage1-directional-weight", "1",
                                               "--base-prompt", "a zebra"], "--base-prompt:"),
    }


@pytest.mark.parametrize("case", ["missing mesh", "unreadable mesh", "empty prompt", "unknown species", "weights folder without weights",
                                  "corrupted bundle", "bad CLIP folder", "tiny priors absent", "too many devices", "zero views",
                                  "seed out of range", "resolution off the U-Net's grid", "resolution too large",
                                  "zero Stage II views", "Stage I views without a Stage I",
                                  "preset without Stage I", "unknown preset", "reversed t range", "reference ratio above 1",
                                  "zero learning rate", "negative Stage I learning rate", "negative regulariser weight",
                                  "negative reference scale", "negative blend weight", "NaN blend weight",
                                  "blend part without text", "blend of an unknown species", "missing region file",
                                  "unreadable region file", "region of the wrong length", "region weight above 1",
                                  "non-finite region weight", "region index out of range", "empty region",
                                  "region rings without a region", "negative weight above 1",
                                  "negative prompt of an unknown species", "negative prompt too long",
                                  "directional term without a base prompt", "negative directional weight",
                                  "base prompt of an unknown species"])
def test_bad_input_is_one_line_and_exit_2(case, files, tmp_path, capsys, no_shipped_tiny):
    argv, expected = _bad_cases(files, tmp_path)[case]
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert expected in one_error_line(err)
    assert all(line.startswith(("run: error:", "run: warning:")) for line in err.splitlines()), err
    assert not out.exists()  # nothing written on bad input


def test_help_names_every_option_and_its_default(capsys):
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    for flag in ("--mesh", "--prompt", "--out", "--preset", "--model", "--clip", "--stage1-steps", "--stage2-steps", "--views",
                 "--stage1-views", "--stage2-views", "--resolution", "--seed", "--resume", "--overwrite", "--up", "--devices", "--stage1-directional-weight", "--base-prompt"):
        assert flag in text, flag
    assert "--stop-after" not in text and "(default: runs/default)" in text and "the paper's 800" in text


def test_slugs_are_distinct_folder_names():
    assert run.prompt_slugs(["a giraffe", "A giraffe!", "checkpoints", "???"]) == ["a_giraffe", "a_giraffe_2", "checkpoints_prompt", "prompt"]
