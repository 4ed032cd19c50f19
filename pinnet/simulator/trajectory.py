"""Robot trajectories: a route over the street graph with loops and revisits, a smooth
right-hand-lane path along it, a speed profile, and 6-DoF poses at the sensor rate."""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import dijkstra
from scipy.spatial.transform import Rotation

from .roads import RoadGraph

PATH_STEP = 0.1          # metres between samples of the driven path
JUNCTION_TRIM = 6.0      # the path leaves the lane this far before a junction and blends into the next


def plan_route(roads: RoadGraph, rng: np.random.Generator, start: int, length: float,
               shared_routes: list[list[int]], loop_every: tuple[float, float] = (40.0, 140.0),
               min_back: float = 50.0) -> list[int]:
    """Junction sequence of about `length` metres. A random walk that prefers new streets,
    interrupted every `loop_every` metres by a shortest path back to a junction seen at least
    `min_back` metres ago (a loop closure) or, half the time when other robots have routes, to
    one of their junctions, then two streets along that robot's route, forwards or backwards
    (an inter-robot overlap). Dead ends force U-turns, which give opposite-direction revisits."""
    shared_nodes = sorted({n for r in shared_routes for n in r})
    route, arc = [start], [0.0]
    used: set[int] = set()
    total, since, next_loop = 0.0, 0.0, rng.uniform(*loop_every)
    # A robot joining a fleet first heads for the nearest junction another robot drove
    # through, so that robots meet even on short runs.
    if shared_nodes:
        since = next_loop
    while total < length:
        cur = route[-1]
        prev = route[-2] if len(route) > 1 else -1
        if since >= next_loop:
            own = [n for n, a in zip(route, arc) if a <= total - min_back]
            first = len(route) == 1
            toward_other = bool(shared_nodes) and (first or rng.random() < 0.5)
            pool = shared_nodes if toward_other else own
            cands = np.array(sorted(set(pool) - {cur}), dtype=int)
            path = _loop_path(roads, rng, cur, prev, cands)
            if path and toward_other:
                path += _follow_other_robot(shared_routes, path[-1], rng)
            if path:
                for a, b in zip(path[:-1], path[1:]):
                    k = roads.edge_between(a, b)
                    used.add(k)
                    total += roads.lengths[k]
                    route.append(b)
                    arc.append(total)
                since, next_loop = 0.0, rng.uniform(*loop_every)
                continue
            next_loop = since + 20.0  # nothing to return to yet: try again a bit later
        options = [(nb, k) for nb, k in roads.adjacency[cur] if nb != prev] or \
                  [(nb, k) for nb, k in roads.adjacency[cur]]
        w = np.array([1.0 if k in used else 3.0 for _, k in options])
        nb, k = options[int(rng.choice(len(options), p=w / w.sum()))]
        used.add(k)
        total += roads.lengths[k]
        since += roads.lengths[k]
        route.append(nb)
        arc.append(total)
    return route


def _follow_other_robot(routes: list[list[int]], node: int, rng: np.random.Generator, streets: int = 2) -> list[int]:
    """The junctions after `node` on another robot's route, in its direction or against it."""
    hits = [(r, k) for r in routes for k, n in enumerate(r) if n == node]
    r, k = hits[int(rng.integers(len(hits)))]
    step = 1 if rng.random() < 0.5 else -1
    ahead = r[k + step::step][:streets] if step > 0 else r[max(k - streets, 0):k][::-1]
    return ahead


def _loop_path(roads: RoadGraph, rng: np.random.Generator, cur: int, prev: int, cands: np.ndarray) -> list[int]:
    if len(cands) == 0:
        return []
    lengths = roads.lengths.copy()
    if prev >= 0:
        # Not straight back the way we came when another way exists: loops, not out-and-backs.
        lengths[roads.edge_between(cur, prev)] = 1e6
    dist, pred = dijkstra(roads.weights(lengths), indices=cur, return_predecessors=True)
    d = dist[cands]
    ok = np.isfinite(d)
    if not ok.any():
        return []
    cands, d = cands[ok], d[ok]
    target = int(cands[np.argmin(d)]) if rng.random() < 0.7 else int(rng.choice(cands))
    path = [target]
    while path[-1] != cur:
        path.append(int(pred[path[-1]]))
    return path[::-1]


def _resample(points: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-6]
    points = points[keep]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]
    q = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(q, s, points[:, 0]), np.interp(q, s, points[:, 1])], 1)


def _unit_tangents(p: np.ndarray) -> np.ndarray:
    t = np.gradient(p, axis=0)
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)


def lane_path(roads: RoadGraph, route: list[int], rng: np.random.Generator, lane: float, jitter: float) -> np.ndarray:
    """The driven path: each street in its right-hand lane (offset jittered per traversal, so
    revisits come with a lateral offset), joined at junctions by cubic Bezier blends; a U-turn
    at a dead end becomes a turning loop."""
    pieces: list[np.ndarray] = []
    legs = list(zip(route[:-1], route[1:]))
    for i, (a, b) in enumerate(legs):
        p = _resample(roads.oriented_polyline(a, b), 0.5)
        tan = _unit_tangents(p)
        off = lane + rng.uniform(-jitter, jitter)
        q = p + np.stack([tan[:, 1], -tan[:, 0]], 1) * off
        length = roads.lengths[roads.edge_between(a, b)]
        trim = min(JUNCTION_TRIM, length / 3)
        n_trim = int(trim / 0.5)
        lo = n_trim if i > 0 else 0
        hi = len(q) - n_trim if i < len(legs) - 1 else len(q)
        pieces.append(q[lo:hi])
    out = [pieces[0]]
    for nxt in pieces[1:]:
        a_pt, b_pt = out[-1][-1], nxt[0]
        ta = _unit_tangents(out[-1][-3:])[-1]
        tb = _unit_tangents(nxt[:3])[0]
        L = 0.55 * max(np.linalg.norm(b_pt - a_pt), JUNCTION_TRIM)
        t = np.linspace(0, 1, 40)[1:-1, None]
        c1, c2 = a_pt + ta * L, b_pt - tb * L
        blend = (1 - t) ** 3 * a_pt + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t ** 2 * c2 + t ** 3 * b_pt
        out += [blend, nxt]
    return _resample(np.concatenate(out), PATH_STEP)


def speed_profile(path: np.ndarray, v_max: float, a_lat: float = 2.0, accel: float = 1.2,
                  decel: float = 2.0) -> np.ndarray:
    """Speed at each path sample: cruise, slower in curves, limited acceleration, from rest."""
    tan = _unit_tangents(path)
    heading = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
    kappa = np.abs(np.gradient(heading, PATH_STEP))
    kappa = np.convolve(kappa, np.ones(21) / 21, mode="same")
    v = np.minimum(v_max, np.sqrt(a_lat / np.maximum(kappa, 1e-6)))
    v[0] = 0.0
    # Forward pass (acceleration) and backward pass (braking) on v^2, which is linear in s.
    v2 = v ** 2
    for i in range(1, len(v2)):
        v2[i] = min(v2[i], v2[i - 1] + 2 * accel * PATH_STEP)
    for i in range(len(v2) - 2, -1, -1):
        v2[i] = min(v2[i], v2[i + 1] + 2 * decel * PATH_STEP)
    return np.sqrt(v2)


def sample_times(speed: np.ndarray, frames: int, rate_hz: float) -> np.ndarray | None:
    """Arc length (m) at each frame time, or None when the path is too short for `frames`."""
    v_mid = np.maximum(0.5 * (speed[1:] + speed[:-1]), 0.05)
    t = np.r_[0.0, np.cumsum(PATH_STEP / v_mid)]
    t_frames = np.arange(frames) / rate_hz
    if t_frames[-1] > t[-1]:
        return None
    s = np.arange(len(speed)) * PATH_STEP
    return np.interp(t_frames, t, s)


def poses_along(path: np.ndarray, s: np.ndarray, ground_height, ground_gradient, mount_height: float,
                rng: np.random.Generator, rate_hz: float) -> np.ndarray:
    """World-from-lidar 4x4 poses: heading along the path, roll and pitch following the
    terrain slope plus a body wobble (suspension), height = ground + mount."""
    idx = np.arange(len(path)) * PATH_STEP
    xy = np.stack([np.interp(s, idx, path[:, 0]), np.interp(s, idx, path[:, 1])], 1)
    tan = _unit_tangents(path)
    # Heading from a short look-ahead keeps it smooth between path samples.
    t = np.stack([np.interp(s, idx, tan[:, 0]), np.interp(s, idx, tan[:, 1])], 1)
    yaw = np.arctan2(t[:, 1], t[:, 0])
    grad = ground_gradient(xy)
    fwd = np.stack([np.cos(yaw), np.sin(yaw)], 1)
    left = np.stack([-np.sin(yaw), np.cos(yaw)], 1)
    slope_fwd = np.einsum("ij,ij->i", grad, fwd)
    slope_left = np.einsum("ij,ij->i", grad, left)
    time = np.arange(len(s)) / rate_hz
    amp = np.deg2rad(rng.uniform(0.3, 0.8, 2))
    freq = rng.uniform(0.3, 1.2, 2)
    ph = rng.uniform(0, 2 * np.pi, 2)
    pitch = -np.arctan(slope_fwd) + amp[0] * np.sin(2 * np.pi * freq[0] * time + ph[0])
    roll = np.arctan(slope_left) + amp[1] * np.sin(2 * np.pi * freq[1] * time + ph[1])
    T = np.tile(np.eye(4), (len(s), 1, 1))
    T[:, :3, :3] = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], 1)).as_matrix()
    T[:, :2, 3] = xy
    T[:, 2, 3] = ground_height(xy) + mount_height
    return T


def drifting_odometry(poses: np.ndarray, drift: float, rng: np.random.Generator) -> np.ndarray:
    """Dead-reckoned poses whose relative motions carry the errors wheel or visual odometry
    has: a constant scale error and random walks in heading (and, smaller, roll/pitch).
    The magnitudes are set from `drift` (fraction of distance, e.g. 0.01 = 1 %) for a
    ~200 m segment; the realised drift is measured and reported, not assumed."""
    rel = np.linalg.inv(poses[:-1]) @ poses[1:]
    step = np.linalg.norm(rel[:, :3, 3], axis=1)
    scale = 1.0 + rng.choice([-1.0, 1.0]) * 0.7 * drift
    sigma_yaw = 0.7 * drift * np.sqrt(3.0 / 200.0)  # rad per sqrt(m)
    n = len(rel)
    rot_noise = rng.normal(size=(n, 3)) * np.sqrt(step)[:, None] * np.array([0.2, 0.2, 1.0]) * sigma_yaw
    noisy = rel.copy()
    noisy[:, :3, 3] *= scale
    noisy[:, :3, :3] = noisy[:, :3, :3] @ Rotation.from_rotvec(rot_noise).as_matrix()
    out = np.empty_like(poses)
    out[0] = poses[0]
    for i in range(n):  # composition is inherently sequential; n is the frame count, not points
        out[i + 1] = out[i] @ noisy[i]
    return out
