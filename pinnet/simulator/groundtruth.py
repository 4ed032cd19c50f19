"""What the ground truth holds: revisits within a robot and overlaps between robots."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def _yaw(poses: np.ndarray) -> np.ndarray:
    return np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def revisits(poses: np.ndarray, radius: float = 5.0, exclude: int = 50) -> dict:
    """Frames i that have a frame j < i - exclude within `radius` (the place-recognition
    positives), split by whether the nearest such visit faced the same way or the opposite."""
    xyz = poses[:, :3, 3]
    tree = cKDTree(xyz)
    pairs = tree.query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return {"queries_with_revisit": 0, "same_direction": 0, "opposite_direction": 0}
    lo, hi = pairs.min(1), pairs.max(1)
    keep = lo < hi - exclude
    lo, hi = lo[keep], hi[keep]
    queries = np.unique(hi)
    dyaw = np.abs(np.angle(np.exp(1j * (_yaw(poses)[hi] - _yaw(poses)[lo]))))
    # one verdict per query: does any earlier visit face the other way?
    opposite_q = np.unique(hi[dyaw > np.pi / 2])
    same_q = np.unique(hi[dyaw <= np.pi / 2])
    return {"queries_with_revisit": int(len(queries)), "same_direction": int(len(same_q)),
            "opposite_direction": int(len(opposite_q))}


def overlap_frames(poses_a: np.ndarray, poses_b: np.ndarray, radius: float = 5.0) -> int:
    """How many frames of robot a pass within `radius` of some frame of robot b (world frame)."""
    d, _ = cKDTree(poses_b[:, :3, 3]).query(poses_a[:, :3, 3], distance_upper_bound=radius)
    return int(np.isfinite(d).sum())


def path_length(poses: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())


def drift_percent(estimate: np.ndarray, truth: np.ndarray, segment: float = 100.0) -> float:
    """Mean translational error over all sub-trajectories of `segment` metres, as a percentage
    of the segment length (the KITTI odometry metric, for one segment length)."""
    dist = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1))]
    first = np.arange(0, len(truth), 5)
    last = np.searchsorted(dist, dist[first] + segment)
    ok = last < len(truth)
    first, last = first[ok], last[ok]
    if len(first) == 0:
        return float("nan")
    rel_t = np.linalg.inv(truth[first]) @ truth[last]
    rel_e = np.linalg.inv(estimate[first]) @ estimate[last]
    err = np.linalg.inv(rel_e) @ rel_t
    return float(np.mean(np.linalg.norm(err[:, :3, 3], axis=1)) / segment * 100.0)
