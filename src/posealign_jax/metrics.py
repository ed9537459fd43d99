"""The paper's metrics of deformed meshes against their source (Tables 1-3), as library functions.

``python -m posealign_jax.evaluate`` prints them and ``pipeline.run_job`` writes them into each prompt's
``metrics.json``. All work in the source's normalised frame, with the source's faces ``F`` (F, 3) for every mesh.

* ``clip_score`` — mean over ``CLIP_SCORE_VIEWS`` (180) uniformly spaced azimuths of the cosine between the CLIP
  image embedding of a render (grey Lambertian on white, at CLIP's input size) and the prompt's text embedding;
  ``clip_score_source`` is the same for the undeformed source.
* ``gaussian_curvature_similarity``, ``mean_aspect_ratio``, ``self_intersection_ratio`` (``geometry``), and
  ``volume_ratio`` = signed volume of the deformed mesh / that of the source.
* In the tiny world (an evaluator is given): ``species_accuracy`` — fraction of ``evaluator_views`` random views
  (the pipeline's camera distribution) that the evaluator classifies as the prompt's species; ``pose_kept`` —
  fraction of those views whose predicted pose equals the source's pose voted over the same views;
  ``source_species_accuracy`` — the species accuracy of the undeformed source for the same prompt (the baseline).
* ``gates`` — the clean-mesh gates (:func:`clean_mesh_gates`): mean aspect ratio ≤ 2× the source's,
  self-intersections ≤ 2 % of the faces (beyond the source's own), and a volume within 0.5–2× of a reference, both
  meshes scaled into [-1, 1]³ by their bounding boxes (``normalized_volume_ratio``): in the tiny world (the prompt
  names one species, the evaluator voted the source's pose) the mean volume of held-out world creatures of that
  species in that pose against the source's, scaled the same way; otherwise the source's own volume.
  ``gates["clean"]`` is all three; a result that fails it is a miss whatever the evaluator says.
* ``lpips`` (``lpips=`` a ``models.LPIPS``): mean over ``lpips_views`` of the CLIP-score azimuths, rendered at
  ``lpips_size`` pixels, of the LPIPS distance between the source's render and the deformed mesh's.

Public names:

- All metrics of several meshes: ``compute_metrics``, ``format_table``.
- Geometry: ``quality_metrics``, ``signed_volume``, ``clean_mesh_gates``, ``world_volume_ratio``; the gate
  constants ``GATE_ASPECT``, ``GATE_SELF_INTERSECTION``, ``GATE_VOLUME_BAND``, ``WORLD_VOLUME_CREATURES``.
- Renders and embeddings: ``clip_score_cameras``, ``evaluator_cameras``, ``render_views``, ``clip_image_embeddings``,
  ``clip_text_embeddings``, ``evaluator_metrics``, ``lpips_distances``; ``CLIP_SCORE_VIEWS``, ``EVALUATOR_VIEWS``,
  ``LPIPS_VIEWS``, ``LPIPS_SIZE``, ``RENDER_BATCH``.
- Meshes written by a run: ``load_deformed`` (a deformed copy of a source, in the source's frame and layout).
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._types import Float, Int

CLIP_SCORE_VIEWS = 180
#: CLIP-score cameras: fixed elevation, distance and field of view (about the means of the Stage I distribution).
CLIP_ELEVATION_DEG, CLIP_DISTANCE, CLIP_FOV_DEG = 10.0, 3.0, 60.0
#: Views per render call of the metrics (one compiled renderer per image size for every mesh and metric).
RENDER_BATCH = 12
EVALUATOR_VIEWS = 16
LPIPS_VIEWS, LPIPS_SIZE = 180, 224

# --- geometry -----------------------------------------------------------------------------------------------------------

#: clean-mesh gates: aspect ratio ≤ ASPECT × the source's, self-intersections ≤ the source's + SELF_INTERSECTION,
#: volume within VOLUME_BAND × the reference volume ratio; WORLD_VOLUME_CREATURES held-out creatures set the reference.
GATE_ASPECT, GATE_SELF_INTERSECTION, GATE_VOLUME_BAND, WORLD_VOLUME_CREATURES = 2.0, 0.02, (0.5, 2.0), 4


def signed_volume(V: Float[np.ndarray, "V 3"], F: Int[np.ndarray, "F 3"]) -> float:
    """Signed volume ``Σ_f v0 · (v1 × v2) / 6`` of a closed, outward-oriented mesh (float64)."""
    P = np.asarray(V, np.float64)[np.asarray(F, np.int64)]
    return float(np.einsum("fi,fi->f", P[:, 0], np.cross(P[:, 1], P[:, 2])).sum() / 6.0)


def quality_metrics(V0: Float[np.ndarray, "V 3"], V1: Float[np.ndarray, "V 3"], F: Int[np.ndarray, "F 3"]) -> dict[str, Any]:
    """Geometry metrics of the deformed (V1) against the source (V0), same faces F; None where undefined."""
    from . import geometry

    def safe(fn, *a):
        try:
            return fn(*a)
        except ValueError:
            return None

    vol0, vol1 = signed_volume(V0, F), signed_volume(V1, F)
    n0, n1 = signed_volume(_unit_box(V0), F), signed_volume(_unit_box(V1), F)
    return {
        "gaussian_curvature_similarity": safe(geometry.gaussian_curvature_similarity, V0, V1, F),
        "mean_aspect_ratio": safe(geometry.mean_aspect_ratio, V1, F),
        "source_mean_aspect_ratio": safe(geometry.mean_aspect_ratio, V0, F),
        "self_intersection_ratio": geometry.self_intersection_ratio(V1, F),
        "source_self_intersection_ratio": geometry.self_intersection_ratio(V0, F),
        "volume_ratio": vol1 / vol0 if abs(vol0) > 1e-12 else None,
        "volume": vol1,
        "source_volume": vol0,
        "normalized_volume_ratio": n1 / n0 if abs(n0) > 1e-12 else None,
    }


def _unit_box(V: Float[np.ndarray, "V 3"]) -> np.ndarray:
    """``V`` centred on its bounding box and scaled so that its longest side spans [-1, 1] (as loaded meshes are)."""
    V = np.asarray(V, np.float64)
    lo, hi = V.min(0), V.max(0)
    half = float(np.max(hi - lo)) / 2.0
    return (V - (lo + hi) / 2.0) / (half if half > 0 else 1.0)


def world_volume_ratio(species: str, pose: str, source_volume: float, *, n: int = WORLD_VOLUME_CREATURES) -> float:
    """Mean signed volume of ``n`` held-out tiny-world creatures of ``species`` in ``pose`` (each scaled into
    [-1, 1]³ by its bounding box; seeds after the first held-out one) divided by ``source_volume`` (the source's,
    scaled the same way)."""
    return _world_volume(species, pose, n) / source_volume


@functools.lru_cache(maxsize=64)
def _world_volume(species: str, pose: str, n: int) -> float:
    """The mean normalised volume of :func:`world_volume_ratio`'s creatures: deterministic in its arguments (the
    creatures are built from fixed seeds), so it is computed once per process; each creature takes seconds to build."""
    from .priors import world

    vols = []
    for k in range(1, n + 1):
        m = world.make_creature(species, pose, seed=world.HELD_OUT.seed_start + k)
        vols.append(signed_volume(_unit_box(m.vertices), np.asarray(m.faces)))
    return float(np.mean(vols))


def clean_mesh_gates(result: dict[str, Any], *, reference_volume_ratio: float | None = None,
                     reference: str = "source") -> dict[str, Any]:
    """The clean-mesh gates of one result of :func:`quality_metrics` (plus its keys): each gate's verdict, the
    figures it compared, and ``clean`` = all three. ``reference_volume_ratio`` is the volume ratio a correct
    deformation should have (None: 1, the source's own volume); ``reference`` names where it came from."""
    aspect, aspect0 = result.get("mean_aspect_ratio"), result.get("source_mean_aspect_ratio")
    si, si0 = result["self_intersection_ratio"], result.get("source_self_intersection_ratio") or 0.0
    vol = result.get("normalized_volume_ratio")
    ref = 1.0 if reference_volume_ratio is None else float(reference_volume_ratio)
    vol_rel = None if vol is None or ref <= 0 else vol / ref
    lo, hi = GATE_VOLUME_BAND
    gates = {
        "aspect": aspect is not None and aspect0 is not None and aspect <= GATE_ASPECT * aspect0,
        "self_intersection": si <= si0 + GATE_SELF_INTERSECTION,
        "volume": vol_rel is not None and lo <= vol_rel <= hi,
    }
    return {**gates, "clean": all(gates.values()), "aspect_limit": None if aspect0 is None else GATE_ASPECT * aspect0,
            "self_intersection_limit": si0 + GATE_SELF_INTERSECTION, "volume_vs_reference": vol_rel,
            "reference_volume_ratio": ref, "volume_reference": reference if reference_volume_ratio is not None else "source"}


def clip_score_cameras(views: int):
    """``views`` cameras and headlights at uniformly spaced azimuths (``CLIP_*`` elevation, distance, FOV)."""
    import jax.numpy as jnp

    from .render import camera_light, look_at_camera

    az = np.radians(360.0 * np.arange(views) / views)
    el = math.radians(CLIP_ELEVATION_DEG)
    eye = CLIP_DISTANCE * np.stack([np.cos(el) * np.sin(az), np.full_like(az, math.sin(el)), np.cos(el) * np.cos(az)], -1)
    cams = look_at_camera(jnp.asarray(eye, jnp.float32), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), CLIP_FOV_DEG)
    return cams, camera_light(cams)


def evaluator_cameras(views: int, *, seed: int = 0):
    """``views`` cameras and lights of the pipeline's random distribution (``sample_cameras(PRNGKey(seed), views)``),
    as ``priors._evaluator.render_views`` draws them."""
    import jax

    from .render import sample_cameras

    return sample_cameras(jax.random.PRNGKey(seed), views)


def _concat(*trees):
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *trees)


def render_views(V: Float[np.ndarray, "V 3"], F: Int[np.ndarray, "F 3"], cameras, lights, *, size: int, settings) -> np.ndarray:
    """(N, size, size, 3) renders in [0, 1] on white, ``RENDER_BATCH`` views per call (one compilation per size)."""
    import jax
    import jax.numpy as jnp

    from .render import render

    n = cameras.batch_shape[0]
    pad = (-n) % RENDER_BATCH
    if pad:
        cameras, lights = (jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]), t) for t in (cameras, lights))
    Vj, Fj = jnp.asarray(V, jnp.float32), jnp.asarray(F, jnp.int32)
    out = []
    for i in range(0, n + pad, RENDER_BATCH):
        chunk = lambda a: a[i : i + RENDER_BATCH]  # noqa: E731
        img = render(Vj, Fj, jax.tree_util.tree_map(chunk, cameras), resolution=size, lights=jax.tree_util.tree_map(chunk, lights),
                     background="white", settings=settings)
        out.append(np.asarray(img.rgb))
    return np.concatenate(out)[:n]


def _clip_image_features(clip, images):
    from .guidance import clip_image_features

    return clip_image_features(clip, images)


def clip_image_embeddings(clip, images: Float[np.ndarray, "N H W 3"]) -> np.ndarray:
    """(N, D) unit CLIP image embeddings of renders in [0, 1] (``RENDER_BATCH`` at a time)."""
    import jax

    return _in_batches(jax.jit(_clip_image_features), clip.replace(tokenizer=None), images)


def _in_batches(fn, model, *images: np.ndarray) -> np.ndarray:
    """``fn(model, *batch)`` over ``RENDER_BATCH`` rows of each image array at a time (the last batch padded by
    repeating the last row, so one compilation serves every call), concatenated and trimmed to the input length."""
    n = len(images[0])
    padded = [np.concatenate([a, np.repeat(a[-1:], (-n) % RENDER_BATCH, axis=0)]) for a in images]
    return np.concatenate([np.asarray(fn(model, *(a[i : i + RENDER_BATCH] for a in padded)))
                           for i in range(0, len(padded[0]), RENDER_BATCH)])[:n]


def clip_text_embeddings(clip, prompts: Sequence[str]) -> np.ndarray:
    """(P, D) unit CLIP text embeddings of the prompts."""
    from .guidance import clip_text_features

    return np.asarray(clip_text_features(clip, list(prompts)))


def prompt_text_embeddings(clip, prompts: Sequence[str], *, concepts=None) -> np.ndarray:
    """(P, D) each prompt's CLIP score target: its unit text embedding, or for a blend the weighted sum of its
    components' (so that the score is the weighted mean of the components' scores). A component that names concepts
    (``concepts``: name -> ``guidance.Concept``) has their references' image embedding instead (``guidance.clip_target``)."""
    from .guidance import clip_target
    from .pipeline import parse_prompt

    blends = [parse_prompt(p) for p in prompts]
    flat = [t for b in blends for t in b.texts]
    targets = [clip_target(t, concepts, clip) for t in flat]
    words = [t for t, v in zip(flat, targets) if v is None]
    it = iter(clip_text_embeddings(clip, words) if words else [])
    emb, out, i = np.stack([next(it) if v is None else v for v in targets]), [], 0
    for b in blends:
        out.append(np.tensordot(np.asarray(b.weights), emb[i : i + len(b.texts)], axes=1))
        i += len(b.texts)
    return np.stack(out)


def evaluator_metrics(evaluator, source_images: Float[np.ndarray, "N r r 3"], images: Float[np.ndarray, "N r r 3"], *,
                      species: str | None) -> dict[str, Any]:
    """The evaluator's species accuracy (``species``; None for a prompt naming several, such as a blend) and pose-kept
    rate over N views of a deformed mesh, against the source's pose voted over the same views (renders in [0, 1] at the
    evaluator's resolution, same cameras); ``species_probabilities``: its mean probability of each species."""
    from .priors import classify, vote

    c = evaluator.config
    ls0, lp0 = classify(evaluator, source_images)
    ls1, lp1 = classify(evaluator, images)
    src_pose = int(vote(lp0))
    probs = np.exp(ls1 - ls1.max(-1, keepdims=True))
    probs = (probs / probs.sum(-1, keepdims=True)).mean(0)

    def accuracy(ls):
        return None if species is None else float(np.mean(ls.argmax(-1) == c.species.index(species)))

    return {
        "species": species,
        "species_accuracy": accuracy(ls1),
        "source_species_accuracy": accuracy(ls0),
        "species_probabilities": {sp: float(q) for sp, q in zip(c.species, probs)},
        "voted_species": c.species[int(vote(ls1))],
        "source_pose": c.poses[src_pose],
        "pose_kept": float(np.mean(lp1.argmax(-1) == src_pose)),
        "voted_pose": c.poses[int(vote(lp1))],
        "evaluator_views": len(images),
    }


def compute_metrics(
    V0: Float[np.ndarray, "V 3"],
    deformed: Sequence[Float[np.ndarray, "V 3"]],
    F: Int[np.ndarray, "F 3"],
    prompts: Sequence[str],
    *,
    clip=None,
    evaluator=None,
    clip_views: int = CLIP_SCORE_VIEWS,
    evaluator_views: int = EVALUATOR_VIEWS,
    seed: int = 0,
    text_features: Float[np.ndarray, "P D"] | None = None,
    lpips=None,
    lpips_views: int = LPIPS_VIEWS,
    lpips_size: int = LPIPS_SIZE,
    concepts=None,
) -> list[dict[str, Any]]:
    """Every metric of each deformed (V, 3) mesh against the source V0 (normalised frame, faces F), one dict each.

    ``clip`` (a CLIP with its tokenizer) adds ``clip_score``/``clip_score_source`` (``clip_views`` > 0; the prompts'
    unit ``text_features`` may be given); ``evaluator`` adds the tiny world's metrics for prompts naming one of its
    species (``evaluator_views`` > 0, cameras from ``seed``); ``lpips`` (``models.LPIPS``) adds ``lpips`` between
    source and deformed renders (``lpips_views`` CLIP-score azimuths at ``lpips_size`` px). Renders of one size share
    one buffer plan. ``concepts`` (name -> ``guidance.Concept``): the CLIP score of a prompt naming one is against its
    references' image embedding (:func:`prompt_text_embeddings`).
    """
    if len(deformed) != len(prompts):
        raise ValueError(f"compute_metrics: {len(deformed)} meshes but {len(prompts)} prompts")
    import jax.numpy as jnp

    from .priors import world
    from .render import plan_capacity

    results = [{"prompt": p, **quality_metrics(V0, V1, F)} for p, V1 in zip(prompts, deformed)]
    meshes = [V0, *deformed]
    jobs = {}  # name -> (cameras, lights, size)
    if clip is not None and clip_views > 0:
        jobs["clip"] = (*clip_score_cameras(clip_views), int(clip.config.vision.image_size))
    if evaluator is not None and evaluator_views > 0:
        jobs["evaluator"] = (*evaluator_cameras(evaluator_views, seed=seed), int(evaluator.config.resolution))
    if lpips is not None and lpips_views > 0:
        jobs["lpips"] = (*clip_score_cameras(lpips_views), int(lpips_size))
    settings = {}
    for size in {job[2] for job in jobs.values()}:
        cams = _concat(*(job[0] for job in jobs.values() if job[2] == size))
        plans = [plan_capacity(jnp.asarray(V, jnp.float32), jnp.asarray(F, jnp.int32), cams, resolution=size) for V in meshes]
        settings[size] = max(plans, key=lambda s: s.pair_capacity)
    images = {name: [render_views(V, F, cams, lights, size=size, settings=settings[size]) for V in meshes]
              for name, (cams, lights, size) in jobs.items()}
    if "clip" in images:
        feats = [clip_image_embeddings(clip, im) for im in images["clip"]]
        text = prompt_text_embeddings(clip, prompts, concepts=concepts) if text_features is None else np.asarray(text_features)
        for r, f, t in zip(results, feats[1:], text):
            r["clip_score"] = float(np.mean(f @ t))
            r["clip_score_source"] = float(np.mean(feats[0] @ t))
            r["clip_views"] = clip_views
    if "evaluator" in images:
        src, outs = images["evaluator"][0], images["evaluator"][1:]
        from .pipeline import parse_prompt

        for r, p, im in zip(results, prompts, outs):
            texts = parse_prompt(p).texts
            try:
                species = world.parse_species(texts[0]) if len(texts) == 1 else None  # a blend names several
            except ValueError:
                r["species"] = None  # the prompt names no (or several) tiny-world species
                continue
            r.update(evaluator_metrics(evaluator, src, im, species=species))
            if len(texts) > 1:
                r["blend"] = dict(zip(texts, parse_prompt(p).weights))
    refs: dict[tuple[str, str], float] = {}
    for r in results:
        sp, pose = r.get("species"), r.get("source_pose")
        if sp is not None and pose is not None and r["source_volume"] > 0:
            if (sp, pose) not in refs:
                refs[(sp, pose)] = world_volume_ratio(sp, pose, signed_volume(_unit_box(V0), F))
            r["gates"] = clean_mesh_gates(r, reference_volume_ratio=refs[(sp, pose)],
                                          reference=f"world:{sp}/{pose} ({WORLD_VOLUME_CREATURES} held-out creatures)")
        else:
            r["gates"] = clean_mesh_gates(r)
    if "lpips" in images:
        src = images["lpips"][0]
        for r, im in zip(results, images["lpips"][1:]):
            r["lpips"] = float(np.mean(lpips_distances(lpips, src, im)))
            r["lpips_views"] = lpips_views
    return results


def lpips_distances(lpips, images0: Float[np.ndarray, "N H W 3"], images1: Float[np.ndarray, "N H W 3"]) -> np.ndarray:
    """(N,) LPIPS distances between paired renders in [0, 1] (``RENDER_BATCH`` pairs per jitted call)."""
    import jax

    from .models import lpips_distance

    return _in_batches(jax.jit(lpips_distance), lpips, np.asarray(images0, np.float32), np.asarray(images1, np.float32))


# --- meshes in the source's frame -----------------------------------------------------------------------------------------


def load_deformed(path: str | Path, source) -> np.ndarray:
    """(V, 3) vertices of a deformed copy of ``source`` (a loaded Mesh) in the source's normalised, merged layout.

    The file must have the source's faces in the source's order (as ``save_mesh`` writes them); its vertices are
    matched to the source's through the face corners, so vertex order and UV-seam splits do not matter.
    """
    from .geometry import MeshError, load_mesh

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # non-manifold notes about the deformed mesh are not ours to report
        raw = load_mesh(path, normalize=False).source
    src = source.source
    if raw.raw_faces.shape != src.raw_faces.shape:
        raise MeshError(path, f"has {raw.raw_faces.shape[0]} faces, the source {src.path} has {src.raw_faces.shape[0]}: "
                              "not a deformation of the source (same faces needed)")
    corners = raw.raw_vertices[raw.raw_faces]  # (Fr, 3, 3), file frame
    merged = src.raw_to_merged[src.raw_faces]  # (Fr, 3)
    ok = merged >= 0
    V = np.zeros((source.n_vertices, 3))
    V[merged[ok]] = corners[ok]
    extent = float(np.ptp(corners.reshape(-1, 3), axis=0).max()) or 1.0
    if np.abs(V[merged[ok]] - corners[ok]).max() > 1e-6 * extent:
        raise MeshError(path, f"its faces do not correspond to the source {src.path}'s (a vertex shared by faces of the source "
                              "is split in this file): not a deformation of the source")
    return (V @ src.rotation.T - src.center) / src.scale


# --- text table ---------------------------------------------------------------------------------------------------------


TABLE_COLUMNS = (
    ("prompt", "prompt", "{}"),
    ("clip_score", "CLIP", "{:.3f}"),
    ("gaussian_curvature_similarity", "curv.sim", "{:.3f}"),
    ("mean_aspect_ratio", "aspect", "{:.3f}"),
    ("self_intersection_ratio", "self-int", "{:.4f}"),
    ("volume_ratio", "volume", "{:.3f}"),
    ("species_accuracy", "species", "{:.2f}"),
    ("pose_kept", "pose kept", "{:.2f}"),
    ("lpips", "LPIPS", "{:.3f}"),
    ("clean", "clean mesh", "{}"),
)


def _gate_text(gates: dict[str, Any] | None) -> str | None:
    if gates is None:
        return None
    failed = [k for k in ("aspect", "self_intersection", "volume") if not gates[k]]
    return "yes" if not failed else "no (" + ", ".join(failed) + ")"


def format_table(results: Sequence[dict[str, Any]]) -> str:
    """The results as an aligned text table (``-`` for metrics not computed)."""
    columns = [c for c in TABLE_COLUMNS if c[0] != "lpips" or any(r.get("lpips") is not None for r in results)]
    rows = [[h for _, h, _ in columns]]
    for r in results:
        r = {**r, "clean": _gate_text(r.get("gates"))}
        rows.append([fmt.format(r[k]) if r.get(k) is not None else "-" for k, _, fmt in columns])
    widths = [max(len(row[c]) for row in rows) for c in range(len(columns))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows)

