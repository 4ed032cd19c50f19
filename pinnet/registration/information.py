"""Calibrated uncertainty for the two poses of a registration.

Model
    ``S_gicp = gicp_inflation * H^-1`` (information ``H / gicp_inflation``), ``H`` being
    small-gicp's Gauss-Newton Hessian at the final pose, and
    ``S_coarse = coarse_inflation * S_kabsch``, ``S_kabsch`` the textbook covariance of the
    Kabsch fit on the robust inliers (``kabsch.kabsch_covariance``: residual variance times
    ``(J^T J)^-1``). One scalar each, fitted so the median Mahalanobis distance of the
    *true* pose errors equals the median of chi^2(6) (5.348); see ``tuning.fit_calibration``.

Fit (``python -m pinnet.registration.tuning fit``) on the 527 correctly registered loop pairs
(TE < 0.3 m, RE < 1 deg) of validation worlds 100-139 (HDL-64, town/campus/industrial, FPFH
describer, default ``RegistrationConfig``):

* GICP: the median of ``d^T H d`` over the true errors ``d = Log(T_gt^-1 T)`` was 6.1
  against chi^2(6)'s 5.35, so ``gicp_inflation = 1.15``. On simulated scans the raw ``H`` is
  *not* overconfident by orders of magnitude: the sim's only error is 1.5-2 cm Gaussian range
  noise, GICP lands within ~3 mm / 0.006 deg, and ``H`` says about that. Normalising by the
  number of inliers did not tighten the spread (std of log chi^2: 1.18 raw, 1.20 per inlier;
  a perfect calibration would still show chi^2(6)'s 0.63), so one scalar it is. The tail is
  heavier than chi^2(6): p90 25, p99 88 (chi^2(6): 10.6, 16.8).
* Coarse (SVD on the clique inliers): median ``c^T S_kabsch^-1 c`` = 18.8, so
  ``coarse_inflation = 3.5`` (keypoint errors are correlated and not isotropic);
  p90 26, p99 126 after calibration.
* Checked on worlds 140-159 (not used in the fit, 224 pairs): median 5.0 (GICP) and 4.8
  (coarse), p99 49 and 113 -- chi^2-like in the bulk, heavier-tailed.

Why "H is overconfident by orders of magnitude" (APIS.md §2) looked true: the Mahalanobis
distance of the *SVD-to-GICP correction* under GICP's own covariance is in the thousands for
true loops (the correction is the SVD pose's decimetre error, not GICP's millimetre one).
Verification therefore uses the covariance of that difference, ``S_coarse + S_gicp``.

Real scans (:data:`REAL_SENSOR_CALIBRATION`): the sim has no surface roughness, beam
divergence or motion distortion, and real GICP is less certain than ``H`` says. Re-running
GICP on random half-subsamples with shifted voxel grids (the real 32-beam pair and three
consecutive KITTI HDL-64 pairs) gave median ``d^T H d`` of 44, 24, 40 and 57, i.e. an
inflation of 5-11 -- a lower bound, since resampling misses errors shared by both halves.
The 32-beam pair's roll moves 0.1-0.8 deg with the voxel size and neighbour count (``H``
says 0.025 deg). Use ``REAL_SENSOR_CALIBRATION`` (inflation 10) for real sensors until
there is real ground truth to fit on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .gicp import GicpResult
from .kabsch import kabsch_covariance

_NO_INFORMATION = np.diag([np.pi**2] * 3 + [1e4] * 3)   # covariance of "don't know": pi rad, 100 m


@dataclass(frozen=True)
class InformationCalibration:
    """``I_gicp = H / gicp_inflation``, ``S_coarse = coarse_inflation * S_kabsch``."""

    gicp_inflation: float = 1.0
    coarse_inflation: float = 1.0
    min_eigenvalue: float = 1e-6     # floor of the GICP information's spectrum (keeps it SPD)

    def gicp_information(self, g: GicpResult) -> np.ndarray:
        """(6, 6) symmetric positive definite information of the GICP pose."""
        H = 0.5 * (g.H + g.H.T) / self.gicp_inflation
        lam, V = np.linalg.eigh(H)
        return (V * np.maximum(lam, self.min_eigenvalue)) @ V.T

    def coarse_covariance(self, T: np.ndarray, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """(6, 6) covariance of the SVD pose from its inlier correspondences P -> Q."""
        if len(P) < 3:
            return _NO_INFORMATION.copy()
        S = kabsch_covariance(T, P, Q)
        S = self.coarse_inflation * 0.5 * (S + S.T)
        return S if np.all(np.isfinite(S)) else _NO_INFORMATION.copy()


DEFAULT_CALIBRATION = InformationCalibration(gicp_inflation=1.15, coarse_inflation=3.5)
"""Fitted on simulated validation worlds 100-139 (see the module docstring)."""

REAL_SENSOR_CALIBRATION = InformationCalibration(gicp_inflation=10.0, coarse_inflation=3.5)
"""For real scans: GICP inflated by the resampling lower bound (module docstring)."""
