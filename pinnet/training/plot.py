"""Training curves (PNG) from a run's ``train_log.csv``: the loss terms and the validation
inlier fraction of the top-256 correspondences against the step.

Drawn on its own Agg canvas without pyplot (no backend switch, no global state), like
:mod:`pinnet.evaluation.plots`, so the trainer can redraw it at every checkpoint.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

__all__ = ["plot_training_log"]


def _columns(path: Path) -> dict[str, np.ndarray]:
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no logged steps")

    def col(name: str) -> np.ndarray:
        return np.array([float(r[name]) if r.get(name) not in (None, "") else np.nan for r in rows])

    return {k: col(k) for k in rows[0]}


def plot_training_log(log: str | Path, png: str | Path, *, title: str | None = None, dpi: int = 120) -> Path:
    """Write the curves of ``log`` (a train_log.csv) to ``png``; returns the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    c = _columns(Path(log))
    step = c["step"]
    fig = Figure(figsize=(9.0, 3.6))
    FigureCanvasAgg(fig)
    left, right = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for name in ("circle", "chamfer"):
        if name in c and np.isfinite(c[name]).any():
            left.plot(step, c[name], linewidth=0.8, label=f"{name} loss")
    left.set_xlabel("step")
    left.set_ylabel("loss (mean over the logged steps)")
    left.legend(fontsize=8)
    left.grid(alpha=0.3)
    val = np.isfinite(c.get("val_corr_inliers", np.full(len(step), np.nan)))
    if val.any():
        right.plot(step[val], c["val_corr_inliers"][val], marker="o", markersize=3, linewidth=1.2)
        best = int(np.nanargmax(np.where(val, c["val_corr_inliers"], np.nan)))
        right.annotate(f"best {c['val_corr_inliers'][best]:.3f} @ {int(step[best])}",
                       (step[best], c["val_corr_inliers"][best]), fontsize=8, xytext=(-70, -18),
                       textcoords="offset points")
    right.set_xlabel("step")
    right.set_ylabel("validation: right fraction of top-256 pairs")
    right.set_ylim(0, 1)
    right.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=dpi)
    return png
