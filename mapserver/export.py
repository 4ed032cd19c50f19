"""Map exports: optimised trajectories (KITTI pose files), a merged point-cloud map (PLY) and
a top-down picture (PNG).

    export_trajectories(out / "poses", {"a": poses_a, "b": poses_b})   # out/poses/a.txt, b.txt
    per_frame = per_frame_poses(frame_odom, kf_frames, kf_map_poses, kf_odom)   # frames between keyframes
    merged_map_ply(out / "map.ply", [(map_from_lidar, points), ...], voxel=0.4)
    top_down_png(out / "map.png", trajectories, loops=[("a", 3, "b", 7)], map_points=xyz)

matplotlib is drawn on its own Agg canvas without pyplot (no global state, safe in a server);
open3d is imported only by ``merged_map_ply``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = ["write_kitti_poses", "export_trajectories", "per_frame_poses", "merged_map_ply", "top_down_png"]

# Points merged per open3d voxel pass: bounds the memory of a long run's map (a keyframe's
# dense scan is ~15k points, so ~130 keyframes per pass) without changing the result much.
_VOXEL_CHUNK_POINTS = 2_000_000
_MAX_PLOTTED_MAP_POINTS = 200_000


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> Path:
    """Write (M, 4, 4) poses in the KITTI format (12 floats a line, full precision), creating
    the parent folder; read back with ``pinnet.datasets.read_kitti_poses``."""
    from pinnet.datasets import write_kitti_poses as write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write(path, np.asarray(poses, dtype=np.float64))
    return path


def export_trajectories(out_dir: str | Path, trajectories: Mapping[str, np.ndarray]) -> dict[str, Path]:
    """One KITTI pose file ``out_dir/<robot>.txt`` per robot (poses (N, 4, 4), one line per
    frame, all in one map frame). Returns robot -> path. Robot names must be file-name safe."""
    out_dir = Path(out_dir)
    if not trajectories:
        raise ValueError("no trajectories to export")
    paths = {}
    for robot, poses in trajectories.items():
        if not robot or Path(robot).name != robot or robot in (".", ".."):
            raise ValueError(f"robot name {robot!r} is not a plain file name")
        paths[robot] = write_kitti_poses(out_dir / f"{robot}.txt", poses)
    return paths


def per_frame_poses(frame_odom: np.ndarray, keyframe_frames: Sequence[int], keyframe_map_poses: np.ndarray,
                    keyframe_odom: np.ndarray) -> np.ndarray:
    """Map poses (N, 4, 4) for every frame of a robot from its optimised keyframes.

    Each frame takes the map-from-odometry correction of the latest keyframe at or before it
    (the first keyframe's for frames before it): ``P_map(kf) @ inv(odom(kf)) @ odom(frame)``,
    so keyframes land exactly on their optimised poses and the frames in between follow the
    odometry. ``keyframe_frames`` must be strictly increasing frame indices into ``frame_odom``."""
    odom = np.asarray(frame_odom, np.float64)
    kf = np.asarray(keyframe_frames, np.int64)
    P = np.asarray(keyframe_map_poses, np.float64)
    Q = np.asarray(keyframe_odom, np.float64)
    if odom.ndim != 3 or odom.shape[1:] != (4, 4) or P.shape != Q.shape or P.shape != (len(kf), 4, 4):
        raise ValueError(f"shapes do not fit: frame_odom {odom.shape}, keyframe poses {P.shape}, odom {Q.shape}, "
                         f"{len(kf)} keyframe frames")
    if len(kf) == 0 or np.any(np.diff(kf) <= 0) or kf[0] < 0 or kf[-1] >= len(odom):
        raise ValueError("keyframe_frames must be strictly increasing indices into frame_odom")
    corrections = P @ np.linalg.inv(Q)
    which = np.clip(np.searchsorted(kf, np.arange(len(odom)), side="right") - 1, 0, None)
    return corrections[which] @ odom


def _as_points(points: np.ndarray, what: str) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"{what} must be an (N, 3) array, got shape {p.shape}")
    p = np.asarray(p[:, :3], np.float64)
    return p[np.all(np.isfinite(p), axis=1)]


def merged_map_ply(path: str | Path, clouds: Iterable[tuple[np.ndarray, np.ndarray]], voxel: float = 0.4) -> int:
    """Transform every (map_from_lidar 4x4, points (N, 3)) into the map frame, merge them on a
    ``voxel`` grid (open3d voxel centroids) and write a binary PLY. Returns the point count."""
    import open3d as o3d

    if not voxel > 0:
        raise ValueError("voxel must be > 0")
    merged = o3d.geometry.PointCloud()
    batch: list[np.ndarray] = []
    size = 0

    def flush() -> None:
        nonlocal merged, batch, size
        if batch:
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(batch)))
            merged = (merged + pc.voxel_down_sample(voxel)).voxel_down_sample(voxel)
        batch, size = [], 0

    for k, (T, points) in enumerate(clouds):
        T = np.asarray(T, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"cloud {k}: map_from_lidar must be a finite 4x4 matrix")
        p = _as_points(points, f"cloud {k}")
        batch.append(p @ T[:3, :3].T + T[:3, 3])
        size += len(p)
        if size >= _VOXEL_CHUNK_POINTS:
            flush()
    flush()
    if len(merged.points) == 0:
        raise ValueError("no points to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.io.write_point_cloud(str(path), merged, write_ascii=False):
        raise OSError(f"{path}: open3d could not write the PLY file")
    return len(merged.points)


LoopSpec = tuple[str, int, str, int] | np.ndarray


def _loop_segment(loop: LoopSpec, xy: Mapping[str, np.ndarray]) -> np.ndarray:
    """(2, 2) endpoints of a loop: (robot_a, i, robot_b, j) indexes the trajectories, or the
    endpoints themselves as a (2, 2|3) array."""
    if isinstance(loop, tuple) and len(loop) == 4 and isinstance(loop[0], str):
        ra, i, rb, j = loop
        if ra not in xy or rb not in xy:
            raise ValueError(f"loop {loop}: robot not among the trajectories")
        return np.stack([xy[ra][int(i)], xy[rb][int(j)]])
    try:
        seg = np.asarray(loop, np.float64)
    except (TypeError, ValueError):
        seg = np.zeros(0)
    if seg.ndim != 2 or seg.shape[0] != 2 or seg.shape[1] < 2:
        raise ValueError(f"loop {loop!r} is neither (robot_a, i, robot_b, j) nor a (2, 2|3) segment")
    return seg[:, :2]


def top_down_png(path: str | Path, trajectories: Mapping[str, np.ndarray], loops: Sequence[LoopSpec] = (),
                 map_points: np.ndarray | None = None, *, title: str | None = None, dpi: int = 150) -> Path:
    """Top-down (x, y) picture: map points in grey, one coloured line per robot (start marked),
    loops as thin black segments. Trajectories are poses (N, 4, 4) or positions (N, 3)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    from pinnet.evaluation import positions_from_poses

    if not trajectories:
        raise ValueError("no trajectories to draw")
    xy = {r: positions_from_poses(np.asarray(t))[:, :2] for r, t in trajectories.items()}
    fig = Figure(figsize=(7.0, 7.0))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if map_points is not None:
        pts = _as_points(map_points, "map_points")
        if len(pts) > _MAX_PLOTTED_MAP_POINTS:  # evenly thinned: the picture, not the data
            pts = pts[:: int(np.ceil(len(pts) / _MAX_PLOTTED_MAP_POINTS))]
        ax.scatter(pts[:, 0], pts[:, 1], s=0.05, c="0.6", linewidths=0, rasterized=True, zorder=0)
    if loops:
        segs = np.stack([_loop_segment(lp, xy) for lp in loops])
        ax.add_collection(LineCollection(segs, colors="k", linewidths=0.5, alpha=0.6, zorder=2,
                                         label=f"loops ({len(segs)})"))
    for robot, p in xy.items():
        (line,) = ax.plot(p[:, 0], p[:, 1], linewidth=1.2, label=robot, zorder=3)
        ax.plot(p[:1, 0], p[:1, 1], marker="o", markersize=5, color=line.get_color(), zorder=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, linewidth=0.4, alpha=0.5)
    ax.set_title(title if title is not None else "Fleet map (o = start)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
