"""The KITTI odometry text files: poses (12 floats a line), calib.txt (`KEY: floats`), times.txt."""

from __future__ import annotations

import os
from os import PathLike
from pathlib import Path

import numpy as np

from .errors import DatasetError

# Largest |R^T R - I| accepted. KITTI prints poses with 6-7 significant digits (errors ~1e-6);
# tools that print fewer decimals still pass, a sheared or scaled matrix does not.
ORTHONORMAL_TOL = 1e-3
CALIB_CAMERA_KEYS = ("P0", "P1", "P2", "P3")


def read_kitti_poses(path: str | PathLike[str]) -> np.ndarray:
    """Read a KITTI pose file as it is stored: (N, 4, 4) float64, one rigid transform per line.

    Blank lines are skipped; every other line must hold 12 finite numbers (row-major 3x4)
    whose 3x3 part is a rotation.
    """
    path = Path(path)
    numbers, line_numbers = _read_rows(path, 12, "pose")
    poses = np.zeros((len(numbers), 4, 4))
    poses[:, :3, :] = numbers.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    bad = first_non_rigid(poses)
    if bad is not None:
        index, why = bad
        raise DatasetError(f"line {line_numbers[index]}: malformed pose: {why}", path)
    return poses


def write_kitti_poses(path: str | PathLike[str], poses: np.ndarray) -> None:
    """Write (N, 4, 4) rigid transforms, 12 floats a line at full (round-trip) precision."""
    path = Path(path)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise DatasetError(f"poses to write must have shape (N, 4, 4), got {poses.shape}", path)
    if len(poses) == 0:
        raise DatasetError("no poses to write", path)
    bad = first_non_rigid(poses, check_bottom_row=True)
    if bad is not None:
        raise DatasetError(f"pose {bad[0]} is not a rigid transform: {bad[1]}", path)
    _write_lines(path, [_format_floats(p[:3].ravel()) for p in poses])


def read_kitti_times(path: str | PathLike[str]) -> np.ndarray:
    """Read times.txt: (N,) float64 seconds, one finite number per line."""
    numbers, _ = _read_rows(Path(path), 1, "time")
    return numbers.reshape(-1)


def write_kitti_times(path: str | PathLike[str], times: np.ndarray) -> None:
    path = Path(path)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if not np.isfinite(times).all():
        raise DatasetError("times to write must be finite", path)
    _write_lines(path, [repr(float(t)) for t in times])


def read_kitti_calib(path: str | PathLike[str]) -> np.ndarray:
    """Velodyne-to-camera transform `Tr` (4x4) from a KITTI calib.txt.

    Other `KEY: values` lines (P0..P3 in real KITTI files) are allowed and ignored.
    """
    path = Path(path)
    found: dict[str, tuple[int, str]] = {}
    for number, line in enumerate(_read_text(path).splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep or not key.strip() or " " in key.strip():
            raise DatasetError(f"line {number}: malformed calib line (expected 'KEY: numbers'): {line[:60]!r}", path)
        if key.strip() in found:
            raise DatasetError(f"line {number}: duplicate calib key {key.strip()!r}", path)
        found[key.strip()] = (number, rest)
    if "Tr" not in found:
        raise DatasetError(f"malformed calib: no 'Tr:' line (keys found: {', '.join(found) or 'none'})", path)
    number, rest = found["Tr"]
    values = _parse_numbers(rest.split(), 12, path, number, "calib Tr")
    tr = np.eye(4)
    tr[:3, :] = values.reshape(3, 4)
    bad = first_non_rigid(tr[None])
    if bad is not None:
        raise DatasetError(f"line {number}: malformed calib Tr: {bad[1]}", path)
    return tr


def write_kitti_calib(path: str | PathLike[str], tr: np.ndarray | None = None) -> None:
    """Write Tr (identity by default) and placeholder P0..P3 = [I | 0], which strict KITTI
    readers such as pykitti require even when there is no camera."""
    tr = np.eye(4) if tr is None else np.asarray(tr, dtype=np.float64)
    camera = _format_floats(np.eye(3, 4).ravel())
    lines = [f"{key}: {camera}" for key in CALIB_CAMERA_KEYS] + [f"Tr: {_format_floats(tr[:3].ravel())}"]
    _write_lines(Path(path), lines)


def camera_to_lidar_poses(camera_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """T_world_lidar_i = inv(Tr) @ P_i @ Tr: the same motion seen from the LiDAR, and with
    KITTI's P_0 = I the world is the first LiDAR frame."""
    return invert_rigid(tr) @ camera_poses @ tr


def invert_rigid(t: np.ndarray) -> np.ndarray:
    """Exact inverse of rigid transforms (..., 4, 4): [R^T | -R^T t] (no general matrix inverse)."""
    inv = np.zeros_like(t)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    inv[..., :3, :3] = rt
    inv[..., :3, 3] = -(rt @ t[..., :3, 3:4])[..., 0]
    inv[..., 3, 3] = 1.0
    return inv


def first_non_rigid(poses: np.ndarray, check_bottom_row: bool = False) -> tuple[int, str] | None:
    """(index, reason) of the first pose that is not a finite rigid transform, else None."""
    finite = np.isfinite(poses).all(axis=(1, 2))
    if not finite.all():
        return int(np.argmin(finite)), "non-finite value (NaN or inf)"
    if check_bottom_row:
        bottom_ok = np.abs(poses[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1) <= 1e-9
        if not bottom_ok.all():
            i = int(np.argmin(bottom_ok))
            return i, f"bottom row is {poses[i, 3].tolist()}, not [0, 0, 0, 1]"
    r = poses[:, :3, :3]
    error = np.abs(np.swapaxes(r, 1, 2) @ r - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(r)
    ok = (error <= ORTHONORMAL_TOL) & (det > 0)
    if ok.all():
        return None
    i = int(np.argmin(ok))
    if error[i] > ORTHONORMAL_TOL:
        return i, f"rotation not orthonormal (max |R^T R - I| = {error[i]:.3g})"
    return i, "rotation not orthonormal (determinant -1: a reflection)"


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise DatasetError("file does not exist", path) from None
    except UnicodeDecodeError as exc:
        raise DatasetError(f"not a text file (non-ASCII byte at offset {exc.start})", path) from None
    except OSError as exc:
        raise DatasetError(f"cannot read file: {exc.strerror or exc}", path) from exc


def _read_rows(path: Path, width: int, what: str) -> tuple[np.ndarray, list[int]]:
    """Non-blank lines of `width` numbers each: ((rows, width) float64, their 1-based line numbers).

    One line at a time, since a bad line must be reported by number; these files have one line
    per frame, not per point.
    """
    rows: list[np.ndarray] = []
    line_numbers: list[int] = []
    for number, line in enumerate(_read_text(path).splitlines(), start=1):
        words = line.split()
        if words:
            rows.append(_parse_numbers(words, width, path, number, what))
            line_numbers.append(number)
    if not rows:
        raise DatasetError(f"no {what}s in file (it is empty)", path)
    return np.stack(rows), line_numbers


def _parse_numbers(words: list[str], width: int, path: Path, number: int, what: str) -> np.ndarray:
    if len(words) != width:
        raise DatasetError(f"line {number}: malformed {what}: expected {width} numbers, found {len(words)}", path)
    try:
        values = np.array(words, dtype=np.float64)
    except ValueError:
        bad = next(w for w in words if not _is_float(w))
        raise DatasetError(f"line {number}: malformed {what}: {bad!r} is not a number", path) from None
    if not np.isfinite(values).all():
        raise DatasetError(f"line {number}: malformed {what}: non-finite value (NaN or inf)", path)
    return values


def _is_float(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def _format_floats(values: np.ndarray) -> str:
    # repr of a Python float is the shortest string that reads back to the same double.
    return " ".join(repr(float(v)) for v in values)


def _write_lines(path: Path, lines: list[str]) -> None:
    """Write via a temporary file and rename, so a reader never sees half a file."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text("".join(line + "\n" for line in lines), encoding="ascii")
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise DatasetError(f"cannot write file: {exc.strerror or exc}", path) from exc
