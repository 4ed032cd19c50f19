"""The replay's own Zenoh session: what the fleet publishes, and when the graph has settled.

It is an ordinary observer (as an operator's laptop would be): it subscribes to the map
updates, accepted loops and robot status, queries the server's status, and counts keyframe
bytes on the wire. Callbacks only store the latest values under a lock.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import protocol


def open_router(listen: str):
    """A Zenoh session in router mode listening on `listen` (APIS.md: a Python router works;
    no zenohd binary is on PyPI). Peers and clients that connect to it reach each other."""
    import zenoh

    zenoh.init_log_from_env_or("error")
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps([listen]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(c)


@dataclass
class Observed:
    map_update: protocol.MapUpdate | None = None
    loops: list[protocol.AcceptedLoop] = field(default_factory=list)
    robot_status: dict[str, protocol.RobotStatus] = field(default_factory=dict)
    keyframe_bytes: dict[str, dict[int, int]] = field(default_factory=dict)  # robot -> seq -> bytes (last copy)
    keyframe_resends: dict[str, int] = field(default_factory=dict)
    # keyframe-to-map-update latency: first time each (robot, seq) was seen on the wire, and
    # the seconds until the first map update that carries its optimised pose
    first_seen: dict[tuple[str, int], float] = field(default_factory=dict)
    latency_s: dict[tuple[str, int], float] = field(default_factory=dict)


class FleetWatch:
    def __init__(self, fleet: str, listen: str) -> None:
        self.fleet = fleet
        self.session = open_router(listen)
        self.seen = Observed()
        self._lock = threading.Lock()
        self._loop_keys: set[tuple[str, int, str, int]] = set()
        s = self.session
        self._subs = [
            s.declare_subscriber(protocol.map_update_key(fleet), self._on_update),
            s.declare_subscriber(protocol.map_loops_key(fleet), self._on_loop),
            s.declare_subscriber(protocol.status_wildcard(fleet), self._on_status),
            s.declare_subscriber(protocol.keyframe_wildcard(fleet), self._on_keyframe),
        ]

    # -- callbacks: decode, store, nothing else --------------------------------------------
    def _decoded(self, sample, kind: str):
        try:
            return protocol.decode(sample.payload.to_bytes(), expected_kind=kind)
        except protocol.ProtocolError:
            return None  # the server counts bad messages; an observer just ignores them

    def _on_update(self, sample) -> None:
        now = time.monotonic()
        msg = self._decoded(sample, "MapUpdate")
        if msg is not None:
            with self._lock:
                self.seen.map_update = msg
                for robot, kp in msg.keyframe_poses.items():
                    for seq in kp.seqs.tolist():
                        key = (robot, int(seq))
                        if key not in self.seen.latency_s and key in self.seen.first_seen:
                            self.seen.latency_s[key] = now - self.seen.first_seen[key]

    def _on_loop(self, sample) -> None:
        msg = self._decoded(sample, "AcceptedLoop")
        if msg is not None:
            key = (msg.robot_a, msg.seq_a, msg.robot_b, msg.seq_b)
            with self._lock:
                if key not in self._loop_keys:
                    self._loop_keys.add(key)
                    self.seen.loops.append(msg)

    def _on_status(self, sample) -> None:
        parsed = _parse(str(sample.key_expr))
        if parsed is None or parsed.robot is None:
            return  # map/status also matches the wildcard
        msg = self._decoded(sample, "RobotStatus")
        if msg is not None:
            with self._lock:
                self.seen.robot_status[msg.robot] = msg

    def _on_keyframe(self, sample) -> None:
        parsed = _parse(str(sample.key_expr))
        if parsed is None or parsed.robot is None or parsed.seq is None:
            return
        n = len(sample.payload.to_bytes())
        now = time.monotonic()
        with self._lock:
            self.seen.first_seen.setdefault((parsed.robot, parsed.seq), now)
            per = self.seen.keyframe_bytes.setdefault(parsed.robot, {})
            if parsed.seq in per:
                self.seen.keyframe_resends[parsed.robot] = self.seen.keyframe_resends.get(parsed.robot, 0) + 1
            per[parsed.seq] = n

    # -- queries ---------------------------------------------------------------------------
    def server_status(self, timeout: float = 3.0) -> dict | None:
        for reply in self.session.get(protocol.map_status_key(self.fleet), timeout=timeout):
            if reply.ok is not None:
                try:
                    return json.loads(reply.ok.payload.to_bytes())
                except (ValueError, UnicodeDecodeError):
                    return None
        return None

    def snapshot(self) -> Observed:
        with self._lock:
            return Observed(self.seen.map_update, list(self.seen.loops), dict(self.seen.robot_status),
                            {r: dict(v) for r, v in self.seen.keyframe_bytes.items()},
                            dict(self.seen.keyframe_resends), dict(self.seen.first_seen),
                            dict(self.seen.latency_s))

    def wait_until_settled(self, robots: list[str], settle_s: float, timeout_s: float,
                           check_processes: Callable[[], None], on_progress: Callable[[dict], None] | None = None,
                           poll_s: float = 0.5) -> bool:
        """True once every agent is idle with an empty outbox, the server has taken every
        keyframe and its counters (and the map update) stay unchanged for `settle_s`; False on
        timeout. `check_processes` raises if a child died."""
        t_end = time.monotonic() + timeout_s
        last_sig, stable_since = None, time.monotonic()
        while time.monotonic() < t_end:
            check_processes()
            status = self.server_status() or {}
            snap = self.snapshot()
            if on_progress is not None:
                on_progress(status)
            sig = _signature(status, snap)
            if sig != last_sig:
                last_sig, stable_since = sig, time.monotonic()
            if _all_delivered(robots, status, snap) and time.monotonic() - stable_since >= settle_s:
                return True
            time.sleep(poll_s)
        return False

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


IDLE_STATES = ("idle", "done")


def _parse(key: str):
    try:
        return protocol.parse_key(key)
    except protocol.ProtocolError:
        return None


def _all_delivered(robots: list[str], status: dict, snap: Observed) -> bool:
    per_robot = status.get("robots", {})
    if status.get("queue", 1) != 0:
        return False
    for r in robots:
        rs = snap.robot_status.get(r)
        if rs is None or rs.state not in IDLE_STATES or rs.outbox_len != 0:
            return False
        if per_robot.get(r, {}).get("keyframes", -1) != rs.keyframes_sent:
            return False
    update = snap.map_update
    if update is None:
        return False
    return all(r in update.keyframe_poses and len(update.keyframe_poses[r].seqs) == snap.robot_status[r].keyframes_sent
               for r in robots)


def _signature(status: dict, snap: Observed) -> tuple:
    counters = tuple(sorted((r, tuple(sorted((k, v) for k, v in d.items() if k != "last_seen")))
                            for r, d in status.get("robots", {}).items()))
    return counters, status.get("loops"), len(snap.loops)
