"""On-robot description: the describer (pinnet | fpfh), and the Keyframe + dense scan built
from one scan.

Both describers see the raw scan; the dense scan that the map server may ask for is the
same scan after the describer's own range crop, voxelised at GicpConfig().voxel (0.4 m,
what the server's GICP uses) with small-gicp's voxel grid, float32 in the lidar frame.
Keypoints are capped by saliency (`max_keypoints`: 1000 for fpfh, 384 for pinnet by
default). Wire form (`descriptor_dtype`): "auto" (the default) sends compact keyframes for
pinnet when the wire codec was fitted for the weights in use, float16 descriptors otherwise;
"float16", "float32" and "compact" force one.

Compact keyframes (pinnet only): the shared wire codec (``pinnet fit-codec``, shipped beside
the weights) caps the keypoints at its own 384 and sends int16 keypoints, uint8 scores and
33-byte descriptor codes (OPQ + PQ 32 x 8 + an error byte) named by the codec's id, without
normals: ~15 KB per keyframe instead of ~190 KB. The map server must hold the same codec.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pinnet.datasets.returns import real_returns
from protocol import Keyframe

__all__ = ["DEFAULT_MAX_KEYPOINTS", "DESCRIBERS", "DescriberConfig", "DescriberError", "KeyframeBuilder",
           "compact_keyframe", "dense_scan"]

log = logging.getLogger(__name__)

DESCRIBERS = ("pinnet", "fpfh")
WIRE_FORMS = ("auto", "float16", "float32", "compact")
DEFAULT_MAX_KEYPOINTS = {"fpfh": 1000, "pinnet": 384}


class DescriberError(ValueError):
    """The describer cannot be made (unknown name, no PinNet weights, bad weights file)."""


@dataclass(frozen=True)
class DescriberConfig:
    # FPFH like the map server's default: the fleet's loop closing and verification were
    # measured with it; PinNet is one flag on both sides (--describer pinnet).
    name: str = "fpfh"
    max_keypoints: int | None = None     # None: DEFAULT_MAX_KEYPOINTS[name]
    #: "auto": compact for pinnet when the wire codec was fitted for the weights in use, else
    #: float16; or "float16", "float32", "compact" (pinnet: the wire codec's codes).
    descriptor_dtype: str = "auto"
    weights: Path | None = None          # pinnet only; None: PINNET_WEIGHTS or the packaged file
    codec: Path | None = None            # compact only; None: PINNET_CODEC or the packaged file
    dense_voxel: float | None = None     # None: pinnet.registration.GicpConfig().voxel

    def keypoint_cap(self) -> int:
        return self.max_keypoints if self.max_keypoints is not None else DEFAULT_MAX_KEYPOINTS[self.name]


def _crop(points: np.ndarray, max_range: float | None, min_range: float) -> np.ndarray:
    xyz = np.asarray(points)[:, :3]
    r2 = np.einsum("ij,ij->i", xyz, xyz)
    keep = real_returns(xyz) & (r2 >= min_range * min_range)
    if max_range is not None:
        keep &= r2 <= max_range * max_range
    return xyz[keep]


def dense_scan(points: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) float32 voxel-grid centroids of (N, 3|4) points (small-gicp, one thread)."""
    import small_gicp

    xyz = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    if len(xyz) == 0:
        return np.zeros((0, 3), np.float32)
    cloud = small_gicp.voxelgrid_sampling(xyz, float(voxel), num_threads=1)
    return np.ascontiguousarray(cloud.points()[:, :3], dtype=np.float32)


class KeyframeBuilder:
    """Describe a scan and package it as a protocol Keyframe plus its dense scan."""

    def __init__(self, config: DescriberConfig = DescriberConfig()) -> None:
        if config.name not in DESCRIBERS:
            raise DescriberError(f"unknown describer {config.name!r}; choose {' or '.join(DESCRIBERS)}")
        if config.descriptor_dtype not in WIRE_FORMS:
            raise DescriberError(f"descriptor dtype must be one of {', '.join(WIRE_FORMS)}, got "
                                 f"{config.descriptor_dtype!r}")
        self.codec, self.codec_id = None, None
        if config.descriptor_dtype == "auto":
            config = replace(config, descriptor_dtype=_auto_wire(config))
        self.config = config
        if config.descriptor_dtype == "compact":
            self.codec, self.codec_id = _load_codec(config)
            cap = self.codec.config.max_keypoints
            if cap is not None and config.keypoint_cap() > cap:
                log.warning("--max-keypoints %d: compact keyframes carry at most the codec's %d",
                            config.keypoint_cap(), cap)
        if config.name == "fpfh":
            from pinnet.describers.fpfh import FPFHDescriber

            self.describer = FPFHDescriber()
            self.max_range, self.min_range = self.describer.config.max_range, self.describer.config.min_range
        else:
            self.describer = _load_pinnet(config.weights)
            self.max_range, self.min_range = self.describer.cfg.crop_radius, self.describer.cfg.min_range
        if config.dense_voxel is None:
            from pinnet.registration.gicp import GicpConfig

            self.dense_voxel = GicpConfig().voxel
        else:
            self.dense_voxel = float(config.dense_voxel)

    @property
    def name(self) -> str:
        return self.config.name

    def build(self, robot: str, seq: int, frame_index: int, stamp: float, points: np.ndarray,
              odom_pose: np.ndarray, odom_cov: np.ndarray) -> tuple[Keyframe, np.ndarray]:
        desc = self.describer.describe(points).top(self.config.keypoint_cap())
        dense = dense_scan(_crop(points, self.max_range, self.min_range), self.dense_voxel)
        if self.codec is not None:
            return self._compact(robot, seq, frame_index, stamp, desc, odom_pose, odom_cov), dense
        normals = None
        if desc.normals is not None and len(desc):
            n = np.asarray(desc.normals, np.float64)
            n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            normals = n.astype(np.float32)
        keyframe = Keyframe(
            robot=robot, seq=int(seq), stamp=float(stamp), frame_index=int(frame_index),
            odom_pose=np.ascontiguousarray(odom_pose, np.float64),
            odom_cov=np.ascontiguousarray(odom_cov, np.float64),
            keypoints=np.ascontiguousarray(desc.keypoints, np.float32),
            descriptors=np.ascontiguousarray(desc.descriptors, self.config.descriptor_dtype),
            scores=np.ascontiguousarray(desc.scores, np.float32),
            normals=normals,
        )
        return keyframe, dense

    def _compact(self, robot: str, seq: int, frame_index: int, stamp: float, desc, odom_pose: np.ndarray,  # noqa: ANN001
                 odom_cov: np.ndarray) -> Keyframe:
        return compact_keyframe(self.codec.encode(desc), self.codec_id, robot=robot, seq=seq, stamp=stamp,
                                frame_index=frame_index, odom_pose=odom_pose, odom_cov=odom_cov)


def compact_keyframe(encoded, codec_id: str, *, robot: str, seq: int, stamp: float, frame_index: int,  # noqa: ANN001
                     odom_pose: np.ndarray, odom_cov: np.ndarray) -> Keyframe:
    """A protocol Keyframe in its compact form from a KeyframeCodec's EncodedDescription (int16
    keypoints as 6 bytes a row, header [kp offset(3), kp step(3), score offset, score step],
    uint8 scores, descriptor code bytes); ``codec_id`` names the codec that wrote the codes."""
    k = len(encoded)
    return Keyframe(
        robot=robot, seq=int(seq), stamp=float(stamp), frame_index=int(frame_index),
        odom_pose=np.ascontiguousarray(odom_pose, np.float64),
        odom_cov=np.ascontiguousarray(odom_cov, np.float64),
        keypoints=np.ascontiguousarray(encoded.keypoints).view(np.int16).reshape(k, 3),
        keypoint_quant=np.ascontiguousarray(encoded.header[:6], np.float32),
        scores=np.ascontiguousarray(encoded.scores[:, 0]),
        score_quant=np.ascontiguousarray(encoded.header[6:8], np.float32),
        descriptors=np.ascontiguousarray(encoded.descriptors),
        descriptor_codec=codec_id,
    )


def _auto_wire(config: DescriberConfig) -> str:
    """compact when the codec (``--codec`` or the packaged one) suits PinNet keyframes, holds
    as many keypoints as asked, and was fitted for the weights in use; float16 otherwise
    (FPFH, other weights, no codec file). Measured on the demo world: one loop fewer and
    +2 mm ATE against float16, at 1/13 of the bytes (docs/BENCHMARKS.md)."""
    if config.name != "pinnet":
        return "float16"
    import hashlib
    import os

    from pinnet.model import DEFAULT_WEIGHTS
    from pinnet.retrieval.codec_file import CodecFileError, default_codec_path, load_codec

    weights = Path(config.weights or os.environ.get("PINNET_WEIGHTS") or DEFAULT_WEIGHTS)
    path = Path(config.codec) if config.codec is not None else default_codec_path()
    try:
        codec, meta = load_codec(path)
    except (FileNotFoundError, CodecFileError) as exc:
        (log.warning if config.codec is not None else log.info)(
            "pinnet keyframes travel as float16: no usable wire codec (%s)", exc)
        return "float16"
    problem = _codec_problem(codec, path)
    if problem is None and codec.config.max_keypoints is not None and config.keypoint_cap() > codec.config.max_keypoints:
        problem = f"--max-keypoints {config.keypoint_cap()} is more than the codec's {codec.config.max_keypoints}"
    if problem is None:
        fitted_for = meta.get("provenance", {}).get("weights_sha256")
        if not (weights.is_file() and fitted_for == hashlib.sha256(weights.read_bytes()).hexdigest()):
            problem = f"codec {path} was not fitted for {weights} (pinnet fit-codec)"
    if problem is not None:
        log.info("pinnet keyframes travel as float16: %s", problem)
        return "float16"
    return "compact"


def _codec_problem(codec, path: Path) -> str | None:  # noqa: ANN001
    """Why a codec cannot write compact PinNet keyframes, or None."""
    cfg = codec.config
    if cfg.keypoints != "int16" or cfg.scores != "uint8" or cfg.descriptors not in ("pq", "int8_dim"):
        return (f"codec {path} must code int16 keypoints, uint8 scores and byte descriptor codes (it has "
                f"{cfg.keypoints}, {cfg.scores}, {cfg.descriptors})")
    if codec.dim != 256:
        return f"codec {path} is for {codec.dim}-d descriptors, PinNet's are 256-d"
    return None


def _load_codec(config: DescriberConfig):  # noqa: ANN202
    """The wire codec for compact keyframes and its id; DescriberError when it cannot serve."""
    from pinnet.retrieval.codec_file import CodecFileError, codec_id, default_codec_path, load_codec

    if config.name != "pinnet":
        raise DescriberError("compact keyframes need --describer pinnet (the codec is fitted on PinNet descriptors)")
    path = Path(config.codec) if config.codec is not None else default_codec_path()
    try:
        codec, _ = load_codec(path)
    except FileNotFoundError:
        raise DescriberError(f"compact keyframes: no codec file {path} (pinnet fit-codec --out {path})") from None
    except CodecFileError as exc:
        raise DescriberError(f"compact keyframes: {exc}") from None
    problem = _codec_problem(codec, path)
    if problem is not None:
        raise DescriberError(f"compact keyframes: {problem}")
    return codec, codec_id(codec)


def _load_pinnet(weights: Path | None):
    from pinnet.model import PinNet

    try:
        return PinNet.load(weights)
    except FileNotFoundError as exc:
        raise DescriberError(f"--describer pinnet: {exc}\nUntil weights exist, run the agent with "
                             "--describer fpfh.") from None
    except ValueError as exc:
        raise DescriberError(f"--describer pinnet: {exc}") from None
