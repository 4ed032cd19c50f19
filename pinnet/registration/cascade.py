"""Registration by a cascade of stages (ours, beyond the paper).

The learned descriptors and the handcrafted FPFH ones fail on different pairs, and on sparse
16-beam pairs far apart both can fail while the correspondence-free correlative search
(``correlative.py``) still finds the pose (docs/BENCHMARKS.md, "Registration cascade"). So a
pair is registered by the first stage and, when verification rejects that registration, by
the next one on the same prepared clouds, and so on:

* the first registration its own stage's thresholds accept is kept
  (:meth:`VerificationConfig.for_describer`: describers keep different numbers of keypoints
  and consistent correspondences, and the correlative search counts none, so each is judged
  by the thresholds chosen for it);
* the correlative search's own overlap never verifies it: the search maximises overlap over
  every yaw and shift, so in repetitive or corridor-like scenes a wrong pose can overlap as
  much as a right one -- and not by the free-space rule either (``verification.FREE_SPACE``:
  its wrong poses are the aliases most like the right one, free space included). Its pose is
  what a pair gets when no stage verifies one (below);
* optionally (``agreement``, off by default), a rejected registration that lands on the same
  pose as an earlier stage's is accepted. Off because agreement is not independence: GICP
  carries two coarse poses into the same wrong basin often enough that on held-out sparse
  16-beam scans it accepted wrong poses (docs/BENCHMARKS.md, "Registration cascade");
* optionally (``rival``; off in this function by default, on in ``register-pairs`` since
  2026-12-25 (d)), a pose accepted on free space alone
  (``Verdict.by_free_space``: too few consistent correspondences, or chi^2 or the inlier ratio
  failing, but overlap enough and no free space broken) -- the weakest acceptance -- is
  challenged: the later stages (``RivalConfig.challengers``: by default the correlative search
  alone) register the pair too, and when one lands on a different pose
  that explains the scans at least as well (as much source structure on the target or more,
  ``margin`` = 0 since 2026-12-25 (f); no more free space broken) the pair is ambiguous. That
  rival is kept if its own stage's checks accept it outright, otherwise the pair is rejected
  with the rival's pose as its ``T``. Why: on held-out 16-beam worlds 275-279 two loop pairs
  were accepted this way 4.5-4.8 m off (fits of 4-5 correspondences) while the correlative
  search found the true pose with 0.56 of the structure on the target against 0.43. It costs:
  about half of the 16-beam loops are accepted on free space alone, and each then also pays
  the correlative search (1.5x the median time per 16-beam candidate on held-out worlds
  285-289; docs/BENCHMARKS.md, "A rival pose", "The challenge by the correlative search
  alone");
* when none is accepted, the better of the rejected ones (:func:`pipeline.better_of`: one
  consistent with free space before one contradicting it; then the same pose -> more
  consistent correspondences, otherwise more source structure on the target), so a caller
  that wants a pose anyway (register-pairs' ``T``) gets the likelier one.

A stage registers (and a later describer describes) only when a pair reaches it, so a pair
the first stage verifies costs what it cost before.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from pinnet.description import Description

from .correlative import CorrelativeConfig, correlative_register
from .gicp import PreparedCloud
from .pipeline import RegistrationConfig, better_of, register, same_pose
from .results import RegistrationResult
from .verification import CORRELATIVE, FREE_SPACE, Verdict, VerificationConfig, verify


@dataclass(frozen=True)
class Stage:
    """One step of a cascade: its name, the registration it makes of the pair (called only
    when the pair reaches it) and the thresholds that registration is verified by; optionally
    ``challenge``, the registration it makes when it challenges a pose (given with what counts
    as the same pose: metres, degrees), which may leave that pose out of its search (the
    correlative stage's does; None: ``register``)."""

    name: str
    register: Callable[[], RegistrationResult]
    verification: VerificationConfig
    challenge: Callable[[np.ndarray, float, float], RegistrationResult] | None = None


def descriptor_stage(name: str, describe: Callable[[], tuple[Description, Description]],
                     source_cloud: PreparedCloud, target_cloud: PreparedCloud,
                     config: RegistrationConfig = RegistrationConfig(),
                     verification: VerificationConfig | None = None) -> Stage:
    """A describer's stage: ``describe`` gives the pair's (source, target) descriptions when the
    pair reaches it; verified by ``verification`` (default: the describer's tuned thresholds)."""
    checks = verification or VerificationConfig.for_describer(name)
    return Stage(name, lambda: register(*describe(), source_cloud, target_cloud, config), checks)


def correlative_stage(source_cloud: PreparedCloud, target_cloud: PreparedCloud,
                      config: RegistrationConfig = RegistrationConfig(),
                      search: CorrelativeConfig = CorrelativeConfig()) -> Stage:
    """The correspondence-free stage (``correlative.py``), verified by
    ``VerificationConfig.for_describer("correlative")``; as a challenger it leaves out the
    peak at the challenged pose (``correlative_register(other_than=...)``)."""
    return Stage(CORRELATIVE, lambda: correlative_register(source_cloud, target_cloud, config, search),
                 VerificationConfig.for_describer(CORRELATIVE),
                 lambda T, metres, degrees: correlative_register(source_cloud, target_cloud, config, search,
                                                                 other_than=T, within=(metres, degrees)))


@dataclass(frozen=True)
class CascadeResult:
    result: RegistrationResult
    verdict: Verdict
    describer: str              # the stage that gave ``result``
    tried: tuple[str, ...]      # the stages that registered the pair, in order


@dataclass(frozen=True)
class AgreementConfig:
    """When two stages' rejected registrations of a pair land on the same pose, the pair is
    accepted (module docstring: opt-in; it accepted wrong poses on held-out 16-beam scans)."""

    # The agreeing pose still has to overlap this much (structure voxels). Agreement is not
    # independence: GICP can carry two stages' coarse poses into the same wrong basin. On the
    # validation worlds (``bench/describer_cascade.py --records``: HDL-64 150-159 + 170-174, 566
    # candidates; VLP-16 160-174, 390) two stages agreed on a wrong pose 16 times, at ratios
    # up to 0.349 (VLP-16; 0.197 HDL-64): the threshold is just above that, 0.36 -- which is
    # also PinNet's own ``min_inlier_ratio``. Loops kept there: 314 / 328 (270 without agreement);
    # on held-out worlds 245-249 it let 3 wrong VLP-16 poses through, hence off by default (these
    # figures predate leaving out stages that could not fit, coarse_ok False).
    min_inlier_ratio: float = 0.36
    degrees: float = 1.0             # "the same pose": within this rotation ...
    # ... and within the stages' RegistrationConfig.inlier_radius (0.5 m) of translation


@dataclass(frozen=True)
class RivalConfig:
    """When a pose accepted on free space alone is challenged by the later stages' poses
    (module docstring; opt-in)."""

    # The rival's structure inlier ratio is at least the accepted one's plus this. 0: a
    # different pose that puts as much of the source on the target is an alternative the pair
    # cannot tell apart, whatever the stage that found it. Until 2026-12-25 (f) it was 0.05
    # ("clearly more"); on held-out worlds 300-304 seven FPFH poses 2.4-3.5 m off along rows
    # of containers (wrong candidates whose scans share the place) were accepted beside rivals
    # at the true pose with +0.024-0.036 of the structure. Scored offline on every stored set
    # of records (VLP-16 validation 160-174 and held-out 250-254, 275-299; HDL-64 validation
    # 160-169 and held-out 295-299), 0 and 0.02 give the verdicts of 0.05 but on 300-304, where
    # they catch all seven and lose no right loop (docs/BENCHMARKS.md, "A rival at least as
    # good"). Judged afterwards on fresh held-out worlds 305-309: 95.8 % of the
    # 16-beam loops kept, no wrong pose.
    margin: float = 0.0
    translation: float = 1.0   # "a different pose": farther than this [m] from the accepted one ...
    degrees: float = 5.0       # ... or turned more than this
    # The later stages that challenge (None: every one). The correlative search alone: on the
    # records of worlds 160-174 (validation), 250-254, 275-279 and 280-284 (VLP-16, 1 260
    # candidates, 277 challenged) it gives the verdicts of every later stage challenging -- each
    # caught wrong pose was caught by its pose -- and spares a PinNet acceptance FPFH's
    # description and registration (docs/BENCHMARKS.md, "A rival pose").
    challengers: tuple[str, ...] | None = (CORRELATIVE,)


def register_cascade(stages: Sequence[Stage], inlier_radius: float = RegistrationConfig.inlier_radius,
                     agreement: AgreementConfig | None = None,
                     rival: RivalConfig | None = None) -> CascadeResult:
    """Register a pair with each stage in turn until one is verified, or until a stage's pose
    agrees with an earlier stage's (``agreement``; None: off); a pose verified on free space
    alone is challenged by the later stages (``rival``; None: off) (module docstring);
    ``inlier_radius`` as the stages' ``RegistrationConfig``."""
    if not stages:
        raise ValueError("a registration cascade needs at least one stage")
    best: CascadeResult | None = None
    earlier: list[tuple[str, RegistrationResult]] = []
    tried: list[str] = []
    for k, stage in enumerate(stages):
        result = stage.register()
        verdict = verify(result, stage.verification)
        tried.append(stage.name)
        if verdict.accepted:
            if rival is not None and verdict.by_free_space and k + 1 < len(stages):
                return _challenged(CascadeResult(result, verdict, stage.name, ()), stages[k + 1:], tried, rival)
            return CascadeResult(result, verdict, stage.name, tuple(tried))
        # a stage that could not fit (coarse_ok False) refines a pose it did not find: no evidence;
        # a pose that contradicts free space is not made acceptable by another stage finding it
        # (measured against FREE_SPACE whatever the stage's own thresholds: the correlative
        # search's have no free-space rule, yet its pose may contradict free space)
        credible = verdict.gicp_error_ok and result.coarse_ok and not result.free_space > FREE_SPACE.max_violation
        if agreement is not None and credible and result.inlier_ratio >= agreement.min_inlier_ratio:
            partner = next((name for name, other in earlier
                            if same_pose(other.T, result.T, inlier_radius, agreement.degrees)), None)
            if partner is not None:
                return CascadeResult(result, replace(verdict, accepted=True, agreed_with=partner), stage.name,
                                     tuple(tried))
        if credible:
            earlier.append((stage.name, result))
        if best is None or better_of(best.result, result, inlier_radius) is result:
            best = CascadeResult(result, verdict, stage.name, ())
    assert best is not None
    return CascadeResult(best.result, best.verdict, best.describer, tuple(tried))


def _challenged(held: CascadeResult, later: Sequence[Stage], tried: list[str], rival: RivalConfig) -> CascadeResult:
    """``held``, accepted on free space alone, against the later stages' poses (module docstring)."""
    pose, challengers = held.result, []
    for stage in later:
        if rival.challengers is not None and stage.name not in rival.challengers:
            continue
        result = (stage.register() if stage.challenge is None
                  else stage.challenge(pose.T, rival.translation, rival.degrees))
        tried.append(stage.name)
        if _rivals(result, pose, rival):
            challengers.append((result, stage))
    if not challengers:
        return replace(held, tried=tuple(tried))
    result, stage = max(challengers, key=lambda c: c[0].inlier_ratio)
    verdict = verify(result, stage.verification)
    if verdict.accepted and not verdict.by_free_space:
        return CascadeResult(result, verdict, stage.name, tuple(tried))
    return CascadeResult(result, replace(verdict, accepted=False, by_free_space=False, ambiguous_with=held.describer),
                         stage.name, tuple(tried))


def _rivals(result: RegistrationResult, pose: RegistrationResult, rival: RivalConfig) -> bool:
    """A different pose with more structure on the target and no more free space broken."""
    if not (result.free_space <= pose.free_space):   # NaN (not measured) compares False: no rival
        return False
    return (result.inlier_ratio >= pose.inlier_ratio + rival.margin
            and not same_pose(pose.T, result.T, rival.translation, rival.degrees))
