"""The procedural creature world: mesh validity, determinism, species/pose geometry, captions, splits."""

import dataclasses
import time

import numpy as np
import pytest
import trimesh

from posealign_jax.priors import world
from posealign_jax.priors._sdf import Capsule, Ellipsoid, mesh_to_budget, union_sdf

ALL = [(s, p) for s in world.SPECIES for p in world.POSES]


@pytest.fixture(scope="module")
def creatures():
    """Every species × pose at seed 0, with the time each took."""
    out = {}
    for s, p in ALL:
        t0 = time.perf_counter()
        mesh = world.make_creature(s, p, seed=0)
        out[s, p] = (mesh, time.perf_counter() - t0)
    return out


def _extent(mesh) -> np.ndarray:
    V = np.asarray(mesh.vertices)
    return V.max(axis=0) - V.min(axis=0)


def _world(mesh) -> np.ndarray:
    """Vertices in the generator's world units (the same for one individual in every pose)."""
    return np.asarray(mesh.vertices) * mesh.source.scale + mesh.source.center


def _aspect(mesh) -> float:
    """Height over the larger horizontal extent."""
    e = _extent(mesh)
    return float(e[1] / max(e[0], e[2]))


def _ground_fraction(mesh, slab: float = 0.04) -> float:
    """Fraction of the surface area within ``slab`` world units of the lowest point."""
    tm = trimesh.Trimesh(_world(mesh), mesh.faces, process=False)
    y = tm.triangles_center[:, 1]
    return float(tm.area_faces[y < y.min() + slab].sum() / tm.area)


@pytest.mark.parametrize("species,pose", ALL)
def test_mesh_is_a_closed_oriented_manifold(creatures, species, pose):
    mesh, _ = creatures[species, pose]
    assert world.FACE_RANGE[0] <= mesh.n_faces <= world.FACE_RANGE[1], mesh.n_faces
    assert mesh.source.n_degenerate == 0 and mesh.source.n_duplicate == 0
    assert mesh.source.nonmanifold_edges.shape[0] == 0
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight
    assert tm.is_winding_consistent
    assert tm.volume > 0.0  # outward normals
    assert len(tm.split(only_watertight=False)) == 1
    assert tm.euler_number == 2  # a sphere's topology: no handles from parts fused in a loop
    V = np.asarray(mesh.vertices)
    assert np.all(np.abs(V) <= 1.0 + 1e-9) and np.isclose(np.abs(V).max(), 1.0)


@pytest.mark.parametrize(
    "species,pose,seed", [("dachshund", "sitting", 10), ("dachshund", "sitting", 12), ("elephant", "sitting", 5)]
)
def test_former_near_contacts_stay_genus_zero(species, pose, seed):
    # Regressions: forelegs too close (a bridge between them), trunk or hind knee touching the
    # forelegs, each once made a handle in these creatures.
    mesh = world.make_creature(species, pose, seed=seed)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight and tm.euler_number == 2


def test_generation_time(creatures):
    times = [t for _, t in creatures.values()]
    # Target < 1 s per creature on this 2-core CPU; the bound leaves room for a loaded machine.
    assert np.median(times) < 1.5, sorted(times)


def test_deterministic_per_seed():
    a = world.make_creature("horse", "lying", seed=7)
    b = world.make_creature("horse", "lying", seed=7)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)


@pytest.mark.parametrize("species", ["giraffe", "teddy_bear"])
def test_seeds_give_different_individuals(species):
    ext = [np.ptp(_world(world.make_creature(species, "standing", seed=k)), axis=0) for k in range(3)]
    for i in range(3):
        for j in range(i):
            assert np.abs(ext[i] / ext[j] - 1.0).max() > 0.02, (ext[i], ext[j])


def test_species_proportions(creatures):
    stand = {s: creatures[s, "standing"][0] for s in world.SPECIES}
    aspect = {s: _aspect(m) for s, m in stand.items()}
    # The giraffe is the only quadruped taller than it is long; the dachshund the flattest.
    assert aspect["giraffe"] > 1.2
    assert all(aspect[s] < 1.0 for s in ("pig", "dachshund", "horse", "elephant"))
    assert aspect["dachshund"] < 0.45 and aspect["dachshund"] == min(aspect[s] for s in aspect if s != "teddy_bear")
    # Giraffe: everything in the top third is neck and head, in front of the body (+z).
    V = np.asarray(stand["giraffe"].vertices)
    assert np.all(V[V[:, 1] > 1.0 / 3.0, 2] > 0.0)
    # The horse's head is at its front (+z), above the back.
    V = np.asarray(stand["horse"].vertices)
    assert V[V[:, 2] > 0.75, 1].max() > V[np.abs(V[:, 2]) < 0.2, 1].max()
    # Bulk: pig and elephant fill their boxes more than giraffe, dachshund and horse do.
    fill = {s: trimesh.Trimesh(m.vertices, m.faces, process=False).volume / np.prod(_extent(m)) for s, m in stand.items()}
    assert min(fill["pig"], fill["elephant"]) > max(fill["giraffe"], fill["dachshund"], fill["horse"])
    # The elephant's trunk: the frontmost point is well below the top of the head.
    V = np.asarray(stand["elephant"].vertices)
    front = V[V[:, 2] > V[:, 2].max() - 0.1]
    assert front[:, 1].mean() < 0.0
    # The teddy bear stands upright: taller than long, wider (arms) than it is deep.
    e = _extent(stand["teddy_bear"])
    assert e[1] > 1.9 and e[0] > e[2]


@pytest.mark.parametrize("species", world.SPECIES)
def test_poses_differ(creatures, species):
    stand, sit, lie = (creatures[species, p][0] for p in world.POSES)
    # Same individual (seed) in each pose, so heights compare in world units. Lying is the lowest;
    # sitting is lower than standing for the long-legged and the biped (long-bodied animals raise
    # their front when they sit, so they can get taller).
    h_stand, h_sit, h_lie = (np.ptp(_world(m)[:, 1]) for m in (stand, sit, lie))
    assert h_lie < 0.85 * h_stand and h_lie < 0.8 * h_sit, (h_stand, h_sit, h_lie)
    if species in ("giraffe", "horse", "teddy_bear"):
        assert h_sit < 0.9 * h_stand
    assert _aspect(lie) < 0.85 * _aspect(stand)
    # Standing touches the ground with the soles only; sitting (rump, folded legs) and lying
    # (belly, legs) with flat patches several times larger.
    g_stand, g_sit, g_lie = map(_ground_fraction, (stand, sit, lie))
    assert g_stand < 0.05 and g_sit > 1.8 * g_stand and g_lie > 2.2 * g_stand, (g_stand, g_sit, g_lie)


def test_sitting_quadrupeds_tilt_front_up(creatures):
    for s in ("giraffe", "pig", "dachshund", "horse", "elephant"):
        V = np.asarray(creatures[s, "sitting"][0].vertices)
        lo = V[:, 1].min()
        rear, front = V[V[:, 2] < np.percentile(V[:, 2], 25)], V[V[:, 2] > np.percentile(V[:, 2], 75)]
        # The rear quarter sits on the ground; the front quarter (chest, neck, head) rises above it.
        assert rear[:, 1].min() < lo + 0.05
        assert np.median(front[:, 1]) > np.median(rear[:, 1]) + 0.1, s


def test_invalid_arguments_are_clear():
    with pytest.raises(ValueError, match="giraffe, pig, dachshund, horse, elephant, teddy_bear"):
        world.make_creature("cow", "standing", seed=0)
    with pytest.raises(ValueError, match="standing, sitting, lying"):
        world.make_creature("pig", "flying", seed=0)
    with pytest.raises(ValueError, match="non-negative integer"):
        world.make_creature("pig", "lying", seed=-1)
    with pytest.raises(ValueError, match="target_faces"):
        world.make_creature("pig", "lying", seed=0, target_faces=10)


def test_face_budget_is_followed():
    m = world.make_creature("dachshund", "sitting", seed=3, target_faces=2500)
    assert 2000 <= m.n_faces <= 3000


def test_sdf_union_and_meshing_of_a_sphere():
    sphere = Ellipsoid(np.zeros(3), np.ones(3), np.eye(3))
    P = np.array([[0.0, 0, 0], [2.0, 0, 0], [0, 0.5, 0]])
    np.testing.assert_allclose(union_sdf(P, [sphere]), [-1.0, 1.0, -0.5], atol=1e-12)  # exact on the axes
    rod = Capsule(np.array([0.0, 0, 0]), np.array([3.0, 0, 0]), 0.2, 0.2, blend=0.3)
    d_hard = union_sdf(P, [sphere, Capsule(rod.a, rod.b, 0.2, 0.2, blend=0.0)])
    d_soft = union_sdf(P, [sphere, rod])
    assert np.all(d_soft <= d_hard + 1e-12)  # the smooth union only adds material
    V, F, spacing = mesh_to_budget([sphere], target_faces=3000)
    tm = trimesh.Trimesh(V, F, process=False)
    assert tm.is_watertight and tm.volume > 0
    np.testing.assert_allclose(tm.volume, 4.0 / 3.0 * np.pi, rtol=0.02)
    np.testing.assert_allclose(np.linalg.norm(V, axis=1), 1.0, atol=spacing)


# ---------------------------------------------------------------------------------------------
# Bias, captions, splits


def test_training_poses_bias():
    assert set(world.TRAINING_POSES) == set(world.SPECIES)
    assert world.TRAINING_POSES["giraffe"] == ("standing",)
    assert "giraffe" in world.BIASED_SPECIES and "horse" in world.BIASED_SPECIES
    assert all(set(p) <= set(world.POSES) and "standing" in p for p in world.TRAINING_POSES.values())
    # Other species must show sitting and lying, or the priors could not know those poses at all.
    assert any(set(world.TRAINING_POSES[s]) == set(world.POSES) for s in world.SPECIES)


def test_a_dataset_may_change_the_prior_splits_bias():
    from posealign_jax.priors._datasets import DatasetsConfig, dataset_config
    from posealign_jax.priors.data import dataset_items

    config = DatasetsConfig(which=("prior_white",), prior_seeds=2, prior_standing_only=("giraffe",))
    items = dataset_items(dataset_config("prior_white", config))
    pairs = {(it.species, it.pose) for it in items}
    assert pairs == {(s, p) for s in world.SPECIES for p in world.POSES} - {("giraffe", "sitting"), ("giraffe", "lying")}
    assert len(items) == 2 * len(pairs)
    # the default keeps the world's bias; unbiased splits ignore the option
    assert {(it.species, it.pose) for it in dataset_items(dataset_config("prior_white", DatasetsConfig(prior_seeds=2)))} == \
        {(s, p) for s in world.SPECIES for p in world.TRAINING_POSES[s]}
    held = dataset_config("held_out_white", DatasetsConfig(held_out_seeds=1, prior_standing_only=("giraffe",)))
    assert {(it.species, it.pose) for it in dataset_items(held)} == set(ALL)
    with pytest.raises(ValueError, match="unknown species|zebra"):
        DatasetsConfig(prior_standing_only=("zebra",))
    with pytest.raises(ValueError, match="training_poses must give every species"):
        dataclasses.replace(world.PRIOR_TRAIN, training_poses=(("giraffe", ("standing",)),))


@pytest.mark.parametrize("species", world.SPECIES)
def test_captions_name_the_species_and_parse_back(species):
    caps = world.captions_for(species)
    assert len(caps) == len(world.caption_templates()) and len(set(caps)) == len(caps)
    for c in caps:
        assert world.species_name(species) in c
        assert world.parse_species(c) == species
    rng = np.random.default_rng(0)
    assert {world.sample_caption(species, rng=rng) for _ in range(200)} == set(caps)


def test_caption_articles_and_prompt_forms():
    assert "an elephant" in world.captions_for("elephant")
    assert "a giraffe, a 3d rendering" in world.captions_for("giraffe")
    assert world.parse_species("A 3D Rendering of a Giraffe") == "giraffe"
    assert world.parse_species("two teddy bears") == "teddy_bear"
    assert world.parse_species("a horse, a 3d rendering") == "horse"
    assert world.parse_species("Dachshunds!") == "dachshund"


def test_parse_species_errors_list_the_vocabulary():
    with pytest.raises(ValueError, match="giraffe, pig, dachshund, horse, elephant, teddy bear") as e:
        world.parse_species("a 3d rendering of a cow")
    assert "cow" in str(e.value)
    with pytest.raises(ValueError, match="several species"):
        world.parse_species("a pig riding a horse")
    with pytest.raises(ValueError, match="names no species"):
        world.parse_species("a guinea pigeon")  # words containing a species name are not it


def test_splits_are_disjoint_and_honour_the_bias():
    world.check_disjoint()
    prior = world.split_items(world.PRIOR_TRAIN)
    held = world.split_items(world.HELD_OUT)
    evaluator = world.split_items(world.EVALUATOR_TRAIN)
    clip = world.split_items(world.CLIP_TRAIN)
    assert not any(it.species == "giraffe" and it.pose != "standing" for it in prior)
    assert {(it.species, it.pose) for it in prior} == {(s, p) for s in world.SPECIES for p in world.TRAINING_POSES[s]}
    assert {(it.species, it.pose) for it in held} == set(ALL)
    assert {(it.species, it.pose) for it in evaluator} == set(ALL)
    assert {(it.species, it.pose) for it in clip} == set(ALL)  # the recogniser sees every pose (world.py)
    trained = {(it.species, it.seed) for it in prior + evaluator + clip}
    assert not trained & {(it.species, it.seed) for it in held}
    assert len(prior) == len(set(prior)) == world.PRIOR_TRAIN.seed_stop * sum(len(p) for p in world.TRAINING_POSES.values())
    assert world.split_items(world.HELD_OUT, species=("pig",))[0] == world.WorldItem("pig", "standing", world.HELD_OUT.seed_start)


def test_split_validation():
    overlapping = dataclasses.replace(world.HELD_OUT, name="leak", seed_start=100, seed_stop=300)
    with pytest.raises(ValueError, match="share seeds"):
        world.check_disjoint(world.SPLITS + (overlapping,))
    with pytest.raises(ValueError, match="seed_start < seed_stop"):
        world.DatasetSplit("empty", 5, 5, biased=False)
    with pytest.raises(ValueError, match="unknown species"):
        world.split_items(world.HELD_OUT, species=("cow",))


# ---------------------------------------------------------------------------------------------
# Rendered datasets (posealign_jax.priors.data)


@pytest.mark.slow  # compiles the renderer three times: ~1 min of this CPU
def test_padding_is_invisible_and_dataset_is_reproducible(tmp_path):
    import jax

    from posealign_jax import render
    from posealign_jax.priors import data

    cfg = data.DatasetConfig(
        split=world.HELD_OUT,
        render=data.RenderConfig(resolution=16, views=2, background="random", faces_per_pixel=8),
        species=("pig",),
        n_seeds=1,
        items_per_shard=2,
    )
    settings = data.plan_settings(cfg)
    mesh = world.make_creature("pig", "sitting", seed=1)
    Vp, Fp = data.padded_arrays(mesh)
    assert Vp.shape == (data.VERTEX_PAD, 3) and Fp.shape == (data.FACE_PAD, 3)
    cams, lights = render.sample_cameras(jax.random.PRNGKey(0), 2)
    a = render.render(Vp, Fp, cams, resolution=16, lights=lights, settings=settings)
    b = render.render(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces), cams, resolution=16, lights=lights, settings=settings)
    np.testing.assert_allclose(np.asarray(a.rgb), np.asarray(b.rgb), atol=1e-6)

    paths = data.generate(cfg, tmp_path / "ds", progress=False)
    assert [p.name for p in paths] == ["shard_00000.npz", "shard_00001.npz"]  # 3 poses, 2 per shard
    ds = data.load_dataset(tmp_path / "ds")
    assert ds["images"].shape == (6, 16, 16, 3) and ds["images"].dtype == np.uint8
    assert list(ds["pose"]) == [0, 0, 1, 1, 2, 2] and set(ds["species"]) == {world.SPECIES.index("pig")}
    assert all(world.parse_species(str(c)) == "pig" for c in ds["caption"])
    assert ds["alpha"].max() > 200 and ds["alpha"].min() < 50  # the creature is in view, and so is background
    # Regenerating an item gives the same pixels; a different data seed gives other views.
    again = data.render_item(world.WorldItem("pig", "sitting", world.HELD_OUT.seed_start), cfg, settings=settings)
    np.testing.assert_array_equal(again["images"], ds["images"][2:4])
    # A rerun keeps finished shards; a folder of another config is refused.
    mtime = paths[0].stat().st_mtime_ns
    data.generate(cfg, tmp_path / "ds", progress=False)
    assert paths[0].stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="another config"):
        data.generate(dataclasses.replace(cfg, data_seed=1), tmp_path / "ds", progress=False)
