"""The map server with a prior map (--prior-map): a robot that starts somewhere inside the
mapped area, in an odometry frame of its own, is localised from its dense scan and ends up
placed in the map's frame; --resume rebuilds that exactly; pinnet/<fleet>/map/localize answers
a single keyframe from a known place and refuses garbage. Real Zenoh sessions on loopback, a
real descriptor map (FPFH), real gtsam."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

import protocol
from conftest import FakeRobot, query_map_status, wait_for_server, zenoh_peer
from pinnet.evaluation import registration_errors

FLEET = "pm"


def _dense(scan: np.ndarray) -> np.ndarray:
    """A ScanReply's points: the scan on the 0.4 m voxel grid the agents use."""
    import small_gicp

    cloud = small_gicp.voxelgrid_sampling(np.asarray(scan[:, :3], dtype=np.float64), 0.4)
    return np.ascontiguousarray(np.asarray(cloud.points())[:, :3], dtype=np.float32)


@pytest.fixture(scope="module")
def robot_in_map(localization_area):
    """Robot 'r0' drives the mapped streets the other way: its two keyframes are the area's
    query scans (24 m apart). Its odometry frame is its own: rotated 40 deg and shifted from
    the map frame. Returns (keyframes, dense scans by seq, map-frame GT per keyframe)."""
    from pinnet.describers.fpfh import FPFHDescriber

    yaw = np.radians(40.0)
    world_from_odom = np.eye(4)
    world_from_odom[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    world_from_odom[:3, 3] = (30.0, -12.0, 0.5)
    describer = FPFHDescriber()
    cov = np.diag([1e-4] * 3 + [1e-2] * 3)
    kfs, scans, gt = [], {}, []
    for seq, (scan, T_world) in enumerate(localization_area.queries):
        d = describer.describe(scan[:, :3])
        scans[seq] = _dense(scan)
        kfs.append(protocol.Keyframe(
            robot="r0", seq=seq, stamp=float(seq), frame_index=seq,
            odom_pose=np.linalg.inv(world_from_odom) @ T_world, odom_cov=cov,
            keypoints=d.keypoints, descriptors=d.descriptors.astype(np.float16), scores=d.scores,
            normals=d.normals))
        gt.append(T_world)
    return kfs, scans, np.stack(gt)


@pytest.fixture(scope="module")
def served(localization_area, robot_in_map, tmp_path_factory):
    """One server with the prior map; r0 sends its keyframes (stop-and-wait); then the test
    body queries map/localize while the server still runs."""
    from conftest import free_tcp_endpoint
    from mapserver.prior_map import PriorMapConfig
    from mapserver.server import MapServer, ServerConfig, ZenohConfig

    kfs, scans, _ = robot_in_map
    tmp = tmp_path_factory.mktemp("prior_map")
    endpoint = free_tcp_endpoint()
    server = MapServer(ServerConfig(fleet=FLEET, record=tmp / "run.mcap", zenoh=ZenohConfig(listen=(endpoint,)),
                                    prior_map=PriorMapConfig(localization_area.map_path), describer="fpfh"))
    server.start()
    observer = zenoh_peer(connect=[endpoint])
    robot = FakeRobot(FLEET, "r0", connect=[endpoint], scans=scans)
    try:
        wait_for_server(observer, FLEET)
        for kf in kfs:
            assert robot.send_until_acked(kf, timeout=20)
        assert server.wait_idle(60)
        yield server, observer, tmp
    finally:
        robot.close()
        server.stop()
        observer.close()


def _localize(session, payload: bytes, timeout: float = 60.0) -> dict:
    replies = [r for r in session.get(protocol.map_localize_key(FLEET), payload=payload, timeout=timeout)]
    oks = [r.ok for r in replies if r.ok is not None]
    assert len(oks) == 1, f"{len(replies)} replies"
    assert str(oks[0].key_expr) == protocol.map_localize_key(FLEET)
    return json.loads(oks[0].payload.to_bytes())


@pytest.mark.timeout(180)
def test_a_robot_starting_inside_the_prior_map_is_placed_in_the_map_frame(served, robot_in_map) -> None:
    server, observer, _ = served
    _, _, gt = robot_in_map
    status = query_map_status(observer, FLEET)
    r0 = status["robots"]["r0"]
    assert r0["merged"] and r0["localized"] == 1 and r0["localizations"] == 1, r0
    assert status["prior_map"]["anchors"] == 1
    seqs, P = server.graph.keyframe_poses()["r0"]
    re, te = registration_errors(P, gt)       # the map frame IS the prior map's: no alignment
    assert te.max() <= 0.3 and re.max() <= 1.0, (te, re)
    print(f"placed in the prior map: TE {te.round(3).tolist()} m, RE {re.round(3).tolist()} deg")
    update = server.map_update()
    assert update.merged["r0"]
    T_map_odom = update.map_from_odom["r0"]
    assert np.abs(T_map_odom @ robot_in_map[0][1].odom_pose - gt[1])[:3, 3].max() <= 0.3


@pytest.mark.timeout(120)
def test_the_localize_queryable_answers_a_keyframe_from_a_known_place(served, robot_in_map) -> None:
    _, observer, _ = served
    _, scans, gt = robot_in_map
    reply = _localize(observer, protocol.encode(protocol.LocalizeRequest(points=scans[1], voxel_size=0.4)))
    assert reply["T"] is not None, reply
    T = np.asarray(reply["T"]).reshape(1, 4, 4)
    re, te = registration_errors(T, gt[1:2])
    assert te[0] <= 0.3 and re[0] <= 1.0, (te, re)
    print(f"map/localize: TE {te[0]:.3f} m, RE {re[0]:.3f} deg, inlier ratio {reply['inlier_ratio']:.3f}")
    assert 0.0 <= reply["inlier_ratio"] <= 1.0 and reply["candidates"]


@pytest.mark.timeout(60)
def test_the_localize_queryable_refuses_garbage_and_keeps_serving(served) -> None:
    _, observer, _ = served
    before = query_map_status(observer, FLEET)["rejected_messages"]
    bad = _localize(observer, b"\x93not msgpack at all")
    assert bad["reason"] == "malformed" and "LocalizeRequest" in bad["error"]
    wrong = _localize(observer, protocol.encode(protocol.Ack(robot="r0", seq=0)))
    assert wrong["reason"] == "wrong_kind"
    empty = _localize(observer, b"")
    assert "error" in empty
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        after = query_map_status(observer, FLEET)["rejected_messages"]
        if sum(after.values()) - sum(before.values()) >= 3:
            break
        time.sleep(0.05)
    assert after.get("malformed", 0) >= before.get("malformed", 0) + 2, after
    assert after.get("wrong_kind", 0) == before.get("wrong_kind", 0) + 1, after
    tiny = _localize(observer, protocol.encode(protocol.LocalizeRequest(points=np.zeros((5, 3), np.float32),
                                                                        voxel_size=0.4)))
    assert tiny["T"] is None            # nothing to describe: not localisable, still an answer


@pytest.mark.timeout(120)
def test_resume_rebuilds_the_placement_exactly_and_needs_the_prior_map(served, localization_area, tmp_path) -> None:
    from mapserver.prior_map import PriorMapConfig
    from mapserver.server import MapServer, ServerConfig, ZenohConfig

    server, _, tmp = served
    live = server.graph.keyframe_poses()["r0"][1].copy()
    server.stop()                    # the log is complete now (the fixture's stop is a no-op)
    from conftest import free_tcp_endpoint

    again = MapServer(ServerConfig(fleet=FLEET, record=tmp_path / "again.mcap", resume=tmp / "run.mcap",
                                   zenoh=ZenohConfig(listen=(free_tcp_endpoint(),)),
                                   prior_map=PriorMapConfig(localization_area.map_path), describer="fpfh"))
    again.start()
    try:
        assert again.wait_idle(30)
        assert again.graph.merged()["r0"]
        np.testing.assert_allclose(again.graph.keyframe_poses()["r0"][1], live, atol=1e-6)
        assert again.status()["robots"]["r0"]["localizations"] == 1    # re-applied, not re-localised
    finally:
        again.stop()
    without = MapServer(ServerConfig(fleet=FLEET, record=tmp_path / "without.mcap", resume=tmp / "run.mcap",
                                     zenoh=ZenohConfig(listen=(free_tcp_endpoint(),))))
    with pytest.raises(ValueError, match="--prior-map"):
        without.start()
    assert not (tmp_path / "without.mcap").exists()


def test_a_prior_map_of_another_describer_or_no_map_at_all_is_refused_at_start(localization_area, tmp_path) -> None:
    from conftest import free_tcp_endpoint
    from mapserver.loops import LoopConfig
    from mapserver.prior_map import PriorMapConfig
    from mapserver.server import MapServer, ServerConfig, ZenohConfig

    def server(path, describer="fpfh", dim=None):
        return MapServer(ServerConfig(fleet=FLEET, record=tmp_path / f"{describer}{dim}.mcap",
                                      zenoh=ZenohConfig(listen=(free_tcp_endpoint(),)),
                                      loops=LoopConfig.for_describer(describer, dim),
                                      prior_map=PriorMapConfig(path), describer=describer))

    with pytest.raises(ValueError, match="built with the fpfh describer"):
        server(localization_area.map_path, "pinnet").start()
    with pytest.raises(ValueError, match="33-d descriptors"):
        server(localization_area.map_path, "fpfh", 64).start()
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a map")
    with pytest.raises(ValueError, match="not a descriptor map"):
        server(junk).start()
    with pytest.raises(FileNotFoundError, match="build-map"):
        server(tmp_path / "missing.npz").start()
    assert not list(tmp_path.glob("*.mcap"))   # nothing was recorded


def test_graph_anchors_put_robots_and_those_joined_by_loops_in_the_map_frame(synthetic_fleet) -> None:
    from mapserver.graph import FleetGraph, GraphConfig

    fleet = synthetic_fleet(robots=3, keyframes=40, seed=3, odo_sigmas=(0.0005, 0.005))
    loops = [lp for lp in fleet.sample_loops(40) if {lp[0], lp[2]} <= {"r0", "r1"}]
    assert any(lp[0] != lp[2] for lp in loops)
    g = FleetGraph(GraphConfig(map_frame="anchors"))
    fleet.feed(g, loops)
    assert not any(g.merged().values())           # nobody defines the map frame
    g.add_map_anchor("r1", 20, fleet.gt["r1"][20], np.diag([1e4] * 3 + [1e2] * 3))
    g.optimize()
    assert g.merged() == {"r0": True, "r1": True, "r2": False}
    kp = g.keyframe_poses()
    for robot in ("r0", "r1"):                    # in the map (= GT) frame, no alignment
        err = np.linalg.norm(kp[robot][1][:, :3, 3] - fleet.gt[robot][:, :3, 3], axis=1)
        assert err.max() < 0.2, (robot, err.max())
    np.testing.assert_allclose(kp["r2"][1][0], fleet.odom["r2"][0], atol=1e-6)   # its own odometry frame
    assert np.allclose(g.map_from_odom()["r2"], np.eye(4))
    with pytest.raises(ValueError, match="map_frame"):
        FleetGraph().add_map_anchor("r0", 0, np.eye(4), np.eye(6))
    with pytest.raises(ValueError, match="not a keyframe"):
        g.add_map_anchor("r9", 0, np.eye(4), np.eye(6))
