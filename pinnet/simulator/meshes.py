"""Batched triangle-mesh primitives (boxes, prisms, blobs) as plain numpy arrays.

The world holds tens of thousands of objects; building each one as an open3d mesh and
merging would cost seconds, so every primitive kind is generated for a whole batch at
once by broadcasting a unit template.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Unit cube centred at the origin, 8 corners, 12 outward-facing triangles.
_BOX_VERTS = np.array([[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)],
                      dtype=np.float64)
_BOX_TRIS = np.array([
    [0, 2, 1], [1, 2, 3],  # bottom
    [4, 5, 6], [5, 7, 6],  # top
    [0, 1, 4], [1, 5, 4],  # -y
    [2, 6, 3], [3, 6, 7],  # +y
    [0, 4, 2], [2, 4, 6],  # -x
    [1, 3, 5], [3, 7, 5],  # +x
], dtype=np.int64)


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    g = (1.0 + 5 ** 0.5) / 2.0
    v = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g],
                  [0, -1, -g], [0, 1, -g], [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]],
                 dtype=np.float64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    return v, f


_ICO_VERTS, _ICO_TRIS = _icosahedron()


def _instantiate(template_v: np.ndarray, template_f: np.ndarray, local: np.ndarray,
                 centers: np.ndarray, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Place n copies: `local` (n, V, 3) are template vertices already scaled per copy."""
    n, nv = local.shape[0], template_v.shape[0]
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    verts = np.stack([x, y, local[..., 2]], axis=-1) + centers[:, None, :]
    faces = template_f[None] + (np.arange(n) * nv)[:, None, None]
    return verts.reshape(-1, 3), faces.reshape(-1, 3)


def boxes(centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boxes with centre (n,3), full size (n,3) and rotation about z (n,)."""
    centers, sizes = np.asarray(centers, float).reshape(-1, 3), np.asarray(sizes, float).reshape(-1, 3)
    local = _BOX_VERTS[None] * sizes[:, None, :]
    return _instantiate(_BOX_VERTS, _BOX_TRIS, local, centers, np.asarray(yaws, float).reshape(-1))


def prisms(bases: np.ndarray, heights: np.ndarray, radii: np.ndarray,
           segments: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Vertical cylinders approximated by `segments`-gon prisms; bases (n,3) is the bottom centre."""
    bases = np.asarray(bases, float).reshape(-1, 3)
    ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    # template: bottom ring, top ring, bottom centre, top centre
    tv = np.zeros((2 * segments + 2, 3))
    tv[:segments, :2] = ring
    tv[segments:2 * segments, :2] = ring
    tv[segments:2 * segments, 2] = 1.0
    tv[-1, 2] = 1.0
    i = np.arange(segments)
    j = (i + 1) % segments
    sides = np.concatenate([np.stack([i, j, segments + i], 1), np.stack([j, segments + j, segments + i], 1)])
    caps = np.concatenate([np.stack([np.full(segments, 2 * segments), j, i], 1),
                           np.stack([np.full(segments, 2 * segments + 1), segments + i, segments + j], 1)])
    tf = np.concatenate([sides, caps])
    scale = np.stack([radii, radii, heights], axis=1).astype(float).reshape(-1, 1, 3)
    local = tv[None] * scale
    return _instantiate(tv, tf, local, bases, np.zeros(len(bases)))


def blobs(centers: np.ndarray, radii: np.ndarray, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ellipsoidal icosahedra: leaf clumps, bushes, boulders. radii (n,3)."""
    centers = np.asarray(centers, float).reshape(-1, 3)
    local = _ICO_VERTS[None] * np.asarray(radii, float).reshape(-1, 1, 3)
    return _instantiate(_ICO_VERTS, _ICO_TRIS, local, centers, np.asarray(yaws, float).reshape(-1))


TRIS_PER_BOX = len(_BOX_TRIS)
TRIS_PER_BLOB = len(_ICO_TRIS)


def tris_per_prism(segments: int = 10) -> int:
    return 4 * segments


@dataclass
class MeshBatch:
    """Accumulates triangles of one material class, with a reflectivity per triangle.

    Per-triangle reflectivity lets one raycasting geometry hold many objects that each
    return a different intensity (a dark car beside a white one).
    """

    name: str
    verts: list[np.ndarray] = field(default_factory=list)
    faces: list[np.ndarray] = field(default_factory=list)
    reflect: list[np.ndarray] = field(default_factory=list)
    _nverts: int = 0

    def add(self, mesh: tuple[np.ndarray, np.ndarray], reflectivity: np.ndarray | float,
            tris_per_object: int | None = None) -> None:
        v, f = mesh
        if len(f) == 0:
            return
        refl = np.asarray(reflectivity, dtype=np.float32)
        if refl.ndim == 0:
            refl = np.full(len(f), float(refl), dtype=np.float32)
        elif tris_per_object is not None:
            refl = np.repeat(refl, tris_per_object)
        if len(refl) != len(f):
            raise ValueError(f"{self.name}: {len(refl)} reflectivities for {len(f)} triangles")
        self.verts.append(v)
        self.faces.append(f + self._nverts)
        self.reflect.append(refl)
        self._nverts += len(v)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.faces:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros(0, np.float32)
        return (np.concatenate(self.verts).astype(np.float32), np.concatenate(self.faces).astype(np.int32),
                np.concatenate(self.reflect))

    @property
    def num_triangles(self) -> int:
        return int(sum(len(f) for f in self.faces))
