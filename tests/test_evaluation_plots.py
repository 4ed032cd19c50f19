"""The PR plot writes a PNG for several methods without touching global matplotlib state."""

from __future__ import annotations

import sys

import numpy as np

from pinnet.evaluation import PRCurve, plot_pr_curves, precision_recall_curve


def _curve() -> PRCurve:
    P = np.tile(np.eye(4), (64, 1, 1))
    P[:60, 0, 3] = 10.0 * np.arange(60)
    P[60:, 0, 3] = [0.5, 10.5, 20.5, 30.5]
    return precision_recall_curve([60, 61, 62, 63], [0, 5, 2, 7], [0.1, 0.2, 0.3, 0.4], P)


def test_pr_plot_overlays_methods_in_a_png(tmp_path):
    import matplotlib

    backend = matplotlib.get_backend()
    had_pyplot = "matplotlib.pyplot" in sys.modules
    empty = precision_recall_curve([60], [-1], [np.inf], np.tile(np.eye(4), (64, 1, 1)))
    out = plot_pr_curves({"half right": _curve(), "nothing": empty}, tmp_path / "pr.png", title="test")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert matplotlib.get_backend() == backend
    assert ("matplotlib.pyplot" in sys.modules) == had_pyplot
