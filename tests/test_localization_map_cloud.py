"""A map accumulated from scans keeps what several scans saw and drops what only one scan saw
(moving objects); a sequence is accumulated with its own poses."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.localization.map_cloud import MapCloudConfig, accumulate_scans, file_map_cloud, sequence_map_cloud


def _wall(x0: float) -> np.ndarray:
    y, z = np.meshgrid(np.arange(-5, 5, 0.05), np.arange(-1, 2, 0.05))
    return np.c_[np.full(y.size, x0), y.ravel(), z.ravel()]


def test_voxels_seen_by_one_scan_only_are_dropped():
    scans = []
    for i in range(5):
        T = np.eye(4)
        T[0, 3] = -0.4 * i                       # the sensor drives along -x; the wall stays put
        car = _wall(6.0 + 2.0 * i)[::7] + [0.0, 20.0, 0.0]   # moving: somewhere else in every scan
        world = np.r_[_wall(10.0), car]
        scans.append((world - T[:3, 3], T))
    cloud = accumulate_scans(scans, MapCloudConfig(voxel=0.3, min_scans=3, min_range=0.0))
    assert np.all(np.abs(cloud[:, 0] - 10.0) < 0.2), "only the static wall survives"
    everything = accumulate_scans(scans, MapCloudConfig(voxel=0.3, min_scans=1, min_range=0.0))
    assert (np.abs(everything[:, 1] - 20.0) < 6).sum() > 0


def test_sequence_is_accumulated_with_its_poses(localization_area):
    cloud = sequence_map_cloud(localization_area.map_seq, MapCloudConfig(every=4), show_progress=False)
    dense = localization_area.dmap.index.points
    from scipy.spatial import cKDTree

    d, _ = cKDTree(dense).query(cloud)
    assert np.median(d) < 0.15                 # the same map, from a quarter of the scans


def test_sequence_without_poses_and_bad_files_are_refused(tmp_path):
    from pinnet.datasets import DatasetError, KittiWriter

    with KittiWriter(tmp_path / "seq") as w:
        w.add(np.random.default_rng(0).normal(size=(100, 3)))
    with pytest.raises(DatasetError, match="poses"):
        sequence_map_cloud(tmp_path / "seq", show_progress=False)
    (tmp_path / "map.ply").write_text("not a ply\n")
    with pytest.raises(DatasetError):
        file_map_cloud(tmp_path / "map.ply")
