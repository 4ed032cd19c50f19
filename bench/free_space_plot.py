"""Plot what the free-space rule sees: every registration's structure inlier ratio against its
free-space violation, right loop poses against wrong poses, from ``describer_cascade.py
--records`` pickles (one or more; e.g. a 64-beam and a 16-beam run), with the rule's region.

    .venv/bin/python bench/free_space_plot.py R_hdl64.pkl R_vlp16.pkl --out docs/figures/free_space_validation.png
"""

from __future__ import annotations

import argparse
import pickle
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.evaluation import registration_errors  # noqa: E402
from pinnet.registration.verification import FREE_SPACE  # noqa: E402


def points(records: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inlier ratio, free-space violation, right loop pose?) of every stage's registration,
    wrong poses only (right poses of "wrong" candidates -- real overlaps -- are left out)."""
    ratio, violation, right = [], [], []
    for r in records:
        for s in r["stages"].values():
            re, te = registration_errors(s["T"][None], r["T_gt"][None])
            ok = bool(re[0] < 5.0 and te[0] < 2.0)
            if ok and r["kind"] != "loop":
                continue
            ratio.append(s["inlier_ratio"])
            violation.append(s["free_space"])
            right.append(ok)
    return np.array(ratio), np.array(violation), np.array(right, bool)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("records", nargs="+", type=Path, help="describer_cascade.py --records pickles")
    ap.add_argument("--out", type=Path, required=True, help="PNG to write")
    args = ap.parse_args()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 4.5), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for path in args.records:
        ratio, violation, right = points(pickle.loads(path.read_bytes()))
        name = path.stem
        ax.scatter(ratio[~right], violation[~right], s=8, marker="x", alpha=0.6, label=f"{name}: wrong pose")
        ax.scatter(ratio[right], violation[right], s=8, alpha=0.6, label=f"{name}: right loop pose")
    rule = FREE_SPACE
    ax.axhline(rule.max_violation, color="k", lw=0.8)
    ax.fill_between([rule.min_inlier_ratio, 1.0], 0.0, rule.max_violation, color="g", alpha=0.08,
                    label="accepted by the free-space rule")
    ax.set_xlabel("structure inlier ratio after GICP")
    ax.set_ylabel("free-space violation (larger of both ways)")
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(0.0, 1.0)
    ax.set_title(f"reject above {rule.max_violation:g}; accept at or below it from ratio {rule.min_inlier_ratio:g}",
                 fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
