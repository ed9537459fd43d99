"""A job's output folder: claimed with a lock for the run's lifetime, never reused silently, one folder per prompt.

Layout (``pipeline.run_job``)::

    OUT/config.json                  resolved settings, prompts, seed, models, versions; the marker of a run folder
    OUT/source.obj                   the source as loaded (the layout every mesh.obj has)
    OUT/checkpoints/stage{1,2}.npz   optimisation states (``resume=True`` continues from them)
    OUT/<prompt slug>/               mesh.obj, stage1.obj, renders.png, turntable.gif, loss.png, metrics.json, config.json
    OUT/index.html, OUT/_report/     the run's report page and its scripts (``_report.py``)

An existing non-empty OUT is continued only by a resume of the same settings, replaced only with ``overwrite`` when
this tool wrote it, and refused otherwise. A run holds OUT/.lock while it runs: a second run into the same OUT is
refused naming the first one's pid, and a lock left by a dead process is taken over.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import socket
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ._inputs import JobError

#: The marker: OUT/config.json's "tool" (the command line's module name; library runs write the same folders).
TOOL = "posealign_jax.run"
CONFIG, SOURCE, CHECKPOINTS = "config.json", "source.obj", "checkpoints"
#: The report page and its folder of scripts (``_report.py``); no prompt slug starts with "_".
REPORT, REPORT_ASSETS = "index.html", "_report"
#: OUT/LOCK: created with O_CREAT | O_EXCL for the run's lifetime (holding "PID HOST"), so two runs never share an OUT.
LOCK = ".lock"


def slugify(text: str) -> str:
    """A folder name for a prompt: lower case, runs of other characters as ``_``, at most 60 characters."""
    slug = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:60].strip("_")
    return slug or "prompt"


def prompt_slugs(prompts: Sequence[str]) -> list[str]:
    """One distinct slug per prompt (repeats get ``_2``, ``_3``; the checkpoints folder's name is avoided)."""
    out: list[str] = []
    for p in prompts:
        base = slugify(p)
        base = base + "_prompt" if base == CHECKPOINTS else base
        slug, k = base, 2
        while slug in out:
            slug, k = f"{base}_{k}", k + 1
        out.append(slug)
    return out


def _read_marker(out: Path) -> dict[str, Any] | None:
    """The config.json this tool wrote into ``out``, or None."""
    try:
        cfg = json.loads((out / CONFIG).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return cfg if isinstance(cfg, dict) and cfg.get("tool") == TOOL else None


@dataclasses.dataclass
class Claim:
    """This run's hold on OUT: its lock file, what it holds, and the folders the claim created (deepest first)."""

    lock: Path
    owner: str
    created: list[Path]

    def release(self) -> None:
        """Remove the lock (if it is still ours), then the created folders that are still empty."""
        try:
            if self.lock.read_text(encoding="utf-8") == self.owner:
                self.lock.unlink()
        except OSError:
            pass
        for folder in self.created:
            try:
                folder.rmdir()
            except OSError:
                break  # not empty: the run wrote into it


def _lock_holder(lock: Path) -> tuple[int | None, str | None, bool]:
    """(pid, host, alive) of an existing lock file; unreadable or half-written locks count as alive."""
    try:
        pid_text, host = lock.read_text(encoding="utf-8").split()
        pid = int(pid_text)
    except (OSError, ValueError):
        return None, None, True
    if host != socket.gethostname() or pid == os.getpid():
        return pid, host, True  # another machine's process cannot be checked; this process is alive
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return pid, host, False
    except OSError:  # e.g. PermissionError: it exists under another user
        pass
    return pid, host, True


def claim_out(out: Path) -> Claim:
    """Create ``out`` (and missing parents) and claim it with OUT/.lock; JobError if it cannot be created or written,
    or if another live run holds it. Done before any model loads, so a bad --out fails at once."""
    missing, p = [], out
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    if not p.is_dir():
        where = "exists and is not a folder" if p == out else f"cannot be created: {p} is a file, not a folder"
        raise JobError(f"--out {out} {where}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise JobError(f"--out {out} cannot be created ({err.strerror or err})") from None
    claim = Claim(lock=out / LOCK, owner=f"{os.getpid()} {socket.gethostname()}", created=missing)
    for _ in range(2):
        try:
            fd = os.open(claim.lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            pid, host, alive = _lock_holder(claim.lock)
            if alive:
                where = "" if host in (None, socket.gethostname()) else f" on {host}"
                who = "another run" if pid is None else f"another run (pid {pid}{where})"
                raise JobError(f"--out {out} is in use by {who}: wait for it to end or choose another --out "
                                 f"(if that run is gone, remove {claim.lock})") from None
            try:  # a stale lock of a dead process: take it over
                claim.lock.unlink()
            except FileNotFoundError:
                pass
            continue
        except OSError as err:
            claim.release()
            raise JobError(f"--out {out} cannot be written ({err.strerror or err})") from None
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(claim.owner)
        except BaseException:  # e.g. Ctrl-C here: leave no half-written lock that would look held
            claim.lock.unlink(missing_ok=True)
            claim.release()
            raise
        return claim
    raise JobError(f"--out {out} is in use by another run (its lock {claim.lock} keeps coming back)")


def inspect_out(out: Path, *, overwrite: bool, resume: bool) -> tuple[str, dict[str, Any] | None]:
    """What to do with ``out``: ``"new"``, ``"resume"`` or ``"replace"`` (and its previous config); JobError otherwise."""
    if overwrite and resume:
        raise JobError("--overwrite and --resume contradict each other: give one of them")
    if out.exists() and not out.is_dir():
        raise JobError(f"--out {out} exists and is not a folder")
    if not out.exists() or not any(p.name != LOCK for p in out.iterdir()):  # our own lock is no content
        return "new", None
    previous = _read_marker(out)
    if resume:
        if previous is None:
            raise JobError(f"--resume: {out} is not a run folder of {TOOL} (no {CONFIG} with its marker)")
        return "resume", previous
    if overwrite:
        if previous is None:
            raise JobError(f"--overwrite: {out} was not created by {TOOL} (no {CONFIG} with its marker); refusing to "
                             "replace it: remove it yourself or choose another --out")
        own = {CONFIG, SOURCE, CHECKPOINTS, LOCK, REPORT, REPORT_ASSETS, *(p.get("slug") for p in previous.get("prompts", []))}
        foreign = sorted(p.name for p in out.iterdir() if p.name not in own)
        if foreign:
            raise JobError(f"--overwrite: {out} holds files {TOOL} did not write ({', '.join(foreign[:5])}); refusing to replace it")
        return "replace", previous
    raise JobError(f"--out {out} already exists and is not empty; pass --overwrite to replace a run of this tool, or "
                     "--resume to continue it")
