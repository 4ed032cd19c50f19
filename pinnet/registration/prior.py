"""Registration from a pose prior, without descriptors: how a revisit already found is followed.

Once a query has a verified loop to a stored frame, the next query's pose relative to the
stored drive is known to within the odometry of one step, so GICP from that prior registers
it even where the descriptors no longer match (revisits driven the opposite way, where
descriptor correspondences are fewest). This is what a LiDAR SLAM system does with a tracked
loop; the descriptors found the place, geometry follows it.

The prediction composes the loop's pose with steps between nearby scans of one drive, each
found by GICP from the identity (:func:`step_between`) and trusted only when it leaves
``PriorCheck.min_step_overlap`` of the source's structure on the target. Without descriptor
correspondences there is no coarse fit to check, so a registration from a prior is accepted
only on geometry:

* GICP converged, and its pose lies within ``max_shift`` / ``max_turn`` of the prior -- a
  correction larger than one step's odometry error means GICP slid to another alignment;
* the structure inlier ratio (``RegistrationResult.inlier_ratio``, non-horizontal voxels)
  reaches the describer's ``VerificationConfig.min_inlier_ratio`` -- the ratio chosen on
  validation worlds to separate wrongly posed registrations from correct ones. The descriptor
  path's other checks (enough consistent correspondences, or the higher
  ``overlap_inlier_ratio`` with a fit) guard against descriptors matching by coincidence and
  against overlapping scans beyond the loop radius; here the verified loop one step before
  and the odometry step stand in for that evidence, and the loop radius still applies.
  (With the overlap threshold instead, 0.71 for PinNet: on validation world 100 this path
  registered the revisit the descriptors lost to within millimetres, structure ratios
  0.59-0.70, and rejected every frame; docs/RESULTS.md.)
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .gicp import PreparedCloud, gicp_refine, inlier_ratio
from .pipeline import RegistrationConfig
from .results import RegistrationResult
from .se3 import invert, so3_log
from .verification import Verdict, VerificationConfig
from .visibility import free_space_violation

__all__ = ["PriorCheck", "refine_from_prior", "step_between", "verify_from_prior"]

# Stages for steps between nearby scans of one drive, from the identity: at 10 Hz a frame moves
# ~0.5-0.9 m, and loop tracking steps up to a few frames -- past the refinement's single 1 m stage.
STEP_STAGES = (2.0, 1.0)


@dataclass(frozen=True)
class PriorCheck:
    """Acceptance of a registration from a pose prior (module docstring)."""

    max_shift: float = 1.0          # m, GICP pose from the prior
    max_turn: float = 5.0           # deg
    min_inlier_ratio: float | None = None   # None: the describer's VerificationConfig.min_inlier_ratio
    # Structure overlap a step between two scans of one drive must leave (step_between).
    # Measured on simulated scans 0.7-2.4 m apart (validation world 100 HDL-64, a VLP-16 drive
    # of training world 3): right steps 0.77-0.92; GICP from the identity between scans 0.55 m
    # and 17 m apart also converged, to wrong 1.5 m steps with 0.28 and 0.15. 0.6 lies between.
    min_step_overlap: float = 0.6

    def ratio(self, verification: VerificationConfig) -> float:
        return verification.min_inlier_ratio if self.min_inlier_ratio is None else self.min_inlier_ratio


def step_between(source: PreparedCloud, target: PreparedCloud, config: RegistrationConfig = RegistrationConfig(),
                 check: PriorCheck = PriorCheck()) -> np.ndarray | None:
    """target-from-source between two nearby scans of one drive (GICP from the identity), or
    None when it cannot be trusted: GICP did not converge, or less than ``check.min_step_overlap``
    of the source's structure lies on the target after it (GICP from the identity also
    "converges" between scans tens of metres apart, to a wrong step)."""
    g = gicp_refine(source, target, np.eye(4), replace(config.gicp, max_correspondence_distances=STEP_STAGES))
    if not g.converged:
        return None
    overlap = inlier_ratio(source, target, g.T, config.inlier_radius, True, config.gicp.num_threads)
    return g.T if overlap >= check.min_step_overlap else None


def refine_from_prior(source: PreparedCloud, target: PreparedCloud, T_prior: np.ndarray,
                      config: RegistrationConfig = RegistrationConfig()) -> RegistrationResult:
    """GICP from ``T_prior`` (target-from-source): a :class:`RegistrationResult` whose coarse
    pose is the prior. No descriptors took part: the correspondence fields are 0, the
    descriptor distance NaN, and ``gicp_error`` (a chi^2 against a descriptor fit) is NaN."""
    g = gicp_refine(source, target, T_prior, config.gicp)
    radius, threads = config.inlier_radius, config.gicp.num_threads
    return RegistrationResult(
        T=g.T, T_coarse=np.asarray(T_prior, np.float64),
        inlier_ratio=inlier_ratio(source, target, g.T, radius, True, threads),
        inlier_ratio_all=inlier_ratio(source, target, g.T, radius, False, threads),
        gicp_error=float("nan"), num_gicp_inliers=g.num_inliers,
        information=config.calibration.gicp_information(g), gicp_hessian=g.H,
        coarse_covariance=np.full((6, 6), np.nan), gicp_cost=g.error, descriptor_distance=float("nan"),
        num_correspondences=0, num_correspondence_inliers=0, coarse_ok=False,
        converged=g.converged, num_source_points=len(source), free_space=free_space_violation(source, target, g.T))


def verify_from_prior(result: RegistrationResult, verification: VerificationConfig,
                      check: PriorCheck = PriorCheck()) -> Verdict:
    """Accept or reject a registration made from a prior (module docstring). The verdict's
    fields are reused: ``gicp_error_ok`` reports the pose's agreement with the prior and
    ``coarse_ok`` that GICP converged (so ``Verdict.reasons`` reads loosely here)."""
    D = invert(result.T_coarse) @ result.T
    near = bool(np.linalg.norm(D[:3, 3]) <= check.max_shift
                and np.degrees(np.linalg.norm(so3_log(D[:3, :3]))) <= check.max_turn)
    overlap = bool(result.inlier_ratio >= check.ratio(verification))
    return Verdict(overlap and near and result.converged, overlap, near, bool(result.converged))
