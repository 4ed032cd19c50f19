"""Soak: N simulated robots publishing keyframes at their sensors' real rate to one map server
for M minutes; does the server keep up, does its memory stay bounded, is anything lost?

    .venv/bin/python bench/soak.py prepare --robots 10 --minutes 10 --cache /tmp/soak_cache
    .venv/bin/python bench/soak.py run --cache /tmp/soak_cache --out /tmp/soak_out
    .venv/bin/python bench/soak.py docs --result /tmp/soak_out/soak.json     # docs/RELIABILITY.md

``prepare`` plans N drives through one simulated town (an evaluation-split world seed), picks
a keyframe every ``--keyframe-distance`` m of each drive (10 Hz sensor, so a keyframe's stamp
is when the real robot would make it), casts those scans and describes them as the agent does
(agents.describer.KeyframeBuilder: FPFH, 1000 keypoints, float16, 0.4 m dense scan). The
robots' own CPU work (ray casting, FPFH, odometry) is done here, once, so the run measures
the server and the transport, not ten robots' computers crammed onto this one.

``run`` starts the map server (``python -m mapserver``, a client of this script's Zenoh router,
as in the router deployment) and one publisher process per robot. A publisher is the agent's
own delivery stack (agents.outbox.Outbox on disk + agents.service.AgentService: resends until
acknowledged, answers scan requests, liveliness, status); it adds each keyframe to its outbox
at the keyframe's real time. Every ``--sample`` s the script records the server's resident
memory (/proc), its queue and backlog (map/status), keyframes made / acknowledged, and the
keyframe -> map-update latency (first time a keyframe is seen on the wire -> first MapUpdate
carrying its pose). After the last keyframe it waits until every keyframe is acknowledged.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # runnable without installing

FLEET = "soak"
DOC = REPO / "docs" / "RELIABILITY.md"
MARK = ("<!-- bench:soak:begin -->", "<!-- bench:soak:end -->")


# ---- prepare -----------------------------------------------------------------------------

def _prepare_robot(args: tuple) -> dict:
    """Keyframes of one robot's drive -> CACHE/<robot>.npz (run in a worker process)."""
    seed, sensor, robots, index, frames, spacing, cache = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from agents.describer import DescriberConfig, KeyframeBuilder
    from pinnet.simulator import SimulationConfig, World, plan_fleet, sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    import protocol

    world = World(seed, "town")
    drives = plan_fleet(world, SimulationConfig(world_seed=seed, style="town", robots=robots, frames=frames,
                                                sensor=sensor))
    name, drive = list(drives.items())[index]
    lidar = LidarSimulator(world, sensor_profile(sensor))
    builder = KeyframeBuilder(DescriberConfig("fpfh"))
    picked, last = [], None
    for i, T in enumerate(drive):
        if last is None or np.linalg.norm(T[:3, 3] - last) >= spacing:
            picked.append(i)
            last = T[:3, 3]
    blobs, dense, poses, stamps = [], [], [], []
    cov = np.diag([1e-4] * 3 + [1e-2] * 3)
    origin = np.linalg.inv(drive[0])                 # each robot's odometry frame: its first scan
    for seq, i in enumerate(picked):
        pts = lidar.scan(drive[i], i / 10.0, i, np.random.default_rng([seed, index, i]))
        pose = origin @ drive[i]
        kf, scan = builder.build(name, seq, i, i / 10.0, pts, pose, cov)
        blobs.append(protocol.encode(kf))
        dense.append(np.asarray(scan, np.float32))
        poses.append(pose)
        stamps.append(i / 10.0)
    sizes = np.array([len(b) for b in blobs])
    counts = np.array([len(d) for d in dense])
    np.savez(Path(cache) / f"{name}.npz", blob=np.frombuffer(b"".join(blobs), np.uint8), blob_sizes=sizes,
             dense=np.concatenate(dense), dense_counts=counts, poses=np.array(poses), stamps=np.array(stamps),
             frames=np.array(picked))
    return {"robot": name, "keyframes": len(picked), "length_m": float(np.linalg.norm(np.diff(drive[:, :3, 3], axis=0),
                                                                                    axis=1).sum())}


def prepare(a: argparse.Namespace) -> None:
    from multiprocessing import get_context

    from pinnet.progress import progress_bar

    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    frames = int(a.minutes * 60 * 10)
    jobs = [(a.world_seed, a.sensor, a.robots, i, frames, a.keyframe_distance, str(cache)) for i in range(a.robots)]
    t0 = time.time()
    done = []
    with get_context("spawn").Pool(a.workers) as pool, progress_bar(len(jobs), "prepare", "robot") as bar:
        for r in pool.imap_unordered(_prepare_robot, jobs):
            done.append(r)
            bar.update(1)
    meta = {"world_seed": a.world_seed, "sensor": a.sensor, "minutes": a.minutes, "keyframe_distance": a.keyframe_distance,
            "robots": sorted(done, key=lambda r: r["robot"]), "prepare_s": round(time.time() - t0, 1)}
    (cache / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(json.dumps(meta))


# ---- publish (one process per robot) -----------------------------------------------------

def publish(a: argparse.Namespace) -> None:
    """Feed one robot's keyframes into the agent's outbox + service at their real times."""
    from agents.mapframe import MapFrame
    from agents.outbox import KeyframeRecord, Outbox
    from agents.service import AgentService, ServiceConfig
    from agents.zenoh_session import ZenohConfig

    z = np.load(Path(a.cache) / f"{a.robot}.npz")
    blob, sizes = z["blob"].tobytes(), z["blob_sizes"]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    dense, counts = z["dense"], z["dense_counts"]
    doffsets = np.concatenate([[0], np.cumsum(counts)])
    outbox = Outbox(Path(a.outbox), FLEET, a.robot)
    service = AgentService(ServiceConfig(FLEET, a.robot, ZenohConfig(connect=(a.connect,), mode="client")), outbox,
                           MapFrame(a.robot))
    service.start()
    service.set_state("running")
    t0 = time.monotonic() + float(a.start_in)
    for seq in range(len(sizes)):
        time.sleep(max(0.0, t0 + float(z["stamps"][seq]) - time.monotonic()))
        record = KeyframeRecord(seq, int(z["frames"][seq]), float(z["stamps"][seq]), z["poses"][seq])
        outbox.add(seq, blob[offsets[seq]:offsets[seq + 1]], dense[doffsets[seq]:doffsets[seq + 1]], record)
        service.notify()
    service.set_state("draining")
    deadline = time.monotonic() + float(a.drain_s)
    while time.monotonic() < deadline and not outbox.wait_until_empty(0.5):
        pass
    service.set_state("idle")
    print(json.dumps({"robot": a.robot, "made": len(sizes), "unacked": len(outbox.pending()),
                      "keyframes_sent": service.keyframes_sent}), flush=True)
    # keep serving scan requests until told to stop (the server may still verify our candidates)
    import signal
    import threading

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    stop.wait()
    service.stop()


# ---- run ---------------------------------------------------------------------------------

def _rss_mb(pid: int) -> float | None:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    m = re.search(r"VmRSS:\s+(\d+) kB", text)
    return int(m.group(1)) / 1024 if m else None


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def run(a: argparse.Namespace) -> None:
    import shutil
    import signal

    from replay.processes import free_port, start, stop
    from replay.watch import FleetWatch

    cache, out = Path(a.cache), Path(a.out)
    meta = json.loads((cache / "meta.json").read_text())
    robots = [r["robot"] for r in meta["robots"]]
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    watch = FleetWatch(FLEET, listen=endpoint)
    server = start("mapserver", "mapserver", ["--fleet", FLEET, "--mode", "client", "--connect", endpoint,
                                              "--record", str(out / "run.mcap"), "--out", str(out / "server"),
                                              "--describer", "fpfh", "--status-every", "0"] + a.server_arg,
                   out / "logs")
    deadline = time.monotonic() + 120
    while watch.server_status(timeout=1.0) is None:
        server.check_alive()
        if time.monotonic() > deadline:
            raise SystemExit("the map server did not come up; see " + str(server.log))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    pubs = {}
    for r in robots:
        log = (out / "logs" / f"pub-{r}.log").open("wb")
        pubs[r] = subprocess.Popen([sys.executable, __file__, "publish", "--robot", r, "--cache", str(cache),
                                    "--connect", endpoint, "--outbox", str(out / "outbox" / r), "--start-in", "2",
                                    "--drain-s", str(a.drain_s)], stdout=subprocess.PIPE, stderr=log, env=env)
    duration = max(float(np.load(cache / f"{r}.npz")["stamps"][-1]) for r in robots)
    made = {r: int(len(np.load(cache / f"{r}.npz")["stamps"])) for r in robots}
    samples = []
    t0 = time.monotonic()
    print(f"soak: {len(robots)} robots, {sum(made.values())} keyframes over {duration / 60:.1f} min "
          f"({sum(made.values()) / duration:.2f} keyframes/s); server log {server.log}", file=sys.stderr)
    try:
        while True:
            time.sleep(a.sample)
            server.check_alive()
            status = watch.server_status(timeout=5.0) or {}
            rob = status.get("robots", {})
            snap = watch.snapshot()
            s = {"t": round(time.monotonic() - t0, 1), "rss_mb": _rss_mb(server.proc.pid), "queue": status.get("queue"),
                 "backlog": status.get("backlog", status.get("ready")),
                 "keyframes": sum(v.get("keyframes", 0) for v in rob.values()),
                 "acked": sum(v.get("acked", 0) for v in rob.values()),
                 "seen": len(snap.first_seen), "updated": len(snap.latency_s),
                 "rejected": dict(status.get("rejected_messages", {}))}
            samples.append(s)
            print(f"  [{s['t']:6.0f} s] acked {s['acked']}/{sum(made.values())}, in graph {s['keyframes']}, "
                  f"rss {s['rss_mb']:.0f} MB, queue {s['queue']}", file=sys.stderr)
            finished = s["acked"] >= sum(made.values()) and s["keyframes"] >= sum(made.values())
            if finished or time.monotonic() - t0 > duration + a.drain_s:
                break
        final_status = watch.server_status(timeout=5.0) or {}
        snap = watch.snapshot()
    finally:
        results = {}
        for r, p in pubs.items():
            p.send_signal(signal.SIGTERM)
        for r, p in pubs.items():
            try:
                line = p.communicate(timeout=30)[0].decode().strip().splitlines()
                results[r] = json.loads(line[-1]) if line else None
            except (subprocess.TimeoutExpired, ValueError):
                p.kill()
                results[r] = None
        t_stop = time.monotonic()
        codes = stop([server], timeout_s=a.stop_timeout)     # SIGTERM: final full solve + exports
        shutdown_s = round(time.monotonic() - t_stop, 1)
        watch.close()
    lat = [snap.latency_s[k] for k in sorted(snap.latency_s, key=lambda k: snap.first_seen[k])]
    third = len(lat) // 3
    rss = [s["rss_mb"] for s in samples if s["rss_mb"] is not None]
    server_report = {}
    if (out / "server" / "report.json").is_file():
        server_report = json.loads((out / "server" / "report.json").read_text())
    robots_status = final_status.get("robots", {})
    result = {
        "robots": len(robots), "minutes": round(duration / 60, 2), "world_seed": meta["world_seed"],
        "sensor": meta["sensor"], "keyframe_distance": meta["keyframe_distance"],
        "keyframes_made": sum(made.values()), "keyframe_rate_per_s": round(sum(made.values()) / duration, 3),
        "acked": sum(v.get("acked", 0) for v in robots_status.values()),
        "in_graph": sum(v.get("keyframes", 0) for v in robots_status.values()),
        "unacked_at_end": {r: (v or {}).get("unacked") for r, v in results.items()},
        "latency_s": {"p50": _percentile(lat, 50), "p99": _percentile(lat, 99), "max": max(lat) if lat else None,
                      "p50_first_third": _percentile(lat[:third], 50), "p50_last_third": _percentile(lat[-third:], 50)
                      if third else None, "n": len(lat)},
        "rss_mb": {"first": rss[0] if rss else None, "max": max(rss) if rss else None,
                   "last": rss[-1] if rss else None},
        "max_queue": max((s["queue"] or 0) for s in samples) if samples else None,
        "rejected_messages": final_status.get("rejected_messages", {}),
        "loops": final_status.get("loops"),
        "candidates": sum(v.get("candidates", 0) for v in robots_status.values()),
        "wall_s": round(time.monotonic() - t0, 1), "exit_codes": codes, "server_shutdown_s": shutdown_s,
        "server_timing_s": server_report.get("timing_s"), "samples": samples,
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    _plot(out / "soak.png", samples, snap)
    print(json.dumps({k: v for k, v in result.items() if k != "samples"}, indent=2))


def _plot(path: Path, samples: list[dict], snap) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    t = [s["t"] for s in samples]
    ax[0].plot(t, [s["rss_mb"] for s in samples])
    ax[0].set(title="server resident memory", xlabel="s", ylabel="MB")
    ax[1].plot(t, [s["acked"] for s in samples], label="acknowledged")
    ax[1].plot(t, [s["keyframes"] for s in samples], label="in the graph")
    ax[1].plot(t, [s["seen"] for s in samples], label="published", ls="--")
    ax[1].set(title="keyframes", xlabel="s")
    ax[1].legend()
    if snap.first_seen:
        t_first = min(snap.first_seen.values())
        keys = sorted(snap.latency_s, key=lambda k: snap.first_seen[k])
        ax[2].plot([snap.first_seen[k] - t_first for k in keys], [snap.latency_s[k] for k in keys], ".", ms=2)
    ax[2].set(title="keyframe -> map update latency", xlabel="s (first seen)", ylabel="s")
    fig.tight_layout()
    fig.savefig(path, dpi=80)


# ---- docs --------------------------------------------------------------------------------

def docs(a: argparse.Namespace) -> None:
    r = json.loads(Path(a.result).read_text())
    lat, rss = r["latency_s"], r["rss_mb"]

    def f(x, fmt="{:.2f}"):
        return "-" if x is None else fmt.format(x)

    lines = [MARK[0],
             f"{r['robots']} robots x {r['minutes']} min ({r['sensor']}, town seed {r['world_seed']}, a keyframe every "
             f"{r['keyframe_distance']} m: {r['keyframes_made']} keyframes, {r['keyframe_rate_per_s']} keyframes/s for "
             f"the fleet), measured by `{a.command}`:", "",
             "| figure | value |", "|---|---|",
             f"| keyframes made / acknowledged / in the graph | {r['keyframes_made']} / {r['acked']} / {r['in_graph']} |",
             f"| keyframe -> map-update latency | p50 {f(lat['p50'])} s, p99 {f(lat['p99'])} s, max {f(lat['max'])} s |",
             f"| latency p50, first / last third of the run | {f(lat['p50_first_third'])} s / {f(lat['p50_last_third'])} s |",
             f"| server resident memory | {f(rss['first'], '{:.0f}')} MB at the start, {f(rss['max'], '{:.0f}')} MB "
             f"at most, {f(rss['last'], '{:.0f}')} MB at the end |",
             f"| largest inbox queue | {r['max_queue']} |",
             f"| rejected messages | {json.dumps(r['rejected_messages']) or '{}'} |",
             f"| loops accepted | {r['loops']} |",
             f"| wall time | {r['wall_s']} s |", "", MARK[1]]
    text = DOC.read_text()
    start, end = text.index(MARK[0]), text.index(MARK[1]) + len(MARK[1])
    DOC.write_text(text[:start] + "\n".join(lines) + text[end:])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    pr = sub.add_parser("prepare")
    pr.add_argument("--robots", type=int, default=10)
    pr.add_argument("--minutes", type=float, default=10.0)
    pr.add_argument("--world-seed", type=int, default=230, help="an evaluation-split town (200-399)")
    pr.add_argument("--sensor", default="vlp16")
    pr.add_argument("--keyframe-distance", type=float, default=3.0)
    pr.add_argument("--workers", type=int, default=2)
    pr.add_argument("--cache", required=True)
    pu = sub.add_parser("publish")
    for opt in ("--robot", "--cache", "--connect", "--outbox"):
        pu.add_argument(opt, required=True)
    pu.add_argument("--start-in", default="2")
    pu.add_argument("--drain-s", default="600")
    ru = sub.add_parser("run")
    ru.add_argument("--cache", required=True)
    ru.add_argument("--out", required=True)
    ru.add_argument("--sample", type=float, default=10.0, help="s between samples")
    ru.add_argument("--drain-s", type=float, default=600.0, help="s to wait for acks after the last keyframe")
    ru.add_argument("--server-arg", action="append", default=[], help="extra pinnet-mapserver argument")
    ru.add_argument("--stop-timeout", type=float, default=900.0, help="s the server may take to shut down")
    do = sub.add_parser("docs")
    do.add_argument("--result", required=True)
    do.add_argument("--command", default="bench/soak.py prepare --robots 10 --minutes 10 && bench/soak.py run")
    a = p.parse_args()
    {"prepare": prepare, "publish": publish, "run": run, "docs": docs}[a.cmd](a)


if __name__ == "__main__":
    main()
