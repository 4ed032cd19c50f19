"""SE(3) helpers in the convention the rest of the registration code uses.

Tangent vectors are ordered ``[rx, ry, rz, tx, ty, tz]`` and perturb on the right,
``T @ se3_exp(delta)``: the order and side of small-gicp's Hessian ``H`` (checked in
APIS.md §2) and of gtsam ``Pose3`` local coordinates, so an information matrix from here can
go straight into a ``BetweenFactorPose3``. ``se3_log`` is the exact SE(3) logarithm (the
translation part carries the ``V^-1`` correction), equal to ``gtsam.Pose3.Logmap``.
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices (..., 3, 3) of vectors (..., 3): ``skew(a) @ b == a x b``."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (3,) (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    th = float(np.linalg.norm(w))
    K = skew(w)
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(th) / th * K + (1.0 - np.cos(th)) / th**2 * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a rotation matrix, accurate near 0 and near pi."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin = np.linalg.norm(vee) / 2.0
    th = float(np.arctan2(sin, cos))
    if th < 1e-8:
        return vee / 2.0
    if np.pi - th < 1e-4:
        # Near pi the skew part vanishes; the axis is the dominant column of R + I.
        S = (R + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(S)))
        axis = S[:, k] / np.sqrt(max(S[k, k], 1e-300))
        axis *= np.sign(axis @ vee) if axis @ vee != 0 else 1.0
        return th * axis / np.linalg.norm(axis)
    return th / (2.0 * sin) * vee


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = skew(w)
    if th < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return np.eye(3) + (1.0 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * K @ K


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """4x4 transform of a tangent vector ``[w, v]`` (6,)."""
    xi = np.asarray(xi, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = so3_exp(xi[:3])
    T[:3, 3] = _left_jacobian(xi[:3]) @ xi[3:]
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Tangent vector ``[w, v]`` (6,) of a 4x4 rigid transform (inverse of :func:`se3_exp`)."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[:3, :3])
    return np.r_[w, np.linalg.solve(_left_jacobian(w), T[:3, 3])]


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (N, 3+) (extra columns are dropped)."""
    P = np.asarray(points, dtype=np.float64)[:, :3]
    return P @ T[:3, :3].T + T[:3, 3]


def mahalanobis_sq(T_a: np.ndarray, T_b: np.ndarray, information: np.ndarray) -> float:
    """``delta^T I delta`` for ``delta = Log(T_a^-1 T_b)``: how far ``T_b`` lies from ``T_a``."""
    d = se3_log(invert(T_a) @ np.asarray(T_b, dtype=np.float64))
    return float(d @ np.asarray(information, dtype=np.float64) @ d)
