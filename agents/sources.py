"""Scan sources: where a robot's scans come from, as (frame_index, stamp, points) frames.

    kitti:DIR        a KITTI-layout sequence (DIR/velodyne/NNNNNN.bin, optional times.txt, calib.txt)
    pcd:DIR          a folder of .bin / .pcd / .ply scans, in sorted order (optional times.txt)
    mcap:FILE        foxglove.PointCloud messages (protobuf or json) of one MCAP channel;
    mcap:FILE#TOPIC  ... of the named topic when the file holds several point-cloud channels

Stamps come from times.txt (or the MCAP messages) when present, else frame_index / 10 Hz.
Points are (N, 4) float32 [x, y, z, intensity] in the sensor frame. Every problem with a
source raises `SourceError` (a ValueError) naming the source and what is wrong.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

__all__ = ["DEFAULT_RATE_HZ", "SOURCE_KINDS", "Frame", "ScanSource", "SourceError", "SourceSpec", "open_source",
           "parse_source"]

#: Stamp spacing when a source has no times of its own (KITTI's Velodyne rate).
DEFAULT_RATE_HZ = 10.0
SOURCE_KINDS = ("kitti", "pcd", "mcap")


class SourceError(ValueError):
    """A scan source is missing, malformed, or named wrongly."""


@dataclass(frozen=True)
class SourceSpec:
    """A parsed `--source` value."""

    kind: str          # one of SOURCE_KINDS
    path: Path
    topic: str | None = None   # mcap only

    def __str__(self) -> str:
        return f"{self.kind}:{self.path}" + (f"#{self.topic}" if self.topic else "")

    def identity(self) -> str:
        """What the outbox remembers to recognise the same source after a restart."""
        return f"{self.kind}:{self.path.resolve()}" + (f"#{self.topic}" if self.topic else "")


@dataclass(frozen=True)
class Frame:
    index: int           # position of the scan in its source (what keyframes call frame_index)
    stamp: float         # seconds, >= 0
    points: np.ndarray   # (N, 4) float32


class ScanSource(Protocol):
    spec: SourceSpec
    #: velodyne-to-camera calib Tr (4x4) used to read a --odometry pose file; identity if none
    calib: np.ndarray

    def __len__(self) -> int: ...

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[Frame]: ...


def parse_source(text: str) -> SourceSpec:
    """`kind:PATH[#TOPIC]` -> SourceSpec (SourceError with the accepted forms otherwise)."""
    forms = "kitti:DIR, pcd:DIR or mcap:FILE[#TOPIC]"
    kind, sep, rest = str(text).partition(":")
    if not sep or not rest:
        raise SourceError(f"--source {text!r}: expected {forms}")
    kind = kind.strip().lower()
    if kind not in SOURCE_KINDS:
        raise SourceError(f"--source {text!r}: unknown source kind {kind!r}; expected {forms}")
    topic = None
    if kind == "mcap" and "#" in rest:
        rest, _, topic = rest.rpartition("#")
        if not topic:
            raise SourceError(f"--source {text!r}: empty topic after '#'")
    return SourceSpec(kind, Path(rest), topic)


class SequenceSource:
    """kitti:DIR and pcd:DIR, on top of pinnet.datasets (which does all the file checking)."""

    def __init__(self, spec: SourceSpec) -> None:
        from pinnet.datasets import DatasetError, KittiSequence, PointCloudFolder, read_kitti_calib

        self.spec = spec
        try:
            if spec.kind == "kitti":
                if spec.path.is_dir() and not (spec.path / "velodyne").is_dir():
                    raise SourceError(f"{spec}: not a KITTI-layout sequence (no velodyne/ folder); "
                                      f"for a plain folder of scans use pcd:{spec.path}")
                self.sequence = KittiSequence(spec.path)
            else:
                self.sequence = PointCloudFolder(spec.path)
            calib = spec.path / "calib.txt"
            self.calib = read_kitti_calib(calib) if calib.is_file() else np.eye(4)
        except DatasetError as exc:
            raise SourceError(f"{spec}: {exc}") from None
        times = self.sequence.times
        if times is not None and (times < 0).any():
            raise SourceError(f"{spec}: times.txt holds negative times (stamps must be >= 0)")
        self._times = times

    def __len__(self) -> int:
        return len(self.sequence)

    def stamp(self, index: int) -> float:
        return float(self._times[index]) if self._times is not None else index / DEFAULT_RATE_HZ

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[Frame]:
        from pinnet.datasets import DatasetError

        stop = len(self) if stop is None else min(stop, len(self))
        for i in range(max(start, 0), stop):
            try:
                points = self.sequence[i]
            except DatasetError as exc:
                raise SourceError(f"{self.spec}: frame {i}: {exc}") from None
            yield Frame(i, self.stamp(i), points)


def open_source(spec: SourceSpec | str) -> ScanSource:
    """Open a source (reads file lists and small metadata only; scans are read lazily)."""
    if isinstance(spec, str):
        spec = parse_source(spec)
    if not spec.path.exists():
        raise SourceError(f"{spec}: {spec.path} does not exist")
    if spec.kind == "mcap":
        from .mcap_source import McapSource

        return McapSource(spec)
    if not spec.path.is_dir():
        raise SourceError(f"{spec}: {spec.path} is not a folder")
    return SequenceSource(spec)
