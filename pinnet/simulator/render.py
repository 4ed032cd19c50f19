"""Top-down picture of a world with the robots' trajectories (PNG, matplotlib Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

_COLORS = {"building": "#8d99ae", "wall": "#5c677d", "fence": "#b08968", "container": "#e07a5f",
           "tree": "#52b788", "hedge": "#74c69d", "pole": "#222222", "tank": "#9c6644"}


def _rect_polygons(r: np.ndarray) -> np.ndarray:
    """(n, 5) cx, cy, w, d, yaw -> (n, 4, 2) corners."""
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    local = corners[None] * r[:, None, 2:4]
    c, s = np.cos(r[:, 4])[:, None], np.sin(r[:, 4])[:, None]
    return np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1) + r[:, None, :2]


def render_world(world, trajectories: dict[str, np.ndarray], path: Path, title: str = "") -> None:
    """trajectories: robot -> (N, 4, 4) world-frame poses."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.collections import EllipseCollection, LineCollection, PolyCollection

    fig, ax = plt.subplots(figsize=(10, 10), dpi=110)
    ax.set_facecolor("#f4f1de")
    hw = world.roads.half_width
    # Roads drawn in data units: linewidth in points would not scale with the zoom.
    ax.add_collection(LineCollection(world.roads.polylines, colors="#d9d9d9", linewidths=1, zorder=1))
    for cls, rects in world.footprints.rects.items():
        polys = _rect_polygons(np.concatenate(rects))
        ax.add_collection(PolyCollection(polys, facecolors=_COLORS.get(cls, "grey"), edgecolors="none", zorder=2))
    for cls, circ in world.footprints.circles.items():
        c = np.concatenate(circ)
        ax.add_collection(EllipseCollection(2 * c[:, 2], 2 * c[:, 2], 0, units="xy", offsets=c[:, :2],
                                            offset_transform=ax.transData, facecolors=_COLORS.get(cls, "green"),
                                            alpha=0.7, zorder=3))
    road_poly = [_road_ribbon(p, hw) for p in world.roads.polylines]
    ax.add_collection(PolyCollection(road_poly, facecolors="#cfcfcf", edgecolors="none", zorder=1))
    cmap = plt.get_cmap("tab10")
    for k, (name, poses) in enumerate(trajectories.items()):
        xy = poses[:, :2, 3]
        ax.plot(xy[:, 0], xy[:, 1], color=cmap(k % 10), lw=1.6, zorder=5, label=f"{name} ({len(xy)} frames)")
        ax.plot(*xy[0], marker="o", ms=8, color=cmap(k % 10), mec="k", zorder=6)
        ax.plot(*xy[-1], marker="s", ms=6, color=cmap(k % 10), mec="k", zorder=6)
    ax.set_xlim(world.lo[0], world.hi[0])
    ax.set_ylim(world.lo[1], world.hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"{world.style.name} world, seed {world.seed}  (o start, \u25a0 end)")
    from matplotlib.patches import Patch

    handles, _ = ax.get_legend_handles_labels()
    classes = list(world.footprints.rects) + list(world.footprints.circles)
    handles += [Patch(color=_COLORS.get(c, "grey"), label=c) for c in classes]
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def _road_ribbon(p: np.ndarray, hw: float) -> np.ndarray:
    tan = np.gradient(p, axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
    nrm = np.stack([-tan[:, 1], tan[:, 0]], 1)
    return np.concatenate([p + nrm * hw, (p - nrm * hw)[::-1]])
