"""The parts of a world that change: parked cars that come and go, moving vehicles, pedestrians.

Everything is a pure function of time so that any scan can be re-simulated exactly, and
two robots passing the same street at different times see different parked cars.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .meshes import boxes, prisms, TRIS_PER_BOX, tris_per_prism


def hash01(*keys: np.ndarray | int) -> np.ndarray:
    """Deterministic uniform [0, 1) from integer keys (splitmix64 mixing), vectorised."""
    h = np.zeros(np.broadcast(*[np.asarray(k) for k in keys]).shape, dtype=np.uint64)
    with np.errstate(over="ignore"):
        for k in keys:
            h = h ^ (np.asarray(k).astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15) + (h << np.uint64(6)) + (h >> np.uint64(2)))
            h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            h = h ^ (h >> np.uint64(31))
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


@dataclass
class DynamicBoxes:
    """Boxes and vertical cylinders present at one instant, ready for the ray caster."""

    centers: np.ndarray
    sizes: np.ndarray
    yaws: np.ndarray
    reflect: np.ndarray
    cyl_bases: np.ndarray
    cyl_heights: np.ndarray
    cyl_radii: np.ndarray
    cyl_reflect: np.ndarray

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v1, f1 = boxes(self.centers, self.sizes, self.yaws)
        v2, f2 = prisms(self.cyl_bases, self.cyl_heights, self.cyl_radii, segments=8)
        verts = np.concatenate([v1, v2]).astype(np.float32)
        faces = np.concatenate([f1, f2 + len(v1)]).astype(np.int32)
        refl = np.r_[np.repeat(self.reflect, TRIS_PER_BOX), np.repeat(self.cyl_reflect, tris_per_prism(8))]
        return verts, faces, refl.astype(np.float32)


def car_dimensions(key: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Length, width, height of the car model drawn from `key`."""
    return 3.8 + 1.6 * hash01(seed, key, 1), 1.7 + 0.3 * hash01(seed, key, 2), 1.4 + 0.5 * hash01(seed, key, 3)


def cars_covering(point_xy: np.ndarray, xy: np.ndarray, yaw: np.ndarray, key: np.ndarray, seed: int,
                  margin: float) -> np.ndarray:
    """Which cars' footprints, grown by `margin`, contain the point (a sensor that would be inside one)."""
    length, width, _ = car_dimensions(key, seed)
    d = point_xy - xy
    along = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
    across = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
    return (np.abs(along) < length / 2 + margin) & (np.abs(across) < width / 2 + margin)


def car_boxes(xy: np.ndarray, z: np.ndarray, yaw: np.ndarray, key: np.ndarray,
              seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each car is a body plus a narrower cabin; its model is drawn from `key`."""
    length, width, height = car_dimensions(key, seed)
    refl = (0.15 + 0.6 * hash01(seed, key, 4)).astype(np.float32)
    body_h = 0.55 * height
    body = np.c_[xy, z + 0.2 + body_h / 2]
    cabin = np.c_[xy, z + 0.2 + body_h + 0.45 * height / 2 - 0.05]
    centers = np.concatenate([body, cabin])
    sizes = np.concatenate([np.c_[length, width, body_h], np.c_[0.55 * length, 0.92 * width, 0.45 * height]])
    return centers, sizes, np.r_[yaw, yaw], np.r_[refl, refl * 0.6]


@dataclass
class ParkingSlots:
    xy: np.ndarray       # (n, 2)
    z: np.ndarray        # (n,) ground height
    yaw: np.ndarray      # (n,)
    period: np.ndarray   # (n,) seconds a parked car typically stays
    phase: np.ndarray    # (n,)
    occupancy: float
    seed: int

    def occupied(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Indices of occupied slots at time t, and the 'visit' key that picks the car model."""
        epoch = np.floor((t + self.phase) / self.period).astype(np.int64)
        slot = np.arange(len(self.xy))
        occ = hash01(self.seed, slot, epoch) < self.occupancy
        return slot[occ], (slot * 100003 + epoch)[occ]


@dataclass
class Movers:
    """Agents following precomputed polylines at constant speed (vehicles, pedestrians)."""

    paths: list[np.ndarray]   # per agent, (m, 2)
    speeds: np.ndarray        # (n,)
    offsets: np.ndarray       # (n,) arc length at t = 0
    bounce: bool              # pedestrians walk back and forth; vehicles drive on

    def __post_init__(self) -> None:
        self._cum = [np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))] for p in self.paths]

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        xy = np.zeros((len(self.paths), 2))
        yaw = np.zeros(len(self.paths))
        for k, (p, c) in enumerate(zip(self.paths, self._cum)):
            total = c[-1]
            s = self.offsets[k] + self.speeds[k] * t
            if self.bounce:
                s = np.mod(s, 2 * total)
                s = 2 * total - s if s > total else s
            else:
                s = np.mod(s, total)
            i = int(np.clip(np.searchsorted(c, s) - 1, 0, len(p) - 2))
            a = (s - c[i]) / max(c[i + 1] - c[i], 1e-9)
            xy[k] = p[i] + a * (p[i + 1] - p[i])
            d = p[i + 1] - p[i]
            yaw[k] = np.arctan2(d[1], d[0])
        return xy, yaw
