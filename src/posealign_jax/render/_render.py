"""The public renderer: validation, multi-view loop, overflow handling (retry eagerly, fail loudly in jit)."""

from __future__ import annotations

import dataclasses
import math
import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._types import Array, Float, Int
from ._camera import Camera, PointLight, camera_light
from ._raster import (
    RasterSettings,
    ShadeSettings,
    all_faces_view,
    bin_pairs,
    select_candidates,
    shade_pairs,
    shade_view,
    vertex_normals,
)


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["rgb", "alpha", "depth", "normals", "face_ids", "overflow", "max_pixel_faces", "n_pairs"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class Images:
    """Rendered views (leading axis N = number of cameras).

    Attributes:
      rgb: (N, H, W, 3) shaded colour blended over the background by coverage.
      alpha: (N, H, W) soft coverage ``1 − Π(1 − D_k)``.
      depth: (N, H, W) depth-softmax-weighted depth along the optical axis; 0 where no face is near.
      normals: (N, H, W, 3) weighted world-space normals, flipped towards the camera (not renormalised).
      face_ids: (N, H, W) int32 face with the largest aggregation weight, −1 where none (debugging).
      overflow: (N,) bool, True where the pair buffer overflowed (faces were not considered).
      max_pixel_faces: (N,) int32, the most faces within the blur radius of one pixel. The "exact"
        selection aggregates all of them (the view equals the all-faces renderer); "top_k" does where this
        is ≤ ``faces_per_pixel``.
      n_pairs: (N,) int32, the (face, pixel) pairs of the view (what ``pair_capacity`` must hold).
    """

    rgb: Float[Array, "N H W 3"]
    alpha: Float[Array, "N H W"]
    depth: Float[Array, "N H W"]
    normals: Float[Array, "N H W 3"]
    face_ids: Int[Array, "N H W"]
    overflow: Array
    max_pixel_faces: Int[Array, "N"]
    n_pairs: Int[Array, "N"]


class RenderOverflowError(RuntimeError):
    """The (face, pixel) pair buffer was too small: some faces would have been dropped."""


class RenderCapacityWarning(UserWarning):
    """An eager ``render`` call re-ran with larger buffers; pass the settings it names to avoid the retry."""


def _overflow_message(n_pairs, settings: RasterSettings, n_faces: int, resolution) -> str:
    need, have = int(np.max(n_pairs)), settings.pairs(n_faces, resolution)
    return (
        f"render: buffer overflow, faces would be dropped: a view has {need} (face, pixel) pairs > "
        f"pair_capacity={have}. Raise RasterSettings.pair_capacity, or choose it before the loop with "
        "plan_capacity(V, F, cameras, resolution=..., settings=...)."
    )


def _resolution(resolution) -> tuple[int, int]:
    res = (resolution, resolution) if isinstance(resolution, (int, np.integer)) else tuple(int(r) for r in resolution)
    if len(res) != 2 or min(res) < 1:
        raise ValueError(f"render: resolution must be a positive int or (H, W), got {resolution!r}")
    return res


def _prepare(V, F, cameras, lights, background, resolution):
    """Validate inputs at the API boundary and bring cameras, lights and backgrounds to a leading N axis."""
    V = jnp.asarray(V)
    F = jnp.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3 or not jnp.issubdtype(V.dtype, jnp.floating):
        raise ValueError(f"render: V must be a float (V, 3) array, got shape {V.shape} dtype {V.dtype}")
    if F.ndim != 2 or F.shape[1] != 3 or not jnp.issubdtype(F.dtype, jnp.integer) or F.shape[0] == 0:
        raise ValueError(f"render: F must be a non-empty integer (F, 3) array, got shape {F.shape} dtype {F.dtype}")
    if not isinstance(F, jax.core.Tracer):
        f_np = np.asarray(F)
        if f_np.min() < 0 or f_np.max() >= V.shape[0]:
            bad = int(np.argmax((f_np < 0).any(1) | (f_np >= V.shape[0]).any(1)))
            raise ValueError(f"render: face {bad} = {f_np[bad].tolist()} indexes outside V ({V.shape[0]} vertices)")
    if not isinstance(cameras, Camera):
        raise ValueError(f"render: cameras must be a Camera (see look_at_camera / sample_cameras), got {type(cameras)}")
    if cameras.eye.ndim == 1:
        cameras = jax.tree_util.tree_map(lambda a: a[None], cameras)
    if cameras.eye.ndim != 2:
        raise ValueError(f"render: cameras must have one batch axis (N,), got eye shape {cameras.eye.shape}")
    N = cameras.eye.shape[0]
    dt = V.dtype
    if lights is None:
        lights = camera_light(cameras)
    if not isinstance(lights, PointLight):
        raise ValueError(f"render: lights must be a PointLight or None, got {type(lights)}")
    if lights.position.ndim == 1:
        lights = jax.tree_util.tree_map(lambda a: a[None], lights)
    if lights.position.shape != (N, 3):
        raise ValueError(f"render: lights must match the {N} cameras, got position shape {lights.position.shape}")
    H, W = resolution
    if isinstance(background, str):
        if background not in ("white", "black"):
            raise ValueError(
                f"render: background {background!r}: use 'white', 'black', an RGB colour, or images from backgrounds(key, ...)"
            )
        background = jnp.full((3,), 1.0 if background == "white" else 0.0, dt)
    bg = jnp.asarray(background, dt)
    if bg.shape == (3,):
        bg = jnp.broadcast_to(bg, (N, H, W, 3))
    elif bg.shape == (H, W, 3):
        bg = jnp.broadcast_to(bg, (N, H, W, 3))
    elif bg.shape != (N, H, W, 3):
        raise ValueError(f"render: background must have shape (3,), (H, W, 3) or (N, H, W, 3) = {(N, H, W, 3)}, got {bg.shape}")
    cameras = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dt), cameras)
    lights = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dt), lights)
    return V, F, cameras, lights, bg


def _core(V, F, cameras, lights, bg, *, resolution, raster: RasterSettings, shade: ShadeSettings) -> Images:
    """All views, one at a time (``lax.map``); per-view data is built inside the map body."""
    Vn = vertex_normals(V, F)
    exact = raster.selection == "exact"
    shade_fn = jax.checkpoint(partial(shade_pairs if exact else shade_view, resolution=resolution, raster=raster, shade=shade))

    def view(args):
        cam, light, bgv = args
        if exact:
            face, pix, overflow, n_pairs = bin_pairs(V, F, cam, resolution=resolution, settings=raster)
            rgb, alpha, depth, normals, face_ids, max_c = shade_fn(V, Vn, F, cam, light, face, pix, bgv)
        else:
            cand, overflow, max_c, n_pairs = select_candidates(V, F, cam, resolution=resolution, settings=raster)
            rgb, alpha, depth, normals, face_ids = shade_fn(V, Vn, F, cam, light, cand, bgv)
        return rgb, alpha, depth, normals, face_ids, overflow, max_c, n_pairs

    return Images(*lax.map(view, (cameras, lights, bg)))


_core_jit = jax.jit(_core, static_argnames=("resolution", "raster", "shade"))


def _round_up(n: float, multiple: int = 64) -> int:
    return int(multiple * math.ceil(max(n, 1) / multiple))


def _is_traced(*trees) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for t in trees for leaf in jax.tree_util.tree_leaves(t))


def _raise_on_overflow(overflow, n_pairs, *, settings, n_faces, resolution):
    if np.any(overflow):
        raise RenderOverflowError(_overflow_message(n_pairs, settings, n_faces, resolution))


def render(
    V: Float[Array, "V 3"],
    F: Int[Array, "F 3"],
    cameras: Camera,
    *,
    resolution: int | tuple[int, int],
    lights: PointLight | None = None,
    background: str | Float[Array, "..."] = "white",
    settings: RasterSettings = RasterSettings(),
    shading: ShadeSettings = ShadeSettings(),
    on_overflow: str = "error",
) -> Images:
    """Soft-rasterise and shade the mesh (V, F) from N cameras; differentiable in V (and cameras, lights).

    Conventions are those of :mod:`~posealign_jax.render` (row 0 at the top, pixel centres at +0.5,
    vertical FOV). ``lights`` default to a headlight of intensity 5 at each camera; ``background`` is
    "white", "black", an RGB colour, or (H, W, 3) / (N, H, W, 3) images (see :func:`backgrounds`).

    Overflow of the fixed-capacity buffers never drops faces silently. Called eagerly, ``render`` checks
    on the host and re-runs with capacities that fit (warning with :class:`RenderCapacityWarning`).
    Inside ``jit``/``grad`` no retry is possible: with ``on_overflow="error"`` the computation fails at run
    time with :class:`RenderOverflowError` naming the setting to raise; with ``"flag"`` it only reports
    ``Images.overflow`` (for a loop that checks it and re-plans). Choose capacities before a jitted loop
    with :func:`plan_capacity`.

    Raises:
      ValueError: bad shapes, face indices outside V, unknown options.
      RenderOverflowError: see above.
    """
    if on_overflow not in ("error", "flag"):
        raise ValueError(f"render: on_overflow must be 'error' or 'flag', got {on_overflow!r}")
    if not isinstance(settings, RasterSettings) or not isinstance(shading, ShadeSettings):
        raise ValueError("render: settings must be a RasterSettings and shading a ShadeSettings")
    res = _resolution(resolution)
    V, F, cameras, lights, bg = _prepare(V, F, cameras, lights, background, res)
    n_faces = int(F.shape[0])
    if _is_traced(V, F, cameras, lights, bg):
        out = _core(V, F, cameras, lights, bg, resolution=res, raster=settings, shade=shading)
        if on_overflow == "error":
            jax.debug.callback(
                partial(_raise_on_overflow, settings=settings, n_faces=n_faces, resolution=res),
                out.overflow,
                out.n_pairs,
            )
        return out
    current = settings
    for _ in range(4):
        out = _core_jit(V, F, cameras, lights, bg, resolution=res, raster=current, shade=shading)
        if not bool(np.any(out.overflow)):
            if current is not settings:
                warnings.warn(
                    f"{_overflow_message(out.n_pairs, settings, n_faces, res)} Re-ran with pair_capacity={current.pair_capacity}.",
                    RenderCapacityWarning,
                    stacklevel=2,
                )
            return out
        current = _grown(current, out, n_faces, res)
    raise RenderOverflowError(_overflow_message(out.n_pairs, current, n_faces, res))


def _grown(settings: RasterSettings, out: Images, n_faces: int, resolution, headroom: float = 1.25) -> RasterSettings:
    """Settings whose pair buffer holds what ``out`` reported, with some headroom (never smaller than before)."""
    have = settings.pairs(n_faces, resolution)
    return dataclasses.replace(settings, pair_capacity=max(have, _round_up(headroom * int(np.max(out.n_pairs)))))


@partial(jax.jit, static_argnames=("resolution", "settings"))
def _occupancy(V, F, cameras, *, resolution, settings):
    """The (face, pixel) pairs each view needs (the count does not depend on the capacity)."""

    def view(cam):
        return bin_pairs(V, F, cam, resolution=resolution, settings=settings)[3]

    return lax.map(view, cameras)


def plan_capacity(
    V: Float[Array, "V 3"],
    F: Int[Array, "F 3"],
    cameras: Camera,
    *,
    resolution: int | tuple[int, int],
    settings: RasterSettings = RasterSettings(),
    headroom: float = 1.5,
) -> RasterSettings:
    """Settings whose pair buffer holds ``headroom`` × the most (face, pixel) pairs any of ``cameras`` needs.

    Host-side (not jit-able). Call before a jitted optimisation loop with cameras drawn from its
    distribution (e.g. ``sample_cameras(key, 64, config=...)[0]``); the headroom absorbs the mesh's
    deformation. The capacity is rounded up to a multiple of 1024 to limit recompilation.
    """
    if headroom < 1:
        raise ValueError(f"plan_capacity: headroom must be >= 1, got {headroom}")
    res = _resolution(resolution)
    V, F, cameras, _, _ = _prepare(V, F, cameras, None, "white", res)
    need = int(np.max(_occupancy(V, F, cameras, resolution=res, settings=dataclasses.replace(settings, pair_capacity=1))))
    return dataclasses.replace(settings, pair_capacity=_round_up(headroom * need, 1024))


def render_all_faces(
    V: Float[Array, "V 3"],
    F: Int[Array, "F 3"],
    cameras: Camera,
    *,
    resolution: int | tuple[int, int],
    lights: PointLight | None = None,
    background: str | Float[Array, "..."] = "white",
    settings: RasterSettings = RasterSettings(),
    shading: ShadeSettings = ShadeSettings(),
    chunk_pairs: int = 1 << 19,
) -> Images:
    """The naive reference: the same soft rasteriser with every face a candidate of every pixel.

    Memory is bounded by evaluating ``chunk_pairs`` face-pixel pairs at a time (checkpointed); cost is
    O(N · H · W · F). For tests and benchmarks; ``overflow`` is always False.
    """
    res = _resolution(resolution)
    V, F, cameras, lights, bg = _prepare(V, F, cameras, lights, background, res)
    return _all_faces_jit(V, F, cameras, lights, bg, resolution=res, raster=settings, shade=shading, chunk_pairs=chunk_pairs)


@partial(jax.jit, static_argnames=("resolution", "raster", "shade", "chunk_pairs"))
def _all_faces_jit(V, F, cameras, lights, bg, *, resolution, raster, shade, chunk_pairs):
    Vn = vertex_normals(V, F)

    def view(args):
        cam, light, bgv = args
        return all_faces_view(V, Vn, F, cam, light, bgv, resolution=resolution, raster=raster, shade=shade, chunk_pairs=chunk_pairs)

    rgb, alpha, depth, normals, face_ids = lax.map(view, (cameras, lights, bg))
    N = rgb.shape[0]
    zeros = jnp.zeros((N,), jnp.int32)
    return Images(rgb, alpha, depth, normals, face_ids.astype(jnp.int32), jnp.zeros((N,), bool), zeros, zeros)
