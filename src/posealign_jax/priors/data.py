"""Seeded, reproducible image datasets of the creature world, rendered by ``posealign_jax.render``.

A dataset is a :class:`DatasetConfig`: a split of the world (:mod:`~posealign_jax.priors.world`),
optionally restricted to some species and its first seeds, rendered from the pipeline's camera
distribution (``render.CameraConfig``, Stage I/II) at the tiny priors' resolution, on white (for the
diffusion prior) or random solid / noise / checkerboard backgrounds (for CLIP), each view with a
caption drawn from the templates. :func:`generate` writes it as compressed ``.npz`` shards plus a
``dataset.json`` describing it; :func:`load_dataset` reads it back.

Randomness: views, lights, backgrounds and captions of an item depend only on
``(data_seed, species, pose, seed)`` — not on the shard layout, the order of generation or an
interrupted run — so a dataset is reproducible bit for bit on one machine and resumable.

Rendering compiles once: every mesh is padded to :data:`FACE_PAD` faces (extra faces are
degenerate, on a vertex far below the ground that no camera of the distribution sees, so they
change no pixel) and the rasteriser's buffers are planned once per dataset.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from .._io import sha256
from . import world

# Padded sizes (marching-cubes meshes of ≤ 8k faces have ≤ 4k + 2 vertices).
FACE_PAD = 8192
VERTEX_PAD = 4100
_HIDDEN_VERTEX = (0.0, -1.0e3, 0.0)


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """How each item is rendered.

    Attributes:
      resolution: square image side in pixels (the tiny priors use 32 or 64).
      views: views per item, each a camera and light drawn from ``cameras``.
      background: "white" (diffusion prior) or "random" (CLIP: solid, noise or checkerboard per view).
      cameras: the camera distribution (``render.CameraConfig`` fields as a dict; {} = the pipeline's).
      faces_per_pixel: rasteriser candidate faces per pixel (``render.RasterSettings``).
    """

    resolution: int = 32
    views: int = 8
    background: str = "white"
    cameras: tuple[tuple[str, object], ...] = ()
    faces_per_pixel: int = 16

    def __post_init__(self):
        if self.background not in ("white", "random"):
            raise ValueError(f"RenderConfig: background must be 'white' or 'random', got {self.background!r}")
        if self.resolution < 8 or self.views < 1:
            raise ValueError(f"RenderConfig: need resolution >= 8 and views >= 1, got {self.resolution}, {self.views}")


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """A rendered dataset: which creatures (split, species, seeds), how rendered, how sharded.

    Attributes:
      split: the world split (its seeds and whether the training-pose bias applies).
      render: see :class:`RenderConfig`.
      data_seed: seed of views, lights, backgrounds and captions (the creatures have their own seeds).
      species: the species included.
      n_seeds: use only the first ``n_seeds`` seeds of the split (None: all of them).
      items_per_shard: creatures per ``.npz`` shard (each with ``render.views`` images).
      target_faces: face budget of each creature mesh (``world.make_creature``).
    """

    split: world.DatasetSplit
    render: RenderConfig = RenderConfig()
    data_seed: int = 0
    species: tuple[str, ...] = world.SPECIES
    n_seeds: int | None = None
    items_per_shard: int = 64
    target_faces: int = world.DEFAULT_FACES

    def __post_init__(self):
        for s in self.species:
            world.species_name(s)  # raises for unknown species
        if self.n_seeds is not None and not 1 <= self.n_seeds <= len(self.split.seeds):
            raise ValueError(f"DatasetConfig: n_seeds must be in [1, {len(self.split.seeds)}], got {self.n_seeds}")
        if self.items_per_shard < 1:
            raise ValueError(f"DatasetConfig: items_per_shard must be >= 1, got {self.items_per_shard}")


def dataset_items(config: DatasetConfig) -> tuple[world.WorldItem, ...]:
    """The creatures of a dataset, in shard order (species, pose, seed)."""
    split = config.split
    if config.n_seeds is not None:
        split = dataclasses.replace(split, seed_stop=split.seed_start + config.n_seeds)
    return world.split_items(split, species=config.species)


def padded_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(VERTEX_PAD, 3) float32 vertices and (FACE_PAD, 3) int32 faces of ``mesh``, padded invisibly."""
    V, F = np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)
    if F.shape[0] > FACE_PAD or V.shape[0] >= VERTEX_PAD:
        raise ValueError(f"mesh has {V.shape[0]} vertices / {F.shape[0]} faces; padding holds {VERTEX_PAD - 1} / {FACE_PAD}")
    Vp = np.empty((VERTEX_PAD, 3), np.float32)
    Vp[: V.shape[0]] = V
    Vp[V.shape[0] :] = _HIDDEN_VERTEX
    Fp = np.full((FACE_PAD, 3), V.shape[0], np.int32)
    Fp[: F.shape[0]] = F
    return Vp, Fp


def _item_key(data_seed: int, item: world.WorldItem):
    import jax

    key = jax.random.PRNGKey(data_seed)
    for part in (world.SPECIES.index(item.species), world.POSES.index(item.pose), item.seed):
        key = jax.random.fold_in(key, part)
    return key


def _camera_config(cfg: RenderConfig):
    from .. import render

    return render.CameraConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg.cameras})


def plan_settings(config: DatasetConfig, *, probe_seed: int | None = None):
    """Rasteriser settings whose pair buffer holds every species (standing) seen from 32 sampled cameras, ×2."""
    import jax

    from .. import render

    cfg = config.render
    base = render.RasterSettings(faces_per_pixel=cfg.faces_per_pixel)
    cams, _ = render.sample_cameras(jax.random.PRNGKey(config.data_seed + 1), 32, config=_camera_config(cfg))
    seed = config.split.seed_start if probe_seed is None else probe_seed
    pair_c = 0
    for s in config.species:
        Vp, Fp = padded_arrays(world.make_creature(s, "standing", seed=seed, target_faces=config.target_faces))
        st = render.plan_capacity(Vp, Fp, cams, resolution=cfg.resolution, settings=base, headroom=2.0)
        pair_c = max(pair_c, st.pair_capacity)
    return dataclasses.replace(base, pair_capacity=pair_c)


def render_item(item: world.WorldItem, config: DatasetConfig, *, settings) -> dict[str, np.ndarray]:
    """Render one creature's views; arrays with leading axis ``config.render.views``.

    Returns:
      images (n, H, W, 3) uint8, alpha (n, H, W) uint8, caption_index (n,) int16, eye (n, 3) and
      fov_deg (n,) float32.
    """
    import jax

    from .. import render

    cfg = config.render
    mesh = world.make_creature(item.species, item.pose, seed=item.seed, target_faces=config.target_faces)
    Vp, Fp = padded_arrays(mesh)
    k_cam, k_bg = jax.random.split(_item_key(config.data_seed, item))
    cams, lights = render.sample_cameras(k_cam, cfg.views, config=_camera_config(cfg))
    if cfg.background == "white":
        bg = "white"
    else:
        bg = render.backgrounds(k_bg, cfg.views, resolution=cfg.resolution, kind="random")
    out = render.render(Vp, Fp, cams, resolution=cfg.resolution, lights=lights, background=bg, settings=settings)
    rng = np.random.default_rng([config.data_seed, world.SPECIES.index(item.species), world.POSES.index(item.pose), item.seed])
    to8 = lambda x: np.clip(np.rint(np.asarray(x) * 255.0), 0, 255).astype(np.uint8)  # noqa: E731
    return {
        "images": to8(out.rgb),
        "alpha": to8(out.alpha),
        "caption_index": rng.integers(len(world.CAPTION_TEMPLATES), size=cfg.views).astype(np.int16),
        "eye": np.asarray(cams.eye, np.float32),
        "fov_deg": np.asarray(cams.fov_deg, np.float32),
    }


def _config_json(config: DatasetConfig) -> dict:
    d = dataclasses.asdict(config)
    d["render"]["cameras"] = dict(config.render.cameras)
    return d


def generate(config: DatasetConfig, out_dir: str | os.PathLike, *, progress: bool = True) -> list[Path]:
    """Render the dataset into ``out_dir`` (shards ``shard_00000.npz``, … and ``dataset.json``).

    Resumable: shards already written (atomically) by an earlier run with the same config are kept;
    a folder holding a dataset of a different config is refused (never silently reused).

    Each shard holds, for its items × views: images (N, H, W, 3) uint8, alpha (N, H, W) uint8,
    species and pose (N,) int8 (indices into ``world.SPECIES`` / ``world.POSES``), seed (N,) int32,
    caption_index (N,) int16 and caption (N,) str, eye (N, 3) and fov_deg (N,) float32.

    Raises:
      ValueError: ``out_dir`` holds a dataset with another config.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / "dataset.json"
    cfg_json = json.loads(json.dumps(_config_json(config)))  # as it reads back from the file
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old.get("config") != cfg_json:
            raise ValueError(f"{out} holds a dataset with another config; use a new folder")
    items = dataset_items(config)
    n_shards = -(-len(items) // config.items_per_shard)
    meta = {
        "config": cfg_json,
        "species": list(world.SPECIES),
        "poses": list(world.POSES),
        "caption_templates": list(world.CAPTION_TEMPLATES),
        "n_items": len(items),
        "n_images": len(items) * config.render.views,
        "shards": [],
    }
    meta_path.write_text(json.dumps(meta, indent=1))
    settings = None
    paths = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(items), desc=f"{config.split.name} {config.render.background}", unit="mesh")
    for i in range(n_shards):
        chunk = items[i * config.items_per_shard : (i + 1) * config.items_per_shard]
        path = out / f"shard_{i:05d}.npz"
        if not path.exists():
            if settings is None:
                settings = plan_settings(config)
            parts = []
            for item in chunk:
                parts.append(render_item(item, config, settings=settings))
                if bar is not None:
                    bar.update(1)
            n = config.render.views
            arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            arrays["species"] = np.repeat([world.SPECIES.index(it.species) for it in chunk], n).astype(np.int8)
            arrays["pose"] = np.repeat([world.POSES.index(it.pose) for it in chunk], n).astype(np.int8)
            arrays["seed"] = np.repeat([it.seed for it in chunk], n).astype(np.int32)
            arrays["caption"] = np.array(
                [world.captions_for(world.SPECIES[s])[c] for s, c in zip(arrays["species"], arrays["caption_index"])]
            )
            tmp = path.with_name(path.stem + ".tmp.npz")
            np.savez_compressed(tmp, **arrays)
            os.replace(tmp, path)
        elif bar is not None:
            bar.update(len(chunk))
        paths.append(path)
        meta["shards"].append({"file": path.name, "n_items": len(chunk), "sha256": sha256(path)})
        meta_path.write_text(json.dumps(meta, indent=1))
    if bar is not None:
        bar.close()
    return paths


def load_dataset(out_dir: str | os.PathLike) -> dict[str, np.ndarray]:
    """All shards of a generated dataset concatenated (keys as in :func:`generate`); checks sha256."""
    out = Path(out_dir)
    meta = json.loads((out / "dataset.json").read_text())
    if len(meta["shards"]) * meta["config"]["items_per_shard"] < meta["n_items"]:
        raise ValueError(f"{out}: the dataset is incomplete ({len(meta['shards'])} shards written); run generate again")
    parts = []
    for shard in meta["shards"]:
        path = out / shard["file"]
        if sha256(path) != shard["sha256"]:
            raise ValueError(f"{path}: sha256 does not match dataset.json")
        with np.load(path) as z:
            parts.append({k: z[k] for k in z.files})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
