"""A gravity-aligned second hypothesis for pairs the robust step could not pin down (ours,
beyond the paper).

Why: on sparse 16-beam pairs up to 20 m apart, seen from any heading, the mutual descriptor
matches of a hard pair hold only a handful of right correspondences, and the consistency
clique (``robust.py``) then has nothing to grow from (0-4 members on every such failure of
validation worlds 160-174). Yet a right match is often among a keypoint's *two* nearest
descriptors, and a ground robot's scans are upright: both sensors' z axes point up within a
few degrees, so the relative pose is, to first order, a yaw and a translation (4 degrees of
freedom, as in the 4-DoF pose graphs of visual-inertial odometry). Two correspondences fix
such a pose, where a general rigid motion needs three, so RANSAC over the k nearest
descriptor matches of every source keypoint needs (inlier fraction)^-2 samples instead of
^-3 -- affordable at the few-percent inlier fractions of these pairs.

How (:func:`upright_coarse`):

1. correspondences: each source keypoint with its ``neighbours`` nearest target descriptors;
2. hypotheses from random pairs of correspondences, a batch at a time, kept only when the
   pair's horizontal lengths and height differences agree in both clouds (within twice the
   inlier threshold) and the horizontal length is at least ``min_segment`` (a short segment
   gives an ill-defined yaw): yaw from the two segments' directions, translation from their
   midpoints;
3. the hypothesis with the most correspondences within the inlier threshold wins, and a full
   6-DoF Kabsch refit on its inliers (``robust.refit_inliers``, one correspondence per source
   keypoint) absorbs the small roll and pitch;
4. what the result reports as consistent correspondences is counted over the *mutual*
   matches the clique had (those under the new pose), and it is "a fit" only with >= 3 of
   them, so verification's count and fit mean the same whichever hypothesis is kept.

``pipeline.register`` runs it only when the result so far (the clique's, or the better of it
and ``second_robust``'s) kept fewer consistent correspondences than ``UprightConfig.below``
(10: the count PinNet's verification asks, so a PinNet pair that verifies on its count is
never re-registered; FPFH's verification asks 8, so FPFH pairs with 8-9 are re-registered
too), then keeps the better of the two GICP results (``pipeline.better_of``).

Measured on validation worlds first (VLP-16, sensors <= 20 m apart, source turned by a random
yaw; docs/BENCHMARKS.md, "The upright hypothesis"): 111 of 120 pairs registered by the
default, 114 with this step, no verdict changed, no wrong candidate accepted; then on held-out
worlds 240-244 (the first and the final version, the same counts): 37 -> 38 of 40, and 64-beam
pairs unchanged.

It assumes both scans are roughly level (a mount tilted by tens of degrees breaks the yaw-only
hypothesis; the default hypothesis is still there and the better one is kept).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pinnet.description import Description

from .information import InformationCalibration
from .matching import Matches
from .robust import RobustConfig, RobustFit, refit_inliers

__all__ = ["UprightConfig", "nearest_descriptor_pairs", "upright_coarse", "upright_ransac"]


@dataclass(frozen=True)
class UprightConfig:
    neighbours: int = 2            # nearest target descriptors per source keypoint
    hypotheses: int = 8000         # upright poses scored (after the length checks)
    batch: int = 500               # hypotheses scored per round ((batch, n) float32 temporaries)
    inlier_threshold: float = 0.6  # m, as RobustConfig's
    min_segment: float = 1.0       # m, shortest horizontal segment a yaw is taken from
    below: int = 10                # run only when the first fit kept fewer consistent matches
    seed: int = 0                  # deterministic by default

    def __post_init__(self) -> None:
        if self.neighbours < 1 or self.hypotheses < 1 or self.batch < 1 or self.inlier_threshold <= 0 \
                or self.min_segment < 0 or self.below < 0:
            raise ValueError("neighbours, hypotheses and batch must be >= 1, inlier_threshold > 0, "
                             "min_segment and below >= 0")


def nearest_descriptor_pairs(F: np.ndarray, G: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(source, target) index arrays: every row of F with its k nearest rows of G (L2)."""
    F = np.asarray(F, np.float32)
    G = np.asarray(G, np.float32)
    k = min(k, len(G))
    if len(F) == 0 or k == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    D2 = (F * F).sum(1)[:, None] + (G * G).sum(1)[None] - 2.0 * (F @ G.T)
    nn = np.argpartition(D2, k - 1, axis=1)[:, :k] if k < len(G) else np.tile(np.arange(len(G)), (len(F), 1))
    return np.repeat(np.arange(len(F)), k), nn.ravel().astype(np.int64)


def upright_ransac(P: np.ndarray, Q: np.ndarray, cfg: UprightConfig = UprightConfig()) -> tuple[np.ndarray, int]:
    """The yaw + translation pose (4 x 4, target-from-source) with the most correspondences
    P[i] -> Q[i] within the inlier threshold, and that count (0 and the identity when no pair
    of correspondences passed the length checks)."""
    P = np.asarray(P, np.float64)
    Q = np.asarray(Q, np.float64)
    n = len(P)
    best_T, best = np.eye(4), 0
    if n < 2:
        return best_T, best
    rng = np.random.default_rng(cfg.seed)
    tau, tau2 = cfg.inlier_threshold, cfg.inlier_threshold ** 2
    P32, Q32 = P.astype(np.float32), Q.astype(np.float32)
    scored = drawn = 0
    # Draws are bounded too: on a pair whose lengths never agree the loop must still end.
    while scored < cfg.hypotheses and drawn < 50 * cfg.hypotheses:
        u, v = rng.integers(0, n, 4 * cfg.batch), rng.integers(0, n, 4 * cfg.batch)
        drawn += len(u)
        dp, dq = P[u] - P[v], Q[u] - Q[v]
        lp, lq = np.hypot(dp[:, 0], dp[:, 1]), np.hypot(dq[:, 0], dq[:, 1])
        keep = (np.abs(lp - lq) < 2 * tau) & (lp > cfg.min_segment) & (np.abs(dp[:, 2] - dq[:, 2]) < 2 * tau)
        u, v, dp, dq = u[keep][:cfg.batch], v[keep][:cfg.batch], dp[keep][:cfg.batch], dq[keep][:cfg.batch]
        if len(u) == 0:
            continue
        scored += len(u)
        yaw = np.arctan2(dq[:, 1], dq[:, 0]) - np.arctan2(dp[:, 1], dp[:, 0])
        c, s = np.cos(yaw), np.sin(yaw)
        mp, mq = 0.5 * (P[u] + P[v]), 0.5 * (Q[u] + Q[v])
        t = np.stack([mq[:, 0] - (c * mp[:, 0] - s * mp[:, 1]),
                      mq[:, 1] - (s * mp[:, 0] + c * mp[:, 1]),
                      mq[:, 2] - mp[:, 2]], axis=1)
        # (h, n) squared residuals of every correspondence under every hypothesis; float32
        # is plenty for counting residuals under tau and halves the time.
        c32, s32, t32 = c.astype(np.float32)[:, None], s.astype(np.float32)[:, None], t.astype(np.float32)
        rx = c32 * P32[:, 0] - s32 * P32[:, 1] + t32[:, :1] - Q32[:, 0]
        ry = s32 * P32[:, 0] + c32 * P32[:, 1] + t32[:, 1:2] - Q32[:, 1]
        rz = P32[:, 2] + t32[:, 2:] - Q32[:, 2]
        count = ((rx * rx + ry * ry + rz * rz) < tau2).sum(1)
        h = int(np.argmax(count))
        if count[h] > best:
            best = int(count[h])
            best_T = np.eye(4)
            best_T[:2, :2] = [[c[h], -s[h]], [s[h], c[h]]]
            best_T[:3, 3] = t[h]
    return best_T, best


def upright_coarse(source: Description, target: Description, matches: Matches, cfg: UprightConfig,
                   calibration: InformationCalibration) -> tuple[np.ndarray, RobustFit, np.ndarray] | None:
    """(T, fit over ``matches``, calibrated covariance of T) from the upright hypothesis
    (module docstring), or None when no hypothesis had 3 supporting correspondences;
    ``matches`` are the (mutual) correspondences the clique had."""
    i, j = nearest_descriptor_pairs(source.descriptors, target.descriptors, cfg.neighbours)
    if len(i) == 0:
        return None
    P = source.keypoints[i].astype(np.float64)
    Q = target.keypoints[j].astype(np.float64)
    T, support = upright_ransac(P, Q, cfg)
    if support < 3:
        return None
    # One correspondence per source keypoint (its neighbour nearest under T) for the refit and
    # the covariance, so that a keypoint with both neighbours nearby does not count twice.
    per_row = len(i) // len(source)
    residual = np.linalg.norm(P @ T[:3, :3].T + T[:3, 3] - Q, axis=1).reshape(len(source), per_row)
    pick = np.arange(len(source)) * per_row + residual.argmin(axis=1)
    P1, Q1 = P[pick], Q[pick]
    refit = refit_inliers(P1, Q1, T, RobustConfig(inlier_threshold=cfg.inlier_threshold))
    Pm = source.keypoints[matches.source_idx].astype(np.float64)
    Qm = target.keypoints[matches.target_idx].astype(np.float64)
    on_mutual = np.linalg.norm(Pm @ refit.T[:3, :3].T + refit.T[:3, 3] - Qm, axis=1) < cfg.inlier_threshold
    # "A fit" means what it means for the clique: >= 3 consistent mutual matches (verification's
    # overlap rule replaces the count, never the fit).
    fit = RobustFit(refit.T, on_mutual, bool(on_mutual.sum() >= 3))
    cov = calibration.coarse_covariance(refit.T, P1[refit.inliers], Q1[refit.inliers])
    return refit.T, fit, cov
