"""Where objects go: sample positions along street frontages and keep them off the roads."""

from __future__ import annotations

import numpy as np

from .roads import RoadGraph

# 7x7 footprint samples: at most ~5 m apart on a 30 m building, so a road crossing a
# footprint is always within a few metres of some sample and the object is rejected.
_FOOTPRINT = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 7), np.linspace(-0.5, 0.5, 7)), -1).reshape(-1, 2)


def frontage(polyline: np.ndarray, rng: np.random.Generator, step: tuple[float, float],
             margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit tangents at random intervals along a polyline, `margin` from each end."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    s_cum = np.r_[0.0, np.cumsum(seg)]
    total = s_cum[-1]
    if total <= 2 * margin:
        return np.zeros((0, 2)), np.zeros((0, 2))
    n = int(total / max(step[0], 1e-3)) + 2
    s = margin + np.cumsum(rng.uniform(*step, n)) - rng.uniform(0, step[0])
    s = s[(s > margin) & (s < total - margin)]
    pts = np.stack([np.interp(s, s_cum, polyline[:, 0]), np.interp(s, s_cum, polyline[:, 1])], 1)
    tan = np.gradient(polyline, axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
    t = np.stack([np.interp(s, s_cum, tan[:, 0]), np.interp(s, s_cum, tan[:, 1])], 1)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return pts, t


def left_normal(tangents: np.ndarray) -> np.ndarray:
    return np.stack([-tangents[:, 1], tangents[:, 0]], 1)


def footprint_clear(roads: RoadGraph, centers: np.ndarray, sizes_xy: np.ndarray, yaws: np.ndarray,
                    clearance: float, keepout: tuple[np.ndarray, float] | None = None) -> np.ndarray:
    """True for each rotated rectangle whose footprint stays `clearance` from every road
    centreline (and outside the keep-out discs, e.g. turning circles at dead ends)."""
    if len(centers) == 0:
        return np.zeros(0, bool)
    local = _FOOTPRINT[None] * sizes_xy[:, None, :]
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    pts = np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1)
    pts = pts + centers[:, None, :2]
    d = roads.distance_to_roads(pts.reshape(-1, 2)).reshape(len(centers), -1).min(axis=1)
    ok = d >= clearance
    if keepout is not None and len(keepout[0]):
        centres, radius = keepout
        dk = np.linalg.norm(pts.reshape(-1, 1, 2) - centres[None], axis=2).min(axis=1)
        ok &= dk.reshape(len(centers), -1).min(axis=1) >= radius
    return ok
