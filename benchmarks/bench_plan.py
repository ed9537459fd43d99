"""The plan's memory against the measured peak of the same step on this CPU (issue: ``run --plan``, validation).

For each case the plan's figure comes from ``run --plan``'s machinery: the stage's step lowered with *abstract*
models (``models.abstract_unet``: no weights) and compiled, XLA's ``memory_analysis``. The measurement runs the same
step with real (or random) weights in a fresh process and reads the kernel's high-water mark of the resident set
(``VmHWM``, reset through ``/proc/self/clear_refs`` just before the call): what the call adds to the memory the
process already holds (its arguments: the models, the state) against the plan's temporaries + outputs; and the
process's whole peak against the plan's arguments + temporaries + outputs plus the runtime's resident baseline.
glibc is told to map every block ≥ 64 KiB on its own and to give freed memory back (``MALLOC_MMAP_THRESHOLD_``,
``MALLOC_TRIM_THRESHOLD_``), so that memory freed by the compile cannot hide the call's own allocations.

    taskset -c 0 .venv/bin/python benchmarks/bench_plan.py              # every case, a table
    taskset -c 0 .venv/bin/python benchmarks/bench_plan.py --case default_s2

Cases: the default job's Stage II and Stage I steps (tiny priors, 3 prompts × 4 views); an IF-topology U-Net of
~320 M parameters (IF-I-XL's layout at 192·(1, 2, 3, 4) channels, random weights) at 64², one prompt × 4 views and
3 prompts × 4 views.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CASES = ("default_s2", "default_s1", "if320m_1x4", "if320m_3x4")
MALLOC = {"MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_TRIM_THRESHOLD_": "0", "MALLOC_ARENA_MAX": "1"}


def _status(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(field)


def _case(name: str):
    """(mesh, real priors, abstract priors, embeddings, stage config) of a case."""
    import jax
    import numpy as np

    from posealign_jax import pipeline as pl
    from posealign_jax import priors as pp
    from posealign_jax.models import abstract_clip, abstract_unet, unet_from_config

    mesh, _ = pl.load_source(None, None)
    if name.startswith("default"):
        tiny = pp.load("tiny")
        real = pl.Priors.from_tiny(tiny)
        job = pl.Job()
        config, _, _ = pl.resolve_config(job, dict(tiny.recommended))
        emb = pl.embed_prompts(real, list(job.prompts), config=config)
        st = config.stage2 if name == "default_s2" else config.stage1
        abstract = pl.Priors(unet=abstract_unet(tiny.unet.config), schedule=tiny.schedule,
                             clip=abstract_clip(tiny.clip.config), resolution=real.resolution)
        return mesh, real.for_device(), abstract, emb, st
    sys.path.insert(0, str(HERE))
    from bench_models import if_topology

    cfg = {**if_topology(192, head_dim=64, groups=32), "sample_size": 64}
    tiny = pp.load("tiny")
    unet = unet_from_config(cfg, key=jax.random.key(0))
    real = pl.Priors(unet=unet, schedule=tiny.schedule)
    abstract = pl.Priors(unet=abstract_unet(cfg), schedule=tiny.schedule)
    n = 1 if name == "if320m_1x4" else 3
    z = np.asarray(jax.random.normal(jax.random.key(1), (n, 77, 64)), np.float32)
    emb = pl.PromptEmbeddings(tuple(f"p{i}" for i in range(n)), cond=z, reference=z, uncond=z)
    st = dataclasses.replace(pl.preset("posealign").stage2, views=4)
    return mesh, real, abstract, emb, st


def _analysis(compiled) -> dict[str, int]:
    m = compiled.memory_analysis()
    return {k: int(getattr(m, f"{k}_size_in_bytes")) for k in ("argument", "temp", "output", "alias")}


def plan_case(name: str) -> dict:
    from posealign_jax import pipeline as pl

    mesh, _, abstract, emb, st = _case(name)
    return _analysis(pl.lower_step(mesh, abstract, emb, config=st).compile())


def measure_case(name: str) -> dict:
    import jax

    from posealign_jax import pipeline as pl

    base = _status("VmRSS")
    mesh, real, _, emb, st = _case(name)
    args, static = pl.step_inputs(mesh, real, emb, config=st)
    compiled = pl.stage_step.lower(*args, **static).compile()
    jax.block_until_ready(args)
    before = _status("VmRSS")
    Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current resident set
    t0 = time.perf_counter()
    out = compiled(*args)
    jax.block_until_ready(out)
    wall = time.perf_counter() - t0
    peak = _status("VmHWM")
    return {"analysis": _analysis(compiled), "rss_start": base, "rss_before_call": before, "hwm_call": peak,
            "call_s": round(wall, 2)}


def run_case(name: str) -> dict:
    env = {**os.environ, **MALLOC}
    got = {}
    for what in ("plan", "measure"):
        proc = subprocess.run([sys.executable, __file__, "--case", name, "--only", what, "--json"], env=env,
                              capture_output=True, text=True, check=False)
        if proc.returncode:
            raise RuntimeError(f"{name} {what}: {proc.stderr[-2000:]}")
        got[what] = json.loads(proc.stdout.strip().splitlines()[-1])
    p, m = got["plan"], got["measure"]
    predicted_call = p["temp"] + p["output"] - p["alias"]
    measured_call = m["hwm_call"] - m["rss_before_call"]
    return {"case": name, "plan": p, "measure": m, "predicted_call": predicted_call, "measured_call": measured_call,
            "ratio": predicted_call / measured_call if measured_call else float("nan")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", choices=CASES, action="append")
    ap.add_argument("--only", choices=("plan", "measure"), help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.only:
        doc = plan_case(a.case[0]) if a.only == "plan" else measure_case(a.case[0])
        print(json.dumps(doc))
        return 0
    rows = [run_case(c) for c in (a.case or CASES)]
    if a.json:
        print(json.dumps(rows, indent=1))
        return 0
    mb = lambda b: f"{b / 2**20:,.0f}"  # noqa: E731
    print("| case | plan: arguments | plan: temporaries + outputs | measured: the call's peak over its arguments | plan / measured | call s |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['case']} | {mb(r['plan']['argument'])} MiB | {mb(r['predicted_call'])} MiB | {mb(r['measured_call'])} MiB "
              f"| {r['ratio']:.2f} | {r['measure']['call_s']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
