"""One map-frame pose per input frame, from what the agents and the server produced.

The server optimises keyframes only. Every other frame rides on its keyframe: with O the
robot's odometry (odom-from-lidar) and P_k the optimised map-from-keyframe pose of the latest
keyframe k at or before frame i,

    map_T_i = P_k @ inv(O_k) @ O_i,

i.e. the frame keeps its odometry offset from that keyframe. Frames before a robot's first
keyframe cannot exist (the first frame is always a keyframe).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pinnet.datasets import read_kitti_poses


@dataclass(frozen=True)
class AgentTrajectory:
    odometry: np.ndarray        # (N, 4, 4) odom-from-lidar, one per input frame of the run, in order
    keyframe_seqs: np.ndarray   # (M,) int
    keyframe_lines: np.ndarray  # (M,) row of `odometry` each keyframe was made from
    first_frame: int = 0        # source frame index of row 0


def read_agent_trajectory(folder: Path) -> AgentTrajectory:
    """What `pinnet-agent --trajectory-out` writes: `odometry.txt` (KITTI, one line per processed
    frame), `frames.txt` (`frame_index stamp` of each of those lines) and `keyframes.txt`
    (`seq frame_index`). A frame the agent skipped (a nearly empty scan) has no line; it gets
    the pose of the frame before it, so the result has one row per frame from the first to
    the last processed one."""
    odometry = read_kitti_poses(folder / "odometry.txt")
    frame_index = np.loadtxt(folder / "frames.txt", ndmin=2)[:, 0].astype(np.int64)
    table = np.loadtxt(folder / "keyframes.txt", dtype=np.int64, ndmin=2).reshape(-1, 2)
    if len(frame_index) != len(odometry) or len(odometry) == 0 or np.any(np.diff(frame_index) <= 0):
        raise ValueError(f"{folder}: frames.txt does not match odometry.txt")
    first = int(frame_index[0])
    rows = np.searchsorted(frame_index, np.arange(first, frame_index[-1] + 1), side="right") - 1
    dense = odometry[rows]
    seqs, frames = table[:, 0], table[:, 1] - first
    if len(frames) and (frames.min() < 0 or frames.max() >= len(dense) or np.any(np.diff(frames) <= 0)):
        raise ValueError(f"{folder}: keyframes.txt does not match frames.txt")
    return AgentTrajectory(dense, seqs, frames, first)


def frame_poses(traj: AgentTrajectory, seqs: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) map-from-lidar for every frame of `traj`, given the server's optimised
    keyframe poses (`seqs` (M,), `poses` (M, 4, 4) map-from-keyframe)."""
    by_seq = {int(s): p for s, p in zip(seqs, poses)}
    missing = [int(s) for s in traj.keyframe_seqs if int(s) not in by_seq]
    if missing:
        raise ValueError(f"the map update lacks keyframes {missing[:5]}{'...' if len(missing) > 5 else ''}")
    n = len(traj.odometry)
    # for each frame, the row (in the keyframe table) of the latest keyframe at or before it
    kf_of_frame = np.searchsorted(traj.keyframe_lines, np.arange(n), side="right") - 1
    if n and kf_of_frame[0] < 0:
        raise ValueError("the first frame is not a keyframe")
    correction = np.stack([by_seq[int(s)] @ np.linalg.inv(traj.odometry[line])
                           for s, line in zip(traj.keyframe_seqs, traj.keyframe_lines)])  # map-from-odom per kf
    return np.einsum("nij,njk->nik", correction[kf_of_frame], traj.odometry)
