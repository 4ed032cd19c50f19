"""Two traversals of the same streets of a simulated world, for tests, tuning and the
benchmark: a *map* drive (accumulated into a point-cloud map with its exact poses) and *query*
drives over the same route, in the other direction (the other lane) or the same direction
with a lateral offset, at another time of day (parked cars and traffic differ).

World seeds 100-199 are for tuning and 200-399 for the held-out evaluation
(:mod:`pinnet.training.splits`); the callers pick them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MOUNT_HEIGHT = 1.73   # m, KITTI's HDL-64E


@dataclass(frozen=True)
class Drive:
    poses: np.ndarray      # (n, 4, 4) world-from-lidar
    reverse: bool          # driven against the map drive's direction
    lane: float            # m right of the street centreline, in the drive's own direction


def route(world, length: float, seed: int, start: int | None = None) -> list[int]:
    """A junction sequence of about ``length`` m over ``world``'s streets (no revisit steering)."""
    from pinnet.simulator.trajectory import plan_route

    rng = np.random.default_rng([world.seed, 0x10C, seed])
    pool = np.flatnonzero(world.roads.degree >= 2)
    first = int(rng.choice(pool)) if start is None else int(start)
    return plan_route(world.roads, rng, first, length, [], loop_every=(1e9, 1e9))


def drive(world, junctions: list[int], lane: float, spacing: float, seed: int, reverse: bool = False,
          jitter: float = 0.0) -> Drive:
    """Poses every ``spacing`` m along ``junctions`` (reversed when ``reverse``) in the lane
    ``lane`` m right of the centreline (``jitter``: +- per street)."""
    from pinnet.simulator.trajectory import PATH_STEP, lane_path, poses_along

    rng = np.random.default_rng([world.seed, 0xD21, seed])
    j = junctions[::-1] if reverse else junctions
    path = lane_path(world.roads, j, rng, lane=lane, jitter=jitter)
    s = np.arange(0.0, (len(path) - 1) * PATH_STEP, spacing)
    poses = poses_along(path, s, world.ground_height, world.terrain.gradient, MOUNT_HEIGHT, rng, 10.0)
    return Drive(poses, reverse, lane)


class Scanner:
    """Casts scans of one world; ``time_offset`` shifts the traffic (another time of day)."""

    def __init__(self, world, sensor: str = "hdl64", seed: int = 0) -> None:
        from pinnet.simulator import sensor_profile
        from pinnet.simulator.lidar import LidarSimulator

        self.world, self.seed = world, seed
        self.lidar = LidarSimulator(world, sensor_profile(sensor))

    def scan(self, T_world_lidar: np.ndarray, index: int, time: float) -> np.ndarray:
        rng = np.random.default_rng([self.world.seed, 0x5CA, self.seed, index])
        return self.lidar.scan(T_world_lidar, time, index, rng)

    def scans(self, poses: np.ndarray, time_offset: float = 0.0):
        """(scan, pose) for every pose, cast on demand."""
        for i, T in enumerate(poses):
            yield self.scan(T, i, time_offset + 0.1 * i), T


def distance_to_drive(points_xy: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Distance (m) in the plane from each point to the nearest pose of a drive."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(poses[:, :2, 3]).query(np.asarray(points_xy)[:, :2])
    return d


def scaled_town(seed: int, cols: int, rows: int, style: str = "town"):
    """A grid-layout world (town or industrial) with ``cols`` x ``rows`` junctions instead of
    the style's default, for maps of a square kilometre and more.

    ``World`` reads its style parameters once, in its constructor, from the style name; this
    subclass intercepts that assignment (a data descriptor wins over the instance attribute)
    and enlarges the grid. Everything else -- streets, buildings, traffic -- is the style's own.
    """
    import dataclasses

    from pinnet.simulator import World

    class _ScaledWorld(World):
        @property
        def style(self):
            return self._scaled_style

        @style.setter
        def style(self, params):
            if params.layout != "grid":
                raise ValueError(f"style {params.name!r} has no street grid to enlarge")
            self._scaled_style = dataclasses.replace(params, grid_cols=cols, grid_rows=rows)

    return _ScaledWorld(seed, style)


def serpentine_route(world, rows: list[int]) -> list[int]:
    """Junctions driving the given grid rows (0 = southernmost) one after another, alternately
    west-east and east-west, joined by shortest paths: a drive that covers a band of the grid."""
    from scipy.sparse.csgraph import dijkstra

    # Grid junctions come column-major from the generator; rank them by y within each column.
    cols = world.style.grid_cols
    n_grid = world.style.grid_cols * world.style.grid_rows
    grid = np.arange(n_grid).reshape(cols, world.style.grid_rows)
    targets = []
    for k, r in enumerate(rows):
        line = [int(grid[c, r]) for c in range(cols)]
        targets += line if k % 2 == 0 else line[::-1]
    dist, pred = dijkstra(world.roads.weights(), indices=targets, return_predecessors=True)
    path = [targets[0]]
    for a, b in zip(range(len(targets) - 1), targets[1:]):
        if not np.isfinite(dist[a, b]):
            continue
        leg = [b]
        while leg[-1] != targets[a]:
            leg.append(int(pred[a, leg[-1]]))
        path += leg[::-1][1:]
    return path
