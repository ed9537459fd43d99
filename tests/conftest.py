"""Shared fixtures. x64 is off by default (as for users); geometry checks opt in with ``x64``."""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import jax
import pytest

# A compilation cache for this test session only (a fresh folder, removed at exit, so no test depends on an
# earlier run). Many tests build the same programs through new closures — every training run's step, every
# in-process `run.main` — and a repeated XLA compile becomes a cache read: the CLIP tokenizer resume/warm-start
# test, three training runs, went from 53 s to 25 s. POSEALIGN_TEST_NO_XLA_CACHE=1 turns it off.
if not os.environ.get("POSEALIGN_TEST_NO_XLA_CACHE"):
    _XLA_CACHE = tempfile.mkdtemp(prefix="posealign-test-xla-cache-")
    atexit.register(shutil.rmtree, _XLA_CACHE, ignore_errors=True)
    jax.config.update("jax_compilation_cache_dir", _XLA_CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# LLVM at -O1 instead of XLA:CPU's default -O2 for the test session: compilation dominates this suite, and -O1
# halves it (the tiny IF's training step: 21 -> 12 s) while the compiled code ran as fast (0.051 vs 0.051 s per
# step); -O0 compiled no faster and ran 2x slower. The HLO and its fusions are unchanged and neither level uses
# fast-math, but LLVM vectorises differently, so float32 results can differ in the last bit from a user's -O2 run
# (no test relies on bit-equality of two differently fused reductions). Must be set before JAX creates its CPU
# client; a level the caller chose is kept.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=1").strip()

REPO = Path(__file__).resolve().parents[1]
# Copies of the workplace's ../shared/meshes and ../shared/reference (see their README.md for
# provenance and licence), kept in the repository so a fresh clone tests the same files.
SHARED_MESHES = REPO / "tests" / "data" / "meshes"
SHARED_REFERENCE = REPO / "tests" / "data" / "reference"


def shared_mesh_paths() -> list[Path]:
    """All meshes in tests/data/meshes (sorted), for parametrised tests."""
    return sorted(SHARED_MESHES.glob("*.obj"))


@pytest.fixture
def x64():
    """Run the test body with 64-bit JAX arrays."""
    with jax.enable_x64(True):
        yield
