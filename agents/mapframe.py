"""The robot's pose in the shared map frame, from the server's MapUpdates.

A MapUpdate carries map_from_odom for every robot (identity while the robot is unmerged)
and, for some robots, optimised map-from-keyframe poses. The best current estimate is the
newest optimised keyframe pose carried forward by odometry,

    map_T_now = map_T_kf[s] @ inv(odom_T_kf[s]) @ odom_T_now      (s: newest optimised keyframe)

since it includes loop corrections after the map-from-odom alignment; before any optimised
pose of this robot has arrived it is map_from_odom @ odom_T_now.
"""

from __future__ import annotations

import threading

import numpy as np

from protocol import MapUpdate

__all__ = ["MapFrame"]


class MapFrame:
    """Thread-safe: the service applies updates, the agent asks for poses."""

    def __init__(self, robot: str) -> None:
        self.robot = robot
        self._lock = threading.Lock()
        self.map_from_odom = np.eye(4)
        self.merged = False
        self.updates = 0
        self._odom_of_kf: dict[int, np.ndarray] = {}
        self._anchor: tuple[int, np.ndarray] | None = None   # (seq, map-from-keyframe)

    def add_keyframe(self, seq: int, odom_pose: np.ndarray) -> None:
        with self._lock:
            self._odom_of_kf[int(seq)] = np.array(odom_pose, np.float64)

    def apply(self, update: MapUpdate) -> bool:
        """Take what concerns this robot from `update`; False when it does not name us."""
        if self.robot not in update.map_from_odom:
            return False
        with self._lock:
            new = np.array(update.map_from_odom[self.robot], np.float64)
            poses = update.keyframe_poses.get(self.robot)
            if poses is None and (bool(update.merged[self.robot]) != self.merged
                                  or not np.allclose(new, self.map_from_odom, atol=1e-6)):
                self._anchor = None  # our optimised poses are from before this re-alignment
            self.map_from_odom = new
            self.merged = bool(update.merged[self.robot])
            self.updates += 1
            if poses is not None:
                # The newest optimised keyframe whose odometry pose we know (all of ours, normally).
                for seq, pose in zip(poses.seqs[::-1], poses.poses[::-1]):
                    if int(seq) in self._odom_of_kf:
                        self._anchor = (int(seq), np.array(pose, np.float64))
                        break
        return True

    def map_pose(self, odom_pose: np.ndarray) -> np.ndarray:
        """map-from-lidar for a frame at odometry pose `odom_pose`."""
        with self._lock:
            if self._anchor is not None:
                seq, map_T_kf = self._anchor
                return map_T_kf @ np.linalg.inv(self._odom_of_kf[seq]) @ odom_pose
            return self.map_from_odom @ odom_pose
