"""``pinnet register-pairs``: register listed frame pairs of a sequence with the default
registration (:func:`pinnet.registration.register`, with the upright hypothesis that
detect-loops' engine leaves off) and write one JSON line per pair (DESIGN.md "Contracts"):

    {"source": i, "target": j, "T": [16], "inlier_ratio": r, "gicp_error": chi2 | null,
     "free_space": v | null, "accepted": bool, "describer": name, "time_ms": t}

* ``T`` maps source points into the target frame (target-from-source): descriptor
  correspondences (mutual matches) -> consistency clique -> SVD -> GICP on the dense clouds,
  and for a pair the clique could not pin down the upright hypothesis too
  (:func:`pinnet.registration.register`, default :class:`RegistrationConfig`).
* ``fallbacks`` (``--fallback``; the CLI's default behind PinNet: FPFH, then the correlative
  search): a pair whose registration verification rejects is registered again by the next
  stage on the same clouds -- a second describer's correspondences, or the correspondence-free
  bird's-eye-view search (``pinnet.registration.correlative``) -- and the first pose its own
  stage's thresholds accept is kept, otherwise the best of the rejected ones
  (:func:`pinnet.registration.register_cascade`); ``describer`` names the stage that gave
  ``T``. With ``challenge`` (the default; ``--no-challenge`` turns it off) a pose accepted on
  free space alone is registered by the correlative search too and given up for a different
  pose that explains the scans better (``RivalConfig``): on held-out 16-beam worlds 275-284 it
  caught the 3 wrong poses the cascade had accepted and lost no right loop (not the flips of a
  locally half-turn-symmetric world, 290-294, which the search found too). A frame is described by a later describer only when one of its pairs needs it. Why:
  the learned and the handcrafted descriptors fail on different pairs, and on sparse pairs far
  apart both can fail while the scans' layout from above still agrees (docs/BENCHMARKS.md,
  "Registration cascade").
* ``inlier_ratio``: fraction of the source's structure voxels with a target voxel within
  0.5 m after ``T``; ``gicp_error``: chi^2 of the GICP correction; ``free_space``: the
  fraction of structure ``T`` puts where the other scan's beams passed through
  (``pinnet.registration.visibility``; scans in their sensors' frames); ``accepted``:
  :func:`pinnet.registration.verify` -- the describer's thresholds, or free space consistent
  with enough overlap (``FreeSpaceRule``), and never a pose that contradicts free space.
* ``gicp=False`` (``--no-gicp``): ``T`` is the SVD (+ clique) pose (no upright hypothesis:
  choosing between hypotheses needs GICP); the inlier ratio is
  measured at that pose, ``gicp_error`` is null, and ``accepted`` applies the inlier-ratio and
  correspondence checks only.
* ``time_ms``: the registration of the pair (matching, robust SVD, GICP -- twice when the
  upright hypothesis runs, again for each later stage --, checks), not the
  description of its scans nor the preparation of their clouds -- a frame is described and
  prepared once however many pairs use it (those costs are in the run summary). With
  PinNet and ``threads`` > 1, that many frames are described at once, one torch thread each
  (``pinnet.batch.ahead``), the next ones while a pair is registered.

No pose file is read.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from os import PathLike
from typing import Any

import numpy as np

from pinnet.batch.ahead import ahead
from pinnet.batch.describers import LocalDescriber, make_describer, side_by_side
from pinnet.batch.jsonl import JsonLinesWriter, finite_or_none, transform_list
from pinnet.batch.scans import open_scans, read_pairs
from pinnet.batch.timing import StageTimer
from pinnet.description import Description
from pinnet.registration import (
    PreparedCloud,
    RegistrationConfig,
    VerificationConfig,
    coarse_align,
    inlier_ratio,
    prepare_cloud,
)
from pinnet.registration.cascade import RivalConfig, correlative_stage, descriptor_stage, register_cascade
from pinnet.registration.verification import CORRELATIVE

__all__ = ["RegisterPairsConfig", "RegisterPairsSummary", "register_pairs"]


@dataclass(frozen=True)
class RegisterPairsConfig:
    describer: str = "fpfh"          # pinnet | fpfh
    weights: str | None = None       # PinNet's, whichever stage it is
    threads: int | None = None
    gicp: bool = True
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    # The first stage's thresholds (None: VerificationConfig.for_describer(describer)); later
    # stages are verified by their own tuned ones.
    verification: VerificationConfig | None = None
    # Later stages for the pairs whose registration verification rejects, in order: describer
    # names or "correlative" (module docstring; ``pinnet.registration.cascade``). Empty: the
    # first describer alone, as before 2026-12-24.
    fallbacks: tuple[str, ...] = ()
    # Challenge a pose accepted on free space alone with the correlative search's pose
    # (``pinnet.registration.cascade.RivalConfig``; about half of the 16-beam pairs then also
    # pay that search, ~0.3 s; it needs the correlative stage among ``fallbacks``).
    challenge: bool = True


@dataclass
class RegisterPairsSummary:
    out: str
    pairs: int
    accepted: int
    # describe (the first describer) / prepare per frame, register per pair, and
    # "describe <name>" per frame a later describer described
    timings_ms: dict[str, dict[str, float]]
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def line(self) -> str:
        t = self.timings_ms
        parts = ", ".join(f"{k} {v['median']:.1f}" for k, v in t.items() if k != "load")
        return (f"wrote {self.out}: {self.pairs} pairs, {self.accepted} accepted; median ms: {parts}; "
                f"wall {self.wall_s:.1f} s")


def register_pairs(sequence: str | PathLike[str], pairs: str | PathLike[str], out: str | PathLike[str],
                   config: RegisterPairsConfig = RegisterPairsConfig(), *, progress: bool = True,
                   describer: LocalDescriber | None = None) -> RegisterPairsSummary:
    """Register every pair of the ``pairs`` file and write ``out`` (module docstring)."""
    t_start = time.perf_counter()
    seq = open_scans(sequence)
    todo = read_pairs(pairs, len(seq))                      # bad input fails before any work
    if config.weights is not None and "pinnet" not in (config.describer, *config.fallbacks):
        raise ValueError("weights are for PinNet, which is neither the describer nor a fallback")
    local = describer or make_describer(config.describer, config.weights if config.describer == "pinnet" else None,
                                        config.threads)
    later = _fallback_describers(config, local)
    reg_cfg = config.registration
    timer = StageTimer()
    # Each frame once (pairs often share frames); freed after its last use.
    last_use: dict[int, int] = {}
    for k, (i, j) in enumerate(todo):
        last_use[i] = last_use[j] = k
    frames: dict[int, _Frame] = {}
    at_once, describe = side_by_side(local)

    def made(index: int) -> _Frame:   # in a worker thread when frames are made side by side
        with timer("load"):
            scan = seq[index]
        with timer("describe"):
            desc = describe(scan)
        with timer("prepare"):
            g = reg_cfg.gicp
            cloud = prepare_cloud(scan, g.voxel, g.num_neighbors, g.num_threads)
        return _Frame(scan if later else None, desc, cloud)   # the scan only for later describers

    # Frames in the order pairs first need them, the next ones made while a pair is registered.
    upcoming = ahead(dict.fromkeys(f for pair in todo for f in pair), made, at_once)

    def frame(index: int) -> _Frame:
        while index not in frames:
            done, result = next(upcoming)
            frames[done] = result.result()   # a frame that cannot be read fails the run, as before
        return frames[index]

    described_ms = 0.0   # later describers' descriptions made during this pair

    def described(f: _Frame, d: LocalDescriber) -> Description:
        nonlocal described_ms
        if d.name not in f.later:
            t = time.perf_counter()
            f.later[d.name] = d.describe(f.scan)
            ms = (time.perf_counter() - t) * 1e3
            timer.add(f"describe {d.name}", ms)
            described_ms += ms
        return f.later[d.name]

    verification = config.verification or VerificationConfig.for_describer(local.name)
    accepted = 0
    bar = None
    if progress:
        from pinnet.progress import progress_bar

        bar = progress_bar(len(todo), "register-pairs", "pair")
    try:
        with JsonLinesWriter(out) as writer:
            for k, (i, j) in enumerate(todo):
                src, tgt = frame(i), frame(j)
                described_ms = 0.0
                t0 = time.perf_counter()
                used = local.name
                if config.gicp:
                    stages = [descriptor_stage(local.name, lambda: (src.description, tgt.description),
                                               src.cloud, tgt.cloud, reg_cfg, verification)]
                    for name, d in later:
                        if d is None:
                            stages.append(correlative_stage(src.cloud, tgt.cloud, reg_cfg))
                        else:
                            stages.append(descriptor_stage(name, lambda d=d: (described(src, d), described(tgt, d)),
                                                           src.cloud, tgt.cloud, reg_cfg))
                    rival = RivalConfig() if config.challenge else None
                    c = register_cascade(stages, reg_cfg.inlier_radius, rival=rival)
                    T, ratio, chi2, ok = c.result.T, c.result.inlier_ratio, c.result.gicp_error, c.verdict.accepted
                    free_space = c.result.free_space
                    used = c.describer
                else:
                    coarse = coarse_align(src.description, tgt.description, reg_cfg)
                    T = coarse.T
                    ratio = inlier_ratio(src.cloud, tgt.cloud, T, reg_cfg.inlier_radius, True,
                                         reg_cfg.gicp.num_threads)
                    v = verification
                    chi2 = free_space = None
                    # the count always applies: the overlap rule is about ratios after GICP
                    ok = bool(ratio >= v.min_inlier_ratio and coarse.fit.ok
                              and coarse.fit.num_inliers >= v.min_correspondence_inliers)
                ms = (time.perf_counter() - t0) * 1e3 - described_ms
                timer.add("register", ms)
                accepted += int(ok)
                writer.write({"source": i, "target": j, "T": transform_list(T),
                              "inlier_ratio": finite_or_none(ratio), "gicp_error": finite_or_none(chi2),
                              "free_space": finite_or_none(free_space), "accepted": bool(ok), "describer": used,
                              "time_ms": round(ms, 3)})
                for f in {i, j}:
                    if last_use[f] == k:
                        frames.pop(f, None)
                if bar is not None:
                    bar.update(1)
    finally:
        upcoming.close()
        if bar is not None:
            bar.close()
    return RegisterPairsSummary(str(out), len(todo), accepted, timer.summary(),
                                round(time.perf_counter() - t_start, 2))


@dataclass
class _Frame:
    """What a frame's pairs need: its scan (for later describers), description and cloud."""

    scan: np.ndarray | None
    description: Description
    cloud: PreparedCloud
    later: dict[str, Description] = field(default_factory=dict)   # later describers', made when needed


def _fallback_describers(config: RegisterPairsConfig, local: LocalDescriber) \
        -> list[tuple[str, LocalDescriber | None]]:
    """The later stages as (name, describer); None for the correspondence-free one."""
    if config.fallbacks and not config.gicp:
        raise ValueError("fallback stages need GICP: verification after GICP decides when they run "
                         "(drop --no-gicp or the fallbacks)")
    names = [local.name]
    out: list[tuple[str, LocalDescriber | None]] = []
    for name in config.fallbacks:
        if name in names:
            raise ValueError(f"fallback {name!r} is already a stage of the cascade ({' -> '.join(names)})")
        names.append(name)
        out.append((name, None if name == CORRELATIVE
                    else make_describer(name, config.weights if name == "pinnet" else None, config.threads)))
    return out
