"""``benchmarks/device_check.sh``, the check to run when an accelerator is available: it parses, and its CPU dry mode
runs the whole chain (a test on the backend, a Stage II step of a small IF-topology U-Net, the plan beside it)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import REPO

SCRIPT = REPO / "benchmarks" / "device_check.sh"


def test_the_device_check_parses_and_refuses_unknown_arguments():
    assert subprocess.run(["bash", "-n", str(SCRIPT)], check=False).returncode == 0
    bad = subprocess.run(["bash", str(SCRIPT), "--gpu"], capture_output=True, text=True, check=False)
    assert bad.returncode == 2 and "unknown argument --gpu" in bad.stderr


def test_the_device_checks_dry_mode_runs_on_the_cpu(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path), "PY": sys.executable}
    proc = subprocess.run(["bash", str(SCRIPT), "--dry"], capture_output=True, text=True, env=env, check=False, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    step = json.loads((tmp_path / "step.json").read_text().strip().splitlines()[-1])
    assert step["dry"] and step["finite"] and step["step_s"] > 0
    assert step["planned_peak_bytes"] > 0  # the plan's figure for the same step
    assert "passed" in (tmp_path / "tests.txt").read_text()
