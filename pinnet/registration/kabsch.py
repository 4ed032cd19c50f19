"""Closed-form rigid alignment of corresponding points (Kabsch / Umeyama without scale).

``kabsch(P, Q, w)`` solves ``argmin_{R, t} sum_i w_i ||R p_i + t - q_i||^2`` by the SVD of the
weighted cross-covariance, with the determinant fix so R is a rotation, not a reflection.
``kabsch_batch`` does the same for a stack of point sets at once (RANSAC's hypotheses: one
batched 3x3 SVD instead of a Python loop). ``kabsch_covariance`` is the first-order
covariance of the estimate, used to judge how far GICP may legitimately move from it.
"""

from __future__ import annotations

import numpy as np

from .se3 import skew


def kabsch_batch(P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Target-from-source transforms (B, 4, 4) aligning P (B, k, 3) onto Q (B, k, 3).

    ``weights`` (B, k) are non-negative; a set whose weights sum to 0 gets the identity.
    Degenerate (collinear) sets return some minimiser (the problem has a free rotation).
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if P.shape != Q.shape or P.ndim != 3 or P.shape[-1] != 3:
        raise ValueError(f"P and Q must both be (B, k, 3), got {P.shape} and {Q.shape}")
    B, k, _ = P.shape
    w = np.ones((B, k)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(B, k)
    wsum = w.sum(1, keepdims=True)
    ok = wsum[:, 0] > 0
    wn = np.where(ok[:, None], w / np.where(wsum > 0, wsum, 1.0), 0.0)
    cp = np.einsum("bk,bkd->bd", wn, P)
    cq = np.einsum("bk,bkd->bd", wn, Q)
    H = np.einsum("bk,bki,bkj->bij", wn, P - cp[:, None], Q - cq[:, None])   # sum w p q^T
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros((B, 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)
    T = np.tile(np.eye(4), (B, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = cq - np.einsum("bij,bj->bi", R, cp)
    T[~ok] = np.eye(4)
    return T


def kabsch(P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Target-from-source 4x4 aligning source points P (k, 3) onto target points Q (k, 3)."""
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if P.shape != Q.shape or P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"P and Q must both be (k, 3), got {P.shape} and {Q.shape}")
    if len(P) < 3:
        raise ValueError(f"need at least 3 correspondences, got {len(P)}")
    return kabsch_batch(P[None], Q[None], None if weights is None else np.asarray(weights)[None])[0]


def residuals(T: np.ndarray, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """||R p_i + t - q_i|| (k,) for one transform."""
    return np.linalg.norm(np.asarray(P, np.float64) @ T[:3, :3].T + T[:3, 3] - Q, axis=1)


def kabsch_covariance(T: np.ndarray, P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """First-order 6x6 covariance of the Kabsch estimate T, right perturbation ``[rot, trans]``.

    Residuals ``r_i = R p_i + t - q_i`` move with ``T Exp(delta)`` by ``J_i delta``,
    ``J_i = R [-[p_i]x, I]``; with isotropic residual variance ``sigma^2`` (estimated from the
    residuals, 3k - 6 degrees of freedom) the covariance is ``sigma^2 (sum w_i J_i^T J_i)^-1``.
    Keypoint errors are not independent in practice: the caller calibrates a scale on top
    (see ``information.py``).
    """
    P = np.asarray(P, dtype=np.float64)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    r = P @ T[:3, :3].T + T[:3, 3] - np.asarray(Q, np.float64)
    dof = max(3 * len(P) - 6, 1)
    sigma2 = float((w[:, None] * r * r).sum() / max(w.sum(), 1e-12) * len(P) / dof)
    A = np.concatenate([-skew(P), np.broadcast_to(np.eye(3), (len(P), 3, 3))], axis=2)  # (k, 3, 6)
    JtJ = np.einsum("k,kia,kib->ab", w, A, A)   # R drops out: R^T R = I
    return sigma2 * np.linalg.pinv(JtJ)
