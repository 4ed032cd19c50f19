"""Trajectory metrics: ATE after one rigid alignment, the multi-robot joint ATE, RPE and
KITTI-style drift.

* Alignment: the closed-form least-squares fit of Umeyama (1991) / Horn (1987) on positions,
  ``gt ~= s R est + t``, with ``s = 1`` by default (SE(3)) and an optional scale (Sim(3)) for
  scale-ambiguous estimates. A straight-line (collinear) trajectory leaves the rotation about
  that line unobservable; the fit then returns one of the equally good minimisers.
* ATE = RMSE of the position residuals after that alignment (translation part only).
* Joint ATE: the trajectories of all robots, already expressed in ONE estimated map frame, are
  concatenated and aligned by ONE transform. That is how a merged map is judged: a robot whose
  map-from-odom is wrong cannot be fixed by its own alignment. Per-robot RMSEs are reported
  under that same transform, and (as a diagnostic) after each robot's own alignment.
* RPE over a fixed frame gap and KITTI-style drift (``t_err`` % and ``r_err`` deg/100 m over
  segments of 100..800 m of GT path length, every ``step``-th first frame), simplified from the
  KITTI devkit: segment ends are the first frame whose path length exceeds the start's by the
  segment length, and all segments are averaged with equal weight.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pinnet.evaluation._se3 import invert_rigid, positions_from_poses
from pinnet.evaluation.registration_metrics import rotation_angle_deg

__all__ = [
    "umeyama_alignment",
    "ATEResult",
    "absolute_trajectory_error",
    "JointATEResult",
    "joint_absolute_trajectory_error",
    "relative_pose_error",
    "DriftResult",
    "kitti_drift",
]

KITTI_SEGMENT_LENGTHS_M: tuple[float, ...] = (100, 200, 300, 400, 500, 600, 700, 800)


def umeyama_alignment(
    src: np.ndarray, dst: np.ndarray, *, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """``(R, t, s)`` minimising ``sum |dst_i - (s R src_i + t)|^2`` over R in SO(3).

    ``src``, ``dst``: (N, 3) corresponding points, N >= 3. ``s`` is 1 unless ``with_scale``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src and dst must both be (N, 3); got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"alignment needs at least 3 points, got {len(src)}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    # Flip the weakest axis if needed so R is a rotation, not a reflection.
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    scale = 1.0
    if with_scale:
        var_s = float(np.mean(np.sum(xs * xs, axis=1)))
        if var_s <= 0:
            raise ValueError("cannot estimate a scale: all source points coincide")
        scale = float(np.sum(D * S) / var_s)
    t = mu_d - scale * R @ mu_s
    return R, t, scale


def _sim3_matrix(R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = t
    return T


@dataclass(frozen=True)
class ATEResult:
    """Position errors after alignment; ``transform`` maps estimated positions onto GT.

    ``transform`` is 4x4 with ``s R`` in its top-left block (``scale`` = 1 for SE(3)).
    """

    errors: np.ndarray
    transform: np.ndarray
    scale: float

    @property
    def rmse(self) -> float:
        return float(np.sqrt(np.mean(self.errors**2))) if len(self.errors) else float("nan")

    @property
    def mean(self) -> float:
        return float(np.mean(self.errors)) if len(self.errors) else float("nan")

    @property
    def median(self) -> float:
        return float(np.median(self.errors)) if len(self.errors) else float("nan")

    @property
    def max(self) -> float:
        return float(np.max(self.errors)) if len(self.errors) else float("nan")

    def summary(self) -> dict[str, float]:
        return {"rmse_m": self.rmse, "mean_m": self.mean, "median_m": self.median, "max_m": self.max,
                "scale": self.scale}


def _paired_positions(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pe, pg = positions_from_poses(est), positions_from_poses(gt)
    if len(pe) != len(pg):
        raise ValueError(f"estimate has {len(pe)} poses but ground truth has {len(pg)}")
    return pe, pg


def _ate(pe: np.ndarray, pg: np.ndarray, align: bool, with_scale: bool) -> ATEResult:
    if align:
        R, t, s = umeyama_alignment(pe, pg, with_scale=with_scale)
    else:
        R, t, s = np.eye(3), np.zeros(3), 1.0
    aligned = s * pe @ R.T + t
    return ATEResult(np.linalg.norm(aligned - pg, axis=1), _sim3_matrix(R, t, s), s)


def absolute_trajectory_error(
    est: np.ndarray, gt: np.ndarray, *, align: bool = True, with_scale: bool = False
) -> ATEResult:
    """ATE of one trajectory: poses (N, 4, 4)/(N, 3, 4) or positions (N, 3), frame-aligned."""
    pe, pg = _paired_positions(est, gt)
    return _ate(pe, pg, align, with_scale)


@dataclass(frozen=True)
class JointATEResult:
    """Joint ATE of several robots under one alignment."""

    joint: ATEResult  # over all robots' frames, concatenated in the input order
    per_robot: dict[str, ATEResult]  # each robot's errors under the joint transform
    per_robot_independent_rmse: dict[str, float]  # each robot aligned on its own (diagnostic)

    @property
    def rmse(self) -> float:
        return self.joint.rmse

    @property
    def transform(self) -> np.ndarray:
        return self.joint.transform

    def summary(self) -> dict[str, object]:
        return {
            "rmse_m": self.joint.rmse,
            "scale": self.joint.scale,
            "per_robot_rmse_m": {k: v.rmse for k, v in self.per_robot.items()},
            "per_robot_independent_rmse_m": dict(self.per_robot_independent_rmse),
        }


def joint_absolute_trajectory_error(
    est: Mapping[str, np.ndarray] | Sequence[np.ndarray],
    gt: Mapping[str, np.ndarray] | Sequence[np.ndarray],
    *,
    with_scale: bool = False,
) -> JointATEResult:
    """ATE of several robots' trajectories (all in one estimated frame) under ONE alignment.

    ``est`` and ``gt`` are dicts keyed by robot name with the same keys, or equal-length
    sequences (robots are then named "0", "1", ...). GT must also share one world frame.
    """
    est_d = _named(est, "est")
    gt_d = _named(gt, "gt")
    if set(est_d) != set(gt_d):
        raise ValueError(f"robots differ: est has {sorted(est_d)}, gt has {sorted(gt_d)}")
    names = list(est_d)
    pairs = {k: _paired_positions(est_d[k], gt_d[k]) for k in names}
    pe = np.concatenate([pairs[k][0] for k in names])
    pg = np.concatenate([pairs[k][1] for k in names])
    joint = _ate(pe, pg, True, with_scale)
    per_robot: dict[str, ATEResult] = {}
    independent: dict[str, float] = {}
    start = 0
    for k in names:
        n = len(pairs[k][0])
        per_robot[k] = ATEResult(joint.errors[start : start + n], joint.transform, joint.scale)
        start += n
        independent[k] = _ate(*pairs[k], True, with_scale).rmse if n >= 3 else float("nan")
    return JointATEResult(joint, per_robot, independent)


def _named(trajs: Mapping[str, np.ndarray] | Sequence[np.ndarray], what: str) -> dict[str, np.ndarray]:
    if isinstance(trajs, Mapping):
        out = {str(k): v for k, v in trajs.items()}
    else:
        out = {str(i): v for i, v in enumerate(trajs)}
    if not out:
        raise ValueError(f"{what}: no trajectories given")
    return out


def _as_poses(P: np.ndarray, name: str) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.ndim == 3 and P.shape[1:] == (3, 4):
        P = np.concatenate([P, np.broadcast_to([[[0.0, 0.0, 0.0, 1.0]]], (len(P), 1, 4))], axis=1)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (N, 4, 4) or (N, 3, 4) poses, got shape {P.shape}")
    return P


def _relative_errors(
    est: np.ndarray, gt: np.ndarray, i: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(translation m, rotation deg) of inv(motion_est) @ motion_gt for frame pairs i -> j."""
    d_est = invert_rigid(est[i]) @ est[j]
    d_gt = invert_rigid(gt[i]) @ gt[j]
    err = invert_rigid(d_est) @ d_gt
    return np.linalg.norm(err[:, :3, 3], axis=1), rotation_angle_deg(err[:, :3, :3])


def relative_pose_error(est: np.ndarray, gt: np.ndarray, *, delta: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair (translation m, rotation deg) error of the motion from frame i to i + delta.

    Needs no alignment: relative motions do not depend on either trajectory's world frame.
    """
    est = _as_poses(est, "est")
    gt = _as_poses(gt, "gt")
    if len(est) != len(gt):
        raise ValueError(f"estimate has {len(est)} poses but ground truth has {len(gt)}")
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    i = np.arange(max(0, len(gt) - delta))
    return _relative_errors(est, gt, i, i + delta)


@dataclass(frozen=True)
class DriftResult:
    """KITTI-style drift averaged over all evaluated segments (NaN when none fits)."""

    translation_percent: float  # mean |t_err| / length * 100
    rotation_deg_per_100m: float  # mean angle(R_err) / length * 100
    num_segments: int
    per_length: dict[float, tuple[float, float, int]]  # length -> (t %, r deg/100m, count)


def kitti_drift(
    est: np.ndarray,
    gt: np.ndarray,
    *,
    lengths: Sequence[float] = KITTI_SEGMENT_LENGTHS_M,
    step: int = 10,
) -> DriftResult:
    """Drift per segment length, simplified KITTI odometry protocol (module docstring).

    Use shorter ``lengths`` (e.g. 10..80 m) for short simulated runs.
    """
    est = _as_poses(est, "est")
    gt = _as_poses(gt, "gt")
    if len(est) != len(gt):
        raise ValueError(f"estimate has {len(est)} poses but ground truth has {len(gt)}")
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    dist = np.concatenate([[0.0], np.cumsum(steps)])
    firsts = np.arange(0, len(gt), step)
    t_all: list[np.ndarray] = []
    r_all: list[np.ndarray] = []
    per_length: dict[float, tuple[float, float, int]] = {}
    for length in lengths:
        L = float(length)
        lasts = np.searchsorted(dist, dist[firsts] + L, side="right")
        ok = lasts < len(gt)
        if not np.any(ok):
            per_length[L] = (float("nan"), float("nan"), 0)
            continue
        te, re = _relative_errors(est, gt, firsts[ok], lasts[ok])
        t_rel, r_rel = te / L * 100.0, re / L * 100.0
        t_all.append(t_rel)
        r_all.append(r_rel)
        per_length[L] = (float(t_rel.mean()), float(r_rel.mean()), int(ok.sum()))
    if not t_all:
        return DriftResult(float("nan"), float("nan"), 0, per_length)
    t_cat, r_cat = np.concatenate(t_all), np.concatenate(r_all)
    return DriftResult(float(t_cat.mean()), float(r_cat.mean()), int(len(t_cat)), per_length)
