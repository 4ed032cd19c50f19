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
    odometry: np.ndarray        # (N, 4, 4) odom-from-lidar, one per processed frame, in order
    keyframe_seqs: np.ndarray   # (M,) int
    keyframe_lines: np.ndarray  # (M,) row of `odometry` each keyframe was made from


def read_agent_trajectory(folder: Path) -> AgentTrajectory:
    """`folder/odometry.txt` (KITTI) and `folder/keyframes.txt` (lines `seq frame_index`), as
    `pinnet-agent --trajectory-out` writes them (frame_index counts processed frames from the
    first one of the run, so it is also the row of odometry.txt)."""
    odometry = read_kitti_poses(folder / "odometry.txt")
    table = np.loadtxt(folder / "keyframes.txt", dtype=np.int64, ndmin=2)
    if table.size == 0:
        table = np.zeros((0, 2), dtype=np.int64)
    seqs, frames = table[:, 0], table[:, 1]
    first = frames.min() if len(frames) else 0
    lines = frames - first
    if len(lines) and (lines.max() >= len(odometry) or np.any(np.diff(lines) <= 0)):
        raise ValueError(f"{folder}: keyframes.txt does not match odometry.txt ({len(odometry)} frames)")
    return AgentTrajectory(odometry, seqs, lines)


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
