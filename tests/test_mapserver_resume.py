"""--resume: a server rebuilt from its MCAP log reaches the same graph as the run that wrote
it (same keyframes, same accepted loops, poses within 1e-6 m), with no robot needed for what
the log already decided; and a server process killed with SIGKILL in the middle of its work,
then resumed in place, ends exactly where an uninterrupted run over the same inputs ends."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mapserver.recorder import JOURNAL_TOPIC, LogReader, read_json
from mapserver.server import MapServer, ServerConfig, ZenohConfig

from conftest import FakeRobot, drive_fleet, free_tcp_endpoint, interleaved, wait_for_server

pytestmark = pytest.mark.timeout(240)

REPO = Path(__file__).resolve().parents[1]
KILL_AFTER = 6   # acknowledged keyframes (of 12) before the SIGKILL


def assert_same_graph(server: MapServer, reference) -> None:
    assert server.accepted_loops() == reference.loop_pairs
    poses = {r: P for r, (_, P) in server.graph.keyframe_poses().items()}
    assert set(poses) == set(reference.poses)
    for robot, P in poses.items():
        assert P.shape == reference.poses[robot].shape
        assert np.abs(P - reference.poses[robot]).max() < 1e-6, robot
    assert server.graph.merged() == {"r1": True, "r2": True}


def journal_ops(path: Path) -> list[dict]:
    return [read_json(m) for m in LogReader(path) if m.topic == JOURNAL_TOPIC]


def test_resume_from_a_closed_log_rebuilds_the_same_graph_without_any_robot(fleet_run, tmp_path):
    server = MapServer(ServerConfig(fleet="f1", record=tmp_path / "resumed.mcap", resume=fleet_run.record,
                                    zenoh=ZenohConfig(listen=(free_tcp_endpoint(),))))
    server.start()
    try:
        assert server.resume_report.complete and server.resume_report.dropped_bytes == 0
        assert server.wait_idle(30)
        assert_same_graph(server, fleet_run)       # loop verdicts re-applied, no scan fetched
        status = server.status()
        for robot in ("r1", "r2"):
            for key in ("keyframes", "acked", "candidates", "verified", "rejected"):
                assert status["robots"][robot][key] == fleet_run.status["robots"][robot][key], (robot, key)
        assert status["loops"] == fleet_run.status["loops"] and status["pending_candidates"] == 0
    finally:
        server.stop()
    assert_same_graph(server, fleet_run)           # nothing changed since: no extra optimisation
    # The new log holds everything of the old one, then carries on.
    old = [(m.topic, m.data) for m in LogReader(fleet_run.record)]
    new = [(m.topic, m.data) for m in LogReader(tmp_path / "resumed.mcap")]
    assert new[: len(old)] == old


def start_cli_server(record: Path, listen: str, connect: list[str], *, resume: bool) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "mapserver", "--fleet", "f1", "--record", str(record), "--listen", listen,
           "--status-every", "0", "--log-level", "WARNING"]
    for endpoint in connect:
        cmd += ["--connect", endpoint]
    if resume:
        cmd += ["--resume", str(record)]
    return subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def test_kill_9_at_any_moment_then_resume_equals_the_uninterrupted_run(fleet_run, tmp_path):
    data = fleet_run.data
    order = interleaved(data["keyframes"])
    robot_endpoints = {r: free_tcp_endpoint() for r in ("r1", "r2")}
    # The robots listen and the server connects to them, so each new server process finds
    # them again without relying on client reconnection.
    robots = {r: FakeRobot("f1", r, listen=[ep], scans=data["scans"][r]) for r, ep in robot_endpoints.items()}
    record = tmp_path / "killed.mcap"
    server_endpoint = free_tcp_endpoint()
    try:
        proc = start_cli_server(record, server_endpoint, list(robot_endpoints.values()), resume=False)
        try:
            wait_for_server(robots["r1"].session, "f1", timeout=90)
            drive_fleet(robots, order[:KILL_AFTER])
            time.sleep(0.2)                      # die in the middle of processing
        finally:
            proc.kill()                          # SIGKILL: no shutdown code runs
            _, err = proc.communicate(timeout=30)
        assert proc.returncode == -9, err.decode()[-2000:]
        ops = journal_ops(record)
        logged = sum(1 for m in LogReader(record) if m.topic.endswith("/keyframe"))
        assert logged == KILL_AFTER                # everything acknowledged survived the kill
        assert sum(op["op"] == "kf" for op in ops) < KILL_AFTER or ops[-1]["op"] != "opt", \
            "the kill came after all processing: this run tests nothing"
        # Resume in place (--record = --resume): the log is rewritten, then continued.
        server = MapServer(ServerConfig(fleet="f1", record=record, resume=record,
                                        zenoh=ZenohConfig(listen=(server_endpoint,),
                                                          connect=tuple(robot_endpoints.values()))))
        server.start()
        try:
            wait_for_server(robots["r1"].session, "f1", timeout=30)
            drive_fleet(robots, order[KILL_AFTER:])
            assert server.wait_idle(60)
        finally:
            server.stop()
    finally:
        for robot in robots.values():
            robot.close()
    assert_same_graph(server, fleet_run)
    # One continuous journal: every keyframe and every loop verdict exactly once.
    ops = journal_ops(record)
    kfs = [(op["robot"], op["seq"]) for op in ops if op["op"] == "kf"]
    assert sorted(kfs) == sorted((kf.robot, kf.seq) for kf in order) and len(set(kfs)) == 12
    verdicts = [op["id"] for op in ops if op["op"] in ("loop", "drop")]
    assert len(verdicts) == len(set(verdicts))
