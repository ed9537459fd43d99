"""``run --plan``: both stages' steps built from config files alone, XLA's memory and cost analysis, a roofline on a
named card, the fit verdict with suggestions; and the plan's refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest

from posealign_jax import pipeline
from posealign_jax.geometry import Mesh, save_mesh
from posealign_jax.run import main

IF_I_XL_PARAMETERS = 4_304_695_110  # ../shared/reference/README.md
T5_XXL_PARAMETERS = 4_762_310_656  # T5-v1.1-XXL encoder, the embedding counted once (it is tied)


def small_mesh(path):
    """An icosphere-like closed mesh of about 500 faces."""
    from posealign_jax.priors import world

    save_mesh(path, world.make_creature("pig", "standing", seed=900000, target_faces=500))
    return path


def one_error_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("run: error:")]
    assert len(lines) == 1, err
    return lines[0]


# one compile of IF-I-XL's Stage II step on XLA:CPU (~1-2 minutes): the acceptance asks for it in make test
def test_plan_of_if_i_xl_reads_no_weight_and_says_what_to_change_when_it_does_not_fit(tmp_path, capsys):
    mesh = small_mesh(tmp_path / "pig.obj")
    out = tmp_path / "plan"
    argv = ["--plan", "--model", "if-i-xl", "--clip", "clip-vit-b32", "--mesh", str(mesh), "--prompt", "a cow",
            "--views", "1", "--stage1-steps", "0", "--accelerator", "l4", "--out", str(out), "--quiet"]
    assert main(argv) == 0  # a plan that does not fit is still a plan: exit 0
    printed = capsys.readouterr().out
    plan = json.loads((out / "plan.json").read_text())
    # the models' sizes are exact: float32 parameters of the real configurations
    assert plan["parameter_bytes"]["unet"] == 4 * IF_I_XL_PARAMETERS
    assert plan["parameter_bytes"]["text_encoder"] == 4 * T5_XXL_PARAMETERS
    assert "stage1" not in plan["stages"]
    s2 = plan["stages"]["stage2"]
    # the step reads the U-Net's parameters (arguments); the peak counts every resident model (U-Net, CLIP), the state
    m = s2["memory"]
    assert m["arguments"] >= 4 * IF_I_XL_PARAMETERS and m["models_resident"] == 4 * IF_I_XL_PARAMETERS + plan["parameter_bytes"]["clip"]
    assert m["peak"] == m["models_resident"] + m["step_state"] + m["temporaries"] + m["outputs"] - m["aliased"]
    assert 0 < m["step_state"] < 1e8
    # 4 U-Net passes of one 64² image (CFG × target/reference): each at least 2 FLOPs per parameter-use of the convs
    assert 1e12 < s2["flops_per_step"] < 1e14
    card = pipeline.ACCELERATORS["l4"]
    step = max(s2["flops_per_step"] / (card.tf32_tflops * 1e12 * pipeline.EFFICIENCY),
               s2["bytes_per_step"] / (card.bandwidth_gbs * 1e9 * pipeline.EFFICIENCY))
    assert s2["time"]["step_s"] == pytest.approx(step) and s2["time"]["stage_s"] == pytest.approx(800 * step)
    # 17.2 GB of U-Net and 19 GB of T5 in float32 do not fit an L4's 24 GB
    assert plan["fits"] is False and plan["peak_bytes"]["loading"] > plan["usable_bytes"]
    assert any("--dtype float16" in s for s in plan["suggestions"])
    assert "does not fit" in printed and "--dtype float16" in printed
    # a second plan into the same folder replaces its own plan.json
    assert pipeline.check_plan_target(out) == out / "plan.json"


def test_plan_refusals_are_one_line_and_come_before_any_compile(tmp_path, capsys):
    mesh = small_mesh(tmp_path / "pig.obj")
    base = ["--plan", "--mesh", str(mesh), "--quiet"]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "plan.json").write_text('{"a user\'s": "file"}')
    cases = [
        ([*base, "--out", str(mine)], "was not written by --plan"),
        ([*base, "--out", str(tmp_path / "x"), "--model", str(tmp_path / "nowhere")], "not a folder"),
        ([*base, "--out", str(tmp_path / "x"), "--model", str(tmp_path)], "config.json is missing"),
        ([*base, "--out", str(tmp_path / "x"), "--devices", "zero"], "--devices"),
        (["--model", "if-i-xl", "--out", str(tmp_path / "y")], "for --plan only"),
        (["--dtype", "float16", "--out", str(tmp_path / "y")], "the tiny priors run in float32"),
        ([*base, "--out", str(tmp_path / "x"), "--model", "if-i-xl", "--resolution", "33"],
         "--resolution 33: Stage II's U-Net takes images whose size is a multiple of 8, e.g. 32 or 40"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        assert message in one_error_line(capsys.readouterr().err), argv
    assert json.loads((mine / "plan.json").read_text()) == {"a user's": "file"}  # left alone
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    assert main([*base, "--accelerator", "tpu-v9"]) == 2
    assert "invalid choice: 'tpu-v9'" in capsys.readouterr().err


def test_a_plan_whose_renders_cannot_even_be_planned_here_is_one_line(tmp_path, capsys, monkeypatch):
    """The raster plan renders the step's views at full size: XLA's out-of-memory there is a refusal, not a traceback."""
    import jax

    from posealign_jax.pipeline import _plan

    def exhausted(*args, **kwargs):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 25769803776 bytes.")

    monkeypatch.setattr(_plan, "_stage_plan", exhausted)
    mesh = small_mesh(tmp_path / "pig.obj")
    argv = ["--plan", "--model", "if-i-xl", "--mesh", str(mesh), "--resolution", "4096", "--out", str(tmp_path / "p"), "--quiet"]
    assert main(argv) == 2
    assert "do not fit this machine's memory even to plan them" in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "p").exists()


def test_the_roofline_and_the_cards_table():
    for key, card in pipeline.ACCELERATORS.items():
        assert card.memory_gb > 0 and card.half_tflops > card.tf32_tflops > 0 and card.bandwidth_gbs > 0, key
        assert card.flops("float16") == card.flops("bfloat16") == card.half_tflops * 1e12
    assert {"h100-sxm", "a100-80gb", "rtx-6000-ada", "l4"} <= set(pipeline.ACCELERATORS)
    from posealign_jax.pipeline._plan import _roofline

    stage = {"flops_per_step": 4e12, "bytes_per_step": 1e9, "steps": 10}
    t = _roofline(stage, pipeline.ACCELERATORS["h100-sxm"], "float16")
    assert t["bound"] == "compute" and t["step_s"] == pytest.approx(4e12 / (989e12 * pipeline.EFFICIENCY))
    t = _roofline({**stage, "flops_per_step": 1e6}, pipeline.ACCELERATORS["h100-sxm"], "float16")
    assert t["bound"] == "memory" and t["stage_s"] == pytest.approx(10 * 1e9 / (3350e9 * pipeline.EFFICIENCY))
