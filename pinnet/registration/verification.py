"""Outlier rejection for loop-closure candidates (paper, section III-D).

A registered candidate is rejected when

* the post-alignment inlier ratio (``RegistrationResult.inlier_ratio``: the fraction of the
  source's downsampled *structure* voxels -- surfaces that are not horizontal -- with a target
  voxel within ``RegistrationConfig.inlier_radius`` = 0.5 m after the GICP pose) is below
  ``min_inlier_ratio``. The ground is left out because any levelled alignment matches it
  (``gicp.HORIZONTAL_NORMAL_Z`` has the measurements), OR
* the GICP error -- the Mahalanobis distance of the GICP refinement from the SVD pose,
  ``chi^2 = d^T S^-1 d`` with ``d = Log(T_svd^-1 T_gicp)`` and ``S`` the calibrated covariance
  of that difference (coarse + GICP covariances, ``information.py``) -- is above
  ``max_gicp_error``, OR
* the robust step kept fewer than ``min_correspondence_inliers`` mutually consistent
  correspondences, or could not fit at all (``coarse_ok``). Without a robust step (the
  paper's plain pipeline) every correspondence counts, so this check passes. Ours, when
  ``overlap_inlier_ratio`` is set: a registration whose structure inlier ratio reaches it
  needs only a fit (the robust step's 3), because that much overlap after GICP is evidence
  on its own -- on validation world 100 the revisits the count rejected were driven the
  opposite way, registered to within centimetres with inlier ratios of 0.4-0.8, yet kept
  only 1-9 consistent descriptor matches (descriptors are least alike across a 180 deg turn).

How the thresholds were chosen is in :data:`VerificationConfig`'s docstring.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .results import RegistrationResult


@dataclass(frozen=True)
class VerificationConfig:
    """Acceptance thresholds for a registered loop-closure candidate.

    Chosen on simulated validation worlds 100-139 (``python -m pinnet.registration.tuning``;
    HDL-64, FPFH describer, default ``RegistrationConfig``; 539 loop pairs < 5 m apart, 760
    wrong candidates: 400 random pairs > 30 m apart and 360 "hard" ones, the scan > 30 m away
    nearest in d(P, Q)), one rule per threshold (``tuning.choose_thresholds``):

    * ``min_inlier_ratio = 0.46``: the middle of the gap between the highest structure
      inlier ratio of any wrongly posed registration (0.425) and the lowest of a correctly
      registered loop (0.495).
    * ``max_gicp_error = 290``: just above the largest chi^2 of a correctly registered loop
      (288). On the validation worlds this gate separated nothing -- a wrong coarse pose
      stays wrong through GICP with a small correction, and the loops' chi^2 (median 5,
      p99 126) overlaps the wrong candidates' -- so it is set to fire only on corrections
      larger than any a correct registration made (GICP sliding off, real-data failures).
    * ``min_correspondence_inliers = 8``: the count that, with the two above, rejects the
      most wrong candidates while keeping >= 95 % of the loops (loops: p1 7, p5 12; wrong
      candidates: p90 9). It is the robust step's clique size, so without a robust step
      (the paper's pipeline) the check always passes.

    Rates on the tuning worlds 100-139: 96.3 % of loop pairs accepted (98.1 % of the 529
    correctly registered ones; the other 10 -- 8 of them opposite-direction passes, 5 came
    out flipped by ~180 deg on a symmetric street -- all rejected); 99.87 % of the wrong
    candidates rejected (759/760; the accepted one is 32 m apart and registered correctly),
    100 % of the hard ones; 0 wrong poses accepted. On worlds 140-159 (not used for
    choosing): 97.3 % of 225 loops accepted, 100 % of 350 wrong candidates rejected, 0 wrong
    poses accepted.
    """

    min_inlier_ratio: float = 0.46
    max_gicp_error: float = 290.0
    min_correspondence_inliers: int = 8
    overlap_inlier_ratio: float | None = None   # module docstring; None: the count always applies

    @classmethod
    def for_describer(cls, describer: str) -> "VerificationConfig":
        """The thresholds tuned for a describer's registrations (:data:`TUNED`); the FPFH ones
        (the class defaults) for a describer that has none."""
        return TUNED.get(describer, cls())


#: The correspondence-free stage of a registration cascade (``correlative.py``): it counts no
#: correspondences, so only its inlier ratio and chi^2 can verify it.
CORRELATIVE = "correlative"

#: Thresholds per describer, each chosen on validation worlds by ``pinnet.registration.tuning``
#: for that describer's keypoints and correspondences. A describer's registrations differ (PinNet
#: keeps a few hundred keypoints, FPFH a thousand), so one describer's thresholds do not fit another.
TUNED: dict[str, VerificationConfig] = {
    "fpfh": VerificationConfig(),
    # The shipped PinNet weights (pinnet/weights/pinnet-cpu.pt: run scale-a step 2271, scene
    # extent 20.6 m), chosen by the same three rules under the shipped covariance calibration:
    # ``python -m pinnet.registration.tuning collect --describer pinnet --seeds 100-114``, then
    # ``fit`` on worlds 100-109 with ``--default-calibration`` (HDL-64; 135 loop pairs, 190 wrong
    # candidates): 95.6 % of the loops accepted, 98.9 % of the wrong candidates rejected, 0 wrong
    # poses accepted -- the 2 "wrong" ones accepted are scans 30 and 35 m apart that registered
    # correctly (TE <= 3 mm, 64-65 % structure overlap): real overlaps the > 30 m label calls
    # wrong. On worlds 110-114 (not used for those three): 100 % of 45 loops accepted, 100 % of
    # 80 wrong rejected. ``overlap_inlier_ratio`` by rule 4 of ``tuning.choose_thresholds`` on
    # top of the three, on 40 validation worlds (``bench/verification_rates.py --seeds 100-139
    # --records R.npz``, then ``python -m pinnet.registration.tuning overlap R.npz``; 360 loops,
    # 760 wrong candidates): loops kept 96.4 -> 97.5 %, wrong ones rejected 99.2 -> 99.1 % (the
    # one more accepted is a correct registration of really overlapping scans > 30 m apart), 0
    # wrong poses accepted either way (the highest inlier ratio of any wrong pose there: 0.29).
    # Retune whenever the weights change (docs/TRAINING.md, "Shipped weights").
    "pinnet": VerificationConfig(min_inlier_ratio=0.36, max_gicp_error=120.0, min_correspondence_inliers=10,
                                 overlap_inlier_ratio=0.71),
    # The correlative search is never accepted on its own thresholds: it maximises structure
    # overlap over every yaw and shift, so its overlap is no evidence -- on validation worlds
    # (``bench/describer_cascade.py``) wrong candidates reached 0.389 (HDL-64) and 0.356 (VLP-16),
    # and on held-out worlds 240-244 aliased wrong poses of sparse VLP-16 scans 0.52 (6 of 170
    # accepted at the 0.45 first chosen on validation; docs/BENCHMARKS.md, "Registration
    # cascade"). Its poses are accepted when another stage found the same one (cascade.py).
    CORRELATIVE: VerificationConfig(min_inlier_ratio=float("inf"), max_gicp_error=290.0, min_correspondence_inliers=0),
}


@dataclass(frozen=True)
class Verdict:
    accepted: bool
    inlier_ratio_ok: bool
    gicp_error_ok: bool
    coarse_ok: bool
    agreed_with: str | None = None   # accepted because this earlier stage found the same pose (cascade.py)

    @property
    def reasons(self) -> tuple[str, ...]:
        """Why the candidate was rejected (empty when accepted)."""
        if self.accepted:
            return ()
        out = []
        if not self.inlier_ratio_ok:
            out.append("inlier ratio below threshold")
        if not self.gicp_error_ok:
            out.append("GICP error above threshold")
        if not self.coarse_ok:
            out.append("too few consistent correspondences")
        return tuple(out)


def threshold_checks(inlier_ratio, gicp_error, coarse_ok, num_correspondence_inliers,
           config: VerificationConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three checks of the module docstring, elementwise over scalars or arrays (the
    tuning scores stored records with the same function ``verify`` uses)."""
    ratio = np.asarray(inlier_ratio, np.float64)
    inl = ratio >= config.min_inlier_ratio
    chi = np.asarray(gicp_error, np.float64) <= config.max_gicp_error   # NaN compares False: rejected
    enough = np.asarray(num_correspondence_inliers) >= config.min_correspondence_inliers
    if config.overlap_inlier_ratio is not None:
        enough = enough | (ratio >= config.overlap_inlier_ratio)
    return inl, chi, np.asarray(coarse_ok, bool) & enough


def verify(result: RegistrationResult, config: VerificationConfig = VerificationConfig()) -> Verdict:
    """Accept or reject one registration (see the module docstring)."""
    inl, chi, coarse = (bool(x) for x in threshold_checks(result.inlier_ratio, result.gicp_error, result.coarse_ok,
                                                result.num_correspondence_inliers, config))
    return Verdict(inl and chi and coarse, inl, chi, coarse)
