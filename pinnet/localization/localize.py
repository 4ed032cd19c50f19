"""Single-shot localisation of one scan in a descriptor map (paper, section IV-E).

    loc = Localizer(DescriptorMap.load("map.npz"))
    r = loc.localize(scan)          # r.T: map-from-scan (4, 4), or None when not localisable

Per query scan (no prior pose, no pose file):

1. Describe the scan, cropped to the submap radius, with the map's describer and settings.
2. Rank the windows. ``ranking="distance"`` is the paper's: the 3 windows with the smallest
   d(P, M_i) (eq. 3) are the candidates. ``ranking="consistency"`` (default) is a cascade,
   because with FPFH eq. 3 hardly tells places apart (``scoring``'s docstring):

   a. every window scored with the ``score_keypoints`` most salient keypoints on both sides
      (``scoring.score_windows``: geometric support of the mutual matches); large maps
      (``search``) score a sparse coarse level first, then every window near its best ones;
   b. the ``rescore`` best re-scored with all keypoints and the 256 best mutual matches;
   c. the ``shortlist`` best get the registration's coarse step (mutual matches ->
      consistency clique -> SVD, ``pinnet.registration``) and a cheap dense check at the
      coarse pose: the fraction of the scan's structure voxels that land in an occupied
      ``overlap_voxel`` of the map;
   d. the ``refine`` (10) with the highest coarse overlap get a quick GICP against the whole
      map at 1 m (``quick_gicp``: 3 m then 1.5 m correspondences, ~20 ms a pose) and the
      dense check again; poses within ``duplicate`` of a better one are dropped;
   e. the ``candidates`` (3, the paper's) with the highest refined overlap go on.

   Why so wide (b: 80, c: 32, d): on validation world 101 the right window's coarse step has
   fewer consistent matches (7-14) than the best wrong window's (15-25), so by support it
   ranked 5th to 77th for the queries the former 40 / 16 / 3 cascade lost; the dense check
   at its coarse pose ranked it 0-2 among *all* windows, and after the quick GICP first.

3. Each candidate: GICP of the scan against the dense map around its refined pose, then the
   inlier ratio of dense correspondences (the fraction of the scan's structure voxels with a
   map point within ``inlier_radius``; ``pinnet.registration.gicp.inlier_ratio``).
4. The candidate with the highest inlier ratio wins; below ``min_inlier_ratio`` the scan is
   declared non-localisable (T None).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from pinnet.description import Describer, Description
from pinnet.registration import GicpConfig, RegistrationConfig, coarse_from_matches, gicp_refine, inlier_ratio
from pinnet.registration import match_descriptors, prepare_cloud
from pinnet.registration.gicp import MIN_STRUCTURE_POINTS

from .describers import describer_from_spec
from .descriptor_map import DescriptorMap
from .map_cloud import voxel_keys
from .scoring import ScoringConfig, score_windows


@dataclass(frozen=True)
class LocalizationConfig:
    """How a query is matched, registered and accepted (the numbers behind the defaults are in
    docs/LOCALIZATION.md; ``bench/localization.py`` measures them).

    ``min_inlier_ratio = 0.78``: on validation worlds 100-105 (town, 240 in-map and 120
    out-of-map queries), correctly localised queries had a dense inlier ratio of at least 0.75
    (5th percentile 0.86), out-of-map queries and wrongly posed answers at most 0.81 (95th
    percentile 0.60); 0.78 is the middle of the two extremes (``bench/localization.py``'s
    ``choose_threshold``), which rejected all 120 out-of-map queries there.
    """

    ranking: str = "consistency"          # "consistency" or "distance" (the paper's argmin of eq. 3)
    score_keypoints: int = 500            # step a: most salient keypoints per window and query
    search: str = "auto"                  # "exhaustive", "coarse_to_fine", or "auto": coarse-to-fine
    exhaustive_limit: int = 2000          #   above this many windows
    coarse_spacing: float = 30.0          # m between the windows of the coarse level
    coarse_keep: int = 8                  # coarse windows whose neighbourhoods are searched in full
    rescore: int = 80                     # step b
    shortlist: int = 32                   # step c
    refine: int = 10                      # step d: coarse poses that get the quick GICP
    candidates: int = 3                   # step e: poses that get GICP + the dense inlier ratio
    overlap_voxel: float = 0.5            # m, the coarse dense check's map occupancy grid
    duplicate: tuple[float, float] = (1.0, 2.0)   # m, deg: two refined poses closer are one candidate
    min_inlier_ratio: float = 0.78        # below: not localisable
    inlier_radius: float = 0.5            # m, a dense correspondence
    target_margin: float = 15.0           # m added to the submap radius when cropping the map for GICP
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    rescoring: ScoringConfig = field(default_factory=lambda: ScoringConfig(top_matches=256))
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    gicp: GicpConfig = field(default_factory=lambda: GicpConfig(max_correspondence_distances=(2.0, 1.0)))
    # Step d, against the whole map at 1 m: wide correspondences so a coarse pose metres off
    # (few, rough feature matches) still slides into place, few iterations (~20 ms a pose).
    quick_gicp: GicpConfig = field(default_factory=lambda: GicpConfig(
        voxel=1.0, num_neighbors=10, max_correspondence_distances=(3.0, 1.5), max_iterations=15))

    def __post_init__(self) -> None:
        if self.ranking not in ("consistency", "distance"):
            raise ValueError(f"ranking must be 'consistency' or 'distance', got {self.ranking!r}")
        if self.search not in ("auto", "exhaustive", "coarse_to_fine"):
            raise ValueError(f"search must be 'auto', 'exhaustive' or 'coarse_to_fine', got {self.search!r}")
        if (self.candidates < 1 or self.shortlist < 1 or self.rescore < self.shortlist or self.refine < self.candidates
                or not 0.0 <= self.min_inlier_ratio <= 1.0 or self.overlap_voxel <= 0):
            raise ValueError(f"invalid LocalizationConfig {self}")


@dataclass(frozen=True)
class Candidate:
    window: int
    viewpoint: np.ndarray       # (3,) map frame
    distance: float             # eq. 3 between the query and the window (all keypoints)
    support: int                # scoring's consistency support
    correspondences: int        # consistency-clique inliers of the coarse step
    overlap: float              # coarse dense check (fraction of structure voxels in occupied map voxels)
    T: np.ndarray | None = None     # map-from-scan after GICP (registered candidates)
    inlier_ratio: float = float("nan")

    def to_json(self) -> dict:
        return {"window": self.window, "viewpoint": [round(float(x), 3) for x in self.viewpoint],
                "distance": _finite(self.distance), "support": self.support,
                "correspondences": self.correspondences, "overlap": _finite(self.overlap),
                "inlier_ratio": _finite(self.inlier_ratio)}


@dataclass(frozen=True)
class LocalizationResult:
    T: np.ndarray | None            # (4, 4) map-from-scan, None when not localisable
    inlier_ratio: float             # the best candidate's (0 when there was none)
    candidates: list[Candidate]     # the registered candidates, best first
    timings_ms: dict

    @property
    def localized(self) -> bool:
        return self.T is not None


def _close(A: np.ndarray, B: np.ndarray, max_t: float, max_r_deg: float) -> bool:
    """Two poses within ``max_t`` m and ``max_r_deg`` deg of each other."""
    R = A[:3, :3].T @ B[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    return bool(np.linalg.norm(A[:3, 3] - B[:3, 3]) <= max_t and angle <= max_r_deg)


def _finite(x: float) -> float | None:
    return round(float(x), 6) if np.isfinite(x) else None


class Localizer:
    def __init__(self, descriptor_map: DescriptorMap, config: LocalizationConfig = LocalizationConfig(),
                 describer: Describer | None = None, weights=None) -> None:
        self.map = descriptor_map
        self.config = config
        self.describer = describer if describer is not None else describer_from_spec(descriptor_map.describer, weights)
        self._kdtree = None
        self._coarse_windows = None
        self._occupied = None
        self._quick_target = None

    # ------------------------------------------------------------------------------------------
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
        query = self.describer.describe(xyz) if len(xyz) >= 100 else None
        t1 = time.perf_counter()
        timings = {"describe": 1e3 * (t1 - t0)}
        if query is None or len(query) < 3:
            return LocalizationResult(None, 0.0, [], {**timings, "total": 1e3 * (time.perf_counter() - t0)})
        source = prepare_cloud(xyz, cfg.gicp.voxel, cfg.gicp.num_neighbors, cfg.gicp.num_threads)
        if cfg.ranking == "distance":
            sc = self._score(query, with_distance=True)
            order = np.argsort(sc.distance, kind="stable")[:cfg.candidates]
            t2 = time.perf_counter()
            coarse = self._coarse(query, [int(w) for w in order if np.isfinite(sc.distance[w])], sc, source)
        else:
            sc = self._score(query, with_distance=False)
            order = np.lexsort((-sc.mutual, -sc.support))[:cfg.rescore]
            order = order[sc.mutual[order] > 0]
            sc2 = score_windows(query, dmap.keypoints, dmap.descriptors, dmap.offsets, cfg.rescoring,
                                with_distance=False, windows=order)
            order = order[np.lexsort((-sc2.mutual[order], -sc2.support[order]))][:cfg.shortlist]
            t2 = time.perf_counter()
            coarse = self._coarse(query, [int(w) for w in order], sc2, source)
            coarse.sort(key=lambda ct: (-ct[0].overlap, -ct[0].correspondences))
            coarse = self._quick_refine(coarse[:cfg.refine], xyz, source)
        t3 = time.perf_counter()
        targets: list = []           # (centre, prepared map crop): candidates in one place share one
        done = [self._register(c, T, source, targets) for c, T in coarse]
        done.sort(key=lambda c: -c.inlier_ratio)
        t4 = time.perf_counter()
        timings.update(score=1e3 * (t2 - t1), coarse=1e3 * (t3 - t2), register=1e3 * (t4 - t3),
                       total=1e3 * (t4 - t0))
        if not done:
            return LocalizationResult(None, 0.0, [], timings)
        best = done[0]
        ok = best.inlier_ratio >= cfg.min_inlier_ratio
        return LocalizationResult(best.T if ok else None, float(best.inlier_ratio), done, timings)

    # ------------------------------------------------------------------------------------------
    def _score(self, query: Description, with_distance: bool):
        """Step a: every window, or (large maps) a sparse coarse level first and then every
        window near its ``coarse_keep`` best."""
        cfg, dmap = self.config, self.map
        k = cfg.score_keypoints
        q = query.top(k)
        args = (dmap.keypoints, dmap.descriptors, dmap.offsets, cfg.scoring)
        if cfg.search == "exhaustive" or (cfg.search == "auto" and len(dmap) <= cfg.exhaustive_limit):
            return score_windows(q, *args, with_distance=with_distance, max_keypoints=k)
        coarse = self._coarse_level()
        s1 = score_windows(q, *args, with_distance=with_distance, windows=coarse, max_keypoints=k)
        order = (np.argsort(s1.distance[coarse], kind="stable") if with_distance
                 else np.lexsort((-s1.mutual[coarse], -s1.support[coarse])))
        best = coarse[order[:cfg.coarse_keep]]
        near = self._tree().query_ball_point(dmap.viewpoints[best, :2], cfg.coarse_spacing + 5.0)
        fine = np.unique(np.concatenate([np.asarray(n, dtype=np.int64) for n in near]))
        return score_windows(q, *args, with_distance=with_distance, windows=fine, max_keypoints=k)

    def _tree(self):
        if self._kdtree is None:
            from scipy.spatial import cKDTree

            self._kdtree = cKDTree(self.map.viewpoints[:, :2])
        return self._kdtree

    def _coarse_level(self) -> np.ndarray:
        """Windows at least ``coarse_spacing`` apart (greedy, in window order), computed once."""
        if self._coarse_windows is None:
            tree, spacing = self._tree(), self.config.coarse_spacing
            taken = np.zeros(len(self.map), bool)
            blocked = np.zeros(len(self.map), bool)
            for w in range(len(self.map)):
                if not blocked[w]:
                    taken[w] = True
                    blocked[tree.query_ball_point(self.map.viewpoints[w, :2], spacing)] = True
            self._coarse_windows = np.flatnonzero(taken)
        return self._coarse_windows

    def _occupancy(self) -> np.ndarray:
        """Sorted keys of the map's occupied ``overlap_voxel`` voxels, computed once."""
        if self._occupied is None:
            self._occupied = np.unique(voxel_keys(self.map.index.points, self.config.overlap_voxel))
        return self._occupied

    def _overlap(self, source, T: np.ndarray) -> float:
        pts = source.points[source.structure] if source.structure.sum() >= MIN_STRUCTURE_POINTS else source.points
        moved = pts @ T[:3, :3].T + T[:3, 3]
        occ = self._occupancy()
        try:
            keys = voxel_keys(moved, self.config.overlap_voxel)
        except ValueError:           # a pose far outside the map's coordinate range
            return 0.0
        pos = np.minimum(np.searchsorted(occ, keys), len(occ) - 1)
        return float(np.mean(occ[pos] == keys))

    def _coarse_map(self):
        """The whole map prepared for the quick GICP (``quick_gicp.voxel``), computed once."""
        if self._quick_target is None:
            g = self.config.quick_gicp
            self._quick_target = prepare_cloud(self.map.index.points, g.voxel, g.num_neighbors, g.num_threads)
        return self._quick_target

    def _quick_refine(self, coarse: list[tuple[Candidate, np.ndarray]], xyz: np.ndarray,
                      source) -> list[tuple[Candidate, np.ndarray]]:
        """Step d: a quick GICP of each coarse pose against the whole map at 1 m, the overlap
        again at the refined pose, duplicates (within ``duplicate``) merged; the
        ``candidates`` that overlap most go on to the full GICP."""
        cfg = self.config
        if not coarse:
            return []
        g = cfg.quick_gicp
        small = prepare_cloud(xyz, g.voxel, g.num_neighbors, g.num_threads)
        target = self._coarse_map()
        refined = []
        for cand, T in coarse:
            Tq = gicp_refine(small, target, T, g).T
            refined.append((replace(cand, overlap=self._overlap(source, Tq)), Tq))
        refined.sort(key=lambda ct: (-ct[0].overlap, -ct[0].correspondences))
        kept: list[tuple[Candidate, np.ndarray]] = []
        max_t, max_r = cfg.duplicate
        for cand, T in refined:
            if any(_close(T, U, max_t, max_r) for _, U in kept):
                continue
            kept.append((cand, T))
            if len(kept) == cfg.candidates:
                break
        return kept

    def _coarse(self, query: Description, windows: list[int], sc, source) -> list[tuple[Candidate, np.ndarray]]:
        """Steps c: the coarse pose (map-from-scan) of each window and its dense check."""
        cfg, dmap = self.config, self.map
        out = []
        for w in windows:
            window = dmap.window(w)
            m = match_descriptors(query.descriptors, window.descriptors, cfg.registration.s,
                                  cfg.registration.match_mode)
            co = coarse_from_matches(query, window, m, cfg.registration)
            if not co.fit.ok:
                continue
            out.append((Candidate(w, dmap.viewpoints[w].copy(), float(m.distance), int(sc.support[w]),
                                  co.fit.num_inliers, self._overlap(source, co.T)), co.T))
        return out

    def _register(self, cand: Candidate, T: np.ndarray, source, targets: list) -> Candidate:
        """Step 3: GICP against the dense map around the coarse pose, then the inlier ratio.
        A map crop prepared for an earlier candidate within ``target_margin / 2`` is reused."""
        cfg, dmap = self.config, self.map
        target = next((t for c, t in targets if np.linalg.norm(c - T[:2, 3]) <= cfg.target_margin / 2), None)
        if target is None:
            crop = dmap.index.crop(T[:2, 3], dmap.submaps.radius + cfg.target_margin)
            if len(crop) < 100:
                return replace(cand, T=T, inlier_ratio=0.0)
            target = prepare_cloud(crop, cfg.gicp.voxel, cfg.gicp.num_neighbors, cfg.gicp.num_threads)
            targets.append((T[:2, 3].copy(), target))
        g = gicp_refine(source, target, T, cfg.gicp)
        ratio = inlier_ratio(source, target, g.T, cfg.inlier_radius, True, cfg.gicp.num_threads)
        return replace(cand, T=g.T, inlier_ratio=ratio)
