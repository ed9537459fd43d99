"""Stage I and Stage II as optax loops over several prompts at once, optionally sharded over devices.

**Parameterisation.** A stage optimises a representation ``r`` — Laplacian coordinates δ (V, 3) or face
Jacobians J (F, 3, 3) — of each prompt's mesh. Vertices are ``V = V_init + S(r − r0)`` with ``S`` the source's
pre-factorised Poisson solve without its re-centring (:func:`~posealign_jax.geometry.solve_poisson` minus the
component means), ``V_init`` the stage's starting mesh and ``r0`` its representation. Stage I's δ are
mass-normalised, ``δ = (m̄/m) ⊙ L V`` (:func:`laplacian_mass_scale`), so that a step moves vertices by the same
amount at any resolution, and ``S(d) = L⁺((m/m̄) ⊙ d)``; Stage II's J0 = G V_init + n nᵀ with the source's unit
normals n (the normal column does not enter ``Gᵀ M J``, and J0 = I for the source) and ``S(d) = L⁺ Gᵀ M d``.
``S`` is linear, so this equals solving for ``r`` directly; it returns ``V_init`` *exactly* at ``r = r0`` (zero
steps give back the input mesh) and keeps float32 round-off to the size of the change.

**A region** (``region=``, :func:`~posealign_jax.geometry.region_mask`: localized deformation) makes it
``V = V_init + S_C(m ⊙ (r − r0))``: ``m`` the region's per-vertex (δ) or per-face (J) mask, 0 outside the region and
ramping up to 1 inside it, and ``S_C`` = :func:`~posealign_jax.geometry.poisson_change` of the Poisson system built
with the region's fixed vertices as Dirichlet vertices (``poisson_system(V0, F, fixed=region.fixed)``): zero at
every fixed vertex, so vertices outside the region keep ``V_init`` bit for bit (no re-centring: the fixed vertices
anchor the translation; a component with no fixed vertex is re-centred as without a region). The regulariser sees
the representation that acts, ``r0 + m ⊙ (r − r0)``, so parameters outside the region get no gradient at all.

**Objective** per prompt and step (``StageConfig``): ``guidance_weight · G + R`` with G the CLIP loss over
``views`` random cameras (random backgrounds), or the mean over views of the (pose-aligned) SDS loss (white
background, images mapped to [-1, 1]; the source rendered from the same cameras is the reference), and R the
Jacobian regulariser. Each step splits the prompt's key into camera, background and guidance keys.

**Several prompts** are one ``jax.vmap`` over stacked per-prompt state (parameters, Adam state, key, step, loss
history) and per-prompt constants (embeddings, ``V_init``, ``r0``); the mesh, the Poisson system and the models are
shared, and a ``vmap`` of the host solve is one multi-right-hand-side call. With ``devices=`` the prompt axis is
sharded over a 1-D device mesh (``jax.sharding.NamedSharding``, ``jax.shard_map`` around the vmapped step, so
each device solves its own prompts' right-hand sides on its host); the prompt count is padded to a multiple of
the device count by repeating the last prompt, and the padding is dropped from the result.

**One jitted step** (``_step``; static: the stage config, the renderer settings, the resolution and the device
mesh) is compiled on the first step and reused: the state it returns has exactly the types it takes.
A step whose loss, gradient or new parameters are not finite is not applied: that prompt keeps its last good
state, its ``failed_step`` records the step, and it stays frozen while the others go on; the loop ends when
every prompt has finished or failed. A renderer buffer overflow discards the whole step, doubles the buffers
(one recompilation) and retries it. The state is a pytree of arrays: :func:`save_state` / :func:`load_state`
write and read it with numpy, and a run resumed from a checkpoint ends exactly where an uninterrupted one would.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh as DeviceMesh
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from .._types import Array, Float, Int
from ..geometry import (Mesh, PoissonSystem, Region, anisotropy_energy, contact_energy, face_jacobians, face_normals, jacobian_rhs, laplacian_coordinates,
                        mean_edge_length, poisson_change, poisson_system, region_change, shrink_energy, solve_poisson)
from ..guidance import SDSReference, clip_loss, sds
from ..render import RasterSettings, RenderOverflowError, backgrounds, plan_capacity, render, sample_cameras
from ._config import StageConfig
from ._priors import Priors, PromptEmbeddings

#: Name of the prompt axis of the device mesh.
PROMPT_AXIS = "prompts"
#: Columns of ``StageState.history``.
HISTORY_COLUMNS = ("total", "guidance", "regularizer")
#: Stage I's Laplacian coordinates are mass-normalised to a mesh of this many vertices (``laplacian_mass_scale``):
#: a typical research mesh (our choice; the paper states no size), on which the paper's learning rate keeps the
#: meaning it had for unnormalised coordinates.
LAPLACIAN_REFERENCE_VERTICES = 5000
#: How often one step may be retried with larger renderer buffers.
MAX_OVERFLOW_RETRIES = 4
#: Cameras drawn (from a fixed key) to plan the renderer's buffers before the loop, and their headroom.
PLAN_CAMERAS, PLAN_HEADROOM = 32, 1.5


class StageState(NamedTuple):
    """The optimisation state of P prompts (every leaf has a leading prompt axis).

    Attributes:
      params: (P, V, 3) δ or (P, F, 3, 3) J. opt_state: Adam's state of ``params``.
      key: (P, 2) uint32 PRNG key of each prompt (split once per step).
      step: (P,) int32 steps applied. history: (P, steps, 3) float32 per-step ``HISTORY_COLUMNS`` (NaN: not run).
      failed_step: (P,) int32 the step whose loss/gradient/parameters were not finite, −1 if none.
    """

    params: Array
    opt_state: Any
    key: Int[Array, "P 2"]
    step: Int[Array, "P"]
    history: Float[Array, "P S 3"]
    failed_step: Int[Array, "P"]


@partial(jax.tree_util.register_dataclass, data_fields=["system", "V0", "F", "priors", "region"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class _Shared:
    """What every prompt shares: the Poisson system, the source (V0, F), the models and the region (or None)."""

    system: PoissonSystem
    V0: Float[Array, "V 3"]
    F: Int[Array, "F 3"]
    priors: Priors
    region: Region | None = None


@partial(jax.tree_util.register_dataclass, data_fields=["emb", "V_init", "r0", "guidance_scale"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class _Local:
    """Per-prompt constants: embeddings, the stage's starting vertices and representation, and the CFG scale
    (a traced value, so that another scale reuses the compiled step)."""

    emb: PromptEmbeddings
    V_init: Float[Array, "V 3"]
    r0: Array
    guidance_scale: Float[Array, ""]


@dataclasses.dataclass(frozen=True)
class StageResult:
    """What a stage returns (host side).

    Attributes:
      vertices: (P, V, 3) float64 deformed vertices in the normalised frame (``save_mesh`` maps them back).
      state: the final :class:`StageState` (resume from it, or save it).
      texts: the prompts. config: the stage's config. settings: the renderer settings used.
      steps_run: steps taken by this call. compiles: step functions compiled by this call (1 normally).
      wall_time: seconds of the loop (compilation included).
    """

    vertices: np.ndarray
    state: StageState
    texts: tuple[str, ...]
    config: StageConfig
    settings: RasterSettings
    steps_run: int
    compiles: int
    wall_time: float

    @property
    def history(self) -> np.ndarray:
        """(P, steps, 3) per-step losses (``HISTORY_COLUMNS``); NaN for steps not run."""
        return np.asarray(self.state.history)

    @property
    def losses(self) -> np.ndarray:
        """(P, steps) total loss per step."""
        return self.history[..., 0]

    @property
    def failed_step(self) -> np.ndarray:
        """(P,) the step at which a prompt hit a non-finite value (−1: none)."""
        return np.asarray(self.state.failed_step)

    @property
    def failures(self) -> list[str]:
        """One line per prompt that stopped on a non-finite value."""
        kept = lambda s: "kept the starting state" if s == 0 else f"kept the state after step {s - 1}"  # noqa: E731
        return [
            f"prompt {self.texts[i]!r}: non-finite loss, gradient or parameters at step {s}; {kept(s)}"
            for i, s in enumerate(self.failed_step.tolist())
            if s >= 0
        ]


# --- the objective ---------------------------------------------------------------------------------------------------


def laplacian_mass_scale(system: PoissonSystem) -> Float[Array, "V"]:
    """(V,) ``m_i / m̄``: each vertex's lumped mass (a third of its faces' areas) over the mean vertex mass of a
    mesh of the same area with ``LAPLACIAN_REFERENCE_VERTICES`` vertices.

    Stage I optimises ``δ̃ = (m̄ / m) ⊙ L V`` rather than ``δ = L V``. ``L`` (the cotangent stiffness matrix) is
    about ``M Δ``, so ``δ`` shrinks with the vertex area while ``L⁻¹`` grows with the vertex count: a fixed Adam
    step on δ moved vertices in proportion to the resolution. ``M⁻¹ L V`` is the discrete mean-curvature normal,
    independent of the resolution; the constant ``m̄`` keeps the paper's learning rate meaning what it means on a
    mesh of the reference size (there ``δ̃ ≈ δ``).
    """
    areas = system.areas
    mass = jnp.zeros((system.n_vertices,), areas.dtype).at[system.faces.reshape(-1)].add(jnp.repeat(areas / 3.0, 3))
    return mass * (LAPLACIAN_REFERENCE_VERTICES / jnp.sum(areas))


def delta_vertices(system: PoissonSystem, kind: str, d: Array, *, region: Region | None = None) -> Float[Array, "V 3"]:
    """``S(d)``: the vertex change of a representation change d (the Poisson solve without re-centring); with a
    ``region``, of its masked change (module docstring; ``system`` is then built with the region's fixed vertices)."""
    if region is not None:
        d = region_change(region, d)
    b = laplacian_mass_scale(system).astype(d.dtype)[:, None] * d if kind == "laplacian" else jacobian_rhs(system, d)
    if system.fixed is None:  # kept as it was (bit for bit) for systems without fixed vertices
        return solve_poisson(system, b) - system.component_means.astype(b.dtype)[system.components]
    return poisson_change(system, b)  # zero at the fixed vertices


def _regularizer(r: Array, config: StageConfig) -> Float[Array, ""]:
    rot = jnp.zeros((), r.dtype)
    if config.rotation_weight > 0:
        skew = 0.5 * (r - jnp.swapaxes(r, -1, -2))
        rot = config.rotation_weight * jnp.mean(jnp.sum(skew * skew, axis=(-2, -1)))
    if config.regularizer == "none" or config.regularizer_weight == 0:
        return rot
    d = r - jnp.eye(3, dtype=r.dtype)
    if config.regularizer == "anchors":
        return rot + config.regularizer_weight * jnp.mean(d * d)
    n2 = jnp.sum(d * d, axis=(-2, -1))
    pos = n2 > 0
    norms = jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0)  # ‖0‖ has the subgradient 0, not NaN
    return rot + config.regularizer_weight * jnp.mean(norms)


def _objective(r, local: _Local, shared: _Shared, keys, *, config: StageConfig, settings, resolution):
    k_cam, k_bg, k_guide = keys
    d = r - local.r0
    if shared.region is not None:
        d = region_change(shared.region, d)
        r = local.r0 + d  # the representation that acts (the regulariser's)
    V = local.V_init + delta_vertices(shared.system, config.representation, d)
    cams, lights = sample_cameras(k_cam, config.views, config=config.camera)
    draw = partial(render, F=shared.F, cameras=cams, lights=lights, resolution=resolution, settings=settings, on_overflow="flag")
    emb, priors, sg = local.emb, shared.priors, jax.lax.stop_gradient
    if config.guidance == "clip":
        bg = backgrounds(k_bg, config.views, resolution=resolution, kind=config.clip_background)
        img = draw(V, background=bg)
        overflow = jnp.any(img.overflow)
        src = None
        if config.directional_weight:
            src_img = draw(shared.V0, background=bg)
            src, overflow = sg(src_img.rgb), overflow | jnp.any(src_img.overflow)
        g = clip_loss(
            priors.clip, img.rgb, emb.clip_text, text_weights=emb.weights, source_images01=src, base_text=emb.clip_base,
            directional_weight=config.directional_weight,
        )
    else:
        img = draw(V, background="white")
        overflow = jnp.any(img.overflow)
        reference = None
        if config.guidance == "pose_aligned":
            src_img = draw(shared.V0, background="white")
            overflow = overflow | jnp.any(src_img.overflow)
            reference = SDSReference(x0=sg(src_img.rgb * 2.0 - 1.0), cond=emb.reference, uncond=emb.uncond, ratio=config.reference_ratio,
                                     scale=config.reference_scale)
        out = sds(
            priors.unet, priors.schedule, img.rgb * 2.0 - 1.0, key=k_guide, cond=emb.cond, uncond=emb.uncond, cond_weights=emb.weights,
            guidance_scale=local.guidance_scale, t_range=config.t_range, reference=reference, sharing=config.sharing,
        )
        g = out.loss / config.views
    reg = _regularizer(r, config)
    if config.shrink_weight > 0:
        reg = reg + config.shrink_weight * shrink_energy(shared.V0, V, shared.F)
    if config.anisotropy_weight > 0:
        reg = reg + config.anisotropy_weight * anisotropy_energy(shared.V0, V, shared.F, config.anisotropy_limit)
    if config.contact_weight > 0:
        radius = config.contact_radius * mean_edge_length(shared.V0, shared.F)
        reg = reg + config.contact_weight * contact_energy(shared.V0, V, shared.F, radius)
    return config.guidance_weight * g + reg, (g, reg, overflow)


def _all_finite(tree) -> Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]))


def _single_step(state: StageState, local: _Local, shared: _Shared, *, config, settings, resolution):
    key, k_cam, k_bg, k_guide = jax.random.split(state.key, 4)
    objective = partial(_objective, config=config, settings=settings, resolution=resolution)
    (total, (g, reg, overflow)), grads = jax.value_and_grad(objective, has_aux=True)(state.params, local, shared, (k_cam, k_bg, k_guide))
    optimizer = optax.adam(config.learning_rate)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    active = (state.failed_step < 0) & (state.step < config.steps)
    finite = jnp.isfinite(total) & _all_finite(grads) & _all_finite(params)
    ok = active & finite
    keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)  # noqa: E731
    row = jnp.minimum(state.step, config.steps - 1)
    values = jnp.stack([total, g, reg]).astype(state.history.dtype)
    history = jnp.where(active, state.history.at[row].set(values), state.history)
    new = StageState(
        params=keep(params, state.params),
        opt_state=keep(opt_state, state.opt_state),
        key=jnp.where(ok, key, state.key),
        step=jnp.where(ok, state.step + 1, state.step),
        history=history,
        failed_step=jnp.where(active & ~finite, state.step, state.failed_step),
    )
    return new, overflow


@partial(jax.jit, static_argnames=("config", "settings", "resolution", "mesh"))
def _step(state: StageState, local: _Local, shared: _Shared, *, config, settings, resolution, mesh):
    """One optimisation step of every prompt (vmapped; shard_mapped over ``mesh`` when given)."""
    f = jax.vmap(partial(_single_step, config=config, settings=settings, resolution=resolution), in_axes=(0, 0, None))
    if mesh is not None:
        f = jax.shard_map(f, mesh=mesh, in_specs=(P(PROMPT_AXIS), P(PROMPT_AXIS), P()), out_specs=P(PROMPT_AXIS), check_vma=False)
    return f(state, local, shared)


def _static_config(config: StageConfig) -> StageConfig:
    """``config`` as the compiled step sees it: the guidance scale, which the step reads from ``_Local``, fixed."""
    return dataclasses.replace(config, guidance_scale=1.0)


@partial(jax.jit, static_argnames=("kind",))
def _deltas(params, r0, system, region, *, kind):
    return jax.vmap(lambda r, r_0: delta_vertices(system, kind, r - r_0, region=region))(params, r0)


# --- set-up, placement and the host loop ---------------------------------------------------------------------------


def prompt_keys(key, n: int) -> Int[Array, "n 2"]:
    """(n, 2) per-prompt keys ``fold_in(key, i)`` (prompt i's key does not depend on how many prompts run)."""
    key = _raw_key(key)
    return jnp.stack([jax.random.fold_in(key, i) for i in range(n)])


def _raw_key(key) -> Array:
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return key.astype(jnp.uint32)


def _keys_for(key, P: int) -> Array:
    key = _raw_key(key)
    if key.shape == (2,):
        return prompt_keys(key, P)
    if key.shape == (P, 2):
        return key
    raise ValueError(f"key must be one PRNG key (2,) or one per prompt ({P}, 2), got shape {key.shape}")


def _resolution(config: StageConfig, priors: Priors) -> int:
    if config.resolution is not None:
        return config.resolution
    if config.guidance == "clip":
        if priors.clip is None:
            raise ValueError("the CLIP loss needs Priors.clip")
        return int(priors.clip.config.vision.image_size)
    if priors.unet is None or priors.schedule is None:
        raise ValueError("SDS guidance needs Priors.unet and Priors.schedule")
    return int(priors.resolution)


def _check_embeddings(config: StageConfig, emb: PromptEmbeddings) -> None:
    need = ("clip_text", "clip_base") if config.guidance == "clip" else ("cond", "uncond", "reference")
    missing = [n for n in need if getattr(emb, n) is None]
    if missing:
        raise ValueError(f"PromptEmbeddings lack {missing} for guidance={config.guidance!r}; embed the prompts with this stage's RunConfig")


def _initial_representation(system: PoissonSystem, kind: str, V: Array, normals: Array) -> Array:
    if kind == "laplacian":
        return laplacian_coordinates(system, V) / laplacian_mass_scale(system).astype(V.dtype)[:, None]
    return face_jacobians(system, V) + normals[:, :, None] * normals[:, None, :]


@partial(jax.jit, static_argnames=("kind",))
def _initial_representations(system, V_init, normals, *, kind):
    return jax.vmap(lambda V: _initial_representation(system, kind, V, normals))(V_init)


def initial_state(
    mesh: Mesh,
    prompts: PromptEmbeddings,
    *,
    config: StageConfig,
    key,
    init_vertices: Float[np.ndarray, "P V 3"] | None = None,
    system: PoissonSystem | None = None,
) -> StageState:
    """The state a stage starts from (also the template :func:`load_state` fills; a region does not change it)."""
    return _setup(mesh, prompts, config=config, key=key, init_vertices=init_vertices, system=system)[0]


def _region_system(mesh: Mesh, V0: np.ndarray, system: PoissonSystem | None, region: Region | None) -> PoissonSystem:
    """The stage's Poisson system: ``system``, or one built (with the region's fixed vertices); checked against both."""
    if region is not None:
        if not isinstance(region, Region):
            raise ValueError(f"region must be a posealign_jax.geometry.Region (see region_mask), got {type(region).__name__}")
        if np.shape(region.weights) != (mesh.n_vertices,) or np.shape(region.face_mask) != (mesh.n_faces,):
            raise ValueError(f"region is for {np.shape(region.weights)[0]} vertices / {np.shape(region.face_mask)[0]} faces, "
                             f"the mesh has {mesh.n_vertices} / {mesh.n_faces}")
    if system is None:
        return poisson_system(V0, mesh.faces, fixed=None if region is None else region.fixed)
    if region is not None and (system.fixed is None or not np.array_equal(np.asarray(system.fixed), region.fixed)):
        raise ValueError("system was not built with the region's fixed vertices: pass "
                         "poisson_system(V0, F, fixed=region.fixed), or no system")
    return system


def _setup(mesh, prompts, *, config, key, init_vertices, system, region=None):
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh must be a posealign_jax.geometry.Mesh (see load_mesh), got {type(mesh).__name__}")
    if not isinstance(prompts, PromptEmbeddings):
        raise ValueError("prompts must be PromptEmbeddings (see embed_prompts)")
    if not isinstance(config, StageConfig):
        raise ValueError(f"config must be a StageConfig, got {type(config).__name__}")
    _check_embeddings(config, prompts)
    Pn = prompts.n_prompts
    V0 = np.asarray(mesh.vertices, np.float64)
    system = _region_system(mesh, V0, system, region)
    if system.n_vertices != mesh.n_vertices or system.n_faces != mesh.n_faces:
        raise ValueError(f"system is for {system.n_vertices} vertices / {system.n_faces} faces, the mesh has {mesh.n_vertices} / {mesh.n_faces}")
    if init_vertices is None:
        V_init = np.broadcast_to(V0, (Pn, *V0.shape)).copy()
    else:
        V_init = np.asarray(init_vertices, np.float64)
        if V_init.shape != (Pn, *V0.shape):
            raise ValueError(f"init_vertices must have shape {(Pn, *V0.shape)}, got {V_init.shape}")
        if not np.isfinite(V_init).all():
            raise ValueError("init_vertices are not finite")
    F = jnp.asarray(mesh.faces, jnp.int32)
    V0_32 = jnp.asarray(V0, jnp.float32)
    normals = face_normals(V0_32, F)
    r0 = _initial_representations(system, jnp.asarray(V_init, jnp.float32), normals, kind=config.representation)
    optimizer = optax.adam(config.learning_rate)
    params = r0
    opt_state = jax.vmap(optimizer.init)(params)
    state = StageState(
        params=params,
        opt_state=opt_state,
        key=_keys_for(key, Pn),
        step=jnp.zeros((Pn,), jnp.int32),
        history=jnp.full((Pn, config.steps, len(HISTORY_COLUMNS)), jnp.nan, jnp.float32),
        failed_step=jnp.full((Pn,), -1, jnp.int32),
    )
    scale = jnp.full((Pn,), config.guidance_scale, jnp.float32)
    local = _Local(emb=prompts.arrays(), V_init=jnp.asarray(V_init, jnp.float32), r0=r0, guidance_scale=scale)
    return state, local, system, V0_32, F, V_init


def _device_mesh(devices) -> DeviceMesh | None:
    if devices is None:
        return None
    if devices == "all":
        devs = jax.devices()
    elif isinstance(devices, int):
        if not 1 <= devices <= jax.device_count():
            raise ValueError(f"devices={devices}: {jax.device_count()} device(s) are available")
        devs = jax.devices()[:devices]
    else:
        devs = list(devices)
        if not devs:
            raise ValueError("devices: give at least one device")
    return DeviceMesh(np.array(devs), (PROMPT_AXIS,))


def _pad(tree, n: int):
    if n == 0:
        return tree
    return jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], n, axis=0)]), tree)


def _place(tree, dmesh: DeviceMesh):
    """Shard every leaf's leading (prompt) axis over ``dmesh`` (works multi-host: each process holds the full tree)."""
    sharding = NamedSharding(dmesh, P(PROMPT_AXIS))

    def one(a):
        host = np.asarray(jax.device_get(a))
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree_util.tree_map(one, tree)


def _to_host(tree):
    """Fetch a (possibly sharded, possibly multi-host) tree to host numpy arrays.

    Across processes only the leaves spread over other processes' devices are gathered: a leaf this process already
    holds whole (a host array, a fully addressable one) is the global value as it is, where an all-gather would
    concatenate every process's copy.
    """
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        def one(a):
            if isinstance(a, jax.Array) and not a.is_fully_addressable:
                return np.asarray(multihost_utils.process_allgather(a, tiled=True))
            return np.asarray(jax.device_get(a))

        return jax.tree_util.tree_map(one, tree)
    return jax.device_get(tree)


def _capacity_fields(settings: RasterSettings) -> list[str]:
    """The renderer's buffer sizes (fields named ``*_capacity``), whatever the renderer currently has."""
    return [f.name for f in dataclasses.fields(settings) if f.name.endswith("_capacity")]


def _grown(settings: RasterSettings, n_faces: int, resolution: int) -> RasterSettings:
    """Every buffer doubled (a pair capacity of None becomes twice its default)."""
    grown = {}
    for name in _capacity_fields(settings):
        value = getattr(settings, name)
        if value is None and name == "pair_capacity":
            value = settings.pairs(n_faces, (resolution, resolution))
        if value is not None:
            grown[name] = 2 * int(value)
    return dataclasses.replace(settings, **grown)


def _plan(config: StageConfig, V_init: np.ndarray, F: np.ndarray, resolution: int) -> RasterSettings:
    """Buffers that hold every distinct starting mesh seen from ``PLAN_CAMERAS`` cameras of the stage's distribution."""
    cams, _ = sample_cameras(jax.random.PRNGKey(0), PLAN_CAMERAS, config=config.camera)
    plans = [
        plan_capacity(jnp.asarray(V, jnp.float32), jnp.asarray(F), cams, resolution=resolution, headroom=PLAN_HEADROOM)
        for V in {V.tobytes(): V for V in V_init}.values()  # distinct starting meshes only
    ]
    best = {}
    for name in _capacity_fields(plans[0]):
        values = [getattr(p, name) for p in plans if getattr(p, name) is not None]
        if values:
            best[name] = max(values)
    return dataclasses.replace(plans[0], **best)


def run_stage(
    mesh: Mesh,
    priors: Priors,
    prompts: PromptEmbeddings,
    *,
    config: StageConfig,
    key,
    init_vertices: Float[np.ndarray, "P V 3"] | None = None,
    system: PoissonSystem | None = None,
    state: StageState | str | os.PathLike | None = None,
    stop_after: int | None = None,
    checkpoint_every: int = 0,
    on_checkpoint: Callable[[StageState], None] | None = None,
    on_step: Callable[[int, np.ndarray], None] | None = None,
    devices: int | str | Sequence[Any] | None = None,
    region: Region | None = None,
) -> StageResult:
    """Run one stage for all prompts at once (module docstring); :func:`stage1` / :func:`stage2` set its defaults.

    Args:
      mesh: the source (normalised frame). priors: the models. prompts: from :func:`embed_prompts`.
      config: the stage. key: one PRNG key (prompt i gets ``fold_in(key, i)``) or (P, 2) keys.
      init_vertices: (P, V, 3) starting vertices (Stage I's result for Stage II); None = the source.
      system: the source's Poisson system (built when None). state: a state or a saved state's path to resume.
      stop_after: stop once this many steps are done (an interruption; resume later from ``result.state``).
      checkpoint_every / on_checkpoint: call ``on_checkpoint(state)`` every so many steps and at the end.
      on_step: ``on_step(step, total_losses)`` after every step (progress bars).
      devices: shard the prompt axis over devices: None (no sharding), a count, ``"all"`` or a device list.
      region: deform only this :class:`~posealign_jax.geometry.Region` (module docstring); ``system``, when given,
        must be built with its fixed vertices. Vertices outside it keep ``init_vertices``.

    Raises:
      ValueError: bad inputs, a model or embedding the stage needs is missing.
      RenderOverflowError: the renderer's buffers overflowed after ``MAX_OVERFLOW_RETRIES`` enlargements.
    """
    start_state, local, system, V0_32, F, V_init = _setup(
        mesh, prompts, config=config, key=key, init_vertices=init_vertices, system=system, region=region
    )
    if state is not None:
        state = load_state(state, like=start_state) if isinstance(state, (str, os.PathLike)) else _check_like(state, start_state)
    else:
        state = start_state
    resolution = _resolution(config, priors)
    settings = config.raster or _plan(config, V_init, np.asarray(mesh.faces), resolution)
    region = None if region is None else jax.tree_util.tree_map(jnp.asarray, region)  # on the device once, not per step
    shared = _Shared(system=system, V0=V0_32, F=F, priors=priors.for_device(), region=region)
    Pn = prompts.n_prompts
    dmesh = _device_mesh(devices)
    pad = 0 if dmesh is None else (-Pn) % dmesh.size
    run_state, run_local = _pad(state, pad), _pad(local, pad)
    if dmesh is not None:
        run_state, run_local = _place(run_state, dmesh), _place(run_local, dmesh)
    target = config.steps if stop_after is None else min(config.steps, int(stop_after))
    done = int(np.max(np.asarray(state.step), initial=0))
    steps_run, compiles, retries = 0, 0, 0
    t0 = time.perf_counter()
    seen = set()
    # the CFG scale enters the step as data (run_local.guidance_scale): one compilation serves every scale
    step_config = _static_config(config)
    while done < target:
        if settings not in seen:
            seen.add(settings)
            compiles += 1
        new_state, overflow = _step(run_state, run_local, shared, config=step_config, settings=settings, resolution=resolution, mesh=dmesh)
        if bool(np.any(np.asarray(_to_host(overflow)))):
            retries += 1
            if retries > MAX_OVERFLOW_RETRIES:
                raise RenderOverflowError(f"render buffers still overflow after {MAX_OVERFLOW_RETRIES} enlargements ({settings})")
            settings = _grown(settings, mesh.n_faces, resolution)
            continue
        run_state = new_state
        done += 1
        steps_run += 1
        host_failed = np.asarray(_to_host(run_state.failed_step))[:Pn]
        if on_step is not None:
            on_step(done, np.asarray(_to_host(run_state.history))[:Pn, done - 1, 0])
        if checkpoint_every and on_checkpoint is not None and done % checkpoint_every == 0 and done < target:
            on_checkpoint(_unpad(run_state, Pn))
        if np.all(host_failed >= 0):
            break
    wall = time.perf_counter() - t0
    final = _unpad(run_state, Pn)
    if on_checkpoint is not None and steps_run:
        on_checkpoint(final)
    deltas = np.asarray(_deltas(final.params, local.r0, system, region, kind=config.representation), np.float64)
    return StageResult(
        vertices=V_init + deltas, state=final, texts=prompts.texts, config=config, settings=settings,
        steps_run=steps_run, compiles=compiles, wall_time=wall,
    )


def step_inputs(
    mesh: Mesh, priors: Priors, prompts: PromptEmbeddings, *, config: StageConfig, system: PoissonSystem | None = None,
    key=0, region: Region | None = None,
) -> tuple[tuple, dict[str, Any]]:
    """``(args, static)`` of the stage's first step as :func:`run_stage` calls ``_step(*args, **static)`` (the same
    renderer buffers): what :func:`lower_step` lowers, and what a benchmark runs the compiled step on."""
    state, local, system, V0_32, F, V_init = _setup(
        mesh, prompts, config=config, key=jax.random.PRNGKey(key), init_vertices=None, system=system, region=region
    )
    resolution = _resolution(config, priors)
    settings = config.raster or _plan(config, V_init, np.asarray(mesh.faces), resolution)
    shared = _Shared(system=system, V0=V0_32, F=F, priors=priors.for_device(), region=region)
    return (state, local, shared), {"config": _static_config(config), "settings": settings, "resolution": resolution,
                                    "mesh": None}


def lower_step(
    mesh: Mesh, priors: Priors, prompts: PromptEmbeddings, *, config: StageConfig, system: PoissonSystem | None = None,
    key=0, region: Region | None = None,
):
    """The stage's step for these prompts, lowered (``jax.stages.Lowered``) and not run: what :func:`run_stage`
    compiles. ``priors`` may be abstract (``models.abstract_unet`` and friends: ShapeDtypeStruct parameters), so
    that a step's memory and FLOPs can be planned without any weight."""
    args, static = step_inputs(mesh, priors, prompts, config=config, system=system, key=key, region=region)
    return _step.lower(*args, **static)


def _unpad(state: StageState, n: int) -> StageState:
    return jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[:n]), _to_host(state))


# --- checkpoints ------------------------------------------------------------------------------------------------------


def _check_like(state, like) -> StageState:
    leaves, treedef = jax.tree_util.tree_flatten(state)
    ref, ref_def = jax.tree_util.tree_flatten(like)
    if treedef != ref_def:
        raise ValueError(f"state does not match this stage's structure:\n  got      {treedef}\n  expected {ref_def}")
    for i, (a, b) in enumerate(zip(leaves, ref)):
        if tuple(np.shape(a)) != tuple(np.shape(b)) or np.asarray(a).dtype != np.asarray(b).dtype:
            raise ValueError(f"state leaf {i}: shape/dtype {np.shape(a)}/{np.asarray(a).dtype} != expected {np.shape(b)}/{np.asarray(b).dtype}")
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(np.asarray(a)) for a in leaves])


def save_state(path: str | os.PathLike, state: StageState) -> Path:
    """Write a :class:`StageState` as an ``.npz`` of its leaves (written to a temporary file, then renamed)."""
    path = Path(path)
    leaves, treedef = jax.tree_util.tree_flatten(_to_host(state))
    arrays = {f"leaf_{i:03d}": np.asarray(a) for i, a in enumerate(leaves)}
    arrays["structure"] = np.array(str(treedef))
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return path


def load_state(path: str | os.PathLike, *, like: StageState) -> StageState:
    """Read a state written by :func:`save_state` into the structure of ``like`` (e.g. :func:`initial_state`).

    Raises:
      ValueError: no such file, a file that is not a readable checkpoint (e.g. truncated), or another layout.
    """
    import zipfile
    import zlib

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such checkpoint")
    try:
        with np.load(path) as data:
            n = len([k for k in data.files if k.startswith("leaf_")])
            leaves = [data[f"leaf_{i:03d}"] for i in range(n)]
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as err:  # e.g. a truncated file
        raise ValueError(f"{path}: not a readable checkpoint ({err or type(err).__name__})") from None
    ref, treedef = jax.tree_util.tree_flatten(like)
    if len(leaves) != len(ref):
        raise ValueError(f"{path}: {len(leaves)} arrays, this stage's state has {len(ref)}")
    return _check_like(jax.tree_util.tree_unflatten(treedef, leaves), like)


def initialize_distributed(**kwargs) -> None:
    """Join a multi-host run: ``jax.distributed.initialize(**kwargs)`` (call first, on every host).

    After it, ``devices="all"`` shards the prompt axis of ``run_stage`` / ``run`` over every host's devices; each host
    builds the same inputs from the same seed, and results are gathered to every host (tested with two processes on
    one machine: the result equals one process's unsharded run). ``run_job`` writes its folder from the process that
    calls it; a job or a grid across machines is ``run_sweep(..., distributed=True)`` (``sweep --distributed``),
    in which process 0 writes and the others compute.
    """
    jax.distributed.initialize(**kwargs)
