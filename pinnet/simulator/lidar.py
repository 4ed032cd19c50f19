"""Ray casting a world with open3d's RaycastingScene, then the sensor's imperfections.

The static world is one scene built once; the movable objects near the sensor go into a
small second scene rebuilt per scan (a few thousand triangles, about a millisecond), and
each ray keeps the nearer of its two hits.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from .sensors import SensorProfile
from .world import World


class _Scene:
    def __init__(self, meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.reflect: list[np.ndarray] = []
        for verts, faces, refl in meshes:
            if len(faces) == 0:
                continue
            gid = self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(verts, np.float32)),
                                           o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
            assert gid == len(self.reflect)
            self.reflect.append(refl)
        offsets = np.cumsum([0] + [len(r) for r in self.reflect])
        self._offsets = offsets[:-1]
        self._reflect = np.concatenate(self.reflect) if self.reflect else np.zeros(1, np.float32)

    @property
    def empty(self) -> bool:
        return not self.reflect

    def cast(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hit distance (inf = miss), surface normal and reflectivity for each ray."""
        ans = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        gid = ans["geometry_ids"].numpy()
        pid = ans["primitive_ids"].numpy()
        refl = np.zeros(len(t), np.float32)
        refl[hit] = self._reflect[self._offsets[gid[hit]] + pid[hit]]
        return t, ans["primitive_normals"].numpy(), refl


class LidarSimulator:
    def __init__(self, world: World, sensor: SensorProfile) -> None:
        self.world, self.sensor = world, sensor
        self.static = _Scene([b.arrays() for b in world.batches.values()])

    def static_distance(self, positions: np.ndarray) -> np.ndarray:
        """Distance from each position to the nearest static surface (clearance checks)."""
        return self.static.scene.compute_distance(o3d.core.Tensor(positions.astype(np.float32))).numpy()

    def scan(self, T_world_lidar: np.ndarray, t: float, frame: int, rng: np.random.Generator) -> np.ndarray:
        """One scan in the sensor frame: (N, 4) float32 x, y, z, intensity in [0, 1]."""
        s = self.sensor
        d_sensor = s.directions(frame, rng).astype(np.float32)
        R, origin = T_world_lidar[:3, :3].astype(np.float32), T_world_lidar[:3, 3].astype(np.float32)
        d_world = d_sensor @ R.T
        rays = np.empty((len(d_sensor), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = d_world
        t_hit, normal, refl = self.static.cast(rays)
        dyn = _Scene([self.world.dynamic_at(t, origin[:2].astype(float), s.max_range).mesh()])
        if not dyn.empty:
            t2, n2, r2 = dyn.cast(rays)
            nearer = t2 < t_hit
            t_hit = np.where(nearer, t2, t_hit)
            normal[nearer], refl[nearer] = n2[nearer], r2[nearer]
        return self._returns(d_sensor, d_world, t_hit, normal, refl, rng)

    def _returns(self, d_sensor: np.ndarray, d_world: np.ndarray, t_hit: np.ndarray, normal: np.ndarray,
                 refl: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        s = self.sensor
        cos_inc = np.abs(np.einsum("ij,ij->i", normal, d_world))
        r_frac = t_hit / s.max_range
        # Returns get lost at random, more often at grazing incidence, on dark surfaces and near
        # the range limit: the holes real scans have.
        p_drop = (s.dropout + 0.5 * (cos_inc < 0.08) + 0.6 * np.clip((r_frac - 0.75) / 0.25, 0, 1)
                  * (1.2 - refl))
        keep = np.isfinite(t_hit) & (t_hit >= s.min_range) & (t_hit <= s.max_range) & (rng.random(len(t_hit)) >= p_drop)
        rng_noisy = t_hit[keep] + rng.normal(0.0, s.range_noise, int(keep.sum())).astype(np.float32)
        pts = d_sensor[keep] * rng_noisy[:, None]
        intensity = refl[keep] * (0.35 + 0.65 * cos_inc[keep]) * (1.0 - 0.35 * r_frac[keep])
        intensity = np.clip(intensity + rng.normal(0.0, 0.02, len(intensity)), 0.0, 1.0)
        return np.c_[pts, intensity].astype(np.float32)
