"""Perspective cameras, point lights and the random camera distribution of the pipeline.

Conventions (relied on by the rasteriser and its tests):
  * World frame: y is up. A camera at ``eye`` looks along its own −z axis; its rows ``rotation[0]``,
    ``rotation[1]``, ``rotation[2]`` are the camera's x (right), y (up) and z (backwards) axes in world
    coordinates, so ``p_cam = rotation @ (p_world − eye)`` and visible points have ``p_cam.z < 0``.
  * Depth is the distance along the optical axis, ``−p_cam.z`` (not the Euclidean distance).
  * Image: row 0 is the top of the image; pixel (i, j) has its centre at (j + 0.5, i + 0.5) in pixel
    units, x to the right and y downwards. The field of view is the vertical one; pixels are square,
    so for an H×W image the focal length in pixels is ``H / (2 tan(fov/2))``.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp

from .._types import Array, Float


@partial(jax.tree_util.register_dataclass, data_fields=["eye", "rotation", "tan_half_fov"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Camera:
    """Perspective pinhole camera(s); every field may carry the same leading batch axes ``...``.

    Attributes:
      eye: (..., 3) camera centre in world coordinates.
      rotation: (..., 3, 3) world-to-camera rotation; rows are the camera's right, up, back axes.
      tan_half_fov: (...,) ``tan(fov_y / 2)`` of the vertical field of view.
    """

    eye: Float[Array, "*batch 3"]
    rotation: Float[Array, "*batch 3 3"]
    tan_half_fov: Float[Array, "*batch"]

    @property
    def fov_deg(self) -> Float[Array, "*batch"]:
        """Vertical field of view in degrees."""
        return jnp.degrees(2.0 * jnp.arctan(self.tan_half_fov))

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.eye.shape[:-1])


@partial(jax.tree_util.register_dataclass, data_fields=["position", "intensity"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class PointLight:
    """Isotropic point light(s): ``(..., 3)`` world position and ``(...,)`` intensity (1/r² falloff)."""

    position: Float[Array, "*batch 3"]
    intensity: Float[Array, "*batch"]


def _normalize(v: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Unit vectors; a zero vector maps to zero with a finite gradient (double where)."""
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    ok = n2 > 0
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


def look_at_camera(
    eye: Float[Array, "*batch 3"],
    target: Float[Array, "*batch 3"] = (0.0, 0.0, 0.0),
    up: Float[Array, "*batch 3"] = (0.0, 1.0, 0.0),
    fov_deg: Float[Array, "*batch"] = 60.0,
) -> Camera:
    """Camera at ``eye`` looking at ``target`` (its −z axis), ``up`` projected to the image's up, vertical FOV.

    Broadcasts over leading axes. When ``up`` is parallel to the viewing direction, world z (or x) is used
    as the up hint instead, so looking straight down is well defined.
    """
    eye = jnp.asarray(eye, dtype=jnp.result_type(float))
    target = jnp.asarray(target, dtype=eye.dtype)
    up = jnp.asarray(up, dtype=eye.dtype)
    fov = jnp.asarray(fov_deg, dtype=eye.dtype)
    for name, arr in (("eye", eye), ("target", target), ("up", up)):
        if arr.shape[-1:] != (3,):
            raise ValueError(f"look_at_camera: {name} must have shape (..., 3), got {arr.shape}")
    eye, target, up = jnp.broadcast_arrays(eye, target, up)
    back = _normalize(eye - target)
    right = jnp.cross(up, back)
    small = jnp.sum(right * right, axis=-1, keepdims=True) < 1e-12
    alt = jnp.where(jnp.abs(back[..., 2:3]) < 0.9, jnp.array([0.0, 0.0, 1.0], eye.dtype), jnp.array([1.0, 0.0, 0.0], eye.dtype))
    right = _normalize(jnp.where(small, jnp.cross(alt, back), right))
    cam_up = jnp.cross(back, right)
    rotation = jnp.stack([right, cam_up, back], axis=-2)
    tan_half = jnp.broadcast_to(jnp.tan(jnp.radians(fov) / 2.0), eye.shape[:-1])
    return Camera(eye=eye, rotation=rotation, tan_half_fov=tan_half)


def world_to_camera(camera: Camera, points: Float[Array, "N 3"]) -> Float[Array, "N 3"]:
    """Camera-frame coordinates ``rotation @ (p − eye)`` of (N, 3) world points for one (unbatched) camera."""
    return (points - camera.eye) @ camera.rotation.T


def project_points(
    camera: Camera, points: Float[Array, "N 3"], *, resolution: tuple[int, int], z_near: float = 1e-2
) -> tuple[Float[Array, "N 2"], Float[Array, "N"], Array]:
    """Pixel coordinates (x right, y down), depth ``−z_cam`` and ``depth > z_near`` for one camera.

    Points at or behind the near plane get finite placeholder pixel coordinates (their mask is False).
    """
    H, W = resolution
    pc = world_to_camera(camera, points)
    depth = -pc[:, 2]
    in_front = depth > z_near
    safe = jnp.where(in_front, depth, 1.0)
    focal = H / (2.0 * camera.tan_half_fov)
    x = 0.5 * W + focal * pc[:, 0] / safe
    y = 0.5 * H - focal * pc[:, 1] / safe
    return jnp.stack([x, y], axis=-1), depth, in_front


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """The pipeline's random camera distribution (TextDeformer's, adopted by the paper).

    Azimuth U[azimuth_deg), elevation ``elevation_max_deg · Beta(*elevation_beta)`` (above the target),
    vertical FOV U[fov_deg] sampled as a float (TextDeformer truncates it to an integer matrix entry),
    distance U[distance] × ``extent``, looking at ``target`` with y up. The point light sits at the camera's
    distance in a direction drawn by cosine sampling around the direction from the target to the camera.
    """

    azimuth_deg: tuple[float, float] = (0.0, 360.0)
    elevation_max_deg: float = 60.0
    elevation_beta: tuple[float, float] = (1.0, 5.0)
    fov_deg: tuple[float, float] = (30.0, 90.0)
    distance: tuple[float, float] = (2.5, 3.5)
    extent: float = 1.0
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    light_intensity: float = 5.0

    def __post_init__(self):
        if not self.fov_deg[0] > 0 or not self.fov_deg[1] < 180 or self.fov_deg[0] > self.fov_deg[1]:
            raise ValueError(f"CameraConfig: fov_deg must satisfy 0 < lo <= hi < 180, got {self.fov_deg}")
        if not 0 < self.distance[0] <= self.distance[1] or not self.extent > 0:
            raise ValueError(f"CameraConfig: need 0 < distance lo <= hi and extent > 0, got {self.distance}, {self.extent}")
        if not all(b > 0 for b in self.elevation_beta):
            raise ValueError(f"CameraConfig: elevation_beta must be positive, got {self.elevation_beta}")


def _cosine_sample(key, axis: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
    """Unit directions with density ∝ cos(angle to ``axis``) on the hemisphere around each unit ``axis``."""
    u1, u2 = jax.random.uniform(key, (2, axis.shape[0]), dtype=axis.dtype)
    r, phi = jnp.sqrt(u1), 2.0 * math.pi * u2
    local = jnp.stack([r * jnp.cos(phi), r * jnp.sin(phi), jnp.sqrt(1.0 - u1)], axis=-1)
    hint = jnp.where(jnp.abs(axis[:, 1:2]) < 0.9, jnp.array([0.0, 1.0, 0.0], axis.dtype), jnp.array([1.0, 0.0, 0.0], axis.dtype))
    t1 = _normalize(jnp.cross(hint, axis))
    t2 = jnp.cross(axis, t1)
    return local[:, :1] * t1 + local[:, 1:2] * t2 + local[:, 2:] * axis


def _beta(key, a: float, b: float, n: int, dtype) -> Float[Array, " n"]:
    """``n`` draws of Beta(a, b); exact inverse-CDF forms when a or b is 1, else ``jax.random.beta``.

    Beta(1, b) has CDF ``1 − (1 − x)^b``, so ``1 − U^{1/b}`` (U uniform) is Beta(1, b); Beta(a, 1) is ``U^{1/a}``.
    The default elevation Beta(1, 5) takes the first form: ``jax.random.beta`` goes through a rejection-sampling
    gamma whose while loop costs XLA:CPU ~4 s of compilation in every program that samples cameras.
    """
    if a == 1.0:
        return 1.0 - jax.random.uniform(key, (n,), dtype) ** (1.0 / b)
    if b == 1.0:
        return jax.random.uniform(key, (n,), dtype) ** (1.0 / a)
    return jax.random.beta(key, a, b, (n,), dtype)


@partial(jax.jit, static_argnums=1, static_argnames="config")
def sample_cameras(key, n: int, *, config: CameraConfig = CameraConfig()) -> tuple[Camera, PointLight]:
    """``n`` cameras and point lights (leading axis n) drawn from ``config`` with the PRNG ``key``."""
    k_az, k_el, k_fov, k_d, k_l = jax.random.split(key, 5)
    dt = jnp.result_type(float)
    az = jnp.radians(jax.random.uniform(k_az, (n,), dt, *config.azimuth_deg))
    el = jnp.radians(config.elevation_max_deg * _beta(k_el, *config.elevation_beta, n, dt))
    fov = jax.random.uniform(k_fov, (n,), dt, *config.fov_deg)
    dist = config.extent * jax.random.uniform(k_d, (n,), dt, *config.distance)
    direction = jnp.stack([jnp.cos(el) * jnp.sin(az), jnp.sin(el), jnp.cos(el) * jnp.cos(az)], axis=-1)
    target = jnp.asarray(config.target, dt)
    cameras = look_at_camera(target + dist[:, None] * direction, target, (0.0, 1.0, 0.0), fov)
    light_dir = _cosine_sample(k_l, direction)
    lights = PointLight(position=target + dist[:, None] * light_dir, intensity=jnp.full((n,), config.light_intensity, dt))
    return cameras, lights


def camera_light(camera: Camera, intensity: float = 5.0) -> PointLight:
    """A point light at each camera's eye (headlight) with the given intensity."""
    return PointLight(position=camera.eye, intensity=jnp.full(camera.batch_shape, intensity, camera.eye.dtype))
