"""Under a backlog the server sheds loop queries, never keyframes: everything is acknowledged
and enters the graph, some keyframes skip their loop query, and without a backlog none do."""

from __future__ import annotations

import pytest

from conftest import FakeRobot, agent_wait_for, interleaved

pytestmark = pytest.mark.timeout(180)


def _flood(server, fleet_keyframes):
    robots = {r: FakeRobot("f1", r, connect=[server.endpoint], scans=fleet_keyframes["scans"][r]) for r in ("r1", "r2")}
    try:
        agent_wait_for(lambda: server.status()["robots"] is not None, 10, "the server")
        import time

        time.sleep(0.5)                                   # the robots' sessions are routed
        for kf in interleaved(fleet_keyframes["keyframes"]):   # all at once: a burst the worker cannot keep up with
            robots[kf.robot].send(kf)
        for r, robot in robots.items():
            assert robot.wait_acked(range(6), 30), f"{r} acked {robot.acks}"
        assert server.wait_idle(60)
        return server.status()
    finally:
        for robot in robots.values():
            robot.close()


def test_a_burst_sheds_loop_queries_but_no_keyframe(mapserver_factory, fleet_keyframes):
    status = _flood(mapserver_factory(shed_backlog=2), fleet_keyframes)
    robots = status["robots"]
    assert {r: robots[r]["keyframes"] for r in ("r1", "r2")} == {"r1": 6, "r2": 6}
    assert sum(robots[r]["shed_queries"] for r in ("r1", "r2")) > 0
    assert not status["rejected_messages"]


def test_without_a_backlog_nothing_is_shed(mapserver_factory, fleet_keyframes):
    status = _flood(mapserver_factory(shed_backlog=0), fleet_keyframes)
    assert all(status["robots"][r]["shed_queries"] == 0 for r in ("r1", "r2"))
    assert status["robots"]["r2"]["merged"]
