"""The descriptor map: every submap's keypoints (in the map frame) and descriptors, plus the
dense map that queries are registered against -- built once, saved to one file, reloaded.

File format (``FORMAT_VERSION`` 1): an uncompressed ``.npz``, no pickle. Members ``magic``,
``version``, ``meta_json`` (describer spec, submap and map-cloud settings, build figures) and
the arrays ``viewpoints`` (W, 3) float64, ``offsets`` (W + 1,) int64 (window w owns keypoint
rows ``offsets[w]:offsets[w + 1]``), ``keypoints`` (K, 3) float32 map frame, ``descriptors``
(K, D) float16 (half the file; matching moves by < 1e-3), ``scores`` (K,) float32 and
``map_points`` (M, 3) float32, sorted by map column (:class:`~.map_index.MapIndex`).

Integrity: ``zipfile`` checks every member's CRC-32 when it is read in full, and every member
is read in full and cross-checked here, so a truncated, corrupted or foreign file raises
:class:`DescriptorMapFormatError` naming the file and the problem, never a half-built map.
Writes go to a temporary file renamed into place, so a crash mid-save keeps the old file.
"""

from __future__ import annotations

import json
import os
import time
import zipfile
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np

from pinnet.description import Describer, Description

from .describers import DescriberSpec
from .map_index import MapIndex
from .submaps import SubmapConfig, free_ground, viewpoints, virtual_scan

MAGIC = "pinnet-descriptor-map"
FORMAT_VERSION = 1
_ARRAYS = ("viewpoints", "offsets", "keypoints", "descriptors", "scores", "map_points")


class DescriptorMapFormatError(ValueError):
    """A file that is not a readable, consistent descriptor map of this format version."""


@dataclass
class DescriptorMap:
    describer: DescriberSpec
    submaps: SubmapConfig
    map_voxel: float                 # m, resolution of map_points
    viewpoints: np.ndarray           # (W, 3) float64, virtual sensor positions (map frame)
    offsets: np.ndarray              # (W + 1,) int64
    keypoints: np.ndarray            # (K, 3) float32, map frame
    descriptors: np.ndarray          # (K, D) float16
    scores: np.ndarray               # (K,) float32
    index: MapIndex                  # the dense map
    build: dict = field(default_factory=dict)   # figures of the build (times, counts)

    def __post_init__(self) -> None:
        W = len(self.viewpoints)
        K = len(self.keypoints)
        if self.viewpoints.shape != (W, 3) or self.offsets.shape != (W + 1,):
            raise ValueError(f"viewpoints {self.viewpoints.shape} and offsets {self.offsets.shape} disagree")
        if self.offsets[0] != 0 or self.offsets[-1] != K or np.any(np.diff(self.offsets) < 0):
            raise ValueError("window offsets do not partition the keypoints")
        if self.keypoints.shape != (K, 3) or self.descriptors.ndim != 2 or len(self.descriptors) != K \
                or self.scores.shape != (K,):
            raise ValueError(f"keypoints {self.keypoints.shape}, descriptors {self.descriptors.shape} and "
                             f"scores {self.scores.shape} disagree")

    def __len__(self) -> int:
        """Number of (non-empty) windows."""
        return len(self.viewpoints)

    @property
    def dim(self) -> int:
        return int(self.descriptors.shape[1])

    def window(self, w: int) -> Description:
        """Window ``w``'s keypoints (map frame), descriptors (float32) and scores."""
        a, b = int(self.offsets[w]), int(self.offsets[w + 1])
        return Description(self.keypoints[a:b], self.descriptors[a:b].astype(np.float32), self.scores[a:b])

    def summary(self) -> dict:
        lo, hi = self.index.bounds
        ext = hi[:2] - lo[:2]
        return {"windows": len(self), "keypoints": int(len(self.keypoints)), "map_points": len(self.index),
                "describer": self.describer.name, "radius_m": self.submaps.radius, "stride_m": self.submaps.stride,
                "extent_m": [round(float(e), 1) for e in ext],
                "bounding_area_km2": round(float(ext[0] * ext[1]) / 1e6, 3),
                "occupied_area_km2": round(self.index.occupied_area() / 1e6, 3), **self.build}

    # -------------------------------------------------------------------------------- build
    @classmethod
    def build(cls, points: np.ndarray, describer: Describer, spec: DescriberSpec,
              submaps: SubmapConfig = SubmapConfig(), map_voxel: float = 0.3,
              show_progress: bool = True) -> "DescriptorMap":
        """Cut a map cloud (M, 3) (already at ``map_voxel``) into windows and describe each one."""
        t0 = time.perf_counter()
        index = MapIndex(points)
        ground = free_ground(index.points, map_voxel, submaps)
        views = viewpoints(ground, submaps)
        bar = None
        if show_progress:
            from pinnet.progress import progress_bar

            bar = progress_bar(len(views), "describing windows", "window")
        kept, kps, descs, scores = [], [], [], []
        try:
            for v in views:
                scan = virtual_scan(index, v, submaps)
                if len(scan) >= submaps.min_points:
                    d = describer.describe(scan)
                    if len(d):
                        # Most salient first, so a window's first k rows are its top-k keypoints.
                        o = np.argsort(-d.scores, kind="stable")
                        kept.append(v)
                        kps.append(d.keypoints[o] + v.astype(np.float32))
                        descs.append(d.descriptors[o].astype(np.float16))
                        scores.append(d.scores[o].astype(np.float32))
                if bar is not None:
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
        if not kept:
            raise ValueError("the map has no window with enough visible points to describe: is it a LiDAR map "
                             f"with open ground around its sensor positions (and >= {submaps.min_points} points "
                             f"within {submaps.radius} m of them)?")
        counts = np.array([len(k) for k in kps])
        build = {"build_s": round(time.perf_counter() - t0, 2), "free_ground_cells": int(len(ground.xy)),
                 "candidate_windows": int(len(views))}
        return cls(spec, submaps, float(map_voxel), np.array(kept, dtype=np.float64), np.r_[0, np.cumsum(counts)],
                   np.concatenate(kps), np.concatenate(descs), np.concatenate(scores), index, build)

    # -------------------------------------------------------------------------------- file
    def save(self, path: str | PathLike[str]) -> Path:
        path = Path(path)
        meta = {"describer": json.loads(self.describer.to_json()), "submaps": self.submaps.to_dict(),
                "map_voxel": self.map_voxel, "map_column": self.index.column, "build": self.build}
        arrays = {"magic": np.array(MAGIC), "version": np.array(FORMAT_VERSION, np.int64),
                  "meta_json": np.array(json.dumps(meta)), "viewpoints": self.viewpoints,
                  "offsets": self.offsets.astype(np.int64), "keypoints": self.keypoints.astype(np.float32),
                  "descriptors": self.descriptors.astype(np.float16), "scores": self.scores.astype(np.float32),
                  "map_points": self.index.points}
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | PathLike[str]) -> "DescriptorMap":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no descriptor map at {path} (build one with pinnet build-map)")
        a = _read_all(path)
        if "magic" not in a or a["magic"].shape != () or str(a["magic"]) != MAGIC:
            raise DescriptorMapFormatError(f"{path}: not a PinNet descriptor map (no {MAGIC!r} marker)")
        try:
            version = int(a["version"])
        except (KeyError, TypeError, ValueError):
            raise DescriptorMapFormatError(f"{path}: descriptor map without a readable format version") from None
        if version != FORMAT_VERSION:
            raise DescriptorMapFormatError(f"{path}: descriptor map format version {version}; this code reads "
                                           f"version {FORMAT_VERSION} (rebuild the map with pinnet build-map)")
        missing = [k for k in ("meta_json", *_ARRAYS) if k not in a]
        if missing:
            raise DescriptorMapFormatError(f"{path}: descriptor map without {', '.join(missing)}")
        try:
            meta = json.loads(str(a["meta_json"]))
            spec = DescriberSpec.from_json(json.dumps(meta["describer"]))
            submaps = SubmapConfig.from_dict(meta["submaps"])
            index = MapIndex(a["map_points"], float(meta["map_column"]), presorted=True)
            out = cls(spec, submaps, float(meta["map_voxel"]), a["viewpoints"].astype(np.float64),
                      a["offsets"].astype(np.int64), a["keypoints"].astype(np.float32), a["descriptors"],
                      a["scores"].astype(np.float32), index, dict(meta.get("build", {})))
            if not (np.all(np.isfinite(out.viewpoints)) and np.all(np.isfinite(out.keypoints))
                    and np.all(np.isfinite(out.descriptors))):
                raise ValueError("non-finite coordinates or descriptors")
        except (ValueError, KeyError, TypeError, json.JSONDecodeError) as e:
            raise DescriptorMapFormatError(f"{path}: inconsistent descriptor map ({type(e).__name__}: {e})") from e
        return out


def _read_all(path: Path) -> dict[str, np.ndarray]:
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError("a bare .npy array, not an .npz archive")
        with z:
            return {name: z[name] for name in z.files}      # full reads: CRC-32 checked here
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError, zipfile.LargeZipFile) as e:
        raise DescriptorMapFormatError(f"{path}: not a readable descriptor map ({type(e).__name__}: {e})") from e
