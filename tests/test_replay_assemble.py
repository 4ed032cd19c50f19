"""Per-frame map poses from agent odometry + optimised keyframe poses (replay.assemble)."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pinnet.datasets import write_kitti_poses
from replay.assemble import AgentTrajectory, frame_poses, read_agent_trajectory


def _pose(yaw_deg: float, xyz) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = xyz
    return T


def _drive(n: int) -> np.ndarray:
    return np.stack([_pose(3.0 * i, [1.0 * i, 0.2 * i * i / n, 0.0]) for i in range(n)])


def test_one_correction_for_all_keyframes_moves_every_frame_with_it() -> None:
    odo = _drive(10)
    lines = np.array([0, 3, 6, 9])
    C = _pose(40.0, [5.0, -2.0, 1.0])
    traj = AgentTrajectory(odo, np.arange(4), lines)
    out = frame_poses(traj, np.arange(4), C @ odo[lines])
    np.testing.assert_allclose(out, C @ odo, atol=1e-12)


def test_frames_between_keyframes_keep_their_odometry_offset_from_the_previous_keyframe() -> None:
    odo = _drive(8)
    lines = np.array([0, 4])
    C0, C1 = np.eye(4), _pose(10.0, [0.5, 0.0, 0.0])
    traj = AgentTrajectory(odo, np.array([0, 1]), lines)
    out = frame_poses(traj, np.array([0, 1]), np.stack([C0 @ odo[0], C1 @ odo[4]]))
    np.testing.assert_allclose(out[:4], odo[:4], atol=1e-12)
    np.testing.assert_allclose(out[4:], C1 @ odo[4:], atol=1e-12)


def test_missing_keyframe_in_the_map_update_is_an_error() -> None:
    odo = _drive(5)
    traj = AgentTrajectory(odo, np.array([0, 1]), np.array([0, 3]))
    with pytest.raises(ValueError, match="lacks keyframes"):
        frame_poses(traj, np.array([0]), odo[:1])


def test_agent_trajectory_files_are_read_with_frames_counted_from_the_first(tmp_path: Path) -> None:
    odo = _drive(6)
    write_kitti_poses(tmp_path / "odometry.txt", odo)
    (tmp_path / "frames.txt").write_text("".join(f"{100 + i} {i / 10}\n" for i in range(6)))
    (tmp_path / "keyframes.txt").write_text("0 100\n1 102\n2 105\n")  # a run that started at frame 100
    traj = read_agent_trajectory(tmp_path)
    assert traj.first_frame == 100
    np.testing.assert_array_equal(traj.keyframe_lines, [0, 2, 5])
    np.testing.assert_allclose(traj.odometry, odo, atol=1e-9)


def test_a_frame_the_agent_skipped_takes_the_pose_of_the_frame_before(tmp_path: Path) -> None:
    odo = _drive(4)
    write_kitti_poses(tmp_path / "odometry.txt", odo)
    (tmp_path / "frames.txt").write_text("0 0\n1 0.1\n3 0.3\n4 0.4\n")  # frame 2 was skipped
    (tmp_path / "keyframes.txt").write_text("0 0\n1 3\n")
    traj = read_agent_trajectory(tmp_path)
    assert len(traj.odometry) == 5
    np.testing.assert_allclose(traj.odometry[2], odo[1], atol=1e-9)
    np.testing.assert_array_equal(traj.keyframe_lines, [0, 3])
