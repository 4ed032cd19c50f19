"""Which points of a scan are real returns.

LiDAR drivers that publish organised clouds write a beam without an echo as (0, 0, 0) (7 % of
the real 32-beam pair's points), and some write NaN. Neither is a surface: a describer or a
registration that kept them would pile them into one voxel at the sensor.
"""

from __future__ import annotations

import numpy as np

__all__ = ["real_returns"]


def real_returns(xyz: np.ndarray) -> np.ndarray:
    """(N,) bool: finite and not exactly at the origin, for (N, 3+) points."""
    p = np.asarray(xyz)[:, :3]
    return np.all(np.isfinite(p), axis=1) & np.any(p != 0, axis=1)
