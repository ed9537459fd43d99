"""experiments/train_sharing.py refuses bad flags with one line and exit 2, before any model loads."""

import importlib
import json
import sys
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.fixture(scope="module")
def train_sharing():
    sys.path.insert(0, str(EXPERIMENTS))
    try:
        yield importlib.import_module("train_sharing")
    finally:
        sys.path.remove(str(EXPERIMENTS))


def _refused(mod, argv, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        mod.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    return err[-1]


class _Stop(Exception):
    pass


def test_resume_with_other_training_flags_is_refused_and_names_them(train_sharing, tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"

    def stop(*_):
        raise _Stop

    monkeypatch.setattr(train_sharing.ppriors, "load", stop)  # the run stops where its models would load
    with pytest.raises(_Stop):
        train_sharing.main(["--out", str(out), "--batch", "16"])
    assert json.loads((out / "args.json").read_text())["batch"] == 16
    (out / "checkpoint.msgpack").write_bytes(b"")
    line = _refused(train_sharing, ["--out", str(out), "--resume", "--batch", "8", "--steps", "2000"], capsys)
    assert "--batch 8, the run's 16" in line and "steps" not in line
    with pytest.raises(_Stop):  # the same flags (and another step count) resume
        train_sharing.main(["--out", str(out), "--resume", "--batch", "16", "--steps", "2000"])


def test_snapshot_step_that_was_not_kept_is_refused_with_the_kept_steps(train_sharing, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "ema_step100.msgpack").write_bytes(b"")
    line = _refused(train_sharing, ["--out", str(out), "--snapshot", str(tmp_path / "snap"), "--step", "50"], capsys)
    assert "ema_step50.msgpack does not exist" in line and "are: 100" in line
    assert not (tmp_path / "snap").exists()


def test_step_without_snapshot_and_a_species_without_poses_are_refused(train_sharing, tmp_path, capsys):
    assert "--step goes with --snapshot" in _refused(train_sharing, ["--out", str(tmp_path / "r"), "--step", "5"], capsys)
    line = _refused(train_sharing, ["--out", str(tmp_path / "r"), "--pair-weights", "giraffe:standing=0"], capsys)
    assert "every pose of giraffe has weight 0" in line
    assert not (tmp_path / "r").exists()
