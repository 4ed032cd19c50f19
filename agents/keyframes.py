"""Keyframe selection: the first frame, then whenever the robot has moved `min_distance`
(1.5 m) or turned `min_rotation_deg` (15 deg) since the last keyframe.

"Moved" is the displacement from the last keyframe, not the path length: odometry noise
while standing still adds up to path length but not to displacement, and what makes two
keyframes worth having is how differently they see the scene. 1.5 m at 10 Hz and city
speeds (5-10 m/s) keeps one scan in 3-6 with plenty of overlap between neighbours for the
map server's registration; 15 deg catches turns on the spot. `max_interval_s`, when set,
also emits a keyframe after that long without one (a robot parked for minutes still reports).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .odometry import rotation_angle

__all__ = ["KeyframeConfig", "KeyframeSelector"]

_EPS = 1e-9


@dataclass(frozen=True)
class KeyframeConfig:
    min_distance: float = 1.5          # m
    min_rotation_deg: float = 15.0     # deg
    max_interval_s: float | None = None

    def validate(self) -> None:
        if self.min_distance < 0 or self.min_rotation_deg < 0:
            raise ValueError("keyframe thresholds must be >= 0")
        if self.max_interval_s is not None and self.max_interval_s <= 0:
            raise ValueError("max_interval_s must be > 0 (or None)")


class KeyframeSelector:
    """Decides frame by frame; `last_pose` / `last_stamp` continue a previous run."""

    def __init__(self, config: KeyframeConfig = KeyframeConfig(), last_pose: np.ndarray | None = None,
                 last_stamp: float | None = None) -> None:
        config.validate()
        self.config = config
        self.last_pose = last_pose
        self.last_stamp = last_stamp

    def wants(self, pose: np.ndarray, stamp: float) -> bool:
        """Whether a frame at odom pose `pose` should become a keyframe (remembers nothing)."""
        return self.last_pose is None or self._moved_enough(pose) or self._waited_enough(stamp)

    def mark(self, pose: np.ndarray, stamp: float) -> None:
        """A keyframe was made at `pose`: measure from here on."""
        self.last_pose, self.last_stamp = np.array(pose, np.float64), float(stamp)

    def is_keyframe(self, pose: np.ndarray, stamp: float) -> bool:
        """wants() and, if so, mark()."""
        if self.wants(pose, stamp):
            self.mark(pose, stamp)
            return True
        return False

    def _moved_enough(self, pose: np.ndarray) -> bool:
        rel = np.linalg.inv(self.last_pose) @ pose
        cfg = self.config
        # _EPS: a threshold reached exactly must count, whatever arccos rounding does to it
        return (float(np.linalg.norm(rel[:3, 3])) >= cfg.min_distance - _EPS
                or rotation_angle(rel) >= np.deg2rad(cfg.min_rotation_deg) - _EPS)

    def _waited_enough(self, stamp: float) -> bool:
        limit = self.config.max_interval_s
        return limit is not None and self.last_stamp is not None and stamp - self.last_stamp >= limit
