"""glibc allocator settings (``posealign_jax.malloc_env``): where they apply, the launcher, their effect."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from posealign_jax import malloc_env

GLIBC = malloc_env._glibc()
needs_glibc = pytest.mark.skipif(not GLIBC, reason="the settings apply to glibc only")

# a child that reports what it runs under and how many page faults a second 100 MB allocation costs it (the first
# one's memory, freed, is reused or mapped afresh)
CHILD = """
import os, resource, sys
import numpy as np
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
a = np.ones(25_000_000, np.float32); del a
f0 = faults(); a = np.ones(25_000_000, np.float32); f1 = faults()
print(os.environ.get("MALLOC_ARENA_MAX", "-"), f1 - f0, " ".join(sys.argv[1:]))
"""


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in malloc_env.KEEP_FREED and k != malloc_env.OPT_OUT}
    return {**env, **extra}


def test_environment_adds_the_settings_only_where_they_apply():
    base = {"PATH": "/bin"}
    assert malloc_env.environment(base, glibc=True) == {"PATH": "/bin", **malloc_env.KEEP_FREED}
    assert malloc_env.environment(base, glibc=False) is None
    assert malloc_env.environment({**base, malloc_env.OPT_OUT: "1"}, glibc=True) is None
    assert malloc_env.environment({**base, malloc_env.OPT_OUT: "0"}, glibc=True) == {
        "PATH": "/bin", malloc_env.OPT_OUT: "0", **malloc_env.KEEP_FREED}
    for key in malloc_env.KEEP_FREED:  # any one set by the user: theirs is kept, nothing is added
        assert malloc_env.environment({**base, key: "8"}, glibc=True) is None


@needs_glibc
def test_a_process_started_by_the_launcher_reuses_freed_memory():
    def run(env):
        cmd = [sys.executable, "-m", "posealign_jax.malloc_env", sys.executable, "-c", CHILD, "a b"]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        arena, faults, args = out.stdout.split(maxsplit=2)
        return arena, int(faults), args.strip()

    arena, tuned, args = run(_clean_env())
    assert (arena, args) == ("1", "a b")  # under the settings, with its arguments
    arena_default, default, _ = run(_clean_env(**{malloc_env.OPT_OUT: "1"}))
    assert arena_default == "-"
    # 100 MB is 24,414 pages: reused, it costs (almost) no fault; mapped afresh, it faults again (~900 here)
    assert tuned <= 16 < default, (tuned, default)


@needs_glibc
def test_the_launcher_runs_a_command_under_the_settings():
    code = "import os; print(os.environ['MALLOC_MMAP_MAX_'], os.environ['MALLOC_TRIM_THRESHOLD_'])"
    out = subprocess.run([sys.executable, "-m", "posealign_jax.malloc_env", sys.executable, "-c", code],
                         env=_clean_env(), capture_output=True, text=True, check=True)
    kept = malloc_env.KEEP_FREED
    assert out.stdout.split() == [kept["MALLOC_MMAP_MAX_"], kept["MALLOC_TRIM_THRESHOLD_"]]


def test_the_launcher_reports_a_command_it_cannot_run(capsys):
    assert malloc_env.main(["/nonexistent/command"]) == 2
    err = capsys.readouterr().err
    assert "malloc_env: error: cannot run '/nonexistent/command'" in err
    assert malloc_env.main([]) == 2
    assert "usage: python -m posealign_jax.malloc_env COMMAND" in capsys.readouterr().err
