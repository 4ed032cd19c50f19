"""Decoding binary PLY and binary_compressed PCD payloads with open3d's tensor IO, and
checking what it returns.

open3d 0.20 reports most failures only as a printed warning and hands back an empty or
partially filled cloud (garbage where a truncated PLY ends). So callers validate the header and
the file size first, and this module checks that the decoded cloud has exactly the number of
points the header promised (an LZF block that fails to decompress comes back empty).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DatasetError

# Attribute names that carry LiDAR intensity: PCL's `intensity`, CloudCompare's `scalar_intensity`.
INTENSITY_NAMES = ("intensity", "scalar_intensity")


def find_intensity(names: list[str]) -> str | None:
    """The first name (case-insensitive) that holds intensity, or None."""
    lowered = {name.lower(): name for name in reversed(names)}
    for wanted in INTENSITY_NAMES:
        if wanted in lowered:
            return lowered[wanted]
    return None


def decode(path: Path, file_format: str, expected_points: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Return (xyz (N, 3), intensity (N,) or None) as decoded by open3d, N == expected_points."""
    import open3d as o3d  # heavy (about a second): only scans in PCD/PLY need it

    try:
        # remove_nan_points=True is unimplemented in the tensor reader (it raises); we drop
        # non-finite points ourselves so they can be counted in a warning.
        cloud = o3d.t.io.read_point_cloud(str(path), format=file_format)
    except RuntimeError as exc:
        raise DatasetError(f"open3d could not read the {file_format.upper()} file: {exc}", path) from exc
    names = list(cloud.point)
    if "positions" not in names:
        raise DatasetError(
            f"corrupt {file_format.upper()} file: open3d decoded no points (the header promises {expected_points})",
            path,
        )
    xyz = cloud.point["positions"].numpy()
    if xyz.shape != (expected_points, 3):
        raise DatasetError(
            f"corrupt {file_format.upper()} file: open3d decoded {xyz.shape[0]} points, "
            f"the header promises {expected_points}",
            path,
        )
    intensity_name = find_intensity([n for n in names if n != "positions"])
    if intensity_name is None:
        return xyz, None
    # A multi-count intensity field comes back as (N, k): the first channel is the value.
    return xyz, cloud.point[intensity_name].numpy().reshape(expected_points, -1)[:, 0]
