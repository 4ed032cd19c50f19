"""A router configured by pinnet-fleet-access: TLS, per-robot passwords and an ACL that keeps
every robot to its own keys. Real map server (router mode), real Zenoh clients over TLS."""

from __future__ import annotations

import dataclasses
import json
import time

import pytest

import protocol
from conftest import FakeRobot, RunningAgent, agent_wait_for, drive_fleet, free_tcp_endpoint, interleaved
from mapserver.access import AccessError, acl, load_fleet_file, provision

pytestmark = pytest.mark.timeout(180)


def _fleet_file(tmp_path, port, robots=("r1", "r2", "robot0"), extra=""):
    text = (f'fleet = "f1"\nlisten = ["tls/127.0.0.1:{port}"]\nconnect = ["tls/localhost:{port}"]\n'
            'tls_hosts = ["localhost", "127.0.0.1"]\n' + extra
            + "".join(f'[[robots]]\nname = "{r}"\n' for r in robots))
    path = tmp_path / "fleet.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    """A map server that is the fleet's router, configured only by the generated router.json5."""
    from mapserver.server import MapServer, ServerConfig, ZenohConfig

    tmp = tmp_path_factory.mktemp("access")
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    done = provision(load_fleet_file(_fleet_file(tmp, port)), tmp / "secrets", tls=True)
    server = MapServer(ServerConfig(fleet="f1", record=tmp / "run.mcap",
                                    zenoh=ZenohConfig(mode=None, listen=(), file=done.router)))
    server.start()
    yield server, done, port
    server.stop()


def _open(config: dict):
    import zenoh

    return zenoh.open(zenoh.Config.from_json5(json.dumps(config)))


def test_generated_files_keep_secrets_private_and_passwords_across_runs(tmp_path):
    path = _fleet_file(tmp_path, 7447)
    first = provision(load_fleet_file(path), tmp_path / "s")
    for f in (first.users, first.router, *first.robots.values()):
        assert f.stat().st_mode & 0o077 == 0, f
    first_text = first.users.read_text()
    users = dict(line.split(":", 1) for line in first_text.split())
    assert set(users) == {"mapserver", "r1", "r2", "robot0"} and len(set(users.values())) == 4
    again = provision(load_fleet_file(path), tmp_path / "s")
    assert again.users.read_text() == first_text        # adding nobody re-provisions nobody
    rotated = provision(load_fleet_file(path), tmp_path / "s", rotate=True)
    assert rotated.users.read_text() != first_text
    rules = acl(load_fleet_file(path))
    assert rules["default_permission"] == "deny"
    assert {"pinnet/f1/r1/**"} <= {k for r in rules["rules"] if r["id"].startswith("robot_r1") for k in r["key_exprs"]}


@pytest.mark.parametrize("body, error", [
    ('fleet = "f1"\n', "at least one \\[\\[robots\\]\\]"),
    ('fleet = "f1"\n[[robots]]\nname = "map"\n', "robots\\[0\\].name"),
    ('fleet = "f1"\n[[robots]]\nname = "a"\n[[robots]]\nname = "a"\n', "duplicate robot name"),
    ('fleet = "f1"\nlisten = 7447\n[[robots]]\nname = "a"\n', "listen must be"),
    ('fleet = "f1"\ncolour = "red"\n[[robots]]\nname = "a"\n', "unknown key"),
    ('fleet = "f1\n', "not valid TOML"),
])
def test_bad_fleet_files_are_clear_errors(tmp_path, body, error):
    (tmp_path / "f.toml").write_text(body)
    with pytest.raises(AccessError, match=error):
        load_fleet_file(tmp_path / "f.toml")


def test_robots_with_their_credentials_are_mapped_through_the_tls_acl_router(secured, fleet_keyframes):
    server, done, _ = secured
    robots = {r: FakeRobot("f1", r, scans=fleet_keyframes["scans"][r], config_file=done.robots[r]) for r in ("r1", "r2")}
    try:
        drive_fleet(robots, interleaved(fleet_keyframes["keyframes"]))
        assert server.wait_idle(60)
        status = server.status()
        assert {r: status["robots"][r]["keyframes"] for r in ("r1", "r2")} == {"r1": 6, "r2": 6}
        # the scan queries and replies of loop verification pass the ACL too: r2 got merged
        assert status["robots"]["r2"]["merged"] and robots["r2"].scan_queries

        # r2 writing under r1's key is dropped by the router: the server never sees it
        rejected = dict(status["rejected_messages"])
        spoof = fleet_keyframes["keyframes"]["r1"][-1]
        spoof = dataclasses.replace(spoof, seq=6)
        robots["r2"].put(protocol.keyframe_key("f1", "r1", 6), protocol.encode(spoof))
        # ... while a body naming r1 under r2's own key reaches the server and is refused there
        robots["r2"].put(protocol.keyframe_key("f1", "r2", 6), protocol.encode(spoof))
        agent_wait_for(lambda: server.status()["rejected_messages"].get("robot_mismatch", 0)
                       > rejected.get("robot_mismatch", 0), 10, "the mismatched body to be refused")
        time.sleep(0.5)
        after = server.status()
        assert after["robots"]["r1"]["keyframes"] == 6 and 6 not in robots["r1"].acks
        assert sum(after["rejected_messages"].values()) == sum(rejected.values()) + 1

        # r2 cannot read r1's keyframes; r1 still gets its own acks (the subscription works)
        sniffed = []
        sub = robots["r2"].session.declare_subscriber("pinnet/f1/r1/**", lambda s: sniffed.append(str(s.key_expr)))
        time.sleep(0.3)
        n_acks = len(robots["r1"].acks)
        robots["r1"].send(fleet_keyframes["keyframes"]["r1"][0])        # a duplicate: re-acknowledged
        agent_wait_for(lambda: len(robots["r1"].acks) > n_acks, 10, "r1's re-acknowledgement")
        time.sleep(0.3)
        assert sniffed == []
        sub.undeclare()
    finally:
        for robot in robots.values():
            robot.close()


def test_the_agent_runs_with_its_generated_config_file(secured, agent_config, tmp_path):
    from agents.zenoh_session import ZenohConfig

    server, done, _ = secured
    running = RunningAgent(agent_config("tcp/127.0.0.1:1", zenoh=ZenohConfig(mode=None, file=done.robots["robot0"])))
    try:
        agent_wait_for(lambda: running.agent.service.state == "idle", 60, "every keyframe acknowledged")
        assert running.agent.service.keyframes_sent == 8
        # the status snapshot trails the worker a little
        agent_wait_for(lambda: server.status()["robots"]["robot0"]["acked"] == 8, 10, "8 keyframes acked")
        assert server.status()["robots"]["robot0"]["connected"]          # its liveliness token got through
    finally:
        running.stop()


def test_clients_without_the_right_password_or_the_fleet_ca_are_refused(secured):
    _, done, port = secured
    base = json.loads(done.robots["r1"].read_text().split("\n", 1)[1])
    ok = _open(base)                      # the generated configuration itself connects
    ok.close()
    no_auth = json.loads(json.dumps(base))
    del no_auth["transport"]["auth"]
    wrong = json.loads(json.dumps(base))
    wrong["transport"]["auth"]["usrpwd"]["password"] = "guess"
    other_user = json.loads(json.dumps(base))
    other_user["transport"]["auth"]["usrpwd"]["user"] = "r2"       # r1's password, r2's name
    no_ca = json.loads(json.dumps(base))
    del no_ca["transport"]["link"]
    plain = json.loads(json.dumps(base))
    plain["connect"]["endpoints"] = [f"tcp/127.0.0.1:{port}"]
    for name, config in {"no credentials": no_auth, "wrong password": wrong, "another user's name": other_user,
                         "no CA (cannot verify the router)": no_ca, "plain TCP": plain}.items():
        config.setdefault("connect", {})["timeout_ms"] = 2000
        with pytest.raises(Exception):
            _open(config).close()
            pytest.fail(f"{name}: connected")


def test_the_cli_writes_the_files_and_refuses_tls_endpoints_without_tls(tmp_path):
    from typer.testing import CliRunner

    from mapserver.access_cli import app

    path = _fleet_file(tmp_path, 7447)                       # tls/ endpoints
    refused = CliRunner().invoke(app, [str(path), "--out", str(tmp_path / "s")])
    assert refused.exit_code == 2 and "add --tls" in refused.output
    plain = tmp_path / "plain.toml"
    plain.write_text(path.read_text().replace("tls/", "tcp/"))
    done = CliRunner().invoke(app, [str(plain), "--out", str(tmp_path / "p")])
    assert done.exit_code == 0, done.output
    assert (tmp_path / "p").stat().st_mode & 0o077 == 0
    assert sorted(p.name for p in (tmp_path / "p" / "robots").iterdir()) == ["r1.json5", "r2.json5", "robot0.json5"]
