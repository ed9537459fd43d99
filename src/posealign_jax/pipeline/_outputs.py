"""Pictures of a run, drawn on the host with PIL from ``posealign_jax.render`` images (grey Lambertian on white).

* :func:`picture_cameras` — fixed cameras around the vertical axis that fit a given radius.
* :func:`picture_settings` — one renderer buffer plan for every picture of a run (so one compilation).
* :func:`grid_views` / :func:`render_grid` — rows (e.g. source, Stage I, final) × fixed views, labelled: ``renders.png``.
* :func:`turntable_gif` — frames of one mesh turning about the vertical axis: ``turntable.gif``.
* :func:`loss_plot` — per-step loss curves of each stage (``HISTORY_COLUMNS``): ``loss.png``.

Conventions: meshes are in the normalised frame (y up, about [-1, 1]³); cameras look at the origin from
``ELEVATION_DEG`` above the horizon, at the distance where a sphere of the pictures' radius fills the view
(``MARGIN``), with a point light above the camera whose intensity grows with the distance squared (the
renderer's 1/r² falloff), so pictures of differently sized meshes are equally bright. Views are rendered
``BATCH`` at a time, so every picture of a run shares one compiled renderer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from .._types import Float, Int
from ..render import Camera, PointLight, RasterSettings, look_at_camera, plan_capacity, render

#: Azimuths (degrees about +y, 0 = looking at the mesh's +z side) of the render grid's columns.
GRID_AZIMUTHS_DEG = (30.0, 120.0, 210.0, 300.0)
ELEVATION_DEG = 20.0
FOV_DEG = 40.0
#: The bounding sphere fills the vertical view up to this factor.
MARGIN = 1.1
#: Light: this much higher in elevation than the camera, intensity ``LIGHT_INTENSITY · (distance / 3.2)²``.
LIGHT_ELEVATION_OFFSET_DEG = 30.0
LIGHT_INTENSITY = 14.0
#: Views per render call (every picture render has this batch size: one compilation).
BATCH = 4
#: Loss-plot colours of ``HISTORY_COLUMNS`` (total, guidance, regulariser).
CURVE_COLORS = ((20, 20, 20), (40, 110, 200), (230, 120, 20))


def _font(size: int = 12):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: a fixed bitmap font
        return ImageFont.load_default()


def picture_radius(*vertex_sets: Float[np.ndarray, "V 3"]) -> float:
    """Radius about the origin of a sphere holding every vertex of every (V, 3) set (at least 1e-3)."""
    return max(max(float(np.linalg.norm(np.asarray(V, np.float64), axis=1).max()) for V in vertex_sets), 1e-3)


def picture_cameras(azimuths_deg: Sequence[float], *, radius: float) -> tuple[Camera, PointLight]:
    """N cameras (and lights) at the given azimuths, looking at the origin, fitting a sphere of ``radius``."""
    az = np.radians(np.asarray(azimuths_deg, np.float64))
    distance = MARGIN * radius / math.sin(math.radians(FOV_DEG) / 2)

    def directions(elevation_deg: float) -> np.ndarray:
        el = math.radians(elevation_deg)
        return np.stack([np.cos(el) * np.sin(az), np.full_like(az, np.sin(el)), np.cos(el) * np.cos(az)], axis=-1)

    eye = distance * directions(ELEVATION_DEG)
    cameras = look_at_camera(jnp.asarray(eye, jnp.float32), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), FOV_DEG)
    light_pos = distance * directions(ELEVATION_DEG + LIGHT_ELEVATION_OFFSET_DEG)
    intensity = LIGHT_INTENSITY * (distance / 3.2) ** 2
    lights = PointLight(position=jnp.asarray(light_pos, jnp.float32), intensity=jnp.full((len(az),), intensity, jnp.float32))
    return cameras, lights


def turntable_azimuths(frames: int) -> tuple[float, ...]:
    """``frames`` azimuths evenly spaced over a full turn, starting at the grid's first view."""
    if frames < 1:
        raise ValueError(f"turntable: frames must be positive, got {frames}")
    return tuple(GRID_AZIMUTHS_DEG[0] + 360.0 * k / frames for k in range(frames))


def picture_settings(
    vertex_sets: Sequence[Float[np.ndarray, "V 3"]], F: Int[np.ndarray, "F 3"], *, radius: float, size: int, frames: int
) -> RasterSettings:
    """Renderer buffers that hold every mesh of ``vertex_sets`` seen from every grid and turntable camera."""
    cams, _ = picture_cameras(GRID_AZIMUTHS_DEG + turntable_azimuths(frames), radius=radius)
    F = jnp.asarray(F, jnp.int32)
    plans = [plan_capacity(jnp.asarray(V, jnp.float32), F, cams, resolution=size) for V in vertex_sets]
    return max(plans, key=lambda s: s.pair_capacity)


def render_pictures(
    V: Float[np.ndarray, "V 3"],
    F: Int[np.ndarray, "F 3"],
    azimuths_deg: Sequence[float],
    *,
    radius: float,
    size: int,
    settings: RasterSettings,
) -> np.ndarray:
    """(N, size, size, 3) uint8 renders of one mesh from the picture cameras at ``azimuths_deg``, on white."""
    az = list(azimuths_deg)
    n = len(az)
    padded = az + [az[-1]] * ((-n) % BATCH)
    cams, lights = picture_cameras(padded, radius=radius)
    V, F = jnp.asarray(V, jnp.float32), jnp.asarray(F, jnp.int32)
    out = []
    for i in range(0, len(padded), BATCH):
        chunk = lambda a: a[i : i + BATCH]  # noqa: E731
        img = render(V, F, jax.tree_util.tree_map(chunk, cams), resolution=size, lights=jax.tree_util.tree_map(chunk, lights),
                     background="white", settings=settings)
        out.append(np.asarray(img.rgb))
    rgb = np.concatenate(out)[:n]
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def grid_views(V: Float[np.ndarray, "V 3"], F: Int[np.ndarray, "F 3"], *, radius: float, size: int,
               settings: RasterSettings) -> np.ndarray:
    """(len(GRID_AZIMUTHS_DEG), size, size, 3) uint8 renders of one mesh for a row of :func:`render_grid`."""
    return render_pictures(V, F, GRID_AZIMUTHS_DEG, radius=radius, size=size, settings=settings)


def render_grid(rows: Sequence[tuple[str, np.ndarray]], *, title: str) -> Image.Image:
    """A labelled picture: one row per ``(label, images)`` (``grid_views`` output), one column per grid azimuth."""
    font = _font(12)
    size = int(rows[0][1].shape[1])
    label_w, head_h = 96, 36
    cols = len(GRID_AZIMUTHS_DEG)
    canvas = Image.new("RGB", (label_w + cols * size, head_h + len(rows) * size), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    draw.text((6, 4), title, fill=(0, 0, 0), font=font)
    for c, az in enumerate(GRID_AZIMUTHS_DEG):
        draw.text((label_w + c * size + 4, head_h - 16), f"{az:g}°", fill=(90, 90, 90), font=font)
    for r, (label, images) in enumerate(rows):
        if images.shape != (cols, size, size, 3):
            raise ValueError(f"render_grid: row {label!r} has images {images.shape}, expected {(cols, size, size, 3)}")
        y = head_h + r * size
        draw.text((6, y + size // 2 - 6), label, fill=(0, 0, 0), font=font)
        for c, img in enumerate(images):
            canvas.paste(Image.fromarray(img), (label_w + c * size, y))
        draw.line([(label_w, y), (canvas.width, y)], fill=(220, 220, 220))
    return canvas


def turntable_gif(
    path: str | Path,
    V: Float[np.ndarray, "V 3"],
    F: Int[np.ndarray, "F 3"],
    *,
    frames: int,
    radius: float,
    size: int,
    settings: RasterSettings,
    frame_ms: int = 120,
) -> Path:
    """Write an endlessly looping GIF of ``frames`` views of (V, F) turning about +y; returns the path."""
    images = render_pictures(V, F, turntable_azimuths(frames), radius=radius, size=size, settings=settings)
    pictures = [Image.fromarray(img).convert("P", palette=Image.Palette.ADAPTIVE, colors=64) for img in images]
    path = Path(path)
    pictures[0].save(path, save_all=True, append_images=pictures[1:], duration=frame_ms, loop=0)
    return path


def _ticks(lo: float, hi: float, n: int = 4) -> list[float]:
    return [lo + (hi - lo) * k / n for k in range(n + 1)]


def _panel(draw: ImageDraw.ImageDraw, box: tuple[int, int, int, int], name: str, history, columns: Sequence[str], font,
           note: str | None = None) -> None:
    """One stage's curves in ``box`` (x0, y0, x1, y1): every finite, not all-zero column of the (S, C) history."""
    x0, y0, x1, y1 = box
    draw.text((x0, y0), name, fill=(0, 0, 0), font=font)
    if note:
        draw.text((x0 + 70, y0), note, fill=(200, 30, 30), font=font)
    px0, py0, px1, py1 = x0 + 64, y0 + 22, x1 - 8, y1 - 36
    draw.rectangle([px0, py0, px1, py1], outline=(160, 160, 160))
    h = None if history is None else np.asarray(history, np.float64)
    if h is None or h.size == 0 or np.isnan(h).all():
        draw.text((px0 + 8, (py0 + py1) // 2 - 6), "no steps run", fill=(120, 120, 120), font=font)
        return
    used = [c for c in range(h.shape[1]) if np.isfinite(h[:, c]).any() and np.abs(h[np.isfinite(h[:, c]), c]).max() > 0]
    values = h[:, used][np.isfinite(h[:, used])]
    if values.size == 0:
        draw.text((px0 + 8, (py0 + py1) // 2 - 6), "no finite loss", fill=(120, 120, 120), font=font)
        return
    log = bool(values.min() > 0 and values.max() / values.min() > 100)
    tf = np.log10 if log else (lambda a: a)
    lo, hi = float(tf(values.min())), float(tf(values.max()))
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5, hi + 0.5
    steps = h.shape[0]
    to_x = lambda s: px0 + (px1 - px0) * (s / max(steps - 1, 1))  # noqa: E731
    to_y = lambda v: py1 - (py1 - py0) * (v - lo) / (hi - lo)  # noqa: E731
    for v in _ticks(lo, hi):
        y = to_y(v)
        draw.line([(px0 - 3, y), (px0, y)], fill=(120, 120, 120))
        draw.text((x0, y - 6), f"{10 ** v if log else v:.3g}", fill=(90, 90, 90), font=font)
    for s in sorted({0, (steps - 1) // 2, steps - 1}):
        x = to_x(s)
        draw.line([(x, py1), (x, py1 + 3)], fill=(120, 120, 120))
        draw.text((x - 4, py1 + 5), str(s + 1), fill=(90, 90, 90), font=font)
    draw.text((px0, py1 + 20), "step" + ("   (log scale)" if log else ""), fill=(90, 90, 90), font=font)
    for k, c in enumerate(used):
        col = h[:, c]
        pts = [(to_x(s), to_y(float(tf(col[s])))) for s in range(steps) if np.isfinite(col[s]) and (not log or col[s] > 0)]
        color = CURVE_COLORS[c % len(CURVE_COLORS)]
        if len(pts) == 1:
            x, y = pts[0]
            draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=color)
        elif pts:
            draw.line(pts, fill=color, width=2)
        draw.text((px1 - 110, py0 + 4 + 14 * k), columns[c], fill=color, font=font)


def loss_plot(
    path: str | Path,
    panels: Sequence[tuple[str, Float[np.ndarray, "S C"] | None, str | None]],
    *,
    columns: Sequence[str],
    title: str,
    panel_size: tuple[int, int] = (420, 280),
) -> Path:
    """Write a PNG with one panel per ``(name, history, note)``: history (S, C) per-step losses (NaN = not run) or
    None, and an optional note shown in red (e.g. where the stage stopped)."""
    font = _font(12)
    w, h = panel_size
    canvas = Image.new("RGB", (w * len(panels), h + 24), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    draw.text((6, 4), title, fill=(0, 0, 0), font=font)
    for i, (name, history, note) in enumerate(panels):
        _panel(draw, (i * w + 6, 24, (i + 1) * w - 6, 24 + h - 4), name, history, columns, font, note)
    path = Path(path)
    canvas.save(path)
    return path
