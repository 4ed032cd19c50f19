"""KITTI-layout sequences: writer -> reader round trips, pose frames, and bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pinnet.datasets import (
    DatasetError,
    KittiSequence,
    KittiWriter,
    PointCloudFolder,
    open_sequence,
    read_kitti_poses,
    write_kitti_poses,
)


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(scale=50.0, size=(n, 3))
    poses[0] = np.eye(4)  # KITTI convention: the first frame is the world
    return poses


def random_scans(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.normal(scale=20.0, size=(int(rng.integers(50, 500)), 4)).astype(np.float32) for _ in range(n)]


def write_sequence(seq_dir: Path, n: int = 4, with_poses: bool = True, with_times: bool = True) -> dict:
    scans, poses = random_scans(n), random_poses(n)
    times = 0.1 * np.arange(n) + 1e-7 * np.pi
    with KittiWriter(seq_dir) as writer:
        for i in range(n):
            writer.add(scans[i], poses[i] if with_poses else None, times[i] if with_times else None)
        assert len(writer) == n
    return {"scans": scans, "poses": poses, "times": times}


def rigid(rotvec: list[float], t: list[float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    m[:3, 3] = t
    return m


def kitti_line(m: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in m[:3].ravel())


# ---------------------------------------------------------------- round trips


def test_writer_then_reader_round_trips_scans_poses_and_times(tmp_path: Path) -> None:
    written = write_sequence(tmp_path / "seq")
    seq = open_sequence(tmp_path / "seq")
    assert isinstance(seq, KittiSequence)
    assert seq.name == "seq" and len(seq) == 4
    assert [p.name for p in seq.scan_paths] == [f"{i:06d}.bin" for i in range(4)]
    for got, want in zip(seq, written["scans"], strict=False):
        assert got.dtype == np.float32 and got.shape == want.shape
        np.testing.assert_array_equal(got, want)
    assert seq.poses.dtype == np.float64 and seq.poses.shape == (4, 4, 4)
    np.testing.assert_allclose(seq.poses, written["poses"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(seq.times, written["times"])  # repr() keeps every bit


def test_poses_file_round_trips_at_full_precision(tmp_path: Path) -> None:
    poses = random_poses(50, seed=3)
    poses[1:, :3, 3] *= 1e3  # large coordinates: float32-ish printing would lose millimetres
    write_kitti_poses(tmp_path / "p.txt", poses)
    lines = (tmp_path / "p.txt").read_text().splitlines()
    assert len(lines) == 50 and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "p.txt"), poses, rtol=0, atol=1e-9)


def test_xyz_only_scans_get_zero_intensity(tmp_path: Path) -> None:
    xyz = np.random.default_rng(1).normal(size=(100, 3))
    with KittiWriter(tmp_path / "s") as w:
        w.add(xyz)
    scan = KittiSequence(tmp_path / "s")[0]
    np.testing.assert_allclose(scan[:, :3], xyz, atol=1e-5)
    assert (scan[:, 3] == 0).all()


def test_sequence_without_poses_or_times_opens_with_none(tmp_path: Path) -> None:
    write_sequence(tmp_path / "s", with_poses=False, with_times=False)
    assert not (tmp_path / "s" / "poses.txt").exists()
    seq = open_sequence(tmp_path / "s")
    assert seq.poses is None and seq.times is None and len(seq) == 4


def test_calib_written_by_writer_satisfies_strict_kitti_readers(tmp_path: Path) -> None:
    write_sequence(tmp_path / "s", n=1)
    # pykitti's read_calib_file: every line "KEY: floats"; it needs P0..P3 and Tr, 12 floats each.
    calib = {}
    for line in (tmp_path / "s" / "calib.txt").read_text().splitlines():
        key, value = line.split(":", 1)
        calib[key] = np.array([float(x) for x in value.split()])
    assert set(calib) >= {"P0", "P1", "P2", "P3", "Tr"}
    assert all(v.shape == (12,) for v in calib.values())
    np.testing.assert_array_equal(calib["Tr"].reshape(3, 4), np.eye(3, 4))


def test_non_identity_calib_moves_camera_poses_into_the_lidar_frame(tmp_path: Path) -> None:
    """KITTI stores camera poses; T_world_lidar_i = inv(Tr) P_i Tr, Tr = velodyne-to-camera."""
    seq_dir = tmp_path / "seq"
    (seq_dir / "velodyne").mkdir(parents=True)
    tr = rigid([1.2, -1.2, 1.2], [0.27, -0.08, -0.11])  # roughly KITTI's velo->cam axes swap
    lidar_truth = np.stack([np.eye(4), rigid([0, 0, 0.3], [5, 1, 0]), rigid([0.05, 0, 0.6], [9, 4, 0.2])])
    camera = tr @ lidar_truth @ np.linalg.inv(tr)
    for i in range(3):
        np.ones((10, 4), np.float32).tofile(seq_dir / "velodyne" / f"{i:06d}.bin")
    (seq_dir / "poses.txt").write_text("\n".join(kitti_line(p) for p in camera) + "\n")
    (seq_dir / "calib.txt").write_text(
        "".join(f"P{k}: {kitti_line(np.eye(4))}\n" for k in range(4)) + f"Tr: {kitti_line(tr)}\n"
    )
    seq = open_sequence(seq_dir)
    np.testing.assert_allclose(seq.poses, lidar_truth, atol=1e-9)
    # The motion of a LiDAR point seen through both frames agrees.
    p_lidar = np.array([3.0, -2.0, 1.0, 1.0])
    np.testing.assert_allclose(tr @ seq.poses[2] @ p_lidar, camera[2] @ tr @ p_lidar, atol=1e-9)


def test_real_kitti_layout_reads_poses_beside_the_sequences_folder(tmp_path: Path) -> None:
    root = tmp_path / "dataset"
    written = write_sequence(root / "sequences" / "07", n=3)
    (root / "sequences" / "07" / "poses.txt").rename(tmp_path / "moved.txt")
    (root / "poses").mkdir()
    (tmp_path / "moved.txt").rename(root / "poses" / "07.txt")
    seq = open_sequence(root / "sequences" / "07")
    assert seq.name == "07"
    np.testing.assert_allclose(seq.poses, written["poses"], atol=1e-9)


def test_writer_refuses_to_overwrite_a_sequence_unless_asked(tmp_path: Path) -> None:
    write_sequence(tmp_path / "s", n=3)
    with pytest.raises(DatasetError, match="overwrite=True"):
        KittiWriter(tmp_path / "s")
    with KittiWriter(tmp_path / "s", overwrite=True) as w:
        w.add(np.zeros((5, 3)), np.eye(4), 0.0)
    seq = open_sequence(tmp_path / "s")
    assert len(seq) == 1 and seq.poses.shape == (1, 4, 4)


def test_writer_rejects_non_rigid_pose_and_partial_poses_skip_poses_file(tmp_path: Path) -> None:
    w = KittiWriter(tmp_path / "s")
    with pytest.raises(DatasetError, match="not a rigid transform"):
        w.add(np.zeros((5, 3)), np.diag([2.0, 1.0, 1.0, 1.0]))
    w.add(np.zeros((5, 3)), np.eye(4))
    w.add(np.zeros((5, 3)), None)
    with pytest.warns(UserWarning, match="poses given for only 1 of 2 frames"):
        w.close()
    assert open_sequence(tmp_path / "s").poses is None


def test_scans_are_read_only_when_indexed(tmp_path: Path) -> None:
    write_sequence(tmp_path / "s", n=3)
    (tmp_path / "s" / "velodyne" / "000001.bin").write_bytes(b"\x00" * 7)  # corrupt after writing
    seq = open_sequence(tmp_path / "s")  # opening does not touch the scans
    assert len(seq[0]) > 0 and len(seq[-1]) > 0
    with pytest.raises(DatasetError, match="000001.bin"):
        seq[1]
    with pytest.raises(IndexError):
        seq[3]


# ---------------------------------------------------------------- bad input


def test_missing_folder_names_it(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="nowhere.*does not exist"):
        open_sequence(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="velodyne"):
        KittiSequence(tmp_path)


def test_empty_velodyne_folder_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "s" / "velodyne").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"velodyne: empty velodyne folder"):
        open_sequence(tmp_path / "s")


def test_folder_without_scans_is_neither_kind_of_sequence(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(DatasetError, match="neither a KITTI sequence"):
        open_sequence(tmp_path)


def test_truncated_bin_reports_its_size(tmp_path: Path) -> None:
    write_sequence(tmp_path / "s", n=2)
    scan = tmp_path / "s" / "velodyne" / "000001.bin"
    scan.write_bytes(scan.read_bytes()[:-6])
    size = scan.stat().st_size
    with pytest.raises(DatasetError, match=rf"000001\.bin: .*{size} bytes is not a multiple of 16"):
        open_sequence(tmp_path / "s")[1]


def test_pose_count_mismatch_names_both_counts(tmp_path: Path) -> None:
    write_sequence(tmp_path / "s", n=4)
    poses = tmp_path / "s" / "poses.txt"
    poses.write_text("".join(poses.read_text().splitlines(keepends=True)[:3]))
    with pytest.raises(DatasetError, match=r"poses\.txt: .*3 poses for 4 frames"):
        open_sequence(tmp_path / "s").poses


def test_times_count_mismatch_names_both_counts(tmp_path: Path) -> None:
    write_sequence(tmp_path / "s", n=4)
    (tmp_path / "s" / "times.txt").write_text("0.0\n0.1\n0.2\n0.3\n0.4\n")
    with pytest.raises(DatasetError, match=r"times\.txt: .*5 times for 4 frames"):
        open_sequence(tmp_path / "s")


@pytest.mark.parametrize(
    "line, problem",
    [
        ("1 0 0 0 0 1 0 0 0 0 1", "expected 12 numbers, found 11"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 5", "expected 12 numbers, found 13"),
        ("1 0 0 0 0 1 0 zero 0 0 1 0", "'zero' is not a number"),
        ("1 0 0 nan 0 1 0 0 0 0 1 0", "non-finite"),
        ("1 0 0 0 0 1 0 0 0 0 1 inf", "non-finite"),
        ("2 0 0 0 0 1 0 0 0 0 1 0", "rotation not orthonormal"),
        ("1 0 0 0 0 1 0 0 0 0 -1 0", "rotation not orthonormal.*reflection"),
    ],
)
def test_malformed_pose_line_names_file_line_and_problem(tmp_path: Path, line: str, problem: str) -> None:
    path = tmp_path / "poses.txt"
    path.write_text(f"{kitti_line(np.eye(4))}\n\n{kitti_line(np.eye(4))}\n{line}\n")
    with pytest.raises(DatasetError, match=rf"poses\.txt: line 4: malformed pose: {problem}"):
        read_kitti_poses(path)


def test_malformed_pose_file_is_reported_when_poses_are_read(tmp_path: Path) -> None:
    write_sequence(tmp_path / "s", n=2)
    (tmp_path / "s" / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0\n")
    seq = open_sequence(tmp_path / "s")
    assert seq.has_pose_file
    with pytest.raises(DatasetError, match=r"poses\.txt: line 2"):
        seq.poses


def test_scans_are_readable_without_touching_a_broken_pose_file(tmp_path: Path) -> None:
    # Tools that work from scans alone must not depend on the ground truth in any way.
    write_sequence(tmp_path / "s", n=2)
    (tmp_path / "s" / "poses.txt").write_text("not a pose file\n")
    seq = open_sequence(tmp_path / "s")
    assert len(seq) == 2 and seq[1].shape[1] == 4 and seq.times is not None


@pytest.mark.parametrize(
    "calib, problem",
    [
        ("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n", "malformed calib: no 'Tr:' line"),
        ("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 1 0 0 0 0 1 0 0 0 0 1\n", "line 2: malformed calib Tr: expected 12"),
        ("Tr: 1 0 0 0 0 1 0 0 0 0 1 x\n", "line 1: malformed calib Tr: 'x' is not a number"),
        ("Tr 1 0 0 0 0 1 0 0 0 0 1 0\n", "line 1: malformed calib line"),
        ("Tr: 1 0 0 0 0 3 0 0 0 0 1 0\n", "line 1: malformed calib Tr: rotation not orthonormal"),
    ],
)
def test_malformed_calib_names_file_and_problem(tmp_path: Path, calib: str, problem: str) -> None:
    write_sequence(tmp_path / "s", n=2)
    (tmp_path / "s" / "calib.txt").write_text(calib)
    with pytest.raises(DatasetError, match=rf"calib\.txt: {problem}"):
        open_sequence(tmp_path / "s")


def test_real_kitti_calib_with_camera_lines_is_tolerated(tmp_path: Path) -> None:
    write_sequence(tmp_path / "s", n=2)
    # KITTI sequence 00's calib.txt: P0..P3 projection matrices, then Tr.
    (tmp_path / "s" / "calib.txt").write_text(
        "P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 "
        "7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 "
        "1.000000000000e+00 0.000000000000e+00\n"
        "P1: 7.188560000000e+02 0 6.071928000000e+02 -3.861448000000e+02 0 7.188560000000e+02 "
        "1.852157000000e+02 0 0 0 1 0\n"
        "P2: 7.188560000000e+02 0 6.071928000000e+02 4.538225000000e+01 0 7.188560000000e+02 "
        "1.852157000000e+02 -1.130887000000e-01 0 0 1 3.779761000000e-03\n"
        "P3: 7.188560000000e+02 0 6.071928000000e+02 -3.372877000000e+02 0 7.188560000000e+02 "
        "1.852157000000e+02 2.369057000000e+00 0 0 1 4.915215000000e-03\n"
        "Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 "
        "-7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 "
        "9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01\n"
    )
    seq = open_sequence(tmp_path / "s")
    assert seq.poses.shape == (2, 4, 4)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-9)


def test_poses_of_a_scan_folder_are_optional_and_checked(tmp_path: Path) -> None:
    scans = random_scans(2)
    for i, scan in enumerate(scans):
        scan.tofile(tmp_path / f"{i}.bin")
    (tmp_path / "LICENSE").write_text("not a scan")
    seq = open_sequence(tmp_path)
    assert isinstance(seq, PointCloudFolder) and seq.poses is None and len(seq) == 2
    write_kitti_poses(tmp_path / "poses.txt", random_poses(3))
    with pytest.raises(DatasetError, match="3 poses for 2 frames"):
        open_sequence(tmp_path).poses
