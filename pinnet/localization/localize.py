"""Single-shot localisation of one scan in a descriptor map (paper, section IV-E).

    loc = Localizer(DescriptorMap.load("map.npz"))
    r = loc.localize(scan)          # r.T: map-from-scan (4, 4), or None when not localisable

Steps, per query scan (no prior pose, no pose file):

1. Describe the scan, cropped to the submap radius (the map's describer and settings).
2. Score every window of the map (``scoring.score_windows``): eq. 3's d(P, M_i) and the
   geometric support of the mutual matches.
3. Rank: ``ranking="distance"`` is the paper's argmin of d(P, M_i); ``"consistency"`` ranks by
   support (see ``scoring``: with FPFH, eq. 3 does not tell places apart). The ``shortlist``
   best windows get the registration's coarse step (mutual matches -> consistency clique ->
   SVD, ``pinnet.registration``), and the ``candidates`` (3, the paper's) with the most
   consistent correspondences -- with ``"distance"``, the 3 smallest d -- go on.
4. Each candidate: GICP of the scan against the dense map around the coarse pose, then the
   inlier ratio of dense correspondences (fraction of the scan's structure voxels with a map
   point within ``inlier_radius``; ``pinnet.registration.gicp.inlier_ratio``).
5. The candidate with the highest inlier ratio wins; below ``min_inlier_ratio`` the scan is
   declared non-localisable (T None).

``min_inlier_ratio``: see :class:`LocalizationConfig`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from pinnet.description import Describer, Description
from pinnet.registration import GicpConfig, RegistrationConfig, coarse_from_matches, gicp_refine, inlier_ratio
from pinnet.registration import match_descriptors, prepare_cloud

from .describers import describer_from_spec
from .descriptor_map import DescriptorMap
from .scoring import ScoringConfig, score_windows


@dataclass(frozen=True)
class LocalizationConfig:
    """How a query is matched, registered and accepted.

    ``min_inlier_ratio``: chosen on validation worlds; the measurements are in
    docs/LOCALIZATION.md and ``bench/localization.py --tune``.
    """

    ranking: str = "consistency"          # "consistency" or "distance" (the paper's argmin of eq. 3)
    score_keypoints: int = 500            # most salient keypoints per window (and query) in the scoring
    search: str = "auto"                  # "exhaustive", "coarse_to_fine", or "auto" (the latter above
    exhaustive_limit: int = 2000          #   this many windows)
    coarse_spacing: float = 30.0          # m between the windows of the coarse level
    coarse_keep: int = 8                  # coarse windows whose neighbourhoods are searched in full
    shortlist: int = 12                   # windows that get the coarse registration
    candidates: int = 3                   # windows that get GICP + the dense inlier ratio (the paper's 3)
    min_inlier_ratio: float = 0.5         # below: not localisable
    inlier_radius: float = 0.5            # m, a dense correspondence
    target_margin: float = 15.0           # m added to the submap radius when cropping the map for GICP
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    gicp: GicpConfig = field(default_factory=lambda: GicpConfig(max_correspondence_distances=(2.0, 1.0)))

    def __post_init__(self) -> None:
        if self.ranking not in ("consistency", "distance"):
            raise ValueError(f"ranking must be 'consistency' or 'distance', got {self.ranking!r}")
        if self.search not in ("auto", "exhaustive", "coarse_to_fine"):
            raise ValueError(f"search must be 'auto', 'exhaustive' or 'coarse_to_fine', got {self.search!r}")
        if self.candidates < 1 or self.shortlist < self.candidates or not 0.0 <= self.min_inlier_ratio <= 1.0:
            raise ValueError(f"invalid LocalizationConfig {self}")


@dataclass(frozen=True)
class Candidate:
    window: int
    viewpoint: np.ndarray       # (3,) map frame
    distance: float             # eq. 3
    support: int                # scoring's consistency support
    correspondences: int        # consistency-clique inliers of the coarse step
    T: np.ndarray | None = None     # map-from-scan after GICP (for the registered candidates)
    inlier_ratio: float = float("nan")

    def to_json(self) -> dict:
        return {"window": self.window, "viewpoint": [round(float(x), 3) for x in self.viewpoint],
                "distance": _finite(self.distance), "support": self.support,
                "correspondences": self.correspondences,
                "inlier_ratio": None if np.isnan(self.inlier_ratio) else round(float(self.inlier_ratio), 4)}


@dataclass(frozen=True)
class LocalizationResult:
    T: np.ndarray | None            # (4, 4) map-from-scan, None when not localisable
    inlier_ratio: float             # the best candidate's (0 when there was none)
    candidates: list[Candidate]     # the registered candidates, best first
    timings_ms: dict

    @property
    def localized(self) -> bool:
        return self.T is not None


def _finite(x: float) -> float | None:
    return round(float(x), 6) if np.isfinite(x) else None


class Localizer:
    def __init__(self, descriptor_map: DescriptorMap, config: LocalizationConfig = LocalizationConfig(),
                 describer: Describer | None = None, weights=None) -> None:
        self.map = descriptor_map
        self.config = config
        self.describer = describer if describer is not None else describer_from_spec(descriptor_map.describer, weights)

    def localize(self, scan: np.ndarray) -> LocalizationResult:
        """Pose of one scan (N, 3|4), sensor frame, in the map -- or not localisable."""
        cfg, dmap = self.config, self.map
        t0 = time.perf_counter()
        pts = np.asarray(scan)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"a scan is an (N, 3) or (N, 4) array, got {pts.shape}")
        xyz = pts[:, :3].astype(np.float64)
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
        r = dmap.submaps.radius
        xyz = xyz[np.einsum("ij,ij->i", xyz, xyz) <= r * r]
        query = self.describer.describe(xyz)
        t1 = time.perf_counter()
        timings = {"describe": 1e3 * (t1 - t0)}
        if len(query) < 3 or len(xyz) < 100:
            return LocalizationResult(None, 0.0, [], {**timings, "total": 1e3 * (time.perf_counter() - t0)})
        sc = self._score(query)
        t2 = time.perf_counter()
        coarse = self._coarse(query, sc)
        t3 = time.perf_counter()
        source = prepare_cloud(xyz, cfg.gicp.voxel, cfg.gicp.num_neighbors, cfg.gicp.num_threads)
        done = [self._register(c, T, source) for c, T in coarse]
        done.sort(key=lambda c: -c.inlier_ratio)
        t4 = time.perf_counter()
        timings.update(score=1e3 * (t2 - t1), coarse=1e3 * (t3 - t2), register=1e3 * (t4 - t3),
                       total=1e3 * (t4 - t0))
        if not done:
            return LocalizationResult(None, 0.0, [], timings)
        best = done[0]
        ok = best.inlier_ratio >= cfg.min_inlier_ratio
        return LocalizationResult(best.T if ok else None, float(best.inlier_ratio), done, timings)

    def _score(self, query: Description):
        """Window scores: every window, or (large maps) a sparse coarse level first and then
        every window near its best ``coarse_keep`` windows."""
        cfg, dmap = self.config, self.map
        k = cfg.score_keypoints
        q = query.top(k)
        args = (dmap.keypoints, dmap.descriptors, dmap.offsets, cfg.scoring)
        dist = cfg.ranking == "distance"
        if cfg.search == "exhaustive" or (cfg.search == "auto" and len(dmap) <= cfg.exhaustive_limit):
            return score_windows(q, *args, with_distance=dist, max_keypoints=k)
        coarse = self._coarse_level()
        s1 = score_windows(q, *args, with_distance=dist, windows=coarse, max_keypoints=k)
        key = s1.distance[coarse] if dist else None
        order = np.argsort(key, kind="stable") if dist else np.lexsort((-s1.mutual[coarse], -s1.support[coarse]))
        best = coarse[order[:cfg.coarse_keep]]
        near = self._tree().query_ball_point(dmap.viewpoints[best, :2], cfg.coarse_spacing + 5.0)
        fine = np.unique(np.concatenate([np.asarray(n, dtype=np.int64) for n in near]))
        return score_windows(q, *args, with_distance=dist, windows=fine, max_keypoints=k)

    def _tree(self):
        if getattr(self, "_kdtree", None) is None:
            from scipy.spatial import cKDTree

            self._kdtree = cKDTree(self.map.viewpoints[:, :2])
        return self._kdtree

    def _coarse_level(self) -> np.ndarray:
        """Windows at least ``coarse_spacing`` apart (greedy, in window order), computed once."""
        if getattr(self, "_coarse_windows", None) is None:
            tree, spacing = self._tree(), self.config.coarse_spacing
            taken = np.zeros(len(self.map), bool)
            blocked = np.zeros(len(self.map), bool)
            for w in range(len(self.map)):
                if not blocked[w]:
                    taken[w] = True
                    blocked[tree.query_ball_point(self.map.viewpoints[w, :2], spacing)] = True
            self._coarse_windows = np.flatnonzero(taken)
        return self._coarse_windows

    def _coarse(self, query: Description, sc) -> list[tuple[Candidate, np.ndarray]]:
        """The candidates' coarse poses (map-from-scan), best first."""
        cfg, dmap = self.config, self.map
        if cfg.ranking == "distance":
            order = np.argsort(sc.distance, kind="stable")[:cfg.candidates]
        else:
            order = np.lexsort((-sc.mutual, -sc.support))[:cfg.shortlist]
        order = [int(w) for w in order if sc.mutual[w] > 0]
        out = []
        for w in order:
            window = dmap.window(w)
            m = match_descriptors(query.descriptors, window.descriptors, cfg.registration.s,
                                  cfg.registration.match_mode)
            co = coarse_from_matches(query, window, m, cfg.registration)
            if not co.fit.ok:
                continue
            out.append((Candidate(w, dmap.viewpoints[w].copy(), float(m.distance), int(sc.support[w]),
                                  co.fit.num_inliers), co.T))
        if cfg.ranking != "distance":
            out.sort(key=lambda ct: -ct[0].correspondences)
        return out[:cfg.candidates]

    def _register(self, cand: Candidate, T: np.ndarray, source) -> Candidate:
        cfg, dmap = self.config, self.map
        crop = dmap.index.crop(T[:2, 3], dmap.submaps.radius + cfg.target_margin)
        if len(crop) < 100:
            return Candidate(cand.window, cand.viewpoint, cand.distance, cand.support, cand.correspondences, T, 0.0)
        target = prepare_cloud(crop, cfg.gicp.voxel, cfg.gicp.num_neighbors, cfg.gicp.num_threads)
        g = gicp_refine(source, target, T, cfg.gicp)
        ratio = inlier_ratio(source, target, g.T, cfg.inlier_radius, True, cfg.gicp.num_threads)
        return Candidate(cand.window, cand.viewpoint, cand.distance, cand.support, cand.correspondences, g.T, ratio)
