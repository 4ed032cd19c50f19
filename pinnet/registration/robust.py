"""Outlier-robust rigid fits over putative correspondences, run before the final SVD.

Two switchable methods (``RobustConfig.method``; ``"none"`` keeps the paper's plain SVD):

``"ransac"``
    Hypotheses from random minimal triplets, a batch at a time: one batched 3x3 SVD
    (:func:`kabsch_batch`) and a (B, s) residual matrix per round. A triplet is only fitted
    when its three edge lengths agree in both clouds within twice the inlier threshold
    (rigid motions keep lengths), which discards most all-outlier samples before any SVD.
    Hypotheses are scored by the truncated-quadratic (MSAC) cost; the best one's inliers
    are refitted by Kabsch, up to ``refits`` times.

``"clique"``
    TEASER-style pairwise consistency: correspondences i, j are compatible when
    ``| ||p_i - p_j|| - ||q_i - q_j|| | < 2 * inlier_threshold``. True correspondences are
    pairwise compatible, so they form a clique in the compatibility graph; a large clique is
    grown greedily (start from the highest-degree node, then repeatedly add the candidate
    compatible with the most remaining candidates; one vectorised step per clique member,
    so the loop is over at most s members, never over points). Kabsch on the clique, then
    the same inlier refit as RANSAC. Deterministic.

Both return a :class:`RobustFit` (T, inlier mask); fewer than ``min_inliers`` inliers means
there is no fit (``ok`` False). Verification asks for more (``min_correspondence_inliers``).

The default is ``"clique"``: with FPFH's mutual matches on simulated HDL-64 loop pairs it gave
a usable coarse pose (RE < 5 deg, TE < 1 m) for 40/40 pairs against RANSAC's 38/40 (worlds
101-102), and after GICP a recall of 100 % against 95-97 % (30-40 pairs of worlds 150-157,
``bench/registration_speed.py``), at the same cost (5-10 ms for s = 256).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from .kabsch import kabsch, kabsch_batch

RobustMethod = Literal["none", "ransac", "clique"]


@dataclass(frozen=True)
class RobustConfig:
    method: RobustMethod = "clique"
    inlier_threshold: float = 0.6     # m, correspondence residual counted as inlier
    iterations: int = 4000            # RANSAC triplets drawn (before the edge-length check)
    batch: int = 2000                 # triplets scored per vectorised round
    min_inliers: int = 3              # fewer: no fit (verification has its own, higher, threshold)
    refits: int = 2                   # inlier re-evaluation + Kabsch rounds after the best hypothesis
    seed: int = 0                     # RANSAC's generator (deterministic by default)


@dataclass(frozen=True)
class RobustFit:
    T: np.ndarray          # (4, 4) target-from-source
    inliers: np.ndarray    # (s,) bool over the correspondences
    ok: bool               # enough inliers to trust the fit

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def refit_inliers(P: np.ndarray, Q: np.ndarray, T: np.ndarray, cfg: RobustConfig) -> RobustFit:
    """The correspondences within the inlier threshold of T, refitted by Kabsch up to
    ``cfg.refits`` times (until the inlier set stops changing)."""
    inl = np.linalg.norm(P @ T[:3, :3].T + T[:3, 3] - Q, axis=1) < cfg.inlier_threshold
    for _ in range(cfg.refits):
        if inl.sum() < 3:
            break
        T = kabsch(P[inl], Q[inl])
        new = np.linalg.norm(P @ T[:3, :3].T + T[:3, 3] - Q, axis=1) < cfg.inlier_threshold
        if np.array_equal(new, inl):
            break
        inl = new
    return RobustFit(T, inl, bool(inl.sum() >= max(cfg.min_inliers, 3)))


def ransac(P: np.ndarray, Q: np.ndarray, cfg: RobustConfig = RobustConfig()) -> RobustFit:
    """Batched RANSAC over correspondences P[i] <-> Q[i] (k, 3)."""
    P = np.asarray(P, np.float64)
    Q = np.asarray(Q, np.float64)
    k = len(P)
    if k < 3:
        return RobustFit(np.eye(4), np.zeros(k, bool), False)
    rng = np.random.default_rng(cfg.seed)
    tau2 = cfg.inlier_threshold ** 2
    best_cost, best_T = np.inf, np.eye(4)
    drawn = 0
    while drawn < cfg.iterations:
        b = min(cfg.batch, cfg.iterations - drawn)
        drawn += b
        idx = rng.integers(0, k, size=(b, 3))
        idx = idx[(idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])]
        Ps, Qs = P[idx], Q[idx]                                   # (b, 3, 3)
        eP = np.linalg.norm(Ps - np.roll(Ps, 1, axis=1), axis=2)  # the triangle's 3 edges
        eQ = np.linalg.norm(Qs - np.roll(Qs, 1, axis=1), axis=2)
        # Three inliers (residuals < tau each) have edges agreeing within 2 tau; tiny triangles
        # give ill-conditioned rotations.
        good = np.all(np.abs(eP - eQ) < 2.0 * cfg.inlier_threshold, axis=1) & (eP.min(1) > cfg.inlier_threshold)
        if not good.any():
            continue
        T = kabsch_batch(Ps[good], Qs[good])                      # (h, 4, 4)
        r2 = ((np.einsum("hij,kj->hki", T[:, :3, :3], P) + T[:, None, :3, 3] - Q[None]) ** 2).sum(-1)
        cost = np.minimum(r2, tau2).sum(1)                        # MSAC
        j = int(np.argmin(cost))
        if cost[j] < best_cost:
            best_cost, best_T = float(cost[j]), T[j]
    if not np.isfinite(best_cost):
        return RobustFit(np.eye(4), np.zeros(k, bool), False)
    return refit_inliers(P, Q, best_T, cfg)


def compatibility(P: np.ndarray, Q: np.ndarray, tolerance: float) -> np.ndarray:
    """(k, k) bool: pairs of correspondences whose point-to-point distances agree within tolerance."""
    dP = np.linalg.norm(P[:, None] - P[None], axis=2)
    dQ = np.linalg.norm(Q[:, None] - Q[None], axis=2)
    C = np.abs(dP - dQ) < tolerance
    np.fill_diagonal(C, False)
    return C


def greedy_clique(C: np.ndarray) -> np.ndarray:
    """Indices of a large clique of the boolean adjacency matrix C (greedy, deterministic)."""
    k = len(C)
    if k == 0:
        return np.zeros(0, np.int64)
    Ci = C.astype(np.int32)
    seed = int(np.argmax(Ci.sum(1)))
    clique = [seed]
    cand = C[seed].copy()
    while cand.any():
        # The candidate compatible with the most other candidates keeps the clique growable.
        score = np.where(cand, Ci @ cand.astype(np.int32), -1)
        j = int(np.argmax(score))
        clique.append(j)
        cand &= C[j]
        cand[j] = False
    return np.asarray(clique, np.int64)


def clique_fit(P: np.ndarray, Q: np.ndarray, cfg: RobustConfig = RobustConfig()) -> RobustFit:
    """Kabsch on a greedy maximum clique of pairwise-consistent correspondences, then refit."""
    P = np.asarray(P, np.float64)
    Q = np.asarray(Q, np.float64)
    k = len(P)
    if k < 3:
        return RobustFit(np.eye(4), np.zeros(k, bool), False)
    members = greedy_clique(compatibility(P, Q, 2.0 * cfg.inlier_threshold))
    if len(members) < 3:
        return RobustFit(np.eye(4), np.zeros(k, bool), False)
    return refit_inliers(P, Q, kabsch(P[members], Q[members]), cfg)


def robust_fit(P: np.ndarray, Q: np.ndarray, cfg: RobustConfig = RobustConfig()) -> RobustFit:
    """Dispatch on ``cfg.method``; ``"none"`` is the paper's plain SVD over all correspondences."""
    P = np.asarray(P, np.float64)
    Q = np.asarray(Q, np.float64)
    if cfg.method == "ransac":
        return ransac(P, Q, cfg)
    if cfg.method == "clique":
        return clique_fit(P, Q, cfg)
    if cfg.method == "none":
        if len(P) < 3:
            return RobustFit(np.eye(4), np.zeros(len(P), bool), False)
        return RobustFit(kabsch(P, Q), np.ones(len(P), bool), True)
    raise ValueError(f"unknown robust method {cfg.method!r}; choose none, ransac or clique")
