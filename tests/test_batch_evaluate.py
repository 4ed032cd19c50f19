"""`pinnet evaluate` on hand-built results with known answers: loops -> F1max / AP / PR plot,
pairs -> recall and mean RE / TE; GT read through calib.txt."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from pinnet.cli import app
from pinnet.datasets import write_kitti_poses


def _pose(x: float, y: float, yaw_deg: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, 0.0]
    return T


# LiDAR-frame GT: frames 4 and 5 revisit 0 and 1 (1 m aside; 4 faces the other way), 6 and 7 are new.
LIDAR_POSES = np.stack([_pose(0, 0), _pose(10, 0), _pose(20, 0), _pose(30, 0), _pose(0, 1, 180), _pose(10, 1),
                        _pose(50, 0), _pose(60, 0)])
# velodyne-to-camera with an 8 m lever arm: a tool that ignored calib.txt would place frame 4's
# camera ~16 m from frame 0's and miss that revisit
TR = _pose(8.0, 0.0, 90.0)


@pytest.fixture()
def gt_dir(tmp_path):
    d = tmp_path / "gt"
    d.mkdir()
    write_kitti_poses(d / "poses.txt", TR @ LIDAR_POSES @ np.linalg.inv(TR))   # camera poses, as KITTI stores
    (d / "calib.txt").write_text("Tr: " + " ".join(repr(float(v)) for v in TR[:3].ravel()) + "\n")
    return d


def _write(path, lines):
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return path


def test_loops_give_the_known_f1max_and_ap_and_a_png(gt_dir, tmp_path):
    eye = np.eye(4).ravel().tolist()
    loops = _write(tmp_path / "loops.jsonl", [
        {"query": 0, "match": None, "distance": None, "T": None},
        {"query": 3, "match": 0, "distance": 0.9, "T": None},      # FP (30 m)
        {"query": 4, "match": 0, "distance": 0.1, "T": eye},       # TP
        {"query": 5, "match": 2, "distance": 0.3, "T": None},      # FP: a positive query, wrong match
        {"query": 6, "match": 1, "distance": 0.2},                 # FP
        {"query": 7, "match": None, "distance": None, "T": None},
    ])
    # positives: 4 and 5. By distance: TP (P 1, R 1/2), FP, FP, FP -> F1max 2/3, AP 1/2
    plot, report = tmp_path / "pr.png", tmp_path / "pr.json"
    res = CliRunner().invoke(app, ["evaluate", "--loops", str(loops), "--gt", str(gt_dir), "--exclude", "2",
                                   "--plot", str(plot), "--json", str(report)])
    assert res.exit_code == 0, res.output
    s = json.loads(report.read_text())["methods"]["loops"]
    assert s["num_positives"] == 2 and s["num_queries"] == 8
    assert s["f1max"] == pytest.approx(2 / 3) and s["ap"] == pytest.approx(0.5)
    assert s["threshold_at_f1max"] == pytest.approx(0.1)
    assert "F1max 0.667" in res.output and "AP 0.500" in res.output
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pairs_give_recall_and_mean_errors_over_successes(gt_dir, tmp_path):
    gt = lambda s, t: np.linalg.inv(LIDAR_POSES[t]) @ LIDAR_POSES[s]  # noqa: E731 - target-from-source
    off = gt(2, 3).copy()
    off[0, 3] += 1.0                                                    # TE 1 m: still a success
    rotated = _pose(0, 0, 10.0) @ gt(5, 1)                               # RE 10 deg: a failure
    pairs = _write(tmp_path / "reg.jsonl", [
        {"source": 1, "target": 0, "T": gt(1, 0).ravel().tolist(), "accepted": True, "time_ms": 10.0},
        {"source": 2, "target": 3, "T": off.ravel().tolist(), "accepted": True, "time_ms": 20.0},
        {"source": 5, "target": 1, "T": rotated.ravel().tolist(), "accepted": False, "time_ms": 30.0},
    ])
    report = tmp_path / "reg.json"
    res = CliRunner().invoke(app, ["evaluate", "--pairs", str(pairs), "--gt", str(gt_dir), "--json", str(report)])
    assert res.exit_code == 0, res.output
    s = json.loads(report.read_text())
    assert s["num_pairs"] == 3 and s["num_success"] == 2 and s["recall"] == pytest.approx(2 / 3)
    assert s["mean_te_m"] == pytest.approx(0.5) and s["mean_re_deg"] == pytest.approx(0.0, abs=1e-6)
    assert s["mean_re_all_deg"] == pytest.approx(10.0 / 3, rel=1e-6)
    assert s["accepted"] == 2 and s["accepted_and_correct"] == 2 and s["median_time_ms"] == 20.0
    assert "recall 0.667" in res.output


def test_bad_invocations_fail_clearly(gt_dir, tmp_path):
    runner = CliRunner()
    loops = _write(tmp_path / "loops.jsonl", [{"query": 3, "match": 2, "distance": 0.5}])
    both = runner.invoke(app, ["evaluate", "--loops", str(loops), "--pairs", str(loops), "--gt", str(gt_dir)])
    assert both.exit_code == 2 and "either --loops or --pairs" in both.output
    # with --exclude 2, query 3 may only match frame 0: results of a run with another exclusion
    window = runner.invoke(app, ["evaluate", "--loops", str(loops), "--gt", str(gt_dir), "--exclude", "2"])
    assert window.exit_code == 2 and "outside its searchable set" in window.output
    beyond = _write(tmp_path / "far.jsonl", [{"query": 30, "match": 2, "distance": 0.5}])
    far = runner.invoke(app, ["evaluate", "--loops", str(beyond), "--gt", str(gt_dir)])
    assert far.exit_code == 2 and "beyond the 8 GT poses" in far.output
