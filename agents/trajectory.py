"""The per-frame odometry log and the `--trajectory-out` files built from it.

The log (`odometry.log` in the outbox folder, one line per processed input frame:
`frame_index stamp` + 12 floats odom-from-lidar) survives restarts like the outbox does, so
the trajectory files of a resumed run still cover every frame once.

`--trajectory-out DIR` writes, for the replay to turn the server's keyframe poses into one
pose per input frame:

    DIR/<robot>/odometry.txt    KITTI, 12 floats per processed input frame: odom-from-lidar
    DIR/<robot>/frames.txt      `frame_index stamp` per line, the frame of each odometry.txt line
    DIR/<robot>/keyframes.txt   `seq frame_index` per keyframe
    DIR/<robot>/agent.json      counts, the last map_from_odom / merged state, the final map pose
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .outbox import KeyframeRecord, atomic_write

__all__ = ["FrameLog", "FramePose", "write_trajectory"]


@dataclass(frozen=True)
class FramePose:
    index: int
    stamp: float
    odom_pose: np.ndarray


class FrameLog:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._file = None

    def read(self) -> list[FramePose]:
        out: list[FramePose] = []
        if not self.path.is_file():
            return out
        for line in self.path.read_text().splitlines(keepends=True):
            words = line.split()
            if not line.endswith("\n") or len(words) != 14:
                continue  # cut short by a crash
            pose = np.eye(4)
            pose[:3] = np.array(words[2:], np.float64).reshape(3, 4)
            out.append(FramePose(int(words[0]), float(words[1]), pose))
        return out

    def keep_before(self, frame_index: int) -> None:
        """Drop frames >= frame_index (a resumed run processes them again)."""
        kept = [f for f in self.read() if f.index < frame_index]
        atomic_write(self.path, "".join(_line(f) for f in kept).encode())

    def append(self, index: int, stamp: float, odom_pose: np.ndarray) -> None:
        if self._file is None:
            self._file = open(self.path, "a")
        self._file.write(_line(FramePose(index, stamp, odom_pose)))
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _line(f: FramePose) -> str:
    return f"{f.index} {f.stamp!r} " + " ".join(repr(float(v)) for v in f.odom_pose[:3].ravel()) + "\n"


def write_trajectory(out_dir: Path, robot: str, frames: list[FramePose], keyframes: list[KeyframeRecord],
                     summary: dict) -> Path:
    """Write the --trajectory-out files for one robot; returns DIR/<robot>."""
    folder = Path(out_dir) / robot
    folder.mkdir(parents=True, exist_ok=True)
    odometry = "".join(" ".join(repr(float(v)) for v in f.odom_pose[:3].ravel()) + "\n" for f in frames)
    atomic_write(folder / "odometry.txt", odometry.encode(), fsync=False)
    atomic_write(folder / "frames.txt", "".join(f"{f.index} {f.stamp!r}\n" for f in frames).encode(), fsync=False)
    atomic_write(folder / "keyframes.txt", "".join(f"{k.seq} {k.frame_index}\n" for k in keyframes).encode(),
                 fsync=False)
    atomic_write(folder / "agent.json", (json.dumps(summary, indent=1) + os.linesep).encode(), fsync=False)
    return folder
