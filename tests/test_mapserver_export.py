"""Map exports: KITTI pose files round-trip through pinnet.datasets' reader, the merged PLY
opens in open3d with the expected points, the top-down PNG is a real image."""

from __future__ import annotations

import numpy as np
import pytest

from mapserver.export import export_trajectories, merged_map_ply, per_frame_poses, top_down_png, write_kitti_poses
from pinnet.datasets import read_kitti_poses


def random_poses(n, seed):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 1, (n, 3))).as_matrix()
    T[:, :3, 3] = rng.normal(0, 50, (n, 3))
    return T


def test_kitti_pose_files_round_trip_through_the_dataset_reader(tmp_path):
    poses = {"alpha": random_poses(20, 0), "beta": random_poses(7, 1)}
    paths = export_trajectories(tmp_path / "poses", poses)
    assert paths == {r: tmp_path / "poses" / f"{r}.txt" for r in poses}
    for robot, path in paths.items():
        back = read_kitti_poses(path)
        np.testing.assert_array_equal(back, poses[robot])   # full precision: bit-exact
    single = write_kitti_poses(tmp_path / "deep" / "one.txt", poses["beta"])
    np.testing.assert_array_equal(read_kitti_poses(single), poses["beta"])


def test_bad_trajectories_are_refused(tmp_path):
    with pytest.raises(ValueError, match="plain file name"):
        export_trajectories(tmp_path, {"../evil": random_poses(3, 2)})
    with pytest.raises(ValueError, match="rigid"):
        write_kitti_poses(tmp_path / "x.txt", 2 * random_poses(3, 2))
    with pytest.raises(ValueError, match="no trajectories"):
        export_trajectories(tmp_path, {})


def test_per_frame_poses_put_keyframes_on_their_optimised_poses(synthetic_fleet):
    fleet = synthetic_fleet(robots=1, keyframes=30, seed=1)
    odom = fleet.odom["r0"]
    kf = np.array([0, 10, 20])
    kf_map = fleet.gt["r0"][kf]
    out = per_frame_poses(odom, kf, kf_map, odom[kf])
    np.testing.assert_allclose(out[kf], kf_map, atol=1e-9)
    # between keyframes, frames follow the odometry from the last keyframe
    np.testing.assert_allclose(out[15], kf_map[1] @ np.linalg.inv(odom[10]) @ odom[15], atol=1e-9)
    with pytest.raises(ValueError, match="increasing"):
        per_frame_poses(odom, [10, 5, 20], kf_map, odom[kf])


def test_merged_map_ply_opens_in_open3d_with_the_points_in_the_map_frame(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(0)
    box = rng.uniform(-5, 5, (4000, 3))
    T = np.eye(4)
    T[:3, 3] = [100, 0, 0]
    n = merged_map_ply(tmp_path / "map.ply", [(np.eye(4), box), (T, box[:, :3])], voxel=0.5)
    pc = o3d.io.read_point_cloud(str(tmp_path / "map.ply"))
    pts = np.asarray(pc.points)
    assert len(pts) == n > 1000
    assert pts[:, 0].min() < -4 and pts[:, 0].max() > 104      # both copies, the second moved
    assert not np.any((pts[:, 0] > 6) & (pts[:, 0] < 94))
    # voxel merging: the same cloud added twice does not double the points
    n_twice = merged_map_ply(tmp_path / "twice.ply", [(np.eye(4), box), (np.eye(4), box)], voxel=0.5)
    assert n_twice == merged_map_ply(tmp_path / "once.ply", [(np.eye(4), box)], voxel=0.5)
    with pytest.raises(ValueError, match="no points"):
        merged_map_ply(tmp_path / "empty.ply", [])


def test_top_down_png_is_a_valid_image(tmp_path, synthetic_fleet):
    from matplotlib.image import imread

    fleet = synthetic_fleet(robots=2, keyframes=40, seed=2)
    loops = [(lp[0], lp[1], lp[2], lp[3]) for lp in fleet.true_loops[:5]] + [np.array([[0, 0], [5, 5]])]
    points = np.random.default_rng(1).uniform(-30, 30, (5000, 3))
    path = top_down_png(tmp_path / "map.png", fleet.gt, loops, map_points=points, title="test")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 500 and img.shape[1] > 500
    assert img[..., :3].std() > 0.05       # something was drawn
    with pytest.raises(ValueError, match="neither"):
        top_down_png(tmp_path / "bad.png", fleet.gt, [("r0", 1)])
