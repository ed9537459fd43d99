"""LPIPS parity with the ``lpips`` package (its LPIPS module, scaling layer and shipped v0.1 linear layers) on random
trunks, and the loader's errors.

``lpips`` imports torchvision for its trunks, and torchvision's PyPI wheel does not load against the CPU torch build
here, so the test installs a stand-in ``torchvision.models`` whose ``alexnet`` / ``vgg16`` build torchvision's
``features`` layer sequences (the published architectures) with random weights; everything else is lpips's own code.
"""

from __future__ import annotations

import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import torch

nn = torch.nn


def _features(spec):
    layers = []
    for item in spec:
        if item == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        elif item == "M3":
            layers.append(nn.MaxPool2d(kernel_size=3, stride=2))
        else:
            cin, cout, k, stride, pad = item
            layers += [nn.Conv2d(cin, cout, k, stride=stride, padding=pad), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


ALEX = [(3, 64, 11, 4, 2), "M3", (64, 192, 5, 1, 2), "M3", (192, 384, 3, 1, 1), (384, 256, 3, 1, 1), (256, 256, 3, 1, 1), "M3"]
VGG16 = [(3, 64, 3, 1, 1), (64, 64, 3, 1, 1), "M", (64, 128, 3, 1, 1), (128, 128, 3, 1, 1), "M",
         (128, 256, 3, 1, 1), (256, 256, 3, 1, 1), (256, 256, 3, 1, 1), "M",
         (256, 512, 3, 1, 1), (512, 512, 3, 1, 1), (512, 512, 3, 1, 1), "M",
         (512, 512, 3, 1, 1), (512, 512, 3, 1, 1), (512, 512, 3, 1, 1), "M"]


@pytest.fixture(scope="module")
def lpips_module():
    def trunk(spec):
        def build(pretrained=False, **_):
            assert not pretrained, "the test never asks for downloaded weights"
            return types.SimpleNamespace(features=_features(spec))
        return build

    tv = types.ModuleType("torchvision")
    tv.models = types.SimpleNamespace(alexnet=trunk(ALEX), vgg16=trunk(VGG16), squeezenet1_1=None)
    saved = {k: sys.modules.get(k) for k in ("torchvision", "torchvision.models")}
    sys.modules["torchvision"], sys.modules["torchvision.models"] = tv, tv.models
    try:
        try:
            import lpips
        except ImportError:
            pytest.fail("the lpips package is missing: `make test` installs it (pip install --no-deps lpips==0.1.4)")
        yield lpips
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def _save(model, path):
    from safetensors.torch import save_model

    save_model(model, str(path))  # the documented conversion (lpips shares each linear layer under two names)
    return path


@pytest.mark.parametrize("net,size", [("alex", 64), ("vgg", 32)])
def test_lpips_matches_the_lpips_package(lpips_module, net, size, tmp_path):
    from posealign_jax.models import load_lpips, lpips_distance

    torch.manual_seed(0)
    ref = lpips_module.LPIPS(pretrained=True, net=net, pnet_rand=True, verbose=False).eval()  # its v0.1 linear layers
    model = load_lpips(_save(ref, tmp_path / f"lpips_{net}.safetensors"))
    assert model.net == net
    rng = np.random.default_rng(1)
    x0 = rng.uniform(0, 1, (3, size, size, 3)).astype(np.float32)
    x1 = np.clip(x0 + rng.normal(0, 0.2, x0.shape), 0, 1).astype(np.float32)
    x1[2] = rng.uniform(0, 1, x1[2].shape)  # one pair far apart
    with torch.no_grad():
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a.transpose(0, 3, 1, 2)))  # noqa: E731
        theirs = ref(t(x0), t(x1), normalize=True).numpy().reshape(-1)
    ours = np.asarray(jax.jit(lpips_distance)(model, jnp.asarray(x0), jnp.asarray(x1)))
    assert theirs.min() > 0 and theirs[2] > theirs[0]
    np.testing.assert_allclose(ours, theirs, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(lpips_distance(model, jnp.asarray(x0), jnp.asarray(x0))), 0.0, atol=1e-7)


def test_lpips_loader_errors(lpips_module, tmp_path):
    from safetensors.numpy import save_file

    from posealign_jax.models import LPIPSWeightsError, load_lpips, lpips_distance

    torch.manual_seed(0)
    sd = {k: v.numpy().copy() for k, v in lpips_module.LPIPS(pretrained=False, net="alex", pnet_rand=True, verbose=False).state_dict().items()}
    with pytest.raises(LPIPSWeightsError, match="no such LPIPS weights file"):
        load_lpips(tmp_path / "absent.safetensors")
    (tmp_path / "alex.pth").write_bytes(b"not loaded")
    with pytest.raises(LPIPSWeightsError, match="pickled torch file.*safetensors"):
        load_lpips(tmp_path / "alex.pth")
    with pytest.raises(LPIPSWeightsError, match="exactly one"):
        load_lpips(tmp_path)  # a folder with only the pickled file
    broken = dict(sd)
    del broken["lin3.model.1.weight"], broken["lins.3.model.1.weight"]
    broken["net.slice2.3.weight"] = broken["net.slice2.3.weight"][:, :, :3, :3].copy()
    broken["extra.weight"] = np.zeros(3, np.float32)
    save_file(broken, str(tmp_path / "broken.safetensors"))
    with pytest.raises(LPIPSWeightsError) as err:
        load_lpips(tmp_path / "broken.safetensors")
    msg = str(err.value)
    assert "missing: lin3.model.1.weight" in msg and "unexpected: extra.weight" in msg and "net.slice2.3.weight (192, 64, 3, 3)" in msg
    squeeze = {"net.slice1.0.weight": np.zeros((64, 3, 7, 7), np.float32)}
    save_file(squeeze, str(tmp_path / "sq.safetensors"))
    with pytest.raises(LPIPSWeightsError, match="only net='alex' and net='vgg'"):
        load_lpips(tmp_path / "sq.safetensors")
    (tmp_path / "corrupt.safetensors").write_bytes(b"\x00" * 20)
    with pytest.raises(LPIPSWeightsError, match="not a readable safetensors"):
        load_lpips(tmp_path / "corrupt.safetensors")
    good = tmp_path / "good"
    good.mkdir()
    save_file(sd, str(good / "w.safetensors"))
    model = load_lpips(good)  # a folder with one weights file
    with pytest.raises(ValueError, match="too small for the alex trunk"):
        lpips_distance(model, jnp.zeros((1, 16, 16, 3)), jnp.zeros((1, 16, 16, 3)))
