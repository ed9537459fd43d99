"""The procedural creature world of the tiny priors: creatures, captions, and dataset splits.

Creatures are smooth unions (polynomial smooth minimum of signed distances) of ellipsoids and
tapered capsules — torso, legs, neck, head, ears, snout or trunk, tail — posed by placing their
joints, evaluated on a grid in numpy and meshed by marching cubes (scikit-image) into a single
watertight, manifold, outward-oriented surface.

Conventions of :func:`make_creature`'s mesh (after ``mesh_from_arrays(..., normalize=True)``):
y is up and the creature stands (sits, lies) on the ground at the mesh's lowest y, i.e. its feet
point along −y; it faces +z (head/snout/trunk towards +z, tail towards −z); x is left-right, the
creature mirror-symmetric in x. The mesh is centred on its bounding-box centre and scaled so the
largest extent spans [−1, 1].

Randomness: the proportions of an individual depend only on ``(species, seed)`` and the small pose
variations on ``(species, pose, seed)``, so one seed is the same individual in every pose.

Example::

    from posealign_jax.priors import world
    mesh = world.make_creature("giraffe", "standing", seed=0)   # Mesh, ~5k faces
    world.parse_species("a 3d rendering of a giraffe")          # "giraffe"
    items = world.split_items(world.PRIOR_TRAIN)                 # (species, pose, seed) items
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from types import MappingProxyType

import numpy as np

from ..geometry import Mesh, mesh_from_arrays
from . import _anatomy
from ._sdf import mesh_to_budget

SPECIES: tuple[str, ...] = ("giraffe", "pig", "dachshund", "horse", "elephant", "teddy_bear")
POSES: tuple[str, ...] = ("standing", "sitting", "lying")

# The deliberate "visual prior bias": the poses each species has in the priors' training data.
# Giraffes and horses appear only standing (as they mostly do in photos); the others in every pose,
# so that the priors still learn what sitting and lying look like. `make_creature` builds every
# species × pose regardless (the demo and the evaluation need them).
TRAINING_POSES: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "giraffe": ("standing",),
        "pig": POSES,
        "dachshund": POSES,
        "horse": ("standing",),
        "elephant": POSES,
        "teddy_bear": POSES,
    }
)
BIASED_SPECIES: tuple[str, ...] = tuple(s for s in SPECIES if TRAINING_POSES[s] != POSES)

DEFAULT_FACES = 5000
FACE_RANGE = (2000, 8000)


def _check_species(species: str) -> str:
    if species not in SPECIES:
        raise ValueError(f"unknown species {species!r}; the tiny world knows {', '.join(SPECIES)}")
    return species


def _check_pose(pose: str) -> str:
    if pose not in POSES:
        raise ValueError(f"unknown pose {pose!r}; use one of {', '.join(POSES)}")
    return pose


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def creature_primitives(species: str, pose: str, *, seed: int) -> list:
    """The posed SDF primitives of one creature (world frame before normalisation: ground y = 0)."""
    _check_species(species)
    _check_pose(pose)
    seed = _check_seed(seed)
    s_idx, p_idx = SPECIES.index(species), POSES.index(pose)
    spec = _anatomy.jittered(_anatomy.SPECIES_SPECS[species], np.random.default_rng([s_idx, seed]))
    pose_rng = np.random.default_rng([s_idx, seed, 1 + p_idx])
    if isinstance(spec, _anatomy.Biped):
        return _anatomy.biped(spec, pose, pose_rng)
    return _anatomy.quadruped(spec, pose, pose_rng)


def make_creature(species: str, pose: str, *, seed: int, target_faces: int = DEFAULT_FACES) -> Mesh:
    """A watertight, manifold, outward-oriented creature mesh (about ``target_faces`` triangles).

    Args:
      species: one of :data:`SPECIES`.
      pose: one of :data:`POSES` (any species in any pose, whatever :data:`TRAINING_POSES` says).
      seed: non-negative integer; the individual's proportions depend on ``(species, seed)``, small
        pose variations on ``(species, pose, seed)``. Same arguments, same mesh, bit for bit.
      target_faces: face budget; the grid spacing is chosen to land near it (within ~15%).

    Returns:
      A :class:`~posealign_jax.geometry.Mesh`: (V, 3) vertices normalised into [-1, 1]³ (y up, feet
      along −y, facing +z), (F, 3) counter-clockwise faces seen from outside, one connected component.

    Raises:
      ValueError: unknown species or pose (the message lists the known ones), a bad seed, or a
        ``target_faces`` outside [500, 50000].
    """
    if not 500 <= target_faces <= 50_000:
        raise ValueError(f"target_faces must be in [500, 50000], got {target_faces}")
    prims = creature_primitives(species, pose, seed=seed)
    V, F, _ = mesh_to_budget(prims, target_faces=target_faces, ground=0.0)
    return mesh_from_arrays(V, F, normalize=True, name=f"{species}/{pose}/seed{int(seed)}")


# ---------------------------------------------------------------------------------------------
# Captions


def species_name(species: str) -> str:
    """The species as it is written in prompts ("teddy_bear" → "teddy bear")."""
    return _check_species(species).replace("_", " ")


def _with_article(name: str) -> str:
    return ("an " if name[0] in "aeiou" else "a ") + name


# `{a_name}` is the name with its article ("a giraffe", "an elephant"), `{name}` the bare name.
CAPTION_TEMPLATES: tuple[str, ...] = (
    "{a_name}",
    "a 3d rendering of {a_name}",
    "a photo of {a_name}",
    "{a_name}, a 3d rendering",
    "a render of {a_name}",
    "a 3d model of {a_name}",
    "a grey {name}",
    "a sculpture of {a_name}",
    "a picture of {a_name}",
    "a clay model of {a_name}",
    "a toy {name}",
    "a rendering of {a_name} on a white background",
)


def caption_templates() -> tuple[str, ...]:
    """The caption templates (``{a_name}``: name with article, ``{name}``: bare name)."""
    return CAPTION_TEMPLATES


def captions_for(species: str) -> tuple[str, ...]:
    """Every template caption naming ``species``, in template order."""
    name = species_name(species)
    return tuple(t.format(name=name, a_name=_with_article(name)) for t in CAPTION_TEMPLATES)


def sample_caption(species: str, *, rng: np.random.Generator) -> str:
    """One caption for ``species``, its template drawn uniformly by ``rng``."""
    captions = captions_for(species)
    return captions[int(rng.integers(len(captions)))]


# Words that name each species in a prompt (matched as whole words, case-insensitive, plural ok).
_SPECIES_WORDS: dict[str, tuple[str, ...]] = {
    "giraffe": ("giraffe",),
    "pig": ("pig", "piglet"),
    "dachshund": ("dachshund",),
    "horse": ("horse",),
    "elephant": ("elephant",),
    "teddy_bear": ("teddy bear", "teddy-bear", "teddy_bear", "teddybear", "teddy"),
}
_SPECIES_RE = {
    s: re.compile(r"\b(?:" + "|".join(re.escape(w) + "(?:e?s)?" for w in words) + r")\b")
    for s, words in _SPECIES_WORDS.items()
}


def parse_species(prompt: str) -> str:
    """The species a prompt names ("a 3d rendering of a giraffe" → "giraffe").

    Raises:
      ValueError: the prompt names none of :data:`SPECIES`, or several; the message lists them.
    """
    if not isinstance(prompt, str):
        raise ValueError(f"prompt must be a string, got {type(prompt).__name__}")
    text = prompt.lower()
    found = [s for s in SPECIES if _SPECIES_RE[s].search(text)]
    known = ", ".join(species_name(s) for s in SPECIES)
    if not found:
        raise ValueError(f"prompt {prompt!r} names no species the tiny priors know; they know: {known}")
    if len(found) > 1:
        raise ValueError(
            f"prompt {prompt!r} names several species ({', '.join(species_name(s) for s in found)}); "
            f"name exactly one of: {known}"
        )
    return found[0]


# ---------------------------------------------------------------------------------------------
# Dataset splits


@dataclasses.dataclass(frozen=True)
class WorldItem:
    """One creature of a dataset: species, pose and seed (the individual)."""

    species: str
    pose: str
    seed: int


@dataclasses.dataclass(frozen=True)
class DatasetSplit:
    """A set of creatures: seeds ``[seed_start, seed_stop)`` of every species, in some poses.

    Attributes:
      name: the split's name.
      seed_start, seed_stop: the individuals (seeds) of the split, per species.
      biased: True: each species only in its training poses; False: every pose.
      training_poses: the poses of a biased split as ``((species, poses), ...)`` for every species; None:
        :data:`TRAINING_POSES`. (A dataset may change the bias; the bundle's MANIFEST records what its prior saw.)
    """

    name: str
    seed_start: int
    seed_stop: int
    biased: bool
    training_poses: tuple[tuple[str, tuple[str, ...]], ...] | None = None

    def __post_init__(self):
        if not 0 <= self.seed_start < self.seed_stop:
            raise ValueError(f"split {self.name!r}: need 0 <= seed_start < seed_stop, got [{self.seed_start}, {self.seed_stop})")
        if self.training_poses is not None:
            poses = dict(self.training_poses)
            if sorted(poses) != sorted(SPECIES) or any(not p or not set(p) <= set(POSES) for p in poses.values()):
                raise ValueError(f"split {self.name!r}: training_poses must give every species of {SPECIES} a non-empty "
                                 f"subset of {POSES}, got {self.training_poses!r}")

    @property
    def seeds(self) -> range:
        return range(self.seed_start, self.seed_stop)

    def poses_of(self, species: str) -> tuple[str, ...]:
        """The poses ``species`` appears in within this split."""
        if not self.biased:
            return POSES
        table = TRAINING_POSES if self.training_poses is None else dict(self.training_poses)
        return tuple(table[_check_species(species)])


# The tiny IF — the generative prior whose pose bias attention sharing must overcome — trains on
# PRIOR_TRAIN, with the bias. The tiny CLIP, a recogniser (Stage I's loss and the CLIP score), trains on
# its own individuals in every pose (CLIP_TRAIN): a photo-trained CLIP names a sitting giraffe a giraffe
# even though generators rarely draw one, and a CLIP that cannot would push Stage I toward the
# prior's pose. The CLIP trained on the biased PRIOR_TRAIN is measured in experiments/RESULTS.md. The
# evaluator — which must judge every pose of every species — trains on its own individuals, unbiased.
# HELD_OUT individuals are never trained on by anything; metrics are reported on them, in every species × pose.
PRIOR_TRAIN = DatasetSplit("prior_train", 0, 256, biased=True)
EVALUATOR_TRAIN = DatasetSplit("evaluator_train", 100_000, 100_128, biased=False)
CLIP_TRAIN = DatasetSplit("clip_train", 200_000, 200_256, biased=False)
HELD_OUT = DatasetSplit("held_out", 900_000, 900_032, biased=False)
SPLITS: tuple[DatasetSplit, ...] = (PRIOR_TRAIN, EVALUATOR_TRAIN, CLIP_TRAIN, HELD_OUT)


def check_disjoint(splits: tuple[DatasetSplit, ...] = SPLITS) -> None:
    """Raise ValueError if two splits share a seed (i.e. an individual of some species)."""
    ordered = sorted(splits, key=lambda s: s.seed_start)
    for a, b in zip(ordered, ordered[1:]):
        if b.seed_start < a.seed_stop:
            raise ValueError(
                f"splits {a.name!r} [{a.seed_start}, {a.seed_stop}) and {b.name!r} "
                f"[{b.seed_start}, {b.seed_stop}) share seeds"
            )


def split_items(split: DatasetSplit, *, species: tuple[str, ...] = SPECIES) -> tuple[WorldItem, ...]:
    """Every (species, pose, seed) of a split, ordered by species, then pose, then seed."""
    return tuple(
        WorldItem(s, p, seed) for s in map(_check_species, species) for p in split.poses_of(s) for seed in split.seeds
    )
