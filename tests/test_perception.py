"""Perception: back-projection, transform, crop, FPS coverage, the fewer-than-N rule, fusion, dropout.

Ground truth comes from hand computations, an independent brute-force FPS, and the twin's true scene (the table
top is the base frame's z = 0 plane; the ball's centre and radius are known).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from fp3.perception import (
    PerceptionConfig,
    PointDropout,
    backproject,
    cloud_from_depth,
    clouds_from_observation,
    crop_mask,
    farthest_point_indices,
    fuse,
    transform_points,
)
from fp3.perception.released import released_cloud


def brute_force_fps(points: np.ndarray, n: int, start: int) -> np.ndarray:
    """Textbook FPS (independent of fpsample): repeatedly take the point farthest from the chosen set."""
    chosen = [start]
    d = np.linalg.norm(points - points[start], axis=1)
    for _ in range(n - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return np.array(chosen)


def coverage_radius(points: np.ndarray, samples: np.ndarray) -> float:
    """Largest distance from any point to its nearest sample."""
    return float(cKDTree(samples).query(points)[0].max())


def test_backproject_matches_hand_computation_and_drops_invalid_depth():
    K = np.array([[100.0, 0.0, 2.0], [0.0, 50.0, 1.0], [0.0, 0.0, 1.0]])
    depth = np.full((3, 4), 2.0, np.float32)
    depth[0, 0] = np.nan
    depth[0, 1] = np.inf
    depth[0, 2] = -np.inf
    depth[0, 3] = 0.0
    depth[1, 0] = -1.0
    depth[2, 3] = 4.0
    pts, idx = backproject(depth, K)
    assert pts.dtype == np.float32
    assert idx.tolist() == [5, 6, 7, 8, 9, 10, 11]  # row-major flat pixel indices of the valid pixels
    # pixel (u=3, v=2) at z=4: x = (3-2)/100*4 = 0.04, y = (2-1)/50*4 = 0.08
    np.testing.assert_allclose(pts[idx.tolist().index(11)], [0.04, 0.08, 4.0], rtol=1e-6)
    # pixel (u=1, v=1) at z=2: x = (1-2)/100*2 = -0.02, y = 0
    np.testing.assert_allclose(pts[idx.tolist().index(5)], [-0.02, 0.0, 2.0], rtol=1e-6, atol=1e-7)


def test_transform_and_crop_against_scipy_pose():
    rng = np.random.default_rng(1)
    R = Rotation.random(random_state=3).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.3, -0.2, 0.5]
    p = rng.normal(size=(100, 3)).astype(np.float32)
    out = transform_points(T, p)
    np.testing.assert_allclose(out, (R @ p.T).T + T[:3, 3], atol=1e-5)
    box = crop_mask(
        np.array([[0.0, 0, 0], [1.0, 1.0, 1.0], [1.01, 0, 0], [0, -1.2, 0], [-1, -1, -1]]),
        (-1, -1, -1),
        (1, 1, 1),
    )
    assert box.tolist() == [True, True, False, False, True]


def test_fps_is_exact_farthest_point_sampling():
    pts = np.random.default_rng(0).random((1500, 3)).astype(np.float32)
    idx = farthest_point_indices(pts, 120, seed=4)
    ref = brute_force_fps(pts.astype(np.float64), 120, start=int(idx[0]))
    np.testing.assert_array_equal(idx, ref)


@pytest.mark.parametrize("voxel_size", [0.0, 0.004])
def test_fps_coverage_within_1p2_of_exact(voxel_size):
    rng = np.random.default_rng(2)
    # a depth-like surface: a wavy sheet plus a dense blob and a few isolated points
    uv = rng.random((20000, 2))
    sheet = np.c_[uv, 0.05 * np.sin(6 * uv[:, 0])]
    blob = rng.normal([0.5, 0.5, 0.2], 0.02, size=(5000, 3))
    pts = np.concatenate([sheet, blob, [[0.0, 0.0, 0.5], [1.0, 1.0, 0.5]]]).astype(np.float32)
    idx = farthest_point_indices(pts, 1000, seed=0, voxel_size=voxel_size)
    assert len(np.unique(idx)) == 1000
    exact = brute_force_fps(pts.astype(np.float64), 1000, start=0)
    r_exact = coverage_radius(pts, pts[exact])
    r_ours = coverage_radius(pts, pts[idx])
    assert r_ours <= 1.2 * r_exact, (r_ours, r_exact)


def test_fewer_than_n_points_repeat_in_fps_order_and_zero_when_empty():
    K = np.array([[10.0, 0, 2], [0, 10.0, 2], [0, 0, 1]])
    depth = np.full((4, 4), np.nan, np.float32)
    depth[1, 1] = 0.5
    depth[2, 3] = 0.6
    depth[3, 0] = 0.7
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[1, 1] = [255, 0, 0]
    cfg = PerceptionConfig(n_points=8)
    v = cloud_from_depth(depth=depth, rgb=rgb, K=K, T_base_cam=np.eye(4), config=cfg)
    assert v.points.shape == (8, 6) and v.points.dtype == np.float32
    assert v.n_valid == 3 and v.padded
    np.testing.assert_array_equal(v.points[3:6], v.points[0:3])  # row i is FPS point i mod 3
    np.testing.assert_array_equal(v.points[6:8], v.points[0:2])
    assert len(np.unique(v.points[:3, :3], axis=0)) == 3
    empty = cloud_from_depth(
        depth=np.full((4, 4), np.nan, np.float32), rgb=rgb, K=K, T_base_cam=np.eye(4), config=cfg
    )
    assert empty.n_valid == 0 and empty.padded and not empty.points.any()


def test_cloud_is_deterministic_for_a_seed_and_colour_in_unit_range():
    rng = np.random.default_rng(5)
    depth = rng.uniform(0.3, 0.9, size=(60, 80)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8)
    K = np.array([[70.0, 0, 40], [0, 70.0, 30], [0, 0, 1]])
    cfg = PerceptionConfig(n_points=500)
    a = cloud_from_depth(depth=depth, rgb=rgb, K=K, T_base_cam=np.eye(4), config=cfg, seed=3)
    b = cloud_from_depth(depth=depth, rgb=rgb, K=K, T_base_cam=np.eye(4), config=cfg, seed=3)
    c = cloud_from_depth(depth=depth, rgb=rgb, K=K, T_base_cam=np.eye(4), config=cfg, seed=4)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)
    assert 0.0 <= a.points[:, 3:].min() and a.points[:, 3:].max() <= 1.0
    # each point's colour is its pixel's colour: re-project xyz to the pixel
    u = np.round(a.points[:, 0] / a.points[:, 2] * 70 + 40).astype(int)
    v = np.round(a.points[:, 1] / a.points[:, 2] * 70 + 30).astype(int)
    np.testing.assert_allclose(a.points[:, 3:], rgb[v, u] / 255.0, atol=1e-6)


def test_custom_crop_box_removes_points_outside():
    depth = np.full((20, 20), 1.0, np.float32)
    K = np.array([[10.0, 0, 10], [0, 10.0, 10], [0, 0, 1]])
    cfg = PerceptionConfig(n_points=50, crop_min=(-0.3, -0.3, 0.0), crop_max=(0.3, 0.3, 2.0))
    v = cloud_from_depth(
        depth=depth, rgb=np.zeros((20, 20, 3), np.uint8), K=K, T_base_cam=np.eye(4), config=cfg
    )
    # x = (u - 10) / 10 in [-1, 0.9]; inside |x|, |y| <= 0.3 are u, v in 7..13: 7 x 7 = 49 pixels
    assert v.n_in_box == 49 and v.n_valid == 49 and v.padded
    assert np.abs(v.points[:, :2]).max() <= 0.3 + 1e-6


def test_released_pipeline_zero_fills_invalid_and_cropped_points():
    depth = np.full((20, 20), 1.0, np.float32)
    depth[:10] = np.nan
    K = np.array([[10.0, 0, 10], [0, 10.0, 10], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = 0.5  # shifts half the remaining points past x = 1
    c = released_cloud(depth=depth, rgb=np.full((20, 20, 3), 255, np.uint8), K=K, T_base_cam=T, n_points=150)
    at_origin = np.all(c[:, :3] == 0, axis=1)
    assert (
        at_origin.sum() == 1
    )  # invalid and cropped pixels all became one point at the base origin, and FPS took it
    assert np.abs(c[~at_origin, :3]).max() <= 1.0


def test_fuse_merges_views_and_samples():
    rng = np.random.default_rng(0)
    a = np.c_[rng.random((300, 3)), np.zeros((300, 3))].astype(np.float32)
    b = np.c_[rng.random((200, 3)) + 2.0, np.ones((200, 3))].astype(np.float32)
    both = fuse({"wrist": a, "third_person": np.concatenate([b, b[:50]])})
    assert both.shape == (500, 6)
    f = fuse([a, b], n_points=100)
    assert f.shape == (100, 6)
    assert (f[:, 0] > 1.5).any() and (f[:, 0] < 1.5).any()  # FPS keeps both far-apart views


def test_point_dropout_overwrites_with_first_point_at_a_uniform_ratio():
    rng = np.random.default_rng(0)
    cloud = np.c_[np.arange(4000, dtype=np.float32)[:, None].repeat(3, 1), np.zeros((4000, 3), np.float32)]
    drop = PointDropout(0.8)
    ratios = []
    for _ in range(200):
        out = drop(cloud, rng)
        assert out.shape == cloud.shape
        changed = np.any(out != cloud, axis=1)
        np.testing.assert_array_equal(out[changed], np.broadcast_to(cloud[0], (changed.sum(), 6)))
        ratios.append(changed.mean())
    ratios = np.array(ratios)
    assert ratios.max() < 0.85 and ratios.min() < 0.1
    assert abs(ratios.mean() - 0.4) < 0.06  # E[U(0, 0.8)] = 0.4
    np.testing.assert_array_equal(cloud[:, 0], np.arange(4000))  # the input is untouched


# ------------------------------------------------------------------------------------------------ the twin


@pytest.fixture(scope="module")
def twin_obs(twin):
    from robot import CameraRole

    twin.reset()
    with twin.env() as env:
        obs = env.observe()
    truth = {r: twin.true_T_base_cam(r) for r in (CameraRole.THIRD_PERSON, CameraRole.WRIST)}
    ball = twin.data.body("ball").xpos.copy()
    return obs, truth, ball, twin.config.ball_radius


def test_twin_back_projection_lands_on_table_and_ball(twin_obs):
    from robot import CameraRole

    obs, truth, ball, radius = twin_obs
    for role in (CameraRole.THIRD_PERSON, CameraRole.WRIST):
        np.testing.assert_allclose(obs.T_base_cam[role], truth[role], atol=1e-9)
    frame = obs.frames[CameraRole.THIRD_PERSON]
    pts_cam, pix = backproject(frame.depth, frame.K)
    pts = transform_points(truth[CameraRole.THIRD_PERSON], pts_cam)
    rgb = frame.rgb.reshape(-1, 3)[pix].astype(int)
    # the ball is the red sphere: its points lie on the true sphere
    red = (rgb[:, 0] > 150) & (rgb[:, 1] < 90) & (rgb[:, 2] < 90)
    assert red.sum() > 20
    dist = np.linalg.norm(pts[red] - ball, axis=1)
    assert np.median(np.abs(dist - radius)) < 0.002 and np.abs(dist - radius).max() < 0.01
    # the table top is z = 0: points near the ball's footprint but on the table
    near = (np.linalg.norm(pts[:, :2] - ball[:2], axis=1) > 0.06) & (
        np.linalg.norm(pts[:, :2] - ball[:2], axis=1) < 0.25
    )
    table = near & (np.abs(pts[:, 2]) < 0.02)
    assert table.sum() > 100
    assert np.median(np.abs(pts[table, 2])) < 0.002


def test_twin_observation_to_two_clouds(twin_obs):
    obs, _, ball, radius = twin_obs
    clouds = clouds_from_observation(obs)
    assert set(clouds) == {"wrist", "third_person"}
    for c in clouds.values():
        assert c.shape == (4000, 6) and c.dtype == np.float32
        assert np.abs(c[:, :3]).max() <= 1.0 and 0 <= c[:, 3:].min() and c[:, 3:].max() <= 1
        assert not np.all(c == 0, axis=1).any()  # invalid pixels removed, not zero-filled
    tp = clouds["third_person"]
    assert (
        np.abs(np.linalg.norm(tp[:, :3] - ball, axis=1) - radius) < 0.004
    ).sum() >= 5  # FPS keeps the ball


def test_parallel_perception_gives_the_same_clouds(twin_obs):
    from fp3.perception import ParallelPerception

    obs = twin_obs[0]
    cfg = PerceptionConfig(n_points=500)
    with ParallelPerception(cfg, workers=1) as par:
        got = par(obs, seed=2)
    want = clouds_from_observation(obs, cfg, seed=2)
    assert set(got) == set(want)
    for role in want:
        np.testing.assert_array_equal(got[role], want[role])


# ---- the optional statistical outlier removal (open3d) -----------------------------------------------------


def test_statistical_inliers_drop_the_isolated_points_of_a_surface():
    from fp3.perception import statistical_inliers

    g = np.linspace(0.0, 0.3, 40)
    plane = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    plane = np.concatenate([plane, np.zeros((len(plane), 1))], axis=1)  # 1600 points, 7.7 mm apart
    rng = np.random.default_rng(0)
    flying = rng.uniform([0, 0, 0.08], [0.3, 0.3, 0.3], (12, 3))  # well off the plane, far from each other
    kept = statistical_inliers(np.concatenate([plane, flying]), nb_neighbors=20, std_ratio=2.0)
    assert set(range(len(plane), len(plane) + 12)).isdisjoint(kept)
    # every point of the plane away from its border stays (the border's points have half the neighbours)
    inner = np.flatnonzero(np.all((plane[:, :2] > 0.03) & (plane[:, :2] < 0.27), axis=1))
    assert len(inner) == 1024 and set(inner) <= set(kept.tolist())
    # too few points to judge: every one is kept
    np.testing.assert_array_equal(statistical_inliers(flying, nb_neighbors=20), np.arange(12))


def test_outlier_removal_is_off_by_default_and_survives_a_json_round_trip():
    import dataclasses
    import json

    from fp3.perception import StatisticalOutlierConfig

    assert PerceptionConfig().outlier_removal is None
    cfg = PerceptionConfig(outlier_removal=StatisticalOutlierConfig(nb_neighbors=12, std_ratio=1.5))
    back = json.loads(json.dumps(dataclasses.asdict(cfg)))
    back["crop_min"], back["crop_max"] = tuple(back["crop_min"]), tuple(back["crop_max"])
    assert PerceptionConfig(**back) == cfg
    with pytest.raises(ValueError, match="std_ratio"):
        StatisticalOutlierConfig(std_ratio=0.0)


@pytest.mark.slow
def test_outlier_removal_takes_the_flying_pixels_out_of_a_noisy_twin_cloud():
    """The twin with the ZED-like depth-noise model: the share of the policy's points further than 20 mm
    from the true surface (the twin's exact depth of the same instant) falls by more than 4x (measured:
    5.9% -> 0.5% third-person, 1.8% -> 0% wrist, 320x180), and few real points go."""
    from fp3.perception import StatisticalOutlierConfig, cloud_from_frame
    from robot.sim import DepthNoiseConfig, Twin, TwinConfig

    with Twin(TwinConfig(depth_noise=DepthNoiseConfig(), seed=0)) as twin:
        with twin.env() as env:
            obs = env.observe()
        truth = {
            c.role: twin.world.render(c.camera, c.config.width, c.config.height)[1] for c in twin.cameras
        }
    plain = PerceptionConfig()
    sor = PerceptionConfig(outlier_removal=StatisticalOutlierConfig())
    off = {"plain": [], "sor": []}
    for role, frame in obs.frames.items():
        T = obs.T_base_cam[role]
        exact, _ = backproject(truth[role], frame.K)
        tree = cKDTree(transform_points(T, exact))
        for name, cfg in (("plain", plain), ("sor", sor)):
            view = cloud_from_frame(frame, T, cfg)
            assert view.n_valid == cfg.n_points
            d = tree.query(view.points[:, :3])[0]
            off[name].append(float((d > 0.02).mean()))
            if name == "sor":
                assert 0 < view.n_outliers < 0.05 * view.n_in_box, (role, view.n_outliers, view.n_in_box)
            else:
                assert view.n_outliers == 0
    # the noise model does put flying pixels into the plain cloud (FPS favours them: they are isolated)
    assert sum(off["plain"]) > 0.03, off
    assert sum(off["sor"]) < 0.25 * sum(off["plain"]), off
