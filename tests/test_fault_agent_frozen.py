"""An agent process frozen with SIGSTOP for 30 s, then resumed, loses no keyframe: its link
to the server times out meanwhile (the server sees it leave), and on SIGCONT it reconnects
and delivers everything exactly once. Real server, real agent process, real sockets."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import agent_wait_for, query_map_status, zenoh_peer

pytestmark = pytest.mark.timeout(240)

FROZEN_S = 30.0


def test_an_agent_frozen_for_30_s_loses_no_keyframe(small_fleet, mapserver_factory, tmp_path):
    root, _, _ = small_fleet
    server = mapserver_factory(fleet="f1")
    # playback at 1/10 of real time: the 8 frames take ~8 s, so the freeze lands mid-run
    cmd = [sys.executable, "-m", "agents", "--fleet", "f1", "--robot", "robot0", "--source", f"kitti:{root / 'robot0'}",
           "--connect", server.endpoint, "--describer", "fpfh", "--odometry", str(root / "robot0" / "poses.txt"),
           "--keyframe-distance", "0", "--rate", "0.1", "--outbox", str(tmp_path / "outbox"),
           "--exit-after-idle", "1", "--quiet"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    agent = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    observer = zenoh_peer(connect=[server.endpoint])

    def robot():
        status = query_map_status(observer, "f1", timeout=1.0) or {}
        return status.get("robots", {}).get("robot0", {})

    try:
        agent_wait_for(lambda: robot().get("acked", 0) >= 1, 60, "the first keyframe acknowledged")
        agent.send_signal(signal.SIGSTOP)
        before = robot()["acked"]
        t0 = time.monotonic()
        agent_wait_for(lambda: robot().get("connected") is False, 15, "the server to see the frozen robot leave")
        time.sleep(max(0.0, FROZEN_S - (time.monotonic() - t0)))
        assert robot()["acked"] == before                   # nothing moved while frozen
        agent.send_signal(signal.SIGCONT)
        _, err = agent.communicate(timeout=120)
        assert agent.returncode == 0, err[-2000:]
        final = robot()
        assert final["keyframes"] == final["acked"] == 8, final   # all of them, each once
        assert final["connected"] is False and before < 8          # it came back, finished, left
        assert not server.status()["rejected_messages"].get("gap_overflow")
        print(f"\nfrozen {FROZEN_S:.0f} s after {before} acked keyframes; afterwards {final['keyframes']} in the "
              f"graph, {final['acked']} acknowledged, agent exit code {agent.returncode}")
    finally:
        if agent.poll() is None:
            agent.send_signal(signal.SIGCONT)
            agent.kill()
            agent.wait()
        observer.close()
