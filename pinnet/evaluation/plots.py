"""Precision-recall plot (PNG) for one or several methods.

matplotlib is imported inside the function and the figure is drawn on its own Agg canvas,
without pyplot: no backend is switched and no global figure state is touched, so importing
this module (or calling it from a server or test) has no side effects.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from pinnet.evaluation.place_recognition import PRCurve

__all__ = ["plot_pr_curves"]


def plot_pr_curves(
    curves: Mapping[str, PRCurve] | Sequence[tuple[str, PRCurve]],
    path: str | Path,
    *,
    title: str | None = None,
    dpi: int = 150,
    iso_f1: Sequence[float] = (0.2, 0.4, 0.6, 0.8),
) -> Path:
    """Write a PR plot with each method's F1-max point marked and AP/F1-max in the legend.

    The curve is drawn as the step function whose area is the AP (precision ``P_k`` held over
    the recall interval ``(R_{k-1}, R_k]``). Returns the written path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    items = list(curves.items()) if isinstance(curves, Mapping) else list(curves)
    if not items:
        raise ValueError("no curves to plot")
    fig = Figure(figsize=(5.5, 5.0))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)

    # Faint iso-F1 contours make the F1-max markers easy to compare across methods.
    r = np.linspace(0.01, 1.0, 200)
    for f in iso_f1:
        with np.errstate(divide="ignore", invalid="ignore"):
            p = f * r / (2 * r - f)
        ok = (p > 0) & (p <= 1.0)
        ax.plot(r[ok], p[ok], color="0.85", linewidth=0.8, zorder=0)
        if np.any(ok):
            ax.annotate(f"F1={f:g}", (r[ok][-1], p[ok][-1]), fontsize=7, color="0.6",
                        xytext=(-28, 2), textcoords="offset points")

    for name, curve in items:
        if len(curve.thresholds) == 0 or curve.num_positives == 0:
            ax.plot([], [], label=f"{name} (no detections / positives)")
            continue
        rec = np.concatenate([[0.0], curve.recall])
        prec = np.concatenate([[curve.precision[0]], curve.precision])
        (line,) = ax.plot(rec, prec, drawstyle="steps-pre", linewidth=1.6,
                          label=f"{name}  AP {curve.ap:.3f}, F1max {curve.f1max:.3f}")
        k = curve.f1max_index
        assert k is not None
        ax.plot([curve.recall[k]], [curve.precision[k]], marker="o", markersize=7,
                markerfacecolor="none", markeredgewidth=1.6, color=line.get_color())

    ax.set_xlim(0.0, 1.02)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(True, linewidth=0.4, alpha=0.5)
    ax.set_title(title if title is not None else "Place recognition (o = F1-max)")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=dpi)
    return out
