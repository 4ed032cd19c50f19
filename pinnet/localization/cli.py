"""`pinnet build-map` and `pinnet localize` as typer command functions.

The lead registers them in pinnet/cli.py (``app.command("build-map")(build_map)`` and
``app.command("localize")(localize)``); until then ``python -m pinnet.localization.cli
build-map ...`` runs the same commands. Heavy imports happen inside each command.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import typer

BUILD_EPILOG = ("Example: pinnet build-map --sequence sim/robot0 --out map.npz --window 80 --stride 7   "
                "(or --cloud prebuilt_map.ply)")
LOCALIZE_EPILOG = "Example: pinnet localize --map map.npz --scans sim/robot1 --out poses.jsonl"


def build_map(
    out: Path = typer.Option(..., "--out", help="Descriptor map file to write (.npz)."),
    sequence: Path = typer.Option(None, "--sequence",
                                  help="KITTI-layout sequence (or scan folder) with poses.txt, accumulated into the "
                                       "map with its poses (ground truth or SLAM poses)."),
    cloud: Path = typer.Option(None, "--cloud", help="Prebuilt point-cloud map (.ply or .pcd), in the map frame."),
    window: float = typer.Option(80.0, "--window", min=10.0,
                                 help="Submap diameter (m): a submap is what a sensor at its viewpoint sees within "
                                      "window/2; query scans are cropped to the same radius."),
    stride: float = typer.Option(7.0, "--stride", min=1.0, help="Spacing (m) of the window grid."),
    describer: str = typer.Option("fpfh", "--describer",
                                  help="fpfh (handcrafted, always available) or pinnet (needs trained weights)."),
    weights: Path = typer.Option(None, "--weights", help="PinNet checkpoint (default: PINNET_WEIGHTS or "
                                                         "pinnet/weights/pinnet-cpu.pt)."),
    sensor: str = typer.Option("hdl64", "--sensor",
                               help="The query LiDAR's profile, for its vertical field of view: hdl64, os1-64, "
                                    "hdl32, vlp16 or livox-mid360."),
    sensor_height: float = typer.Option(1.73, "--sensor-height", help="Query sensor height above the ground (m)."),
    voxel: float = typer.Option(0.3, "--voxel", min=0.05, help="Resolution (m) of the stored dense map."),
    min_scans: int = typer.Option(3, "--min-scans", min=1,
                                  help="With --sequence: drop voxels seen by fewer scans (moving objects)."),
    every: int = typer.Option(1, "--every", min=1, help="With --sequence: accumulate every n-th scan."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bars."),
) -> None:
    """Cut a prebuilt map into windows, describe each window from a virtual viewpoint on its free
    ground, and save the descriptor map (keypoints in the map frame, descriptors, dense map)."""
    from pinnet.datasets import DatasetError

    from .describers import DescriberUnavailable, make_describer
    from .descriptor_map import DescriptorMap
    from .map_cloud import MapCloudConfig, file_map_cloud, sequence_map_cloud
    from .submaps import SubmapConfig

    if (sequence is None) == (cloud is None):
        raise typer.BadParameter("give exactly one of --sequence SEQ or --cloud MAP.ply")
    try:
        submaps = SubmapConfig(stride=stride, radius=window / 2, sensor_height=sensor_height,
                               **_sensor_fov(sensor))
        map_cfg = MapCloudConfig(voxel=voxel, min_scans=min_scans, every=every)
        desc, spec = make_describer(describer, submaps.radius, weights)
    except (ValueError, DescriberUnavailable) as exc:
        raise typer.BadParameter(str(exc)) from None
    t0 = time.perf_counter()
    try:
        points = (sequence_map_cloud(sequence, map_cfg, show_progress=not quiet) if sequence is not None
                  else file_map_cloud(cloud, map_cfg))
    except (DatasetError, ValueError) as exc:
        _fail(str(exc))
    t_cloud = time.perf_counter() - t0
    try:
        dmap = DescriptorMap.build(points, desc, spec, submaps, voxel, show_progress=not quiet)
    except ValueError as exc:
        _fail(str(exc))
    dmap.build["map_cloud_s"] = round(t_cloud, 2)
    dmap.save(out)
    print(json.dumps({"out": str(out), "bytes": out.stat().st_size, **dmap.summary()}))


def localize(
    map_path: Path = typer.Option(..., "--map", help="Descriptor map (pinnet build-map)."),
    scans: Path = typer.Option(..., "--scans",
                               help="KITTI-layout sequence or folder of .bin/.pcd/.ply scans (scan = index in "
                                    "sorted order). No pose file is read."),
    out: Path = typer.Option(..., "--out", help="JSON Lines output, one line per scan."),
    weights: Path = typer.Option(None, "--weights", help="PinNet checkpoint, for maps built with --describer "
                                                         "pinnet (must be the one the map was built with)."),
    min_inlier_ratio: float = typer.Option(None, "--min-inlier-ratio", min=0.0, max=1.0,
                                           help="Acceptance threshold on the dense inlier ratio (default: the "
                                                "validated LocalizationConfig value)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Localise every scan of SCANS in the map, with no prior pose: top-3 windows -> dense inlier
    ratio -> SVD + GICP, or non-localisable. Writes {"scan": i, "T": [16 floats, map-from-scan] |
    null, "inlier_ratio": r, "candidates": [...]} per scan."""
    from dataclasses import replace

    from pinnet.datasets import DatasetError, load_scan

    from .describers import DescriberUnavailable
    from .descriptor_map import DescriptorMap, DescriptorMapFormatError
    from .localize import LocalizationConfig, Localizer

    try:
        paths = query_scan_paths(scans)
        dmap = DescriptorMap.load(map_path)
    except (DatasetError, DescriptorMapFormatError, FileNotFoundError) as exc:
        _fail(str(exc))
    cfg = LocalizationConfig()
    if min_inlier_ratio is not None:
        cfg = replace(cfg, min_inlier_ratio=min_inlier_ratio)
    try:
        loc = Localizer(dmap, cfg, weights=weights)
    except DescriberUnavailable as exc:
        _fail(str(exc))
    bar = None
    if not quiet:
        from pinnet.progress import progress_bar

        bar = progress_bar(len(paths), "localising", "scan")
    localized = 0
    with JsonLinesWriter(out) as writer:
        for i, path in enumerate(paths):
            try:
                r = loc.localize(load_scan(path))
                rec = {"scan": i, "T": _transform(r.T), "inlier_ratio": round(float(r.inlier_ratio), 4),
                       "candidates": [c.to_json() for c in r.candidates],
                       "time_ms": round(float(r.timings_ms.get("total", 0.0)), 1)}
                localized += r.T is not None
            except (DatasetError, ValueError) as exc:   # a bad scan: say so on its line, go on
                rec = {"scan": i, "T": None, "inlier_ratio": 0.0, "candidates": [], "error": str(exc)}
            writer.write(rec)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    print(json.dumps({"out": str(out), "scans": len(paths), "localized": localized}))


def query_scan_paths(path: Path) -> list[Path]:
    """A query sequence's scan files in frame order, without opening any pose or calib file."""
    from pinnet.datasets import DatasetError
    from pinnet.datasets.scans import SCAN_SUFFIXES
    from pinnet.datasets.sequence import require_folder, sort_scan_paths

    require_folder(path, "scan folder")
    velodyne = path / "velodyne"
    where = velodyne if velodyne.is_dir() else path
    suffixes = (".bin",) if velodyne.is_dir() else SCAN_SUFFIXES
    files = [p for p in where.iterdir() if p.suffix.lower() in suffixes and p.is_file()]
    if not files:
        raise DatasetError(f"no scans: expected velodyne/NNNNNN.bin or {'/'.join(SCAN_SUFFIXES)} files", where)
    return sort_scan_paths(files)


class JsonLinesWriter:
    """One flushed line per record into ``<out>.partial``, renamed to ``<out>`` when the run
    completes: an interrupted run never leaves a file that looks finished."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise typer.BadParameter(f"{self.path}: --out must be a file, not a folder")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.partial = self.path.with_name(self.path.name + ".partial")

    def __enter__(self) -> "JsonLinesWriter":
        self._fh = self.partial.open("w", encoding="utf-8")
        return self

    def write(self, record: dict) -> None:
        self._fh.write(json.dumps(record, allow_nan=False) + "\n")
        self._fh.flush()

    def __exit__(self, exc_type, exc, tb) -> None:
        self._fh.close()
        if exc_type is None:
            os.replace(self.partial, self.path)


def _transform(T) -> list[float] | None:
    if T is None:
        return None
    vals = [float(v) for v in T.reshape(-1)]
    return vals if all(math.isfinite(v) for v in vals) else None


def _sensor_fov(name: str) -> dict:
    from pinnet.simulator.sensors import sensor_profile

    p = sensor_profile(name)
    if p.pattern == "rosette":
        return {"fov_deg": tuple(float(x) for x in p.fov_deg), "min_range": float(p.min_range)}
    return {"fov_deg": (float(min(p.elevations_deg)), float(max(p.elevations_deg))), "min_range": float(p.min_range)}


def _fail(message: str):
    print(f"error: {message}", file=sys.stderr)
    raise typer.Exit(2)


app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  help="Single-shot localisation in a prebuilt map (the lead registers these in `pinnet`).")
app.command("build-map", epilog=BUILD_EPILOG)(build_map)
app.command("localize", epilog=LOCALIZE_EPILOG)(localize)

if __name__ == "__main__":
    app()
