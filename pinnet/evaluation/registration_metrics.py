"""Registration metrics (the paper's Table II, following LCDNet): RE, TE, recall.

* RE: geodesic angle of ``R_est^T R_gt`` in degrees, i.e. ``arccos((trace - 1) / 2)``. It is
  computed as ``atan2(|skew part| / 2, (trace - 1) / 2)``, which is the same angle but stays
  accurate near 0 deg and 180 deg, where ``arccos`` of a clipped cosine loses digits.
* TE: ``|t_est - t_gt|`` in metres. This equals the translation norm of ``T_gt^-1 T_est``
  (rotation preserves length), so it does not depend on which of those two conventions a
  reader has in mind.
* success: RE < 5 deg and TE < 2 m; recall = successes / pairs.
* Mean RE/TE: the paper's table reports means over the **successful** pairs (a single failed
  pair would otherwise dominate a mean). Those are ``mean_re_deg``/``mean_te_m``; the means
  over every pair that has an estimate are kept as ``mean_re_all_deg``/``mean_te_all_m``.
* A pair without an estimate (non-finite ``T_est``, e.g. the registration gave up) is a
  failure with RE = TE = +inf and is left out of both kinds of mean.

Both ``T_est`` and ``T_gt`` must use one convention (the contract: target-from-source);
:func:`relative_transforms` builds GT ones from world poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pinnet.evaluation._se3 import invert_rigid

__all__ = [
    "rotation_angle_deg",
    "rotation_error_deg",
    "translation_error_m",
    "registration_errors",
    "relative_transforms",
    "yaw_from_rotation",
    "yaw_errors_deg",
    "RegistrationMetrics",
    "evaluate_registration",
]

MAX_RE_DEG = 5.0
MAX_TE_M = 2.0


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle (deg) of rotation matrices (..., 3, 3), in [0, 180]."""
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    # The skew-symmetric part R - R^T = 2 sin(theta) [axis]_x.
    skew = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1
    )
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, np.clip(cos, -1.0, 1.0)))


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Geodesic distance (deg) between rotation batches (..., 3, 3)."""
    R_est = np.asarray(R_est, dtype=np.float64)
    R_gt = np.asarray(R_gt, dtype=np.float64)
    return rotation_angle_deg(np.swapaxes(R_est, -1, -2) @ R_gt)


def translation_error_m(t_est: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """Euclidean distance between translation batches (..., 3)."""
    return np.linalg.norm(np.asarray(t_est, dtype=np.float64) - np.asarray(t_gt, dtype=np.float64), axis=-1)


def _as_transforms(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim == 2:
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (K, 4, 4) or (4, 4), got shape {T.shape}")
    return T


def registration_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair (RE deg, TE m) for (K, 4, 4) batches; non-finite estimates give +inf."""
    T_est = _as_transforms(T_est, "T_est")
    T_gt = _as_transforms(T_gt, "T_gt")
    if T_est.shape != T_gt.shape:
        raise ValueError(f"T_est {T_est.shape} and T_gt {T_gt.shape} differ in shape")
    if not np.all(np.isfinite(T_gt)):
        raise ValueError("T_gt contains NaN or infinity")
    valid = np.all(np.isfinite(T_est), axis=(1, 2))
    safe = np.where(valid[:, None, None], T_est, np.eye(4))
    re = np.where(valid, rotation_error_deg(safe[:, :3, :3], T_gt[:, :3, :3]), np.inf)
    te = np.where(valid, translation_error_m(safe[:, :3, 3], T_gt[:, :3, 3]), np.inf)
    return re, te


def relative_transforms(poses: np.ndarray, sources: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """GT target-from-source transforms ``inv(P_target) @ P_source`` from world-from-sensor poses.

    The poses must be those of the frame the points live in (LiDAR, not KITTI's camera: apply
    the calibration first).
    """
    P = _as_transforms(poses, "poses")
    s = np.asarray(sources, dtype=np.int64)
    t = np.asarray(targets, dtype=np.int64)
    return invert_rigid(P[t]) @ P[s]


def yaw_from_rotation(R: np.ndarray) -> np.ndarray:
    """Yaw (rad) about z of rotations (..., 3, 3), assuming roll/pitch are small."""
    R = np.asarray(R, dtype=np.float64)
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def yaw_errors_deg(yaw_est_rad: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """|wrapped yaw difference| (deg) for yaw-only estimators such as Scan Context.

    The paper's Table II scores Scan Context by this error against the RE threshold.
    ``yaw_est_rad`` must be the yaw of the same transform as ``T_gt`` (e.g. match-from-query).
    """
    T_gt = _as_transforms(T_gt, "T_gt")
    diff = np.asarray(yaw_est_rad, dtype=np.float64) - yaw_from_rotation(T_gt[:, :3, :3])
    return np.degrees(np.abs(np.angle(np.exp(1j * diff))))


@dataclass(frozen=True)
class RegistrationMetrics:
    """Per-pair errors and the paper's aggregate numbers."""

    rotation_errors_deg: np.ndarray
    translation_errors_m: np.ndarray
    max_re_deg: float = MAX_RE_DEG
    max_te_m: float = MAX_TE_M

    @property
    def success(self) -> np.ndarray:
        return (self.rotation_errors_deg < self.max_re_deg) & (self.translation_errors_m < self.max_te_m)

    @property
    def num_pairs(self) -> int:
        return int(len(self.rotation_errors_deg))

    @property
    def num_success(self) -> int:
        return int(self.success.sum())

    @property
    def recall(self) -> float:
        return self.num_success / self.num_pairs if self.num_pairs else float("nan")

    def _mean(self, values: np.ndarray, mask: np.ndarray) -> float:
        return float(values[mask].mean()) if np.any(mask) else float("nan")

    @property
    def mean_re_deg(self) -> float:
        """Mean RE over successful pairs (what the paper reports)."""
        return self._mean(self.rotation_errors_deg, self.success)

    @property
    def mean_te_m(self) -> float:
        """Mean TE over successful pairs (what the paper reports)."""
        return self._mean(self.translation_errors_m, self.success)

    @property
    def mean_re_all_deg(self) -> float:
        """Mean RE over every pair with an estimate."""
        return self._mean(self.rotation_errors_deg, np.isfinite(self.rotation_errors_deg))

    @property
    def mean_te_all_m(self) -> float:
        """Mean TE over every pair with an estimate."""
        return self._mean(self.translation_errors_m, np.isfinite(self.translation_errors_m))

    def summary(self) -> dict[str, float | int]:
        ok = self.success
        return {
            "recall": self.recall,
            "mean_re_deg": self.mean_re_deg,
            "mean_te_m": self.mean_te_m,
            "median_re_deg": float(np.median(self.rotation_errors_deg[ok])) if np.any(ok) else float("nan"),
            "median_te_m": float(np.median(self.translation_errors_m[ok])) if np.any(ok) else float("nan"),
            "mean_re_all_deg": self.mean_re_all_deg,
            "mean_te_all_m": self.mean_te_all_m,
            "num_pairs": self.num_pairs,
            "num_success": self.num_success,
            "max_re_deg": self.max_re_deg,
            "max_te_m": self.max_te_m,
        }


def evaluate_registration(
    T_est: np.ndarray,
    T_gt: np.ndarray,
    *,
    max_re_deg: float = MAX_RE_DEG,
    max_te_m: float = MAX_TE_M,
) -> RegistrationMetrics:
    """RE/TE/recall of (K, 4, 4) estimates against (K, 4, 4) GT in the same convention."""
    re, te = registration_errors(T_est, T_gt)
    return RegistrationMetrics(re, te, float(max_re_deg), float(max_te_m))
