"""The fleet map server: Zenoh ingest, MCAP log, loop closing, pose graph, map updates.

    server = MapServer(ServerConfig(fleet="f1", record=Path("run.mcap"), out=Path("out")))
    server.start()          # --resume: rebuilds the state from the log first
    ...                     # robots publish keyframes; server.status() is also on map/status
    server.stop()           # drains, writes the exports, closes the MCAP file

Threads
    Zenoh callbacks only enqueue: keyframes, robot statuses and liveliness events go into a
    bounded inbox (items and bytes; an overflow is counted as ``queue_overflow`` and dropped,
    the robot resends what was never acknowledged). The map/status queryable answers from a
    snapshot. ONE worker thread does everything else, so the state needs no locks and its
    evolution is a pure function of what the worker saw.

The worker, each turn
    1. ingest everything queued: decode + validate (ProtocolError -> ``rejected_messages
       [reason]``), key/body agreement (``protocol.check_message_key``), descriptor
       dimension, dedupe by (robot, seq) (a duplicate is re-acknowledged, not re-added),
       gaps (seq must be the robot's next; later ones are held, at most
       ``max_held_per_robot``, until the gap fills); log each admitted sample, commit the
       log (the MCAP chunk is handed to the OS, fsync per RecorderConfig), THEN send the
       acks of the batch;
    2. one unit of work: verify one candidate of the keyframe in progress, or finish it
       (optimise every ``optimize_every`` keyframes and after loops), or retry a candidate
       whose dense scans could not be fetched, or start the next ready keyframe (graph +
       loop closer -> candidates);
    3. publish MapUpdate (at most every ``publish_period_s``) and the Foxglove views.

Load shedding: once more than ``shed_backlog`` admitted keyframes wait, keyframes skip their
loop query (journalled as the ``kf`` op's ``propose``) until the backlog is down to half of
it; they still join the graph and the databases, so later queries find them. Keyframes are
never dropped; the per-robot ``shed_queries`` count says how many skipped their query.

Rejection reasons (status ``rejected_messages``)
    ``bad_key``, ``malformed`` (not msgpack, truncated, empty), ``unsupported_version``,
    ``wrong_kind``, ``non_finite``, ``oversized``, ``invalid`` (any other protocol rule),
    ``robot_mismatch`` / ``seq_mismatch`` (body vs key), ``descriptor_dim`` (not this
    server's describer), ``unknown_codec`` (compact descriptor codes of a codec this server
    does not hold, ``mapserver.wire_codecs``), ``gap_overflow`` (too far ahead of the robot's next seq),
    ``backlog_full`` and ``queue_overflow`` (load shedding; the robot resends). Per robot,
    ``rejected`` counts loop candidates that failed verification, and a candidate is counted
    for both robots it joins.

Determinism and --resume
    Every state change is a journal op written to the log (``/server/journal``) and applied
    by one function, ``_apply``, both live and on replay:

    ``kf``    {robot, seq}: graph.add_keyframe + loop_closer.add_keyframe of a logged keyframe
    ``cand``  {id, robot_a, seq_a, robot_b, seq_b, distance, corr}: a loop candidate
    ``loop``  {id, accepted, reason, T, information, inlier_ratio, gicp_error}: its verdict
              (accepted: graph.add_loop)
    ``drop``  {id, reason}: a candidate given up (its scans could not be fetched)
    ``done``  {robot, seq}: the keyframe's candidates are all resolved or deferred
    ``opt``   {full}: graph.optimize(full)
    ``loc``   {robot, seq, accepted, reason, T, inlier_ratio}: a prior-map localisation of a
              keyframe (accepted: graph.add_map_anchor); re-applied on --resume, never re-run

Prior map and other sessions (docs/MULTISESSION.md)
    ``prior_map``: the prior map's frame is the map frame; a robot not yet placed is localised
    (its dense scan, mapserver.prior_map) at its first keyframe and every ``retry_every``
    keyframes after, one localisation per unit of work; ``map/localize`` answers single
    keyframes on its own thread. ``merge_logs``: after --resume, other sessions' keyframes and
    dense scans are taken in as if their robots sent them now and processed live.
    ``archive_scans``: every keyframe's dense scan is fetched and logged, for later sessions.

    --resume reads the log in order, re-writes it into the new log, feeds the logged samples
    through the same ingest state (dedupe, gaps) without re-acknowledging them, loads the
    logged dense scans into the scan cache, and applies the journal ops. Loop verdicts are
    therefore RE-APPLIED, not re-computed (verification depends on dense scans fetched over
    the network, which may time out, so a re-run is not guaranteed to decide the same); the
    graph sees exactly the calls of the first run in the same order, and FleetGraph is
    deterministic, so poses come out identical. What the log holds but the journal does not
    (keyframes acknowledged but not yet processed when the server died, candidates not yet
    verified) is then processed live. Live processing is deterministic too whenever the
    dense scans can be fetched: a keyframe is finished (all its candidates verified) before
    the next one starts, and optimisation points depend on keyframe and loop counts only;
    so a run killed at any moment and resumed equals an uninterrupted run over the same
    inputs in the same order.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

import protocol
from mapserver.graph import FleetGraph, GraphConfig
from mapserver.wire_codecs import DescriptorMismatch, UnknownCodec, WireCodecs
from mapserver.recorder import (
    EVENTS_TOPIC,
    JOURNAL_TOPIC,
    LOOP_SCENE_TOPIC,
    MAP_CLOUD_TOPIC,
    MAP_LOOPS_TOPIC,
    MAP_UPDATE_TOPIC,
    REJECTED_TOPIC,
    TF_TOPIC,
    LoggedMessage,
    LogReader,
    LogReadReport,
    McapRecorder,
    RecorderConfig,
    ack_topic,
    frame_transforms,
    graph_scene,
    keyframe_cloud_topic,
    point_cloud,
    poses_in_frame,
    read_json,
    trajectory_topic,
)
from protocol import Ack, AcceptedLoop, Keyframe, KeyframePoses, MapUpdate, ProtocolError, RobotStatus, ScanReply

__all__ = ["ZenohConfig", "ServerConfig", "MapServer", "reject_reason", "zenoh_config"]

log = logging.getLogger("mapserver")


# ---- configuration -----------------------------------------------------------------------


@dataclass(frozen=True)
class ZenohConfig:
    mode: Literal["peer", "client", "router"] | None = "peer"   # None: the file's mode
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)          # (): the file's endpoints
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False         # off: explicit endpoints only (tests, deployments)
    #: Further (key, JSON5 value) settings, e.g. ("transport/auth/usrpwd/user", '"server"').
    extra: tuple[tuple[str, str], ...] = ()
    #: A Zenoh configuration file applied first (e.g. the router.json5 of pinnet-fleet-access:
    #: credentials, ACL, TLS keys); the fields above override it.
    file: Path | None = None


@dataclass(frozen=True)
class ServerConfig:
    fleet: str
    record: Path                              # the MCAP log (must not exist unless overwrite/resume)
    out: Path | None = None                   # exports at shutdown
    resume: Path | None = None                # rebuild the state from this log first
    overwrite: bool = False                   # allow replacing an existing --record file
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    inbox_max_items: int = 4096
    inbox_max_bytes: int = 512 * 1024 * 1024
    max_held_per_robot: int = 256             # out-of-order keyframes held per robot
    max_backlog: int = 4096                   # admitted keyframes waiting for processing
    #: Load shedding: once more than this many admitted keyframes wait, keyframes skip their
    #: loop query (they still enter the graph and the loop databases, so later queries find
    #: them) until the backlog is down to half of it. Loop queries then use whatever time the
    #: worker has to spare, and a keyframe waits at most about this many keyframes' ingest.
    #: Consecutive keyframes a few metres apart see the same place, so recall degrades
    #: gracefully. 0 disables it.
    shed_backlog: int = 32
    scan_timeout_s: float = 2.0
    scan_attempts: int = 5                    # fetch attempts per candidate before it is dropped
    scan_retry_s: float = 1.0                 # first retry delay, doubled per failed attempt
    scan_cache_size: int = 512                # dense scans kept in memory
    optimize_every: int = 1                   # keyframes between optimisations (and after loops)
    publish_period_s: float = 0.5
    view_period_s: float = 2.0                # Foxglove trajectory / loop views in the log
    drain_timeout_s: float = 60.0             # stop(): time to finish queued work
    map_points_per_keyframe: int = 1000       # most salient keypoints kept for views / map export
    map_voxel: float = 0.4                    # exported map and final /map/cloud downsampling
    graph: GraphConfig = field(default_factory=GraphConfig)
    loops: Any = None                         # mapserver.loops.LoopConfig; None: its defaults (FPFH)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    progress: bool = False                    # progress bar on stderr while --resume replays
    #: Other sessions' logs (--merge-log): after --resume, their keyframes and dense scans are
    #: taken in as if their robots sent them now, and processed live (their decisions are
    #: re-made in this map, against everything already in it). Robot names must not collide.
    merge_logs: tuple[Path, ...] = ()
    #: Fetch (and log) every keyframe's dense scan when it is processed, not only those of loop
    #: candidates, so that a later session merged with this log (--resume / --merge-log) can
    #: verify loops against any of its keyframes after its robots have gone.
    archive_scans: bool = False
    #: A prior map (mapserver.prior_map.PriorMapConfig): its frame is the map frame; arriving
    #: robots are localised in it (an accepted pose anchors the robot's keyframe there) and
    #: map/localize answers single keyframes. None: the first robot defines the map frame.
    prior_map: Any = None
    describer: str | None = None              # the robots' describer by name (checked against the prior map)
    #: Wire codec files (pinnet fit-codec) for compact keyframes, besides the packaged one.
    codecs: tuple[Path, ...] = ()

    def __post_init__(self) -> None:
        protocol.check_fleet_id(self.fleet, "fleet")
        positive = {"inbox_max_items": self.inbox_max_items, "inbox_max_bytes": self.inbox_max_bytes,
                    "max_backlog": self.max_backlog, "scan_attempts": self.scan_attempts,
                    "scan_cache_size": self.scan_cache_size, "optimize_every": self.optimize_every,
                    "map_points_per_keyframe": self.map_points_per_keyframe}
        bad = [k for k, v in positive.items() if v < 1]
        if bad or self.max_held_per_robot < 0:
            raise ValueError(f"{', '.join(bad) or 'max_held_per_robot'} must be >= 1 (held >= 0)")
        if not (self.scan_timeout_s > 0 and self.scan_retry_s >= 0 and self.publish_period_s >= 0
                and self.view_period_s >= 0 and self.drain_timeout_s >= 0 and self.map_voxel > 0):
            raise ValueError("timeouts and periods must be >= 0 (scan_timeout_s, map_voxel > 0)")


def zenoh_config(cfg: ZenohConfig):
    """The zenoh.Config for `cfg` (APIS.md §6 keys)."""
    import zenoh

    if cfg.file is not None:
        c = zenoh.Config.from_file(str(cfg.file))
    else:
        c = zenoh.Config()
    if cfg.mode is not None:
        c.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.listen or cfg.file is None:
        c.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    if cfg.connect or cfg.file is None:
        c.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    c.insert_json5("scouting/multicast/enabled", "true" if cfg.multicast_scouting else "false")
    if not cfg.multicast_scouting:
        c.insert_json5("scouting/gossip/enabled", "false")
    for key, value in cfg.extra:
        c.insert_json5(key, value)
    return c


# ---- rejection reasons -------------------------------------------------------------------


def reject_reason(exc: ProtocolError) -> str:
    """A short, stable reason for a refused sample (the keys of status rejected_messages)."""
    text = str(exc)
    if text.startswith("key"):
        return "bad_key"
    if "does not match robot" in text:
        return "robot_mismatch"
    if "does not match seq" in text:
        return "seq_mismatch"
    if "empty payload" in text or "not valid msgpack" in text or "top level" in text:
        return "malformed"
    if "schema version" in text:
        return "unsupported_version"
    if "unknown kind" in text or text.startswith("message: expected ") or "carries" in text:
        return "wrong_kind"
    if "non-finite" in text or "must be finite" in text:
        return "non_finite"
    if "MAX_" in text or "exceeds" in text:
        return "oversized"
    return "invalid"


def _jsonable(x: Any) -> Any:
    """Finite floats and plain containers for json.dumps(allow_nan=False)."""
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


#: Odometry covariances are conditioned to eigenvalues >= this fraction of the largest
#: (sigmas within 1:1000). Measured: a 1e-8 ratio made FleetGraph's iSAM2 update raise
#: IndeterminateLinearSystem; 1e-7 and above optimised.
MIN_COV_EIG_RATIO = 1e-6


def conditioned_covariance(cov: np.ndarray) -> np.ndarray:
    """`cov` itself when its eigenvalues are >= MIN_COV_EIG_RATIO * the largest (and
    1e-12), else its symmetric part with the eigenvalues floored there."""
    sym = 0.5 * (cov + cov.T)
    lam, vec = np.linalg.eigh(sym)
    floor = max(float(lam.max()) * MIN_COV_EIG_RATIO, 1e-12)
    if float(lam.min()) >= floor:
        return cov
    fixed: np.ndarray = (vec * np.maximum(lam, floor)) @ vec.T
    return 0.5 * (fixed + fixed.T)


# ---- small worker-side structures --------------------------------------------------------


class _ResumeMismatch(ValueError):
    """The log cannot be resumed faithfully with this configuration (e.g. it places robots in
    a prior map and none is given): --resume stops with this message."""


class _Inbox:
    """Bounded FIFO between Zenoh callbacks and the worker (never blocks a callback)."""

    def __init__(self, max_items: int, max_bytes: int) -> None:
        self._items: collections.deque[tuple[Any, ...]] = collections.deque()
        self._cond = threading.Condition()
        self._bytes = 0
        self.max_items, self.max_bytes = max_items, max_bytes
        self.overflow = 0

    def put(self, item: tuple[Any, ...], nbytes: int) -> bool:
        with self._cond:
            if len(self._items) >= self.max_items or self._bytes + nbytes > self.max_bytes:
                self.overflow += 1
                return False
            self._items.append((nbytes, item))
            self._bytes += nbytes
            self._cond.notify()
            return True

    def take(self, timeout: float, max_items: int = 512) -> list[tuple[Any, ...]]:
        with self._cond:
            if not self._items and timeout > 0:
                self._cond.wait(timeout)
            out = []
            while self._items and len(out) < max_items:
                nbytes, item = self._items.popleft()
                self._bytes -= nbytes
                out.append(item)
            return out

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


@dataclass
class _Robot:
    """Ingest state and counters of one robot."""

    next_seq: int = 0                          # every seq below is logged and acknowledged
    held: dict[int, Keyframe] = field(default_factory=dict)   # logged, waiting for a gap
    keyframes: int = 0                         # in the graph
    candidates: int = 0
    verified: int = 0
    rejected: int = 0                          # candidates that failed verification
    dropped: int = 0                           # candidates given up (scans unavailable)
    shed: int = 0                              # keyframes that skipped their loop query (load)
    duplicates: int = 0
    scan_failures: int = 0
    localizations: int = 0                     # prior-map localisation attempts
    localized: int = 0                         # ... accepted (map anchors)
    last_seen: float | None = None             # unix seconds of the last valid sample / liveliness event
    connected: bool | None = None              # liveliness token present (None: never seen)
    outbox_len: int | None = None              # from its RobotStatus
    state: str | None = None

    @property
    def acked(self) -> int:
        return self.next_seq + len(self.held)


@dataclass
class _KeyframeInfo:
    """What the server keeps of a processed keyframe (exports, views)."""

    stamp: float
    frame_index: int
    odom_pose: np.ndarray
    map_points: np.ndarray      # (<= map_points_per_keyframe, 3) float32, most salient keypoints


@dataclass
class _Pending:
    cid: int
    candidate: Any              # mapserver.loops.LoopCandidate
    attempts: int = 0
    tried: bool = False         # tried while its keyframe was in progress
    due: float = 0.0            # time.monotonic() of the next attempt


@dataclass
class _Loop:
    robot_a: str
    seq_a: int
    robot_b: str
    seq_b: int
    T: np.ndarray
    information: np.ndarray
    inlier_ratio: float
    gicp_error: float


# ---- the server --------------------------------------------------------------------------


class MapServer:
    """See the module docstring. start() / stop(), or use it as a context manager."""

    def __init__(self, config: ServerConfig) -> None:
        from mapserver.loops import LoopCloser, LoopConfig

        self.config = config
        self.loop_config = config.loops or LoopConfig.for_describer(config.describer or "fpfh")
        graph_config = config.graph
        if config.prior_map is not None:  # the prior map's frame is the map frame
            import dataclasses

            graph_config = dataclasses.replace(graph_config, map_frame="anchors")
        self.graph = FleetGraph(graph_config)
        self.prior: Any = None                # mapserver.prior_map.PriorMap once started
        self._localize_service: Any = None
        self._localize_queryable: Any = None
        self._loc_due: list[tuple[str, int]] = []   # keyframes to localise (worker units)
        self._loc_last: dict[str, int] = {}          # robot -> seq of its last localisation attempt
        self._anchored: set[str] = set()
        self.closer = LoopCloser(self.loop_config)
        self.codecs = WireCodecs(config.codecs)
        self._inbox = _Inbox(config.inbox_max_items, config.inbox_max_bytes)
        self._robots: dict[str, _Robot] = {}
        self._ready: collections.deque[Keyframe] = collections.deque()
        self._kf_info: dict[tuple[str, int], _KeyframeInfo] = {}
        self._current: tuple[str, int] | None = None
        self._shedding = False                 # load shedding on (ServerConfig.shed_backlog)
        self._pending: dict[int, _Pending] = {}
        self._next_cid = 0
        self._loops: list[_Loop] = []
        self._since_opt = 0                   # keyframes finished since the last optimize
        self._loops_since_opt = 0
        self._changed_since_full = False      # anything since the last optimize(full=True)
        self._rejected: collections.Counter[str] = collections.Counter()
        self._overflow_logged = 0
        self._scans: collections.OrderedDict[tuple[str, int], np.ndarray] = collections.OrderedDict()
        self._errors: collections.Counter[str] = collections.Counter()
        self._map_dirty = False
        self._last_publish = 0.0
        self._last_view = 0.0
        self._timing = {"keyframes_s": 0.0, "verify_s": 0.0, "optimize_s": 0.0, "scan_fetch_s": 0.0}
        self.resume_report: LogReadReport | None = None
        self.resumed_ops = 0
        self.merged_logs: list[dict[str, Any]] = []
        self._replaying = False
        self._recorder: McapRecorder | None = None
        self._session: Any = None
        self._declared: list[Any] = []
        self._status_queryable: Any = None
        self._worker: threading.Thread | None = None
        self._stop_intake = threading.Event()
        self._stop_worker = threading.Event()
        self._idle = threading.Event()
        self._snapshot: dict[str, Any] = {}
        self._snapshot_lock = threading.Lock()
        self._started_at = time.time()
        self.stopped = False

    # ---- lifecycle -----------------------------------------------------------------------

    def __enter__(self) -> MapServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Open the log (replaying --resume first), the Zenoh session and the worker."""
        cfg = self.config
        record = Path(cfg.record)
        resume = None if cfg.resume is None else Path(cfg.resume)
        if resume is not None and not resume.is_file():
            raise FileNotFoundError(f"--resume {resume}: no such log file")
        for extra in cfg.merge_logs:
            if not Path(extra).is_file():
                raise FileNotFoundError(f"--merge-log {extra}: no such log file")
        in_place = resume is not None and record.resolve() == resume.resolve()
        if record.exists() and not (in_place or cfg.overwrite):
            raise FileExistsError(f"--record {record} exists; pass --resume {record} to continue it, "
                                  "--overwrite to replace it, or choose another path")
        target = record.with_name(record.name + ".resume-tmp") if in_place else record
        meta = {"fleet": cfg.fleet, "started": f"{time.time():.3f}", "resumed_from": str(resume or ""),
                "schema_version": str(protocol.SCHEMA_VERSION)}
        if cfg.prior_map is not None:  # before the log is opened: a bad map costs nothing
            from mapserver.prior_map import PriorMap

            self.prior = PriorMap.load(cfg.prior_map, cfg.describer, self.loop_config.dim)
            meta["prior_map"] = str(cfg.prior_map.path)
        self._recorder = McapRecorder(target, cfg.recorder, overwrite=in_place or cfg.overwrite, metadata=meta)
        try:
            if resume is not None:
                self._resume(resume)
            for extra in cfg.merge_logs:
                self._merge_log(Path(extra))
            if resume is not None:
                if in_place:
                    self._recorder.promote(record)
            self._warm_up()
            self._open_session()
        except BaseException:
            # Nothing was received yet: drop the new file (an in-place resume that failed
            # before the swap leaves the original log untouched).
            self._recorder.close()
            if self._recorder.path == target:
                target.unlink(missing_ok=True)
            if self._session is not None:
                self._session.close()
            self.stopped = True
            raise
        self._refresh_snapshot()
        self._worker = threading.Thread(target=self._run, name="mapserver-worker", daemon=True)
        self._worker.start()

    def _warm_up(self) -> None:
        """Run the loop closer once on throwaway keyframes: its first query pays for lazy
        imports and allocations (~0.3 s), which would otherwise delay the first acks."""
        from mapserver.loops import LoopCloser
        from pinnet.description import Description

        rng = np.random.default_rng(0)
        closer = LoopCloser(self.loop_config)
        for robot in ("warm-a", "warm-b"):
            d = rng.normal(size=(8, self.loop_config.dim)).astype(np.float32)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            closer.add_keyframe(robot, 0, Description(rng.normal(size=(8, 3)).astype(np.float32), d,
                                                      rng.uniform(size=8).astype(np.float32)))

    def _open_session(self) -> None:
        import zenoh

        cfg = self.config
        self._session = zenoh.open(zenoh_config(cfg.zenoh))
        s = self._session
        self._declared = [
            s.declare_subscriber(protocol.keyframe_wildcard(cfg.fleet), self._on_keyframe),
            s.declare_subscriber(protocol.status_wildcard(cfg.fleet), self._on_status),
            s.liveliness().declare_subscriber(protocol.alive_wildcard(cfg.fleet), self._on_alive, history=True),
        ]
        self._status_queryable = s.declare_queryable(protocol.map_status_key(cfg.fleet), self._on_status_query)
        if self.prior is not None:
            from mapserver.prior_map import LocalizeService

            key = protocol.map_localize_key(cfg.fleet)
            self._localize_service = LocalizeService(self.prior, key, self._on_localize_reject)
            self._localize_queryable = s.declare_queryable(key, self._localize_service.submit)

    def _on_localize_reject(self, key: str, reason: str, error: str, data: bytes) -> None:
        """A bad map/localize payload (the localisation thread): counted by the worker."""
        head = data[: self.config.recorder.rejected_head_bytes]
        self._inbox.put(("reject", key, (reason, error, head, len(data)), 0, time.time()), len(head) + 256)

    def stop(self) -> None:
        """Stop intake, finish queued work (up to drain_timeout_s), optimise fully, write the
        exports and close the log and the session. Idempotent."""
        if self.stopped:
            return
        self.stopped = True
        self._stop_intake.set()
        for d in self._declared:
            try:
                d.undeclare()
            except Exception:  # a session already closing: nothing left to undeclare
                pass
        self._declared = []
        self._stop_worker.set()
        self._inbox.wake()
        if self._worker is not None:
            self._worker.join()
        try:
            self._finish()
        finally:
            for q in (self._status_queryable, self._localize_queryable):
                if q is not None:
                    try:
                        q.undeclare()
                    except Exception:
                        pass
            if self._localize_service is not None:
                self._localize_service.stop()
            if self._recorder is not None:
                self._recorder.close()
            if self._session is not None:
                self._session.close()

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until the worker has nothing to do (nothing queued, no keyframe or due
        candidate waiting); True if it got there within `timeout`."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._idle.clear()
            self._inbox.wake()
            if self._idle.wait(max(0.0, min(0.5, deadline - time.monotonic()))) and not len(self._inbox):
                return True
        return False

    # ---- Zenoh callbacks: enqueue only ---------------------------------------------------

    def _enqueue(self, kind: str, sample: Any) -> None:
        if self._stop_intake.is_set():
            return
        try:
            key = str(sample.key_expr)
            data = sample.payload.to_bytes()
            size = len(data)
            if size > protocol.limits.MAX_MESSAGE_BYTES:  # keep only a head: the worker refuses it anyway
                data = data[: self.config.recorder.rejected_head_bytes]
            self._inbox.put((kind, key, data, size, time.time()), len(data) + 256)
        except Exception:  # a callback must never raise into Zenoh
            log.exception("dropping a sample that could not be queued")

    def _on_keyframe(self, sample: Any) -> None:
        self._enqueue("keyframe", sample)

    def _on_status(self, sample: Any) -> None:
        self._enqueue("status", sample)

    def _on_alive(self, sample: Any) -> None:
        if self._stop_intake.is_set():
            return
        try:
            import zenoh

            present = sample.kind == zenoh.SampleKind.PUT
            self._inbox.put(("alive", str(sample.key_expr), present, 0, time.time()), 256)
        except Exception:
            log.exception("dropping a liveliness event that could not be queued")

    def _on_status_query(self, query: Any) -> None:
        try:
            query.reply(protocol.map_status_key(self.config.fleet), json.dumps(self.status()).encode())
        except Exception:
            log.exception("could not answer a status query")

    # ---- status ---------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """The map/status JSON (contract): per-robot counters, rejected messages by reason,
        queue length, accepted loops; plus server details."""
        with self._snapshot_lock:
            snap = json.loads(json.dumps(self._snapshot))
        rejected = snap.setdefault("rejected_messages", {})
        new_overflow = self._inbox.overflow - self._overflow_logged
        if new_overflow > 0:
            rejected["queue_overflow"] = rejected.get("queue_overflow", 0) + new_overflow
        snap["queue"] = snap.get("backlog", 0) + len(self._inbox)
        return snap

    def _refresh_snapshot(self) -> None:
        merged = self.graph.merged()
        robots = {}
        for name, r in sorted(self._robots.items()):
            robots[name] = {
                "keyframes": r.keyframes, "acked": r.acked, "candidates": r.candidates, "verified": r.verified,
                "rejected": r.rejected, "merged": bool(merged.get(name, False)), "last_seen": r.last_seen,
                "connected": r.connected, "held": len(r.held), "duplicates": r.duplicates,
                "dropped_candidates": r.dropped, "shed_queries": r.shed, "scan_failures": r.scan_failures,
                "outbox_len": r.outbox_len,
                "state": r.state,
            }
            if self.prior is not None:
                robots[name]["localizations"] = r.localizations
                robots[name]["localized"] = r.localized
        snap = {
            "fleet": self.config.fleet,
            "robots": robots,
            "rejected_messages": dict(self._rejected),
            "backlog": len(self._ready) + (self._current is not None),
            "pending_candidates": len(self._pending),
            "loops": len(self._loops),
            "log": str(self._recorder.path) if self._recorder else None,
            "resumed_ops": self.resumed_ops,
            "errors": dict(self._errors),
            "uptime_s": round(time.time() - self._started_at, 3),
        }
        if self.prior is not None:
            snap["prior_map"] = {**self.prior.summary(), "anchors": len(self._anchored),
                                 "localize_queries": None if self._localize_service is None
                                 else self._localize_service.stats()}
        with self._snapshot_lock:
            self._snapshot = _jsonable(snap)

    # ---- the worker ------------------------------------------------------------------------

    def _run(self) -> None:
        deadline: float | None = None
        busy = True
        while True:
            stopping = self._stop_worker.is_set()
            if stopping and deadline is None:
                deadline = time.monotonic() + self.config.drain_timeout_s
            try:
                items = self._inbox.take(0.0 if busy or stopping else self._idle_wait())
                if items:
                    self._ingest(items)
                busy = self._step()
                self._publish_if_due()
                self._recorder.commit()  # type: ignore[union-attr]
            except Exception:  # never die: log it, count it, carry on
                log.exception("worker error")
                self._errors["worker"] += 1
                busy = False
            self._refresh_snapshot()
            if not busy and not items:
                self._idle.set()
                if stopping and not len(self._inbox):
                    return
            if stopping and deadline is not None and time.monotonic() > deadline:
                log.warning("drain timeout: leaving %d keyframes and %d candidates for --resume",
                            len(self._ready), len(self._pending))
                return

    def _idle_wait(self) -> float:
        wait = 0.2
        now = time.monotonic()
        for p in self._pending.values():
            wait = min(wait, max(0.0, p.due - now))
        return max(wait, 0.005)

    # ---- 1. ingest -----------------------------------------------------------------------

    def _robot(self, name: str) -> _Robot:
        r = self._robots.get(name)
        if r is None:
            r = self._robots[name] = _Robot()
        return r

    def _ingest(self, items: list[tuple[Any, ...]]) -> None:
        rec = self._recorder
        assert rec is not None
        acks: list[tuple[str, int]] = []
        for item in items:
            try:
                kind = item[0]
                if kind == "keyframe":
                    ack = self._ingest_keyframe(item[1], item[2], item[3], item[4])
                    if ack is not None:
                        acks.append(ack)
                elif kind == "status":
                    self._ingest_status(item[1], item[2], item[3], item[4])
                elif kind == "alive":
                    self._ingest_alive(item[1], item[2], item[4])
                elif kind == "reject":
                    reason, error, head, size = item[2]
                    self._reject(item[1], reason, error, head, size)
            except Exception:
                log.exception("error while ingesting a sample")
                self._errors["ingest"] += 1
        overflow = self._inbox.overflow - self._overflow_logged
        if overflow > 0:
            self._overflow_logged += overflow
            self._rejected["queue_overflow"] += overflow
            rec.record_json(EVENTS_TOPIC, {"event": "queue_overflow", "count": overflow}, schema_name="pinnet.Event")
        for robot, seq in acks:
            rec.record_output(ack_topic(robot), "Ack", protocol.encode(Ack(robot=robot, seq=seq)), seq=seq)
        rec.commit(durable=bool(acks))  # the keyframes are in the log before anyone hears an Ack
        for robot, seq in acks:
            self._session.put(protocol.ack_key(self.config.fleet, robot), protocol.encode(Ack(robot=robot, seq=seq)))

    def _reject(self, key: str, reason: str, error: str, data: bytes, size: int | None = None) -> None:
        self._rejected[reason] += 1
        self._recorder.record_rejected(key, reason, error, data, size)  # type: ignore[union-attr]

    def _ingest_keyframe(self, key: str, data: bytes, size: int, now: float) -> tuple[str, int] | None:
        """Validate, dedupe and log one keyframe sample; the (robot, seq) to acknowledge."""
        if size > protocol.limits.MAX_MESSAGE_BYTES:
            self._reject(key, "oversized", f"{size} bytes exceeds MAX_MESSAGE_BYTES", data, size)
            return None
        try:
            protocol.parse_key(key)
            msg = protocol.decode(data, expected_kind="Keyframe")
            protocol.check_message_key(key, msg)
        except ProtocolError as exc:
            self._reject(key, reject_reason(exc), str(exc), data)
            return None
        assert isinstance(msg, Keyframe)
        try:
            self.codecs.check(msg, self.loop_config.dim)
        except UnknownCodec as exc:
            self._reject(key, "unknown_codec", str(exc), data)
            return None
        except DescriptorMismatch as exc:
            self._reject(key, "descriptor_dim", f"{exc} (--describer, --describer-dim)", data)
            return None
        r = self._robot(msg.robot)
        r.last_seen = now
        outcome = self._admit(r, msg)
        if outcome == "duplicate":
            r.duplicates += 1
            return msg.robot, msg.seq      # already durable: acknowledge again
        if outcome in ("gap_overflow", "backlog_full"):
            self._reject(key, outcome, f"seq {msg.seq} of {msg.robot} not admitted ({outcome}, next expected "
                         f"{r.next_seq}, {len(r.held)} held, backlog {len(self._ready)})", b"")
            return None
        self._recorder.record_sample(self.config.fleet, msg.robot, "Keyframe", data, seq=msg.seq)  # type: ignore[union-attr]
        self._release(r)
        return msg.robot, msg.seq

    def _admit(self, r: _Robot, msg: Keyframe) -> str:
        """Dedupe and gap rule for one keyframe: duplicate | ready | held | gap_overflow |
        backlog_full. A ready or held keyframe is admitted (to be logged and acked)."""
        seq = msg.seq
        if seq < r.next_seq or seq in r.held:
            return "duplicate"
        if len(self._ready) >= self.config.max_backlog and not self._replaying:
            return "backlog_full"
        if seq == r.next_seq:
            r.held[seq] = msg
            return "ready"
        if len(r.held) >= self.config.max_held_per_robot or seq - r.next_seq > self.config.max_held_per_robot:
            return "gap_overflow"
        r.held[seq] = msg
        return "held"

    def _release(self, r: _Robot) -> None:
        """Move the robot's consecutive keyframes from held to the ready queue."""
        while r.next_seq in r.held:
            self._ready.append(r.held.pop(r.next_seq))
            r.next_seq += 1

    def _ingest_status(self, key: str, data: bytes, size: int, now: float) -> None:
        try:
            parsed = protocol.parse_key(key)
            if parsed.robot is None:
                return  # map/status matches the status wildcard; it is ours, not a robot's
            if size > protocol.limits.MAX_MESSAGE_BYTES:
                raise ProtocolError(f"message: {size} bytes exceeds MAX_MESSAGE_BYTES")
            msg = protocol.decode_at(key, data)
        except ProtocolError as exc:
            self._reject(key, reject_reason(exc), str(exc), data, size)
            return
        assert isinstance(msg, RobotStatus)
        r = self._robot(msg.robot)
        r.last_seen, r.outbox_len, r.state = now, msg.outbox_len, msg.state
        self._recorder.record_sample(self.config.fleet, msg.robot, "RobotStatus", data)  # type: ignore[union-attr]

    def _ingest_alive(self, key: str, present: bool, now: float) -> None:
        try:
            parsed = protocol.parse_key(key)
        except ProtocolError as exc:
            self._reject(key, "bad_key", str(exc), b"")
            return
        if parsed.robot is None or parsed.kind != protocol.KeyKind.ALIVE:
            return
        r = self._robot(parsed.robot)
        r.connected, r.last_seen = present, now
        self._recorder.record_json(EVENTS_TOPIC, {"event": "alive", "robot": parsed.robot, "present": present,  # type: ignore[union-attr]
                                                  "time": now}, schema_name="pinnet.Event")

    # ---- 2. processing ---------------------------------------------------------------------

    def _step(self) -> bool:
        """One unit of work; False when there was nothing to do."""
        now = time.monotonic()
        if self._loc_due:
            self._localize_keyframe(*self._loc_due.pop(0))
            return True
        if self._current is not None:
            p = next((p for p in self._pending.values() if p.candidate.robot_a == self._current[0]
                      and p.candidate.seq_a == self._current[1] and not p.tried), None)
            if p is not None:
                self._attempt(p)
                return True
            robot, seq = self._current
            self._journal({"op": "done", "robot": robot, "seq": seq})
            if self._since_opt >= self.config.optimize_every or self._loops_since_opt:
                self._optimize(full=False)
            return True
        due = [p for p in self._pending.values() if p.due <= now]
        if due:
            self._attempt(min(due, key=lambda p: (p.due, p.cid)))
            if self._loops_since_opt:
                self._optimize(full=False)
            return True
        if self._ready:
            self._start_keyframe(self._ready[0])
            return True
        if self._since_opt or self._loops_since_opt:
            self._optimize(full=False)
            return True
        return False

    def _start_keyframe(self, kf: Keyframe) -> None:
        t0 = time.perf_counter()
        candidates = self._journal({"op": "kf", "robot": kf.robot, "seq": kf.seq, "propose": self._propose()})
        for c in candidates or []:
            self._journal({"op": "cand", "id": self._next_cid, "robot_a": c.robot_a, "seq_a": c.seq_a,
                           "robot_b": c.robot_b, "seq_b": c.seq_b, "distance": float(c.distance),
                           "corr": np.asarray(c.correspondences, dtype=np.int64).tolist()})
        self._timing["keyframes_s"] += time.perf_counter() - t0
        if self.config.archive_scans and not self._replaying:
            self._scan(kf.robot, kf.seq)   # fetched and logged now, while the robot is there
        if self.prior is not None and self._wants_localization(kf.robot, kf.seq):
            self._loc_due.append((kf.robot, kf.seq))
        info = self._kf_info.get((kf.robot, kf.seq))
        if info is not None and self._recorder is not None:
            pose = self.graph.map_from_odom().get(kf.robot, np.eye(4)) @ kf.odom_pose
            self._recorder.record_view(keyframe_cloud_topic(kf.robot), point_cloud(info.map_points, pose, time.time_ns()))

    # ---- prior map: placing robots in its frame ----------------------------------------------

    def _placed(self, robot: str) -> bool:
        return robot in self._anchored or bool(self.graph.merged().get(robot, False))

    def _wants_localization(self, robot: str, seq: int) -> bool:
        """At the robot's first keyframe, then every retry_every keyframes, until placed."""
        if self._placed(robot):
            return False
        last = self._loc_last.get(robot)
        return last is None or seq - last >= self.prior.config.retry_every

    def _localize_keyframe(self, robot: str, seq: int) -> None:
        """One localisation in the prior map (one unit of work); the outcome is journalled."""
        t0 = time.perf_counter()
        points = self._scan(robot, seq)
        if points is None:
            op: dict[str, Any] = {"op": "loc", "robot": robot, "seq": seq, "accepted": False,
                                  "reason": "dense scan unavailable", "T": None, "inlier_ratio": None}
        else:
            try:
                res = self.prior.localize(points)
                op = {"op": "loc", "robot": robot, "seq": seq, "accepted": res.T is not None,
                      "reason": "localised" if res.T is not None else "below the inlier-ratio threshold",
                      "T": None if res.T is None else np.asarray(res.T, np.float64).reshape(-1).tolist(),
                      "inlier_ratio": float(res.inlier_ratio)}
            except Exception as exc:  # the localiser refused the scan: not placed this time
                log.warning("localisation of (%s, %d) failed: %s", robot, seq, exc)
                op = {"op": "loc", "robot": robot, "seq": seq, "accepted": False,
                      "reason": f"localisation error: {type(exc).__name__}: {exc}"[:300], "T": None,
                      "inlier_ratio": None}
        self._timing["localize_s"] = self._timing.get("localize_s", 0.0) + time.perf_counter() - t0
        self._journal(op)

    def _apply_localization(self, op: Mapping[str, Any]) -> None:
        robot, seq = str(op["robot"]), int(op["seq"])
        self._loc_last[robot] = seq
        r = self._robot(robot)
        r.localizations += 1
        if not op["accepted"]:
            return
        if self.prior is None:
            raise _ResumeMismatch(f"the log places ({robot}, {seq}) in a prior map: resume it with --prior-map")
        T = np.asarray(op["T"], dtype=np.float64).reshape(4, 4)
        try:
            self.graph.add_map_anchor(robot, seq, T, self.prior.config.anchor_information)
        except ValueError as exc:
            log.warning("graph refused map anchor %s: %s", op, exc)
            self._errors["graph_anchor"] += 1
            return
        self._anchored.add(robot)
        r.localized += 1
        self._changed_since_full = True
        self._loops_since_opt += 1     # optimise at the next opportunity, as after a loop

    def _attempt(self, p: _Pending) -> None:
        """Fetch both dense scans and verify; a failed fetch defers the candidate."""
        c = p.candidate
        p.tried = True
        dense_a = self._scan(c.robot_a, c.seq_a)
        dense_b = self._scan(c.robot_b, c.seq_b) if dense_a is not None else None
        if dense_a is None or dense_b is None:
            p.attempts += 1
            if p.attempts >= self.config.scan_attempts:
                self._journal({"op": "drop", "id": p.cid, "reason": f"dense scans unavailable after {p.attempts} attempts"})
            else:
                p.due = time.monotonic() + self.config.scan_retry_s * 2 ** (p.attempts - 1)
            return
        t0 = time.perf_counter()
        try:
            res = self.closer.verify(c, dense_a, dense_b)
            op = {"op": "loop", "id": p.cid, "accepted": bool(res.accepted), "reason": str(res.reason)[:300],
                  "T": None if res.T_a_b is None else np.asarray(res.T_a_b, np.float64).reshape(-1).tolist(),
                  "information": None if res.information is None
                  else np.asarray(res.information, np.float64).reshape(-1).tolist(),
                  "inlier_ratio": float(res.inlier_ratio), "gicp_error": float(res.gicp_error)}
        except Exception as exc:  # input the closer refuses or cannot register: a rejection, not a crash
            log.warning("verification of candidate %d failed: %s", p.cid, exc)
            op = {"op": "loop", "id": p.cid, "accepted": False,
                  "reason": f"verification error: {type(exc).__name__}: {exc}"[:300],
                  "T": None, "information": None, "inlier_ratio": 0.0, "gicp_error": None}
        self._timing["verify_s"] += time.perf_counter() - t0
        self._journal(op)

    def _scan(self, robot: str, seq: int) -> np.ndarray | None:
        """The dense scan of a keyframe: from the cache, else fetched from the robot (logged)."""
        key = (robot, seq)
        hit = self._scans.get(key)
        if hit is not None:
            self._scans.move_to_end(key)
            return hit
        if self._session is None:
            return None
        t0 = time.perf_counter()
        reply = self._fetch_scan(robot, seq)
        self._timing["scan_fetch_s"] += time.perf_counter() - t0
        if reply is None:
            self._robot(robot).scan_failures += 1
            return None
        return reply

    def _fetch_scan(self, robot: str, seq: int) -> np.ndarray | None:
        key = protocol.scan_key(self.config.fleet, robot, seq)
        request = protocol.encode(protocol.ScanRequest(robot=robot, seq=seq))
        try:
            replies = self._session.get(key, payload=request, timeout=self.config.scan_timeout_s)
            for reply in replies:
                if reply.ok is None:
                    continue
                data = reply.ok.payload.to_bytes()
                rkey = str(reply.ok.key_expr)
                try:
                    if rkey != key:
                        raise ProtocolError(f"key {rkey!r}: a reply for {key!r} must come on that key")
                    msg = protocol.decode_at(rkey, data)
                    if not isinstance(msg, ScanReply):
                        raise ProtocolError(f"message: expected ScanReply, got {msg.kind}")
                except ProtocolError as exc:
                    self._reject(rkey, reject_reason(exc), str(exc), data)
                    continue
                self._recorder.record_sample(self.config.fleet, robot, "ScanReply", data, seq=seq)  # type: ignore[union-attr]
                self._robot(robot).last_seen = time.time()
                return self._cache_scan(robot, seq, msg.points)
        except Exception as exc:  # a session error is a failed fetch, retried later
            log.warning("scan fetch %s failed: %s", key, exc)
        return None

    def _cache_scan(self, robot: str, seq: int, points: np.ndarray) -> np.ndarray:
        self._scans[(robot, seq)] = points
        self._scans.move_to_end((robot, seq))
        while len(self._scans) > self.config.scan_cache_size:
            self._scans.popitem(last=False)
        return points

    def _optimize(self, full: bool) -> None:
        t0 = time.perf_counter()
        self._journal({"op": "opt", "full": bool(full)})
        self._timing["optimize_s"] += time.perf_counter() - t0
        self._map_dirty = True

    # ---- the journal: every state change, live and on replay -------------------------------

    def _journal(self, op: dict[str, Any]) -> Any:
        """Log op, then apply it (the log is committed at the end of the worker's turn). The
        op is applied in its JSON form (non-finite floats -> None), exactly as a replay sees it."""
        op = _jsonable(op)
        if not self._replaying:
            self._recorder.record_json(JOURNAL_TOPIC, op, schema_name="pinnet.JournalOp")  # type: ignore[union-attr]
        return self._apply(op)

    def _apply(self, op: Mapping[str, Any]) -> Any:
        kind = op["op"]
        if kind == "kf":
            return self._apply_keyframe(str(op["robot"]), int(op["seq"]), bool(op.get("propose", True)))
        if kind == "cand":
            from mapserver.loops import LoopCandidate

            corr = np.asarray(op["corr"], dtype=np.int64).reshape(-1, 2)
            c = LoopCandidate(str(op["robot_a"]), int(op["seq_a"]), str(op["robot_b"]), int(op["seq_b"]),
                              float(op["distance"]), corr)
            cid = int(op["id"])
            self._next_cid = max(self._next_cid, cid + 1)
            self._pending[cid] = _Pending(cid, c)
            for name in {c.robot_a, c.robot_b}:
                self._robot(name).candidates += 1
            return None
        if kind == "loop":
            return self._apply_loop(op)
        if kind == "drop":
            p = self._pending.pop(int(op["id"]), None)
            if p is not None:
                for name in {p.candidate.robot_a, p.candidate.robot_b}:
                    self._robot(name).dropped += 1
            return None
        if kind == "done":
            self._current = None
            self._since_opt += 1
            return None
        if kind == "loc":
            return self._apply_localization(op)
        if kind == "opt":
            self._since_opt = self._loops_since_opt = 0
            try:
                self.graph.optimize(full=bool(op.get("full", False)))
            except RuntimeError as exc:  # gtsam (e.g. an indeterminate system): keep serving
                log.error("graph optimisation failed: %s", str(exc).strip().splitlines()[0] if str(exc).strip() else exc)
                self._errors["optimize"] += 1
            self._changed_since_full = not bool(op.get("full", False))
            return None
        raise ValueError(f"unknown journal op {kind!r}")

    def _propose(self) -> bool:
        """False when this keyframe skips its loop query to shed load (ServerConfig.shed_backlog:
        on above the limit, off again at half of it, so the worker catches up in one go)."""
        limit, backlog = self.config.shed_backlog, len(self._ready)
        if limit <= 0:
            return True
        if self._shedding and backlog <= limit // 2:
            self._shedding = False
        elif not self._shedding and backlog > limit:
            self._shedding = True
        return not self._shedding

    def _apply_keyframe(self, robot: str, seq: int, propose: bool = True) -> list[Any]:
        r = self._robot(robot)
        r.shed += not propose
        kf = next((k for k in self._ready if k.robot == robot and k.seq == seq), None)
        if kf is None:
            raise ValueError(f"journal names keyframe ({robot}, {seq}) that the log does not hold")
        self._ready.remove(kf)
        self._graph_add_keyframe(kf)
        r.keyframes += 1
        self._current = (robot, seq)
        self._changed_since_full = True
        top = np.argsort(-kf.float_scores(), kind="stable")[: self.config.map_points_per_keyframe]
        self._kf_info[(robot, seq)] = _KeyframeInfo(kf.stamp, kf.frame_index, np.array(kf.odom_pose),
                                                    np.array(kf.float_keypoints()[np.sort(top)], dtype=np.float32))
        try:
            desc = self.codecs.description(kf, self.loop_config.dim)
            # On replay the journal already holds the candidates: only store the description.
            return self.closer.add_keyframe(robot, seq, desc, propose=propose and not self._replaying)
        except ValueError as exc:  # the keyframe stays in the graph, without loop candidates
            log.warning("loop closer refused keyframe (%s, %d): %s", robot, seq, exc)
            self._errors["loop_closer"] += 1
            return []

    def _graph_add_keyframe(self, kf: Keyframe) -> None:
        """graph.add_keyframe with a conditioned covariance: the protocol admits any PSD
        matrix (even slightly indefinite, relative 1e-6), but a near-singular one makes the
        graph's linear systems indeterminate and would break every later optimisation. So
        eigenvalues are floored at MIN_COV_EIG_RATIO of the largest (and an absolute 1e-12);
        a well-conditioned covariance is passed on untouched."""
        cov = conditioned_covariance(kf.odom_cov)
        if cov is not kf.odom_cov:
            self._errors["odom_cov_conditioned"] += 1
        try:
            self.graph.add_keyframe(kf.robot, kf.seq, kf.odom_pose, cov)
        except ValueError as exc:  # the chain must stay gap-free: fall back to a loose default
            log.warning("keyframe (%s, %d): %s; using a default covariance", kf.robot, kf.seq, exc)
            self._errors["odom_cov"] += 1
            self.graph.add_keyframe(kf.robot, kf.seq, kf.odom_pose, np.diag([1e-2] * 3 + [1.0] * 3))

    def _apply_loop(self, op: Mapping[str, Any]) -> None:
        p = self._pending.pop(int(op["id"]), None)
        if p is None:
            return None
        c = p.candidate
        if not op["accepted"]:
            for name in {c.robot_a, c.robot_b}:
                self._robot(name).rejected += 1
            return None
        T = np.asarray(op["T"], dtype=np.float64).reshape(4, 4)
        info = np.asarray(op["information"], dtype=np.float64).reshape(6, 6)
        try:
            self.graph.add_loop(c.robot_a, c.seq_a, c.robot_b, c.seq_b, T, info)
        except ValueError as exc:
            log.warning("graph refused loop %s: %s", op, exc)
            self._errors["graph_loop"] += 1
            for name in {c.robot_a, c.robot_b}:
                self._robot(name).rejected += 1
            return None
        for name in {c.robot_a, c.robot_b}:
            self._robot(name).verified += 1
        gicp_error = op.get("gicp_error")
        loop = _Loop(c.robot_a, c.seq_a, c.robot_b, c.seq_b, T, info, float(op.get("inlier_ratio") or 0.0),
                     float(gicp_error) if gicp_error is not None else 0.0)
        self._loops.append(loop)
        self._loops_since_opt += 1
        self._changed_since_full = True
        if not self._replaying:
            self._publish_loop(loop)
        return None

    # ---- 3. outputs ------------------------------------------------------------------------

    def _publish_loop(self, loop: _Loop) -> None:
        try:
            msg = AcceptedLoop(robot_a=loop.robot_a, seq_a=loop.seq_a, robot_b=loop.robot_b, seq_b=loop.seq_b,
                               T=loop.T, inlier_ratio=min(max(loop.inlier_ratio, 0.0), 1.0),
                               gicp_error=max(loop.gicp_error, 0.0), information=loop.information)
            data = protocol.encode(msg)
        except ProtocolError as exc:
            log.warning("accepted loop not publishable: %s", exc)
            self._errors["publish"] += 1
            return
        self._recorder.record_output(MAP_LOOPS_TOPIC, "AcceptedLoop", data)  # type: ignore[union-attr]
        if self._session is not None:
            self._session.put(protocol.map_loops_key(self.config.fleet), data)

    def accepted_loops(self) -> list[tuple[str, int, str, int]]:
        """(robot_a, seq_a, robot_b, seq_b) of every verified loop, in the order added."""
        return [(lp.robot_a, lp.seq_a, lp.robot_b, lp.seq_b) for lp in self._loops]

    def map_update(self) -> MapUpdate | None:
        """The current estimate as a MapUpdate (None before the first keyframe)."""
        robots = self.graph.robots
        if not robots:
            return None
        poses = self.graph.keyframe_poses()
        return MapUpdate(stamp=time.time(), map_from_odom=self.graph.map_from_odom(),
                         keyframe_poses={r: KeyframePoses(seqs=s.astype(np.int64), poses=np.ascontiguousarray(P))
                                         for r, (s, P) in poses.items()},
                         merged=self.graph.merged())

    def _publish_if_due(self, force: bool = False) -> None:
        now = time.monotonic()
        if self._map_dirty and (force or now - self._last_publish >= self.config.publish_period_s):
            self._map_dirty = False
            self._last_publish = now
            try:
                msg = self.map_update()
                data = protocol.encode(msg) if msg is not None else None
            except ProtocolError as exc:  # e.g. a map too large for one message
                log.warning("map update not publishable: %s", exc)
                self._errors["publish"] += 1
                data = None
            if data is not None:
                self._recorder.record_output(MAP_UPDATE_TOPIC, "MapUpdate", data)  # type: ignore[union-attr]
                if self._session is not None:
                    self._session.put(protocol.map_update_key(self.config.fleet), data)
            if force or now - self._last_view >= self.config.view_period_s:
                self._last_view = now
                self._record_views()

    def _record_views(self) -> None:
        rec = self._recorder
        if rec is None or not rec.config.views or not self.graph.robots:
            return
        t = time.time_ns()
        poses = self.graph.keyframe_poses()
        for robot, (_, P) in poses.items():
            rec.record_view(trajectory_topic(robot), poses_in_frame(P, t))
        edges = []
        for lp in self._loops:
            Pa, Pb = poses[lp.robot_a][1], poses[lp.robot_b][1]
            edges.append((Pa[lp.seq_a][:3, 3], Pb[lp.seq_b][:3, 3], True))
        rec.record_view(LOOP_SCENE_TOPIC, graph_scene({r: P[:, :3, 3] for r, (_, P) in poses.items()}, edges, t))
        rec.record_view(TF_TOPIC, frame_transforms(self.graph.map_from_odom(), t))

    # ---- shutdown: final optimisation and exports -------------------------------------------

    def _finish(self) -> None:
        if self._recorder is None or self._recorder.closed:
            return
        if self._changed_since_full and self.graph.robots:
            self._optimize(full=True)
        self._publish_if_due(force=True)
        self._record_map_cloud()
        self._recorder.commit(durable=True)
        self._refresh_snapshot()
        if self.config.out is not None:
            self.export(Path(self.config.out))

    def _map_clouds(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(map-from-keyframe, points) per processed keyframe: its dense scan when cached,
        else its most salient keypoints."""
        out = []
        for robot, (seqs, P) in self.graph.keyframe_poses().items():
            for s, pose in zip(seqs.tolist(), P):
                info = self._kf_info.get((robot, s))
                pts = self._scans.get((robot, s))
                if pts is None and info is not None:
                    pts = info.map_points
                if pts is not None and len(pts):
                    out.append((pose, np.asarray(pts, dtype=np.float32)))
        return out

    def _merged_points(self) -> np.ndarray:
        clouds = self._map_clouds()
        if not clouds:
            return np.zeros((0, 3), np.float32)
        pts = np.concatenate([p[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3] for T, p in clouds])
        _, idx = np.unique(np.floor(pts / self.config.map_voxel).astype(np.int64), axis=0, return_index=True)
        return pts[np.sort(idx)].astype(np.float32)

    def _record_map_cloud(self) -> None:
        rec = self._recorder
        if rec is None or not rec.config.views or not self.graph.robots:
            return
        rec.record_view(MAP_CLOUD_TOPIC, point_cloud(self._merged_points(), np.eye(4), time.time_ns()))

    def export(self, out: Path) -> None:
        """DIR/poses/<robot>_keyframes.txt (KITTI, map frame when merged), loops.jsonl,
        map.ply, map.png, report.json."""
        from mapserver import export as ex

        out.mkdir(parents=True, exist_ok=True)
        (out / "poses").mkdir(exist_ok=True)
        poses = self.graph.keyframe_poses()
        for robot, (_, P) in poses.items():
            ex.write_kitti_poses(out / "poses" / f"{robot}_keyframes.txt", P)
        weights = {(a, sa, b, sb): w for a, sa, b, sb, w in self.graph.loop_weights()}
        with open(out / "loops.jsonl", "w") as f:
            for lp in self._loops:
                f.write(json.dumps(_jsonable({
                    "robot_a": lp.robot_a, "seq_a": lp.seq_a, "robot_b": lp.robot_b, "seq_b": lp.seq_b,
                    "T": lp.T.reshape(-1), "inlier_ratio": lp.inlier_ratio, "gicp_error": lp.gicp_error,
                    "weight": weights.get((lp.robot_a, lp.seq_a, lp.robot_b, lp.seq_b), 1.0)})) + "\n")
        try:
            clouds = self._map_clouds()
            if clouds:
                ex.merged_map_ply(out / "map.ply", clouds, voxel=self.config.map_voxel)
            loops = [(lp.robot_a, lp.seq_a, lp.robot_b, lp.seq_b) for lp in self._loops]
            ex.top_down_png(out / "map.png", {r: P for r, (_, P) in poses.items()}, loops,
                            self._merged_points() if clouds else None)
        except Exception:  # a figure must not cost the poses and the report
            log.exception("map export failed")
            self._errors["export"] += 1
        report = {
            "status": self.status(),
            "timing_s": self._timing,
            "gnc_runs": getattr(self.graph, "gnc_runs", None),
            "loop_weights": self.graph.loop_weights(),
            "resume": None if self.resume_report is None else asdict(self.resume_report),
            "merged_logs": self.merged_logs,
            "config": _config_dict(self.config),
        }
        (out / "report.json").write_text(json.dumps(_jsonable(report), indent=2) + "\n")

    # ---- --resume ----------------------------------------------------------------------------

    def _resume(self, path: Path) -> None:
        """Rebuild the state from a log (module docstring), copying it into the new log."""
        reader = LogReader(path)
        rec = self._recorder
        assert rec is not None
        self._replaying = True
        bar = None
        if self.config.progress:
            from pinnet.progress import progress_bar

            bar = progress_bar(path.stat().st_size, f"resume {path.name}", "B")
        try:
            for msg in reader:
                rec.copy(msg)
                try:
                    self._replay(msg)
                except _ResumeMismatch:
                    raise
                except Exception:  # one unreadable record must not lose the rest of the log
                    log.exception("resume: skipping record on %s", msg.topic)
                    self._errors["resume"] += 1
                if bar is not None:
                    bar.update(len(msg.data) + 40)  # + the record framing, roughly
        finally:
            self._replaying = False
            if bar is not None:
                bar.close()
        self.resume_report = reader.report
        now = time.monotonic()
        for p in self._pending.values():
            p.due, p.tried = now, False
        self._map_dirty = True
        rec.commit(durable=True)
        log.info("resumed %s", reader.report.summary())

    def _merge_log(self, path: Path) -> None:
        """Take another session's log in (ServerConfig.merge_logs): its keyframes are admitted
        as if their robots had just sent them (logged into this log, processed live after
        start, so the new decisions are journalled here and --resume of THIS log is exact),
        its dense scans go into the scan cache. Its journal, outputs and events are not
        copied: that session's decisions are re-made in this map. ValueError when one of its
        robots already has keyframes here, or it was recorded for another fleet or
        describer."""
        reader = LogReader(path)
        rec = self._recorder
        assert rec is not None
        before = {n for n, r in self._robots.items() if r.next_seq or r.held}
        self._replaying = True
        bar = None
        if self.config.progress:
            from pinnet.progress import progress_bar

            bar = progress_bar(path.stat().st_size, f"merge {path.name}", "B")
        taken = 0
        try:
            for msg in reader:
                if bar is not None:
                    bar.update(len(msg.data) + 40)
                meta = msg.metadata
                kind = meta.get("kind")
                if meta.get("direction") != "in" or kind not in ("Keyframe", "ScanReply"):
                    continue
                if meta.get("fleet") != self.config.fleet:
                    raise ValueError(f"--merge-log {path}: recorded for fleet {meta.get('fleet')!r}, this "
                                     f"server serves {self.config.fleet!r}")
                robot = str(meta.get("robot", ""))
                if robot in before:
                    raise ValueError(f"--merge-log {path}: robot {robot!r} already has keyframes in this map "
                                     "(from --resume or an earlier --merge-log); robot names of merged "
                                     "sessions must not collide (replay them under another name, e.g. "
                                     "pinnet-replay --session NAME)")
                try:
                    if kind == "Keyframe":
                        kf = protocol.decode(msg.data, expected_kind="Keyframe")
                        assert isinstance(kf, Keyframe)
                        protocol.check_message_key(protocol.keyframe_key(self.config.fleet, robot, kf.seq), kf)
                        try:
                            self.codecs.check(kf, self.loop_config.dim)
                        except ValueError as exc:
                            raise ValueError(f"--merge-log {path}: {exc} (use the same --describer, and --codec "
                                             "for compact keyframes)") from None
                        r = self._robot(robot)
                        r.last_seen = msg.log_time / 1e9
                        if self._admit(r, kf) in ("ready", "held"):
                            rec.copy(msg)
                            self._release(r)
                            taken += 1
                    else:
                        reply = protocol.decode(msg.data, expected_kind="ScanReply")
                        assert isinstance(reply, ScanReply)
                        rec.copy(msg)
                        self._cache_scan(reply.robot, reply.seq, reply.points)
                except ProtocolError:  # one unreadable record must not lose the rest of the log
                    log.exception("merge: skipping record on %s", msg.topic)
                    self._errors["merge"] += 1
        finally:
            self._replaying = False
            if bar is not None:
                bar.close()
        self._map_dirty = True
        rec.commit(durable=True)
        self.merged_logs.append({"path": str(path), "keyframes": taken, "read": reader.report.summary()})
        log.info("merged %s: %d keyframes to process", reader.report.summary(), taken)

    def _replay(self, msg: LoggedMessage) -> None:
        meta = msg.metadata
        if msg.topic == JOURNAL_TOPIC:
            self._apply(read_json(msg))
            self.resumed_ops += 1
        elif msg.topic == REJECTED_TOPIC:
            import msgpack

            env = msgpack.unpackb(msg.data, raw=False)
            self._rejected[str(env.get("reason", "invalid"))] += 1
        elif msg.topic == EVENTS_TOPIC:
            ev = read_json(msg)
            if ev.get("event") == "queue_overflow":
                self._rejected["queue_overflow"] += int(ev.get("count", 0))
            elif ev.get("event") == "alive":
                r = self._robot(str(ev["robot"]))
                r.last_seen = float(ev.get("time", 0.0))
        elif meta.get("direction") == "in" and meta.get("fleet") == self.config.fleet:
            kind, robot = meta.get("kind"), meta.get("robot", "")
            if kind == "Keyframe":
                kf = protocol.decode(msg.data, expected_kind="Keyframe")
                assert isinstance(kf, Keyframe)
                protocol.check_message_key(protocol.keyframe_key(self.config.fleet, robot, kf.seq), kf)
                try:   # the log only holds keyframes this session could read: resume needs the same codecs
                    self.codecs.check(kf, self.loop_config.dim)
                except ValueError as exc:
                    raise _ResumeMismatch(f"--resume: keyframe ({robot}, {kf.seq}): {exc} (resume with the "
                                          "session's --describer and --codec)") from None
                r = self._robot(robot)
                r.last_seen = msg.log_time / 1e9
                if self._admit(r, kf) in ("ready", "held"):
                    self._release(r)
            elif kind == "ScanReply":
                reply = protocol.decode(msg.data, expected_kind="ScanReply")
                assert isinstance(reply, ScanReply)
                self._cache_scan(reply.robot, reply.seq, reply.points)
            elif kind == "RobotStatus":
                st = protocol.decode(msg.data, expected_kind="RobotStatus")
                assert isinstance(st, RobotStatus)
                r = self._robot(st.robot)
                r.last_seen, r.outbox_len, r.state = msg.log_time / 1e9, st.outbox_len, st.state


def _config_dict(config: Any) -> Any:
    if is_dataclass(config) and not isinstance(config, type):
        return {k: _config_dict(getattr(config, k)) for k in config.__dataclass_fields__}
    if isinstance(config, (tuple, list)):
        return [_config_dict(v) for v in config]
    if isinstance(config, (str, int, float, bool)) or config is None:
        return config
    return str(config)

