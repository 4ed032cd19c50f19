"""A procedural world, deterministic from its seed: street graph, terrain, static objects
and the time-varying traffic. Meshes only; casting rays is `lidar.py`'s job."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import roads as road_gen
from .meshes import MeshBatch, TRIS_PER_BLOB, TRIS_PER_BOX, blobs, boxes, prisms, tris_per_prism
from .placement import footprint_clear, frontage, left_normal
from .roads import RoadGraph
from .styles import StyleParams, style_params
from .terrain import Terrain, ground_mesh
from .traffic import DynamicBoxes, Movers, ParkingSlots, car_boxes, cars_covering, hash01

GROUND_SPACING = 1.0      # heightfield grid, metres
GROUND_MARGIN = 90.0      # terrain beyond the outermost road (a LiDAR sees the ground to ~70 m)


@dataclass
class Footprints:
    """Top-down outlines for the picture: rotated rectangles and circles per class."""

    rects: dict[str, list[np.ndarray]] = field(default_factory=dict)    # class -> [(n, 5) cx, cy, w, d, yaw]
    circles: dict[str, list[np.ndarray]] = field(default_factory=dict)  # class -> [(n, 3) cx, cy, r]

    def add_rects(self, cls: str, c: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> None:
        self.rects.setdefault(cls, []).append(np.c_[c[:, :2], size[:, :2], yaw])

    def add_circles(self, cls: str, c: np.ndarray, r: np.ndarray) -> None:
        self.circles.setdefault(cls, []).append(np.c_[c[:, :2], r])


class World:
    def __init__(self, seed: int, style: str = "town") -> None:
        self.seed = int(seed)
        self.style: StyleParams = style_params(style)
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x57]))
        self.roads = self._make_roads()
        lo, hi = self.roads.bounds()
        self.lo, self.hi = lo - GROUND_MARGIN, hi + GROUND_MARGIN
        self.terrain = Terrain.random(self._rng, self.style.hill_amplitude, self.style.bump_amplitude)
        self.footprints = Footprints()
        self.batches: dict[str, MeshBatch] = {}
        # Keep-out discs at dead ends leave room to turn around.
        de = self.roads.dead_ends
        self._keepout = (self.roads.nodes[de], self.roads.half_width + 9.0)
        self._occupancy = _Occupancy(self.lo, self.hi, cell=2.0)
        self._build_static()
        self.parking = self._make_parking()
        self.vehicles = self._make_vehicles()
        self.pedestrians = self._make_pedestrians()

    # ---------------------------------------------------------------- layout
    def _make_roads(self) -> RoadGraph:
        s, rng = self.style, self._rng
        if s.layout == "grid":
            return road_gen.grid_graph(rng, s.grid_cols, s.grid_rows, s.spacing, s.jitter, s.bend,
                                       s.curved_fraction, s.prune, s.spurs, s.spur_length, s.half_width)
        return road_gen.organic_graph(rng, s.organic_extent, s.organic_spacing, s.prune, s.bend, s.spurs,
                                      s.spur_length, s.half_width)

    def ground_height(self, xy: np.ndarray) -> np.ndarray:
        """Road-surface height (no curb): what a wheel rolls on."""
        return self.terrain.height(xy)

    def _batch(self, name: str) -> MeshBatch:
        return self.batches.setdefault(name, MeshBatch(name))

    def _sides(self):
        """Every (edge polyline, side) pair: +1 is the left of the edge's direction."""
        for p in self.roads.polylines:
            for side in (1.0, -1.0):
                yield p, side

    # ---------------------------------------------------------------- static objects
    def _build_static(self) -> None:
        s = self.style
        v, f, r = ground_mesh(self.terrain, self.roads, self.lo, self.hi, GROUND_SPACING, s.curb_height)
        self._batch("ground").add((v, f), r)
        self._buildings()
        self._street_trees()
        self._poles()
        self._walls_and_fences()
        if s.hedge_prob > 0:
            self._hedges()
        self._scattered()

    def _buildings(self) -> None:
        s, rng = self.style, self._rng
        centers, sizes, yaws = [], [], []
        for poly, side in self._sides():
            if rng.random() > s.building_prob:
                continue
            pts, tan = frontage(poly, rng, (s.building_frontage[0] + s.building_gap[0],
                                             s.building_frontage[1] * 0.8 + s.building_gap[1] * 0.5),
                                margin=s.half_width + s.sidewalk)
            n = len(pts)
            if n == 0:
                continue
            w = rng.uniform(*s.building_frontage, n)
            d = rng.uniform(*s.building_depth, n)
            h = rng.uniform(*s.building_height, n) * np.where(rng.random(n) < 0.1, 1.8, 1.0)
            off = s.half_width + s.sidewalk + rng.uniform(*s.building_setback, n) + d / 2
            c = pts + side * left_normal(tan) * off[:, None]
            yaw = np.arctan2(tan[:, 1], tan[:, 0])
            centers.append(c)
            sizes.append(np.c_[w, d, h])
            yaws.append(yaw)
            # A wing behind some buildings gives L-shapes and courtyards.
            wing = rng.random(n) < 0.35
            if wing.any():
                k = np.flatnonzero(wing)
                ww, wd = w[k] * rng.uniform(0.3, 0.6, len(k)), d[k] * rng.uniform(0.5, 1.0, len(k))
                lat = rng.choice([-1.0, 1.0], len(k)) * (w[k] - ww) / 2
                back = side * (d[k] / 2 + wd / 2 - 0.5)
                cw = c[k] + tan[k] * lat[:, None] + side * left_normal(tan[k]) * back[:, None] * 1.0
                centers.append(cw)
                sizes.append(np.c_[ww, wd, h[k] * rng.uniform(0.4, 1.0, len(k))])
                yaws.append(yaw[k])
        if not centers:
            return
        c, sz, yw = np.concatenate(centers), np.concatenate(sizes), np.concatenate(yaws)
        ok = footprint_clear(self.roads, c, sz[:, :2], yw, s.half_width + s.sidewalk, self._keepout)
        c, sz, yw = c[ok], sz[ok], yw[ok]
        z0 = self.terrain.height(c[:, :2]) - 1.0  # sink foundations so slopes leave no gap
        centers3 = np.c_[c, z0 + (sz[:, 2] + 1.0) / 2]
        sizes3 = np.c_[sz[:, :2], sz[:, 2] + 1.0]
        self._batch("building").add(boxes(centers3, sizes3, yw), rng.uniform(0.2, 0.7, len(c)), TRIS_PER_BOX)
        self.footprints.add_rects("building", c, sz, yw)
        self._occupancy.mark(c, sz[:, :2], yw)

    def _trees(self, xy: np.ndarray, max_canopy: float) -> None:
        """Trunks plus canopies of separate leaf clumps: gaps between clumps let rays through,
        so vegetation is partly see-through as in real scans."""
        rng, n = self._rng, len(xy)
        if n == 0:
            return
        ground = self.terrain.height(xy)
        trunk_h = rng.uniform(3.0, 5.0, n)
        trunk_r = rng.uniform(0.12, 0.3, n)
        self._batch("vegetation").add(prisms(np.c_[xy, ground - 0.2], trunk_h + 0.5, trunk_r, 8),
                                      rng.uniform(0.3, 0.5, n), tris_per_prism(8))
        canopy_r = rng.uniform(1.5, max_canopy, n)
        canopy_h = canopy_r * rng.uniform(0.8, 1.6, n)
        clumps = rng.integers(14, 30, n)
        tree = np.repeat(np.arange(n), clumps)
        m = len(tree)
        u = rng.normal(size=(m, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        rad = rng.uniform(0.3, 1.0, m)[:, None] ** (1 / 3)
        local = u * rad * np.c_[canopy_r[tree], canopy_r[tree], canopy_h[tree]]
        base = np.c_[xy[tree], ground[tree] + trunk_h[tree] + canopy_h[tree]]
        clump_r = rng.uniform(0.35, 0.9, (m, 1)) * np.array([[1.0, 1.0, 0.7]])
        self._batch("vegetation").add(blobs(base + local, clump_r, rng.uniform(0, np.pi, m)),
                                      rng.uniform(0.35, 0.6, m), TRIS_PER_BLOB)
        self.footprints.add_circles("tree", np.c_[xy, ground], canopy_r)

    def _street_trees(self) -> None:
        s, rng = self.style, self._rng
        xy = []
        for poly, side in self._sides():
            if rng.random() > s.street_tree_prob:
                continue
            pts, tan = frontage(poly, rng, s.tree_spacing, margin=s.half_width + 6.0)
            xy.append(pts + side * left_normal(tan) * (s.half_width + s.sidewalk * 0.6 + 0.8))
        if xy:
            xy = np.concatenate(xy)
            ok = footprint_clear(self.roads, xy, np.full((len(xy), 2), 0.5), np.zeros(len(xy)),
                                 s.half_width + 1.0, self._keepout)
            # Canopies over the road stay narrow so their lowest leaves clear a sensor mast.
            self._trees(xy[ok], max_canopy=3.0)

    def _poles(self) -> None:
        s, rng = self.style, self._rng
        xy = []
        for poly in self.roads.polylines:
            side = rng.choice([-1.0, 1.0])
            pts, tan = frontage(poly, rng, s.pole_spacing, margin=s.half_width + 4.0)
            xy.append(pts + side * left_normal(tan) * (s.half_width + 0.6))
        xy = np.concatenate(xy) if xy else np.zeros((0, 2))
        ok = footprint_clear(self.roads, xy, np.full((len(xy), 2), 0.2), np.zeros(len(xy)), s.half_width + 0.4,
                             self._keepout)
        xy = xy[ok]
        n = len(xy)
        z = self.terrain.height(xy)
        heights = rng.uniform(5.0, 9.0, n)
        self._batch("pole").add(prisms(np.c_[xy, z - 0.2], heights, rng.uniform(0.08, 0.16, n), 8),
                                rng.uniform(0.5, 0.8, n), tris_per_prism(8))
        self.footprints.add_circles("pole", np.c_[xy, z], np.full(n, 0.3))

    def _walls_and_fences(self) -> None:
        s, rng = self.style, self._rng
        line = s.half_width + s.sidewalk - 0.2
        for kind, prob in (("wall", s.wall_prob), ("fence", s.fence_prob)):
            c_all, len_all, yaw_all = [], [], []
            for poly, side in self._sides():
                if rng.random() > prob:
                    continue
                pts, tan = frontage(poly, rng, (25.0, 60.0), margin=s.half_width + s.sidewalk + 2.0)
                length = rng.uniform(10.0, 24.0, len(pts))
                c_all.append(pts + side * left_normal(tan) * (line + 0.3))
                len_all.append(length)
                yaw_all.append(np.arctan2(tan[:, 1], tan[:, 0]))
            if not c_all:
                continue
            c, length, yaw = np.concatenate(c_all), np.concatenate(len_all), np.concatenate(yaw_all)
            ok = footprint_clear(self.roads, c, np.c_[length, np.full(len(c), 0.4)], yaw, s.half_width + 1.0,
                                 self._keepout)
            c, length, yaw = c[ok], length[ok], yaw[ok]
            n = len(c)
            z = self.terrain.height(c)
            if kind == "wall":
                h = rng.uniform(1.0, 2.8, n)
                self._batch("wall").add(boxes(np.c_[c, z + h / 2 - 0.3], np.c_[length, np.full(n, 0.3), h + 0.6], yaw),
                                        rng.uniform(0.3, 0.6, n), TRIS_PER_BOX)
            else:
                self._fence(c, length, yaw, z, rng.uniform(1.2, 2.0, n))
            self.footprints.add_rects(kind, c, np.c_[length, np.full(n, 0.3)], yaw)

    def _fence(self, c: np.ndarray, length: np.ndarray, yaw: np.ndarray, z: np.ndarray, h: np.ndarray) -> None:
        """Posts every 2.5 m and two thin rails: a fence that a LiDAR mostly sees through."""
        posts = np.maximum((length / 2.5).astype(int), 2)
        k = np.repeat(np.arange(len(c)), posts)
        frac = np.concatenate([np.linspace(-0.5, 0.5, p) for p in posts])
        dirs = np.c_[np.cos(yaw), np.sin(yaw)]
        pxy = c[k] + dirs[k] * (frac * length[k])[:, None]
        pz = self.terrain.height(pxy)
        self._batch("fence").add(prisms(np.c_[pxy, pz - 0.2], h[k] + 0.2, np.full(len(k), 0.05), 6), 0.6,
                                 None)
        for rail_z in (0.35, 0.9):
            self._batch("fence").add(boxes(np.c_[c, z + h * rail_z], np.c_[length, np.full(len(c), 0.05),
                                                                             np.full(len(c), 0.08)], yaw), 0.6)

    def _hedges(self) -> None:
        s, rng = self.style, self._rng
        xy = []
        for poly, side in self._sides():
            if rng.random() > s.hedge_prob:
                continue
            pts, tan = frontage(poly, rng, (1.0, 1.6), margin=s.half_width + 8.0)
            xy.append(pts + side * left_normal(tan) * (s.half_width + s.sidewalk + 1.2))
        if not xy:
            return
        xy = np.concatenate(xy)
        ok = footprint_clear(self.roads, xy, np.full((len(xy), 2), 1.5), np.zeros(len(xy)), s.half_width + 1.5,
                             self._keepout)
        xy = xy[ok]
        n = len(xy)
        z = self.terrain.height(xy)
        r = np.c_[rng.uniform(0.6, 1.0, n), rng.uniform(0.6, 1.0, n), rng.uniform(0.5, 0.9, n)]
        self._batch("vegetation").add(blobs(np.c_[xy, z + r[:, 2] * 0.8], r, rng.uniform(0, np.pi, n)),
                                      rng.uniform(0.35, 0.6, n), TRIS_PER_BLOB)
        self.footprints.add_circles("hedge", np.c_[xy, z], r[:, 0])

    def _open_ground(self, n: int, size_xy: np.ndarray, clearance: float) -> tuple[np.ndarray, np.ndarray]:
        """Random spots away from roads and buildings (parks, yards)."""
        rng = self._rng
        inner_lo, inner_hi = self.lo + GROUND_MARGIN * 0.6, self.hi - GROUND_MARGIN * 0.6
        xy = rng.uniform(inner_lo, inner_hi, (n * 3, 2))
        yaw = rng.uniform(0, np.pi, len(xy))
        sz = np.broadcast_to(size_xy, (len(xy), 2))
        ok = footprint_clear(self.roads, xy, sz, yaw, clearance, self._keepout) & ~self._occupancy.hit(xy)
        return xy[ok][:n], yaw[ok][:n]

    def _scattered(self) -> None:
        s, rng = self.style, self._rng
        if s.scattered_trees:
            xy, _ = self._open_ground(s.scattered_trees, np.array([6.0, 6.0]), s.half_width + s.sidewalk + 2.0)
            self._trees(xy, max_canopy=4.5)
        if s.containers:
            xy, yaw = self._open_ground(s.containers // 3, np.array([14.0, 8.0]), s.half_width + s.sidewalk + 3.0)
            # rows of three containers, stacked one to three high
            rows = np.repeat(np.arange(len(xy)), 3)
            along = np.tile([-1.0, 0.0, 1.0], len(xy)) * 2.6
            dirs = np.c_[-np.sin(yaw), np.cos(yaw)]
            cxy = xy[rows] + dirs[rows] * along[:, None]
            levels = rng.integers(1, 4, len(cxy))
            lvl = np.concatenate([np.arange(k) for k in levels])
            idx = np.repeat(np.arange(len(cxy)), levels)
            z = self.terrain.height(cxy)[idx] + 1.3 + 2.6 * lvl
            n = len(idx)
            self._batch("container").add(boxes(np.c_[cxy[idx], z], np.tile([12.2, 2.45, 2.6], (n, 1)), yaw[rows][idx]),
                                         rng.uniform(0.2, 0.7, n), TRIS_PER_BOX)
            self.footprints.add_rects("container", cxy, np.tile([12.2, 2.45], (len(cxy), 1)), yaw[rows])
            self._occupancy.mark(xy, np.tile([14.0, 8.0], (len(xy), 1)), yaw)
        if s.tanks:
            xy, _ = self._open_ground(s.tanks, np.array([18.0, 18.0]), s.half_width + s.sidewalk + 4.0)
            n = len(xy)
            r, h = rng.uniform(3.0, 8.0, n), rng.uniform(6.0, 15.0, n)
            self._batch("tank").add(prisms(np.c_[xy, self.terrain.height(xy) - 0.5], h, r, 20),
                                    rng.uniform(0.4, 0.8, n), tris_per_prism(20))
            self.footprints.add_circles("tank", np.c_[xy, np.zeros(n)], r)
        if s.benches:
            xy, yaw = self._open_ground(s.benches, np.array([2.0, 1.0]), s.half_width + 1.0)
            n = len(xy)
            self._batch("bench").add(boxes(np.c_[xy, self.terrain.height(xy) + 0.3], np.tile([1.8, 0.6, 0.8], (n, 1)),
                                           yaw), 0.4)

    # ---------------------------------------------------------------- traffic
    def _make_parking(self) -> ParkingSlots:
        s, rng = self.style, self._rng
        xy, yaw = [], []
        for poly, side in self._sides():
            if rng.random() > s.parking_prob:
                continue
            pts, tan = frontage(poly, rng, (5.5, 7.5), margin=s.half_width + 10.0)
            xy.append(pts + side * left_normal(tan) * (s.half_width - 1.1))
            yaw.append(np.arctan2(tan[:, 1], tan[:, 0]))
        xy = np.concatenate(xy) if xy else np.zeros((0, 2))
        yaw = np.concatenate(yaw) if yaw else np.zeros(0)
        # A slot that lies inside another road (near a junction) or a turning circle is dropped.
        ok = footprint_clear(self.roads, xy, np.full((len(xy), 2), 0.3), yaw, s.half_width - 1.5, self._keepout)
        xy, yaw = xy[ok], yaw[ok]
        n = len(xy)
        return ParkingSlots(xy=xy, z=self.terrain.height(xy), yaw=yaw, period=rng.uniform(20.0, 300.0, n),
                            phase=rng.uniform(0.0, 300.0, n), occupancy=s.parking_occupancy, seed=self.seed)

    def _random_drive(self, start: int, length: float, lane: float) -> np.ndarray:
        """A long right-hand-lane polyline along a random walk of the street graph."""
        rng, g = self._rng, self.roads
        path, prev, total = [start], -1, 0.0
        while total < length:
            nbrs = [nb for nb, _ in g.adjacency[path[-1]] if nb != prev] or [prev]
            nxt = int(rng.choice(nbrs))
            total += g.lengths[g.edge_between(path[-1], nxt)]
            prev = path[-1]
            path.append(nxt)
        pts = np.concatenate([_offset_right(g.oriented_polyline(a, b), lane) for a, b in zip(path[:-1], path[1:])])
        return pts

    def _make_vehicles(self) -> Movers:
        s, rng = self.style, self._rng
        n = int(round(s.vehicles_per_edge * len(self.roads.edges)))
        starts = rng.integers(0, len(self.roads.nodes), n)
        speeds = rng.uniform(4.0, 12.0, n) * (0.4 if s.name == "campus" else 1.0)
        paths = [self._random_drive(int(a), 3000.0, s.half_width * 0.35) for a in starts]
        return Movers(paths=paths, speeds=speeds, offsets=rng.uniform(0, 500.0, n), bounce=False)

    def _make_pedestrians(self) -> Movers:
        s, rng = self.style, self._rng
        n = int(round(s.pedestrians_per_edge * len(self.roads.edges)))
        edge = rng.integers(0, len(self.roads.edges), n)
        side = rng.choice([-1.0, 1.0], n)
        paths = [_offset_right(self.roads.polylines[e], sd * (s.half_width + s.sidewalk * 0.4)) for e, sd in zip(edge, side)]
        return Movers(paths=paths, speeds=rng.uniform(0.8, 1.6, n), offsets=rng.uniform(0, 200.0, n), bounce=True)

    def dynamic_at(self, t: float, sensor_xy: np.ndarray, radius: float) -> DynamicBoxes:
        """Everything movable present at time t within `radius` of the sensor. Objects that
        would overlap the sensor itself (a car driving through the robot, a parked one where the
        robot drives) are left out: a sensor inside a car returns nothing at all."""
        seed = self.seed
        slots, keys = self.parking.occupied(t)
        p_xy = self.parking.xy[slots]
        near = np.linalg.norm(p_xy - sensor_xy, axis=1) < radius
        slots, keys, p_xy = slots[near], keys[near], p_xy[near]
        v_xy, v_yaw = self.vehicles.state(t)
        d = np.linalg.norm(v_xy - sensor_xy, axis=1)
        keep = (d < radius) & (d > 5.0)
        v_xy, v_yaw, v_key = v_xy[keep], v_yaw[keep], np.flatnonzero(keep) + 7_000_000
        xy = np.concatenate([p_xy, v_xy])
        yaw = np.concatenate([self.parking.yaw[slots], v_yaw])
        key = np.concatenate([keys, v_key])
        # robots keep half a metre from a car's side (a sensor inside one sees nothing: world
        # 295's HDL-64 scans 2/208 and 2/282 were empty before this)
        clear = ~cars_covering(np.asarray(sensor_xy, float), xy, yaw, key, seed, margin=0.5)
        xy, yaw, key = xy[clear], yaw[clear], key[clear]
        c, sz, yw, refl = car_boxes(xy, self.terrain.height(xy), yaw, key, seed)
        h_xy, _ = self.pedestrians.state(t)
        d = np.linalg.norm(h_xy - sensor_xy, axis=1)
        h_xy = h_xy[(d < radius) & (d > 1.5)]
        m = len(h_xy)
        h = 1.55 + 0.35 * hash01(seed, np.arange(m), 9)
        return DynamicBoxes(c, sz, yw, refl, np.c_[h_xy, self.terrain.height(h_xy) + 0.1], h, np.full(m, 0.25),
                            np.full(m, 0.35, np.float32))

    # ---------------------------------------------------------------- summary
    def describe(self) -> dict:
        return {
            "seed": self.seed, "style": self.style.name,
            "junctions": int(len(self.roads.nodes)), "streets": int(len(self.roads.edges)),
            "dead_ends": int(len(self.roads.dead_ends)),
            "street_length_m": round(float(self.roads.lengths.sum()), 1),
            "triangles": {k: b.num_triangles for k, b in self.batches.items()},
            "parking_slots": int(len(self.parking.xy)), "vehicles": len(self.vehicles.paths),
            "pedestrians": len(self.pedestrians.paths),
            "bounds": [self.lo.round(1).tolist(), self.hi.round(1).tolist()],
        }


def _offset_right(poly: np.ndarray, offset: float) -> np.ndarray:
    tan = np.gradient(poly, axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
    return poly - left_normal(tan) * offset


class _Occupancy:
    """Coarse raster of building footprints, to keep scattered objects out of buildings."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, cell: float) -> None:
        self.lo, self.cell = lo, cell
        self.grid = np.zeros(np.ceil((hi - lo) / cell).astype(int) + 1, bool)

    def _cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.floor((xy - self.lo) / self.cell).astype(int)
        ij = np.clip(ij, 0, np.array(self.grid.shape) - 1)
        return ij[:, 0], ij[:, 1]

    def mark(self, c: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> None:
        g = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 15), np.linspace(-0.5, 0.5, 15)), -1).reshape(-1, 2)
        local = g[None] * (size[:, None, :] + 2.0)
        cs, sn = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        pts = np.stack([cs * local[..., 0] - sn * local[..., 1], sn * local[..., 0] + cs * local[..., 1]], -1)
        self.grid[self._cells((pts + c[:, None, :2]).reshape(-1, 2))] = True

    def hit(self, xy: np.ndarray) -> np.ndarray:
        return self.grid[self._cells(xy)]
