"""The loop-closure registration of the paper (section III-D), one candidate pair at a time:

descriptor correspondences (eq. 3's s pairs) -> SVD, optionally behind a robust step ->
GICP on the prepared dense clouds -> the inputs of verification (inlier ratio, the chi^2 of
the GICP correction) and a calibrated information matrix.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pinnet.description import Description

from .gicp import GicpConfig, PreparedCloud, gicp_refine, inlier_ratio
from .information import DEFAULT_CALIBRATION, InformationCalibration
from .matching import DEFAULT_S, Matches, MatchMode, match_descriptors
from .results import RegistrationResult
from .robust import RobustConfig, RobustFit, robust_fit
from .se3 import invert, se3_log, so3_log
from .upright import UprightConfig, upright_coarse
from .verification import FREE_SPACE, FreeSpaceRule
from .visibility import free_space_violation


@dataclass(frozen=True)
class RegistrationConfig:
    s: int = DEFAULT_S                         # correspondences (the paper's s = 256)
    match_mode: MatchMode = "mutual"           # the paper's is "topk"; see matching.py
    robust: RobustConfig = field(default_factory=RobustConfig)   # method="none": the paper's plain SVD
    gicp: GicpConfig = field(default_factory=GicpConfig)
    inlier_radius: float = 0.5                 # m, for RegistrationResult.inlier_ratio
    calibration: InformationCalibration = DEFAULT_CALIBRATION
    # A second robust step on the same correspondences (e.g. RobustConfig(method="ransac")):
    # both coarse poses are refined and ``better_of`` keeps one (free space, then the structure
    # left on the target, ``inlier_ratio``). Ours, off by default: on sparse
    # 16-beam pairs the clique and RANSAC fail on different pairs (docs/BENCHMARKS.md). Only
    # ``register`` honours it (register-pairs, detect-loops' engine, the benches); the map
    # server, tuning and localisation refine the one coarse pose they build themselves.
    second_robust: RobustConfig | None = None
    # A gravity-aligned (yaw + translation) hypothesis from each source keypoint's nearest
    # descriptors, tried when the result so far kept fewer than ``upright.below`` consistent
    # correspondences; the better GICP result is kept (``upright.py``: ours, on by default;
    # validation VLP-16 pairs <= 20 m apart 111 -> 114 of 120). Only ``register`` honours it,
    # as ``second_robust``; detect-loops' engine turns it off (batch/engine.py). None: off
    # (and in the paper's pipeline).
    upright: UprightConfig | None = field(default_factory=UprightConfig)

    @classmethod
    def paper(cls) -> "RegistrationConfig":
        """The paper's plain pipeline: top-s pairs, SVD on all of them, GICP."""
        return cls(match_mode="topk", robust=RobustConfig(method="none"), upright=None)


@dataclass(frozen=True)
class CoarseAlignment:
    T: np.ndarray            # (4, 4) target-from-source from the SVD (+ robust step)
    matches: Matches
    fit: RobustFit
    covariance: np.ndarray   # (6, 6) calibrated covariance of T


def coarse_align(source: Description, target: Description,
                 config: RegistrationConfig = RegistrationConfig()) -> CoarseAlignment:
    """Correspondences from descriptors, then SVD (+ the configured robust step)."""
    m = match_descriptors(source.descriptors, target.descriptors, config.s, config.match_mode)
    return coarse_from_matches(source, target, m, config)


def coarse_from_matches(source: Description, target: Description, m: Matches,
                        config: RegistrationConfig = RegistrationConfig()) -> CoarseAlignment:
    """SVD (+ robust step) on given correspondences, e.g. the top-s pairs a retrieval stage
    already computed with eq. (3) (``pinnet.retrieval``), so they are not matched twice."""
    P = source.keypoints[m.source_idx].astype(np.float64)
    Q = target.keypoints[m.target_idx].astype(np.float64)
    fit = robust_fit(P, Q, config.robust)
    cov = config.calibration.coarse_covariance(fit.T, P[fit.inliers], Q[fit.inliers])
    return CoarseAlignment(fit.T, m, fit, cov)


def refine(coarse: CoarseAlignment, source_cloud: PreparedCloud, target_cloud: PreparedCloud,
           config: RegistrationConfig = RegistrationConfig()) -> RegistrationResult:
    """GICP from the coarse pose, then the verification inputs and the calibrated information."""
    g = gicp_refine(source_cloud, target_cloud, coarse.T, config.gicp)
    info = config.calibration.gicp_information(g)
    # The GICP correction d measures the coarse pose's error; its covariance is the sum of
    # both estimates' (independent) covariances.
    S = coarse.covariance + np.linalg.inv(info)
    d = se3_log(invert(coarse.T) @ g.T)
    chi2 = float(d @ np.linalg.solve(S, d))
    return RegistrationResult(
        T=g.T, T_coarse=coarse.T,
        inlier_ratio=inlier_ratio(source_cloud, target_cloud, g.T, config.inlier_radius, True, config.gicp.num_threads),
        inlier_ratio_all=inlier_ratio(source_cloud, target_cloud, g.T, config.inlier_radius, False,
                                      config.gicp.num_threads),
        gicp_error=chi2, num_gicp_inliers=g.num_inliers, information=info, gicp_hessian=g.H,
        coarse_covariance=coarse.covariance,
        gicp_cost=g.error, descriptor_distance=coarse.matches.distance,
        num_correspondences=len(coarse.matches), num_correspondence_inliers=coarse.fit.num_inliers,
        coarse_ok=coarse.fit.ok, converged=g.converged, num_source_points=len(source_cloud),
        free_space=free_space_violation(source_cloud, target_cloud, g.T))


def register(source: Description, target: Description, source_cloud: PreparedCloud, target_cloud: PreparedCloud,
             config: RegistrationConfig = RegistrationConfig()) -> RegistrationResult:
    """Register a candidate pair: ``T`` maps source points into the target frame."""
    coarse = coarse_align(source, target, config)
    result = refine(coarse, source_cloud, target_cloud, config)
    if config.second_robust is not None:
        other = refine(coarse_from_matches(source, target, coarse.matches,
                                           replace(config, robust=config.second_robust)),
                       source_cloud, target_cloud, config)
        result = better_of(result, other, config.inlier_radius)
    up = config.upright
    if up is not None and result.num_correspondence_inliers < up.below:
        hypothesis = upright_coarse(source, target, coarse.matches, up, config.calibration)
        if hypothesis is not None:
            T, fit, cov = hypothesis
            other = refine(CoarseAlignment(T, coarse.matches, fit, cov), source_cloud, target_cloud, config)
            result = better_of(result, other, config.inlier_radius)
    return result


def better_of(first: RegistrationResult, second: RegistrationResult, radius: float,
              rule: FreeSpaceRule = FREE_SPACE) -> RegistrationResult:
    """Of two refinements of one pair: a pose in the free-space rule's region (violation at
    most ``rule.max_violation``, overlap at least ``rule.min_inlier_ratio``) wins over one that
    contradicts free space -- overlap alone can prefer a wrong pose that puts walls on walls and
    others in the street, which verification then rejects, losing the consistent one (the
    overlap floor keeps a pose GICP slid off the scene, which contradicts nothing because it
    sees nothing, from winning); then, when GICP took both to the same pose, the one whose
    coarse step kept more consistent correspondences (what verification counts); otherwise the
    pose that leaves more source structure on the target. Ties keep the first. (A choice
    between registrations, not verification: made whether or not the verification that
    follows has a free-space rule. Detect-loops' engine and the map server register one
    hypothesis, so it does not reach them. Over a chain of calls -- the correlative search's
    peaks, a cascade's rejected stages -- an unmeasured pose, NaN, can make the outcome depend
    on the order.)"""
    def contradicts(r: RegistrationResult) -> bool:
        return r.free_space > rule.max_violation   # NaN (not measured): no

    def consistent(r: RegistrationResult) -> bool:
        return r.free_space <= rule.max_violation and r.inlier_ratio >= rule.min_inlier_ratio

    if contradicts(first) and consistent(second):
        return second
    if contradicts(second) and consistent(first):
        return first
    if same_pose(first.T, second.T, radius):
        return second if second.num_correspondence_inliers > first.num_correspondence_inliers else first
    return second if second.inlier_ratio > first.inlier_ratio else first


def same_pose(A: np.ndarray, B: np.ndarray, radius: float, degrees: float = 1.0) -> bool:
    """Two poses within ``radius`` m and ``degrees`` of each other (what GICP lands on twice)."""
    D = invert(A) @ B
    return bool(np.linalg.norm(D[:3, 3]) < radius and np.linalg.norm(so3_log(D[:3, :3])) < np.radians(degrees))
