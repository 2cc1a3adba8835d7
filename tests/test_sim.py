"""The pybullet pile environment on the real scene (small object counts to stay fast)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nfd_taichi import Grid, metrics
from nfd_taichi.fields.costs import goal_distance_pixels
from nfd_taichi.sim.env import EnvConfig, PileEnv

CUBE = 0.01


def flat_states(xy, yaw=None, z: float = CUBE / 2) -> np.ndarray:
    """``[K, 7]`` object states resting flat on the table at the given centres."""
    xy = np.asarray(xy, dtype=np.float64)
    yaw = np.zeros(len(xy)) if yaw is None else np.asarray(yaw, dtype=np.float64)
    q = np.stack([0 * yaw, 0 * yaw, np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
    return np.concatenate([xy, np.full((len(xy), 1), z), q], axis=1)


def straight(x0: float, x1: float, y: float = 0.0, spacing: float = 0.015) -> np.ndarray:
    xs = np.arange(x0, x1 + 1e-9, spacing)
    return np.stack([xs, np.full_like(xs, y), np.zeros_like(xs)], axis=1)


@pytest.fixture(scope="module")
def env():
    e = PileEnv(EnvConfig(num_objects=3))
    yield e
    e.close()


def test_render_axes_match_grid_convention(env):
    # an asymmetric pair of markers: rows must follow world x, columns world y
    pts = [(0.40, 0.10), (0.62, -0.05)]
    obs, _ = env.reset(options={"object_states": flat_states(pts + [(0.55, 0.15)])})
    grid = env.grid
    for x, y in pts:
        i, j = (int(v) for v in grid.world_to_pixel(np.array([x, y])))
        window = obs[i - 2 : i + 3, j - 2 : j + 3]
        assert window.sum() == pytest.approx(CUBE**2 / grid.resolution**2, rel=0.25)
        # the transposed position holds nothing
        ti, tj = (int(v) for v in grid.world_to_pixel(np.array([0.5 + y, x - 0.5])))
        assert obs[ti - 1 : ti + 2, tj - 1 : tj + 2].sum() == 0


def test_mass_matches_cube_footprint():
    rng = np.random.default_rng(0)
    gx, gy = np.meshgrid(np.linspace(0.36, 0.64, 5), np.linspace(-0.12, 0.12, 4), indexing="ij")
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.uniform(-0.004, 0.004, (20, 2))
    e = PileEnv(EnvConfig(num_objects=20))
    obs, _ = e.reset(options={"object_states": flat_states(xy, rng.uniform(-np.pi, np.pi, 20))})
    e.close()
    mass = obs.sum() * e.grid.resolution**2
    assert mass == pytest.approx(20 * CUBE**2, rel=0.03)
    assert obs.dtype == np.float32 and obs.min() >= 0 and obs.max() <= 1


def test_mass_matches_disk_footprint():
    e = PileEnv(EnvConfig(objects="disk", num_objects=1, pile_spread=0.0))
    r = e.config.object_size / 2
    excess = []
    for seed in range(6):
        obs, info = e.reset(seed=seed)
        excess.append(obs.sum() * e.grid.resolution**2 / (math.pi * r**2) - 1)
        # the disk settled where it was dropped and lies flat
        assert np.hypot(*(info["object_poses"][0, :2] - np.array([0.5, 0.0]))) < 0.002
    e.close()
    # pybullet renders a cylinder visual as a polygon grown by ~1 mm (boxes are exact): the 8 cm
    # disk covers 2.6 % too much at 16x supersampling, 2.0..2.9 % at the default 4x (measured)
    assert 0.015 < min(excess) and max(excess) < 0.035
    assert np.mean(excess) == pytest.approx(0.025, abs=0.005)


def test_settled_pile_observation(env):
    e = PileEnv(EnvConfig(num_objects=12, pile_spread=0.03))
    obs, info = e.reset(seed=3)
    e.close()
    assert info["object_poses"].shape == (12, 3)
    # stacked cubes hide each other from above, so at most the footprint, and most of it
    frac = obs.sum() * e.grid.resolution**2 / (12 * CUBE**2)
    assert 0.7 < frac < 1.03


def test_straight_push_moves_cubes_in_path_only(env):
    start = flat_states([(0.45, 0.0), (0.47, 0.012), (0.50, 0.12)])
    obs0, info0 = env.reset(options={"object_states": start})
    w = straight(0.39, 0.60)
    obs, _, _, _, info = env.step(w)
    before, after = info0["object_poses"], info["object_poses"]
    moved = np.hypot(*(after[:, :2] - before[:, :2]).T)
    assert after[0, 0] > 0.57 and after[1, 0] > 0.57  # pushed along +x ahead of the blade
    assert moved[2] < 5e-4  # the far cube did not move
    assert not info["blocked"]
    np.testing.assert_allclose(info["reached"][:, :2], w[:, :2], atol=3e-4)
    assert info["fields"].shape == (len(w), 64, 64)
    # fields[0] is observed after lowering the blade: restored cubes may settle by a hair
    assert np.abs(info["fields"][0] - obs0).sum() < 0.5
    # the field around the far cube is unchanged, the mass moved to larger x
    i, j = (int(v) for v in env.grid.world_to_pixel(np.array([0.50, 0.12])))
    np.testing.assert_array_equal(
        obs[i - 3 : i + 4, j - 3 : j + 4], obs0[i - 3 : i + 4, j - 3 : j + 4]
    )
    X = env.grid.pixel_centers()[0].numpy()
    assert (obs * X).sum() / obs.sum() > (obs0 * X).sum() / obs0.sum() + 0.03
    assert info["waypoint_object_poses"].shape == (len(w), 3, 3)


def test_obstacle_stops_pusher():
    cfg = EnvConfig(
        num_objects=1,
        obstacles=[{"shape": "box", "center": (0.52, 0.0), "half_size": (0.01, 0.05)}],
    )
    e = PileEnv(cfg)
    _, info0 = e.reset(options={"object_states": flat_states([(0.45, 0.15)])})
    assert info0["obstacle_mask"].sum() > 0
    i, j = (int(v) for v in e.grid.world_to_pixel(np.array([0.52, 0.0])))
    assert info0["obstacle_mask"][i, j] and not info0["obstacle_mask"][i + 5, j]
    w = straight(0.40, 0.62)
    _, _, _, _, info = e.step(w)
    e.close()
    assert info["blocked"]
    # the blade's front face (x + thickness/2) stopped at the obstacle's face (0.51)
    assert info["reached"][-1, 0] == pytest.approx(0.51 - 0.005, abs=0.004)
    assert np.all(np.diff(info["reached"][:, 0]) >= -1e-4)


def test_cylinder_obstacle_mask_and_block():
    cfg = EnvConfig(
        num_objects=1, obstacles=[{"shape": "cylinder", "center": (0.5, 0.0), "radius": 0.03}]
    )
    e = PileEnv(cfg)
    _, info0 = e.reset(options={"object_states": flat_states([(0.45, 0.15)])})
    ref = Grid().disk_mask((0.5, 0.0), 0.03).numpy()
    np.testing.assert_array_equal(info0["obstacle_mask"], ref)
    _, _, _, _, info = e.step(straight(0.40, 0.60))
    e.close()
    assert info["blocked"] and info["reached"][-1, 0] < 0.47 - 0.005 + 0.004


def test_same_seed_same_observation():
    cfg = EnvConfig(num_objects=10, pile_spread=0.03)
    a, b = PileEnv(cfg), PileEnv(cfg)
    oa, _ = a.reset(seed=7)
    b.reset(seed=1)  # a different episode first: the rebuild must not carry state over
    ob, _ = b.reset(seed=7)
    np.testing.assert_array_equal(oa, ob)
    w = straight(0.40, 0.58, y=0.005)
    ra, rb = a.step(w), b.step(w)
    np.testing.assert_array_equal(ra[4]["fields"], rb[4]["fields"])
    np.testing.assert_array_equal(ra[4]["object_states"], rb[4]["object_states"])
    oc, _ = a.reset(seed=8)
    assert not np.array_equal(oa, oc)
    a.close()
    b.close()


def test_goal_metrics_against_references(env):
    goal = {"center": (0.60, 0.10), "half_size": (0.06, 0.06)}
    states = flat_states([(0.59, 0.11), (0.45, -0.1), (0.62, 0.05)])
    obs, info = env.reset(options={"object_states": states, "goals": [goal]})
    assert info["success"] == pytest.approx(2 / 3)
    from scipy.ndimage import distance_transform_edt

    mask = Grid().box_mask(goal["center"], goal["half_size"]).numpy()
    np.testing.assert_array_equal(info["goal_mask"], mask)
    assert info["goal_masks"].shape == (1, 64, 64)
    ref_cost = float((distance_transform_edt(~mask) * obs).sum())
    assert info["cost"] == pytest.approx(ref_cost, rel=1e-5)
    assert info["normalized_cost"] == pytest.approx(1.0)
    _, reward, _, _, info2 = env.step(straight(0.40, 0.52, y=-0.1))
    assert info2["normalized_cost"] == pytest.approx(info2["cost"] / ref_cost)
    assert reward == pytest.approx(ref_cost - info2["cost"])


def test_goal_metric_helpers():
    goals = [{"center": (0.0, 0.0), "half_size": (0.1, 0.1)}]
    xy = np.array([[0.05, 0.0], [0.2, 0.0], [-0.1, 0.1]])
    np.testing.assert_array_equal(metrics.objects_in_goals(xy, goals), [True, False, True])
    assert metrics.success("gather", xy, goals, Grid()) == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="needs goal zones"):
        metrics.success("gather", xy, [], Grid())
    with pytest.raises(ValueError, match="empty"):
        goal_distance_pixels(np.zeros((64, 64), bool), Grid())


@pytest.mark.parametrize(
    "waypoints, message",
    [
        (np.zeros((0, 3)), "empty"),
        (np.array([[0.5, 0.0, np.nan], [0.51, 0.0, 0.0]]), "NaN"),
        (np.array([[0.5, 0.0, 0.0], [0.75, 0.0, 0.0]]), "outside the workspace"),
        (np.array([[0.5, 0.0], [0.51, 0.0]]), "shape"),
    ],
)
def test_bad_waypoints_raise(env, waypoints, message):
    env.reset(options={"object_states": flat_states([(0.4, 0.1), (0.4, 0.0), (0.4, -0.1)])})
    with pytest.raises(ValueError, match=message):
        env.step(waypoints)


def test_torch_waypoints_give_the_same_push_as_numpy(env):
    import torch

    start = {"object_states": flat_states([(0.45, 0.0), (0.47, 0.012), (0.50, 0.12)])}
    w = straight(0.39, 0.56, y=0.004)
    results = []
    for waypoints in (w, torch.tensor(w), torch.tensor(w, requires_grad=True)):
        env.reset(options=start)
        results.append(env.step(waypoints))
    obs, _, _, truncated, info = results[0]
    assert info["reached"].shape == (len(w), 3) and not truncated
    assert np.hypot(*(info["object_poses"][0, :2] - [0.45, 0.0])) > 0.05  # a real push
    for other in results[1:]:
        np.testing.assert_array_equal(other[0], obs)
        for key in ("fields", "reached", "object_states", "waypoint_object_poses"):
            np.testing.assert_array_equal(other[4][key], info[key], err_msg=key)


@pytest.mark.parametrize(
    "kwargs",
    [{"objects": "spheres"}, {"num_objects": 0}, {"pusher_length": -0.05}, {"mass": float("nan")}],
)
def test_bad_config_raises(kwargs):
    with pytest.raises(ValueError):
        EnvConfig(**kwargs)


def test_bad_reset_options_raise(env):
    with pytest.raises(ValueError, match="object_states"):
        env.reset(options={"object_states": np.zeros((3, 6))})
    with pytest.raises(ValueError, match="goal"):
        env.reset(options={"goals": [{"center": (0.5, 0.0)}]})


def test_windowed_render_equals_full_render():
    e = PileEnv(EnvConfig(num_objects=15, pile_spread=0.05, pile_center=(0.42, 0.08)))
    obs, _ = e.reset(seed=2)
    full = e.camera.density(e.client, e.bodies.objects)  # whole square, no window
    e.close()
    np.testing.assert_array_equal(obs, full)
    assert obs.sum() > 0


def test_octahedra_mass_matches_rendered_silhouettes():
    from scipy.spatial import ConvexHull
    from scipy.spatial.transform import Rotation

    from nfd_taichi.sim.bodies import octahedron_vertices

    size = 0.02  # large enough that pixel quantisation stays well under the tolerance
    rng = np.random.default_rng(1)
    gx, gy = np.meshgrid(np.linspace(0.38, 0.62, 4), np.linspace(-0.1, 0.1, 3), indexing="ij")
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.uniform(-0.005, 0.005, (12, 2))
    e = PileEnv(EnvConfig(objects="octahedra", num_objects=12, object_size=size))
    states = flat_states(xy, rng.uniform(-np.pi, np.pi, 12), z=size / 2 + 0.002)
    e.reset(options={"object_states": states})
    for _ in range(240):  # let them tip onto a face
        e._physics_step()
    obs, st = e.observe(), e.object_states()
    e.close()
    verts = np.asarray(octahedron_vertices(size))
    area = sum(ConvexHull(Rotation.from_quat(q).apply(verts)[:, :2]).volume for q in st[:, 3:])
    assert obs.sum() * e.grid.resolution**2 == pytest.approx(area, rel=0.03)
    assert np.all(st[:, 2] > 0)


def test_far_scenes_put_the_pile_at_least_the_far_distance_from_the_goal():
    from nfd_taichi.evaluation.rollout import DEFAULT_SETTINGS, SETTINGS, RolloutConfig
    from nfd_taichi.scene import FAR_FRACTION, sample_scene

    grid = Grid()
    far = FAR_FRACTION * grid.size
    dists = []
    for seed in range(20):
        scene = sample_scene("gather", np.random.default_rng(seed), grid, min_goal_distance=far)
        pile, goal = np.array(scene["pile_center"]), np.array(scene["goals"][0]["center"])
        dists.append(np.linalg.norm(pile - goal))
        assert np.all(np.abs(goal - np.array(grid.center)) <= grid.size / 2 - 0.06 + 1e-9)
    assert min(dists) >= far
    plain = [
        np.linalg.norm(np.subtract(s["pile_center"], s["goals"][0]["center"]))
        for s in (sample_scene("gather", np.random.default_rng(k), grid) for k in range(20))
    ]
    assert np.median(plain) < far  # the standard setting mostly is not far
    assert SETTINGS["far"] == ("gather", False, FAR_FRACTION) and "far" not in DEFAULT_SETTINGS
    assert RolloutConfig(settings=("far",)).planners_for("far") == RolloutConfig().planners
    with pytest.raises(ValueError, match="min_goal_distance"):
        sample_scene("gather", np.random.default_rng(0), grid, min_goal_distance=0.5)


def test_drawn_sizes_are_binned_in_range_with_mass_by_volume_and_survive_a_restore():
    from nfd_taichi.sim.bodies import SIZE_BINS

    e = PileEnv(EnvConfig(num_objects=20, size_range=(0.006, 0.015)))
    try:
        _, info = e.reset(seed=4)
        sizes = info["object_sizes"]
        assert sizes.shape == (20,) and sizes.min() >= 0.006 and sizes.max() <= 0.015
        assert 2 <= len(np.unique(sizes)) <= SIZE_BINS
        masses = np.array([e.client.getDynamicsInfo(b, -1)[0] for b in e.bodies.objects])
        np.testing.assert_allclose(masses, 0.01 * (sizes / CUBE) ** 3, rtol=1e-6)
        # a restored scene keeps its drawn sizes: the same field again
        _, again = e.reset(options={"object_states": info["object_states"]})
        np.testing.assert_array_equal(again["object_sizes"], sizes)
        np.testing.assert_array_equal(again["true_field"], e.true_field())
        with pytest.raises(ValueError, match="object_sizes"):
            e.reset(options={"object_states": info["object_states"][:5]})
        # the same seed draws the same sizes and pile
        _, twice = e.reset(seed=4)
        np.testing.assert_array_equal(twice["object_sizes"], sizes)
        np.testing.assert_array_equal(twice["true_field"], info["true_field"])
    finally:
        e.close()
    with pytest.raises(ValueError, match="size_range"):
        EnvConfig(size_range=(0.02, 0.01))
    one = PileEnv(EnvConfig(num_objects=4))
    try:  # one size for all: nothing drawn, every object the kind's size
        np.testing.assert_array_equal(one.reset(seed=1)[1]["object_sizes"], np.full(4, CUBE))
    finally:
        one.close()


def test_beans_come_to_rest_as_a_pile_and_are_pushed():
    from nfd_taichi.sim.bodies import BEAN_WIDTH

    e = PileEnv(EnvConfig(objects="beans", num_objects=60, size_range=(0.006, 0.01)))
    try:
        obs, info = e.reset(seed=0)
        xy, z = info["object_poses"][:, :2], info["object_states"][:, 2]
        # at rest on the table, lying on their sides, in a pile round the drop point
        assert e._max_speed() < 2 * e.config.settle_speed
        assert np.all(z > 0) and np.all(z < 3 * BEAN_WIDTH * 0.01)
        assert np.percentile(np.hypot(*(xy - xy.mean(0)).T), 95) < 0.08
        assert obs.sum() > 0 and obs.max() <= 1
        push = straight(0.40, 0.56)
        obs2, *_, after = e.step(push)
        moved = np.hypot(*(after["object_poses"][:, :2] - xy).T)
        assert moved.max() > 0.05  # the blade carried beans along
        assert after["object_poses"][:, 0].max() > xy[:, 0].max()
    finally:
        e.close()


def test_a_slippery_push_is_observed_at_rest_once_told_to_settle():
    start = flat_states([(0.45, 0.0), (0.46, 0.012), (0.46, -0.012)])
    w = straight(0.39, 0.55)

    def push(settle: bool) -> tuple[dict, float]:
        env = PileEnv(EnvConfig(num_objects=3, friction=0.2, settle_after_push=settle))
        try:
            env.reset(options={"object_states": start})
            info = env.step(w)[4]
            return info, env._max_speed()
        finally:
            env.close()

    (moving, speed), (rested, rest_speed) = push(False), push(True)
    assert speed > EnvConfig().settle_speed > rest_speed  # carried cubes slide on at 0.2
    # the waypoints' fields are the same either way: only the observation after waits
    np.testing.assert_array_equal(rested["fields"], moving["fields"])
    assert rested["object_poses"][:, 0].max() > moving["object_poses"][:, 0].max()  # slid on


def test_a_pile_dropped_at_another_friction_forms_as_there_then_takes_the_tables():
    def drop(friction: float, drop_friction: float | None) -> tuple[np.ndarray, list[float]]:
        env = PileEnv(EnvConfig(num_objects=20, friction=friction, drop_friction=drop_friction))
        try:
            env.reset(seed=3)
            b = env.bodies
            held = [env.client.getDynamicsInfo(i, -1)[1] for i in (b.table, b.pusher, *b.objects)]
            return env.object_poses()[:, :2], held
        finally:
            env.close()

    def spread(xy: np.ndarray) -> float:
        return float(np.percentile(np.hypot(*(xy - np.median(xy, 0)).T), 95))

    plain, held = drop(0.1, None)
    formed, held_formed = drop(0.1, 0.5)
    assert held == held_formed == [0.1] * len(held)  # the table's friction for the pushes
    # at 0.1 the towers of the drop slide apart; dropped at 0.5 the pile stays a pile
    assert spread(formed) < 0.5 * spread(plain)
    # dropped at its own friction, the scene is the plain one
    np.testing.assert_array_equal(drop(0.5, 0.5)[0], drop(0.5, None)[0])
