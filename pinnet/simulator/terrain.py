"""Uneven ground: rolling hills plus small bumps, with curbs raised beside the roads."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .roads import RoadGraph


@dataclass
class Terrain:
    """Height z(x, y) as a sum of plane waves; cheap to evaluate anywhere, exactly reproducible."""

    wave_dirs: np.ndarray     # (k, 2) unit vectors
    wave_numbers: np.ndarray  # (k,) 2*pi / wavelength
    amplitudes: np.ndarray    # (k,)
    phases: np.ndarray        # (k,)

    @classmethod
    def random(cls, rng: np.random.Generator, hill_amplitude: float, bump_amplitude: float) -> "Terrain":
        hills = 4
        bumps = 6
        ang = rng.uniform(0, 2 * np.pi, hills + bumps)
        wavelength = np.r_[rng.uniform(150.0, 500.0, hills), rng.uniform(4.0, 15.0, bumps)]
        amp = np.r_[rng.dirichlet(np.ones(hills)) * hill_amplitude, np.full(bumps, bump_amplitude / np.sqrt(bumps))]
        return cls(np.stack([np.cos(ang), np.sin(ang)], 1), 2 * np.pi / wavelength, amp,
                   rng.uniform(0, 2 * np.pi, hills + bumps))

    def height(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, float)
        phase = (xy @ self.wave_dirs.T) * self.wave_numbers + self.phases
        return np.sin(phase) @ self.amplitudes

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, float)
        phase = (xy @ self.wave_dirs.T) * self.wave_numbers + self.phases
        return (np.cos(phase) * self.amplitudes * self.wave_numbers) @ self.wave_dirs


def ground_mesh(terrain: Terrain, roads: RoadGraph, lo: np.ndarray, hi: np.ndarray, spacing: float,
                curb_height: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Regular-grid heightfield over [lo, hi]; returns verts, faces and a per-face reflectivity
    (asphalt is darker than sidewalks and grass, as in real intensity images)."""
    xs = np.arange(lo[0], hi[0] + spacing, spacing)
    ys = np.arange(lo[1], hi[1] + spacing, spacing)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    xy = np.stack([gx.ravel(), gy.ravel()], 1)
    off_road = roads.distance_to_roads(xy) > roads.half_width
    z = terrain.height(xy) + curb_height * off_road
    verts = np.c_[xy, z]
    nx, ny = len(xs), len(ys)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    face_off_road = off_road[faces].any(axis=1)
    reflect = np.where(face_off_road, 0.30, 0.12).astype(np.float32)
    return verts, faces, reflect
