"""What a replay leaves behind: DIR/poses/<robot>.txt, loops.jsonl, report.json, map.png,
and the summary printed at the end. Ground truth is read only here and only with
``--evaluate``; nothing of it reaches the agents or the server."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

import protocol
from pinnet.datasets import open_sequence, write_kitti_poses
from pinnet.evaluation.trajectory import joint_absolute_trajectory_error


def write_poses(out: Path, poses: Mapping[str, np.ndarray]) -> None:
    (out / "poses").mkdir(parents=True, exist_ok=True)
    for robot, p in poses.items():
        write_kitti_poses(out / "poses" / f"{robot}.txt", p)


def loop_record(loop: protocol.AcceptedLoop, frame_of: Mapping[str, Mapping[int, int]]) -> dict:
    return {"robot_a": loop.robot_a, "seq_a": loop.seq_a, "frame_a": frame_of.get(loop.robot_a, {}).get(loop.seq_a),
            "robot_b": loop.robot_b, "seq_b": loop.seq_b, "frame_b": frame_of.get(loop.robot_b, {}).get(loop.seq_b),
            "T": [float(x) for x in np.asarray(loop.T).reshape(-1)], "inlier_ratio": float(loop.inlier_ratio),
            "gicp_error": float(loop.gicp_error), "inter_robot": loop.robot_a != loop.robot_b}


def write_loops(out: Path, records: list[dict]) -> None:
    with (out / "loops.jsonl").open("w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")


def _start_pose_in_world(seq_dir: Path) -> np.ndarray | None:
    """The simulator writes each robot's poses.txt relative to its first scan (as KITTI does) and
    the first scan's world pose into world.json beside the sequences; None when there is none."""
    info = Path(seq_dir).parent / "world.json"
    if not info.is_file():
        return None
    try:
        robots = json.loads(info.read_text()).get("robots", [])
    except ValueError:
        return None
    name = Path(seq_dir).resolve().name
    for r in robots:
        if isinstance(r, dict) and r.get("name") == name and "start_pose_world" in r:
            return np.asarray(r["start_pose_world"], dtype=np.float64)
    return None


def ground_truth(sequences: Mapping[str, Path], frames: Mapping[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """World-from-lidar GT of the replayed frames in ONE world frame, or None when a sequence has
    no pose file. Poses relative to each robot's first scan are placed with world.json's start
    poses when the simulator wrote one; otherwise the pose files must already share a frame."""
    gt = {}
    for robot, seq_dir in sequences.items():
        seq = open_sequence(seq_dir)
        if not seq.has_pose_file:
            return None
        start = _start_pose_in_world(seq_dir)
        poses = seq.poses[frames[robot]]
        gt[robot] = poses if start is None else start @ poses
    return gt


def evaluate(poses: Mapping[str, np.ndarray], odometry: Mapping[str, np.ndarray], gt: Mapping[str, np.ndarray],
             merged: Mapping[str, bool]) -> dict:
    """Joint ATE (one SE(3) alignment of all robots) of the replay, and, as the yardstick the
    pose graph must beat, the odometry of each robot placed at its TRUE start pose (no
    alignment at all: a perfect initial guess, then dead reckoning)."""
    joint = joint_absolute_trajectory_error(dict(poses), dict(gt))
    placed = {r: gt[r][0] @ np.linalg.inv(odometry[r][0]) @ odometry[r] for r in odometry}
    err = np.concatenate([np.linalg.norm(placed[r][:, :3, 3] - gt[r][:, :3, 3], axis=1) for r in placed])
    odo_rmse = float(np.sqrt(np.mean(err**2)))
    return {"joint_ate": joint.summary(), "joint_ate_rmse_m": joint.rmse,
            "odometry_at_true_start_rmse_m": odo_rmse,
            "improvement_over_odometry": odo_rmse / joint.rmse if joint.rmse > 0 else float("inf"),
            "all_merged": bool(all(merged.values())), "alignment": joint.transform.tolist()}


def plot_map(path: Path, poses: Mapping[str, np.ndarray], loops: list[dict], kf_lines: Mapping[str, Mapping[int, int]],
             merged: Mapping[str, bool], gt_aligned: Mapping[str, np.ndarray] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (robot, p) in enumerate(poses.items()):
        c = colors[i % len(colors)]
        if gt_aligned is not None:
            g = gt_aligned[robot]
            ax.plot(g[:, 0, 3], g[:, 1, 3], color=c, lw=3, alpha=0.25)
        label = robot + ("" if merged.get(robot, False) else " (not merged)")
        ax.plot(p[:, 0, 3], p[:, 1, 3], color=c, lw=1.2, label=label)
        ax.plot(p[0, 0, 3], p[0, 1, 3], "o", color=c)
    for lp in loops:
        try:
            a = poses[lp["robot_a"]][kf_lines[lp["robot_a"]][lp["seq_a"]], :2, 3]
            b = poses[lp["robot_b"]][kf_lines[lp["robot_b"]][lp["seq_b"]], :2, 3]
        except KeyError:
            continue
        ax.plot([a[0], b[0]], [a[1], b[1]], color="k" if lp["inter_robot"] else "0.5", lw=0.6,
                alpha=0.8 if lp["inter_robot"] else 0.5)
    title = f"{len(poses)} robots, {sum(lp['inter_robot'] for lp in loops)} inter-robot and " \
            f"{sum(not lp['inter_robot'] for lp in loops)} intra-robot loops"
    if gt_aligned is not None:
        title += "\n(thick pale lines: ground truth after one joint alignment)"
    ax.set_title(title, fontsize=10)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def summary_lines(report: dict) -> list[str]:
    lines = [f"replay: {len(report['robots'])} robots, {report['keyframes']} keyframes, "
             f"{report['loops']['intra']} intra- and {report['loops']['inter']} inter-robot loops, "
             f"{report['wall_s']:.0f} s"]
    merged = [r for r, v in report["robots"].items() if v["merged"]]
    lines.append(f"  merged into one frame: {len(merged)}/{len(report['robots'])} ({', '.join(merged) or 'none'})")
    b = report["bytes"]
    lines.append(f"  keyframes on the wire: {b['keyframe_total'] / 1e6:.2f} MB, {b['per_keyframe']:.0f} B per keyframe, "
                 f"{b['per_robot_minute'] / 1e6:.2f} MB per robot-minute")
    lat = report.get("latency") or {}
    if lat:
        lines.append(f"  keyframe -> map update latency p50 {lat['p50_s']:.2f} s, p99 {lat['p99_s']:.2f} s; "
                     f"server throughput {lat['throughput_keyframes_per_s']:.2f} keyframes/s")
    ev = report.get("evaluation")
    if ev:
        lines.append(f"  joint ATE after one SE(3) alignment: {ev['joint_ate_rmse_m']:.3f} m "
                     f"(odometry placed at the true start poses: {ev['odometry_at_true_start_rmse_m']:.3f} m, "
                     f"{ev['improvement_over_odometry']:.1f}x)")
    return lines
