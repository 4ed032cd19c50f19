"""Loop-closure registration and verification (paper, section III-D).

Pipeline, one module per step:

* ``matching``     -- D_ij = ||f_i - g_j||, the inter-scan distance d(P, Q) (eq. 3) and its s
                      correspondences;
* ``kabsch``       -- SVD alignment of corresponding points (weighted, batched) and its covariance;
* ``robust``       -- optional outlier-robust step before the SVD (RANSAC or a TEASER-style
                      consistency clique; ``"none"`` is the paper's plain SVD);
* ``upright``      -- a gravity-aligned (yaw + translation) 2-point RANSAC over each keypoint's
                      nearest descriptors, for pairs the robust step could not pin down;
* ``gicp``         -- ``PreparedCloud`` (downsampled scan + covariances + k-d tree, built once)
                      and small-gicp refinement;
* ``information``  -- calibrated uncertainty of the SVD and GICP poses;
* ``pipeline``     -- ``register``: all of the above -> ``RegistrationResult``;
* ``verification`` -- accept/reject on inlier ratio, the GICP error (chi^2) and free space;
* ``visibility``   -- free-space consistency: how much structure a pose puts where the other
                      scan's beams passed through;
* ``correlative``  -- a bird's-eye-view search over yaw and translation that needs no
                      correspondences;
* ``cascade``      -- ``register_cascade``: later stages (another describer, the correlative
                      search) for the pairs verification rejects;
* ``se3``          -- Exp/Log in small-gicp / gtsam ``Pose3`` coordinates;
* ``simulated``    -- ground-truth scan pairs from the LiDAR simulator;
* ``tuning``       -- how the calibration and thresholds were fitted (validation worlds).

Importing this package imports numpy and small-gicp only (open3d and the simulator are
imported by the functions that need them).
"""

from pinnet.registration.gicp import GicpConfig, GicpResult, PreparedCloud, gicp_refine, inlier_ratio, prepare_cloud
from pinnet.registration.information import DEFAULT_CALIBRATION, REAL_SENSOR_CALIBRATION, InformationCalibration
from pinnet.registration.kabsch import kabsch, kabsch_batch, kabsch_covariance
from pinnet.registration.matching import (
    DEFAULT_S,
    MATCH_MODES,
    Matches,
    MatchMode,
    descriptor_distances,
    inter_scan_distance,
    match_descriptors,
)
from pinnet.registration.pipeline import (
    CoarseAlignment,
    RegistrationConfig,
    coarse_align,
    coarse_from_matches,
    refine,
    register,
)
from pinnet.registration.cascade import (
    CascadeResult,
    Stage,
    correlative_stage,
    descriptor_stage,
    register_cascade,
)
from pinnet.registration.correlative import CorrelativeConfig, correlative_register
from pinnet.registration.results import RegistrationResult
from pinnet.registration.robust import RobustConfig, RobustFit, RobustMethod, clique_fit, ransac, robust_fit
from pinnet.registration.se3 import mahalanobis_sq, se3_exp, se3_log
from pinnet.registration.upright import UprightConfig
from pinnet.registration.verification import (
    FreeSpaceRule,
    Verdict,
    VerificationConfig,
    accepted_by,
    slide_ratio,
    threshold_checks,
    verify,
)
from pinnet.registration.visibility import FreeSpaceConfig, free_space_violation

__all__ = [
    "CascadeResult", "CoarseAlignment", "CorrelativeConfig", "DEFAULT_CALIBRATION", "DEFAULT_S", "FreeSpaceConfig",
    "FreeSpaceRule", "GicpConfig",
    "GicpResult", "InformationCalibration", "MATCH_MODES", "MatchMode", "Matches", "PreparedCloud",
    "REAL_SENSOR_CALIBRATION", "RegistrationConfig", "RegistrationResult", "RobustConfig", "RobustFit",
    "RobustMethod", "Stage", "UprightConfig", "Verdict", "VerificationConfig", "accepted_by", "clique_fit",
    "coarse_align",
    "coarse_from_matches", "correlative_register", "correlative_stage", "descriptor_distances",
    "descriptor_stage", "free_space_violation", "gicp_refine", "inlier_ratio", "inter_scan_distance", "kabsch", "kabsch_batch",
    "kabsch_covariance", "mahalanobis_sq", "match_descriptors", "prepare_cloud", "ransac", "refine", "register",
    "register_cascade", "robust_fit", "se3_exp", "se3_log", "slide_ratio", "threshold_checks", "verify",
]
