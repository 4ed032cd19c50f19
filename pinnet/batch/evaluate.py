"""``pinnet evaluate``: score ``detect-loops`` or ``register-pairs`` results against the GT
poses of a KITTI-layout sequence (``calib.txt`` honoured), with the paper's protocol
(:mod:`pinnet.evaluation`):

* loops: every frame is a query; frame i may match j < i - exclude; a detection is a TP when
  the matched frame lies closer than 5 m; the exact PR curve over every distance threshold
  gives F1-max and AP (step-wise, as scikit-learn's). Several results files (methods) can be
  scored against one sequence and drawn on one PR plot.
* pairs: RE (geodesic, deg) and TE (m) of each ``T`` against ``inv(P_target) @ P_source``;
  recall = share of pairs with RE < 5 deg and TE < 2 m; mean RE / TE over the successful
  pairs (the paper's Table II), and over all pairs as ``mean_*_all``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from pinnet.batch.scans import ground_truth_poses
from pinnet.evaluation import (
    evaluate_loop_results,
    evaluate_registration,
    plot_pr_curves,
    previous_frames,
    read_loop_results,
    read_pair_results,
    relative_transforms,
)

__all__ = ["evaluate_loops", "evaluate_pairs", "write_json", "format_loops", "format_pairs"]


def _name(path: Path, taken: set[str]) -> str:
    name, k = path.stem, 2
    while name in taken:
        name, k = f"{path.stem}-{k}", k + 1
    taken.add(name)
    return name


def evaluate_loops(loops: Sequence[str | PathLike[str]], gt: str | PathLike[str], *, exclude: int = 50,
                   radius: float = 5.0, plot: str | PathLike[str] | None = None,
                   names: Sequence[str] | None = None, title: str | None = None) -> dict[str, Any]:
    """{"gt", "exclude", "radius_m", "methods": {name: PRCurve.summary()}} for each results file
    (named by its stem unless ``names`` are given); ``plot`` writes one PR plot of them all."""
    if not loops:
        raise ValueError("no loop results given")
    if names is not None and len(names) != len(loops):
        raise ValueError("one name per results file")
    poses = ground_truth_poses(gt)
    taken: set[str] = set()
    curves = {}
    for k, path in enumerate(loops):
        path = Path(path)
        name = names[k] if names is not None else _name(path, taken)
        results = read_loop_results(path)
        bad = [r.query for r in results if r.query >= len(poses) or (r.match is not None and r.match >= len(poses))]
        if bad:
            raise ValueError(f"{path}: frame {bad[0]} is beyond the {len(poses)} GT poses of {gt} "
                             "(results of another sequence?)")
        curves[name] = evaluate_loop_results(results, poses, searchable=previous_frames(exclude), radius=radius)
    out: dict[str, Any] = {"gt": str(gt), "exclude": exclude, "radius_m": radius,
                           "methods": {n: c.summary() for n, c in curves.items()}}
    if plot is not None:
        out["plot"] = str(plot_pr_curves(curves, plot, title=title))
    return out


def evaluate_pairs(pairs: str | PathLike[str], gt: str | PathLike[str], *, max_re_deg: float = 5.0,
                   max_te_m: float = 2.0) -> dict[str, Any]:
    """RegistrationMetrics.summary() of a ``register-pairs`` file, plus the accepted count and
    the median ``time_ms`` when the file carries them."""
    poses = ground_truth_poses(gt)
    results = read_pair_results(pairs)
    if not results:
        raise ValueError(f"{pairs}: no pair results")
    src = np.array([r.source for r in results])
    tgt = np.array([r.target for r in results])
    beyond = np.flatnonzero((src >= len(poses)) | (tgt >= len(poses)))
    if len(beyond):
        k = int(beyond[0])
        raise ValueError(f"{pairs}: pair ({src[k]}, {tgt[k]}) is beyond the {len(poses)} GT poses of {gt}")
    T = np.stack([r.T for r in results])
    metrics = evaluate_registration(T, relative_transforms(poses, src, tgt), max_re_deg=max_re_deg,
                                    max_te_m=max_te_m)
    out: dict[str, Any] = {"gt": str(gt), "pairs_file": str(pairs), **metrics.summary()}
    acc = [r.extra.get("accepted") for r in results]
    if all(isinstance(a, bool) for a in acc):
        out["accepted"] = int(sum(acc))
        ok = metrics.success
        out["accepted_and_correct"] = int(sum(a and s for a, s in zip(acc, ok)))
    times = [r.extra.get("time_ms") for r in results]
    if all(isinstance(t, (int, float)) for t in times):
        out["median_time_ms"] = float(np.median(times))
    return out


def _clean(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        return _clean(x.item())
    return x


def write_json(path: str | PathLike[str], report: dict[str, Any]) -> Path:
    """Strict JSON (NaN -> null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_clean(report), indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return path


def _f(x: float, digits: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def format_loops(report: dict[str, Any]) -> str:
    lines = [f"place recognition on {report['gt']} (exclude {report['exclude']}, TP within {report['radius_m']} m)"]
    for name, s in report["methods"].items():
        lines.append(f"  {name}: F1max {_f(s['f1max'])}  AP {_f(s['ap'])}  (P {_f(s['precision_at_f1max'])} / "
                     f"R {_f(s['recall_at_f1max'])} at d <= {_f(s['threshold_at_f1max'], 4)}; "
                     f"{s['num_positives']} revisit queries of {s['num_queries']})")
    if "plot" in report:
        lines.append(f"  PR plot: {report['plot']}")
    return "\n".join(lines)


def format_pairs(report: dict[str, Any]) -> str:
    s = report
    line = (f"registration on {s['gt']}: recall {_f(s['recall'])} ({s['num_success']}/{s['num_pairs']} with "
            f"RE < {s['max_re_deg']:g} deg and TE < {s['max_te_m']:g} m); over successes mean RE "
            f"{_f(s['mean_re_deg'])} deg, mean TE {_f(s['mean_te_m'])} m")
    if "accepted" in s:
        line += f"; accepted {s['accepted']} ({s['accepted_and_correct']} of them correct)"
    return line
