"""What a registration returns: the refined pose, the checks' inputs, and its uncertainty."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RegistrationResult:
    """One source-to-target registration (descriptor SVD -> robust step -> GICP).

    ``T`` maps source points into the target frame. ``information`` is the calibrated 6x6
    information of ``T`` in small-gicp / gtsam ``Pose3`` right-perturbation coordinates
    ``[rx, ry, rz, tx, ty, tz]``, ready for a ``BetweenFactorPose3``.
    """

    T: np.ndarray                    # (4, 4) target-from-source, after GICP
    T_coarse: np.ndarray             # (4, 4) the SVD (+ robust step) pose GICP started from
    inlier_ratio: float              # fraction of source *structure* voxels (non-horizontal surfaces) with a
                                     # target voxel within inlier_radius after T -- what verification uses
    inlier_ratio_all: float          # the same over all source voxels (the paper's literal definition)
    gicp_error: float                # chi^2 = d^T S^-1 d, d = Log(T_coarse^-1 T), S = coarse + GICP covariance
    num_gicp_inliers: int            # source voxels with a GICP correspondence (last stage)
    information: np.ndarray          # (6, 6) calibrated information of T
    gicp_hessian: np.ndarray         # (6, 6) small-gicp's raw H at T (overconfident; kept for re-calibration)
    coarse_covariance: np.ndarray    # (6, 6) calibrated covariance of T_coarse
    gicp_cost: float                 # small-gicp's raw summed cost
    descriptor_distance: float       # d(P, Q), eq. (3)
    num_correspondences: int         # the s descriptor pairs (fewer if the sets are small)
    num_correspondence_inliers: int  # those the robust step kept (all, without one)
    coarse_ok: bool                  # the robust step had enough inliers
    converged: bool                  # small-gicp's flag for the last stage
    num_source_points: int           # downsampled source voxels (denominator of inlier_ratio)
    free_space: float = float("nan")  # structure put where the other scan's beams passed through, the
                                     # larger of the two ways' fractions (visibility.py); NaN: not measured

    @property
    def covariance(self) -> np.ndarray:
        """(6, 6) calibrated covariance of T (inverse of ``information``)."""
        return np.linalg.inv(self.information)
