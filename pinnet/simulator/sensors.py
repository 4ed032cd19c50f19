"""LiDAR sensor profiles: beam patterns, noise, dropout and range limits.

Elevations follow the public data sheets of the sensors each profile imitates; the
numbers are approximations, not calibrations of a particular unit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class SensorProfile:
    name: str
    description: str
    elevations_deg: tuple[float, ...]   # one per beam, spinning sensors; empty for patterned ones
    azimuth_steps: int                  # columns per revolution (spinning) or points per frame (pattern)
    max_range: float
    min_range: float
    range_noise: float                  # 1-sigma, metres
    dropout: float                      # fraction of returns lost at random
    rate_hz: float = 10.0
    pattern: str = "spinning"           # "spinning" or "rosette"
    fov_deg: tuple[float, float] = (-7.0, 52.0)  # rosette elevation limits

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    def directions(self, frame: int, rng: np.random.Generator) -> np.ndarray:
        """Unit ray directions (R, 3) in the sensor frame for one frame."""
        if self.pattern == "rosette":
            return self._rosette(frame)
        el = np.deg2rad(np.asarray(self.elevations_deg))
        # Spinning sensors do not start each revolution at the same azimuth.
        az = (np.arange(self.azimuth_steps) + rng.random()) * (2 * np.pi / self.azimuth_steps)
        ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
        d = np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None], np.broadcast_to(se, (len(el), len(az)))], -1)
        return d.reshape(-1, 3)

    def _rosette(self, frame: int) -> np.ndarray:
        """Non-repetitive scanning (Livox Mid-360-like): several scan lines sweep azimuth while
        their elevation oscillates at a frequency incommensurate with the sweep, so the pattern
        never repeats and coverage fills in over time."""
        n = self.azimuth_steps
        tau = (frame * n + np.arange(n)) / (n * self.rate_hz)
        lines = 4
        line = np.arange(n) % lines
        az = 2 * np.pi * (tau * 2.0 * self.rate_hz * 0.5 + line / lines + np.sqrt(2.0) * tau * 0.37)
        lo, hi = np.deg2rad(self.fov_deg[0]), np.deg2rad(self.fov_deg[1])
        mid, amp = (lo + hi) / 2, (hi - lo) / 2
        el = mid + amp * np.sin(2 * np.pi * tau * 317.0 * (1 + 0.13 * line) + np.pi * (np.sqrt(5) - 1) * frame)
        ce = np.cos(el)
        return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], 1)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["beams"] = self.beams
        return d


def _hdl64_elevations() -> tuple[float, ...]:
    # Two laser blocks: the upper one denser (about 1/3 deg), the lower one about 1/2 deg.
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.9, 32)
    return tuple(np.round(np.r_[upper, lower], 3).tolist())


SENSORS: dict[str, SensorProfile] = {
    p.name: p for p in (
        SensorProfile("hdl64", "Velodyne HDL-64E-like: 64 non-uniform beams, +2 to -24.9 deg (KITTI)",
                      _hdl64_elevations(), 1800, 120.0, 2.5, 0.02, 0.02),
        SensorProfile("os1-64", "Ouster OS1-64-like: 64 uniform beams over +-16.6 deg, 1024 columns",
                      tuple(np.round(np.linspace(16.6, -16.6, 64), 3).tolist()), 1024, 120.0, 0.8, 0.015, 0.015),
        SensorProfile("hdl32", "Velodyne HDL-32E-like: 32 uniform beams, +10.67 to -30.67 deg",
                      tuple(np.round(np.linspace(10.67, -30.67, 32), 3).tolist()), 1800, 100.0, 1.0, 0.02, 0.02),
        SensorProfile("vlp16", "Velodyne VLP-16-like: 16 beams over +-15 deg, 2 deg apart",
                      tuple(np.linspace(15.0, -15.0, 16).tolist()), 1800, 100.0, 1.0, 0.03, 0.02),
        SensorProfile("livox-mid360", "Livox Mid-360-like non-repetitive pattern, -7 to +52 deg, 20k pts/frame",
                      (), 20000, 70.0, 0.2, 0.02, 0.01, pattern="rosette"),
    )
}


def sensor_profile(name: str) -> SensorProfile:
    try:
        return SENSORS[name]
    except KeyError:
        raise ValueError(f"unknown sensor {name!r}; choose one of {', '.join(SENSORS)}") from None
