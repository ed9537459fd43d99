"""``python -m posealign_jax.sweep`` in-process: a grid of 2 meshes × 2 prompts × 2 seeds × 2 presets run whole and
as two shards (one of them stopped inside a cell, another cell left "running" as a kill leaves it, then both rerun)
gives the same table; a rerun finishes only the missing cells; bad grids are one line and exit 2, before any model
loads.

The fast grid runs Stage I only (``stage2_steps = 0``, like test_run_cli's fast tests: Stage II's compile would
double the file's time) with test_run_cli's random bundle at 16², 1 view, 2 steps. Its second mesh is the first one's
file at exactly twice the size: a different file and cell whose normalised geometry is bit-identical, so its stages
reuse the first mesh's compiled steps (a genuinely different mesh costs ~45 s more compile on a 2-core CPU) and its
rows must equal the first mesh's. The slow test runs both stages (2 + 2 steps) on two different meshes with a
guidance-scale axis.
"""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_run_cli import build_bundle, read_obj, write_uv_obj

from posealign_jax import pipeline as pl
from posealign_jax import sweep
from posealign_jax.pipeline import _job as job_module
from posealign_jax.pipeline import _sweep
from posealign_jax.priors import world

PROMPTS = ["a giraffe", "a pig"]
SETTINGS = {"model": "bundle", "stage2_steps": 0, "picture_size": 32, "turntable_frames": 2, "score_views": 4,
            "evaluator_views": 2, "checkpoint_every": 1}
# One Poisson system per mesh for every in-process sweep (run_job): each stage compiles once per mesh.
SYSTEMS: dict = {}
pytestmark = pytest.mark.filterwarnings("ignore::posealign_jax.priors.TrialPriorsWarning")  # a random bundle


def main(argv) -> int:
    return sweep.main([str(a) for a in argv], systems=SYSTEMS)


def toml(doc: dict) -> str:
    """A grid document as TOML (top-level keys, then each table)."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(map(value, v)) + "]"
        return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"

    lines = [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines += [f"[{k}]", *(f"{a} = {value(b)}" for a, b in v.items())]
    return "\n".join(lines) + "\n"


def write_doubled(src: Path, dst: Path) -> Path:
    """``src`` with every vertex coordinate doubled exactly (the same normalised mesh, another file)."""
    out = []
    for line in src.read_text().splitlines(True):
        out.append("v " + " ".join(repr(2.0 * float(x)) for x in line.split()[1:]) + "\n" if line.startswith("v ") else line)
    dst.write_text("".join(out))
    return dst


def write_creature_obj(path: Path, species: str, pose: str, faces: int = 500) -> Path:
    mesh = world.make_creature(species, pose, seed=world.HELD_OUT.seed_start, target_faces=faces)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    path.write_text("".join(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in V) + "".join(f"f {a} {b} {c}\n" for a, b, c in F + 1))
    return path


def grid_doc(**changes) -> dict:
    doc = {"meshes": ["creature.obj", {"path": "big.obj", "name": "big"}], "prompts": PROMPTS, "seeds": [0, 1],
           "presets": ["posealign", "no_sharing"], "settings": dict(SETTINGS)}
    doc.update(changes)
    return {k: v for k, v in doc.items() if v is not None}


def one_error_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("sweep: error: "), err
    return lines[0]


def files_of(folder: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``folder``: (mtime in ns, size)."""
    return {str(p.relative_to(folder)): (p.stat().st_mtime_ns, p.stat().st_size) for p in sorted(folder.rglob("*")) if p.is_file()}


def read_rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(path.read_text())))


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    build_bundle(root / "bundle")
    write_doubled(write_uv_obj(root / "creature.obj"), root / "big.obj")
    (root / "grid.toml").write_text(toml(grid_doc()))
    return root


@pytest.fixture(scope="module")
def unsharded(root):
    """The whole grid in one process, collected: 8 cells, 16 rows."""
    out = root / "whole"
    assert main([root / "grid.toml", "--out", out, "--quiet"]) == 0
    assert main(["--collect", out]) == 0
    return out


def test_a_sharded_sweep_stopped_and_killed_then_rerun_gives_the_unsharded_table(root, unsharded, capsys):
    grid = pl.load_grid(root / "grid.toml")
    ids = sorted(c.id for c in grid.cells)
    assert len(ids) == 8 and ids[0] == "big__no_sharing__s0" and "creature__posealign__s1" in ids
    shards = [[c.id for c in pl.shard_cells(grid.cells, i, 2)] for i in range(2)]
    assert shards == [ids[0::2], ids[1::2]]  # every cell once, in sorted order
    out = root / "sharded"
    assert main([root / "grid.toml", "--out", out, "--shard", "0/2", "--quiet"]) == 0
    first, second, *rest = shards[1]
    # shard 1 interrupted twice: at once (--devices all reaches the cell's job), then inside its second cell's Stage I
    capsys.readouterr()
    assert main([root / "grid.toml", "--out", out, "--shard", "1/2", "--devices", "all", "--stop-after", "0", "--quiet"]) == 0
    assert "stopped after 0 steps" in capsys.readouterr().err
    cfg = json.loads((out / "cells" / first / "config.json").read_text())
    assert cfg["status"] == "stopped" and cfg["options"]["devices"] == "all"
    assert main([root / "grid.toml", "--out", out, "--shard", "1/2", "--stop-after", "3", "--quiet"]) == 0
    assert json.loads((out / "cells" / first / "config.json").read_text())["status"] == "done"
    assert json.loads((out / "cells" / second / "config.json").read_text())["status"] == "stopped"
    assert (out / "cells" / second / "checkpoints" / "stage1.npz").is_file() and not (out / "cells" / rest[0]).exists()
    assert pl.cell_state(out / "cells" / second) == "partial" and pl.cell_state(out / "cells" / first) == "finished"
    # a finished cell of shard 0 left as a killed process leaves it: status "running"
    killed = shards[0][2]
    cfg_path = out / "cells" / killed / "config.json"
    cfg_path.write_text(json.dumps({**json.loads(cfg_path.read_text()), "status": "running"}))
    kept = [c for c in ids if c not in (second, killed, *rest)]
    before = {c: files_of(out / "cells" / c) for c in kept}
    capsys.readouterr()
    assert main([root / "grid.toml", "--out", out, "--shard", "1/2", "--quiet"]) == 0
    assert "shard 1/2: 4 cell(s): 2 run, 1 resumed, 1 finished before" in capsys.readouterr().out
    assert main([root / "grid.toml", "--out", out, "--shard", "0/2", "--quiet"]) == 0
    assert "shard 0/2: 4 cell(s): 0 run, 1 resumed, 3 finished before" in capsys.readouterr().out
    assert {c: files_of(out / "cells" / c) for c in kept} == before  # the finished cells were not touched
    for c in (second, killed):
        assert json.loads((out / "cells" / c / "config.json").read_text())["resumed"] is True
    assert main(["--collect", out]) == 0
    assert (out / "table.csv").read_bytes() == (unsharded / "table.csv").read_bytes()
    assert (out / "table.md").read_bytes() == (unsharded / "table.md").read_bytes()
    # the table: one row per (cell, prompt), in the grid's order; the doubled mesh measures as the first one
    rows = read_rows(out / "table.csv")
    assert list(rows[0]) == list(pl.SWEEP_ROW_COLUMNS) and len(rows) == 16
    assert [(r["mesh"], r["preset"], r["seed"], r["prompt"]) for r in rows[:4]] == [
        ("creature", "posealign", "0", "a giraffe"), ("creature", "posealign", "0", "a pig"),
        ("creature", "posealign", "1", "a giraffe"), ("creature", "posealign", "1", "a pig")]
    measured = [k for k in pl.SWEEP_ROW_COLUMNS if k not in ("cell", "mesh")]
    assert [[r[k] for k in measured] for r in rows[:8]] == [[r[k] for k in measured] for r in rows[8:]]
    for r in rows:
        assert r["status"] == "done" and r["species"] == r["prompt"][2:] and 0 <= float(r["pose_kept"]) <= 1
        assert (r["gates"] == "clean" or r["gates"].startswith("fails ")) and r["clean"] == str(r["gates"] == "clean").lower()
        hit = float(r["species_accuracy"]) >= 0.75 and float(r["pose_kept"]) >= 0.75 and r["clean"] == "true"
        assert r["hit"] == ("hit" if hit else "miss")
    page = (out / "index.html").read_text()
    for c in ids:
        assert f'href="cells/{c}/index.html"' in page and f'src="cells/{c}/a_pig/renders.png"' in page
    # the grid's cells ran with its settings: Stage I only, 2 steps, the doubled mesh in its own (original) frame
    for c in ("creature__posealign__s0", "big__posealign__s0"):
        m = json.loads((out / "cells" / c / "a_pig" / "metrics.json").read_text())
        assert m["steps_run"] == {"stage1": 2, "stage2": 0}
    big, small = read_obj(out / "cells" / "big__posealign__s0" / "a_pig" / "mesh.obj")[0], read_obj(
        out / "cells" / "creature__posealign__s0" / "a_pig" / "mesh.obj")[0]
    np.testing.assert_allclose(big, 2 * small, rtol=1e-6, atol=1e-6)


def test_collect_marks_unfinished_cells_and_a_sweep_folder_takes_only_its_grid(root, unsharded, capsys):
    part = root / "part"
    shutil.copytree(unsharded, part)
    shutil.rmtree(part / "cells" / "big__no_sharing__s1")
    cfg_path = part / "cells" / "creature__no_sharing__s0" / "config.json"
    cfg_path.write_text(json.dumps({**json.loads(cfg_path.read_text()), "status": "interrupted"}))
    capsys.readouterr()
    assert main([root / "grid.toml", "--collect", part]) == 0  # with its own grid: checked, not run
    err = capsys.readouterr().err
    assert "sweep: warning: 2 of 8 cells are not finished" in err and "big__no_sharing__s1" in err
    rows = read_rows(part / "table.csv")
    status = {r["cell"]: r["status"] for r in rows}
    assert len(rows) == 16 and status["big__no_sharing__s1"] == "missing" and status["creature__no_sharing__s0"] == "unfinished"
    assert all(r["hit"] == "" and r["species_accuracy"] == "" for r in rows if r["status"] != "done")
    assert re.search(r"\| big \| no_sharing \| .* \| \d/2 \| \d/2 \(2 of 4 rows unfinished\) \|", (part / "table.md").read_text())
    # another grid into this folder: refused, naming the cell; an extension (one more seed) is accepted
    other = root / "other.toml"
    other.write_text(toml(grid_doc(settings={**SETTINGS, "views": 1, "stage1_steps": 3})))
    assert main([other, "--out", part]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "cell creature__posealign__s0 was run with other settings (stage1_steps, views differ)" in line, line
    assert main([other, "--collect", part]) == 2
    assert "a sweep of another grid" in one_error_line(capsys.readouterr().err)
    wider = root / "wider.toml"
    wider.write_text(toml(grid_doc(seeds=[0, 1, 2])))
    assert main([wider, "--out", part, "--shard", "0/1", "--stop-after", "0", "--quiet"]) == 0
    assert len(json.loads((part / "sweep.json").read_text())["cells"]) == 12
    capsys.readouterr()
    # a folder that is no sweep is never written into
    foreign = root / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("mine")
    assert main([root / "grid.toml", "--out", foreign]) == 2
    assert "holds no sweep" in one_error_line(capsys.readouterr().err)
    assert sorted(p.name for p in foreign.iterdir()) == ["thesis.tex"]


def test_a_hit_needs_the_species_the_pose_and_a_clean_mesh():
    cell = {"id": "m__posealign__s0", "mesh": "m", "preset": "posealign", "seed": 0, "guidance_scale": None}
    good = {"species": "pig", "species_accuracy": 0.8, "pose_kept": 0.9, "failed": False,
            "gates": {"aspect": True, "self_intersection": True, "volume": True, "clean": True}}
    row = _sweep.metrics_row
    assert row(cell, "a pig", good, status="done")["hit"] == "hit"
    unclean = {**good, "gates": {**good["gates"], "volume": False, "clean": False}}
    assert row(cell, "a pig", unclean, status="done")["hit"] == "miss"  # a gate failure is a miss
    assert row(cell, "a pig", unclean, status="done")["gates"] == "fails volume"
    assert row(cell, "a pig", {**good, "pose_kept": 0.5}, status="done")["hit"] == "miss"
    assert row(cell, "a pig", {**good, "failed": True}, status="done")["status"] == "failed"
    assert row(cell, "a pig", {**good, "failed": True}, status="done")["hit"] == "miss"
    assert row(cell, "a pig", {k: v for k, v in good.items() if k != "gates"}, status="done")["hit"] == "miss"
    assert row(cell, "a pig", None, status="missing")["hit"] is None


def _bad_grids(root: Path, tmp: Path) -> dict[str, tuple[list, str]]:
    def grid(name, text=None, **changes):
        path = tmp / f"{name}.toml"
        path.write_text(text if text is not None else toml(grid_doc(**changes)))
        return path

    garbage = tmp / "garbage.obj"
    garbage.write_text("this is not a mesh\n")
    (tmp / "twin").mkdir()
    shutil.copy(root / "creature.obj", tmp / "twin" / "creature.obj")
    mesh, bundle = str(root / "creature.obj"), str(root / "bundle")
    s = {**SETTINGS, "model": bundle}
    base = dict(meshes=[mesh], settings=s)
    cases = {
        "missing grid file": ("nope", None, "cannot be read"),
        "bad TOML": ("bad_toml", "meshes = [\n", "not valid TOML"),
        "unknown key": ("unknown_key", toml({**grid_doc(**base), "seed": [0]}), "unknown key 'seed'"),
        "missing axis": ("missing_axis", None, "no 'presets'", dict(presets=None)),
        "empty axis": ("empty_axis", None, "prompts is empty", dict(prompts=[])),
        "axis not a list": ("not_a_list", None, "seeds must be a list", dict(seeds=0)),
        "wrong type in an axis": ("wrong_type", None, "seeds[0] must be an integer, got str '0'", dict(seeds=["0"])),
        "seed out of range": ("huge_seed", None, "seeds[1] = 99999999999999999999 is out of range", dict(seeds=[0, 99999999999999999999])),
        "bool as a number": ("bool_scale", None, "guidance_scales[0] must be a number", dict(guidance_scales=[True])),
        "repeated value": ("repeated", None, "0 is given twice", dict(seeds=[0, 0])),
        "unknown preset": ("unknown_preset", None, "unknown preset 'nope'", dict(presets=["posealign", "nope"])),
        "missing mesh": ("missing_mesh", None, "file not found", dict(meshes=[mesh, str(tmp / "nope.obj")])),
        "unreadable mesh": ("unreadable_mesh", None, "garbage.obj", dict(meshes=[str(garbage)])),
        "unknown mesh key": ("mesh_key", None, "unknown key 'upp'", dict(meshes=[{"path": mesh, "upp": "z"}])),
        "two meshes of one name": ("twins", None, "two meshes are named 'creature'",
                                   dict(meshes=[mesh, str(tmp / "twin" / "creature.obj")])),
        "unknown setting": ("unknown_setting", None, "unknown setting 'stepz'", dict(settings={**s, "stepz": 2})),
        "an axis as a setting": ("axis_setting", None, "give it as the seeds axis", dict(settings={**s, "seed": 3})),
        "devices as a setting": ("devices_setting", None, "--devices on the command line", dict(settings={**s, "devices": "all"})),
        "wrong setting type": ("setting_type", None, "settings.views must be an integer, got float 1.5",
                               dict(settings={**s, "views": 1.5})),
        "bad setting value": ("setting_value", None, "settings.views 0: give a positive integer", dict(settings={**s, "views": 0})),
        "a setting no preset uses": ("unused_setting", None, "stage1_steps applies to none of the presets meshup",
                                     dict(presets=["meshup"], settings={**s, "stage1_steps": 2})),
        "guidance scale twice": ("scale_twice", None, "both given", dict(guidance_scales=[5.0], settings={**s, "guidance_scale": 5.0})),
        "non-positive guidance scale": ("zero_scale", None, "give positive numbers", dict(guidance_scales=[0.0])),
        "a prompt outside the tiny world": ("zebra", None, "giraffe, pig, dachshund, horse, elephant, teddy bear",
                                            dict(prompts=["a zebra"])),
    }
    out = {}
    for case, (name, text, expected, *changes) in cases.items():
        path = tmp / f"{name}.toml" if name == "nope" else grid(name, text, **{**base, **(changes[0] if changes else {})})
        out[case] = ([path, "--out", tmp / "out"], expected)
    good = grid("good", None, **base)
    out["bad shard"] = ([good, "--out", tmp / "out", "--shard", "2/2"], "--shard '2/2'")
    out["too many devices"] = ([good, "--out", tmp / "out", "--devices", "64"], "device")
    out["no grid"] = ([], "give a GRID.toml")
    out["collect of a folder that is no sweep"] = (["--collect", tmp], "not a sweep folder")
    return out


BAD = ["missing grid file", "bad TOML", "unknown key", "missing axis", "empty axis", "axis not a list", "wrong type in an axis",
       "seed out of range", "bool as a number", "repeated value", "unknown preset", "missing mesh", "unreadable mesh", "unknown mesh key",
       "two meshes of one name", "unknown setting", "an axis as a setting", "devices as a setting", "wrong setting type",
       "bad setting value", "a setting no preset uses", "guidance scale twice", "non-positive guidance scale",
       "a prompt outside the tiny world", "bad shard", "too many devices", "no grid", "collect of a folder that is no sweep"]


@pytest.mark.parametrize("case", BAD)
def test_a_bad_grid_is_one_line_and_exit_2_before_any_model_loads(case, root, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(job_module, "load_models", lambda *a, **k: pytest.fail("models loaded before the grid was checked"))
    argv, expected = _bad_grids(root, tmp_path)[case]
    assert main(argv) == 2
    line = one_error_line(capsys.readouterr().err)
    assert expected in line, line
    assert not (tmp_path / "out").exists()  # nothing written


def test_the_command_line_entry_point_reports_a_bad_grid_in_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('meshes = ["default"]\nprompts = ["a pig"]\nseeds = [0]\npresets = ["nope"]\n')
    proc = subprocess.run([sys.executable, "-m", "posealign_jax.sweep", str(bad), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and proc.stdout == ""
    assert "unknown preset 'nope'" in one_error_line(proc.stderr) and not (tmp_path / "out").exists()


@pytest.mark.slow
def test_both_stages_two_meshes_and_a_guidance_axis_sharded_in_three(root, capsys):
    """2 + 2 steps, a creature and a pig, posealign (2 scales) and textdeformer (no diffusion: one cell per seed)."""
    write_creature_obj(root / "pig.obj", "pig", "standing")
    settings = {k: v for k, v in SETTINGS.items() if k != "stage2_steps"}  # the bundle's recommended 2 + 2 steps
    doc = grid_doc(meshes=["creature.obj", "pig.obj"], presets=["posealign", "textdeformer"], guidance_scales=[10.0, 5.0],
                   settings=settings)
    (root / "full.toml").write_text(toml(doc))
    grid = pl.load_grid(root / "full.toml")
    assert sorted(c.id for c in grid.cells if c.mesh.name == "pig") == [
        "pig__posealign__s0__g10", "pig__posealign__s0__g5", "pig__posealign__s1__g10", "pig__posealign__s1__g5",
        "pig__textdeformer__s0", "pig__textdeformer__s1"]
    whole, split = root / "full_whole", root / "full_split"
    assert main([root / "full.toml", "--out", whole, "--quiet", "--collect"]) == 0
    for i in range(3):
        assert main([root / "full.toml", "--out", split, "--shard", f"{i}/3", "--quiet"]) == 0
    assert main(["--collect", split]) == 0
    assert (split / "table.csv").read_bytes() == (whole / "table.csv").read_bytes()
    rows = read_rows(whole / "table.csv")
    assert len(rows) == 2 * 6 * 2 and {r["guidance_scale"] for r in rows} == {"10.0", "5.0", ""}
    for cell in ("creature__posealign__s0__g10", "pig__textdeformer__s1"):
        m = json.loads((whole / "cells" / cell / "a_pig" / "metrics.json").read_text())
        assert m["steps_run"]["stage2"] == 2
    # the scale reached Stage II (a traced value: the same compiled step)
    g10, g5 = (read_obj(whole / "cells" / f"pig__posealign__s0__g{g}" / "a_pig" / "mesh.obj")[0] for g in (10, 5))
    assert np.abs(g10 - g5).max() > 0
    rc = json.loads((whole / "cells" / "pig__posealign__s0__g5" / "config.json").read_text())["settings"]["run_config"]
    assert rc["stage2"]["guidance_scale"] == 5.0


@pytest.mark.slow
def test_the_issues_grid_two_shards_one_killed_and_rerun_give_the_unsharded_table(root, capsys):
    """The acceptance grid: 2 meshes × 3 prompts × 2 seeds × 2 presets at 2 + 2 steps; shards 0/2 and 1/2 (shard 1
    stopped inside a cell, as a kill leaves it, then rerun: only its missing cells run), collected, equal one sweep."""
    write_creature_obj(root / "pig3.obj", "pig", "standing")
    settings = {k: v for k, v in SETTINGS.items() if k != "stage2_steps"}  # the bundle's recommended 2 + 2 steps
    doc = grid_doc(meshes=["creature.obj", "pig3.obj"], prompts=["a giraffe", "a horse", "a pig"], settings=settings)
    (root / "issue.toml").write_text(toml(doc))
    whole, split = root / "issue_whole", root / "issue_split"
    assert main([root / "issue.toml", "--out", whole, "--quiet", "--collect"]) == 0
    assert main([root / "issue.toml", "--out", split, "--shard", "0/2", "--quiet"]) == 0
    # 6 steps: its first cell (2 + 2 steps) finished, its second stopped at the end of Stage I
    assert main([root / "issue.toml", "--out", split, "--shard", "1/2", "--stop-after", "6", "--quiet"]) == 0
    done_before = {c.name: files_of(c) for c in (split / "cells").iterdir() if pl.cell_state(c) == "finished"}
    assert len(done_before) == 5  # shard 0's four cells and shard 1's first
    capsys.readouterr()
    assert main([root / "issue.toml", "--out", split, "--shard", "1/2", "--quiet"]) == 0
    assert "shard 1/2: 4 cell(s): 2 run, 1 resumed, 1 finished before" in capsys.readouterr().out
    assert {name: files_of(split / "cells" / name) for name in done_before} == done_before
    assert main(["--collect", split]) == 0
    assert (split / "table.csv").read_bytes() == (whole / "table.csv").read_bytes()
    rows = read_rows(whole / "table.csv")
    assert len(rows) == 2 * 3 * 2 * 2 and all(r["status"] == "done" for r in rows)


SWEEP_PROCESS = """
import sys
from posealign_jax import sweep
sys.exit(sweep.main(sys.argv[1:]))
"""


def _distributed(grid: Path, out: Path, *extra: str) -> list[subprocess.CompletedProcess]:
    """The sweep run by two processes joined by jax.distributed (2 CPU devices each)."""
    from test_pipeline import distributed_setup

    address, env = distributed_setup()
    procs = [subprocess.Popen([sys.executable, "-c", SWEEP_PROCESS, str(grid), "--out", str(out), "--distributed",
                               "--coordinator", address, "--num-processes", "2", "--process-id", str(i), "--quiet", *extra],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    done = []
    for p in procs:
        out_, err_ = p.communicate(timeout=1200)
        done.append(subprocess.CompletedProcess(p.args, p.returncode, out_, err_))
    return done


@pytest.mark.slow  # two processes compiling both stages at once: a few minutes of both cores
def test_a_sweep_over_two_distributed_processes_gives_the_single_process_table(root, tmp_path):
    """``sweep --distributed``: two processes joined by jax.distributed shard each cell's prompts over all 4 devices;
    process 0 alone writes DIR, and the table equals a one-process sweep's (to the sharded run's rounding). A
    distributed sweep stopped inside a cell resumes from process 0's checkpoint in both processes."""
    settings = {**SETTINGS, "stage2_steps": 2, "checkpoint_every": 1}
    doc = grid_doc(meshes=["creature.obj"], seeds=[0], presets=["posealign"], prompts=["a giraffe", "a pig", "a horse"],
                   settings=settings)
    grid = root / "grid_distributed.toml"
    grid.write_text(toml(doc))
    single = tmp_path / "single"
    assert main([grid, "--out", single, "--quiet", "--collect"]) == 0
    out = tmp_path / "distributed"
    first = _distributed(grid, out, "--stop-after", "3")  # stops inside Stage II (Stage I has 2 steps)
    for p in first:
        assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-3000:]
    cell = out / "cells" / "creature__posealign__s0"
    assert json.loads((cell / "config.json").read_text())["status"] == "stopped" and (cell / "checkpoints").is_dir()
    second = _distributed(grid, out, "--collect")
    for p in second:
        assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-3000:]
    ours = ["\n".join(ln for ln in p.stdout.splitlines() if not ln.startswith("[Gloo]")) for p in second]  # gloo's own
    assert "1 cell(s): 0 run, 1 resumed, 0 finished before" in ours[0] and ours[1] == ""
    cfg = json.loads((cell / "config.json").read_text())
    assert cfg["status"] == "done" and cfg["resumed"] is True and cfg["options"]["devices"] == "all"
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in single.iterdir())  # process 0's files only
    a, b = read_rows(single / "table.csv"), read_rows(out / "table.csv")
    assert len(a) == len(b) == 3
    for ra, rb in zip(a, b):
        for k in pl.SWEEP_ROW_COLUMNS:
            try:
                x, y = float(ra[k]), float(rb[k])
            except ValueError:
                assert ra[k] == rb[k], (k, ra[k], rb[k])
            else:
                assert abs(x - y) <= 1e-3 * max(1.0, abs(x)), (k, x, y)
    verts = [read_obj(d / "cells" / "creature__posealign__s0" / "a_pig" / "mesh.obj")[0] for d in (single, out)]
    np.testing.assert_allclose(verts[1], verts[0], rtol=1e-4, atol=1e-5)


def test_distributed_flags_are_checked_before_any_model_loads(root, capsys):
    for argv, says in [
        ([root / "grid.toml", "--out", root / "x", "--coordinator", "localhost:1"], "add --distributed"),
        ([root / "grid.toml", "--out", root / "x", "--distributed", "--shard", "0/2"], "give one of them"),
        ([root / "grid.toml", "--out", root / "x", "--distributed", "--coordinator", "localhost:1"], "or none"),
        ([root / "grid.toml", "--out", root / "x", "--distributed", "--coordinator", "localhost:1", "--num-processes", "2",
          "--process-id", "2"], "--process-id 2: give 0..1"),
        (["--collect", root / "x", "--distributed"], "runs a grid"),
    ]:
        assert main(argv) == 2
        assert says in one_error_line(capsys.readouterr().err)
    with pytest.raises(pl.GridError, match="needs a jax.distributed run of two or more processes"):
        pl.run_sweep(pl.load_grid(root / "grid.toml"), root / "alone", distributed=True)
    assert not (root / "x").exists() and not (root / "alone").exists()
