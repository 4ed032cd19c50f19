"""PCD / PLY / BIN scan files: formats, intensity, non-finite points and corrupt files."""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from pinnet.datasets import DatasetError, NonFinitePointsWarning, PointCloudFolder, load_scan, open_sequence

RNG = np.random.default_rng(7)
POINTS = np.column_stack([RNG.normal(scale=15.0, size=(300, 3)), RNG.uniform(0, 255, size=300)]).astype(np.float32)


def pcd_header(n: int, data: str, fields=("x", "y", "z", "intensity"), sizes=None, types=None, width=None) -> bytes:
    sizes = sizes or [4] * len(fields)
    types = types or ["F"] * len(fields)
    width = n if width is None else width
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\n"
        f"COUNT {' '.join('1' for _ in fields)}\nWIDTH {width}\nHEIGHT {n // width}\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()


def write_pcd(path: Path, points: np.ndarray, data: str = "binary", **header) -> Path:
    body = points.astype("<f4").tobytes() if data == "binary" else ascii_rows(points)
    path.write_bytes(pcd_header(len(points), data, **header) + body)
    return path


def write_ply(path: Path, points: np.ndarray, fmt: str = "binary_little_endian", intensity="scalar_intensity") -> Path:
    names = ["x", "y", "z"] + ([intensity] if intensity else [])
    header = f"ply\nformat {fmt} 1.0\ncomment test\nelement vertex {len(points)}\n"
    header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
    cols = points[:, : len(names)]
    body = cols.astype("<f4").tobytes() if fmt == "binary_little_endian" else ascii_rows(cols)
    path.write_bytes(header.encode() + body)
    return path


def ascii_rows(points: np.ndarray) -> bytes:
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in points).encode()


# ---------------------------------------------------------------- formats


@pytest.mark.parametrize("data", ["ascii", "binary"])
def test_pcd_keeps_xyz_and_intensity(tmp_path: Path, data: str) -> None:
    scan = load_scan(write_pcd(tmp_path / "a.pcd", POINTS, data))
    assert scan.dtype == np.float32 and scan.shape == (300, 4) and scan.flags.c_contiguous
    np.testing.assert_array_equal(scan, POINTS)


def test_pcd_binary_compressed_written_by_open3d_loads(tmp_path: Path) -> None:
    o3d = pytest.importorskip("open3d")
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(POINTS[:, :3]))
    cloud.point["intensity"] = o3d.core.Tensor(POINTS[:, 3:4])
    path = tmp_path / "c.pcd"
    assert o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=False, compressed=True)
    assert b"DATA binary_compressed" in path.read_bytes()[:400]
    np.testing.assert_array_equal(load_scan(path), POINTS)


def lzf_literal(raw: bytes) -> bytes:
    """Valid LZF made of literal runs only (control byte = run length - 1, at most 32 bytes)."""
    return b"".join(bytes([len(raw[i : i + 32]) - 1]) + raw[i : i + 32] for i in range(0, len(raw), 32))


def test_pcd_binary_compressed_with_multi_value_field_loads(tmp_path: Path) -> None:
    # PCL stores compressed data field by field (all x, then all y, ...), then LZF-compresses it.
    histogram = np.full((300, 3), 5.0, np.float32)
    raw = b"".join(np.ascontiguousarray(c).tobytes() for c in (*POINTS[:, :3].T, histogram, POINTS[:, 3]))
    packed = lzf_literal(raw)
    header = pcd_header(300, "binary_compressed", fields=("x", "y", "z", "h", "intensity"))
    header = header.replace(b"COUNT 1 1 1 1 1", b"COUNT 1 1 1 3 1")
    (tmp_path / "c.pcd").write_bytes(header + struct.pack("<II", len(packed), len(raw)) + packed)
    np.testing.assert_array_equal(load_scan(tmp_path / "c.pcd"), POINTS)


def test_binary_pcd_with_repeated_padding_fields_loads(tmp_path: Path) -> None:
    """Old PCL files pad records with `_` fields; open3d 0.20 corrupts its heap on this one."""
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("p1", "<f4", (3,)), ("i", "<f4"), ("p2", "<f4")])
    rows = np.zeros(300, dtype)
    rows["x"], rows["y"], rows["z"], rows["i"] = POINTS.T
    header = pcd_header(300, "binary", fields=("x", "y", "z", "_", "intensity", "_"))
    header = header.replace(b"COUNT 1 1 1 1 1 1", b"COUNT 1 1 1 3 1 1")
    (tmp_path / "p.pcd").write_bytes(header + rows.tobytes())
    np.testing.assert_array_equal(load_scan(tmp_path / "p.pcd"), POINTS)


def test_pcd_with_other_field_types_and_order(tmp_path: Path) -> None:
    """Ouster/Velodyne ROS drivers write e.g. double xyz, uint16 intensity, and extra fields."""
    dtype = np.dtype([("ring", "<u2"), ("intensity", "<u2"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("t", "<f4")])
    rows = np.zeros(300, dtype)
    rows["x"], rows["y"], rows["z"] = POINTS[:, 0], POINTS[:, 1], POINTS[:, 2]
    rows["intensity"] = POINTS[:, 3].astype(np.uint16)
    header = pcd_header(300, "binary", fields=dtype.names, sizes=[2, 2, 8, 8, 8, 4], types=list("UUFFFF"))
    (tmp_path / "o.pcd").write_bytes(header + rows.tobytes())
    scan = load_scan(tmp_path / "o.pcd")
    np.testing.assert_array_equal(scan[:, :3], POINTS[:, :3])
    np.testing.assert_array_equal(scan[:, 3], POINTS[:, 3].astype(np.uint16))


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
@pytest.mark.parametrize("name", ["intensity", "scalar_intensity"])
def test_ply_keeps_xyz_and_intensity(tmp_path: Path, fmt: str, name: str) -> None:
    scan = load_scan(write_ply(tmp_path / "a.ply", POINTS, fmt, intensity=name))
    np.testing.assert_array_equal(scan, POINTS)


def test_scan_without_intensity_gets_zero(tmp_path: Path) -> None:
    scan = load_scan(write_ply(tmp_path / "a.ply", POINTS, intensity=None))
    np.testing.assert_array_equal(scan[:, :3], POINTS[:, :3])
    assert (scan[:, 3] == 0).all()
    scan = load_scan(write_pcd(tmp_path / "a.pcd", POINTS[:, :3], fields=("x", "y", "z")))
    assert (scan[:, 3] == 0).all()


def test_extension_is_case_insensitive_and_unknown_ones_are_refused(tmp_path: Path) -> None:
    assert load_scan(write_pcd(tmp_path / "UPPER.PCD", POINTS)).shape == (300, 4)
    (tmp_path / "scan.xyz").write_text("1 2 3\n")
    with pytest.raises(DatasetError, match=r"scan\.xyz: unsupported scan extension '\.xyz'"):
        load_scan(tmp_path / "scan.xyz")
    with pytest.raises(DatasetError, match=r"gone\.pcd: scan file does not exist"):
        load_scan(tmp_path / "gone.pcd")


# ---------------------------------------------------------------- non-finite points


@pytest.mark.parametrize("kind", ["pcd-ascii", "pcd-binary", "ply", "bin"])
def test_non_finite_points_are_dropped_with_a_counting_warning(tmp_path: Path, kind: str) -> None:
    points = POINTS.copy()
    points[::3, :3] = np.nan  # an organised cloud's missing returns: 100 of 300
    points[1, 0] = np.inf
    path = {
        "pcd-ascii": lambda: write_pcd(tmp_path / "n.pcd", points, "ascii", width=30),
        "pcd-binary": lambda: write_pcd(tmp_path / "n.pcd", points, width=30),
        "ply": lambda: write_ply(tmp_path / "n.ply", points),
        "bin": lambda: points.tofile(tmp_path / "n.bin") or tmp_path / "n.bin",
    }[kind]()
    with pytest.warns(NonFinitePointsWarning, match=rf"{path.name}: dropped 101 of 300 points") as record:
        scan = load_scan(path)
    assert record[0].filename == __file__  # the warning points at the caller, not the reader
    keep = np.isfinite(points).all(axis=1)
    np.testing.assert_array_equal(scan, points[keep])


def test_all_nan_scan_is_an_error(tmp_path: Path) -> None:
    points = np.full((50, 4), np.nan, np.float32)
    with pytest.raises(DatasetError, match=r"n\.pcd: scan has no finite point \(all 50"):
        load_scan(write_pcd(tmp_path / "n.pcd", points))
    points.tofile(tmp_path / "n.bin")
    with pytest.raises(DatasetError, match=r"n\.bin: scan has no finite point"):
        load_scan(tmp_path / "n.bin")


def test_finite_scan_reads_without_warning(tmp_path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_scan(write_pcd(tmp_path / "a.pcd", POINTS))


# ---------------------------------------------------------------- corrupt files


def corrupt_cases(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, expected message fragment). open3d alone returns empty or garbage for these."""
    good_pcd = pcd_header(300, "binary") + POINTS.tobytes()
    good_ascii = pcd_header(300, "ascii") + ascii_rows(POINTS)
    good_ply = write_ply(tmp_path / "good.ply", POINTS).read_bytes()
    rows = ascii_rows(POINTS).splitlines(keepends=True)
    header_lines = pcd_header(300, "ascii").count(b"\n")
    files = {
        "truncated binary pcd": (
            "t.pcd",
            good_pcd[:-100],
            "truncated binary PCD: .*4800 bytes of data, the file has 4700",
        ),
        "truncated ascii pcd": (
            "ta.pcd",
            good_ascii[: good_ascii.index(rows[150])],
            "promises 300 points, found 150 rows",
        ),
        "short ascii row": (
            "s.pcd",
            pcd_header(300, "ascii") + b"".join(rows[:10]) + b"1.0 2.0\n" + b"".join(rows[11:]),
            f"line {header_lines + 11}: expected 4 values, found 2",
        ),
        "non-numeric ascii": (
            "w.pcd",
            pcd_header(300, "ascii") + b"".join(rows[:5]) + b"1 2 oops 4\n" + b"".join(rows[6:]),
            f"line {header_lines + 6}: 'oops' is not a number",
        ),
        "garbage pcd": ("g.pcd", bytes(range(256)) * 4, "not a PCD file: line 1"),
        "misspelt DATA": ("d.pcd", good_pcd.replace(b"DATA binary", b"DATA Binary"), "unsupported PCD DATA 'Binary'"),
        "no xyz": ("x.pcd", pcd_header(3, "ascii", fields=("a", "b", "c")) + b"1 2 3\n" * 3, "no 'x' field"),
        "width x height": ("h.pcd", good_pcd.replace(b"WIDTH 300", b"WIDTH 299"), "WIDTH 299 x HEIGHT 1 != POINTS 300"),
        "repeated x": (
            "r.pcd",
            pcd_header(3, "ascii", fields=("x", "y", "z", "x")) + b"1 2 3 4\n" * 3,
            "field 'x' appears more",
        ),
        "empty pcd": ("e.pcd", pcd_header(0, "ascii", width=1), "no points"),
        "truncated binary ply": ("t.ply", good_ply[:-10], "truncated binary PLY: .*4800 bytes"),
        "text file named ply": ("n.ply", b"hello world\n", "does not start with 'ply'"),
        "empty bin": ("e.bin", b"", "scan holds no points"),
    }
    out = {}
    for name, (filename, content, message) in files.items():
        (tmp_path / filename).write_bytes(content)
        out[name] = (tmp_path / filename, message)
    return out


CASES = [
    "truncated binary pcd", "truncated ascii pcd", "short ascii row", "non-numeric ascii", "garbage pcd",
    "misspelt DATA", "no xyz", "repeated x", "width x height", "empty pcd", "truncated binary ply",
    "text file named ply", "empty bin",
]  # fmt: skip


@pytest.mark.parametrize("case", CASES)
def test_corrupt_scan_file_raises_dataset_error_naming_it(tmp_path: Path, case: str) -> None:
    path, message = corrupt_cases(tmp_path)[case]
    with pytest.raises(DatasetError) as info:
        load_scan(path)
    assert str(info.value).startswith(f"{path}: ")
    assert info.match(message)
    assert isinstance(info.value, ValueError)


def test_corrupt_compressed_payload_is_detected(tmp_path: Path) -> None:
    o3d = pytest.importorskip("open3d")
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(POINTS[:, :3]))
    path = tmp_path / "c.pcd"
    o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=False, compressed=True)
    raw = bytearray(path.read_bytes())
    start = raw.index(b"binary_compressed\n") + len("binary_compressed\n") + 8
    raw[start + 20 : start + 60] = bytes(b ^ 0xA5 for b in raw[start + 20 : start + 60])
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=r"c\.pcd: corrupt"):
        load_scan(path)


# ---------------------------------------------------------------- folders


def test_folder_sorts_scans_by_name_mixes_formats_and_ignores_other_files(tmp_path: Path) -> None:
    write_pcd(tmp_path / "b.pcd", POINTS[:10])
    write_ply(tmp_path / "a.ply", POINTS[:20])
    POINTS[:30].tofile(tmp_path / "c.bin")
    (tmp_path / "README.md").write_text("notes")
    (tmp_path / "sub.pcd").mkdir()  # a folder, not a scan
    seq = open_sequence(tmp_path)
    assert isinstance(seq, PointCloudFolder) and seq.name == tmp_path.name
    assert [p.name for p in seq.scan_paths] == ["a.ply", "b.pcd", "c.bin"]
    assert [len(s) for s in seq] == [20, 10, 30]
    assert seq.poses is None and seq.times is None


def test_folder_with_unpadded_frame_numbers_keeps_numeric_order(tmp_path: Path) -> None:
    for i in (1, 2, 10):
        write_pcd(tmp_path / f"{i}.pcd", POINTS[:i])
    assert [len(s) for s in open_sequence(tmp_path)] == [1, 2, 10]


def test_folder_opens_without_reading_scans(tmp_path: Path) -> None:
    write_pcd(tmp_path / "0.pcd", POINTS)
    (tmp_path / "1.pcd").write_bytes(b"broken")
    seq = open_sequence(tmp_path)
    assert len(seq) == 2 and len(seq[0]) == 300
    with pytest.raises(DatasetError, match=r"1\.pcd"):
        seq[1]
