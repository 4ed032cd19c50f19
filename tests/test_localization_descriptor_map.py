"""The descriptor map is built once, saved to one file and reloaded exactly; a damaged or
foreign file is refused with an error naming the file, never half-loaded."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from pinnet.localization.descriptor_map import FORMAT_VERSION, DescriptorMap, DescriptorMapFormatError


def test_built_map_has_windows_with_keypoints_in_the_map_frame(localization_area):
    dmap = localization_area.dmap
    assert len(dmap) >= 20
    counts = np.diff(dmap.offsets)
    assert counts.min() > 0
    # Keypoints of a window lie within its radius of its viewpoint (map frame, not sensor frame).
    for w in range(0, len(dmap), 7):
        kp = dmap.window(w).keypoints
        assert np.linalg.norm(kp[:, :2] - dmap.viewpoints[w, :2], axis=1).max() <= dmap.submaps.radius + 1e-3


def test_save_and_load_give_the_same_map(localization_area, tmp_path):
    dmap = localization_area.dmap
    loaded = DescriptorMap.load(localization_area.map_path)
    for name in ("viewpoints", "offsets", "keypoints", "descriptors", "scores"):
        assert np.array_equal(getattr(loaded, name), getattr(dmap, name)), name
    assert np.array_equal(loaded.index.points, dmap.index.points)
    assert loaded.describer == dmap.describer and loaded.submaps == dmap.submaps
    assert loaded.summary()["windows"] == len(dmap)
    again = loaded.save(tmp_path / "again.npz")
    assert np.array_equal(DescriptorMap.load(again).keypoints, dmap.keypoints)


def _rewrite(src, dst, change):
    """Copy an npz, letting ``change(name, array)`` replace or drop (None) members."""
    with np.load(src, allow_pickle=False) as z:
        members = {k: z[k] for k in z.files}
    out = {}
    for k, v in members.items():
        v = change(k, v)
        if v is not None:
            out[k] = v
    with open(dst, "wb") as fh:
        np.savez(fh, **out)
    return dst


def test_truncated_file_is_refused(localization_area, tmp_path):
    data = localization_area.map_path.read_bytes()
    bad = tmp_path / "truncated.npz"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(DescriptorMapFormatError, match="truncated.npz"):
        DescriptorMap.load(bad)


def test_flipped_bytes_fail_the_checksum(localization_area, tmp_path):
    data = bytearray(localization_area.map_path.read_bytes())
    with zipfile.ZipFile(localization_area.map_path) as z:
        info = z.getinfo("keypoints.npy")
    at = info.header_offset + 200 + info.file_size // 2      # inside the keypoints' bytes
    data[at:at + 8] = bytes(b ^ 0xFF for b in data[at:at + 8])
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(data))
    with pytest.raises(DescriptorMapFormatError, match="flipped.npz"):
        DescriptorMap.load(bad)


def test_foreign_files_are_refused(tmp_path):
    text = tmp_path / "notes.npz"
    text.write_text("not a map\n")
    with pytest.raises(DescriptorMapFormatError, match="not a readable descriptor map"):
        DescriptorMap.load(text)
    other = tmp_path / "other.npz"
    np.savez(other, points=np.zeros((3, 3)))
    with pytest.raises(DescriptorMapFormatError, match="not a PinNet descriptor map"):
        DescriptorMap.load(other)
    with pytest.raises(FileNotFoundError, match="build-map"):
        DescriptorMap.load(tmp_path / "missing.npz")


def test_other_format_version_is_refused(localization_area, tmp_path):
    bad = _rewrite(localization_area.map_path, tmp_path / "v99.npz",
                   lambda k, v: np.array(FORMAT_VERSION + 98, np.int64) if k == "version" else v)
    with pytest.raises(DescriptorMapFormatError, match="version 99"):
        DescriptorMap.load(bad)


def test_inconsistent_members_are_refused(localization_area, tmp_path):
    cut = _rewrite(localization_area.map_path, tmp_path / "offsets.npz",
                   lambda k, v: v[:-1] if k == "keypoints" else v)
    with pytest.raises(DescriptorMapFormatError, match="inconsistent descriptor map"):
        DescriptorMap.load(cut)
    gone = _rewrite(localization_area.map_path, tmp_path / "nomap.npz",
                    lambda k, v: None if k == "map_points" else v)
    with pytest.raises(DescriptorMapFormatError, match="map_points"):
        DescriptorMap.load(gone)

    def garble(k, v):
        if k != "meta_json":
            return v
        meta = json.loads(str(v))
        meta["submaps"]["radius"] = -1.0
        return np.array(json.dumps(meta))

    with pytest.raises(DescriptorMapFormatError, match="inconsistent descriptor map"):
        DescriptorMap.load(_rewrite(localization_area.map_path, tmp_path / "meta.npz", garble))
