"""The robot agent: scan source -> odometry -> keyframe selection -> describe -> outbox ->
Zenoh (service.py), until the source ends and every keyframe is acknowledged.

Life of a run (RobotStatus.state): "running" while scans are processed ("blocked" while
the outbox is full and waits for acks), "draining" after the last scan until every
keyframe is acknowledged, then "idle" -- still serving scan requests -- until stopped
(SIGTERM / SIGINT, or `exit_after_idle` seconds). Stopping at any point is clean: the
liveliness token is undeclared and the session closed; whatever is unacknowledged stays
in the outbox for the next run.

Restarts. The outbox folder keeps the robot's history (outbox.py). A run on an outbox that
already holds keyframes *resumes*: it must use the same source and odometry (else it is
refused with a clear message), seqs continue, and processing continues after the last
keyframe's frame. With KISS-ICP the odometry restarts *at* that keyframe (its scan is fed
first, anchored at its stored pose), so the odometry frame and the relative motions the
server chains stay consistent; a pose file is absolute anyway.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

import protocol

from .describer import DescriberConfig, KeyframeBuilder
from .keyframes import KeyframeConfig, KeyframeSelector
from .mapframe import MapFrame
from .odometry import OdometryConfig, OdometryError, make_odometry
from .outbox import KeyframeRecord, Outbox, OutboxClosed, OutboxConfig
from .resend import ResendConfig
from .service import AgentService, ServiceConfig
from .sources import SourceError, open_source, parse_source
from .trajectory import FrameLog, write_trajectory
from .zenoh_session import ZenohConfig

__all__ = ["Agent", "AgentConfig", "AgentResult", "default_outbox"]

log = logging.getLogger("agents.agent")

#: Fewer points than this and a scan is skipped: KISS-ICP cannot register it, nor can it
#: make a useful keyframe (an empty return buffer, a sensor still spinning up).
MIN_SCAN_POINTS = 100


def default_outbox(fleet: str, robot: str) -> Path:
    """$PINNET_AGENT_HOME/<fleet>/<robot>, by default ~/.local/state/pinnet-agent/<fleet>/<robot>."""
    home = os.environ.get("PINNET_AGENT_HOME") or os.path.join(
        os.environ.get("XDG_STATE_HOME") or os.path.expanduser("~/.local/state"), "pinnet-agent")
    return Path(home) / fleet / robot


@dataclass
class AgentConfig:
    fleet: str
    robot: str
    source: str                                   # kitti:DIR | pcd:DIR | mcap:FILE[#TOPIC]
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    odometry_file: Path | None = None             # KITTI pose file; None: KISS-ICP
    describer: DescriberConfig = field(default_factory=DescriberConfig)
    rate: float | None = 1.0                      # playback speed x real time; None: as fast as possible
    outbox: Path | None = None                    # None: default_outbox(fleet, robot)
    frames: tuple[int | None, int | None] = (None, None)   # [A, B) of the source's frame indices
    trajectory_out: Path | None = None
    exit_after_idle: float | None = None          # s; None: stay idle until stopped
    progress: bool = True
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    outbox_limits: OutboxConfig = field(default_factory=OutboxConfig)
    resend: ResendConfig = field(default_factory=ResendConfig)
    status_period: float = 1.0

    def validate(self) -> None:
        protocol.check_fleet_id(self.fleet, "--fleet")
        protocol.check_robot_id(self.robot, "--robot")
        parse_source(self.source)
        if self.rate is not None and not self.rate > 0:
            raise ValueError(f"--rate must be > 0 (or 'max'), got {self.rate}")
        a, b = self.frames
        if (a is not None and a < 0) or (b is not None and b < 0) or (a is not None and b is not None and b <= a):
            raise ValueError(f"--frames {a}:{b}: expected 0 <= A < B")
        if self.exit_after_idle is not None and self.exit_after_idle < 0:
            raise ValueError("--exit-after-idle must be >= 0")
        self.keyframes.validate()
        self.outbox_limits.validate()
        self.resend.validate()
        self.zenoh.validate()


@dataclass
class AgentResult:
    frames: int = 0               # input frames processed in this run
    keyframes: int = 0            # keyframes made in this run
    first_seq: int = 0
    all_acked: bool = False
    stopped_early: bool = False   # a stop request came before the source was done


class Agent:
    """Opening checks everything that can be checked offline (source, pose file, outbox,
    describer), so bad arguments fail before any network activity."""

    def __init__(self, config: AgentConfig) -> None:
        config.validate()
        self.config = cfg = config
        self.spec = parse_source(cfg.source)
        self.source = open_source(self.spec)
        self.builder = KeyframeBuilder(cfg.describer)   # before the outbox: a missing PinNet fails fast
        self.outbox_dir = Path(cfg.outbox) if cfg.outbox is not None else default_outbox(cfg.fleet, cfg.robot)
        self.outbox = Outbox(self.outbox_dir, cfg.fleet, cfg.robot, cfg.outbox_limits)
        odometry_id = f"pose-file:{Path(cfg.odometry_file).resolve()}" if cfg.odometry_file else "kiss-icp"
        self.outbox.bind_session({"source": self.spec.identity(), "odometry": odometry_id})
        self.last = self.outbox.last_record()
        self._plan()
        anchor = self.last.odom_pose if self.last is not None else None
        self.odometry = make_odometry(cfg.odometry_file, len(self.source), self.source.calib, cfg.odometry, anchor)
        self.selector = KeyframeSelector(cfg.keyframes, anchor, self.last.stamp if self.last else None)
        self.map_frame = MapFrame(cfg.robot)
        for rec in self.outbox.records():
            self.map_frame.add_keyframe(rec.seq, rec.odom_pose)
        self.frame_log = FrameLog(self.outbox_dir / "odometry.log")
        self.service = AgentService(
            ServiceConfig(cfg.fleet, cfg.robot, cfg.zenoh, cfg.resend, scan_voxel=self.builder.dense_voxel,
                          status_period=cfg.status_period),
            self.outbox, self.map_frame)
        self.odom_pose = anchor if anchor is not None else np.eye(4)
        self.skipped = 0

    def _plan(self) -> None:
        """Which frames to read: [start, stop), and whether the first one only re-anchors KISS-ICP."""
        a, b = self.config.frames
        n = len(self.source)
        self.stop_frame = n if b is None else min(b, n)
        self.refeed = None
        if self.last is None:
            self.start_frame = a or 0
            if self.start_frame >= n:
                raise SourceError(f"{self.spec}: --frames starts at {self.start_frame} but the source has {n} frames")
            return
        after = self.last.frame_index + 1
        if self.config.odometry_file is None:
            if a is not None and a > after:
                raise OdometryError(
                    f"cannot resume KISS-ICP across a gap: the outbox's last keyframe (seq {self.last.seq}) is "
                    f"frame {self.last.frame_index} but --frames starts at {a}")
            self.start_frame, self.refeed = self.last.frame_index, self.last.frame_index
        else:
            self.start_frame = max(a or 0, after)
        log.info("robot %s: resuming from outbox %s: %d keyframes made so far (last: seq %d, frame %d); "
                 "continuing after frame %d (a fresh --outbox starts over)", self.config.robot, self.outbox_dir,
                 self.last.seq + 1, self.last.seq, self.last.frame_index, self.last.frame_index)

    # ------------------------------------------------------------------------------------
    def run(self, stop: threading.Event | None = None) -> AgentResult:
        stop = stop or threading.Event()
        result = AgentResult(first_seq=self.outbox.next_seq)
        self.frame_log.keep_before(self.start_frame + (1 if self.refeed is not None else 0))
        self.service.start()
        try:
            self.service.set_state("running")
            self._process(stop, result)
            self._write_trajectory()
            if stop.is_set():
                result.stopped_early = True
                return result
            self.service.set_state("draining")
            while not stop.is_set() and not self.outbox.wait_until_empty(0.2):
                pass
            result.all_acked = not self.outbox.pending()
            if stop.is_set():
                return result
            self.service.set_state("idle")
            log.info("robot %s: all %d keyframes acknowledged; idle (serving scan requests)",
                     self.config.robot, self.outbox.next_seq)
            stop.wait(self.config.exit_after_idle)
            return result
        finally:
            self.service.set_state("stopping")
            self.service.stop()
            self.frame_log.close()
            self._write_trajectory()

    def _process(self, stop: threading.Event, result: AgentResult) -> None:
        cfg = self.config
        total = max(self.stop_frame - self.start_frame, 0)
        bar = None
        if cfg.progress and total:
            from pinnet.progress import progress_bar

            bar = progress_bar(total, cfg.robot, "scan")
        wall0 = stamp0 = None
        try:
            for frame in self.source.frames(self.start_frame, self.stop_frame):
                if stop.is_set():
                    return
                if cfg.rate is not None:  # pace by the scans' own stamps
                    if wall0 is None:
                        wall0, stamp0 = time.monotonic(), frame.stamp
                    if stop.wait(max(wall0 + (frame.stamp - stamp0) / cfg.rate - time.monotonic(), 0.0)):
                        return
                if len(frame.points) < MIN_SCAN_POINTS:
                    self._skip(frame.index, f"only {len(frame.points)} points")
                else:
                    pose = self.odometry.pose(frame.index, frame.points)
                    if frame.index != self.refeed:
                        self.odom_pose = pose
                        self.frame_log.append(frame.index, frame.stamp, pose)
                        if self.selector.wants(pose, frame.stamp) and self._make_keyframe(frame, pose, stop):
                            result.keyframes += 1
                        result.frames += 1
                if bar is not None:
                    bar.update(1)
                    x, y = self.map_pose()[:2, 3]
                    bar.set_postfix(kf=self.outbox.next_seq, outbox=len(self.outbox.pending()),
                                    server="up" if self.service.server_present else "down",
                                    map=f"{'merged' if self.map_frame.merged else 'own'} {x:.0f},{y:.0f}",
                                    refresh=False)
        except OutboxClosed:
            return
        finally:
            if bar is not None:
                bar.close()

    def _make_keyframe(self, frame, pose: np.ndarray, stop: threading.Event) -> bool:
        """Describe, store and announce one keyframe; False if this scan cannot be described
        (the next frame is then tried, so the robot's keyframe chain has no hole)."""
        seq = self.outbox.next_seq
        previous = self.last.odom_pose if self.last is not None else pose
        cov = self.config.odometry.covariance.covariance(np.linalg.inv(previous) @ pose)
        try:
            keyframe, dense = self.builder.build(self.config.robot, seq, frame.index, frame.stamp, frame.points,
                                                 pose, cov)
            data = protocol.encode(keyframe)
        except ValueError as exc:  # e.g. nothing left after the describer's crop; ProtocolError is one too
            self._skip(frame.index, f"cannot be described ({exc})")
            return False
        record = KeyframeRecord(seq, frame.index, frame.stamp, np.array(pose, np.float64))
        self.outbox.add(seq, data, dense, record, stopping=stop.is_set,
                        on_blocked=lambda blocked: self.service.set_state("blocked" if blocked else "running"))
        self.selector.mark(pose, frame.stamp)
        self.last = record
        self.map_frame.add_keyframe(seq, pose)
        self.service.notify()
        return True

    def _skip(self, index: int, why: str) -> None:
        self.skipped += 1
        if self.skipped <= 5:
            log.warning("robot %s: frame %d skipped: %s", self.config.robot, index, why)

    # ------------------------------------------------------------------------------------
    def map_pose(self) -> np.ndarray:
        """The robot's current pose (its last processed frame) in the shared map frame."""
        return self.map_frame.map_pose(self.odom_pose)

    def summary(self) -> dict:
        stats = self.outbox.stats()
        return {"robot": self.config.robot, "fleet": self.config.fleet, "source": str(self.spec),
                "describer": self.builder.name, "odometry": self.odometry.name,
                "keyframes": stats["next_seq"], "unacknowledged": stats["pending"],
                "keyframes_sent": self.service.keyframes_sent, "resends": self.service.schedule.resends(),
                "scans_served": self.service.counts["scans_served"], "skipped_frames": self.skipped,
                "rejected_messages": dict(self.service.rejected),
                "merged": self.map_frame.merged, "map_updates": self.map_frame.updates,
                "map_from_odom": self.map_frame.map_from_odom.tolist(), "map_pose": self.map_pose().tolist(),
                "keyframe_config": asdict(self.config.keyframes)}

    def _write_trajectory(self) -> None:
        if self.config.trajectory_out is None:
            return
        frames = self.frame_log.read()
        write_trajectory(self.config.trajectory_out, self.config.robot, frames, self.outbox.records(), self.summary())
