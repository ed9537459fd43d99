"""One Stage II step at the paper's setting on an accelerator, with random weights of IF-I-XL's shapes, beside the
plan's prediction (``benchmarks/device_check.sh`` runs it; ``--dry`` runs a small IF-topology model on the CPU).

The U-Net's weights are drawn on the device, leaf by leaf, in the run's dtype (a host draw of 4.3 B float64 values
would need 34 GB); the prompts' text states are random (the step never runs T5). It compiles the step once, times
``--steps`` calls after a warm-up, reads the device's ``peak_bytes_in_use`` where the backend reports it, and prints
the plan's peak for the same step (``pipeline.lower_step`` on abstract models, XLA's memory analysis on this
backend) beside it, as one JSON line.

    python benchmarks/device_step.py --dtype float16 --prompts 3 --views 8 --mesh ../shared/meshes/bird.obj
    python benchmarks/device_step.py --dry
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from posealign_jax import pipeline as pl
from posealign_jax.geometry import poisson_system
from posealign_jax.guidance import schedule_from_config
from posealign_jax.models import UNet, abstract_unet

HERE = Path(__file__).resolve().parent
REFERENCE = Path(pl.__file__).parent / "reference" / "if-i-xl"


def random_unet(config: dict, dtype: str, key) -> UNet:
    """A U-Net of ``config`` with N(0, 0.02²) weights drawn on the default device in ``dtype`` (norm scales 1)."""
    abstract = abstract_unet(config, dtype=dtype)
    leaves, tree = jax.tree_util.tree_flatten_with_path(abstract.params)
    out = []
    for i, (path, leaf) in enumerate(leaves):
        name = str(getattr(path[-1], "key", path[-1]))
        if name == "scale":
            out.append(jnp.ones(leaf.shape, leaf.dtype))
        else:
            out.append((0.02 * jax.random.normal(jax.random.fold_in(key, i), leaf.shape, jnp.float32)).astype(leaf.dtype))
    return UNet(abstract.config, jax.tree_util.tree_unflatten(tree, out))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dry", action="store_true", help="a small IF-topology U-Net at 32², one prompt and view, on any backend")
    ap.add_argument("--dtype", default="float16", choices=("float16", "bfloat16", "float32"))
    ap.add_argument("--prompts", type=int, default=3)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--steps", type=int, default=3, help="timed steps after the warm-up")
    ap.add_argument("--mesh", default=None, help="source mesh (default: the embedded default creature)")
    a = ap.parse_args(argv)
    if a.dry:
        sys.path.insert(0, str(HERE))
        from bench_models import if_topology

        config = {**if_topology(32), "sample_size": 32}
        a.prompts, a.views, a.steps, text = 1, 1, 1, (16, 64)
    else:
        config = json.loads((REFERENCE / "unet" / "config.json").read_text())
        text = (77, 4096)  # IF's prompt length, T5-XXL's width
    schedule = schedule_from_config(json.loads((REFERENCE / "scheduler" / "scheduler_config.json").read_text()), where="IF")
    mesh, _ = pl.load_source(a.mesh, None)
    st = dataclasses.replace(pl.preset("posealign").stage2, views=a.views)
    z = np.asarray(jax.random.normal(jax.random.key(1), (a.prompts, *text)), np.float32)
    emb = pl.PromptEmbeddings(tuple(f"prompt {i}" for i in range(a.prompts)), cond=z, reference=z, uncond=z)
    system = poisson_system(np.asarray(mesh.vertices, np.float64), mesh.faces)
    abstract = pl.Priors(unet=abstract_unet(config, dtype=a.dtype), schedule=schedule)
    t0 = time.perf_counter()
    plan = pl.lower_step(mesh, abstract, emb, config=st, system=system).compile().memory_analysis()
    planned = plan.argument_size_in_bytes + plan.temp_size_in_bytes + plan.output_size_in_bytes - plan.alias_size_in_bytes
    plan_s = time.perf_counter() - t0
    real = pl.Priors(unet=random_unet(config, a.dtype, jax.random.key(0)), schedule=schedule)
    args, static = pl.step_inputs(mesh, real, emb, config=st, system=system)
    t0 = time.perf_counter()
    compiled = pl.stage_step.lower(*args, **static).compile()
    compile_s = time.perf_counter() - t0
    state = args[0]
    out, _ = compiled(state, *args[1:])
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(a.steps):
        out, _ = compiled(out, *args[1:])
    jax.block_until_ready(out)
    step_s = (time.perf_counter() - t0) / a.steps
    stats = jax.devices()[0].memory_stats() or {}
    measured = stats.get("peak_bytes_in_use")
    doc = {"backend": jax.default_backend(), "device": str(jax.devices()[0].device_kind), "dtype": a.dtype,
           "prompts": a.prompts, "views": a.views, "faces": mesh.n_faces, "dry": a.dry,
           "step_s": round(step_s, 4), "compile_s": round(compile_s, 1), "plan_s": round(plan_s, 1),
           "measured_peak_bytes": measured, "planned_peak_bytes": int(planned),
           "planned_over_measured": None if not measured else round(planned / measured, 3),
           "finite": bool(np.isfinite(np.asarray(out.params)).all())}
    print(json.dumps(doc))
    return 0 if doc["finite"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
