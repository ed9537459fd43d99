"""Whole U-Net forwards under three convolution plans, same process: ``conv2d``'s rule, one band wherever the rule
picks Winograd, and XLA's convolution everywhere (jitted, medians of interleaved repeats; the outputs are compared).

    taskset -c 0 .venv/bin/python benchmarks/bench_unet_conv_plans.py xl_narrow64:7 xl_320_64:4
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np
import torch
from bench_models import CONFIGS, median_interleaved
from diffusers import UNet2DConditionModel

from posealign_jax.models import WinogradPlan, unet_from_state_dict, winograd_plan, winograd_plan_rule


def main() -> None:
    rule = winograd_plan
    banded = {}

    def traced_rule(shape, features, kernel, dtype):
        p = rule(shape, features, kernel, dtype)
        if p is not None and p.bands > 1:
            banded[(tuple(shape), features)] = p.bands
        return p

    def one_band(shape, features, kernel, dtype):
        p = rule(shape, features, kernel, dtype)
        return None if p is None else WinogradPlan(bands=1, band_rows=p.bands * p.band_rows)

    variants = {"rule": traced_rule, "one_band": one_band, "xla": lambda *a: None}
    for arg in sys.argv[1:] or ["xl_narrow64:5"]:
        name, repeats = arg.split(":")
        config, size, batch, text_len = CONFIGS[name]
        torch.manual_seed(0)
        unet = unet_from_state_dict(dict(config), UNet2DConditionModel(**config).eval().state_dict())
        rng = np.random.default_rng(0)
        x = jnp.asarray(rng.uniform(-1, 1, (batch, size, size, 3)).astype(np.float32))
        t = jnp.asarray(rng.integers(20, 980, batch).astype(np.float32))
        s = jnp.asarray(rng.standard_normal((batch, text_len, config["encoder_hid_dim"])).astype(np.float32))
        fns, outs = {}, {}
        for v, plan in variants.items():
            with winograd_plan_rule(plan):  # read by conv2d at trace time
                c = jax.jit(lambda u, x, t, s: u(x, t, s)).lower(unet, x, t, s).compile()
            outs[v] = np.asarray(c(unet, x, t, s))
            fns[v] = lambda c=c: jax.block_until_ready(c(unet, x, t, s))
        med = median_interleaved(fns, repeats=int(repeats))
        err = max(float(np.abs(o - outs["xla"]).max()) for o in outs.values())
        print(f"{name}: banded layers under the rule {banded or 'none'}; max |output - XLA's| {err:.1e}")
        print(f"{name}: rule {1000 * med['rule']:.0f} ms, one band {1000 * med['one_band']:.0f} ms, XLA {1000 * med['xla']:.0f} ms; "
              f"rule/XLA {med['rule'] / med['xla']:.3f}, one band/XLA {med['one_band'] / med['xla']:.3f}", flush=True)
        banded.clear()


if __name__ == "__main__":
    main()
