"""`pinnet-agent` / `python -m agents`: helpful --help, clear errors for bad arguments (exit
status 2, no traceback), and a clean shutdown on SIGTERM (token undeclared, files written)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from typer.testing import CliRunner

from agents.cli import app
from conftest import REPO_ROOT, agent_free_endpoint, agent_wait_for


def _cli(*args: str, env: dict | None = None):
    return CliRunner().invoke(app, list(args), env=env)


def test_help_lists_the_options_and_an_example():
    proc = subprocess.run([sys.executable, "-m", "agents", "--help"], capture_output=True, text=True, timeout=60,
                          cwd=REPO_ROOT)
    assert proc.returncode == 0
    for word in ("--fleet", "--robot", "--source", "kitti:DIR", "pcd:DIR", "mcap:FILE", "--connect", "--odometry",
                 "--describer", "--rate", "--outbox", "--frames", "--trajectory-out", "--exit-after-idle", "Example:"):
        assert word in proc.stdout, word


def test_bad_source_kind_is_a_clear_error_without_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "agents", "--fleet", "f1", "--robot", "r1", "--source", "bag:/x",
                           "--connect", "tcp/127.0.0.1:7447", "--outbox", str(tmp_path / "ob")],
                          capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
    assert proc.returncode == 2
    assert "unknown source kind 'bag'" in proc.stderr and "kitti:DIR, pcd:DIR or mcap:FILE" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_missing_source_folder_is_reported_with_its_path(tmp_path):
    result = _cli("--fleet", "f1", "--robot", "r1", "--source", f"kitti:{tmp_path / 'nope'}",
                  "--connect", "tcp/127.0.0.1:7447", "--outbox", str(tmp_path / "ob"))
    assert result.exit_code == 2
    assert f"{tmp_path / 'nope'} does not exist" in result.output


@pytest.mark.parametrize("args, message", [
    (["--frames", "5"], "expected A:B"),
    (["--frames", "9:3"], "0 <= A < B"),
    (["--rate", "fast"], "or 'max'"),
    (["--connect", "localhost"], "expected <protocol>/<address>"),
    (["--robot", "map"], "robot"),
    (["--mode", "router"], "expected peer or client"),
])
def test_bad_arguments_are_refused_before_anything_runs(small_fleet, tmp_path, args, message):
    root, _, _ = small_fleet
    base = {"--fleet": "f1", "--robot": "r1", "--source": f"kitti:{root / 'robot0'}",
            "--connect": "tcp/127.0.0.1:7447", "--outbox": str(tmp_path / "ob"), "--describer": "fpfh"}
    base.update(dict(zip(args[::2], args[1::2])))
    result = _cli(*[x for kv in base.items() for x in kv])
    assert result.exit_code == 2, result.output
    assert message in result.output


def test_no_endpoint_is_refused(small_fleet, tmp_path):
    root, _, _ = small_fleet
    result = _cli("--fleet", "f1", "--robot", "r1", "--source", f"kitti:{root / 'robot0'}")
    assert result.exit_code == 2 and "--connect tcp/127.0.0.1:7447" in result.output


def test_pinnet_describer_without_weights_suggests_fpfh(small_fleet, tmp_path):
    root, _, _ = small_fleet
    result = _cli("--fleet", "f1", "--robot", "r1", "--source", f"kitti:{root / 'robot0'}", "--connect",
                  "tcp/127.0.0.1:7447", "--outbox", str(tmp_path / "ob"), "--describer", "pinnet",
                  env={"PINNET_WEIGHTS": str(tmp_path / "missing.pt")})
    assert result.exit_code == 2
    assert "PinNet weights not found" in result.output and "--describer fpfh" in result.output


@pytest.mark.timeout(120)
def test_agent_process_serves_until_sigterm_then_shuts_down_cleanly(small_fleet, tmp_path, agent_harness):
    root, _, _ = small_fleet
    endpoint = agent_free_endpoint()
    server = agent_harness.start_server(endpoint)
    proc = subprocess.Popen(
        [sys.executable, "-m", "agents", "--fleet", "f1", "--robot", "robot0", "--source", f"kitti:{root / 'robot0'}",
         "--connect", endpoint, "--odometry", str(root / "robot0" / "poses.txt"), "--describer", "fpfh",
         "--rate", "max", "--outbox", str(tmp_path / "ob"), "--trajectory-out", str(tmp_path / "traj"),
         "--keyframe-distance", "0.05", "--quiet"],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        agent_wait_for(lambda: any(s.state == "idle" for s in server.status), 90, "the agent to become idle")
        assert "robot0" in server.alive
        time.sleep(1.0)
        assert proc.poll() is None                      # idle agents stay up (no --exit-after-idle)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert "all acknowledged" in stderr
    agent_wait_for(lambda: "robot0" not in server.alive, 5, "the liveliness token to disappear")
    assert server.status[-1].state == "stopped"
    kf_lines = (tmp_path / "traj" / "robot0" / "keyframes.txt").read_text().splitlines()
    assert len(kf_lines) == len(set(server.seqs("robot0"))) >= 2
    assert len((tmp_path / "traj" / "robot0" / "odometry.txt").read_text().splitlines()) == 8
