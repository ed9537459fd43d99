"""CLIP image/text encoding: our jitted Flax CLIP vs transformers' CLIPModel on the same weights and inputs.

    .venv/bin/python benchmarks/bench_clip.py [--config b32|tiny] [--batch 8] [--repeats 7]

Both run in this process with the same thread count (torch.set_num_threads(<cores this process may use>); XLA:CPU uses its
default pool of one thread per core). Correctness is checked first (relative error of the embeddings), compile
time is reported separately, then the two are timed interleaved and the medians compared.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import torch
import transformers

from posealign_jax.models import CLIP, clip_config_from_dict, clip_params_from_state_dict

CONFIGS = {
    # openai/clip-vit-base-patch32's architecture (151 M parameters), random weights.
    "b32": dict(text_config={}, vision_config={}, projection_dim=512),
    "tiny": dict(
        text_config=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4),
        vision_config=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4),
        projection_dim=32,
    ),
}


def _time(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=sorted(CONFIGS), default="b32")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()

    threads = len(os.sched_getaffinity(0))  # the cores this process may use (taskset), not the machine's
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    hf_config = transformers.CLIPConfig(**CONFIGS[args.config])
    model = transformers.CLIPModel(hf_config).eval()
    state = {k: v.detach().numpy() for k, v in model.state_dict().items()}
    config = clip_config_from_dict(hf_config.to_dict())
    clip = CLIP(params=clip_params_from_state_dict(config, state, "benchmark", jnp.float32), config=config)

    rng = np.random.default_rng(0)
    size = config.vision.image_size
    pixels = rng.standard_normal((args.batch, 3, size, size)).astype(np.float32)
    ids = rng.integers(0, config.text.vocab_size - 2, (args.batch, config.text.max_position_embeddings))
    ids[:, 10] = config.text.eos_token_id
    pixels_t, ids_t = torch.tensor(pixels), torch.tensor(ids)
    pixels_j, ids_j = jnp.asarray(pixels.transpose(0, 2, 3, 1)), jnp.asarray(ids, jnp.int32)

    enc_img = jax.jit(lambda c, x: c.encode_image(x))
    enc_txt = jax.jit(lambda c, i: c.encode_text(i))
    t0 = time.perf_counter()
    ours_img = enc_img(clip, pixels_j).block_until_ready()
    compile_img = time.perf_counter() - t0
    t0 = time.perf_counter()
    ours_txt = enc_txt(clip, ids_j).block_until_ready()
    compile_txt = time.perf_counter() - t0

    with torch.inference_mode():
        ref_img = model.get_image_features(pixel_values=pixels_t).pooler_output.numpy()
        ref_txt = model.get_text_features(input_ids=ids_t).pooler_output.numpy()
    err_img = float(np.abs(np.asarray(ours_img) - ref_img).max() / np.abs(ref_img).max())
    err_txt = float(np.abs(np.asarray(ours_txt) - ref_txt).max() / np.abs(ref_txt).max())

    def torch_img():
        with torch.inference_mode():
            model.get_image_features(pixel_values=pixels_t)

    def torch_txt():
        with torch.inference_mode():
            model.get_text_features(input_ids=ids_t)

    rows = {"image": ([], []), "text": ([], [])}
    for _ in range(args.repeats):  # interleave to share the machine's noise
        rows["image"][0].extend(_time(lambda: enc_img(clip, pixels_j).block_until_ready(), 1))
        rows["image"][1].extend(_time(torch_img, 1))
        rows["text"][0].extend(_time(lambda: enc_txt(clip, ids_j).block_until_ready(), 1))
        rows["text"][1].extend(_time(torch_txt, 1))

    n_params = sum(int(np.prod(v.shape)) for v in state.values() if not v.dtype.kind == "i")
    print(f"config={args.config} ({n_params / 1e6:.1f} M params) batch={args.batch} threads={threads} "
          f"jax={jax.__version__} torch={torch.__version__} transformers={transformers.__version__}")
    print(f"parity: image rel err {err_img:.1e}, text rel err {err_txt:.1e}")
    print(f"compile (ours, first call): image {compile_img:.2f} s, text {compile_txt:.2f} s")
    print(f"{'':8s}{'ours (jit) median':>20s}{'transformers median':>22s}{'ratio ours/hf':>16s}")
    for name, (ours, hf) in rows.items():
        a, b = statistics.median(ours), statistics.median(hf)
        print(f"{name:8s}{a * 1e3:17.1f} ms{b * 1e3:19.1f} ms{a / b:16.2f}")


if __name__ == "__main__":
    main()
