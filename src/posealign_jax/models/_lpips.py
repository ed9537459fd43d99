"""LPIPS (Zhang et al. 2018, version 0.1) on an AlexNet or VGG-16 trunk, read from the ``lpips`` package's layout.

``d(x0, x1) = Σ_l mean_hw( w_l · (n(f_l(x0)) − n(f_l(x1)))² )``: the trunk's activations ``f_l`` after the five
ReLUs LPIPS taps, each unit-normalised over channels (``n(f) = f / (‖f‖₂ + 1e-10)``), squared differences weighted
per channel by the non-negative linear layer ``w_l`` and averaged over positions; inputs are scaled to [-1, 1]
and then by LPIPS's per-channel shift and scale.

Weights are the state dict of ``lpips.LPIPS(net="alex" | "vgg")`` saved as safetensors — none are shipped (the
trunk is ImageNet-trained torchvision weights, the linear layers the LPIPS authors'). One line makes the file
where ``lpips`` and its weights are installed::

    python -c "import lpips, safetensors.torch as s; s.save_model(lpips.LPIPS(net='alex'), 'lpips_alex.safetensors')"
"""

from __future__ import annotations

import dataclasses
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float

#: LPIPS's input scaling layer (``(x − shift) / scale`` on [-1, 1] inputs), RGB.
SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)
EPS = 1e-10

# The torchvision trunks as LPIPS slices them: per slice, the ops in order — ("conv", index in ``features``,
# stride, padding) or ("pool", kernel, stride) — with a ReLU after every conv; a slice's last activation is tapped.
_ALEX = (
    (("conv", 0, 4, 2),),
    (("pool", 3, 2), ("conv", 3, 1, 2)),
    (("pool", 3, 2), ("conv", 6, 1, 1)),
    (("conv", 8, 1, 1),),
    (("conv", 10, 1, 1),),
)
_VGG = (
    (("conv", 0, 1, 1), ("conv", 2, 1, 1)),
    (("pool", 2, 2), ("conv", 5, 1, 1), ("conv", 7, 1, 1)),
    (("pool", 2, 2), ("conv", 10, 1, 1), ("conv", 12, 1, 1), ("conv", 14, 1, 1)),
    (("pool", 2, 2), ("conv", 17, 1, 1), ("conv", 19, 1, 1), ("conv", 21, 1, 1)),
    (("pool", 2, 2), ("conv", 24, 1, 1), ("conv", 26, 1, 1), ("conv", 28, 1, 1)),
)
#: trunk name -> (slices, first conv's kernel, channels of the five taps, smallest input side that keeps every tap non-empty)
TRUNKS = {
    "alex": (_ALEX, 11, (64, 192, 384, 256, 256), 32),
    "vgg": (_VGG, 3, (64, 128, 256, 512, 512), 16),
}

#: the smallest input side per trunk
MIN_SIZE = {name: t[3] for name, t in TRUNKS.items()}


class LPIPSWeightsError(ValueError):
    """An LPIPS weights file that cannot be used (says which file and what is wrong)."""


@partial(jax.tree_util.register_dataclass, data_fields=["params"], meta_fields=["net"])
@dataclasses.dataclass(frozen=True)
class LPIPS:
    """LPIPS weights (``params``: the ``lpips`` state-dict names → arrays, convolutions in torch's OIHW) and trunk."""

    params: dict
    net: str


def _expected(net: str) -> dict[str, tuple[int, ...]]:
    slices, k0, taps, _ = TRUNKS[net]
    shapes: dict[str, tuple[int, ...]] = {}
    cin = 3
    for s, ops in enumerate(slices, start=1):
        for op in ops:
            if op[0] != "conv":
                continue
            i = op[1]
            cout = taps[s - 1]  # every convolution of a slice has its tap's width
            k = k0 if i == 0 else (5 if net == "alex" and i == 3 else 3)
            shapes[f"net.slice{s}.{i}.weight"] = (cout, cin, k, k)
            shapes[f"net.slice{s}.{i}.bias"] = (cout,)
            cin = cout
    for l, c in enumerate(taps):
        shapes[f"lin{l}.model.1.weight"] = (1, c, 1, 1)
    return shapes


def _read_safetensors(path: Path) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    try:
        return load_file(str(path))
    except Exception as err:  # safetensors raises its own error types for corrupt headers
        raise LPIPSWeightsError(f"{path}: not a readable safetensors file ({err})") from None


def _weights_file(path: Path) -> Path:
    if path.is_dir():
        files = sorted(path.glob("*.safetensors"))
        if len(files) != 1:
            pickled = sorted(p.name for p in path.iterdir() if p.suffix in (".pth", ".pt", ".bin"))
            hint = f" (found {', '.join(pickled)}: see below)" if pickled else ""
            raise LPIPSWeightsError(f"{path}: expected exactly one *.safetensors LPIPS weights file, found {len(files)}{hint}")
        return files[0]
    if not path.is_file():
        raise LPIPSWeightsError(f"{path}: no such LPIPS weights file")
    if path.suffix in (".pth", ".pt", ".bin"):
        raise LPIPSWeightsError(
            f"{path}: a pickled torch file, which is not loaded (unpickling can run code). Convert it once where lpips is "
            "installed: python -c \"import lpips, safetensors.torch as s; "
            "s.save_model(lpips.LPIPS(net='alex'), 'lpips_alex.safetensors')\""
        )
    return path


def load_lpips(path: str | Path) -> LPIPS:
    """LPIPS from a safetensors file (or a folder holding one) with an ``lpips.LPIPS`` state dict, float32.

    The trunk (AlexNet or VGG-16) is recognised from the first convolution's kernel. Mismatches raise
    :class:`LPIPSWeightsError` listing the missing, unexpected and mis-shaped tensors.
    """
    file = _weights_file(Path(path))
    raw = _read_safetensors(file)
    first = raw.get("net.slice1.0.weight")
    if first is None or first.ndim != 4:
        raise LPIPSWeightsError(f"{file}: no 'net.slice1.0.weight' convolution: not an lpips.LPIPS state dict")
    net = {11: "alex", 3: "vgg"}.get(int(first.shape[-1]))
    if net is None:
        raise LPIPSWeightsError(f"{file}: a {first.shape[-1]}×{first.shape[-1]} first convolution is neither AlexNet's (11) "
                                "nor VGG-16's (3); only net='alex' and net='vgg' are supported")
    want = _expected(net)
    # lpips registers each linear layer twice, as ``lin<l>`` and ``lins.<l>`` (one tensor; safetensors' save_model
    # keeps one of the names), and its scaling constants as buffers.
    for l in range(5):
        alias = f"lins.{l}.model.1.weight"
        if alias in raw:
            raw.setdefault(f"lin{l}.model.1.weight", raw[alias])
    tolerated = {f"lins.{l}.model.1.weight" for l in range(5)} | {"scaling_layer.shift", "scaling_layer.scale"}
    missing = sorted(set(want) - set(raw))
    unexpected = sorted(set(raw) - set(want) - tolerated)
    shaped = sorted(f"{k} {tuple(raw[k].shape)} (expected {want[k]})" for k in set(want) & set(raw) if tuple(raw[k].shape) != want[k])
    if missing or unexpected or shaped:
        parts = [f"missing: {', '.join(missing)}" if missing else "", f"unexpected: {', '.join(unexpected)}" if unexpected else "",
                 f"wrong shape: {'; '.join(shaped)}" if shaped else ""]
        raise LPIPSWeightsError(f"{file}: not an lpips.LPIPS(net={net!r}) state dict — " + "; ".join(p for p in parts if p))
    for name in ("scaling_layer.shift", "scaling_layer.scale"):
        if name in raw and not np.allclose(raw[name].ravel(), SHIFT if name.endswith("shift") else SCALE, atol=1e-6):
            raise LPIPSWeightsError(f"{file}: {name} = {raw[name].ravel().tolist()} is not LPIPS v0.1's scaling")
    bad = [k for k in want if not np.all(np.isfinite(raw[k]))]
    if bad:
        raise LPIPSWeightsError(f"{file}: non-finite values in {', '.join(bad)}")
    return LPIPS(params={k: jnp.asarray(raw[k], jnp.float32) for k in want}, net=net)


def _conv(x: Float[Array, "B H W Ci"], w: Float[Array, "Co Ci k k"], b: Float[Array, " Co"], stride: int, pad: int):
    y = jax.lax.conv_general_dilated(x, jnp.transpose(w, (2, 3, 1, 0)), (stride, stride), [(pad, pad), (pad, pad)],
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=jax.lax.Precision.HIGHEST)
    return jax.nn.relu(y + b)


def _pool(x: Float[Array, "B H W C"], kernel: int, stride: int):
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, kernel, kernel, 1), (1, stride, stride, 1), "VALID")


def lpips_features(model: LPIPS, images01: Float[Array, "B H W 3"]) -> list[Float[Array, "B h w C"]]:
    """The five tapped trunk activations of images in [0, 1] (after LPIPS's input scaling)."""
    x = (2.0 * images01 - 1.0 - jnp.asarray(SHIFT, images01.dtype)) / jnp.asarray(SCALE, images01.dtype)
    taps = []
    for s, ops in enumerate(TRUNKS[model.net][0], start=1):
        for op in ops:
            if op[0] == "pool":
                x = _pool(x, op[1], op[2])
            else:
                _, i, stride, pad = op
                x = _conv(x, model.params[f"net.slice{s}.{i}.weight"], model.params[f"net.slice{s}.{i}.bias"], stride, pad)
        taps.append(x)
    return taps


def lpips_distance(model: LPIPS, x0: Float[Array, "B H W 3"], x1: Float[Array, "B H W 3"]) -> Float[Array, " B"]:
    """(B,) LPIPS distances between two batches of NHWC images in [0, 1] (each side ≥ the trunk's minimum)."""
    if x0.shape != x1.shape or x0.ndim != 4 or x0.shape[-1] != 3:
        raise ValueError(f"lpips_distance: need two (B, H, W, 3) batches of one shape, got {x0.shape} and {x1.shape}")
    least = TRUNKS[model.net][3]
    if min(x0.shape[1:3]) < least:
        raise ValueError(f"lpips_distance: images of {x0.shape[1]}×{x0.shape[2]} are too small for the {model.net} trunk "
                         f"(at least {least}×{least})")
    total = jnp.zeros(x0.shape[0], jnp.float32)
    for l, (f0, f1) in enumerate(zip(lpips_features(model, x0), lpips_features(model, x1))):
        n0 = f0 / (jnp.sqrt(jnp.sum(f0 * f0, axis=-1, keepdims=True)) + EPS)
        n1 = f1 / (jnp.sqrt(jnp.sum(f1 * f1, axis=-1, keepdims=True)) + EPS)
        w = model.params[f"lin{l}.model.1.weight"].reshape(-1)
        total = total + jnp.mean(jnp.einsum("bhwc,c->bhw", (n0 - n1) ** 2, w, precision=jax.lax.Precision.HIGHEST), axis=(1, 2))
    return total


__all__ = ["LPIPS", "LPIPSWeightsError", "MIN_SIZE", "TRUNKS", "load_lpips", "lpips_distance", "lpips_features"]
