"""Rendering: cameras and their random distribution, a differentiable soft rasteriser, shading, backgrounds.

Image convention: row 0 is the top of the image; pixel (i, j) has its centre at (j + 0.5, i + 0.5) in
pixel units; the field of view is the vertical one; cameras look along their −z axis with y up; depth
is measured along the optical axis.

Public names, grouped:

- Cameras and lights (``_camera.py``): ``Camera``, ``CameraConfig``, ``PointLight``, ``sample_cameras``,
  ``look_at_camera``, ``camera_light``, ``project_points``.
- Rendering (``_render.py``, ``_raster.py``): ``render``, ``render_all_faces`` (the dense reference), ``Images``,
  ``plan_capacity``, ``RasterSettings``, ``ShadeSettings``, ``vertex_normals``, ``RenderCapacityWarning``,
  ``RenderOverflowError``.
- Backgrounds (``_background.py``): ``backgrounds``, ``BACKGROUND_KINDS``.
"""

from ._background import BACKGROUND_KINDS, backgrounds
from ._camera import Camera, CameraConfig, PointLight, camera_light, look_at_camera, project_points, sample_cameras
from ._raster import RasterSettings, ShadeSettings, vertex_normals
from ._render import (
    Images,
    RenderCapacityWarning,
    RenderOverflowError,
    plan_capacity,
    render,
    render_all_faces,
)

__all__ = [
    "BACKGROUND_KINDS",
    "Camera",
    "CameraConfig",
    "Images",
    "PointLight",
    "RasterSettings",
    "RenderCapacityWarning",
    "RenderOverflowError",
    "ShadeSettings",
    "backgrounds",
    "camera_light",
    "look_at_camera",
    "plan_capacity",
    "project_points",
    "render",
    "render_all_faces",
    "sample_cameras",
    "vertex_normals",
]
