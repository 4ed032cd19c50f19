"""Scoring every window of a descriptor map against one query description, in batches.

Per window w (descriptors G_w, keypoints Q_w in the map frame) and the query (F, P):

* ``distance``: the paper's inter-scan distance d(P, M_w) (eq. 3): mean of the s smallest
  entries of D = ||f_i - g_j||. Exact: the s-th smallest row minimum bounds the s-th
  smallest entry, so only the entries under that bound are sorted.
* ``mutual``: the number of mutual nearest neighbours (i's nearest in G_w is j and j's nearest
  among F is i).
* ``support``: geometric consistency of the ``top_matches`` best mutual matches: two matches
  (i, j), (k, l) agree when ``| ||p_i - p_k|| - ||q_j - q_l|| | < tolerance`` (rigid motions
  keep lengths); the support is the largest number of matches one match agrees with -- the
  seed degree of the robust step's consistency clique (``pinnet.registration.robust``), at a
  fraction of its cost.

Why ``support`` exists: with FPFH, eq. 3 hardly tells places apart (a handcrafted 33-bin
histogram makes every street look alike), which is what the paper's learned descriptors fix.
Measured on validation world 100 (312 windows, 30 queries; a window counts as right when its
coarse pose is within 5 deg / 1 m): the first right window ranked 0 for 0 of 30 queries by
eq. 3 (median rank 60), and 20 of 30 by ``support`` (26 of 30 within the top 3).

Cost is one matmul of the query against every window's descriptors (batched, float32) and a
few passes over the resulting distance block; ``chunk_entries`` bounds the block (memory).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pinnet.description import Description


@dataclass(frozen=True)
class ScoringConfig:
    s: int = 256                        # eq. 3's s (the paper's)
    top_matches: int = 128              # mutual matches per window whose consistency is counted
    tolerance: float = 1.2              # m, 2 x the robust step's inlier threshold
    chunk_entries: int = 24_000_000     # query x window keypoint pairs per batch (~100 MB float32)

    def __post_init__(self) -> None:
        if self.s < 1 or self.top_matches < 2 or self.tolerance <= 0 or self.chunk_entries < 1:
            raise ValueError(f"invalid ScoringConfig {self}")


@dataclass(frozen=True)
class WindowScores:
    distance: np.ndarray    # (W,) float64, eq. 3 (inf for an empty window)
    mutual: np.ndarray      # (W,) int64
    support: np.ndarray     # (W,) int64


_PAD = 1e6  # squared distance of padding entries: never a nearest neighbour


def _eq3(D2: np.ndarray, rowmin: np.ndarray, s: int) -> np.ndarray:
    """Eq. 3 per window of a (c, k, m) block of squared distances (padding >= _PAD); ``rowmin``
    (c, m) the minimum over each query keypoint's entries."""
    c, k, m = D2.shape
    flat = D2.reshape(c, -1)
    out = np.full(c, np.inf)
    if s <= m:
        bound = np.partition(rowmin, s - 1, axis=1)[:, s - 1]
    else:   # fewer query keypoints than s: the bound from all entries (rare: tiny scans)
        kth = min(s, flat.shape[1]) - 1
        bound = np.partition(flat, kth, axis=1)[:, kth]
    w, pos = np.nonzero(flat <= bound[:, None])
    vals = flat[w, pos]
    keep = vals < _PAD
    w, vals = w[keep], np.maximum(vals[keep], 0.0)
    order = np.lexsort((vals, w))
    w, vals = w[order], vals[order]
    first = np.searchsorted(w, np.arange(c))
    take = (np.arange(len(w)) - first[w]) < s
    sums = np.bincount(w[take], np.sqrt(vals[take]), minlength=c)
    counts = np.bincount(w[take], minlength=c)
    ok = counts > 0
    out[ok] = sums[ok] / counts[ok]
    return out


def _augmented(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows [-2 f, 1, |f|^2] and [g, |g|^2, 1] -- one matmul of the two gives |f - g|^2 directly."""
    F = np.asarray(F, dtype=np.float32)
    f2 = (F * F).sum(1, keepdims=True)
    one = np.ones_like(f2)
    return np.hstack([-2.0 * F, one, f2]), np.hstack([F, f2, one])


def score_windows(query: Description, keypoints: np.ndarray, descriptors: np.ndarray, offsets: np.ndarray,
                  config: ScoringConfig = ScoringConfig(), with_distance: bool = True,
                  windows: np.ndarray | None = None, max_keypoints: int | None = None) -> WindowScores:
    """Scores of windows (rows ``offsets[w]:offsets[w + 1]`` of the map's keypoints (K, 3) and
    descriptors (K, D), most salient first) against ``query`` (keypoints in its own frame).

    ``windows``: score only these (the others keep inf / 0); ``max_keypoints``: use each
    window's first (most salient) rows only; ``with_distance=False`` skips eq. 3 (a third of
    the time) when the ranking does not need it.
    """
    cfg = config
    W = len(offsets) - 1
    ids = np.arange(W) if windows is None else np.asarray(windows, dtype=np.int64)
    m = len(query)
    dist = np.full(W, np.inf)
    mutual = np.zeros(W, np.int64)
    support = np.zeros(W, np.int64)
    if m == 0 or len(ids) == 0:
        return WindowScores(dist, mutual, support)
    Fa, _ = _augmented(query.descriptors)                                 # (m, D + 2)
    P = query.keypoints.astype(np.float64)
    dP = np.linalg.norm(P[:, None] - P[None], axis=2)
    counts = np.diff(offsets)[ids]
    if max_keypoints is not None:
        counts = np.minimum(counts, max_keypoints)
    n_top = min(cfg.top_matches, m)
    arange_m = np.arange(m)
    i0 = 0
    while i0 < len(ids):
        c = max(1, min(len(ids) - i0, cfg.chunk_entries // max(m * int(counts[i0:].max()), 1)))
        ws, cnt = ids[i0:i0 + c], counts[i0:i0 + c]
        k = max(int(cnt.max()), 1)
        # The chunk's windows as one padded (c * k) block; padding rows get |g|^2 = _PAD.
        col = np.arange(k)
        valid = col[None, :] < cnt[:, None]                               # (c, k)
        rows = np.where(valid, offsets[ws][:, None] + col[None, :], 0).reshape(-1)
        _, Ga = _augmented(descriptors[rows])                             # (c * k, D + 2)
        Ga[~valid.reshape(-1), :-2] = 0.0
        Ga[~valid.reshape(-1), -2] = _PAD
        # Both layouts from their own matmul, so both nearest-neighbour searches are contiguous.
        Dkm = (Ga @ Fa.T).reshape(c, k, m)                               # [w, j, i] = |f_i - g_j|^2
        Dmk = (Fa @ Ga.T).reshape(m, c, k)                               # [i, w, j]
        best_t = Dmk.argmin(2).T                                          # (c, m) window kp per query kp
        rowmin = np.take_along_axis(Dmk, best_t.T[:, :, None], 2)[:, :, 0].T   # (c, m)
        best_s = Dkm.argmin(2)                                            # (c, k) query kp per window kp
        is_mutual = (np.take_along_axis(best_s, best_t, 1) == arange_m[None]) & (rowmin < _PAD / 2)
        mutual[ws] = is_mutual.sum(1)
        if with_distance:
            dist[ws] = _eq3(Dkm, rowmin, cfg.s)
        # Consistency of the best mutual matches.
        val = np.where(is_mutual, rowmin, np.inf)
        top = (np.argpartition(val, n_top - 1, axis=1)[:, :n_top] if n_top < m
               else np.broadcast_to(arange_m, (c, m)))
        ok = np.isfinite(np.take_along_axis(val, top, 1))                 # (c, n)
        tgt = offsets[ws][:, None] + np.take_along_axis(best_t, top, 1)
        Q = keypoints[tgt].astype(np.float64)                             # (c, n, 3)
        dQ = np.linalg.norm(Q[:, :, None] - Q[:, None, :], axis=3)
        agree = np.abs(dP[top[:, :, None], top[:, None, :]] - dQ) < cfg.tolerance
        agree &= ok[:, :, None] & ok[:, None, :]
        n = agree.shape[1]
        agree[:, np.arange(n), np.arange(n)] = False
        support[ws] = agree.sum(2).max(1)
        i0 += c
    return WindowScores(dist, mutual, support)
