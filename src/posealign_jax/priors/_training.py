"""The shared training loop of the tiny priors: a jitted optax step, seeded batches, atomic resumable checkpoints.

A run is a pure ``step(state, batch) -> (state, metrics)`` (jitted once) driven by :func:`train_loop` over
batches that are a function of the step alone (:func:`batch_indices`: one seeded permutation per epoch), so the
data position is the step and ``--resume`` from a checkpoint ends exactly where an uninterrupted run would.
A checkpoint (``checkpoint/state.npz`` + ``checkpoint/meta.json``, each written to a temporary file and renamed)
holds the parameters, the optimiser state, the step, the PRNG key, the parameters' moving average when the run
keeps one, the data position and the loss history.
JAX runs the step on its default device: a GPU when one is present, else the CPU.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float, Int
from .._io import jsonable, write_json

CHECKPOINT = "checkpoint"


class TrainState(NamedTuple):
    """Everything a step changes: step count, parameters, optimiser state, the PRNG key (raw uint32) and, when the
    run keeps one, the exponential moving average of the parameters (``None`` otherwise: no arrays, so the
    checkpoints of runs without it are unchanged)."""

    step: Int[Array, ""]
    params: Any
    opt_state: Any
    key: Array
    ema: Any = None


def init_state(params: Any, optimizer, *, key: Array, ema: bool = False) -> TrainState:
    """The state before the first step (``key``: a raw ``jax.random.PRNGKey``; ``ema``: keep a moving average of
    the parameters, starting at ``params``)."""
    avg = jax.tree_util.tree_map(jnp.array, params) if ema else None
    return TrainState(jnp.zeros((), jnp.int32), params, optimizer.init(params), jnp.asarray(key, jnp.uint32), avg)


def batch_indices(n: int, batch_size: int, step: int, *, seed: int) -> np.ndarray:
    """The example indices of batch ``step``: consecutive slices of one seeded permutation per epoch."""
    if n < 1 or batch_size < 1:
        raise ValueError(f"batch_indices: need n >= 1 and batch_size >= 1, got {n}, {batch_size}")
    start = step * batch_size
    out = []
    while len(out) < batch_size:
        epoch, offset = divmod(start + len(out), n)
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        out.extend(perm[offset : offset + batch_size - len(out)].tolist())
    return np.asarray(out, np.int64)


def balanced_indices(species: np.ndarray, batch_size: int, step: int, *, seed: int) -> np.ndarray:
    """Batch ``step`` drawn with replacement, every species equally likely (seeded per step: resumable)."""
    counts = np.bincount(species)
    weights = 1.0 / counts[species]
    return np.random.default_rng([seed, 7, step]).choice(len(species), size=batch_size, p=weights / weights.sum())


def _flat(tree: Any) -> dict[str, np.ndarray]:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): np.asarray(jax.device_get(v)) for p, v in leaves}


def save_checkpoint(folder: str | os.PathLike, state: TrainState, *, meta: Mapping[str, Any]) -> Path:
    """Write ``state`` and ``meta`` (JSON) into ``folder`` atomically: the old checkpoint stays valid until renamed."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / "state.tmp.npz"
    arrays = _flat(state._asdict())
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, folder / "state.npz")
    write_json(folder / "meta.json", {**meta, "step": int(state.step)})
    return folder


def load_checkpoint(folder: str | os.PathLike, like: TrainState) -> tuple[TrainState, dict[str, Any]]:
    """The state saved in ``folder``, shaped like ``like`` (same tree), and its meta dict.

    Raises:
      ValueError: no checkpoint, or one whose arrays do not match ``like`` (names the first mismatch).
    """
    folder = Path(folder)
    if not (folder / "state.npz").is_file() or not (folder / "meta.json").is_file():
        raise ValueError(f"{folder}: no checkpoint (state.npz, meta.json)")
    meta = json.loads((folder / "meta.json").read_text(encoding="utf-8"))
    leaves, treedef = jax.tree_util.tree_flatten_with_path(like._asdict())
    with np.load(folder / "state.npz") as z:
        out = []
        for path, leaf in leaves:
            name = jax.tree_util.keystr(path)
            if name not in z.files:
                raise ValueError(f"{folder}/state.npz: missing array {name}")
            a = z[name]
            if a.shape != np.shape(leaf):
                raise ValueError(f"{folder}/state.npz: {name} has shape {a.shape}, expected {np.shape(leaf)}")
            out.append(jnp.asarray(a, dtype=jnp.asarray(leaf).dtype))
    state = TrainState(**jax.tree_util.tree_unflatten(treedef, out))
    return state, meta


def warm_start_params(run_dir: str | os.PathLike, like: TrainState) -> Any:
    """The parameters stored in ``run_dir/checkpoint``, shaped like ``like.params`` (its optimiser state and any
    moving average are ignored: the average of a run is in its exported snapshot, which a warm start can also take).

    Raises:
      ValueError: no checkpoint there, or one of another architecture (names the first mismatched array).
    """
    state, _ = load_checkpoint(Path(run_dir) / CHECKPOINT, like._replace(ema=None))
    return state.params


def params_like(params: Any, like: Any, *, source: str) -> Any:
    """``params`` (e.g. loaded from a snapshot) cast to the dtypes of ``like``, which must have the same names and shapes.

    Raises:
      ValueError: another tree or other shapes (names ``source`` and the first mismatched array).
    """
    got = {jax.tree_util.keystr(k): np.shape(v) for k, v in jax.tree_util.tree_leaves_with_path(params)}
    want = {jax.tree_util.keystr(k): np.shape(v) for k, v in jax.tree_util.tree_leaves_with_path(like)}
    if got != want:
        bad = sorted(set(got) ^ set(want)) or sorted(k for k in got if got[k] != want[k])
        raise ValueError(f"init_from {source}: another architecture than this run's config (first mismatch: {bad[0]}"
                         f" {got.get(bad[0])} vs {want.get(bad[0])})")
    return jax.tree_util.tree_map(lambda a, b: jnp.asarray(a, jnp.asarray(b).dtype), params, like)


def train_loop(
    step_fn: Callable[[TrainState, dict], tuple[TrainState, dict]],
    state: TrainState,
    batch_fn: Callable[[int], dict],
    *,
    steps: int,
    out_dir: str | os.PathLike,
    fingerprint: Mapping[str, Any],
    checkpoint_every: int = 500,
    log_every: int = 10,
    resume: bool = False,
    stop_after: int | None = None,
    desc: str = "train",
    progress: bool = True,
) -> tuple[TrainState, list[dict]]:
    """Run ``step_fn`` (already jitted) from ``state`` to ``steps``; returns the final state and the loss history.

    Args:
      step_fn: pure ``(state, batch) -> (state, metrics)`` with scalar metrics (``"loss"`` among them).
      batch_fn: host function ``step -> batch`` (a dict of arrays); the batch depends on the step only.
      out_dir: the run folder; ``out_dir/checkpoint`` is written every ``checkpoint_every`` steps and at the end.
      fingerprint: what must agree for a resume (the training config as JSON values).
      resume: continue from ``out_dir/checkpoint``; without it an existing checkpoint is refused.
      stop_after: stop (checkpointing) once this step is reached — a planned interruption, for tests.
      log_every: record metrics every this many steps (and at the last).

    Raises:
      ValueError: a checkpoint exists and ``resume`` is False, ``resume`` with none, or another fingerprint.
    """
    out = Path(out_dir)
    ckpt = out / CHECKPOINT
    fp = json.loads(json.dumps(jsonable(fingerprint)))
    history: list[dict] = []
    if resume:
        state, meta = load_checkpoint(ckpt, state)
        if meta.get("fingerprint") != fp:
            raise ValueError(f"{ckpt}: the checkpoint was made with another config; resume with the same one")
        history = list(meta.get("history", []))
    elif (ckpt / "state.npz").exists():
        raise ValueError(f"{ckpt} exists: pass resume=True (--resume) to continue it, or use a new out_dir")
    out.mkdir(parents=True, exist_ok=True)
    start = int(state.step)
    end = steps if stop_after is None else min(steps, stop_after)

    def checkpoint(st):
        save_checkpoint(ckpt, st, meta={"fingerprint": fp, "data_position": int(st.step), "history": history})

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, initial=start, desc=desc, unit="step", dynamic_ncols=True)
    t0 = time.perf_counter()
    for step in range(start, end):
        batch = {k: jnp.asarray(v) for k, v in batch_fn(step).items()}
        state, metrics = step_fn(state, batch)
        done = step + 1
        if done % log_every == 0 or done == end:
            row = {"step": done, **{k: float(v) for k, v in metrics.items()}, "seconds": time.perf_counter() - t0}
            history.append(row)
            if bar is not None:
                bar.set_postfix({k: f"{v:.4g}" for k, v in row.items() if k not in ("step", "seconds")})
        if bar is not None:
            bar.update(1)
        if done % checkpoint_every == 0 and done != end:
            checkpoint(state)
    if bar is not None:
        bar.close()
    checkpoint(state)
    return state, history


def make_train_step(loss_fn: Callable[[Any, dict, Array], tuple[Array, dict]], optimizer, *,
                    ema_decay: float | None = None) -> Callable:
    """The jitted optax step of ``loss_fn(params, batch, key) -> (loss, aux metrics)``.

    The state's key is split once per step (one half kept, one given to ``loss_fn``), so a run is a pure function
    of its initial state and its batches. With ``ema_decay`` d the state's moving average becomes
    ``d · ema + (1 − d) · params`` after each update (the state must carry one: :func:`init_state` with ``ema``).

    Raises:
      ValueError: ``ema_decay`` outside [0, 1).
    """
    import optax

    if ema_decay is not None and not 0.0 <= ema_decay < 1.0:
        raise ValueError(f"ema_decay must be in [0, 1), got {ema_decay}")

    @jax.jit
    def step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
        key, sub = jax.random.split(state.key)
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, sub)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), **aux}
        ema = state.ema
        if ema_decay is not None:
            if ema is None:
                raise ValueError("make_train_step(ema_decay=...): the state keeps no moving average; "
                                 "make it with init_state(..., ema=True)")
            ema = jax.tree_util.tree_map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, params)
        return TrainState(state.step + 1, params, opt_state, key, ema), metrics

    return step


def adamw(*, learning_rate: float, steps: int, warmup: int, weight_decay: float, clip: float = 1.0):
    """AdamW with linear warm-up and cosine decay to 10%, after clipping the global gradient norm."""
    import optax

    schedule = optax.warmup_cosine_decay_schedule(0.0, learning_rate, max(1, min(warmup, steps - 1)), max(steps, 2),
                                                  end_value=0.1 * learning_rate)
    return optax.chain(optax.clip_by_global_norm(clip), optax.adamw(schedule, weight_decay=weight_decay))


def augment(images: Float[Array, "B H W C"], key: Array, *, shift: int = 2, fill: float = 1.0) -> Float[Array, "B H W C"]:
    """Random horizontal flips (the creatures are mirror-symmetric) and shifts of up to ``shift`` px, per image."""
    B, H, W, C = images.shape
    k_flip, k_shift = jax.random.split(key)
    flip = jax.random.bernoulli(k_flip, 0.5, (B,))
    images = jnp.where(flip[:, None, None, None], images[:, :, ::-1], images)
    if shift <= 0:
        return images
    padded = jnp.pad(images, ((0, 0), (shift, shift), (shift, shift), (0, 0)), constant_values=fill)
    offsets = jax.random.randint(k_shift, (B, 2), 0, 2 * shift + 1)
    crop = lambda im, o: jax.lax.dynamic_slice(im, (o[0], o[1], 0), (H, W, C))  # noqa: E731
    return jax.vmap(crop)(padded, offsets)
