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
* when none is accepted, the better of the rejected ones (:func:`pipeline.better_of`: the
  same pose -> more consistent correspondences, otherwise more source structure on the
  target), so a caller that wants a pose anyway (register-pairs' ``T``) gets the likelier one.

A stage registers (and a later describer describes) only when a pair reaches it, so a pair
the first stage verifies costs what it cost before.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pinnet.description import Description

from .correlative import CorrelativeConfig, correlative_register
from .gicp import PreparedCloud
from .pipeline import RegistrationConfig, better_of, register
from .results import RegistrationResult
from .verification import CORRELATIVE, Verdict, VerificationConfig, verify


@dataclass(frozen=True)
class Stage:
    """One step of a cascade: its name, the registration it makes of the pair (called only
    when the pair reaches it) and the thresholds that registration is verified by."""

    name: str
    register: Callable[[], RegistrationResult]
    verification: VerificationConfig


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
    ``VerificationConfig.for_describer("correlative")``."""
    return Stage(CORRELATIVE, lambda: correlative_register(source_cloud, target_cloud, config, search),
                 VerificationConfig.for_describer(CORRELATIVE))


@dataclass(frozen=True)
class CascadeResult:
    result: RegistrationResult
    verdict: Verdict
    describer: str              # the stage that gave ``result``
    tried: tuple[str, ...]      # the stages that registered the pair, in order


def register_cascade(stages: Sequence[Stage], inlier_radius: float = RegistrationConfig.inlier_radius) \
        -> CascadeResult:
    """Register a pair with each stage in turn until one is verified (module docstring);
    ``inlier_radius`` as the stages' ``RegistrationConfig`` (for :func:`better_of`)."""
    if not stages:
        raise ValueError("a registration cascade needs at least one stage")
    best: CascadeResult | None = None
    tried: list[str] = []
    for stage in stages:
        result = stage.register()
        verdict = verify(result, stage.verification)
        tried.append(stage.name)
        if verdict.accepted:
            return CascadeResult(result, verdict, stage.name, tuple(tried))
        if best is None or better_of(best.result, result, inlier_radius) is result:
            best = CascadeResult(result, verdict, stage.name, ())
    assert best is not None
    return CascadeResult(best.result, best.verdict, best.describer, tuple(tried))
