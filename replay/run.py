"""One replay, start to finish (the CLI is a thin layer over :func:`run_replay`)."""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from replay.assemble import frame_poses, read_agent_trajectory
from replay.config import ReplayConfig
from replay.processes import Child, ReplayError, free_port, start, stop
from replay.report import evaluate, ground_truth, loop_record, plot_map, summary_lines, write_loops, write_poses
from replay.watch import FleetWatch


AGENT_NICENESS = 5


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _wait_for_server(watch: FleetWatch, server: Child, timeout_s: float = 120.0) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        server.check_alive()
        if server.proc.poll() is not None:
            raise ReplayError(f"the map server exited early; see {server.log}:\n{server.tail()}")
        if watch.server_status(timeout=1.0) is not None:
            return
        time.sleep(0.5)
    raise ReplayError(f"the map server did not answer its status query within {timeout_s:.0f} s; see {server.log}")


def _agent_args(cfg: ReplayConfig, robot: str, seq: Path, endpoint: str) -> list[str]:
    args = ["--fleet", cfg.fleet, "--robot", robot, "--source", f"kitti:{seq}", "--mode", "client",
            "--connect", endpoint,
            "--rate", cfg.rate, "--describer", cfg.describer, "--outbox", str(cfg.out / "outbox" / robot),
            "--trajectory-out", str(cfg.out / "agents"), "--quiet",
            "--keyframe-distance", str(cfg.keyframe_distance)]
    if cfg.odometry:
        odo = seq / cfg.odometry
        if not odo.is_file():
            raise ReplayError(f"--odometry {cfg.odometry}: {odo} does not exist")
        args += ["--odometry", str(odo)]
    if cfg.frames:
        args += ["--frames", cfg.frames]
    return args + list(cfg.agent_args)


def _check_new_robot_names(robots: list[str], status: dict, cfg: ReplayConfig) -> None:
    """A new session's robots must not be robots the recorded sessions already hold: their
    keyframe seqs would collide with the recorded ones (the server would take them as
    duplicates)."""
    known = {name for name, r in status.get("robots", {}).items() if r.get("acked", 0) or r.get("keyframes", 0)}
    clash = sorted(set(robots) & known)
    if clash:
        hint = "choose another --session name" if cfg.session else "give this session a name with --session NAME"
        raise ReplayError(f"robots {', '.join(clash)} already exist in the recorded session(s) "
                          f"{', '.join(str(m) for m in cfg.recorded)}; {hint} (robot ids become NAME_<folder>)")


def run_replay(cfg: ReplayConfig) -> dict:
    t0 = time.monotonic()
    out = cfg.out
    for m in cfg.recorded:
        if Path(m).resolve().parent == out.resolve():
            raise ReplayError(f"--out {out} holds the recorded session {m} (and its agent trajectories, which a "
                              "replay clears): write this run to another folder")
    out.mkdir(parents=True, exist_ok=True)
    # A replay starts from nothing: an agent resumes any outbox it finds (that is what makes it
    # lose nothing across restarts), so a second replay into the same folder must not find one.
    for stale in ("outbox", "agents", "server"):
        shutil.rmtree(out / stale, ignore_errors=True)
    port = cfg.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    logs = out / "logs"
    # The replay's own session is the fleet's router (the documented router deployment, on
    # loopback): every process connects to it, and it observes what they publish.
    watch = FleetWatch(cfg.fleet, listen=endpoint)
    children: list[Child] = []
    codes: dict[str, int | None] = {}
    try:
        server_args = ["--fleet", cfg.fleet, "--mode", "client", "--connect", endpoint,
                       "--record", str(out / "run.mcap"), "--out", str(out / "server"), "--describer", cfg.describer,
                       "--status-every", "0", "--overwrite"]
        if cfg.mcap is not None:
            server_args += ["--resume", str(cfg.mcap)]
        for extra in cfg.merge_mcaps:
            server_args += ["--merge-log", str(extra)]
        if cfg.archive_scans:
            server_args += ["--archive-scans"]
        server = start("mapserver", "mapserver", server_args + list(cfg.server_args), logs)
        children.append(server)
        _wait_for_server(watch, server)
        robots = cfg.robots
        _check_new_robot_names(robots, watch.server_status() or {}, cfg)
        for robot, seq in zip(robots, cfg.sequences):
            # On real robots each agent has its own CPU; here they share the server's. At --rate max
            # they would out-compete the one server worker (and gain nothing: their outboxes just
            # grow), so they run at a lower priority and the server keeps up as it would alone.
            children.append(start(f"agent-{robot}", "agents", _agent_args(cfg, robot, Path(seq), endpoint), logs,
                                  niceness=AGENT_NICENESS))
        _say(f"replay: map server and {len(robots)} agents running on {endpoint}; logs in {logs}")

        def check() -> None:
            for c in children:
                c.check_alive()

        last = [0.0]

        def progress(status: dict) -> None:
            if time.monotonic() - last[0] < 10:
                return
            last[0] = time.monotonic()
            per = status.get("robots", {})
            parts = [f"{r}: {v.get('keyframes', 0)} kf, {v.get('verified', 0)} loops" for r, v in sorted(per.items())]
            _say(f"  [{time.monotonic() - t0:5.0f} s] " + "; ".join(parts) + f"; queue {status.get('queue', '?')}")

        settled = watch.wait_until_settled(robots, cfg.settle_s, cfg.timeout_s, check, progress)
        if not settled:
            _say(f"replay: not settled within {cfg.timeout_s:.0f} s; writing what there is")
        final_status = watch.server_status() or {}
        codes = stop(children[1:])           # agents first (they hold nothing the server needs now)
        # then the server: on SIGTERM it re-solves the whole graph and writes its exports, which
        # grows with the map (75 s at 10 k keyframes in bench/soak.py), so it gets time for it
        codes.update(stop(children[:1], timeout_s=600.0))
        snap = watch.snapshot()
    finally:
        leftovers = [c for c in children if c.proc.poll() is None]
        if leftovers:
            stop(leftovers, timeout_s=10)
        watch.close()
    return _write_outputs(cfg, snap, final_status, codes, settled, time.monotonic() - t0)


def _write_outputs(cfg: ReplayConfig, snap, status: dict, codes: dict, settled: bool, wall_s: float) -> dict:
    out = cfg.out
    update = snap.map_update
    if update is None:
        raise ReplayError("no map update was received from the server")
    live = dict(zip(cfg.robots, cfg.sequences))
    robots = list(live) + sorted(set(update.keyframe_poses) - set(live))
    # Robots of the recorded sessions: where their own replay left its sequences and agent
    # trajectories (sessions.json beside each MCAP), so that they get one pose per input frame
    # and ground truth too. A plain rebuild (one MCAP, nothing else) keeps keyframe poses.
    sessions = {r: {"sequence": str(Path(seq).resolve()), "trajectory": str((out / "agents" / r).resolve())}
                for r, seq in live.items()}
    recorded = recorded_sessions(cfg.recorded) if cfg.multi_session else {}
    for r, info in recorded.items():
        sessions.setdefault(r, info)
    poses, odometry, frame_of, line_of, frames = {}, {}, {}, {}, {}
    for robot in robots:
        kp = update.keyframe_poses.get(robot)
        if kp is None:
            continue
        folder = out / "agents" / robot if robot in live else (
            Path(recorded[robot]["trajectory"]) if robot in recorded else None)
        if folder is not None:
            traj = read_agent_trajectory(folder)
            poses[robot] = frame_poses(traj, np.asarray(kp.seqs), np.asarray(kp.poses))
            odometry[robot] = traj.odometry
            first = traj.first_frame
            frames[robot] = np.arange(first, first + len(traj.odometry))
            frame_of[robot] = {int(s): int(first + ln) for s, ln in zip(traj.keyframe_seqs, traj.keyframe_lines)}
            line_of[robot] = {int(s): int(ln) for s, ln in zip(traj.keyframe_seqs, traj.keyframe_lines)}
        else:  # a recorded run: keyframe poses are all there is
            poses[robot] = np.asarray(kp.poses)
            line_of[robot] = {int(s): i for i, s in enumerate(kp.seqs)}
    write_poses(out, poses)
    loops = [loop_record(lp, frame_of) for lp in snap.loops]
    if cfg.mcap is not None:
        # a rebuilt run publishes no AcceptedLoop (its loops were decided when it was recorded):
        # take them from the server's export
        loops = _exported_loops(out / "server" / "loops.jsonl", frame_of)
    write_loops(out, loops)
    (out / "sessions.json").write_text(json.dumps({r: sessions[r] for r in poses if r in sessions}, indent=1))
    merged = {r: bool(update.merged.get(r, False)) for r in poses}
    kf_bytes = {r: sum(v.values()) for r, v in snap.keyframe_bytes.items()}
    n_kf = sum(len(v) for v in snap.keyframe_bytes.values())
    minutes = sum(len(odometry.get(r, [])) for r in poses) / 10.0 / 60.0  # sensor time at 10 Hz
    report = {
        "robots": {r: {"frames": int(len(poses[r])), "keyframes": int(len(update.keyframe_poses[r].seqs)),
                       "merged": merged[r], "keyframe_bytes": int(kf_bytes.get(r, 0)),
                       "resends": int(snap.keyframe_resends.get(r, 0)),
                       "server": status.get("robots", {}).get(r, {})} for r in poses},
        "keyframes": int(sum(len(update.keyframe_poses[r].seqs) for r in poses)),
        "loops": {"intra": sum(not lp["inter_robot"] for lp in loops), "inter": sum(lp["inter_robot"] for lp in loops)},
        "bytes": {"keyframe_total": int(sum(kf_bytes.values())),
                  "per_keyframe": float(sum(kf_bytes.values()) / max(n_kf, 1)),
                  "per_robot_minute": float(sum(kf_bytes.values()) / minutes) if minutes > 0 else 0.0},
        "latency": _latency(snap),
        "rejected_messages": status.get("rejected_messages", {}),
        "settled": settled, "exit_codes": codes, "wall_s": round(wall_s, 1),
        "config": {"describer": cfg.describer, "agent_args": list(cfg.agent_args),
                   "rate": cfg.rate, "keyframe_distance_m": cfg.keyframe_distance,
                   "odometry": cfg.odometry or "kiss-icp",
                   "sequences": [str(s) for s in cfg.sequences], "mcap": str(cfg.mcap) if cfg.mcap else None,
                   "merge_mcaps": [str(m) for m in cfg.merge_mcaps], "session": cfg.session},
    }
    gt_aligned = None
    # every robot whose sequence (ground truth) and per-frame trajectory are known: this run's,
    # and in a multi-session run those of the recorded sessions too
    evaluable = {r: Path(sessions[r]["sequence"]) for r in poses if r in sessions and r in odometry}
    if cfg.evaluate and evaluable:
        gt = ground_truth(evaluable, frames)
        if gt is None:
            report["evaluation"] = None
        else:
            report["evaluation"] = evaluate({r: poses[r] for r in gt}, {r: odometry[r] for r in gt}, gt,
                                            {r: merged[r] for r in gt})
            report["evaluation"]["robots"] = sorted(gt)
            report["evaluation"]["not_evaluated"] = sorted(set(poses) - set(gt))
            # GT moved into the estimate's frame for the picture
            A = np.linalg.inv(np.asarray(report["evaluation"]["alignment"]))
            gt_aligned = {r: A @ g for r, g in gt.items()}
            if set(gt) != set(poses):
                gt_aligned = None   # the plot shows ground truth for all robots or none
    plot_map(out / "map.png", poses, loops, line_of, merged, gt_aligned)
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    for line in summary_lines(report):
        print(line)
    print(f"  outputs: {out}/poses/, loops.jsonl, run.mcap, report.json, map.png")
    return report



def _latency(snap) -> dict:
    """Keyframe-to-map-update latency (first copy on the wire -> first map update carrying its
    pose) and the server's throughput while keyframes were arriving (at --rate max the agents
    produce faster than one server worker takes them, so this is the server's rate)."""
    lat = np.array(sorted(snap.latency_s.values()))
    if len(lat) == 0:
        return {}
    seen = np.array(sorted(snap.first_seen.values()))
    done = np.array([snap.first_seen[k] + v for k, v in snap.latency_s.items()])
    span = float(done.max() - seen.min())
    return {"keyframes": int(len(lat)), "p50_s": float(np.percentile(lat, 50)), "p90_s": float(np.percentile(lat, 90)),
            "p99_s": float(np.percentile(lat, 99)), "max_s": float(lat.max()),
            "throughput_keyframes_per_s": float(len(lat) / span) if span > 0 else float("nan")}


def _exported_loops(path: Path, frame_of: dict | None = None) -> list[dict]:
    if not path.is_file():
        return []
    frame_of = frame_of or {}
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    out = []
    for r in rows:
        if r.get("weight", 1.0) <= 0:
            continue
        extra = {"inter_robot": r["robot_a"] != r["robot_b"]}
        if frame_of:
            extra["frame_a"] = frame_of.get(r["robot_a"], {}).get(r["seq_a"])
            extra["frame_b"] = frame_of.get(r["robot_b"], {}).get(r["seq_b"])
        out.append({**r, **extra})
    return out


def recorded_sessions(mcaps: tuple[Path, ...]) -> dict[str, dict[str, str]]:
    """Robot -> {"sequence", "trajectory"} of the robots of earlier replays, from the
    sessions.json each replay writes beside its run.mcap (earlier ones carried forward), or,
    for a replay older than that file, from its report.json (robot = sequence folder name,
    trajectory OUT/agents/<robot>). Robots with no such record are simply not listed."""
    found: dict[str, dict[str, str]] = {}
    for mcap in mcaps:
        folder = Path(mcap).resolve().parent
        listed: dict[str, dict[str, str]] = {}
        try:
            if (folder / "sessions.json").is_file():
                listed = json.loads((folder / "sessions.json").read_text())
            elif (folder / "report.json").is_file():
                seqs = json.loads((folder / "report.json").read_text()).get("config", {}).get("sequences", [])
                listed = {Path(s).name: {"sequence": s, "trajectory": str(folder / "agents" / Path(s).name)}
                          for s in seqs}
        except (ValueError, OSError, AttributeError):
            continue
        for robot, info in listed.items():
            if isinstance(info, dict) and Path(str(info.get("trajectory", ""))).is_dir() \
                    and Path(str(info.get("sequence", ""))).is_dir():
                found.setdefault(robot, {"sequence": str(info["sequence"]), "trajectory": str(info["trajectory"])})
    return found
