"""The map server's durable log: an MCAP file of everything it receives and publishes.

Writing (:class:`McapRecorder`)
    * Received samples, byte for byte as they arrived (raw msgpack), one channel per message
      kind and robot: ``/pinnet/<robot>/keyframe``, ``/pinnet/<robot>/scan`` (ScanReply),
      ``/pinnet/<robot>/status``. Channel metadata holds the fleet, robot, message kind and
      the key expression (``key`` = ``pinnet/<fleet>/<robot>/keyframe/{seq}``); the sample's
      exact key is that template with the body's seq, which the server has checked equals the
      seq in the key it arrived on. The MCAP ``sequence`` field holds the seq (mod 2**32).
    * Samples the server refused: ``/pinnet/rejected``, a msgpack envelope {key, reason,
      error, size, head} where head is at most ``rejected_head_bytes`` of the payload (an
      oversized or flooding sender must not be able to fill the disk).
    * The server's outputs, raw msgpack: ``/pinnet/map/update``, ``/pinnet/map/loops``,
      ``/pinnet/<robot>/ack``; its decision journal ``/server/journal`` and informational
      events ``/server/events`` (JSON with a JSON schema, readable in Foxglove's Raw
      Messages panel).
    * Foxglove views (protobuf ``foxglove.*`` schemas from foxglove-sdk) so the file opens
      meaningfully in Foxglove: keyframe clouds (PointCloud in the map frame), trajectories
      (PosesInFrame per robot), loop edges and trajectory lines (SceneUpdate), map-from-odom
      (FrameTransforms) and, at shutdown, the merged map cloud.

Durability: the file is chunked (small ``chunk_size``) and :meth:`McapRecorder.commit`
closes the open chunk and flushes it to the OS. A record handed to the OS survives a
``kill -9`` of the server, so a killed server loses only what it had not committed yet;
the server commits before it acknowledges a keyframe. fsync policy (``RecorderConfig.fsync``):
``"durable"`` (default) fsyncs on the commits that precede acknowledgements, so an Ack also
survives a power loss; ``"always"`` fsyncs every commit; ``"never"`` leaves it to the OS
(kill -9 safe, not power-loss safe). A killed writer leaves no summary section and possibly a
half-written last chunk: :class:`LogReader` reads such files.

Reading (:class:`LogReader`)
    Walks the records in file order (= the order the server wrote them) with its own record
    framing, so a truncated or corrupt tail ends the iteration instead of raising: every
    complete, CRC-valid chunk before it is recovered and the report says what was dropped.
"""

from __future__ import annotations

import io
import json
import os
import struct
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import msgpack
import numpy as np

__all__ = [
    "RecorderConfig",
    "McapRecorder",
    "LoggedMessage",
    "LogReadReport",
    "LogReader",
    "LogFormatError",
    "input_topic",
    "ack_topic",
    "REJECTED_TOPIC",
    "MAP_UPDATE_TOPIC",
    "MAP_LOOPS_TOPIC",
    "JOURNAL_TOPIC",
    "EVENTS_TOPIC",
    "MAP_CLOUD_TOPIC",
    "LOOP_SCENE_TOPIC",
    "TF_TOPIC",
    "keyframe_cloud_topic",
    "trajectory_topic",
    "read_json",
    "point_cloud",
    "poses_in_frame",
    "graph_scene",
    "frame_transforms",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"

# ---- topics ------------------------------------------------------------------------------

#: Short kind names used in topics, by protocol message kind.
INPUT_KINDS: Mapping[str, str] = {"Keyframe": "keyframe", "ScanReply": "scan", "RobotStatus": "status"}

REJECTED_TOPIC = "/pinnet/rejected"
MAP_UPDATE_TOPIC = "/pinnet/map/update"
MAP_LOOPS_TOPIC = "/pinnet/map/loops"
JOURNAL_TOPIC = "/server/journal"
EVENTS_TOPIC = "/server/events"
MAP_CLOUD_TOPIC = "/map/cloud"
LOOP_SCENE_TOPIC = "/map/graph"
TF_TOPIC = "/tf"


def input_topic(robot: str, kind: str) -> str:
    """Topic of received samples of protocol message `kind` from `robot`."""
    return f"/pinnet/{robot}/{INPUT_KINDS[kind]}"


def ack_topic(robot: str) -> str:
    return f"/pinnet/{robot}/ack"


def keyframe_cloud_topic(robot: str) -> str:
    return f"/map/{robot}/keyframes"


def trajectory_topic(robot: str) -> str:
    return f"/map/{robot}/trajectory"


_KEY_TEMPLATES: Mapping[str, str] = {
    "Keyframe": "pinnet/{fleet}/{robot}/keyframe/{{seq}}",
    "ScanReply": "pinnet/{fleet}/{robot}/scan/{{seq}}",
    "RobotStatus": "pinnet/{fleet}/{robot}/status",
}

# A permissive JSON schema: Foxglove needs one to show a json channel; the journal's own
# structure is documented in mapserver.server.
_JSON_SCHEMA = json.dumps({"type": "object", "additionalProperties": True}).encode()


# ---- writer ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecorderConfig:
    chunk_size: int = 256 * 1024             # bytes; commit() closes a chunk earlier anyway
    compression: Literal["none", "lz4", "zstd"] = "lz4"   # float payloads barely compress (APIS §7)
    fsync: Literal["durable", "always", "never"] = "durable"
    rejected_head_bytes: int = 4096          # of a refused payload kept in /pinnet/rejected
    views: bool = True                       # write the Foxglove view channels

    def __post_init__(self) -> None:
        if self.chunk_size < 1 or self.rejected_head_bytes < 0:
            raise ValueError("chunk_size must be >= 1 and rejected_head_bytes >= 0")
        if self.compression not in ("none", "lz4", "zstd"):
            raise ValueError(f"compression must be none, lz4 or zstd, got {self.compression!r}")
        if self.fsync not in ("durable", "always", "never"):
            raise ValueError(f"fsync must be durable, always or never, got {self.fsync!r}")


@dataclass(frozen=True)
class _ChannelSpec:
    topic: str
    message_encoding: str
    metadata: tuple[tuple[str, str], ...]
    schema: tuple[str, str, bytes] | None  # (name, encoding, data)


class McapRecorder:
    """Appends records to a new MCAP file; one writer thread at a time (guarded by a lock).

    ``path`` must not exist unless ``overwrite``; the parent folder is created.
    """

    def __init__(self, path: str | os.PathLike[str], config: RecorderConfig | None = None, *,
                 overwrite: bool = False, metadata: Mapping[str, str] | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        self.config = config or RecorderConfig()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115 (closed in close())
        compression = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
                       "zstd": CompressionType.ZSTD}[self.config.compression]
        self._writer = Writer(self._file, chunk_size=self.config.chunk_size, compression=compression)
        self._writer.start(profile="", library="pinnet-mapserver")
        if metadata:
            self._writer.add_metadata("pinnet", {str(k): str(v) for k, v in metadata.items()})
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._last_log_time = 0
        self._uncommitted = 0
        self.messages_written = 0
        self.closed = False

    # ---- low level -----------------------------------------------------------------------

    def _channel_id(self, spec: _ChannelSpec) -> int:
        channel_id = self._channels.get(spec.topic)
        if channel_id is not None:
            return channel_id
        schema_id = 0
        if spec.schema is not None:
            schema_id = self._schemas.get(spec.schema, 0)
            if not schema_id:
                name, encoding, data = spec.schema
                schema_id = self._writer.register_schema(name=name, encoding=encoding, data=data)
                self._schemas[spec.schema] = schema_id
        channel_id = self._writer.register_channel(topic=spec.topic, message_encoding=spec.message_encoding,
                                                   schema_id=schema_id, metadata=dict(spec.metadata))
        self._channels[spec.topic] = channel_id
        return channel_id

    def next_log_time(self, log_time: int | None = None) -> int:
        """Strictly increasing log times (ns since the epoch): file order = time order."""
        t = time.time_ns() if log_time is None else int(log_time)
        return max(t, self._last_log_time + 1)

    def write(self, topic: str, data: bytes, *, message_encoding: str = "msgpack",
              metadata: Mapping[str, str] | None = None, schema: tuple[str, str, bytes] | None = None,
              log_time: int | None = None, publish_time: int | None = None, sequence: int = 0) -> int:
        """Append one message; returns its log time. The channel is declared on first use
        (later calls' metadata/schema for the same topic are ignored)."""
        with self._lock:
            if self.closed:
                raise RuntimeError(f"{self.path}: recorder is closed")
            spec = _ChannelSpec(topic, message_encoding, tuple(sorted((metadata or {}).items())), schema)
            channel_id = self._channel_id(spec)
            t = self._last_log_time = self.next_log_time(log_time)
            self._writer.add_message(channel_id=channel_id, log_time=t, data=bytes(data),
                                     publish_time=t if publish_time is None else int(publish_time),
                                     sequence=int(sequence) % (2**32))
            self._uncommitted += 1
            self.messages_written += 1
            return t

    def commit(self, durable: bool = False) -> None:
        """Close the open chunk and hand it to the OS (survives kill -9); fsync per policy."""
        with self._lock:
            if self.closed:
                return
            if self._uncommitted:
                self._writer.flush()
                self._uncommitted = 0
            policy = self.config.fsync
            if policy == "always" or (durable and policy == "durable"):
                os.fsync(self._file.fileno())

    def close(self) -> None:
        """Write the summary (indexes, statistics) and close the file."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.finish()
            self._file.flush()
            if self.config.fsync != "never":
                os.fsync(self._file.fileno())
            self._file.close()

    def promote(self, final_path: str | os.PathLike[str]) -> None:
        """Atomically move the file being written to `final_path` (replacing it); writing
        continues into the same file. Used by --resume when the log is rewritten in place."""
        with self._lock:
            self._writer.flush()
            os.fsync(self._file.fileno())
            os.replace(self.path, final_path)
            self.path = Path(final_path)

    # ---- what the server records ---------------------------------------------------------

    def record_sample(self, fleet: str, robot: str, kind: str, data: bytes, *, seq: int = 0) -> int:
        """A received, validated sample (raw bytes) of `kind` from `robot`."""
        metadata = {"fleet": fleet, "robot": robot, "kind": kind, "direction": "in",
                    "key": _KEY_TEMPLATES[kind].format(fleet=fleet, robot=robot)}
        return self.write(input_topic(robot, kind), data, metadata=metadata, sequence=seq)

    def record_rejected(self, key: str, reason: str, error: str, data: bytes, size: int | None = None) -> int:
        """A refused sample: its key, reason, error text, size (of the whole payload, when
        only a head of it was kept) and at most rejected_head_bytes of it."""
        head = bytes(data[: self.config.rejected_head_bytes])
        envelope = msgpack.packb({"key": key[:300], "reason": reason, "error": error[:500],
                                  "size": len(data) if size is None else int(size), "head": head},
                                 use_bin_type=True)
        return self.write(REJECTED_TOPIC, envelope, metadata={"direction": "in", "kind": "Rejected"})

    def record_output(self, topic: str, kind: str, data: bytes, *, seq: int = 0) -> int:
        """A message the server published (raw msgpack as sent)."""
        return self.write(topic, data, metadata={"direction": "out", "kind": kind}, sequence=seq)

    def record_json(self, topic: str, obj: Mapping[str, Any], *, schema_name: str) -> int:
        data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        return self.write(topic, data, message_encoding="json", schema=(schema_name, "jsonschema", _JSON_SCHEMA))

    def record_view(self, topic: str, message: Any, *, log_time: int | None = None) -> int | None:
        """A foxglove-sdk message (PointCloud, SceneUpdate, ...), protobuf-encoded."""
        if not self.config.views:
            return None
        schema = type(message).get_schema()
        return self.write(topic, message.encode(), message_encoding="protobuf",
                          schema=(schema.name, schema.encoding, bytes(schema.data)), log_time=log_time)

    def copy(self, msg: LoggedMessage) -> int:
        """Re-write a message read from an earlier log, keeping its channel and times (log
        times stay exact as long as the earlier log's were increasing, which ours are)."""
        schema = None if msg.schema_name is None else (msg.schema_name, msg.schema_encoding, msg.schema_data)
        return self.write(msg.topic, msg.data, message_encoding=msg.message_encoding, metadata=msg.metadata,
                          schema=schema, log_time=msg.log_time, publish_time=msg.publish_time,
                          sequence=msg.sequence)


# ---- Foxglove views ----------------------------------------------------------------------


def _timestamp(log_time_ns: int):
    from foxglove.messages import Timestamp

    return Timestamp(sec=int(log_time_ns // 1_000_000_000), nsec=int(log_time_ns % 1_000_000_000))


def _quaternion(rotation: np.ndarray):
    from foxglove.messages import Quaternion
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat()
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def _pose(matrix: np.ndarray):
    from foxglove.messages import Pose, Vector3

    t = matrix[:3, 3]
    return Pose(position=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])), orientation=_quaternion(matrix[:3, :3]))


def point_cloud(points: np.ndarray, map_from_points: np.ndarray, log_time_ns: int, frame_id: str = "map"):
    """foxglove.PointCloud of (N, 3) points placed by `map_from_points` in `frame_id`."""
    from foxglove.messages import PackedElementField, PointCloud
    from foxglove.messages import PackedElementFieldNumericType as NumericType

    pts = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float32)
    fields = [PackedElementField(name=n, offset=4 * i, type=NumericType.Float32) for i, n in enumerate("xyz")]
    return PointCloud(timestamp=_timestamp(log_time_ns), frame_id=frame_id, pose=_pose(map_from_points),
                      point_stride=12, fields=fields, data=pts.tobytes())


def poses_in_frame(poses: np.ndarray, log_time_ns: int, frame_id: str = "map"):
    """foxglove.PosesInFrame of (M, 4, 4) map-from-keyframe poses."""
    from foxglove.messages import Pose, PosesInFrame, Quaternion, Vector3
    from scipy.spatial.transform import Rotation

    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    # one vectorised conversion: a fleet's trajectories hold tens of thousands of poses
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat().tolist() if len(poses) else []
    return PosesInFrame(timestamp=_timestamp(log_time_ns), frame_id=frame_id, poses=[
        Pose(position=Vector3(x=t[0], y=t[1], z=t[2]), orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
        for t, q in zip(poses[:, :3, 3].tolist(), quats)])


_ROBOT_COLOURS = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
                  (0.58, 0.40, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5)]


def graph_scene(trajectories: Mapping[str, np.ndarray], loop_edges: list[tuple[np.ndarray, np.ndarray, bool]],
                log_time_ns: int, frame_id: str = "map"):
    """foxglove.SceneUpdate: one line strip per robot trajectory (positions (M, 3)) and the
    loop edges as a line list (accepted green; intra = same colour rules, kept simple)."""
    from foxglove.messages import Color, LinePrimitive, LinePrimitiveLineType, Point3, SceneEntity, SceneUpdate

    def point(p: np.ndarray) -> Point3:
        return Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))

    stamp = _timestamp(log_time_ns)
    entities = []
    for i, (robot, positions) in enumerate(sorted(trajectories.items())):
        r, g, b = _ROBOT_COLOURS[i % len(_ROBOT_COLOURS)]
        line = LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=3.0, scale_invariant=True,
                             points=[point(p) for p in positions], color=Color(r=r, g=g, b=b, a=1.0))
        entities.append(SceneEntity(timestamp=stamp, frame_id=frame_id, id=f"trajectory/{robot}", lines=[line]))
    pts = [point(p) for a, b, _ in loop_edges for p in (a, b)]
    loops = LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=2.0, scale_invariant=True, points=pts,
                          color=Color(r=0.1, g=0.9, b=0.2, a=1.0))
    entities.append(SceneEntity(timestamp=stamp, frame_id=frame_id, id="loops", lines=[loops] if pts else []))
    return SceneUpdate(entities=entities)


def frame_transforms(map_from_odom: Mapping[str, np.ndarray], log_time_ns: int):
    """foxglove.FrameTransforms map -> <robot>/odom."""
    from foxglove.messages import FrameTransform, FrameTransforms, Vector3

    stamp = _timestamp(log_time_ns)
    out = []
    for robot, T in sorted(map_from_odom.items()):
        t = T[:3, 3]
        out.append(FrameTransform(timestamp=stamp, parent_frame_id="map", child_frame_id=f"{robot}/odom",
                                  translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                                  rotation=_quaternion(T[:3, :3])))
    return FrameTransforms(transforms=out)


# ---- reader ------------------------------------------------------------------------------


class LogFormatError(ValueError):
    """The file is not an MCAP file at all (bad magic): nothing could be recovered."""


@dataclass(frozen=True)
class LoggedMessage:
    topic: str
    message_encoding: str
    metadata: Mapping[str, str]
    schema_name: str | None
    schema_encoding: str
    schema_data: bytes
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass
class LogReadReport:
    path: str
    file_bytes: int = 0
    good_bytes: int = 0              # prefix of the file made of complete, valid records
    messages: int = 0
    complete: bool = False           # the footer was reached (the writer closed the file)
    truncated: bool = False          # the file ends inside a record
    corrupt_chunks: int = 0          # complete chunks that failed their CRC or did not parse (skipped)
    orphan_messages: int = 0         # messages of a channel never declared (skipped)
    error: str | None = None

    @property
    def dropped_bytes(self) -> int:
        return self.file_bytes - self.good_bytes

    def summary(self) -> str:
        state = "complete" if self.complete else ("truncated tail" if self.truncated else "no summary (killed writer)")
        text = f"{self.path}: {self.messages} messages, {state}"
        if self.dropped_bytes or self.corrupt_chunks:
            text += f"; dropped {self.dropped_bytes} bytes at the end, {self.corrupt_chunks} corrupt chunks"
        return text + (f" ({self.error})" if self.error else "")


_OPCODE_SCHEMA, _OPCODE_CHANNEL, _OPCODE_MESSAGE, _OPCODE_CHUNK, _OPCODE_FOOTER = 0x03, 0x04, 0x05, 0x06, 0x02


class LogReader:
    """Iterate the messages of an MCAP file in file order, tolerating a damaged tail.

        reader = LogReader("run.mcap")
        for msg in reader: ...
        print(reader.report.summary())

    Raises LogFormatError only when the file does not start with the MCAP magic.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.report = LogReadReport(str(self.path))

    def __iter__(self) -> Iterator[LoggedMessage]:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Chunk, Message, Schema
        from mcap.stream_reader import breakup_chunk

        report = self.report = LogReadReport(str(self.path))
        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        report.file_bytes = self.path.stat().st_size
        with open(self.path, "rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise LogFormatError(f"{self.path}: not an MCAP file (bad magic)")
            report.good_bytes = offset = len(MCAP_MAGIC)

            def handle(record: Any) -> LoggedMessage | None:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        report.orphan_messages += 1
                        return None
                    schema = schemas.get(channel.schema_id)
                    report.messages += 1
                    return LoggedMessage(
                        topic=channel.topic, message_encoding=channel.message_encoding,
                        metadata=dict(channel.metadata), schema_name=None if schema is None else schema.name,
                        schema_encoding="" if schema is None else schema.encoding,
                        schema_data=b"" if schema is None else bytes(schema.data), log_time=record.log_time,
                        publish_time=record.publish_time, sequence=record.sequence, data=bytes(record.data))
                return None

            while True:
                head = f.read(9)
                if not head:
                    return  # a clean end between records: the writer stopped (or was killed) there
                if len(head) < 9:
                    report.truncated = True
                    return
                opcode, length = struct.unpack("<BQ", head)
                if length > report.file_bytes - offset - 9:
                    report.truncated = True
                    return
                body = f.read(length)
                if len(body) < length:
                    report.truncated = True
                    return
                offset += 9 + length
                stream = ReadDataStream(io.BytesIO(body))
                try:
                    if opcode == _OPCODE_CHUNK:
                        records = breakup_chunk(Chunk.read(stream), validate_crc=True)
                    elif opcode == _OPCODE_SCHEMA:
                        records = [Schema.read(stream)]
                    elif opcode == _OPCODE_CHANNEL:
                        records = [Channel.read(stream)]
                    elif opcode == _OPCODE_MESSAGE:
                        records = [Message.read(stream, length)]
                    else:
                        records = []
                except Exception as exc:  # a complete record whose content is damaged
                    report.corrupt_chunks += 1
                    report.error = f"record at byte {offset - 9 - length}: {type(exc).__name__}: {exc}"[:300]
                    report.good_bytes = offset
                    continue
                report.good_bytes = offset
                for record in records:
                    out = handle(record)
                    if out is not None:
                        yield out
                if opcode == _OPCODE_FOOTER:
                    report.complete = f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
                    report.good_bytes += len(MCAP_MAGIC) if report.complete else 0
                    return


def read_json(msg: LoggedMessage) -> dict[str, Any]:
    """The object of a JSON-encoded logged message."""
    obj = json.loads(msg.data)
    if not isinstance(obj, dict):
        raise ValueError(f"{msg.topic}: expected a JSON object")
    return obj

