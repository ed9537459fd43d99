"""glibc ``malloc`` settings that keep freed memory for reuse, and a launcher that runs a command under them.

XLA:CPU and torch allocate every call's large buffers (activations, temporaries: hundreds of MB for a U-Net forward)
with ``malloc``. By default glibc gives each block above its mmap threshold (at most 32 MiB), and each large block a
worker thread asks for, a mapping of its own, and unmaps it when it is freed; so every call page-faults, and the
kernel zeroes a page, for every 4 KiB it touches again. On this project's sandboxed CPU machines a fault costs ~10 µs
(an IF-XL-like forward: 170,000 faults, over a second per call). These settings keep freed memory in the heap instead:

    MALLOC_ARENA_MAX=1                 every thread allocates from the main heap (a worker thread's own arena maps
                                       each large block separately, whatever the other settings say)
    MALLOC_MMAP_MAX_=0                 no block gets its own mapping
    MALLOC_TRIM_THRESHOLD_=2**40       freed memory is not given back to the system while the process runs

glibc reads them once, when a process starts, so they are set for a new process, by this launcher (opt-in)::

    python -m posealign_jax.malloc_env COMMAND [ARG ...]
    python -m posealign_jax.malloc_env python -m posealign_jax.run --model IF-I-XL-v1.0/ ...

What they change is measured in ``benchmarks/RESULTS.md``, "The allocator" (``benchmarks/bench_malloc.py`` runs a
benchmark under both, alternately): an IF-XL-like U-Net forward 0.68× (diffusers' 0.78×), but no gain on the
embedded default job (its small models and renders, within the noise or slower), which is why nothing applies them
by default. The cost: the process keeps its peak heap until it exits. Nothing changes where they do not apply (not
Linux with glibc), where the user has set any of the three variables (their choice is kept), or with
``POSEALIGN_SYSTEM_MALLOC=1`` in the environment.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import Mapping, Sequence

__all__ = ["KEEP_FREED", "OPT_OUT", "environment", "main"]

#: The settings, as environment variables glibc reads at start-up.
KEEP_FREED: dict[str, str] = {
    "MALLOC_ARENA_MAX": "1",
    "MALLOC_MMAP_MAX_": "0",
    "MALLOC_TRIM_THRESHOLD_": str(1 << 40),
}
#: Set to 1 (or anything but empty / 0) to run under the system's default allocator settings.
OPT_OUT = "POSEALIGN_SYSTEM_MALLOC"


def _glibc() -> bool:
    return sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


def environment(env: Mapping[str, str] | None = None, *, glibc: bool | None = None) -> dict[str, str] | None:
    """``env`` (default ``os.environ``) with :data:`KEEP_FREED` added, or None when they should not be applied.

    None: not glibc, the opt-out is set, or ``env`` already sets one of the variables (the user's choice).
    """
    env = dict(os.environ if env is None else env)
    if not (_glibc() if glibc is None else glibc):
        return None
    if env.get(OPT_OUT, "") not in ("", "0"):
        return None
    if any(k in env for k in KEEP_FREED):
        return None
    return {**env, **KEEP_FREED}


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m posealign_jax.malloc_env COMMAND [ARG ...]``: run COMMAND under the settings (where they apply)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.split("\n\n")[0] + "\n\nusage: python -m posealign_jax.malloc_env COMMAND [ARG ...]",
              file=sys.stderr if not argv else sys.stdout)
        return 2 if not argv else 0
    env = environment() or dict(os.environ)
    try:
        os.execvpe(argv[0], argv, env)
    except OSError as exc:
        print(f"malloc_env: error: cannot run {argv[0]!r}: {exc.strerror}", file=sys.stderr)
        return 2
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())
