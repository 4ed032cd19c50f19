"""Small batched rigid-transform helpers shared by the metric modules."""

from __future__ import annotations

import numpy as np


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) via the transpose (cheaper and exact vs inv)."""
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def positions_from_poses(poses: np.ndarray) -> np.ndarray:
    """(N, 3) positions from (N, 4, 4) or (N, 3, 4) poses, or (N, 3) positions as they are."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim == 3 and p.shape[1:] in ((4, 4), (3, 4)):
        return p[:, :3, 3]
    if p.ndim == 2 and p.shape[1] == 3:
        return p
    raise ValueError(f"poses must be (N, 4, 4), (N, 3, 4) or positions (N, 3); got shape {p.shape}")
