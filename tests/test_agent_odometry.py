"""Odometry on the robot: KISS-ICP (as a library) tracks a short simulated drive within a
few cm, a given pose file yields exactly its poses (moved into the lidar frame with the
sequence's calib Tr), and the relative-motion covariance model is valid and grows with motion."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agents.odometry import CovarianceModel, KissOdometry, OdometryConfig, OdometryError, PoseFileOdometry
from agents.sources import open_source


def _rotation_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(T[:3, :3]).as_rotvec())))


@pytest.mark.timeout(120)
def test_kiss_icp_tracks_a_short_simulated_drive_within_a_few_cm(town_world):
    from pinnet.simulator import SimulationConfig, plan_fleet, sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    # HDL-64 at a 0.5 m voxel, and a 0.5 m initial threshold for a robot starting from rest:
    # measured 5-6 cm / 0.3 deg worst case over 30 frames (1.0 m voxels: ~20 cm). On the
    # 16-beam VLP-16, KISS-ICP (and GICP) stay 1-2 deg off the simulator's suspension wobble.
    frames = 12
    cfg = SimulationConfig(world_seed=3, style="town", robots=1, frames=40, sensor="hdl64")
    drive = next(iter(plan_fleet(town_world, cfg).values()))[:frames]
    lidar = LidarSimulator(town_world, sensor_profile("hdl64"))
    gt = np.linalg.inv(drive[0]) @ drive                    # odometry frame = first scan
    odometry = KissOdometry(OdometryConfig(voxel_size=0.5, initial_threshold=0.5))
    for i in range(frames):
        scan = lidar.scan(drive[i], i / 10.0, i, np.random.default_rng(i))
        estimate = odometry.pose(i, scan)
        error = np.linalg.inv(gt[i]) @ estimate
        assert np.linalg.norm(error[:3, 3]) < 0.08, f"frame {i}: {np.linalg.norm(error[:3, 3]):.3f} m off"
        assert _rotation_deg(error) < 0.5, f"frame {i}: {_rotation_deg(error):.2f} deg off"
    assert np.linalg.norm(gt[-1][:3, 3]) > 0.5              # it did move


def test_kiss_icp_odometry_continues_from_an_anchor(town_scan):
    anchor = np.eye(4)
    anchor[:3, 3] = [5.0, -2.0, 0.3]
    anchor[:3, :3] = Rotation.from_euler("z", 40, degrees=True).as_matrix()
    odometry = KissOdometry(OdometryConfig(), anchor=anchor)
    np.testing.assert_allclose(odometry.pose(0, town_scan(0)), anchor, atol=1e-12)


def _sequence_with_calib(tmp_path, tr: np.ndarray, frames: int = 5):
    from pinnet.datasets import KittiWriter, write_kitti_poses
    from pinnet.datasets.kitti_text import write_kitti_calib

    rng = np.random.default_rng(1)
    with KittiWriter(tmp_path / "seq") as writer:
        for _ in range(frames):
            writer.add(rng.normal(0, 10, (100, 4)).astype(np.float32))
    write_kitti_calib(tmp_path / "seq" / "calib.txt", tr)
    camera = np.tile(np.eye(4), (frames, 1, 1))
    for i in range(frames):
        camera[i, :3, :3] = Rotation.from_euler("yxz", [3 * i, 0.5 * i, -i], degrees=True).as_matrix()
        camera[i, :3, 3] = [0.1 * i, -0.05 * i, 1.3 * i]
    write_kitti_poses(tmp_path / "cam_poses.txt", camera)
    return open_source(f"kitti:{tmp_path / 'seq'}"), camera


def test_pose_file_gives_exactly_the_files_poses(tmp_path):
    source, camera = _sequence_with_calib(tmp_path, np.eye(4))
    odometry = PoseFileOdometry(tmp_path / "cam_poses.txt", len(source), source.calib)
    for frame in source.frames():
        np.testing.assert_array_equal(odometry.pose(frame.index, frame.points), camera[frame.index])


def test_pose_file_is_moved_into_the_lidar_frame_with_the_calib(tmp_path):
    tr = np.eye(4)
    tr[:3, :3] = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # KITTI-like velo -> cam axes
    tr[:3, 3] = [0.27, -0.08, -0.06]
    source, camera = _sequence_with_calib(tmp_path, tr)
    odometry = PoseFileOdometry(tmp_path / "cam_poses.txt", len(source), source.calib)
    for i in range(len(source)):
        np.testing.assert_allclose(odometry.pose(i, None), np.linalg.inv(tr) @ camera[i] @ tr, atol=1e-12)
    # ... exactly as pinnet.datasets reads poses.txt
    (tmp_path / "seq" / "poses.txt").write_text((tmp_path / "cam_poses.txt").read_text())
    from pinnet.datasets import open_sequence

    np.testing.assert_allclose(odometry.poses, open_sequence(tmp_path / "seq").poses, atol=1e-15)


def test_pose_file_that_does_not_fit_the_source_is_refused(tmp_path):
    source, _ = _sequence_with_calib(tmp_path, np.eye(4))
    with pytest.raises(OdometryError, match="4 poses for a source of 5 frames"):
        lines = (tmp_path / "cam_poses.txt").read_text().splitlines()[:4]
        (tmp_path / "short.txt").write_text("\n".join(lines) + "\n")
        PoseFileOdometry(tmp_path / "short.txt", len(source), source.calib)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(OdometryError, match="expected 12 numbers"):
        PoseFileOdometry(tmp_path / "bad.txt", len(source), source.calib)


def test_covariance_model_is_diagonal_valid_and_grows_with_motion():
    import protocol
    from protocol.validation import check_covariance

    model = CovarianceModel()
    still = model.covariance(np.eye(4))
    step = np.eye(4)
    step[:3, 3] = [2.0, 0.0, 0.0]
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    moved, turned = model.covariance(step), model.covariance(turn)
    for cov in (still, moved, turned):
        check_covariance(cov, "odom_cov")
        assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0
        assert cov.dtype == np.float64 and cov.shape == (6, 6)
    assert np.sqrt(still[3, 3]) == pytest.approx(model.trans_floor)
    assert np.sqrt(moved[3, 3]) == pytest.approx(model.trans_floor + 2.0 * model.trans_per_m)
    assert moved[0, 0] > still[0, 0] and turned[0, 0] > moved[0, 0]   # [rotation, translation] order
    assert protocol.limits is not None
