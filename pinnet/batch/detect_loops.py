"""``pinnet detect-loops``: describe every frame of a sequence, query the earlier frames, and
write one JSON line per query frame (DESIGN.md "Contracts"):

    {"query": i, "match": j | null, "distance": d | null, "T": [16] | null, "accepted": bool | null}

* Frame i searches j < i - exclude (the database's same-robot window), then is stored.
* ``distance``: the paper's d(P, Q) for ``pinnet`` / ``fpfh`` (mean of the s = 256 smallest
  local-descriptor distances), Scan Context's shift-minimised cosine distance for
  ``scancontext``; lower = more similar. null when there is no match (no earlier frame yet,
  or a frame without keypoints).
* ``T``: match-from-query from the engine's registration of the best candidate
  (:mod:`pinnet.batch.engine`), whether verification accepts it or not. With
  ``EngineConfig.register_top`` = N > 1 the N best candidates by d(P, Q) are registered and
  the match is the verified one with the shortest translation (else the first). With
  ``EngineConfig.loop_radius`` = R the match is the first registered candidate that verifies
  and whose registered translation is below R; when none is, the query reports no loop
  (``match``, ``T`` and ``accepted`` null, a ``rejected`` count of the candidates
  registered); so is a query none of whose candidates could be registered. With
  ``EngineConfig.track_loops`` = W, a query none of whose candidates verifies (within R when
  set) after a query that reported a verified loop to frame m also registers the stored
  frames m - W .. m + W and reports the first of them (by d(P, Q)) the same rule takes;
  ``distance`` is then that frame's d(P, Q). With ``EngineConfig.track_prior`` those frames
  are first registered by GICP from the pose the previous loop and one odometry step (GICP
  between the two queries' scans) predict, nearest first, and accepted on geometry alone
  (:mod:`pinnet.registration.prior`); such a line carries ``"followed": true``. The
  descriptor registration of the window runs only when none of them verifies; ``rejected``
  then counts the registrations of both. ``T`` is null with
  ``register=False`` and always for ``scancontext`` (it estimates a yaw, not a pose).
* ``accepted``: the engine's verification verdict on that registration (an extra field the
  contract's readers ignore); null when not registered. The place-recognition metrics use
  ``distance`` only, so the PR curve is that of retrieval; a tool wanting only verified
  loops filters on ``accepted``.
* A frame whose scan cannot be read or described gets a line with ``match`` null and an
  ``error`` field (a warning goes to stderr) and the run goes on; evaluation counts it as a
  miss. The same for a registration that fails (``T`` null, ``error``).
* With PinNet and ``threads`` = N > 1, N frames are described at once, one torch thread each,
  the next ones while this one is queried and registered (:mod:`pinnet.batch.ahead`); the
  lines are those of the one-at-a-time run. The summary's per-stage times then overlap:
  ``wall_s`` is the throughput.

No pose file is read (:func:`pinnet.batch.scans.open_scans`).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from pinnet.batch.ahead import ahead
from pinnet.batch.describers import LocalDescriber, make_describer, side_by_side
from pinnet.batch.engine import EngineConfig, LoopEngine, TrackedLoop, unretrieved
from pinnet.batch.jsonl import JsonLinesWriter, finite_or_none, transform_list
from pinnet.batch.scans import open_scans
from pinnet.batch.timing import StageTimer

__all__ = ["DETECT_METHODS", "DetectLoopsConfig", "DetectLoopsSummary", "choose_registration", "detect_loops"]

DETECT_METHODS = ("pinnet", "fpfh", "scancontext")


@dataclass(frozen=True)
class DetectLoopsConfig:
    describer: str = "fpfh"          # one of DETECT_METHODS
    weights: str | None = None       # PinNet checkpoint (describer "pinnet")
    threads: int | None = None       # describer threads (None: library default)
    # A wire codec file or "default": descriptions as a map server holds them (batch.describers)
    wire_codec: str | None = None
    engine: EngineConfig = field(default_factory=EngineConfig)

    def __post_init__(self) -> None:
        if self.describer not in DETECT_METHODS:
            raise ValueError(f"unknown describer {self.describer!r}; choose one of {', '.join(DETECT_METHODS)}")
        if self.describer == "scancontext" and self.wire_codec is not None:
            raise ValueError("a wire codec compresses local descriptors; scancontext has none")
        if self.describer == "scancontext" and self.engine.loop_radius is not None:
            raise ValueError("a loop radius needs registered candidates; scancontext estimates a yaw, not a pose")


@dataclass
class DetectLoopsSummary:
    out: str
    method: str
    frames: int
    matched: int                     # queries with a match
    registered: int
    accepted: int                    # queries whose reported registration verified (with a loop radius: loops reported)
    timings_ms: dict[str, dict[str, float]]   # per stage: load, describe, query, register
    per_scan_ms: float               # mean describe + query + register per frame (no disk I/O)
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def line(self) -> str:
        t = self.timings_ms
        parts = ", ".join(f"{k} {v['median']:.1f}" for k, v in t.items() if k != "load")
        reg = f", {self.accepted}/{self.registered} registrations accepted" if self.registered else ""
        return (f"wrote {self.out}: {self.frames} frames, {self.matched} with a match{reg}; "
                f"{self.method} median ms per frame: {parts}; {self.per_scan_ms:.1f} ms/scan, wall {self.wall_s:.1f} s")


def detect_loops(sequence: str | PathLike[str], out: str | PathLike[str],
                 config: DetectLoopsConfig = DetectLoopsConfig(), *, progress: bool = True,
                 describer: LocalDescriber | None = None) -> DetectLoopsSummary:
    """Run loop detection over ``sequence`` and write ``out`` (module docstring).

    ``describer`` overrides ``config.describer`` / ``weights`` (e.g. one loaded network shared
    by several runs). Raises DatasetError / DescriberUnavailable before writing anything when
    the input or the describer is unusable.
    """
    seq = open_scans(sequence)
    t_start = time.perf_counter()
    if config.describer == "scancontext" and describer is None:
        return _scan_context(seq, Path(out), config, progress, t_start)
    local = describer or make_describer(config.describer, config.weights, config.threads, config.wire_codec)
    return _local(seq, Path(out), local, config.engine, progress, t_start)


def _bar(total: int, progress: bool, desc: str):  # noqa: ANN202
    if not progress:
        return None
    from pinnet.progress import progress_bar

    return progress_bar(total, desc, "scan")


def _local(seq, out: Path, local: LocalDescriber, cfg: EngineConfig, progress: bool,  # noqa: ANN001
           t_start: float) -> DetectLoopsSummary:
    engine = LoopEngine(local.dim, local.max_keypoints, cfg, local.name)
    timer = StageTimer()
    matched = registered = accepted = 0
    last_loop: TrackedLoop | None = None   # the previous query's verified loop (loop tracking)
    bar = _bar(len(seq), progress, f"detect-loops ({local.name})")
    at_once, describe = side_by_side(local)

    def described(i: int):  # noqa: ANN202 - in a worker thread when frames are described side by side
        with timer("load"):
            scan = seq[i]
        with timer("describe"):
            return scan, describe(scan)

    # The next frames are described while this one is queried and registered (pinnet.batch.ahead).
    upcoming = ahead(range(len(seq)), described, at_once)
    try:
        with JsonLinesWriter(out) as writer:
            for i, result in upcoming:
                try:
                    scan, desc = result.result()
                except ValueError as exc:        # a corrupt or empty scan: this frame only
                    _skip(writer, i, f"cannot describe: {exc}", bar)
                    continue
                with timer("query"):
                    cands = engine.best_matches(i, desc, cfg.register_top if cfg.register else 1)
                cand = cands[0] if cands else None
                T = verdict = rejected = None
                error, followed = None, False
                if cfg.register and (cands or last_loop is not None):
                    def load(k: int, scan=scan, i=i):  # noqa: ANN001, ANN202
                        return scan if k == i else seq[k]

                    with timer("register"):
                        regs, errors = _register_candidates(engine, i, desc, cands, load)
                        k = _pick(regs, cfg.loop_radius)
                        if cfg.track_loops and last_loop is not None and (k is None or not regs[k][1].verdict.accepted):
                            k, more_errors = _track(engine, i, desc, cands, last_loop, regs, k, load)
                            errors += more_errors
                    if regs:
                        registered += 1                 # queries registered, like accepted
                        if k is None:
                            cand, rejected = None, len(regs)
                        else:
                            cand, reg = regs[k]
                            T, verdict, followed = reg.T, reg.verdict.accepted, reg.followed
                            accepted += int(verdict)
                    elif cfg.loop_radius is not None:   # nothing registered: nothing verified to report
                        cand = None
                    if errors:
                        error = "; ".join(errors)
                last_loop = TrackedLoop(i, cand.frame_index, T) if cand is not None and verdict else None
                matched += cand is not None
                engine.add(i, desc)
                line = {"query": i, "match": None if cand is None else cand.frame_index,
                        "distance": None if cand is None else finite_or_none(cand.distance),
                        "T": transform_list(T), "accepted": verdict}
                if error is not None:
                    line["error"] = error
                if rejected is not None:
                    line["rejected"] = rejected
                if followed:
                    line["followed"] = True
                writer.write(line)
                if bar is not None:
                    bar.update(1)
    finally:
        upcoming.close()
        if bar is not None:
            bar.close()
    return _summary(out, local.name, len(seq), matched, registered, accepted, timer, t_start,
                    ("describe", "query", "register"))


def _register_candidates(engine: LoopEngine, frame: int, desc, cands, load) -> tuple[list, list[str]]:  # noqa: ANN001
    """(candidate, Registered) for each candidate that could be registered, in the given
    order, and the errors of those that could not (e.g. that match's scan became unreadable)."""
    regs, errors = [], []
    for c in cands:
        try:
            regs.append((c, engine.register(frame, desc, c.frame_index, load)))
        except ValueError as exc:
            errors.append(f"cannot register with frame {c.frame_index}: {exc}")
    return regs, errors


def _track(engine: LoopEngine, i: int, desc, cands, last: TrackedLoop, regs: list, k: int | None,  # noqa: ANN001
           load) -> tuple[int | None, list[str]]:  # noqa: ANN001
    """Loop tracking (EngineConfig.track_loops / track_prior): register the stored frames near
    the previous query's loop -- from its pose first with ``track_prior``, then through the
    descriptors -- append them to ``regs`` and return the index there of the one reported
    (``k`` when none verifies) and the errors."""
    cfg = engine.config
    errors: list[str] = []
    if cfg.track_prior:
        try:
            followed, errors = engine.follow(i, desc, last, cfg.track_loops, load)
        except ValueError as exc:       # the loop's own scans became unreadable
            followed, errors = [], [f"cannot follow the loop to frame {last.match_frame}: {exc}"]
        t = _append_verified(regs, followed, cfg.loop_radius)
        if t is not None:
            return t, errors
    near = engine.near_frames(last.match_frame, i, cfg.track_loops, {c.frame_index for c in cands})
    tracked, more = _register_frames(engine, i, desc, near, load)
    t = _append_verified(regs, tracked, cfg.loop_radius)
    return (k if t is None else t), errors + more


def _append_verified(regs: list, tracked: list, loop_radius: float | None) -> int | None:
    """Append ``tracked`` to ``regs``; the index in ``regs`` of the one the rule picks, if it verified."""
    t = _pick(tracked, loop_radius)
    found = t is not None and tracked[t][1].verdict.accepted
    regs += tracked
    return len(regs) - len(tracked) + t if found else None


def _register_frames(engine: LoopEngine, frame: int, desc, frames: Sequence[int], load) -> tuple[list, list[str]]:  # noqa: ANN001
    """:func:`_register_candidates` for stored frames retrieval did not propose (loop tracking):
    each becomes a candidate with its registration's d(P, Q), best first, as retrieved ones are."""
    regs, errors = _register_candidates(engine, frame, desc, [unretrieved(f) for f in frames], load)
    regs = [(replace(c, distance=float(r.result.descriptor_distance)), r) for c, r in regs]
    return sorted(regs, key=lambda cr: cr[0].distance), errors


def _pick(regs: list, loop_radius: float | None) -> int | None:
    """:func:`choose_registration` over (candidate, Registered) pairs; None for none."""
    if not regs:
        return None
    return choose_registration([float(np.linalg.norm(r.T[:3, 3])) for _, r in regs],
                               [bool(r.verdict.accepted) for _, r in regs], loop_radius)


def choose_registration(shifts: Sequence[float], accepted: Sequence[bool],
                        loop_radius: float | None) -> int | None:
    """Which of a query's registered candidates it reports (best d(P, Q) first), from each
    registration's translation length and verdict (bench/loop_candidates.py scores the same rule).

    Without a radius: the verified one with the shortest translation, 0 when none verifies.
    With one: the first verified one whose translation is below it, None when there is none.
    """
    ok = [k for k, a in enumerate(accepted) if a]
    if loop_radius is not None:
        return next((k for k in ok if shifts[k] < loop_radius), None)
    return min(ok, key=lambda k: shifts[k]) if ok else 0


def _skip(writer: JsonLinesWriter, frame: int, why: str, bar) -> None:  # noqa: ANN001
    """A frame that cannot be described gets no prediction (evaluation counts it as a miss);
    the run goes on."""
    print(f"warning: frame {frame}: {why}", file=sys.stderr)
    writer.write({"query": frame, "match": None, "distance": None, "T": None, "accepted": None, "error": why})
    if bar is not None:
        bar.update(1)


def _scan_context(seq, out: Path, config: DetectLoopsConfig, progress: bool,  # noqa: ANN001
                  t_start: float) -> DetectLoopsSummary:
    from pinnet.baselines.scancontext import ScanContext, ScanContextConfig

    sc = ScanContext(ScanContextConfig(exclude=config.engine.exclude))
    timer = StageTimer()
    matched = 0
    bar = _bar(len(seq), progress, "detect-loops (scancontext)")
    try:
        with JsonLinesWriter(out) as writer:
            for i in range(len(seq)):
                try:
                    with timer("load"):
                        scan = seq[i]
                    with timer("describe"):
                        desc = sc.describe(scan)
                except ValueError as exc:
                    _skip(writer, i, f"cannot describe: {exc}", bar)
                    sc.add(np.zeros((sc.config.rings, sc.config.sectors)))  # keeps index == frame; never close
                    continue
                with timer("query"):
                    match, distance, _yaw = sc.query(desc)
                sc.add(desc)
                matched += match is not None
                writer.write({"query": i, "match": match, "distance": None if match is None else
                              finite_or_none(distance), "T": None, "accepted": None})
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return _summary(out, "scancontext", len(seq), matched, 0, 0, timer, t_start, ("describe", "query"))


def _summary(out: Path, method: str, frames: int, matched: int, registered: int, accepted: int,
             timer: StageTimer, t_start: float, compute_stages: tuple[str, ...]) -> DetectLoopsSummary:
    t = timer.summary()
    per_scan = sum(t[s]["total"] for s in compute_stages if s in t) / max(frames, 1)
    return DetectLoopsSummary(str(out), method, frames, matched, registered, accepted, t, round(per_scan, 2),
                              round(time.perf_counter() - t_start, 2))
