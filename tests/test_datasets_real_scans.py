"""The real scans load through the same readers as user data, with plausible contents."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pinnet.datasets import KittiSequence, KittiWriter, PointCloudFolder, load_scan, open_sequence


def test_small_gicp_pair_ply_files_load_with_intensity(small_gicp_pair_dir: Path) -> None:
    seq = open_sequence(small_gicp_pair_dir)  # LICENSE, ORIGIN.md, T_target_source.txt are skipped
    assert isinstance(seq, PointCloudFolder) and seq.poses is None
    assert [p.name for p in seq.scan_paths] == ["source.ply", "target.ply"]
    source, target = seq
    for scan in (source, target):
        assert scan.dtype == np.float32 and scan.shape[1] == 4
        assert 60_000 <= len(scan) <= 80_000  # the header says 69,792 and 69,088 vertices
        assert np.isfinite(scan).all()
        ranges = np.linalg.norm(scan[:, :3], axis=1)
        assert 1.0 < np.median(ranges) < 20.0 and ranges.max() < 150.0  # a 32-beam sensor, indoors/outdoors
        assert scan[:, 2].min() > -5.0 and scan[:, 2].max() < 20.0
        # scalar_intensity is read, not zero-filled: 8-bit-like values with real spread.
        assert scan[:, 3].min() >= 0 and 100 < scan[:, 3].max() <= 255 and scan[:, 3].std() > 5


def test_small_gicp_pair_aligns_with_its_reference_transform(small_gicp_pair_dir: Path) -> None:
    """The coordinates are decoded right: the reference transform brings source onto target."""
    source = load_scan(small_gicp_pair_dir / "source.ply")[:, :3]
    target = load_scan(small_gicp_pair_dir / "target.ply")[:, :3]
    t_target_source = np.loadtxt(small_gicp_pair_dir / "T_target_source.txt")
    tree = cKDTree(target)

    def median_gap(t: np.ndarray) -> float:
        return float(np.median(tree.query(source @ t[:3, :3].T + t[:3, 3])[0]))

    # Many points lie within a few metres of the sensor, so even the wrong transform leaves
    # small gaps; the reference must still clearly beat it (measured 0.05 m against 0.19 m).
    aligned = median_gap(t_target_source)
    assert aligned < 0.1
    assert median_gap(np.linalg.inv(t_target_source)) > 2.5 * aligned


def test_kitti_hdl64_scans_open_as_a_sequence_without_poses(real_data_dir: Path) -> None:
    seq = open_sequence(real_data_dir / "kitti_hdl64_consecutive")
    assert seq.poses is None and seq.times is None
    assert [p.name for p in seq.scan_paths] == [f"{i:06d}.bin" for i in range(6)]
    previous = None
    for path, scan in zip(seq.scan_paths, seq, strict=False):
        assert len(scan) == path.stat().st_size // 16  # every point finite, none dropped
        assert 110_000 <= len(scan) <= 140_000
        ranges = np.linalg.norm(scan[:, :2], axis=1)
        assert ranges.max() < 120.0 and np.median(ranges) < 30.0  # HDL-64E reaches about 80 m
        assert scan[:, 2].min() > -20.0 and scan[:, 2].max() < 10.0
        assert scan[:, 3].min() >= 0.0 and scan[:, 3].max() <= 1.0  # KITTI reflectance is in [0, 1]
        if previous is not None:  # consecutive frames about 0.7 m apart overlap closely
            assert np.median(cKDTree(previous[:, :3]).query(scan[::20, :3])[0]) < 0.3
        previous = scan


def test_real_scans_survive_a_kitti_writer_round_trip(real_data_dir: Path, tmp_path: Path) -> None:
    scans = [load_scan(real_data_dir / "kitti_hdl64_consecutive" / f"00000{i}.bin") for i in range(2)]
    with KittiWriter(tmp_path / "seq") as writer:
        for i, scan in enumerate(scans):
            writer.add(scan, np.eye(4), 0.1 * i)
    seq = KittiSequence(tmp_path / "seq")
    for got, want in zip(seq, scans, strict=False):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(seq.times, [0.0, 0.1])


@pytest.mark.parametrize("name", ["source.ply", "target.ply"])
def test_shared_and_repository_copies_of_the_pair_agree(
    real_data_dir: Path, small_gicp_pair_dir: Path, name: str
) -> None:
    np.testing.assert_array_equal(
        load_scan(real_data_dir / "small_gicp_pair" / name), load_scan(small_gicp_pair_dir / name)
    )
