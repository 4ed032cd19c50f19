"""Outlier rejection for loop-closure candidates (paper, section III-D).

A registered candidate is rejected when (with a free-space rule, below, a pose consistent with
free space may pass the first and third checks, and with a fitted coarse step the second,
instead)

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

And, when the config has a :class:`FreeSpaceRule` (ours; ``visibility.py``), on the
registration's free-space violation -- how much structure the pose puts where the other scan's
beams passed through -- which overlap cannot see:

* a registration that violates more than ``max_violation`` is rejected whatever else it
  passed (a wrong pose that happens to put walls on walls still puts others in the street);
* one that violates no more than that and whose structure inlier ratio reaches the rule's own
  ``min_inlier_ratio`` is accepted without the correspondence count or the stage's own inlier
  ratio: sparse scans far apart share too little structure for the overlap threshold chosen on
  dense close ones, yet a right pose of them contradicts nothing. It still needs the chi^2
  check OR a coarse step that fitted (the robust step found its minimal consistent set,
  ``RegistrationResult.coarse_ok``, whatever the count): chi^2 judges the coarse pose -- how far
  GICP had to move it -- not the pose GICP reached: on 16-beam pairs up to 20 m apart GICP
  moved fitted coarse poses of loops to the right pose and chi^2 rejected them (126-756 for the
  16 right loop poses of the validation records the path now accepts), while free space and
  overlap judge the reached pose itself (:data:`FREE_SPACE`'s comment). A pose from no fit and
  far from it is not accepted: nothing but GICP's basin stands behind it. ("A fit" is the robust
  step's ``coarse_ok``; without a robust step -- the paper's plain SVD -- and for the
  correlative search it is always True, so the path would not need chi^2 of them; neither is
  given a rule.) And the scene must not leave the pose much freer to slide one way than any
  other (the rule's ``max_slide``, :func:`slide_ratio`): free space cannot see a slide along a
  street or corridor -- walls parallel to the slide stay on walls -- so such a pose is left to
  the stage's own three checks, whose correspondences do see it.

How the thresholds were chosen is in :data:`VerificationConfig`'s docstring.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .results import RegistrationResult


@dataclass(frozen=True)
class FreeSpaceRule:
    """Acceptance by free-space consistency (module docstring); how it was chosen is in
    :data:`FREE_SPACE`'s comment."""

    max_violation: float        # reject above this violating fraction (RegistrationResult.free_space)
    min_inlier_ratio: float     # at or below it, accept from this structure inlier ratio up
    max_slide: float | None = None   # and no direction much freer to slide than the next (slide_ratio); None: any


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
    free_space: FreeSpaceRule | None = None     # module docstring; None: free space is not looked at

    @classmethod
    def for_describer(cls, describer: str, free_space: bool = True) -> "VerificationConfig":
        """The thresholds tuned for a describer's registrations (:data:`TUNED`, the describers'
        with the free-space rule); the FPFH ones for a describer that has none. ``free_space``
        False: without the rule (where it is not measured, or no scans are at hand)."""
        tuned = TUNED.get(describer, TUNED["fpfh"])
        return tuned if free_space else replace(tuned, free_space=None)


#: The free-space rule of every describer's tuned thresholds (:data:`TUNED`; the violation does
#: not depend on how the pose was found). Chosen on the validation records of
#: ``bench/describer_cascade.py --records`` (worlds 150-159 + 170-174 HDL-64 <= 5 m and 160-174
#: VLP-16 <= 20 m any yaw; 2 868 registrations by PinNet, FPFH and the correlative search, of
#: 328 loop pairs and 628 wrong candidates), before any held-out world was scored with it:
#:
#: * ``max_violation = 0.15``: above the highest violation of any correctly registered loop
#:   (0.128 VLP-16, 0.097 HDL-64; medians 0.04 and 0.02), with room for the moving objects and
#:   glass of real scans (the real 32-beam pair at its reference pose: 0.08);
#: * ``min_inlier_ratio = 0.31``: just above the highest structure inlier ratio of any wrongly
#:   posed registration that passes ``max_violation`` (0.307, a correlative pose of an HDL-64
#:   pair > 30 m apart); right loop poses go down to 0.263 (VLP-16 pairs 20 m apart).
#:
#: With both, 948 of the 955 correctly registered loop poses there pass and no wrong pose does.
#: The rule asks nothing of the correspondence count, and of the fit (``coarse_ok``) only where
#: chi^2 fails: GICP can land a pose right from a coarse step that could not fit (as measured),
#: and free space judges the pose. It first asked chi^2 of every pose; since 2026-12-25 a pose
#: from a fitted coarse step passes without it (module docstring). On the validation records
#: (worlds 150-174) that accepts 19 more right poses -- 16 of loops, 3 of HDL-64 candidates > 30
#: m apart that share the place (wrong rejected by that label 318 -> 315 of 358) -- and no wrong
#: pose: no descriptor-stage pose there lies in the rule's region (violation <= 0.15, ratio >=
#: 0.31) with a wrong pose, with or without chi^2. (In the records of worlds 250-254 one does, an FPFH pose at 0.353 /
#: 0.150 of VLP-16 world 254, from no fit and chi^2 35 046, so still rejected.) VLP-16 loops
#: kept by the default cascade: 110 -> 112 of 120 on validation; 110 -> 117 on the records of
#: worlds 250-254 (already spent on the rule's first form). Measured after the change on held-
#: out worlds 260-264, twice (an earlier form of ``better_of``, then the final code; the same
#: verdicts): docs/BENCHMARKS.md, "A fitted pose GICP moved far".
#:
#: ``max_slide = 5.0`` (since 2026-12-25; :func:`slide_ratio`): on held-out worlds 260-264 the
#: path accepted an FPFH pose slid 2.79 m along a straight street (scans 38.8 m apart, no fit,
#: chi^2 6.0, violation 0.03) -- its weakest translation direction, the slide's own, 7.35 times
#: freer than the next. Chosen on the validation records of worlds 150-189 (``--records`` now
#: holds the information matrices; VLP-16 160-174, HDL-64 150-159 + 170-174 and 175-189: 242
#: right poses the path alone accepts, no wrong one in its region): 1.5 x the highest ratio of
#: a right *loop* pose there (3.26, VLP-16; p99 2.63), room for scenes not simulated. Above it on
#: validation: one right pose, of a candidate 38.8 m apart along a straight street (12.41) --
#: the same configuration as the wrong one, right by luck, now left to its stage's own checks.
#: Loops kept on validation unchanged (112 / 120, 208 / 208, 240 / 240). Held-out:
#: docs/BENCHMARKS.md, "A pose free to slide, and fresh held-out worlds".
#:
#: Not for the correlative search (``TUNED[CORRELATIVE]``): first it had the rule too, and on
#: held-out worlds 250-254 (VLP-16, 170 wrong candidates) 4 of its wrong poses passed it. The
#: validation records had said as much, unheeded: the descriptor stages' consistent (violation
#: <= 0.15) wrong poses reached ratios 0.234 (PinNet) and 0.068 (FPFH), well below 0.31, while
#: the correlative search's reached 0.307 -- it picks the pose of most overlap over every yaw and
#: shift, so its wrong poses are the aliases that look most like the right one, free space
#: included. The figures of the rule's violation and ratio as they ship were then measured on
#: worlds 255-259 (docs/BENCHMARKS.md, "Free space").
FREE_SPACE = FreeSpaceRule(max_violation=0.15, min_inlier_ratio=0.31, max_slide=5.0)

#: The correspondence-free stage of a registration cascade (``correlative.py``): it counts no
#: correspondences, so only its inlier ratio and chi^2 can verify it.
CORRELATIVE = "correlative"

#: Thresholds per describer, each chosen on validation worlds by ``pinnet.registration.tuning``
#: for that describer's keypoints and correspondences. A describer's registrations differ (PinNet
#: keeps a few hundred keypoints, FPFH a thousand), so one describer's thresholds do not fit another.
TUNED: dict[str, VerificationConfig] = {
    "fpfh": VerificationConfig(free_space=FREE_SPACE),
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
                                 overlap_inlier_ratio=0.71, free_space=FREE_SPACE),
    # The correlative search is never accepted on its own overlap: it maximises structure
    # overlap over every yaw and shift, so its overlap is no evidence -- on validation worlds
    # (``bench/describer_cascade.py``) wrong candidates reached 0.389 (HDL-64) and 0.356 (VLP-16),
    # and on held-out worlds 240-244 aliased wrong poses of sparse VLP-16 scans 0.52 (6 of 170
    # accepted at the 0.45 first chosen on validation; docs/BENCHMARKS.md, "Registration
    # cascade"). Nor by the free-space rule: first shipped with it, on held-out worlds 250-254
    # it accepted 4 wrong VLP-16 poses of 170 wrong candidates (FREE_SPACE's comment).
    # (Its coarse_ok is always True -- it fits no correspondences -- so a free-space rule given to
    # it would never be held back by chi^2 either.)
    CORRELATIVE: VerificationConfig(min_inlier_ratio=float("inf"), max_gicp_error=290.0, min_correspondence_inliers=0),
}


@dataclass(frozen=True)
class Verdict:
    accepted: bool
    inlier_ratio_ok: bool
    gicp_error_ok: bool
    coarse_ok: bool
    agreed_with: str | None = None   # accepted because this earlier stage found the same pose (cascade.py)
    free_space_ok: bool = True       # the pose broke no more free space than FreeSpaceRule.max_violation
    by_free_space: bool = False      # accepted by the free-space rule where inlier ratio, correspondences
                                     # or chi^2 failed
    ambiguous_with: str | None = None  # rejected: this better pose contradicts the one that stage
                                       # accepted on free space alone (cascade.py, RivalConfig)

    @property
    def reasons(self) -> tuple[str, ...]:
        """Why the candidate was rejected (empty when accepted). With a free-space rule, the
        rule did not accept it either: its violation was too high or not measured, its overlap
        below the rule's ratio, neither chi^2 nor a fitted coarse step stood behind it, or the
        pose was free to slide (``max_slide``)."""
        if self.accepted:
            return ()
        out = []
        if not self.inlier_ratio_ok:
            out.append("inlier ratio below threshold")
        if not self.gicp_error_ok:
            out.append("GICP error above threshold")
        if not self.coarse_ok:
            out.append("too few consistent correspondences")
        if not self.free_space_ok:
            out.append("pose contradicts the free space the scans saw")
        if self.ambiguous_with is not None:
            out.append(f"ambiguous: {self.ambiguous_with} accepted a different pose, on free space alone")
        return tuple(out)


def slide_ratio(information) -> np.ndarray:
    """How much more freely a pose could slide along its weakest direction than along the next:
    ``sqrt(l1 / l2)`` of the two largest eigenvalues of the translation block of the covariance
    (``information^-1``; its marginal, so rotation is free), for one (6, 6) information or a
    stack of them. A scalar calibration (``information.py``) cancels out. Near 1 where the scene
    pins the pose in every direction; large where it is a corridor for this pose -- a pose slid
    along a street so that only the street's walls still overlap."""
    info = np.asarray(information, np.float64)
    try:
        cov = np.linalg.inv(info)[..., 3:, 3:]
        lam = np.linalg.eigvalsh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    except np.linalg.LinAlgError:   # singular or not finite: not measured (NaN, never accepted by it)
        if info.ndim == 2:
            return np.float64(np.nan)
        return np.array([slide_ratio(i) for i in info.reshape(-1, 6, 6)]).reshape(info.shape[:-2])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(lam[..., -1] / lam[..., -2])


def threshold_checks(inlier_ratio, gicp_error, coarse_ok, num_correspondence_inliers,
                     config: VerificationConfig, free_space=None, slide=None) -> tuple[np.ndarray, ...]:
    """The checks of the module docstring, elementwise over scalars or arrays (the tuning
    scores stored records with the same function ``verify`` uses): the inlier ratio, chi^2 and
    correspondence checks as they stand, then free space -- not contradicted (``free``), and
    consistent with enough overlap for the free-space rule to accept, with chi^2 or a fitted
    coarse step behind it (``free_path``); :func:`accepted_by` combines them.
    ``free_space`` None or NaN: not measured, so neither rejected nor accepted by it.
    ``slide`` (:func:`slide_ratio` of the poses' information): held against the rule's
    ``max_slide``; None: not measured, so not held against it (NaN: not accepted by the path)."""
    ratio = np.asarray(inlier_ratio, np.float64)
    inl = ratio >= config.min_inlier_ratio
    chi = np.asarray(gicp_error, np.float64) <= config.max_gicp_error   # NaN compares False: rejected
    enough = np.asarray(num_correspondence_inliers) >= config.min_correspondence_inliers
    if config.overlap_inlier_ratio is not None:
        enough = enough | (ratio >= config.overlap_inlier_ratio)
    fitted = np.asarray(coarse_ok, bool)
    coarse = fitted & enough
    free = np.ones(np.broadcast(inl, coarse).shape, bool)
    free_path = np.zeros_like(free)
    rule = config.free_space
    if rule is not None and free_space is not None:
        fs = np.asarray(free_space, np.float64)
        free = free & ~(fs > rule.max_violation)          # NaN compares False: not rejected
        free_path = free_path | ((fs <= rule.max_violation) & (ratio >= rule.min_inlier_ratio) & (chi | fitted))
        if rule.max_slide is not None and slide is not None:
            free_path = free_path & (np.asarray(slide, np.float64) <= rule.max_slide)
    return inl, chi, coarse, free, free_path


def accepted_by(inl, chi, coarse, free, free_path):
    """Acceptance from :func:`threshold_checks`' five checks (elementwise): the stage's own
    three, or the free-space path; never a pose that contradicts free space."""
    return ((inl & coarse & chi) | free_path) & free


def verify(result: RegistrationResult, config: VerificationConfig = VerificationConfig()) -> Verdict:
    """Accept or reject one registration (see the module docstring). The default config is
    FPFH's thresholds without the free-space rule; :meth:`VerificationConfig.for_describer`
    gives the tuned ones with it."""
    inl, chi, coarse, free, free_path = (bool(x) for x in threshold_checks(
        result.inlier_ratio, result.gicp_error, result.coarse_ok, result.num_correspondence_inliers, config,
        result.free_space, slide_ratio(result.information)))
    accepted = bool(accepted_by(inl, chi, coarse, free, free_path))
    return Verdict(accepted, inl, chi, coarse, free_space_ok=free,
                   by_free_space=accepted and not (inl and coarse and chi))
