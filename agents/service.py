"""The agent's Zenoh side: publish keyframes from the outbox, serve dense scans, hold the
liveliness token, take acks and map updates, put a RobotStatus every second.

Keys (protocol.keys): keyframes on pinnet/<fleet>/<robot>/keyframe/<seq>; queryable
.../scan/* answering ScanReply from the outbox; liveliness token .../alive; status on
.../status; acks from .../ack; MapUpdates from pinnet/<fleet>/map/update.

Threads. Zenoh callbacks only copy bytes into queues (they run on Zenoh's own threads and
must return at once). A *worker* thread opens the session (retrying: in client mode
zenoh.open fails while the router is down), then owns every decision: acks -> outbox,
map updates -> MapFrame, sends, status. A *scan* thread answers scan queries, so a large
resend burst never delays the server's registration of a candidate.

Delivery. A publisher on keyframe/0 is declared only for its matching status: it turns
true when some subscriber to our keyframe keys exists (the map server), and false when it
goes. Keyframes are sent only while it is true (a put without subscribers is silently
lost), and each time it turns true every unacknowledged keyframe becomes due again
(resend.py: window + back-off). So keyframes made while the server is away go out when it
(re)appears, and whatever a server lost is resent until acknowledged.

Bad input: a malformed ack, map update or scan request is counted (``rejected``), logged
(first few of each kind) and otherwise ignored; a bad scan request gets an error reply.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import protocol
from protocol import Ack, MapUpdate, ProtocolError, RobotStatus, ScanReply, ScanRequest

from .mapframe import MapFrame
from .outbox import Outbox
from .resend import ResendConfig, ResendSchedule
from .zenoh_session import ZenohConfig, build_config

__all__ = ["AgentService", "ServiceConfig"]

log = logging.getLogger("agents.service")


@dataclass(frozen=True)
class ServiceConfig:
    fleet: str
    robot: str
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    resend: ResendConfig = field(default_factory=ResendConfig)
    scan_voxel: float = 0.4           # m, voxel of the dense scans (the describer's, see describer.py)
    status_period: float = 1.0        # s between RobotStatus puts
    open_retry_max: float = 5.0       # s, back-off ceiling for zenoh.open (client mode, router down)
    scan_queue: int = 64              # scan queries waiting; beyond that a query gets a "busy" error
    event_queue: int = 10_000         # acks / notifications waiting for the worker


class AgentService:
    def __init__(self, config: ServiceConfig, outbox: Outbox, map_frame: MapFrame) -> None:
        protocol.check_fleet_id(config.fleet, "fleet")
        protocol.check_robot_id(config.robot, "robot")
        config.zenoh.validate()
        self.config, self.outbox, self.map_frame = config, outbox, map_frame
        fleet, robot = config.fleet, config.robot
        self.keys = {"ack": protocol.ack_key(fleet, robot), "status": protocol.status_key(fleet, robot),
                     "alive": protocol.alive_key(fleet, robot), "scan": protocol.scan_wildcard(fleet, robot),
                     "update": protocol.map_update_key(fleet), "probe": protocol.keyframe_key(fleet, robot, 0)}
        self.schedule = ResendSchedule(config.resend)
        self.state = "starting"
        self.session = None
        self.connected = threading.Event()
        self.server_present = False
        self.rejected: Counter[str] = Counter()
        self.counts: Counter[str] = Counter()
        stats = outbox.stats()
        self._acked_before = stats["next_seq"] - stats["pending"]   # sent and acked in earlier runs
        self._events: queue.Queue = queue.Queue(config.event_queue)
        self._scans: queue.Queue = queue.Queue(config.scan_queue)
        self._latest_update: bytes | None = None
        self._update_lock = threading.Lock()
        self._stop = threading.Event()
        self._declared: list = []
        self._token = None
        self._threads: list[threading.Thread] = []

    # ---- lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        self._threads = [threading.Thread(target=self._work, name=f"agent-{self.config.robot}-zenoh", daemon=True),
                         threading.Thread(target=self._serve_scans, name=f"agent-{self.config.robot}-scans",
                                          daemon=True)]
        for t in self._threads:
            t.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Final status, undeclare the liveliness token, close the session, join threads."""
        self._stop.set()
        self._event("wake")
        for t in self._threads:
            t.join(timeout)

    def notify(self) -> None:
        """A keyframe was added to the outbox."""
        self._event("new")

    def set_state(self, state: str) -> None:
        if state != self.state:
            self.state = state
            # the state travels with the event: a short run may already be "draining" by the
            # time the worker gets to it, and every transition must still be reported once
            self._event("status", state)

    @property
    def keyframes_sent(self) -> int:
        return self._acked_before + len(self.schedule.ever_sent)

    # ---- callbacks (Zenoh threads: copy and return) -------------------------------------
    def _event(self, kind: str, payload: object = None) -> None:
        try:
            self._events.put_nowait((kind, payload))
        except queue.Full:
            self.counts["events_dropped"] += 1   # an ack lost here only causes a resend

    def _on_ack(self, sample) -> None:
        self._event("ack", (str(sample.key_expr), sample.payload.to_bytes()))

    def _on_update(self, sample) -> None:
        with self._update_lock:
            first = self._latest_update is None
            self._latest_update = sample.payload.to_bytes()   # only the newest map matters
        if first:
            self._event("update")

    def _on_matching(self, status) -> None:
        self._event("matching", bool(status.matching))

    def _on_query(self, query) -> None:
        try:
            self._scans.put_nowait(query)
        except queue.Full:
            self.counts["scan_busy"] += 1
            query.reply_err(b"busy: too many scan requests waiting, retry later")
            query.drop()

    # ---- worker -------------------------------------------------------------------------
    def _work(self) -> None:
        try:
            if not self._open():
                return
            next_status = 0.0
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_status:
                    self._put_status()
                    next_status = now + self.config.status_period
                self._send_due()
                wait = next_status - time.monotonic()
                deadline = self.schedule.next_deadline()
                if deadline is not None and self.server_present:
                    wait = min(wait, deadline - time.monotonic())
                self._handle_events(max(wait, 0.0))
        except Exception:  # noqa: BLE001 - the service must report, not vanish silently
            log.exception("agent service worker failed")
            self.counts["worker_errors"] += 1
        finally:
            self._close()

    def _open(self) -> bool:
        import zenoh

        zcfg = build_config(self.config.zenoh)
        delay = 0.25
        while not self._stop.is_set():
            try:
                self.session = zenoh.open(zcfg)
                break
            except Exception as exc:  # zenoh.ZError: e.g. client mode while the router is down
                if self.counts["open_failures"] == 0:
                    log.warning("cannot open the Zenoh session yet (%s); retrying", str(exc).split(" at /")[0])
                self.counts["open_failures"] += 1
                self._stop.wait(delay)
                delay = min(delay * 2, self.config.open_retry_max)
                zcfg = build_config(self.config.zenoh)  # zenoh.open consumes the config
        else:
            return False
        s, k = self.session, self.keys
        self._declared = [
            s.declare_subscriber(k["ack"], self._on_ack),
            s.declare_subscriber(k["update"], self._on_update),
            s.declare_queryable(k["scan"], self._on_query),
        ]
        probe = s.declare_publisher(k["probe"])
        self._declared.append(probe)
        self._declared.append(probe.declare_matching_listener(self._on_matching))
        self._token = s.liveliness().declare_token(k["alive"])
        self.connected.set()
        self._event("matching", bool(probe.matching_status.matching))
        log.info("robot %s: Zenoh session open (%s, connect %s)", self.config.robot, self.config.zenoh.mode or "file",
                 ", ".join(self.config.zenoh.connect) or "-")
        return True

    def _close(self) -> None:
        if self.session is None:
            return
        try:
            self.state = "stopped"
            self._put_status()
            if self._token is not None:
                self._token.undeclare()
            for entity in reversed(self._declared):
                try:
                    entity.undeclare()
                except Exception:  # noqa: BLE001 - closing anyway
                    pass
        finally:
            self.session.close()
            self.session = None
            self.connected.clear()

    def _handle_events(self, timeout: float) -> None:
        try:
            item = self._events.get(timeout=timeout) if timeout > 0 else self._events.get_nowait()
        except queue.Empty:
            return
        while item is not None:
            kind, payload = item
            if kind == "ack":
                self._handle_ack(*payload)
            elif kind == "update":
                self._handle_update()
            elif kind == "matching":
                self._handle_matching(payload)
            elif kind == "status":
                self._put_status(payload)
            try:
                item = self._events.get_nowait()
            except queue.Empty:
                item = None

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        if self.rejected[reason] <= 3:
            log.warning("robot %s: ignored a bad %s: %s", self.config.robot, reason, detail)

    def _handle_ack(self, key: str, data: bytes) -> None:
        try:
            ack = protocol.decode_at(key, data)
        except ProtocolError as exc:
            self._reject("ack", str(exc))
            return
        assert isinstance(ack, Ack)
        result = self.outbox.ack(ack.seq)
        self.counts[f"ack_{result}"] += 1
        if result == "acked":
            self.schedule.acked(ack.seq)

    def _handle_update(self) -> None:
        with self._update_lock:
            data, self._latest_update = self._latest_update, None
        if data is None:
            return
        try:
            update = protocol.decode_at(self.keys["update"], data)
        except ProtocolError as exc:
            self._reject("map_update", str(exc))
            return
        assert isinstance(update, MapUpdate)
        was_merged = self.map_frame.merged
        if self.map_frame.apply(update) and self.map_frame.merged != was_merged:
            log.info("robot %s: %s the shared map frame", self.config.robot,
                     "merged into" if self.map_frame.merged else "no longer merged with")

    def _handle_matching(self, present: bool) -> None:
        if present and not self.server_present:
            pending = self.outbox.pending()
            if pending:
                log.info("robot %s: map server reachable; sending %d unacknowledged keyframes",
                         self.config.robot, len(pending))
            self.schedule.reset()
        elif not present and self.server_present:
            log.info("robot %s: map server gone; keyframes wait in the outbox", self.config.robot)
        self.server_present = present

    def _send_due(self) -> None:
        if not self.server_present or self.session is None:
            return
        import zenoh

        now = time.monotonic()
        for seq in self.schedule.due(self.outbox.pending(), now):
            data = self.outbox.read_keyframe(seq)
            if data is None:  # acknowledged meanwhile
                self.schedule.acked(seq)
                continue
            self.session.put(protocol.keyframe_key(self.config.fleet, self.config.robot, seq), data,
                             encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
                             congestion_control=zenoh.CongestionControl.BLOCK)
            self.schedule.sent(seq, now)

    def _put_status(self, state: str | None = None) -> None:
        if self.session is None:
            return
        status = RobotStatus(robot=self.config.robot, stamp=time.time(), keyframes_sent=self.keyframes_sent,
                             outbox_len=len(self.outbox.pending()), state=state or self.state)
        self.session.put(self.keys["status"], protocol.encode(status))

    # ---- scan requests ------------------------------------------------------------------
    def _serve_scans(self) -> None:
        while not self._stop.is_set():
            try:
                query = self._scans.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._answer(query)
            except Exception as exc:  # noqa: BLE001 - one bad query must not stop the server's others
                log.exception("robot %s: scan query failed", self.config.robot)
                self.counts["scan_errors"] += 1
                try:
                    query.reply_err(f"internal error: {type(exc).__name__}".encode())
                except Exception:  # noqa: BLE001
                    pass
            finally:
                query.drop()

    def _answer(self, query) -> None:
        key = str(query.key_expr)
        try:
            parsed = protocol.parse_key(key)
            if parsed.kind != protocol.KeyKind.SCAN or parsed.seq is None:
                raise ProtocolError(f"key {key!r}: not a scan key")
            if query.payload is not None and len(query.payload.to_bytes()):
                request = protocol.decode(query.payload.to_bytes(), expected_kind="ScanRequest")
                assert isinstance(request, ScanRequest)
                if (request.robot, request.seq) != (parsed.robot, parsed.seq):
                    raise ProtocolError(f"ScanRequest for {request.robot}/{request.seq} sent on key {key!r}")
        except ProtocolError as exc:
            self._reject("scan_request", str(exc))
            query.reply_err(f"bad scan request: {exc} (query {self.keys['scan'][:-1]}<seq>)".encode())
            return
        points, why = self.outbox.read_scan(parsed.seq)
        if points is None:
            self.counts["scan_missing"] += 1
            query.reply_err(why.encode())
            return
        reply = ScanReply(robot=self.config.robot, seq=parsed.seq, points=points,
                          voxel_size=self.config.scan_voxel)
        query.reply(key, protocol.encode(reply))
        self.counts["scans_served"] += 1
