"""Loop candidates and their verification: the engine's descriptor database, registration and
verification, wired for a fleet of robots.

    closer = LoopCloser(LoopConfig.for_describer("fpfh"))
    desc = WireCodecs().description(kf, closer.config.dim)    # mapserver.wire_codecs: any keyframe form
    for cand in closer.add_keyframe("a", seq, desc):
        result = closer.verify(cand, dense_a, dense_b)     # ScanReply.points of both keyframes
        if result.accepted:
            graph.add_loop(cand.robot_a, cand.seq_a, cand.robot_b, cand.seq_b,
                           result.T_a_b, result.information)

Candidates
    One :class:`~pinnet.retrieval.DescriptorDatabase` per robot (all with the same config),
    so that "1 intra + 1 per other robot" is exact: the new keyframe queries its own robot's
    database with the exclude window (keyframes ``seq < seq_a - exclude``) and every other
    robot's database unfiltered. The databases store fp16 descriptors (the wire's precision)
    and an un-whitened mean global key: neither needs fitted codebooks, which do not exist
    for FPFH (33-d) or for an untrained PinNet (the PQ / whitening defaults need
    ``DescriptorDatabase.fitted``; pass such a database config when codebooks ship).

    Each database shortlists ``shortlist`` keyframes by global key (re-ranked by d(P, Q),
    eq. (3)); with ``rerank="geometric"`` (default) the shortlist is then ordered by how many
    of the engine's correspondences (``RegistrationConfig.match_mode``, mutual nearest
    neighbours, on the full-precision descriptions) its robust fit keeps -- the clique
    size verification also checks -- and the best with at least ``min_candidate_inliers``
    become candidates (so the server never reaches verification's overlap rule, which
    accepts fewer consistent matches when the registration overlaps strongly: lowering this
    screen would mean more verifications per keyframe; not measured yet). Why: with FPFH,
    d(P, Q) barely tells places apart. Measured on two
    simulated HDL-64 town drives (worlds 102 and 107, 2 robots, a keyframe every 25 frames,
    36 queries with a revisit < 5 m among ~33 stored keyframes), the rank of the true match
    was 0 for 4/36 queries by d(P, Q) (median 10.5, max 24), by global key 0 for 8/36
    (median 4, 33/36 < 12), and by clique size 0 for 32/36 (the rest 1-2). ``rerank="distance"``
    keeps the paper's order (d(P, Q) only), for a describer where it works.
    A candidate's correspondences are those same matches (not the database's eq. (3)
    pairs): with FPFH, top-s pairs + the robust fit found a usable coarse pose for 14/40
    loop pairs against 40/40 for mutual + clique (``pinnet.registration.matching``).
    ``distance`` is still the database's d(P, Q).

Verification (``verify``)
    coarse pose from the candidate's correspondences (the engine's robust fit + SVD,
    ``coarse_from_matches``), GICP on the dense scans (prepared once per keyframe and kept in
    a small cache), then ``pinnet.registration.verify`` with its tuned thresholds. Nothing
    here is re-tuned. ``T_a_b`` maps keyframe b's points into keyframe a's frame (source b,
    target a); ``information`` is the engine's calibrated information of it, ready for
    :meth:`mapserver.graph.FleetGraph.add_loop`. Both are None for rejected candidates.

Cost (2-core machine shared with a training run, ``OPENBLAS_NUM_THREADS=1``, FPFH with
1000 keypoints): the database re-rank is ~8 ms and the geometric check ~20 ms per
shortlisted keyframe, so ``add_keyframe`` costs up to ~0.3 s per robot database once each
holds ``shortlist`` keyframes (measured 0.5-0.8 s with two robots); ``verify`` 0.1-0.5 s
(GICP). With numpy's default 2 BLAS threads on the oversubscribed cores one 1000 x 1000
descriptor-distance matrix took 41 ms instead of 4.9 ms: run the server single-threaded
BLAS (``OPENBLAS_NUM_THREADS=1``).

Every decision depends on the inputs only (no clocks, no thread races), so a server that
replays its log reaches the same candidates and verdicts.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from pinnet.description import Description
from pinnet.registration import (
    PreparedCloud,
    RegistrationConfig,
    VerificationConfig,
    coarse_from_matches,
    prepare_cloud,
    refine,
    verify,
)
from pinnet.registration.matching import Matches, match_descriptors
from pinnet.registration.robust import robust_fit
from pinnet.retrieval import CompressionConfig, DatabaseConfig, DescriptorDatabase
from pinnet.retrieval.global_key import GlobalKeyConfig

__all__ = ["LoopConfig", "LoopCandidate", "LoopResult", "LoopCloser", "default_database_config"]

DESCRIBER_DIMS = {"fpfh": 33, "pinnet": 256}


def default_database_config(max_keypoints: int = 1000) -> DatabaseConfig:
    """A database that needs no fitted codebooks: fp16 descriptors (the wire's precision),
    fp32 keypoints, an un-whitened saliency-weighted mean key, exact fp32 re-ranking."""
    return DatabaseConfig(
        k_shortlist=16,
        rerank_precision="float32",
        compression=CompressionConfig(max_keypoints=max_keypoints, descriptors="fp16", keypoints="fp32",
                                      scores="fp16"),
        global_key=GlobalKeyConfig(whiten=False),
    )


@dataclass(frozen=True)
class LoopConfig:
    dim: int = DESCRIBER_DIMS["fpfh"]               # descriptor dimension of the describer
    database: DatabaseConfig = field(default_factory=default_database_config)
    exclude: int = 50                                # same robot: only keyframes seq < seq_a - exclude
    intra_candidates: int = 1                        # per new keyframe, from its own robot
    inter_candidates: int = 1                        # per new keyframe and other robot
    max_distance: float | None = None                # d(P, Q) threshold; None: no threshold
    shortlist: int = 10                              # per robot: keyframes the database shortlists by key
    rerank: Literal["geometric", "distance"] = "geometric"   # how the shortlist is ordered (docstring)
    min_candidate_inliers: int = VerificationConfig.min_correspondence_inliers  # geometric: fewer is no candidate
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    min_dense_points: int = 100                      # sparser dense scans are rejected unregistered
    prepared_cache: int = 64                         # dense scans kept prepared for GICP

    def __post_init__(self) -> None:
        if self.dim < 1 or self.exclude < 0 or self.intra_candidates < 0 or self.inter_candidates < 0:
            raise ValueError("dim >= 1, exclude >= 0 and candidate counts >= 0 are required")
        if self.max_distance is not None and not self.max_distance > 0:
            raise ValueError("max_distance must be > 0 or None")
        if self.prepared_cache < 2 or self.min_dense_points < 3 or self.shortlist < 1:
            raise ValueError("prepared_cache >= 2, min_dense_points >= 3 and shortlist >= 1 are required")
        if self.rerank not in ("geometric", "distance"):
            raise ValueError(f"unknown rerank {self.rerank!r}; choose geometric or distance")

    @classmethod
    def for_describer(cls, describer: str, dim: int | None = None, **overrides: object) -> "LoopConfig":
        """The configuration for ``"fpfh"`` (33-d) or ``"pinnet"`` (``dim``, default 256), with
        the verification thresholds tuned for that describer unless ``overrides`` give some."""
        if describer not in DESCRIBER_DIMS:
            raise ValueError(f"unknown describer {describer!r}; choose one of {sorted(DESCRIBER_DIMS)}")
        # Without the free-space rule of the tuned thresholds, as detect-loops' engine: it is not
        # measured on fleets yet (and a keyframe's dense scan must be in its sensor's frame for it).
        tuned = VerificationConfig.for_describer(describer, free_space=False)
        verification = overrides.get("verification") or tuned
        overrides["verification"] = verification
        overrides.setdefault("min_candidate_inliers", verification.min_correspondence_inliers)  # type: ignore[attr-defined]
        return cls(dim=int(dim or DESCRIBER_DIMS[describer]), **overrides)  # type: ignore[arg-type]


@dataclass(frozen=True)
class LoopCandidate:
    robot_a: str                 # the new keyframe
    seq_a: int
    robot_b: str                 # the stored keyframe it resembles
    seq_b: int
    distance: float              # d(P, Q), eq. (3)
    correspondences: np.ndarray  # (s, 2) int64: (keypoint index in a, keypoint index in b)


@dataclass(frozen=True)
class LoopResult:
    candidate: LoopCandidate
    accepted: bool
    reason: str                  # "accepted", or why not
    T_a_b: np.ndarray | None     # (4, 4) a-from-b when accepted
    inlier_ratio: float
    gicp_error: float
    information: np.ndarray | None   # (6, 6) of T_a_b when accepted


class LoopCloser:
    """Stores keyframe descriptions, proposes loop candidates, verifies them. Not thread-safe."""

    def __init__(self, config: LoopConfig | None = None) -> None:
        self.config = config or LoopConfig()
        self._databases: dict[str, DescriptorDatabase] = {}
        self._descriptions: dict[tuple[str, int], Description] = {}
        self._key_ids: dict[tuple[str, int], int] = {}
        self._prepared: OrderedDict[tuple[str, int, bytes], PreparedCloud] = OrderedDict()

    def __len__(self) -> int:
        return len(self._descriptions)

    def __contains__(self, key: object) -> bool:
        return key in self._descriptions

    @property
    def robots(self) -> list[str]:
        return list(self._databases)

    def description(self, robot: str, seq: int) -> Description:
        return self._descriptions[(robot, int(seq))]

    # ---- candidates ----------------------------------------------------------------------

    def add_keyframe(self, robot: str, seq: int, description: Description, *,
                     propose: bool = True) -> list[LoopCandidate]:
        """Store a keyframe's description and return its candidates with stored keyframes
        (own robot first, then the other robots in the order they appeared).
        ``propose=False`` only stores it (e.g. a resume that replays decided loops)."""
        if not isinstance(robot, str) or not robot:
            raise ValueError(f"robot must be a non-empty str, got {robot!r}")
        if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or seq < 0:
            raise ValueError(f"seq must be an int >= 0, got {seq!r}")
        seq = int(seq)
        if (robot, seq) in self._descriptions:
            raise ValueError(f"keyframe ({robot!r}, {seq}) was already added")
        desc = _checked(description, self.config.dim)
        cfg = self.config
        if robot not in self._databases:
            self._databases[robot] = DescriptorDatabase(cfg.dim, cfg.database)
        out: list[LoopCandidate] = []
        if len(desc):
            order = [robot] + [r for r in self._databases if r != robot]   # own robot first
            for other in order if propose else []:
                db, own = self._databases[other], other == robot
                top = cfg.intra_candidates if own else cfg.inter_candidates
                if top == 0 or len(db) == 0:
                    continue
                hits = db.query(desc, robot=robot if own else None, frame_index=seq if own else None,
                                exclude=cfg.exclude, top=max(top, cfg.shortlist),
                                k_shortlist=max(top, cfg.shortlist), max_distance=cfg.max_distance)
                out += self._best(robot, seq, desc, other, hits, top)
            key_id = len(self._key_ids)
            self._databases[robot].add(key_id, robot, seq, desc)
            self._key_ids[(robot, seq)] = key_id
        # kept for re-ranking and verification; descriptors that came as float16 (the wire's
        # default) are kept as float16: lossless, and half the server's memory per keyframe
        wire16 = np.asarray(description.descriptors).dtype == np.float16
        self._descriptions[(robot, seq)] = replace(desc, descriptors=desc.descriptors.astype(np.float16)) if wire16 else desc
        return out

    def _best(self, robot: str, seq: int, desc: Description, other: str, hits: list, top: int) -> list[LoopCandidate]:
        """The ``top`` best of one robot's shortlist: by geometric consistency, or by d(P, Q)."""
        cfg = self.config
        scored = []
        for h in hits if cfg.rerank == "geometric" else hits[:top]:
            stored = self._descriptions[(other, h.frame_index)]
            corr = self._correspondences(desc, stored)
            inliers = self._consistent(desc, stored, corr) if cfg.rerank == "geometric" else 0
            scored.append((-inliers, float(h.distance), h.frame_index, corr))
        if cfg.rerank == "geometric":
            scored = sorted((s for s in scored if -s[0] >= cfg.min_candidate_inliers),
                            key=lambda s: s[:3])   # most consistent first; ties: d, then seq
        return [LoopCandidate(robot, seq, other, int(f), d, corr) for _, d, f, corr in scored[:top]]

    def _consistent(self, a: Description, b: Description, corr: np.ndarray) -> int:
        """Correspondences the engine's robust fit keeps (the clique size) for b -> a."""
        if len(corr) < 3:
            return 0
        P = b.keypoints[corr[:, 1]].astype(np.float64)
        Q = a.keypoints[corr[:, 0]].astype(np.float64)
        fit = robust_fit(P, Q, self.config.registration.robust)
        return int(fit.num_inliers) if fit.ok else 0

    def _correspondences(self, a: Description, b: Description) -> np.ndarray:
        reg = self.config.registration
        m = match_descriptors(a.descriptors, b.descriptors, reg.s, reg.match_mode)
        return np.stack([m.source_idx, m.target_idx], 1).astype(np.int64)

    def candidate(self, robot_a: str, seq_a: int, robot_b: str, seq_b: int) -> LoopCandidate:
        """A candidate for any two stored keyframes (e.g. one replayed from a log)."""
        a, b = self._stored(robot_a, seq_a), self._stored(robot_b, seq_b)
        reg = self.config.registration
        d = match_descriptors(a.descriptors, b.descriptors, reg.s, reg.match_mode).distance
        return LoopCandidate(robot_a, int(seq_a), robot_b, int(seq_b), float(d), self._correspondences(a, b))

    # ---- verification --------------------------------------------------------------------

    def verify(self, candidate: LoopCandidate, dense_a: np.ndarray, dense_b: np.ndarray) -> LoopResult:
        """Register keyframe b onto keyframe a and accept or reject (module docstring).

        ``dense_*``: (N, 3) voxelised scans in each keyframe's lidar frame. Malformed input
        (unknown keyframes, bad correspondence indices, non-finite points) raises ValueError;
        a scan too sparse to register is a rejection, not an error."""
        c = candidate
        a, b = self._stored(c.robot_a, c.seq_a), self._stored(c.robot_b, c.seq_b)
        corr = np.asarray(c.correspondences)
        if corr.ndim != 2 or corr.shape[1] != 2 or not np.issubdtype(corr.dtype, np.integer):
            raise ValueError(f"correspondences must be an (s, 2) integer array, got {corr.shape} {corr.dtype}")
        if len(corr) and (corr.min() < 0 or corr[:, 0].max() >= len(a) or corr[:, 1].max() >= len(b)):
            raise ValueError("correspondence indices out of range of the keyframes' keypoints")
        pa, pb = _dense(dense_a, "dense_a"), _dense(dense_b, "dense_b")
        cfg = self.config
        if min(len(pa), len(pb)) < cfg.min_dense_points:
            return _rejected(c, f"dense scan too sparse ({min(len(pa), len(pb))} points)")
        if len(corr) < 3:
            return _rejected(c, "too few correspondences")
        ia, ib = corr[:, 0], corr[:, 1]
        dist = np.linalg.norm(a.descriptors[ia] - b.descriptors[ib], axis=1).astype(np.float32)
        m = Matches(ib.astype(np.int64), ia.astype(np.int64), dist, float(c.distance))   # source b, target a
        try:
            coarse = coarse_from_matches(b, a, m, cfg.registration)
            res = refine(coarse, self._prepare(c.robot_b, c.seq_b, pb), self._prepare(c.robot_a, c.seq_a, pa),
                         cfg.registration)
        except (RuntimeError, np.linalg.LinAlgError) as exc:   # degenerate geometry: no loop, no crash
            return _rejected(c, f"registration failed: {exc}")
        v = verify(res, cfg.verification)
        ok = v.accepted and bool(np.all(np.isfinite(res.T))) and bool(np.all(np.isfinite(res.information)))
        return LoopResult(c, ok, "accepted" if ok else "; ".join(v.reasons) or "non-finite registration",
                          res.T.copy() if ok else None, float(res.inlier_ratio), float(res.gicp_error),
                          res.information.copy() if ok else None)

    def _prepare(self, robot: str, seq: int, points: np.ndarray) -> PreparedCloud:
        digest = hashlib.blake2b(np.ascontiguousarray(points).tobytes(), digest_size=16).digest()
        key = (robot, int(seq), digest)
        hit = self._prepared.get(key)
        if hit is not None:
            self._prepared.move_to_end(key)
            return hit
        g = self.config.registration.gicp
        cloud = prepare_cloud(points, g.voxel, g.num_neighbors, g.num_threads)
        self._prepared[key] = cloud
        while len(self._prepared) > self.config.prepared_cache:
            self._prepared.popitem(last=False)
        return cloud

    def _stored(self, robot: str, seq: int) -> Description:
        d = self._descriptions.get((robot, int(seq)))
        if d is None:
            raise ValueError(f"keyframe ({robot!r}, {seq}) was never added to this loop closer")
        return d


def _checked(d: Description, dim: int) -> Description:
    if not isinstance(d, Description):
        raise ValueError(f"expected a pinnet Description, got {type(d).__name__}")
    if d.descriptors.shape[1] != dim:
        raise ValueError(f"descriptor dimension {d.descriptors.shape[1]} != the configured {dim}")
    arrays = [d.keypoints, d.descriptors, d.scores] + ([] if d.normals is None else [d.normals])
    if not all(np.all(np.isfinite(x)) for x in arrays):
        raise ValueError("description holds non-finite values")
    return replace(d, keypoints=np.asarray(d.keypoints, np.float32), descriptors=np.asarray(d.descriptors, np.float32),
                   scores=np.asarray(d.scores, np.float32))


def _dense(points: np.ndarray, what: str) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] not in (3, 4) or not np.issubdtype(p.dtype, np.floating):
        raise ValueError(f"{what} must be an (N, 3) float array, got {p.shape} {p.dtype}")
    p = p[:, :3]
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what} holds non-finite points")
    return np.ascontiguousarray(p, np.float32)


def _rejected(c: LoopCandidate, reason: str) -> LoopResult:
    return LoopResult(c, False, reason, None, 0.0, float("inf"), None)
