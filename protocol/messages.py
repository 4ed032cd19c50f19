"""The message types: frozen dataclasses that validate themselves.

Every constructor checks all rules (types, shapes, limits, finiteness, rigid transforms,
PSD matrices), so an invalid message never exists in a well-behaved program; scalar fields
are normalised to plain int / float / bool / str, per-robot mappings to read-only mappings
sorted by robot. Arrays are kept as given (no copy). Because a caller can still write into
an array after construction, ``encode`` re-runs ``validate()``.

Arrays must already have the listed dtype: nothing is cast silently, since a float64
keypoint array or a float32 pose is usually a bug upstream worth hearing about.

Equality is identity (``eq=False``): element-wise array comparison has no single truth
value. Compare fields with numpy instead.

Each field's ``metadata["wire"]`` tells the codec how the field travels.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar, Final, TypeVar

import numpy as np
from numpy.typing import NDArray

from . import limits
from .ids import check_robot_id
from .validation import (
    check_array,
    check_bool,
    check_covariance,
    check_finite,
    check_float,
    check_int,
    check_token,
    check_transform,
    check_transforms,
    check_unit_rows,
    fail,
)
from .version import SCHEMA_VERSION

__all__ = [
    "DESCRIPTOR_DTYPES",
    "KEYPOINT_DTYPES",
    "MESSAGE_TYPES",
    "SCORE_DTYPES",
    "AcceptedLoop",
    "Ack",
    "Keyframe",
    "KeyframePoses",
    "MapUpdate",
    "Message",
    "RobotStatus",
    "ScanReply",
    "LocalizeRequest",
    "ScanRequest",
    "Wire",
]

#: Local-descriptor dtypes a Keyframe may carry; int8 needs Keyframe.descriptor_scale, uint8
#: rows are codes of the codec named by Keyframe.descriptor_codec (since schema version 2).
DESCRIPTOR_DTYPES: Final[tuple[str, ...]] = ("float32", "float16", "int8", "uint8")
#: Keypoint dtypes; int16 needs Keyframe.keypoint_quant (since schema version 2).
KEYPOINT_DTYPES: Final[tuple[str, ...]] = ("float32", "int16")
#: Saliency-score dtypes; uint8 needs Keyframe.score_quant (since schema version 2).
SCORE_DTYPES: Final[tuple[str, ...]] = ("float32", "uint8")


class Wire(enum.Enum):
    """How a field is represented in msgpack (read by the codec)."""

    STR = "str"
    INT = "int"
    FLOAT = "float"
    ARRAY = "array"
    ROBOT_ARRAYS = "robot->array"
    ROBOT_POSES = "robot->{seqs, poses}"
    ROBOT_BOOLS = "robot->bool"


def _brief(value: object) -> str:
    """Arrays as dtype + shape: a log line must not print 8192 descriptors."""
    if isinstance(value, np.ndarray):
        return f"<{value.dtype.name} {tuple(value.shape)}>"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k!r}: {_brief(v)}" for k, v in value.items()) + "}"
    return repr(value)


def _summary(obj: Any) -> str:
    inner = ", ".join(f"{f.name}={_brief(getattr(obj, f.name))}" for f in dataclasses.fields(obj))
    return f"{type(obj).__name__}({inner})"


def _wire(kind: Wire) -> dict[str, Wire]:
    return {"wire": kind}


def _optional(kind: Wire, since: int = 1) -> Any:
    """An optional field; ``since``: the schema version that introduced it (see ``wire_version``)."""
    return field(default=None, metadata={"wire": kind, "since": since})


class Message:
    """Base of every top-level message. ``kind`` is the class name and is what travels in
    the "kind" field; ``schema_version`` is what travels in "v"."""

    kind: ClassVar[str] = "Message"
    schema_version: ClassVar[int] = SCHEMA_VERSION

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.kind = cls.__name__

    def __post_init__(self) -> None:
        for name, value in self._checked().items():
            object.__setattr__(self, name, value)  # frozen: normalise once, here

    def validate(self) -> None:
        """Raise ProtocolError if any rule is broken (e.g. an array was edited in place)."""
        self._checked()

    @property
    def wire_version(self) -> int:
        """The oldest schema version that can carry this message: the newest ``since`` among
        the fields it sets. Encoding writes it, so a message without the newer fields stays
        readable by builds that predate them (rolling upgrades of a fleet)."""
        return max(
            (f.metadata.get("since", 1) for f in dataclasses.fields(self)  # type: ignore[arg-type]
             if getattr(self, f.name) is not None),
            default=1,
        )

    def __repr__(self) -> str:
        return _summary(self)

    def _checked(self) -> dict[str, Any]:
        """Check every field; return the normalised scalar / mapping fields."""
        raise NotImplementedError


# ---- Keyframe ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, repr=False)
class Keyframe(Message):
    """One keyframe of one robot, as published on ``pinnet/<fleet>/<robot>/keyframe/<seq>``.

    odom_pose maps keyframe coordinates into the robot's odometry frame; odom_cov is its
    6x6 covariance in gtsam's tangent order [rotation, translation]. Row i of keypoints,
    descriptors, scores (and normals) belong to the same keypoint.

    Compact form (schema version 2), for radio links: int16 keypoints with ``keypoint_quant``
    (per-axis offset and step), uint8 scores with ``score_quant`` (offset, step), and uint8
    descriptor *codes* (bytes per keypoint) of a fitted codec named by ``descriptor_codec``
    (e.g. a product quantiser shipped beside the network weights). The protocol checks the
    shapes and the naming; only a receiver that holds the named codec can read the codes,
    and :meth:`float_descriptors` refuses them.
    """

    robot: str = field(metadata=_wire(Wire.STR))
    seq: int = field(metadata=_wire(Wire.INT))  #: per-robot keyframe counter, >= 0
    stamp: float = field(metadata=_wire(Wire.FLOAT))  #: seconds, >= 0
    frame_index: int = field(metadata=_wire(Wire.INT))  #: index of the source scan
    odom_pose: NDArray[np.float64] = field(metadata=_wire(Wire.ARRAY))  #: (4, 4)
    odom_cov: NDArray[np.float64] = field(metadata=_wire(Wire.ARRAY))  #: (6, 6)
    keypoints: NDArray[Any] = field(metadata=_wire(Wire.ARRAY))  #: (K, 3), KEYPOINT_DTYPES
    descriptors: NDArray[Any] = field(metadata=_wire(Wire.ARRAY))  #: (K, D), DESCRIPTOR_DTYPES
    scores: NDArray[Any] = field(metadata=_wire(Wire.ARRAY))  #: (K,) saliency, SCORE_DTYPES
    normals: NDArray[np.float32] | None = _optional(Wire.ARRAY)  #: (K, 3) unit vectors
    global_key: NDArray[np.float32] | None = _optional(Wire.ARRAY)  #: (G,) retrieval key
    #: int8 descriptors mean descriptors * descriptor_scale; required for int8, else None.
    descriptor_scale: float | None = _optional(Wire.FLOAT)
    #: uint8 descriptors are codes of this codec (its id, a token); required for uint8, else None.
    descriptor_codec: str | None = _optional(Wire.STR, since=2)
    #: int16 keypoints mean offset + keypoints * step, as [offset x, y, z, step x, y, z] (6,).
    keypoint_quant: NDArray[np.float32] | None = _optional(Wire.ARRAY, since=2)
    #: uint8 scores mean offset + scores * step, as [offset, step] (2,).
    score_quant: NDArray[np.float32] | None = _optional(Wire.ARRAY, since=2)

    @property
    def num_keypoints(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def coded(self) -> bool:
        """Whether the descriptors are codes of ``descriptor_codec`` rather than values."""
        return self.descriptors.dtype == np.uint8

    def float_keypoints(self) -> NDArray[np.float32]:
        """Keypoints as float32, de-quantised when they travel as int16."""
        if self.keypoints.dtype == np.int16:
            assert self.keypoint_quant is not None  # guaranteed by validation
            q = self.keypoint_quant.astype(np.float32)
            out: NDArray[np.float32] = self.keypoints.astype(np.float32) * q[3:6] + q[:3]
            return out
        return self.keypoints.astype(np.float32, copy=False)

    def float_scores(self) -> NDArray[np.float32]:
        """Saliency scores as float32, de-quantised when they travel as uint8."""
        if self.scores.dtype == np.uint8:
            assert self.score_quant is not None  # guaranteed by validation
            q = self.score_quant.astype(np.float32)
            out: NDArray[np.float32] = self.scores.astype(np.float32) * q[1] + q[0]
            return out
        return self.scores.astype(np.float32, copy=False)

    @property
    def descriptor_dim(self) -> int:
        """D of descriptor values; for codes (``coded``) the dimension is the codec's, so this
        raises rather than return the code width."""
        if self.coded:
            raise ValueError(f"Keyframe descriptors are codes of codec {self.descriptor_codec!r}: their "
                             "dimension is the codec's")
        return int(self.descriptors.shape[1])

    def float_descriptors(self) -> NDArray[np.float32]:
        """Descriptors as float32, de-quantised when they travel as int8. Codes (uint8) need
        their codec, which this package does not hold: ValueError."""
        if self.coded:
            raise ValueError(f"Keyframe descriptors are codes of codec {self.descriptor_codec!r}; "
                             "decode them with that codec")
        if self.descriptors.dtype == np.int8:
            assert self.descriptor_scale is not None  # guaranteed by validation
            scaled: NDArray[np.float32] = self.descriptors.astype(np.float32) * np.float32(
                self.descriptor_scale
            )
            return scaled
        return self.descriptors.astype(np.float32, copy=False)

    def _checked(self) -> dict[str, Any]:
        w = self.kind
        out: dict[str, Any] = {
            "robot": check_robot_id(self.robot, f"{w}.robot"),
            "seq": check_int(self.seq, f"{w}.seq"),
            "stamp": check_float(self.stamp, f"{w}.stamp", lo=0.0),
            "frame_index": check_int(self.frame_index, f"{w}.frame_index"),
        }
        pose = check_array(self.odom_pose, f"{w}.odom_pose", dtypes=("float64",), shape=(4, 4))
        check_transform(pose, f"{w}.odom_pose")
        cov = check_array(self.odom_cov, f"{w}.odom_cov", dtypes=("float64",), shape=(6, 6))
        check_covariance(cov, f"{w}.odom_cov")

        keypoints = check_array(self.keypoints, f"{w}.keypoints", dtypes=KEYPOINT_DTYPES, shape=("K", 3))
        k = keypoints.shape[0]
        if k > limits.MAX_KEYPOINTS:
            fail(f"{w}.keypoints", f"{k} keypoints, at most MAX_KEYPOINTS={limits.MAX_KEYPOINTS}")
        check_finite(keypoints, f"{w}.keypoints")
        _check_quant(self.keypoint_quant, keypoints.dtype == np.int16, 6, "int16 keypoints",
                     f"{w}.keypoint_quant", steps=slice(3, 6), code_range=32768)

        descriptors = check_array(
            self.descriptors, f"{w}.descriptors", dtypes=DESCRIPTOR_DTYPES, shape=("K", "D")
        )
        _check_rows(descriptors, k, f"{w}.descriptors")
        d = descriptors.shape[1]
        if not 1 <= d <= limits.MAX_DESCRIPTOR_DIM:
            fail(
                f"{w}.descriptors",
                f"dimension D={d} is outside 1..MAX_DESCRIPTOR_DIM={limits.MAX_DESCRIPTOR_DIM}",
            )
        check_finite(descriptors, f"{w}.descriptors")
        if descriptors.dtype == np.int8:
            if self.descriptor_scale is None:
                fail(f"{w}.descriptor_scale", "required for int8 descriptors")
            out["descriptor_scale"] = check_float(
                self.descriptor_scale, f"{w}.descriptor_scale", positive=True
            )
        elif self.descriptor_scale is not None:
            fail(
                f"{w}.descriptor_scale",
                f"must be None for {descriptors.dtype.name} descriptors (only int8 is scaled)",
            )
        if descriptors.dtype == np.uint8:
            if self.descriptor_codec is None:
                fail(f"{w}.descriptor_codec", "required for uint8 descriptors (they are codes)")
            out["descriptor_codec"] = check_token(
                self.descriptor_codec, f"{w}.descriptor_codec", max_len=limits.MAX_ID_LEN
            )
        elif self.descriptor_codec is not None:
            fail(
                f"{w}.descriptor_codec",
                f"must be None for {descriptors.dtype.name} descriptors (only uint8 codes name a codec)",
            )

        scores = check_array(self.scores, f"{w}.scores", dtypes=SCORE_DTYPES, shape=("K",))
        _check_rows(scores, k, f"{w}.scores")
        check_finite(scores, f"{w}.scores")
        _check_quant(self.score_quant, scores.dtype == np.uint8, 2, "uint8 scores", f"{w}.score_quant",
                     steps=slice(1, 2), code_range=255)

        if self.normals is not None:
            normals = check_array(self.normals, f"{w}.normals", dtypes=("float32",), shape=("K", 3))
            _check_rows(normals, k, f"{w}.normals")
            check_finite(normals, f"{w}.normals")
            check_unit_rows(normals, f"{w}.normals", tol=limits.NORMAL_NORM_TOL)

        if self.global_key is not None:
            key = check_array(self.global_key, f"{w}.global_key", dtypes=("float32",), shape=("G",))
            g = key.shape[0]
            if not 1 <= g <= limits.MAX_GLOBAL_KEY_DIM:
                fail(
                    f"{w}.global_key",
                    f"length G={g} is outside 1..MAX_GLOBAL_KEY_DIM={limits.MAX_GLOBAL_KEY_DIM}",
                )
            check_finite(key, f"{w}.global_key")
        return out


def _check_quant(quant: object, needed: bool, length: int, what: str, where: str, *, steps: slice,
                 code_range: int) -> None:
    """The [offsets..., steps...] of an integer-coded field: required exactly when the field
    is integer-coded; finite, with positive steps."""
    if not needed:
        if quant is not None:
            fail(where, f"must be None unless the field travels as {what}")
        return
    if quant is None:
        fail(where, f"required for {what}")
    q = check_array(quant, where, dtypes=("float32",), shape=(length,))
    check_finite(q, where)
    if not bool(np.all(q[steps] > 0)):
        fail(where, "steps must be > 0")
    # Every integer code must de-quantise to a finite float32 (a huge step would make inf).
    offsets = np.delete(q, np.arange(length)[steps]).astype(np.float64)
    reach = np.abs(offsets) + np.float64(code_range) * q[steps].astype(np.float64)
    if not bool(np.all(reach < np.finfo(np.float32).max)):
        fail(where, "offset + code range x step overflows float32")


def _check_rows(array: np.ndarray, k: int, where: str) -> None:
    if array.shape[0] != k:
        fail(where, f"has {array.shape[0]} rows but keypoints has K={k} (they must agree)")


# ---- dense scans -------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, repr=False)
class ScanRequest(Message):
    """The server asks a robot for the dense scan of one of its keyframes."""

    robot: str = field(metadata=_wire(Wire.STR))
    seq: int = field(metadata=_wire(Wire.INT))

    def _checked(self) -> dict[str, Any]:
        return {
            "robot": check_robot_id(self.robot, f"{self.kind}.robot"),
            "seq": check_int(self.seq, f"{self.kind}.seq"),
        }


@dataclass(frozen=True, eq=False, repr=False)
class ScanReply(Message):
    """The dense voxelised scan of keyframe (robot, seq), in keyframe coordinates."""

    robot: str = field(metadata=_wire(Wire.STR))
    seq: int = field(metadata=_wire(Wire.INT))
    points: NDArray[np.float32] = field(metadata=_wire(Wire.ARRAY))  #: (N, 3)
    voxel_size: float = field(metadata=_wire(Wire.FLOAT))  #: metres, > 0

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def _checked(self) -> dict[str, Any]:
        w = self.kind
        out = {
            "robot": check_robot_id(self.robot, f"{w}.robot"),
            "seq": check_int(self.seq, f"{w}.seq"),
            "voxel_size": check_float(self.voxel_size, f"{w}.voxel_size", positive=True),
        }
        points = check_array(self.points, f"{w}.points", dtypes=("float32",), shape=("N", 3))
        if points.shape[0] > limits.MAX_SCAN_POINTS:
            fail(f"{w}.points", f"{points.shape[0]} points, at most MAX_SCAN_POINTS={limits.MAX_SCAN_POINTS}")
        check_finite(points, f"{w}.points")
        return out


@dataclass(frozen=True, eq=False, repr=False)
class LocalizeRequest(Message):
    """A single keyframe to localise in the server's prior map (a ``get`` on
    ``pinnet/<fleet>/map/localize`` carries it): its dense scan, in the keyframe's own
    (lidar) frame, as a ScanReply would carry it. The reply is JSON (see the server)."""

    points: NDArray[np.float32] = field(metadata=_wire(Wire.ARRAY))  #: (N, 3)
    voxel_size: float = field(metadata=_wire(Wire.FLOAT))  #: metres, > 0 (how it was downsampled)

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def _checked(self) -> dict[str, Any]:
        w = self.kind
        out = {"voxel_size": check_float(self.voxel_size, f"{w}.voxel_size", positive=True)}
        points = check_array(self.points, f"{w}.points", dtypes=("float32",), shape=("N", 3))
        if points.shape[0] > limits.MAX_SCAN_POINTS:
            fail(f"{w}.points", f"{points.shape[0]} points, at most MAX_SCAN_POINTS={limits.MAX_SCAN_POINTS}")
        check_finite(points, f"{w}.points")
        return out


# ---- map ---------------------------------------------------------------------------------


def check_keyframe_poses(seqs: object, poses: object, where: str) -> None:
    """seqs (M,) int64 strictly increasing and >= 0; poses (M, 4, 4) float64 rigid."""
    seqs = check_array(seqs, f"{where}.seqs", dtypes=("int64",), shape=("M",))
    poses = check_array(poses, f"{where}.poses", dtypes=("float64",), shape=("M", 4, 4))
    m = seqs.shape[0]
    if m > limits.MAX_TRAJECTORY_POSES:
        fail(f"{where}.seqs", f"{m} poses, at most MAX_TRAJECTORY_POSES={limits.MAX_TRAJECTORY_POSES}")
    if poses.shape[0] != m:
        fail(f"{where}.poses", f"has {poses.shape[0]} poses but seqs has M={m} (they must agree)")
    if m and int(seqs.min()) < 0:
        fail(f"{where}.seqs", f"seqs must be >= 0, got {int(seqs.min())}")
    if m > 1 and not bool(np.all(np.diff(seqs) > 0)):
        i = int(np.argmax(np.diff(seqs) <= 0)) + 1
        fail(
            f"{where}.seqs[{i}]",
            f"seqs must be strictly increasing, got {int(seqs[i - 1])} then {int(seqs[i])}",
        )
    check_transforms(poses, f"{where}.poses")


@dataclass(frozen=True, eq=False, repr=False)
class KeyframePoses:
    """Optimised map-frame poses of some keyframes of one robot (part of MapUpdate)."""

    seqs: NDArray[np.int64]  #: (M,), strictly increasing
    poses: NDArray[np.float64]  #: (M, 4, 4), map-from-keyframe

    def __post_init__(self) -> None:
        check_keyframe_poses(self.seqs, self.poses, "KeyframePoses")

    def __len__(self) -> int:
        return int(self.seqs.shape[0])

    def __repr__(self) -> str:
        return _summary(self)

    @classmethod
    def _unchecked(cls, seqs: np.ndarray, poses: np.ndarray) -> KeyframePoses:
        """For the decoder only: MapUpdate validates these right after, with a precise path."""
        obj = object.__new__(cls)
        object.__setattr__(obj, "seqs", seqs)
        object.__setattr__(obj, "poses", poses)
        return obj


_V = TypeVar("_V")


def _check_robot_map(value: object, where: str, check_value: Callable[[object, str], _V]) -> Mapping[str, _V]:
    """A mapping robot id -> value, returned read-only and sorted by robot id."""
    if not isinstance(value, Mapping):
        fail(where, f"expected a mapping robot -> value, got {type(value).__name__}")
    if len(value) > limits.MAX_ROBOTS:
        fail(where, f"{len(value)} robots, at most MAX_ROBOTS={limits.MAX_ROBOTS}")
    out: dict[str, _V] = {}
    for robot, item in value.items():
        check_robot_id(robot, f"{where} key")
        out[robot] = check_value(item, f"{where}[{robot}]")
    return MappingProxyType(dict(sorted(out.items())))


def _checked_map_from_odom(value: object, where: str) -> np.ndarray:
    pose = check_array(value, where, dtypes=("float64",), shape=(4, 4))
    check_transform(pose, where)
    return pose


def _checked_keyframe_poses(value: object, where: str) -> KeyframePoses:
    if not isinstance(value, KeyframePoses):
        fail(where, f"expected KeyframePoses, got {type(value).__name__}")
    check_keyframe_poses(value.seqs, value.poses, where)
    return value


@dataclass(frozen=True, eq=False, repr=False)
class MapUpdate(Message):
    """The server's current estimate, on ``pinnet/<fleet>/map/update``.

    map_from_odom and merged name every robot the server knows; keyframe_poses may name
    only some of them (those whose poses changed), so large maps stay under the size limit.
    merged[r] is True once robot r is tied into the common map frame by a loop.
    """

    stamp: float = field(metadata=_wire(Wire.FLOAT))
    map_from_odom: Mapping[str, NDArray[np.float64]] = field(metadata=_wire(Wire.ROBOT_ARRAYS))
    keyframe_poses: Mapping[str, KeyframePoses] = field(metadata=_wire(Wire.ROBOT_POSES))
    merged: Mapping[str, bool] = field(metadata=_wire(Wire.ROBOT_BOOLS))

    @property
    def robots(self) -> tuple[str, ...]:
        return tuple(self.map_from_odom)

    def _checked(self) -> dict[str, Any]:
        w = self.kind
        out: dict[str, Any] = {
            "stamp": check_float(self.stamp, f"{w}.stamp", lo=0.0),
            "map_from_odom": _check_robot_map(
                self.map_from_odom, f"{w}.map_from_odom", _checked_map_from_odom
            ),
            "keyframe_poses": _check_robot_map(
                self.keyframe_poses, f"{w}.keyframe_poses", _checked_keyframe_poses
            ),
            "merged": _check_robot_map(self.merged, f"{w}.merged", check_bool),
        }
        known = set(out["map_from_odom"])
        if set(out["merged"]) != known:
            missing = sorted(known - set(out["merged"]))
            extra = sorted(set(out["merged"]) - known)
            fail(f"{w}.merged", f"robots must equal map_from_odom's (missing {missing}, extra {extra})")
        unknown = sorted(set(out["keyframe_poses"]) - known)
        if unknown:
            fail(f"{w}.keyframe_poses", f"robots {unknown} are not in map_from_odom")
        return out


@dataclass(frozen=True, eq=False, repr=False)
class AcceptedLoop(Message):
    """A verified loop closure, on ``pinnet/<fleet>/map/loops``: T maps keyframe b's
    coordinates into keyframe a's (a-from-b); information is its 6x6 information matrix in
    gtsam order [rotation, translation]."""

    robot_a: str = field(metadata=_wire(Wire.STR))
    seq_a: int = field(metadata=_wire(Wire.INT))
    robot_b: str = field(metadata=_wire(Wire.STR))
    seq_b: int = field(metadata=_wire(Wire.INT))
    T: NDArray[np.float64] = field(metadata=_wire(Wire.ARRAY))  #: (4, 4) a-from-b
    inlier_ratio: float = field(metadata=_wire(Wire.FLOAT))  #: in [0, 1]
    gicp_error: float = field(metadata=_wire(Wire.FLOAT))  #: >= 0
    information: NDArray[np.float64] = field(metadata=_wire(Wire.ARRAY))  #: (6, 6)

    def _checked(self) -> dict[str, Any]:
        w = self.kind
        out = {
            "robot_a": check_robot_id(self.robot_a, f"{w}.robot_a"),
            "seq_a": check_int(self.seq_a, f"{w}.seq_a"),
            "robot_b": check_robot_id(self.robot_b, f"{w}.robot_b"),
            "seq_b": check_int(self.seq_b, f"{w}.seq_b"),
            "inlier_ratio": check_float(self.inlier_ratio, f"{w}.inlier_ratio", lo=0.0, hi=1.0),
            "gicp_error": check_float(self.gicp_error, f"{w}.gicp_error", lo=0.0),
        }
        if (out["robot_a"], out["seq_a"]) == (out["robot_b"], out["seq_b"]):
            fail(w, f"a loop must join two different keyframes, got ({out['robot_a']}, {out['seq_a']}) twice")
        transform = check_array(self.T, f"{w}.T", dtypes=("float64",), shape=(4, 4))
        check_transform(transform, f"{w}.T")
        info = check_array(self.information, f"{w}.information", dtypes=("float64",), shape=(6, 6))
        check_covariance(info, f"{w}.information")
        return out


# ---- robot bookkeeping -------------------------------------------------------------------


@dataclass(frozen=True, eq=False, repr=False)
class RobotStatus(Message):
    """A robot's heartbeat, on ``pinnet/<fleet>/<robot>/status``. state is a short token
    such as "running" or "draining" ([A-Za-z0-9_.:-], at most MAX_STATE_LEN)."""

    robot: str = field(metadata=_wire(Wire.STR))
    stamp: float = field(metadata=_wire(Wire.FLOAT))
    keyframes_sent: int = field(metadata=_wire(Wire.INT))
    outbox_len: int = field(metadata=_wire(Wire.INT))  #: keyframes not yet acknowledged
    state: str = field(metadata=_wire(Wire.STR))

    def _checked(self) -> dict[str, Any]:
        w = self.kind
        return {
            "robot": check_robot_id(self.robot, f"{w}.robot"),
            "stamp": check_float(self.stamp, f"{w}.stamp", lo=0.0),
            "keyframes_sent": check_int(self.keyframes_sent, f"{w}.keyframes_sent"),
            "outbox_len": check_int(self.outbox_len, f"{w}.outbox_len"),
            "state": check_token(self.state, f"{w}.state", max_len=limits.MAX_STATE_LEN),
        }


@dataclass(frozen=True, eq=False, repr=False)
class Ack(Message):
    """The server has durably logged keyframe (robot, seq); on ``pinnet/<fleet>/<robot>/ack``."""

    robot: str = field(metadata=_wire(Wire.STR))
    seq: int = field(metadata=_wire(Wire.INT))

    def _checked(self) -> dict[str, Any]:
        return {
            "robot": check_robot_id(self.robot, f"{self.kind}.robot"),
            "seq": check_int(self.seq, f"{self.kind}.seq"),
        }


#: Every top-level message type by its wire "kind".
MESSAGE_TYPES: Final[Mapping[str, type[Message]]] = MappingProxyType(
    {cls.kind: cls for cls in (Keyframe, ScanRequest, ScanReply, MapUpdate, AcceptedLoop, RobotStatus, Ack,
                               LocalizeRequest)}
)

# The envelope keys must never be shadowed by a field.
assert all(
    {"v", "kind"}.isdisjoint(f.name for f in dataclasses.fields(cls))  # type: ignore[arg-type]
    for cls in MESSAGE_TYPES.values()
)
