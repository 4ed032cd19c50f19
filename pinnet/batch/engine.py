"""The loop-closure engine as the batch tools run it over one sequence: a descriptor database
(global-key shortlist, then the paper's d(P, Q)), and registration + verification of the best
candidate.

Database configuration without trained codebooks
    The database's default (OPQ + PQ codes, whitened global keys) must be fitted on training
    keyframes of the describer, and no fitted state ships yet (none exists for FPFH, nor for
    an untrained or freshly trained PinNet). So the batch tools use the fitting-free
    configuration of :func:`database_config`: fp16 descriptors (the wire format of the fleet
    contract, so d(P, Q) is the paper's up to fp16 rounding), fp32 keypoints, fp16 scores, and
    an un-whitened saliency-weighted mean key searched exactly (fp32 flat index). It works for
    any descriptor dimension (FPFH's 33, PinNet's 256), so no exact-search fallback is needed.
    Candidates are re-ranked 8 at a time (``rerank_batch``): with FPFH's 1000 x 1000 pairs per
    candidate, 16 candidates took 120 ms in batches of 8 against 190 ms in one batch of 32
    (smaller temporaries; measured on the shared 2-core machine, single-threaded).

Registration
    The best candidate (``register_top`` of them in detect-loops) is registered with the engine's default :class:`RegistrationConfig`
    (mutual matches, consistency clique, SVD, GICP; not the upright hypothesis, see
    ``EngineConfig.registration``) from the query's full description (or, with
    ``--wire-codec``, the decoded one) to the stored (capped, fp16) description of the match, on dense clouds prepared from the scans
    (``GicpConfig().voxel``); then :func:`~pinnet.registration.verify`. The match's cloud is
    rebuilt from its scan on disk (a small LRU cache keeps recent ones): keeping a prepared
    cloud per frame would cost ~2 MB each.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Collection
from dataclasses import dataclass, field

import numpy as np

from pinnet.description import Description
from pinnet.registration import (
    PreparedCloud,
    RegistrationConfig,
    RegistrationResult,
    Verdict,
    VerificationConfig,
    inter_scan_distance,
    prepare_cloud,
    register,
    verify,
)
from pinnet.registration.prior import PriorCheck, refine_from_prior, step_between, verify_from_prior
from pinnet.retrieval import Candidate, DatabaseConfig, DescriptorDatabase
from pinnet.retrieval.compression import CompressionConfig
from pinnet.retrieval.global_key import GlobalKeyConfig
from pinnet.retrieval.index import IndexConfig

__all__ = ["EngineConfig", "LoopEngine", "Registered", "TrackedLoop", "database_config", "unretrieved"]

ROBOT = "seq"  # one sequence = one robot in the database's filters


@dataclass(frozen=True)
class EngineConfig:
    exclude: int = 50               # frame i searches j < i - exclude
    # Rows re-ranked by d(P, Q) per query. Measured with FPFH (1000 keypoints) on the simulated
    # HDL-64 town sequence of *validation* world 111 (600 frames, 129 revisit queries), F1max /
    # AP / median query ms: 4: 0.195 / 0.045 / 19, 8: 0.210 / 0.048 / 34, 16: 0.219 / 0.064 /
    # 120, 32: 0.212 / 0.064 / 287 (a 384-keypoint cap instead: F1max 0.10-0.13). So 16, the
    # database's own default.
    k_shortlist: int = 16
    register: bool = True
    # Candidates registered per query (best by d(P, Q) first); the match is the verified one
    # whose registered translation is shortest -- the nearest view of the place, so the
    # most overlap -- or, when none verifies, the first. 1: the paper's top-1 only.
    register_top: int = 1
    # A place is "the same" when the engine's own verified registration puts the match within
    # this many metres of the query (the revisit radius of the place-recognition protocol, 5 m
    # in the paper's KITTI evaluation). When set, the match is the first of the registered
    # candidates (best d(P, Q) first) that verifies *and* lies within it, and a query with
    # none reports no loop -- instead of a verified view of the same street 5-15 m along, or
    # an unverified guess. The rule was chosen on validation worlds 111 and 100
    # (bench/loop_candidates.py; docs/RESULTS.md), best with register_top 8 (4 costs half the
    # registrations for a little less recall on opposite-direction revisits). None: the rule above.
    loop_radius: float | None = None
    # Loop tracking (ours, not the paper's): a revisit lasts many frames, so when the previous
    # query reported a verified loop to frame m and none of this query's candidates verifies
    # (within loop_radius when set), the stored frames m - w .. m + w (w = track_loops) are
    # registered too and the same rule picks among them. It recovers revisits whose true frame
    # the descriptors rank below the shortlist, right after one that was found; every reported
    # loop is still a verified registration (with track_prior possibly verified on geometry
    # alone). 0: off (the paper's retrieval only).
    track_loops: int = 0
    # Follow a tracked revisit by geometry first (ours; only with track_loops): the frames
    # m - w .. m + w are registered by GICP from the pose the previous loop and one odometry
    # step predict (:mod:`pinnet.registration.prior`), with no descriptors; only when none of
    # those verifies are they registered through the descriptors as above. On validation
    # world 100 (opposite-direction revisits) it found 152 of 153 revisits against 140,
    # every pose within 7 mm / 0.03 deg (docs/RESULTS.md). False: descriptors only.
    track_prior: bool = True
    prior_check: PriorCheck = field(default_factory=PriorCheck)
    # Without the upright hypothesis (registration/upright.py): with register_top 8 most
    # candidates are other places whose clique stays small, so it would run for nearly all of
    # them (~0.1-0.3 s each), and on validation pairs it changed no verification verdict.
    registration: RegistrationConfig = field(default_factory=lambda: RegistrationConfig(upright=None))
    verification: VerificationConfig | None = None   # None: for_describer(describer), free-space rule off
    cloud_cache: int = 16           # prepared clouds kept (LRU) for repeated matches
    query_threads: int | None = 1   # torch / faiss threads inside a query (small kernels)

    def __post_init__(self) -> None:
        if self.exclude < 0 or self.k_shortlist < 1 or self.cloud_cache < 1 or self.register_top < 1:
            raise ValueError("exclude must be >= 0, k_shortlist, register_top and cloud_cache >= 1")
        if self.track_loops < 0 or (self.track_loops and not self.register):
            raise ValueError("track_loops must be >= 0 and needs registration (it follows verified loops)")
        if self.loop_radius is not None and not (self.loop_radius > 0 and self.register):
            raise ValueError("loop_radius must be > 0 and needs registration (it is the registered distance)")


def database_config(max_keypoints: int, config: EngineConfig = EngineConfig()) -> DatabaseConfig:
    """The fitting-free database configuration (module docstring)."""
    return DatabaseConfig(
        exclude_window=config.exclude,
        k_shortlist=config.k_shortlist,
        rerank_batch=8,
        query_threads=config.query_threads,
        compression=CompressionConfig(max_keypoints=max_keypoints, descriptors="fp16", error_correction=False,
                                      keypoints="fp32", scores="fp16"),
        global_key=GlobalKeyConfig(whiten=False),
        index=IndexConfig(flat="fp32"),
    )


@dataclass(frozen=True)
class Registered:
    """The registration of a query against its match: ``T`` is match-from-query."""

    result: RegistrationResult
    verdict: Verdict
    followed: bool = False      # registered from a tracked loop's pose, not from descriptors

    @property
    def T(self) -> np.ndarray:  # noqa: N802 - the contract's name
        return self.result.T


def unretrieved(frame: int, distance: float = float("nan")) -> Candidate:
    """A stored frame as a candidate that retrieval did not propose (loop tracking looks there)."""
    return Candidate(frame, ROBOT, frame, distance, float("nan"), np.zeros((0, 2), np.int64), np.zeros(0, np.float32))


@dataclass(frozen=True)
class TrackedLoop:
    """A verified loop the next query may follow: ``T`` is match-from-query."""

    query_frame: int
    match_frame: int
    T: np.ndarray


class LoopEngine:
    """Database + registration over the frames of one sequence (frame index = key id)."""

    def __init__(self, dim: int, max_keypoints: int, config: EngineConfig = EngineConfig(),
                 describer: str = "fpfh") -> None:
        self.config = config
        # The describer's tuned thresholds without their free-space rule, until it is measured on
        # place recognition: it was chosen on registration candidates (one per pair), and a
        # sequence asks it of every frame's few best candidates (register-pairs applies it).
        self.verification = config.verification or VerificationConfig.for_describer(describer, free_space=False)
        self.database = DescriptorDatabase(dim, database_config(max_keypoints, config))
        self._clouds: OrderedDict[int, PreparedCloud] = OrderedDict()

    def __len__(self) -> int:
        return len(self.database)

    def add(self, frame: int, description: Description) -> bool:
        """Store a frame; False (and nothing stored) when it has no keypoints."""
        if len(description) == 0:
            return False
        self.database.add(frame, ROBOT, frame, description)
        return True

    def best_match(self, frame: int, description: Description) -> Candidate | None:
        """The stored frame j < frame - exclude nearest by d(P, Q), or None."""
        found = self.best_matches(frame, description, 1)
        return found[0] if found else None

    def best_matches(self, frame: int, description: Description, top: int) -> list[Candidate]:
        """Up to ``top`` stored frames j < frame - exclude, nearest by d(P, Q) first."""
        if len(description) == 0:
            return []
        return self.database.query(description, robot=ROBOT, frame_index=frame, top=top,
                                   exclude=self.config.exclude)

    def near_frames(self, frame: int, query_frame: int, width: int, skip: Collection[int] = ()) -> list[int]:
        """Stored frames within ``width`` of ``frame`` (nearest first) that ``query_frame`` may
        match (older than query_frame - exclude), except those in ``skip``: where loop tracking
        looks."""
        near = sorted(range(frame - width, frame + width + 1), key=lambda f: (abs(f - frame), f))
        limit = query_frame - self.config.exclude
        return [f for f in near if f < limit and f not in skip and f in self.database]

    def cloud(self, frame: int, load_scan: Callable[[int], np.ndarray]) -> PreparedCloud:
        """The prepared dense cloud of a frame, from the LRU cache or built from its scan."""
        if frame in self._clouds:
            self._clouds.move_to_end(frame)
            return self._clouds[frame]
        gicp = self.config.registration.gicp
        cloud = prepare_cloud(load_scan(frame), gicp.voxel, gicp.num_neighbors, gicp.num_threads)
        self._clouds[frame] = cloud
        while len(self._clouds) > self.config.cloud_cache:
            self._clouds.popitem(last=False)
        return cloud

    def register(self, query_frame: int, query: Description, match_frame: int,
                 load_scan: Callable[[int], np.ndarray]) -> Registered:
        """Register the query onto a stored match (its stored description) and verify it."""
        target = self.database.description(match_frame)
        result = register(query, target, self.cloud(query_frame, load_scan), self.cloud(match_frame, load_scan),
                          self.config.registration)
        return Registered(result, verify(result, self.verification))

    def follow(self, query_frame: int, query: Description, last: TrackedLoop, width: int,
               load_scan: Callable[[int], np.ndarray]) -> tuple[list[tuple[Candidate, Registered]], list[str]]:
        """Register the query onto the stored frames within ``width`` of the loop it follows, each
        by GICP from the pose that loop and one odometry step predict (EngineConfig.track_prior),
        nearest registered translation first, and the errors of frames that could not be read.
        A frame whose step from the loop's frame cannot be trusted (:func:`step_between`) is left
        out; nothing is registered when the query's own step cannot."""
        reg, check = self.config.registration, self.config.prior_check
        here = self.cloud(query_frame, load_scan)
        step = step_between(here, self.cloud(last.query_frame, load_scan), reg, check)   # prev-from-query
        if step is None:
            return [], []
        prior = last.T @ step                                                       # m-from-query
        out, errors = [], []
        for frame in self.near_frames(last.match_frame, query_frame, width):
            try:
                target = self.cloud(frame, load_scan)
                to_frame = np.eye(4) if frame == last.match_frame else step_between(
                    self.cloud(last.match_frame, load_scan), target, reg, check)          # frame-from-m
            except ValueError as exc:       # that scan became unreadable: the others still count
                errors.append(f"cannot follow the loop to frame {frame}: {exc}")
                continue
            if to_frame is None:
                continue
            result = refine_from_prior(here, target, to_frame @ prior, reg)
            verdict = verify_from_prior(result, self.verification, check)
            d = inter_scan_distance(query.descriptors, self.database.description(frame).descriptors, reg.s)
            out.append((unretrieved(frame, d), Registered(result, verdict, followed=True)))
        return sorted(out, key=lambda cr: float(np.linalg.norm(cr[1].T[:3, 3]))), errors
