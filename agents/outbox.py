"""The robot's bounded on-disk outbox: every keyframe stays on disk until the map server
acknowledges it, and every dense scan stays (within a disk budget) so scan requests can
be answered for any keyframe the robot ever made.

Layout of the outbox folder (one per robot)::

    state.json          fleet, robot, the session it belongs to, next_seq (atomic rewrite)
    keyframes.log       one line per keyframe made: seq frame_index stamp + 12 floats odom pose
    pending/<seq>.kf    encoded Keyframe, deleted only when its Ack arrives
    scans/<seq>.npy     dense scan (N, 3) float32

Files are written atomically (temporary file, fsync, rename), in the order scan, keyframe,
log line, state; a crash at any point leaves either a complete keyframe or none, and
reopening repairs the rest (an orphan scan is deleted, a keyframe missing from the log is
added to it). Seqs continue from the largest ever used, so they never repeat and have no
gaps across agent restarts.

Bounds and the policy when full: at most `max_pending` unacknowledged keyframes and
`max_pending_bytes` of their files. `add` then *blocks* (the agent stops reading scans and
reports state "blocked") until acks free space: nothing is ever dropped. Dense scans of
acknowledged keyframes are kept up to `max_scan_bytes` in total, oldest pruned first; a
request for a pruned scan gets an error reply saying so. Scans of pending keyframes are
never pruned.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["KeyframeRecord", "Outbox", "OutboxClosed", "OutboxConfig", "OutboxError", "atomic_write"]

FORMAT = "pinnet-agent-outbox"
VERSION = 1
_SEQ_DIGITS = 12


class OutboxError(RuntimeError):
    """The outbox folder belongs to another robot or session, or cannot be used."""


class OutboxClosed(RuntimeError):
    """`add` gave up waiting for space because the agent is stopping."""


@dataclass(frozen=True)
class OutboxConfig:
    max_pending: int = 10_000                 # unacknowledged keyframes
    max_pending_bytes: int = 2 * 1024**3      # their .kf + scan files
    max_scan_bytes: int = 4 * 1024**3         # all dense scans kept for scan requests
    fsync: bool = True                        # off only for throw-away outboxes (tests, benchmarks)

    def validate(self) -> None:
        if self.max_pending < 1 or self.max_pending_bytes < 1 or self.max_scan_bytes < 0:
            raise ValueError("outbox bounds must be positive")


@dataclass(frozen=True)
class KeyframeRecord:
    seq: int
    frame_index: int
    stamp: float
    odom_pose: np.ndarray   # (4, 4)

    def line(self) -> str:
        floats = " ".join(repr(float(v)) for v in self.odom_pose[:3].ravel())
        return f"{self.seq} {self.frame_index} {self.stamp!r} {floats}\n"

    @classmethod
    def parse(cls, line: str) -> KeyframeRecord:
        words = line.split()
        if len(words) != 15:
            raise ValueError(f"expected 15 fields, got {len(words)}")
        pose = np.eye(4)
        pose[:3] = np.array(words[3:], np.float64).reshape(3, 4)
        return cls(int(words[0]), int(words[1]), float(words[2]), pose)


def atomic_write(path: Path, data: bytes, fsync: bool = True) -> None:
    """Write `data` to `path` so a reader (or a crash) never sees a partial file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)
    if fsync:
        _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # not supported on every filesystem; the rename is still atomic
    finally:
        os.close(fd)


def _npy_bytes(points: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(points, np.float32), allow_pickle=False)
    return buf.getvalue()


class Outbox:
    """Thread-safe; one process per folder (the agent holds it for its whole run)."""

    def __init__(self, root: str | os.PathLike[str], fleet: str, robot: str,
                 config: OutboxConfig = OutboxConfig()) -> None:
        config.validate()
        self.root = Path(root)
        self.fleet, self.robot, self.config = fleet, robot, config
        self.pending_dir, self.scans_dir = self.root / "pending", self.root / "scans"
        self.log_path, self.state_path = self.root / "keyframes.log", self.root / "state.json"
        try:
            self.pending_dir.mkdir(parents=True, exist_ok=True)
            self.scans_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutboxError(f"outbox {self.root}: cannot create it ({exc.strerror or exc})") from None
        self._cond = threading.Condition()
        self._state = self._load_state()
        self._pending: dict[int, int] = {}   # seq -> bytes of its .kf + scan
        self._scans: dict[int, int] = {}     # seq -> bytes of its scan
        self._records: dict[int, KeyframeRecord] = {}
        self._pruned: set[int] = set()
        self._recover()

    # ---- opening / recovery -------------------------------------------------------------
    def _load_state(self) -> dict:
        if not self.state_path.is_file():
            return {"format": FORMAT, "version": VERSION, "fleet": self.fleet, "robot": self.robot,
                    "session": None, "next_seq": 0}
        try:
            state = json.loads(self.state_path.read_text())
            ok = isinstance(state, dict) and state.get("format") == FORMAT and isinstance(state.get("next_seq"), int)
        except (OSError, ValueError):
            ok = False
        if not ok:
            raise OutboxError(f"outbox {self.root}: {self.state_path.name} is not an outbox state file "
                              "(pick another --outbox folder)")
        if state.get("version") != VERSION:
            raise OutboxError(f"outbox {self.root}: version {state.get('version')}, this agent reads {VERSION}")
        if (state.get("fleet"), state.get("robot")) != (self.fleet, self.robot):
            raise OutboxError(f"outbox {self.root} belongs to robot {state.get('robot')!r} of fleet "
                              f"{state.get('fleet')!r}, not {self.robot!r} of {self.fleet!r}: give each robot "
                              "its own --outbox folder")
        return state

    def _recover(self) -> None:
        for folder in (self.root, self.pending_dir, self.scans_dir):
            for tmp in folder.glob("*.tmp"):
                tmp.unlink(missing_ok=True)
        self._records = self._read_log()
        pending = {self._seq_of(p): p for p in self.pending_dir.glob("*.kf") if self._seq_of(p) is not None}
        scans = {self._seq_of(p): p for p in self.scans_dir.glob("*.npy") if self._seq_of(p) is not None}
        known = set(self._records) | set(pending)
        top = max(known, default=-1)
        # An orphan scan (crash before its keyframe was written) never became a keyframe.
        for seq, path in scans.items():
            if seq not in known and seq >= self._state["next_seq"]:
                path.unlink(missing_ok=True)
        scans = {s: p for s, p in scans.items() if p.exists()}
        for seq in sorted(set(pending) - set(self._records)):  # crash between the .kf and its log line
            self._append_record(self._record_from_keyframe(seq, pending[seq].read_bytes()))
        for seq, path in pending.items():
            size = path.stat().st_size + (scans[seq].stat().st_size if seq in scans else 0)
            self._pending[seq] = size
        self._scans = {seq: path.stat().st_size for seq, path in scans.items()}
        next_seq = max(int(self._state["next_seq"]), top + 1)
        if next_seq != self._state["next_seq"] or not self.state_path.is_file():
            self._state["next_seq"] = next_seq
            self._write_state()

    def _read_log(self) -> dict[int, KeyframeRecord]:
        records: dict[int, KeyframeRecord] = {}
        if not self.log_path.is_file():
            return records
        good: list[str] = []
        for line in self.log_path.read_text().splitlines(keepends=True):
            try:
                if not line.endswith("\n"):
                    raise ValueError("partial line")
                rec = KeyframeRecord.parse(line)
            except ValueError:
                continue  # a line cut short by a crash; the keyframe's .kf restores it if it exists
            records[rec.seq] = rec
            good.append(line)
        if sum(map(len, good)) != self.log_path.stat().st_size:
            atomic_write(self.log_path, "".join(good).encode(), self.config.fsync)
        return records

    @staticmethod
    def _record_from_keyframe(seq: int, data: bytes) -> KeyframeRecord:
        from protocol import decode

        kf = decode(data, expected_kind="Keyframe")
        return KeyframeRecord(seq, kf.frame_index, kf.stamp, np.array(kf.odom_pose))

    @staticmethod
    def _seq_of(path: Path) -> int | None:
        return int(path.stem) if path.stem.isdigit() else None

    def _name(self, seq: int) -> str:
        return f"{seq:0{_SEQ_DIGITS}d}"

    def _write_state(self) -> None:
        atomic_write(self.state_path, json.dumps(self._state, indent=1).encode(), self.config.fsync)

    def _append_record(self, record: KeyframeRecord) -> None:
        with open(self.log_path, "a") as f:
            f.write(record.line())
            if self.config.fsync:
                f.flush()
                os.fsync(f.fileno())
        self._records[record.seq] = record

    # ---- session ------------------------------------------------------------------------
    def bind_session(self, session: dict) -> dict | None:
        """Tie the outbox to a session description (source, odometry); returns the previous
        one when keyframes were already made under it. A different session on an outbox that
        already holds keyframes is refused: its odometry frame would not continue."""
        with self._cond:
            previous = self._state.get("session")
            if self._state["next_seq"] > 0 and previous is not None and previous != session:
                raise OutboxError(
                    f"outbox {self.root} holds {self._state['next_seq']} keyframes of robot {self.robot!r} made "
                    f"from {previous}; this run is {session}. Resuming needs the same source and odometry; "
                    "for a new run give a fresh --outbox folder")
            self._state["session"] = session
            self._write_state()
            return previous if self._state["next_seq"] > 0 else None

    # ---- writing ------------------------------------------------------------------------
    @property
    def next_seq(self) -> int:
        with self._cond:
            return int(self._state["next_seq"])

    def is_full(self, extra_bytes: int = 0) -> bool:
        with self._cond:
            return self._full(extra_bytes)

    def _full(self, extra_bytes: int) -> bool:
        if not self._pending:
            return False  # one entry always fits, however large: an empty outbox must not deadlock
        cfg = self.config
        return (len(self._pending) >= cfg.max_pending
                or sum(self._pending.values()) + extra_bytes > cfg.max_pending_bytes)

    def add(self, seq: int, keyframe: bytes, dense: np.ndarray, record: KeyframeRecord,
            stopping: Callable[[], bool] = lambda: False, on_blocked: Callable[[bool], None] | None = None) -> None:
        """Store keyframe `seq` (which must be next_seq) with its dense scan; blocks while the
        outbox is full, raising OutboxClosed if `stopping()` turns true meanwhile."""
        scan = _npy_bytes(dense)
        size = len(keyframe) + len(scan)
        with self._cond:
            if seq != self._state["next_seq"]:
                raise OutboxError(f"keyframe seq {seq} out of order: the outbox expects {self._state['next_seq']}")
            blocked = False
            while self._full(size):
                if not blocked and on_blocked is not None:
                    on_blocked(True)
                blocked = True
                if stopping():
                    raise OutboxClosed("stopping while the outbox was full")
                self._cond.wait(0.2)
            if blocked and on_blocked is not None:
                on_blocked(False)
            name = self._name(seq)
            atomic_write(self.scans_dir / f"{name}.npy", scan, self.config.fsync)
            atomic_write(self.pending_dir / f"{name}.kf", keyframe, self.config.fsync)
            self._append_record(record)
            self._state["next_seq"] = seq + 1
            self._write_state()
            self._pending[seq] = size
            self._scans[seq] = len(scan)
            self._prune_scans()

    def ack(self, seq: int) -> str:
        """'acked' (deleted from the outbox now), 'duplicate' (acked before) or 'unknown'."""
        with self._cond:
            if seq in self._pending:
                (self.pending_dir / f"{self._name(seq)}.kf").unlink(missing_ok=True)
                del self._pending[seq]
                self._prune_scans()
                self._cond.notify_all()
                return "acked"
            return "duplicate" if 0 <= seq < self._state["next_seq"] else "unknown"

    def _prune_scans(self) -> None:
        total = sum(self._scans.values())
        if total <= self.config.max_scan_bytes:
            return
        for seq in sorted(s for s in self._scans if s not in self._pending):
            if total <= self.config.max_scan_bytes:
                break
            (self.scans_dir / f"{self._name(seq)}.npy").unlink(missing_ok=True)
            total -= self._scans.pop(seq)
            self._pruned.add(seq)

    # ---- reading ------------------------------------------------------------------------
    def pending(self) -> list[int]:
        """Unacknowledged seqs, oldest first."""
        with self._cond:
            return sorted(self._pending)

    def read_keyframe(self, seq: int) -> bytes | None:
        """The encoded keyframe, or None once it has been acknowledged."""
        try:
            return (self.pending_dir / f"{self._name(seq)}.kf").read_bytes()
        except FileNotFoundError:
            return None

    def read_scan(self, seq: int) -> tuple[np.ndarray | None, str]:
        """(points, "") or (None, why not)."""
        with self._cond:
            if not 0 <= seq < self._state["next_seq"]:
                return None, f"robot {self.robot} has no keyframe {seq} (it has made {self._state['next_seq']})"
            if seq not in self._scans:
                return None, f"the dense scan of keyframe {seq} was pruned to keep the outbox's disk budget"
        try:
            return np.load(self.scans_dir / f"{self._name(seq)}.npy", allow_pickle=False), ""
        except (OSError, ValueError) as exc:
            return None, f"the dense scan of keyframe {seq} cannot be read ({exc})"

    def records(self) -> list[KeyframeRecord]:
        """Every keyframe this robot made (from keyframes.log), by seq."""
        with self._cond:
            return [self._records[s] for s in sorted(self._records)]

    def last_record(self) -> KeyframeRecord | None:
        with self._cond:
            return self._records[max(self._records)] if self._records else None

    def stats(self) -> dict[str, int]:
        with self._cond:
            return {"next_seq": int(self._state["next_seq"]), "pending": len(self._pending),
                    "pending_bytes": sum(self._pending.values()), "scans": len(self._scans),
                    "scan_bytes": sum(self._scans.values())}

    def wait_until_empty(self, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: not self._pending, timeout)
