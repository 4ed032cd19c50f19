"""Scan Context (Kim & Kim, IROS 2018) as a place-recognition baseline, written from the paper.

Descriptor
    A (rings x sectors) = (20 x 60) polar grid in the sensor's x-y plane out to ``max_radius``
    (80 m); ring ``r`` covers radii [r, r+1) * max_radius / rings, sector ``s`` covers azimuths
    [s, s+1) * 2 pi / sectors counter-clockwise from +x. A cell holds the maximum height of its
    points, ``max(0, z + lidar_height)``: the sensor-height offset (2 m by default, the value
    used by the authors' release; KITTI's HDL-64 sits at 1.73 m) puts the ground near 0+, and
    the clip at 0 makes "empty" (0) the lowest possible value so the cosine distance is not
    fooled by negative heights. Points at or beyond ``max_radius`` are dropped.

    Binning is one vectorised pass: ``np.maximum.at`` on the flat cell index. Measured on 120k
    float32 points (numpy 2.4, 2 shared cores): the scatter takes ~0.16 ms against ~8 ms for a
    sort-based ``argsort`` + ``np.maximum.reduceat`` reduction (kept as ``_descriptor_sorted``
    to cross-check); a whole ``describe`` (~1.5-2.5 ms) is dominated by the polar coordinates.

Retrieval
    1. Ring key: per-ring mean of the cells (the authors' release; the paper's text uses the
       ring occupancy ratio, available as ``ring_key="occupancy"``). Rotation-invariant, so it
       shortlists ``candidates`` (10) frames by L2 distance. The key index is a faiss
       ``IndexFlatL2`` searched with an ``IDSelectorRange`` over the searchable prefix: exact,
       incremental, and no periodic tree rebuild (a KD-tree over a growing database would need
       one, and a stale tree changes which frames are excluded). ``key_index="numpy"`` does the
       same brute-force search without faiss.
    2. Re-ranking: the exact distance ``min over the 60 circular column shifts of the mean
       column cosine distance``, vectorised over candidates and shifts. Column pairs where
       either column is empty are left out of the mean (cosine undefined; as in the authors'
       release), and a pair of scans with no overlapping columns has distance 1. The paper's
       fast variant pre-aligns with a sector key and searches few shifts; here all shifts
       are searched, so the result is the exact minimum.
    3. Exclusion: a query searches the frames added before it except the last ``exclude``
       (50): query the frame *before* adding it, and frame ``i`` searches ``j < i - 50``,
       the same rule as ``pinnet detect-loops`` and :mod:`pinnet.evaluation`.

Yaw
    The best shift ``k`` means query column ``(c + k) mod 60`` matches candidate column ``c``,
    i.e. the query sees the scene rotated by ``+k`` sectors. The returned yaw is that of the
    match-from-query transform (rotating query points by it about z aligns them with the
    match, the ``T`` convention of the contract): ``-k * 2 pi / 60`` wrapped to (-pi, pi].
    Its resolution is one sector (6 deg).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from pinnet.evaluation.results_io import LoopResult

__all__ = [
    "ScanContextConfig",
    "ScanContext",
    "ScanContextMatch",
    "scan_context_descriptor",
    "scan_context_distance",
    "detect_loops",
    "to_loop_results",
]


@dataclass(frozen=True)
class ScanContextConfig:
    rings: int = 20
    sectors: int = 60
    max_radius: float = 80.0  # m
    lidar_height: float = 2.0  # m, added to z so cell heights are >= 0 (see module docstring)
    candidates: int = 10  # ring-key shortlist size
    exclude: int = 50  # most recent frames never matched
    ring_key: Literal["mean", "occupancy"] = "mean"
    key_index: Literal["faiss", "numpy"] = "faiss"

    def __post_init__(self) -> None:
        if self.rings < 1 or self.sectors < 1:
            raise ValueError(f"rings and sectors must be >= 1, got {self.rings}, {self.sectors}")
        if not self.max_radius > 0:
            raise ValueError(f"max_radius must be > 0, got {self.max_radius}")
        if self.candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {self.candidates}")
        if self.exclude < 0:
            raise ValueError(f"exclude must be >= 0, got {self.exclude}")
        if self.ring_key not in ("mean", "occupancy"):
            raise ValueError(f"ring_key must be 'mean' or 'occupancy', got {self.ring_key!r}")
        if self.key_index not in ("faiss", "numpy"):
            raise ValueError(f"key_index must be 'faiss' or 'numpy', got {self.key_index!r}")


@dataclass(frozen=True)
class ScanContextMatch:
    """Best match of one query frame; ``match`` None (distance inf) when nothing is searchable."""

    query: int
    match: int | None
    distance: float
    yaw_rad: float  # yaw of match-from-query


def _polar_cells(points: np.ndarray, cfg: ScanContextConfig) -> tuple[np.ndarray, np.ndarray]:
    """Flat cell index and clipped height of every point inside ``max_radius``."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (N, 3) or (N, 4), got shape {pts.shape}")
    if not np.issubdtype(pts.dtype, np.floating):
        pts = pts.astype(np.float64)
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    r2 = x * x + y * y
    # Comparing squared radii (NaN compares False) drops far and non-finite points before
    # any trigonometry.
    keep = (r2 < cfg.max_radius**2) & np.isfinite(z)
    x, y, z, r2 = x[keep], y[keep], z[keep], r2[keep]
    ring = np.minimum((np.sqrt(r2) * (cfg.rings / cfg.max_radius)).astype(np.intp), cfg.rings - 1)
    theta = np.arctan2(y, x)
    theta = np.where(theta < 0, theta + 2 * np.pi, theta)
    sector = np.minimum((theta * (cfg.sectors / (2 * np.pi))).astype(np.intp), cfg.sectors - 1)
    height = np.maximum(z.astype(np.float64) + cfg.lidar_height, 0.0)
    return ring * cfg.sectors + sector, height


def scan_context_descriptor(points: np.ndarray, config: ScanContextConfig | None = None) -> np.ndarray:
    """The (rings, sectors) Scan Context of one scan (N, 3|4) in the sensor frame."""
    cfg = config or ScanContextConfig()
    cell, height = _polar_cells(points, cfg)
    desc = np.zeros(cfg.rings * cfg.sectors)
    np.maximum.at(desc, cell, height)  # empty cells stay 0
    return desc.reshape(cfg.rings, cfg.sectors)


def _descriptor_sorted(points: np.ndarray, config: ScanContextConfig | None = None) -> np.ndarray:
    """Same as :func:`scan_context_descriptor` by sort + reduceat (kept to cross-check/benchmark)."""
    cfg = config or ScanContextConfig()
    cell, height = _polar_cells(points, cfg)
    desc = np.zeros(cfg.rings * cfg.sectors)
    if len(cell):
        order = np.argsort(cell, kind="stable")
        cs, hs = cell[order], height[order]
        starts = np.flatnonzero(np.concatenate([[True], cs[1:] != cs[:-1]]))
        desc[cs[starts]] = np.maximum.reduceat(hs, starts)
    return desc.reshape(cfg.rings, cfg.sectors)


def scan_context_distance(query: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact shift-minimised distance of ``query`` (R, S) to ``candidates`` (K, R, S) or (R, S).

    Returns ``(distances (K,), best_shift (K,))`` with distances in [0, 1] (cell values are
    >= 0, so cosines are too). Shift ``k`` pairs query column ``(c + k) % S`` with candidate
    column ``c``; ties go to the smallest shift.
    """
    q = np.asarray(query, dtype=np.float64)
    c = np.asarray(candidates, dtype=np.float64)
    if c.ndim == 2:
        c = c[None]
    if q.ndim != 2 or c.shape[1:] != q.shape:
        raise ValueError(f"query {q.shape} and candidates {c.shape} do not match")
    n_sec = q.shape[1]
    qn = np.linalg.norm(q, axis=0)  # (S,)
    cn = np.linalg.norm(c, axis=1)  # (K, S)
    qu = q / np.where(qn > 0, qn, 1.0)
    cu = c / np.where(cn > 0, cn, 1.0)[:, None, :]
    # cos[k, a, b] = cosine between query column a and candidate k's column b (a batched
    # matmul: ~10x faster than the equivalent einsum here).
    cos = np.matmul(qu.T[None], cu)
    cols = np.arange(n_sec)
    a_idx = (cols[None, :] + cols[:, None]) % n_sec  # [shift, column] -> query column
    sims = cos[:, a_idx, cols[None, :]]  # (K, shift, column)
    valid = (qn > 0)[a_idx][None] & (cn > 0)[:, None, :]  # (K, shift, column)
    n_valid = valid.sum(axis=2)
    total = np.where(valid, 1.0 - sims, 0.0).sum(axis=2)
    # clip: rounding can push a cosine of identical columns a hair above 1
    dist = np.clip(np.where(n_valid > 0, total / np.maximum(n_valid, 1), 1.0), 0.0, 1.0)
    best = np.argmin(dist, axis=1)
    return dist[np.arange(len(c)), best], best


def _shift_to_yaw(shift: int, sectors: int) -> float:
    yaw = -2.0 * math.pi * shift / sectors
    return math.atan2(math.sin(yaw), math.cos(yaw))  # wrap to (-pi, pi]


class ScanContext:
    """An incremental Scan Context database: ``describe`` -> ``query`` -> ``add`` per frame."""

    def __init__(self, config: ScanContextConfig | None = None) -> None:
        self._cfg = config or ScanContextConfig()
        cfg = self._cfg
        self._n = 0
        self._descs = np.zeros((64, cfg.rings, cfg.sectors))
        self._keys = np.zeros((64, cfg.rings), dtype=np.float32)
        self._faiss_index: Any = None
        self._faiss: Any = None
        if cfg.key_index == "faiss":
            import faiss  # lazy: only this backend needs it

            self._faiss = faiss
            self._faiss_index = faiss.IndexFlatL2(cfg.rings)

    @property
    def config(self) -> ScanContextConfig:
        return self._cfg

    def __len__(self) -> int:
        return self._n

    def describe(self, points: np.ndarray) -> np.ndarray:
        """(rings, sectors) descriptor of a scan (N, 3|4) in the sensor frame."""
        return scan_context_descriptor(points, self._cfg)

    def ring_key(self, desc: np.ndarray) -> np.ndarray:
        """Rotation-invariant (rings,) key of a descriptor."""
        d = self._check_desc(desc)
        key = d.mean(axis=1) if self._cfg.ring_key == "mean" else (d > 0).mean(axis=1)
        return key.astype(np.float32)

    def _check_desc(self, desc: np.ndarray) -> np.ndarray:
        d = np.asarray(desc, dtype=np.float64)
        shape = (self._cfg.rings, self._cfg.sectors)
        if d.shape != shape:
            raise ValueError(f"descriptor must be {shape}, got {d.shape}")
        return d

    def add(self, desc: np.ndarray) -> int:
        """Append a descriptor; returns its frame index."""
        d = self._check_desc(desc)
        key = self.ring_key(d)
        if self._n == len(self._descs):  # amortised O(1) growth
            self._descs = np.concatenate([self._descs, np.zeros_like(self._descs)])
            self._keys = np.concatenate([self._keys, np.zeros_like(self._keys)])
        self._descs[self._n] = d
        self._keys[self._n] = key
        if self._faiss_index is not None:
            self._faiss_index.add(key[None])
        self._n += 1
        return self._n - 1

    def _shortlist(self, key: np.ndarray, n_search: int) -> np.ndarray:
        k = min(self._cfg.candidates, n_search)
        if self._faiss_index is not None:
            params = self._faiss.SearchParameters(sel=self._faiss.IDSelectorRange(0, n_search))
            _, idx = self._faiss_index.search(key[None], k, params=params)
            idx = idx[0]
            return idx[idx >= 0].astype(np.int64)
        diff = self._keys[:n_search].astype(np.float64) - key.astype(np.float64)
        d2 = np.einsum("ij,ij->i", diff, diff)
        if k < n_search:
            return np.argpartition(d2, k - 1)[:k].astype(np.int64)
        return np.arange(n_search, dtype=np.int64)

    def query(self, desc: np.ndarray, exclude_last: int | None = None) -> tuple[int | None, float, float]:
        """Best match among all but the last ``exclude_last`` (default ``config.exclude``) frames.

        Returns ``(index | None, distance, yaw_rad)``; ``(None, inf, 0.0)`` when no frame is
        searchable. Ties in distance go to the lower frame index.
        """
        d = self._check_desc(desc)
        exclude = self._cfg.exclude if exclude_last is None else int(exclude_last)
        if exclude < 0:
            raise ValueError(f"exclude_last must be >= 0, got {exclude}")
        n_search = self._n - exclude
        if n_search <= 0:
            return None, math.inf, 0.0
        cand = np.sort(self._shortlist(self.ring_key(d), n_search))
        dist, shift = scan_context_distance(d, self._descs[cand])
        best = int(np.argmin(dist))  # first minimum = lowest index (cand is sorted)
        return int(cand[best]), float(dist[best]), _shift_to_yaw(int(shift[best]), self._cfg.sectors)


def detect_loops(
    scans: Iterable[np.ndarray],
    config: ScanContextConfig | None = None,
) -> list[ScanContextMatch]:
    """Run Scan Context over a sequence of scans: frame ``i`` is matched against ``j < i - exclude``.

    ``scans`` may be a lazy iterable; only descriptors are kept in memory.
    """
    sc = ScanContext(config)
    out: list[ScanContextMatch] = []
    for i, points in enumerate(scans):
        desc = sc.describe(points)
        match, distance, yaw = sc.query(desc)
        sc.add(desc)
        out.append(ScanContextMatch(i, match, distance, yaw))
    return out


def to_loop_results(matches: Iterable[ScanContextMatch]) -> list[LoopResult]:
    """Contract-shaped results (``T`` null: Scan Context estimates only a yaw)."""
    return [LoopResult(query=m.query, match=m.match, distance=m.distance, T=None) for m in matches]
