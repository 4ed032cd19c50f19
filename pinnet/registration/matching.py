"""Descriptor matching: the paper's inter-scan distance (eq. 3) and its correspondences.

``D_ij = ||f_i - g_j||`` between the source's descriptors ``F`` (m, d) and the target's ``G``
(n, d); ``d(P, Q)`` is the mean of the ``s`` (256) smallest entries of ``D``, and those same
``s`` entries are the keypoint correspondences handed to the SVD.

Duplicates. The paper takes the s smallest *entries* of D and says nothing about a keypoint
appearing in several of them, so ``match_descriptors``' default ``mode="topk"`` allows it
(one source keypoint may pair with several similar target keypoints). Two variants sit behind the
``mode`` switch for the correspondences only; ``distance`` is always eq. (3):

* ``"row_unique"``: each source keypoint contributes at most its best match, then the s best
  rows are kept (no source keypoint repeats; a target keypoint may).
* ``"mutual"``: only mutual nearest neighbours (i's best is j and j's best is i), the s best
  of those (may be fewer than s). One-to-one by construction.

Measured with FPFH (33-d, the 1000 most curved keypoints per scan) and s = 256, the
fraction of the s pairs that are geometrically right (< 1 m under the true pose) was
topk / row_unique / mutual = 0.11 / 0.15 / 0.20 on simulated HDL-64 loop pairs (and
0.50 / 0.54 / 0.51 on the easy real pair). What it does to the coarse pose, on 40 simulated
HDL-64 loop pairs (validation worlds 101 campus and 102 industrial; success = RE < 5 deg, TE < 1 m before GICP):

    topk + plain SVD 0/40, topk + RANSAC 14/40, row_unique + RANSAC 33/40,
    mutual + RANSAC 38/40, mutual + clique 40/40

so the engine's default (``RegistrationConfig``) is ``mutual`` (+ the consistency clique, ``robust.py``); the paper's
``topk`` + plain SVD stays available as ``RegistrationConfig.paper()``. With a handcrafted
33-d descriptor, planar points have near-identical histograms and one of them pairs with
dozens of others, which is what the one-to-one variants remove.

``D^2`` is one BLAS matmul, ``max(|f|^2 + |g|^2 - 2 f.g, 0)`` in float32; the s smallest
entries come from a bound (the s-th smallest row minimum) and an ``argpartition`` of the
entries under it -- O(mn) compares, no full sort -- and only those s get a square root.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

MatchMode = Literal["topk", "row_unique", "mutual"]
MATCH_MODES: tuple[str, ...] = ("topk", "row_unique", "mutual")
DEFAULT_S = 256  # the paper's s (section IV-A)


@dataclass(frozen=True)
class Matches:
    """Correspondences between a source and a target keypoint set, best first."""

    source_idx: np.ndarray   # (s,) int64 into the source keypoints
    target_idx: np.ndarray   # (s,) int64 into the target keypoints
    distances: np.ndarray    # (s,) float32 descriptor distances, ascending
    distance: float          # d(P, Q), eq. (3): mean of the s smallest entries of D

    def __len__(self) -> int:
        return len(self.source_idx)


def squared_descriptor_distances(f: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances (m, n) float32 between descriptor rows of f (m, d) and g (n, d)."""
    f = np.ascontiguousarray(f, dtype=np.float32)
    g = np.ascontiguousarray(g, dtype=np.float32)
    if f.ndim != 2 or g.ndim != 2 or f.shape[1] != g.shape[1]:
        raise ValueError(f"descriptor sets must be (m, d) and (n, d), got {f.shape} and {g.shape}")
    d2 = f @ g.T
    d2 *= -2.0
    d2 += (f * f).sum(1)[:, None]
    d2 += (g * g).sum(1)[None, :]
    return np.maximum(d2, 0.0, out=d2)


def descriptor_distances(f: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Euclidean distance matrix D (m, n) float32, ``D_ij = ||f_i - g_j||``."""
    return np.sqrt(squared_descriptor_distances(f, g))


def _smallest(values: np.ndarray, s: int) -> np.ndarray:
    """Indices of the s smallest entries of a 1-d array, ascending (stable for ties)."""
    s = min(s, len(values))
    if s <= 0:
        return np.zeros(0, np.int64)
    idx = np.argpartition(values, s - 1)[:s] if s < len(values) else np.arange(len(values))
    return idx[np.argsort(values[idx], kind="stable")]


def _smallest_entries(D2: np.ndarray, s: int) -> np.ndarray:
    """Flat indices of the s smallest entries of a 2-d array, ascending.

    The s-th smallest row minimum bounds the s-th smallest entry from above (the row minima
    are s distinct entries), so only entries under that bound are partitioned: a compare
    pass instead of an argpartition over all m x n entries (2000 x 2000: ~5 ms against ~60).
    """
    m, n = D2.shape
    if s >= m * n:
        return _smallest(D2.ravel(), s)
    if s <= m:
        bound = np.partition(D2.min(1), s - 1)[s - 1]
        cand = np.flatnonzero(D2 <= bound)
    else:
        cand = np.arange(m * n)
    return cand[_smallest(D2.ravel()[cand], s)]


def inter_scan_distance(f: np.ndarray, g: np.ndarray, s: int = DEFAULT_S) -> float:
    """d(P, Q), eq. (3): mean of the s smallest descriptor distances (inf for an empty set)."""
    D2 = squared_descriptor_distances(f, g)
    if D2.size == 0:
        return float("inf")
    return float(np.sqrt(D2.ravel()[_smallest_entries(D2, s)]).mean())


def match_descriptors(f: np.ndarray, g: np.ndarray, s: int = DEFAULT_S, mode: MatchMode = "topk") -> Matches:
    """The inter-scan distance and the s correspondences of ``mode`` (see the module docstring)."""
    if mode not in MATCH_MODES:
        raise ValueError(f"unknown match mode {mode!r}; choose one of {MATCH_MODES}")
    # Squared distances order the same way; the square root is taken of the s picked only.
    D2 = squared_descriptor_distances(f, g)
    m, n = D2.shape
    if m == 0 or n == 0:
        e = np.zeros(0, np.int64)
        return Matches(e, e, np.zeros(0, np.float32), float("inf"))
    top = _smallest_entries(D2, s)
    distance = float(np.sqrt(D2.ravel()[top]).mean())
    if mode == "topk":
        src, tgt = top // n, top % n
    else:
        best_t = D2.argmin(1)
        src = np.arange(m)
        if mode == "mutual":
            best_s = D2.argmin(0)
            src = src[best_s[best_t] == src]
        src = src[_smallest(D2[src, best_t[src]], s)]
        tgt = best_t[src]
    return Matches(src.astype(np.int64), tgt.astype(np.int64), np.sqrt(D2[src, tgt]).astype(np.float32), distance)
