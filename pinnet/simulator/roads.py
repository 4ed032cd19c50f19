"""The street graph: junction nodes, edges drawn as (possibly curved) polylines.

Robots and traffic drive on it, and every static obstacle is kept a clearance away from
it, so a sensor never ends up inside a box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import Delaunay, cKDTree

SAMPLE_STEP = 1.0  # metres between polyline samples


@dataclass
class RoadGraph:
    nodes: np.ndarray              # (n, 2) junction positions
    edges: np.ndarray              # (e, 2) node indices, a < b
    polylines: list[np.ndarray]    # per edge, (m, 2) from nodes[a] to nodes[b]
    half_width: float              # road half width (centreline to curb), metres

    def __post_init__(self) -> None:
        self.lengths = np.array([_polyline_length(p) for p in self.polylines])
        self.adjacency: list[list[tuple[int, int]]] = [[] for _ in range(len(self.nodes))]
        for k, (a, b) in enumerate(self.edges):
            self.adjacency[a].append((int(b), k))
            self.adjacency[b].append((int(a), k))
        self.degree = np.array([len(a) for a in self.adjacency])
        samples = [p for p in self.polylines]
        self._samples = np.concatenate(samples) if samples else np.zeros((0, 2))
        self._tree = cKDTree(self._samples)

    @property
    def dead_ends(self) -> np.ndarray:
        return np.flatnonzero(self.degree == 1)

    def edge_between(self, a: int, b: int) -> int:
        for nb, k in self.adjacency[a]:
            if nb == b:
                return k
        raise KeyError(f"no edge between nodes {a} and {b}")

    def oriented_polyline(self, a: int, b: int) -> np.ndarray:
        """Polyline of the edge a-b, ordered from a to b."""
        k = self.edge_between(a, b)
        p = self.polylines[k]
        return p if self.edges[k, 0] == a else p[::-1]

    def distance_to_roads(self, xy: np.ndarray) -> np.ndarray:
        """Distance from each point (n,2) to the nearest road centreline sample."""
        d, _ = self._tree.query(np.asarray(xy).reshape(-1, 2), workers=-1)
        return d

    def weights(self, lengths: np.ndarray | None = None):
        """Symmetric sparse adjacency weighted by edge length (or the given lengths)."""
        n, e = len(self.nodes), self.edges
        w = self.lengths if lengths is None else lengths
        return coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()

    def distances_from(self, a: int) -> np.ndarray:
        """Road distance from node a to every node."""
        return dijkstra(self.weights(), indices=a)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._samples.min(0), self._samples.max(0)


def _polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _bezier_edge(a: np.ndarray, b: np.ndarray, bend: float) -> np.ndarray:
    """Quadratic Bezier from a to b whose control point is pushed sideways by bend*length."""
    d = b - a
    length = float(np.linalg.norm(d))
    normal = np.array([-d[1], d[0]]) / max(length, 1e-9)
    ctrl = (a + b) / 2 + normal * bend * length
    n = max(int(np.ceil(length * (1 + 2 * abs(bend)) / SAMPLE_STEP)), 2) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * a + 2 * (1 - t) * t * ctrl + t ** 2 * b


def _connected(n: int, edges: np.ndarray) -> bool:
    if len(edges) == 0:
        return n <= 1
    m = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return connected_components(m, directed=False)[0] == 1


def _prune_edges(n: int, edges: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Drop about `fraction` of the edges at random while keeping the graph connected."""
    keep = np.ones(len(edges), bool)
    for k in rng.permutation(len(edges))[: int(fraction * len(edges))]:
        keep[k] = False
        if not _connected(n, edges[keep]):
            keep[k] = True
    return edges[keep]


def grid_graph(rng: np.random.Generator, cols: int, rows: int, spacing: tuple[float, float],
               jitter: float, bend: float, curved_fraction: float, prune: float,
               spurs: int, spur_length: tuple[float, float], half_width: float) -> RoadGraph:
    """A town-like street grid: irregular block sizes, some curved streets, dead-end spurs."""
    xs = np.cumsum(np.r_[0.0, rng.uniform(*spacing, cols - 1)])
    ys = np.cumsum(np.r_[0.0, rng.uniform(*spacing, rows - 1)])
    gx, gy = np.meshgrid(xs - xs.mean(), ys - ys.mean(), indexing="ij")
    nodes = np.stack([gx.ravel(), gy.ravel()], 1) + rng.uniform(-jitter, jitter, (cols * rows, 2))
    idx = np.arange(cols * rows).reshape(cols, rows)
    edges = np.concatenate([np.stack([idx[:-1].ravel(), idx[1:].ravel()], 1),
                            np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1)])
    edges = _prune_edges(len(nodes), edges, prune, rng)
    nodes, edges = _add_spurs(rng, nodes, edges, spurs, spur_length)
    return _finish(rng, nodes, edges, bend, curved_fraction, half_width)


def organic_graph(rng: np.random.Generator, extent: float, min_spacing: float, prune: float,
                  bend: float, spurs: int, spur_length: tuple[float, float], half_width: float) -> RoadGraph:
    """Campus/park paths: Poisson-disc junctions joined by a pruned Delaunay graph, winding edges."""
    pts = _poisson_disc(rng, extent, min_spacing)
    tri = Delaunay(pts)
    e = np.concatenate([tri.simplices[:, [0, 1]], tri.simplices[:, [1, 2]], tri.simplices[:, [0, 2]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    length = np.linalg.norm(pts[e[:, 0]] - pts[e[:, 1]], axis=1)
    e = e[length < 2.2 * min_spacing]
    edges = _prune_edges(len(pts), e, prune, rng)
    nodes, edges = _add_spurs(rng, pts, edges, spurs, spur_length)
    return _finish(rng, nodes, edges, bend, 1.0, half_width)


def _poisson_disc(rng: np.random.Generator, extent: float, r: float, tries: int = 4000) -> np.ndarray:
    # Dart throwing is plenty for a few dozen junctions.
    pts = [np.zeros(2)]
    cand = rng.uniform(-extent / 2, extent / 2, (tries, 2))
    for c in cand:
        if np.min(np.linalg.norm(np.asarray(pts) - c, axis=1)) >= r:
            pts.append(c)
    return np.asarray(pts)


def _add_spurs(rng: np.random.Generator, nodes: np.ndarray, edges: np.ndarray, count: int,
               length: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Dead-end streets leaving the outermost junctions away from the centre."""
    if count <= 0:
        return nodes, edges
    radius = np.linalg.norm(nodes, axis=1)
    chosen = np.argsort(-radius)[: 3 * count]
    chosen = rng.choice(chosen, size=min(count, len(chosen)), replace=False)
    new_nodes, new_edges = [nodes], [edges]
    for k, i in enumerate(chosen):
        away = nodes[i] / max(np.linalg.norm(nodes[i]), 1e-9)
        ang = rng.uniform(-0.5, 0.5)
        d = np.array([np.cos(ang) * away[0] - np.sin(ang) * away[1], np.sin(ang) * away[0] + np.cos(ang) * away[1]])
        new_nodes.append((nodes[i] + d * rng.uniform(*length))[None])
        new_edges.append(np.array([[i, len(nodes) + k]]))
    return np.concatenate(new_nodes), np.concatenate(new_edges)


def _finish(rng: np.random.Generator, nodes: np.ndarray, edges: np.ndarray, bend: float,
            curved_fraction: float, half_width: float) -> RoadGraph:
    edges = np.sort(edges, axis=1)
    bends = np.where(rng.random(len(edges)) < curved_fraction, rng.uniform(-bend, bend, len(edges)), 0.0)
    polylines = [_bezier_edge(nodes[a], nodes[b], float(bd)) for (a, b), bd in zip(edges, bends)]
    return RoadGraph(nodes=nodes, edges=edges, polylines=polylines, half_width=half_width)
