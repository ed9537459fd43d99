"""Drag deformation: Laplacian vs Jacobian (Gauss–Newton) vs ARAP (libigl), same constraints.

Run:  .venv/bin/python experiments/drag_experiment.py [--out experiments/drag_runs]

Cases: three shared meshes (vase1, guitar, chair1), each pulled at its top (the highest vertex and
its one-ring, displaced by (0.15, 0.10, 0) normalised units) with the lowest 5% of vertices anchored;
and a mirror-symmetric two-eared test shape (a deformed icosphere, vertex-for-vertex symmetric in x)
pulled by one ear's tip, its base anchored. ARAP is ``igl.arap_precomputation``/``igl.arap_solve``
(spokes energy, hard constraints at the same handle targets and anchor positions, 50 iterations,
started from the Laplacian result). Writes ``results.json`` and the ``## Drag`` section of
``experiments/RESULTS.md`` (replacing only that section), and a picture per case.

Metrics (normalised units): handle/anchor error (max distance); area distortion = area-weighted
mean |log(a'/a)|; angle distortion = mean |θ' − θ| over face corners in degrees; for the symmetric
shape, the symmetry error mean_i ‖V'_i − mirror(V'_π(i))‖ over all vertices and over the "body"
(vertices farther than 0.6 from both ear tips in the source), and the drift of the unpulled ear.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import igl
import jax
import numpy as np
import trimesh

from posealign_jax.geometry import (
    gaussian_curvature_similarity,
    load_mesh,
    mean_aspect_ratio,
    mesh_from_arrays,
    poisson_system,
)
from posealign_jax.pipeline import drag
from posealign_jax.pipeline import drag_picture

REPO = Path(__file__).resolve().parents[1]
SHARED_MESHES = REPO / "tests" / "data" / "meshes"  # copies of ../shared/meshes
RESULTS_MD = REPO / "experiments" / "RESULTS.md"
SECTION = "## Drag"


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """What to run."""

    meshes: tuple[str, ...] = ("vase1", "guitar", "chair1")
    displacement: tuple[float, float, float] = (0.15, 0.10, 0.0)
    anchor_fraction: float = 0.05
    ear_pull: tuple[float, float, float] = (0.25, 0.25, 0.0)
    arap_iterations: int = 50


def one_ring(F: np.ndarray, v: int) -> np.ndarray:
    """The vertex ``v`` and its neighbours."""
    return np.unique(F[(F == v).any(1)])


def corner_angles(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(F, 3) interior angles in radians."""
    out = []
    for i in range(3):
        a, b, c = V[F[:, i]], V[F[:, (i + 1) % 3]], V[F[:, (i + 2) % 3]]
        u, w = b - a, c - a
        cos = (u * w).sum(1) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1), 1e-300)
        out.append(np.arccos(np.clip(cos, -1, 1)))
    return np.stack(out, 1)


def areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)


def distortion(V0: np.ndarray, V: np.ndarray, F: np.ndarray) -> dict:
    a0, a = areas(V0, F), areas(V, F)
    area = float(np.sum(a0 * np.abs(np.log(np.maximum(a, 1e-300) / a0))) / a0.sum())
    angle = float(np.degrees(np.abs(corner_angles(V, F) - corner_angles(V0, F))).mean())
    return {
        "area_distortion": area,
        "angle_distortion_deg": angle,
        "curvature_similarity": float(gaussian_curvature_similarity(V0, V, F)),
        "mean_aspect_ratio": float(mean_aspect_ratio(V, F)),
    }


def arap(V0: np.ndarray, F: np.ndarray, handles, targets, anchors, start: np.ndarray, iterations: int) -> np.ndarray:
    """libigl ARAP with hard constraints (handles at targets, anchors fixed)."""
    b = np.concatenate([handles, anchors]).astype(np.int32)
    bc = np.concatenate([targets, V0[anchors]])
    data = igl.ARAPData()
    data.max_iter = iterations
    igl.arap_precomputation(V0, F.astype(np.int64), 3, b, data)
    return igl.arap_solve(bc, data, np.ascontiguousarray(start, np.float64))


def solve_case(V0, F, mesh, handles, targets, anchors, cfg: ExperimentConfig) -> dict:
    """Laplacian, Jacobian and ARAP results and their metrics for one set of constraints."""
    system = poisson_system(V0, F)
    out = {}
    for rep in ("laplacian", "jacobian"):
        drag(mesh, handles, targets, anchors, representation=rep, system=system)  # compile
        res = drag(mesh, handles, targets, anchors, representation=rep, system=system)
        out[rep] = {"V": np.asarray(res.vertices), "wall_time_s": res.wall_time, "iterations": res.iterations}
    out["arap"] = {"V": arap(V0, F, handles, targets, anchors, out["laplacian"]["V"], cfg.arap_iterations)}
    for name, r in out.items():
        V = r["V"]
        r["handle_error"] = float(np.linalg.norm(V[handles] - targets, axis=1).max())
        r["anchor_error"] = float(np.linalg.norm(V[anchors] - V0[anchors], axis=1).max())
        r.update(distortion(V0, V, F))
    return out


def shared_case(name: str, cfg: ExperimentConfig):
    mesh = load_mesh(SHARED_MESHES / f"{name}.obj")
    V0, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    top = int(np.argmax(V0[:, 1]))
    handles = one_ring(F, top)
    anchors = np.argsort(V0[:, 1])[: max(3, int(cfg.anchor_fraction * len(V0)))]
    anchors = np.setdiff1d(anchors, handles)
    targets = V0[handles] + np.array(cfg.displacement)
    return mesh, V0, F, handles, targets, anchors


def eared_shape():
    """A mirror-symmetric (in x) head with two ears; returns mesh, mirror map, ear-tip indices."""
    ico = trimesh.creation.icosphere(subdivisions=3)
    V = np.asarray(ico.vertices).copy()
    V[:, 1] *= 1.2
    bumps = np.zeros_like(V)
    for side in (1.0, -1.0):  # both ears from the same base shape, so the result stays symmetric
        axis = np.array([0.55 * side, 0.83, 0.0])
        axis /= np.linalg.norm(axis)
        cos = V @ axis / np.linalg.norm(V, axis=1)
        bumps += (0.9 * np.exp(-((1 - cos) / 0.04)))[:, None] * axis
    V = V + bumps
    mesh = mesh_from_arrays(V, np.asarray(ico.faces))
    V = np.asarray(mesh.vertices)
    mirrored = V * np.array([-1.0, 1.0, 1.0])
    d = np.linalg.norm(mirrored[:, None] - V[None], axis=-1)
    partner = d.argmin(1)
    assert d.min(1).max() < 1e-9, "the eared shape should be mirror-symmetric"
    right_tip = int(np.argmax(np.where(V[:, 0] > 0, V[:, 1], -np.inf)))
    return mesh, partner, right_tip, int(partner[right_tip])


def symmetric_case(cfg: ExperimentConfig):
    mesh, partner, tip, other_tip = eared_shape()
    V0, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    handles = one_ring(F, tip)
    anchors = np.flatnonzero(V0[:, 1] < V0[:, 1].min() + 0.15)
    targets = V0[handles] + np.array(cfg.ear_pull)
    out = solve_case(V0, F, mesh, handles, targets, anchors, cfg)
    mirror = np.array([-1.0, 1.0, 1.0])
    body = (np.linalg.norm(V0 - V0[tip], axis=1) > 0.6) & (np.linalg.norm(V0 - V0[other_tip], axis=1) > 0.6)
    other_ear = np.linalg.norm(V0 - V0[other_tip], axis=1) < 0.4
    for r in out.values():
        V = r["V"]
        asym = np.linalg.norm(V - V[partner] * mirror, axis=1)
        r["symmetry_error"] = float(asym.mean())
        r["symmetry_error_body"] = float(asym[body].mean())
        r["unpulled_ear_drift"] = float(np.linalg.norm(V[other_ear] - V0[other_ear], axis=1).mean())
    return mesh, V0, F, handles, targets, anchors, out


def picture(path: Path, F, V0, handles, targets, anchors, out) -> None:
    panels = [("source", V0), ("Laplacian", out["laplacian"]["V"]), ("Jacobian", out["jacobian"]["V"]), ("ARAP (igl)", out["arap"]["V"])]
    drag_picture(F, panels, V0, handles, targets, anchors, size=300).save(path)


def run(cfg: ExperimentConfig, out_dir: Path) -> dict:
    """All cases; returns {case: {method: metrics}} and writes results.json + pictures under out_dir."""
    out_dir.mkdir(parents=True, exist_ok=True)
    results = {}
    for name in cfg.meshes:
        mesh, V0, F, h, c, a = shared_case(name, cfg)
        out = solve_case(V0, F, mesh, h, c, a, cfg)
        picture(out_dir / f"{name}.png", F, V0, h, c, a, out)
        results[name] = {"n_vertices": len(V0), "n_handles": len(h), "n_anchors": len(a), "methods": out}
        print(name, {m: (f"{r['handle_error']:.1e}", f"{r['anchor_error']:.1e}") for m, r in out.items()})
    mesh, V0, F, h, c, a, out = symmetric_case(cfg)
    picture(out_dir / "eared_symmetric.png", F, V0, h, c, a, out)
    results["eared_symmetric"] = {"n_vertices": len(V0), "n_handles": len(h), "n_anchors": len(a), "methods": out}
    for case in results.values():
        for r in case["methods"].values():
            r.pop("V")
    (out_dir / "results.json").write_text(json.dumps({"config": dataclasses.asdict(cfg), "results": results}, indent=2))
    return results


def markdown(results: dict, cfg: ExperimentConfig, out_dir: Path) -> str:
    """The ``## Drag`` section of experiments/RESULTS.md."""
    lines = [
        SECTION,
        "",
        "`.venv/bin/python experiments/drag_experiment.py` (float64, CPU). Handles: the top vertex and its",
        f"one-ring displaced by {cfg.displacement} (normalised units); anchors: the lowest {cfg.anchor_fraction:.0%} of",
        "vertices. Laplacian/Jacobian: `pipeline.drag` (Gauss–Newton, default weights: w_h = 1,",
        "w_a = 10, λ = 1e-6). ARAP: libigl spokes ARAP, hard constraints, 50 iterations from the Laplacian result.",
        "Area distortion: area-weighted mean |log(a'/a)|; angle distortion: mean |Δθ| over corners (°).",
        "",
        "| mesh | method | handle err | anchor err | area dist. | angle dist. (°) | curvature sim. | aspect ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, case in results.items():
        if name == "eared_symmetric":
            continue
        for m, r in case["methods"].items():
            lines.append(
                f"| {name} (V={case['n_vertices']}) | {m} | {r['handle_error']:.1e} | {r['anchor_error']:.1e} | "
                f"{r['area_distortion']:.4f} | {r['angle_distortion_deg']:.2f} | {r['curvature_similarity']:.4f} | {r['mean_aspect_ratio']:.3f} |"
            )
    sym = results["eared_symmetric"]
    lines += [
        "",
        f"**Symmetric test shape** (two-eared head, icosphere-based, V={sym['n_vertices']}, mirror-symmetric in x vertex",
        f"for vertex): the right ear's tip and one-ring pulled by {cfg.ear_pull}, the base anchored. Symmetry error =",
        "mean ‖V'_i − mirror(V'_π(i))‖ (all vertices / the body away from both ears); drift = mean motion of the",
        "unpulled ear.",
        "",
        "| method | handle err | anchor err | symmetry err (all) | symmetry err (body) | unpulled-ear drift | area dist. | angle dist. (°) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m, r in sym["methods"].items():
        lines.append(
            f"| {m} | {r['handle_error']:.1e} | {r['anchor_error']:.1e} | {r['symmetry_error']:.4f} | {r['symmetry_error_body']:.4f} | "
            f"{r['unpulled_ear_drift']:.4f} | {r['area_distortion']:.4f} | {r['angle_distortion_deg']:.2f} |"
        )
    lines += ["", f"Pictures: `{out_dir.relative_to(REPO) if out_dir.is_relative_to(REPO) else out_dir}/*.png` (not committed).", ""]
    return "\n".join(lines)


def write_section(path: Path, section: str) -> None:
    """Replace (or append) the ``## Drag`` section of ``path``, leaving the rest untouched."""
    text = path.read_text() if path.exists() else "# Experiment results\n\n"
    start = text.find(SECTION + "\n")
    if start < 0:
        text = text.rstrip("\n") + "\n\n" + section
    else:
        nxt = text.find("\n## ", start + len(SECTION))
        text = text[:start] + section + (text[nxt + 1 :] if nxt >= 0 else "")
    path.write_text(text)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=REPO / "experiments" / "_work" / "drag")
    args = p.parse_args()
    jax.config.update("jax_enable_x64", True)  # a script entry point: float64 for the 1e-4 targets
    cfg = ExperimentConfig()
    results = run(cfg, args.out)
    write_section(RESULTS_MD, markdown(results, cfg, args.out))
    print(f"wrote {RESULTS_MD} ({SECTION})")


if __name__ == "__main__":
    main()
