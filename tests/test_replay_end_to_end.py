"""`pinnet-replay` end to end: a map server and two agents as separate processes, real Zenoh
sessions through the replay's router on loopback, FPFH keyframes, KISS-ICP odometry, real
gtsam, a real MCAP log -- from scans alone, robots starting in unknown frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import protocol
from pinnet.datasets import KittiWriter, read_kitti_poses
from pinnet.evaluation.trajectory import joint_absolute_trajectory_error

WORLD_SEED = 205          # an evaluation-split world: never trained or tuned on
SENSOR = "os1-64"


@pytest.fixture(scope="module")
def two_robot_sequences(tmp_path_factory):
    """One simulated drive cut into two robots that share its middle third: robot 'a' drives
    frames 0-59, robot 'b' frames 30-89. Each sequence's poses.txt is relative to its own
    first scan (as KITTI's are), so neither robot knows where the other started."""
    from pinnet.simulator import SimulationConfig, World, plan_fleet, sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    world = World(WORLD_SEED, "town")
    cfg = SimulationConfig(world_seed=WORLD_SEED, style="town", robots=1, frames=90, sensor=SENSOR)
    drive = next(iter(plan_fleet(world, cfg).values()))
    lidar = LidarSimulator(world, sensor_profile(SENSOR))
    scans = [lidar.scan(drive[i], i / 10.0, i, np.random.default_rng(i)) for i in range(90)]
    root = tmp_path_factory.mktemp("replay_fleet")
    parts = {"a": range(0, 60), "b": range(30, 90)}
    for name, frames in parts.items():
        start = drive[frames[0]]
        with KittiWriter(root / name) as w:
            for k, i in enumerate(frames):
                w.add(scans[i], np.linalg.inv(start) @ drive[i], k / 10.0)
    # where each robot's first scan lies in the world, as `pinnet simulate` records it
    (root / "world.json").write_text(json.dumps({"robots": [
        {"name": name, "start_pose_world": drive[frames[0]].tolist()} for name, frames in parts.items()]}))
    gt = {name: drive[list(frames)] for name, frames in parts.items()}
    return root, gt


@pytest.fixture(scope="module")
def replayed(two_robot_sequences, tmp_path_factory):
    from replay.config import ReplayConfig
    from replay.run import run_replay

    root, gt = two_robot_sequences
    out = tmp_path_factory.mktemp("replay_out")
    cfg = ReplayConfig(out=out, sequences=(root / "a", root / "b"), rate="max", describer="fpfh",
                       evaluate=True, timeout_s=480.0, settle_s=3.0, keyframe_distance=2.0)
    report = run_replay(cfg)
    return out, report, gt


@pytest.mark.timeout(720)
def test_two_robots_from_scans_alone_are_merged_into_one_frame(replayed) -> None:
    out, report, gt = replayed
    assert report["settled"]
    assert all(r["merged"] for r in report["robots"].values()), report["robots"]
    assert report["loops"]["inter"] >= 1
    est = {r: read_kitti_poses(out / "poses" / f"{r}.txt") for r in ("a", "b")}
    assert {r: len(p) for r, p in est.items()} == {"a": 60, "b": 60}  # one pose per input frame
    ate = joint_absolute_trajectory_error(est, gt).rmse
    assert ate <= 0.2, f"joint ATE {ate:.3f} m"
    # the replay's own --evaluate figure places each relative poses.txt with world.json: the same number
    assert report["evaluation"]["joint_ate_rmse_m"] == pytest.approx(ate, abs=1e-6)


@pytest.mark.timeout(720)
def test_replay_writes_the_design_outputs(replayed) -> None:
    out, report, _ = replayed
    for name in ("run.mcap", "report.json", "map.png", "loops.jsonl"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    loops = [json.loads(line) for line in (out / "loops.jsonl").read_text().splitlines()]
    assert loops and all(len(lp["T"]) == 16 for lp in loops)
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report["bytes"]["per_keyframe"] > 0
    assert all(code == 0 for code in report["exit_codes"].values()), report["exit_codes"]


@pytest.mark.timeout(300)
def test_replaying_the_recorded_mcap_rebuilds_the_same_keyframe_poses(replayed, tmp_path) -> None:
    from replay.config import ReplayConfig
    from replay.run import run_replay

    out, report, _ = replayed
    rebuilt = run_replay(ReplayConfig(out=tmp_path / "rebuilt", mcap=out / "run.mcap", timeout_s=120.0, settle_s=2.0))
    assert all(r["merged"] for r in rebuilt["robots"].values())
    assert rebuilt["loops"] == report["loops"]
    for robot in ("a", "b"):
        live = read_kitti_poses(out / "server" / "poses" / f"{robot}_keyframes.txt")
        again = read_kitti_poses(tmp_path / "rebuilt" / "poses" / f"{robot}.txt")
        np.testing.assert_allclose(again, live, atol=1e-6)


def _doctor_log(src: Path, dst: Path, gt: dict, fraction: float, seed: int) -> int:
    """Copy the server's log, adding `fraction` x (accepted loops) FALSE loops to its journal,
    each right after a real loop's verdict: a pair of keyframes more than 20 m apart, joined by
    a transform as plausible as a real one (yaw within 30 deg, under 3 m) and the information
    of the real loop next to it -- what perceptual aliasing that passed the descriptor and
    geometric tests would give. Returns how many were added."""
    from mapserver.recorder import JOURNAL_TOPIC, LogReader, McapRecorder, read_json

    rng = np.random.default_rng(seed)
    msgs = list(LogReader(src))
    ops = [(i, read_json(m)) for i, m in enumerate(msgs) if m.topic == JOURNAL_TOPIC]
    frames = {}                                   # (robot, seq) -> frame index, from the logged keyframes
    for m in msgs:
        if m.topic.endswith("/keyframe"):
            kf = protocol.decode(m.data, expected_kind="Keyframe")
            frames[(kf.robot, kf.seq)] = kf.frame_index
    accepted = [(i, op) for i, op in ops if op["op"] == "loop" and op["accepted"]]
    n_false = int(round(fraction * len(accepted)))
    inserts: dict[int, list[dict]] = {}
    for j in rng.permutation(len(accepted)):         # at random points of the run ...
        if len(inserts) == n_false:
            break
        i, real = accepted[j]
        known = [(op["robot"], op["seq"]) for idx, op in ops if idx < i and op["op"] == "kf"]
        xy = np.array([gt[r][frames[(r, s)]][:3, 3] for r, s in known])
        far = np.argwhere(np.linalg.norm(xy[:, None] - xy[None], axis=2) > 20.0)
        if not len(far):                             # ... where two keyframes 20 m apart exist
            continue
        a, b = (known[t] for t in far[rng.integers(len(far))])
        yaw = rng.uniform(-np.pi / 6, np.pi / 6)
        T = np.eye(4)
        T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T[:2, 3] = rng.uniform(-2.0, 2.0, 2)
        cid = 10**6 + len(inserts)
        inserts[i] = [{"op": "cand", "id": cid, "robot_a": a[0], "seq_a": int(a[1]), "robot_b": b[0],
                       "seq_b": int(b[1]), "distance": 0.1, "corr": []},
                      {**real, "id": cid, "T": T.reshape(-1).tolist()}]
    n_false = len(inserts)
    rec = McapRecorder(dst)
    for i, m in enumerate(msgs):
        rec.copy(m)
        for op in inserts.get(i, []):
            rec.record_json(JOURNAL_TOPIC, op, schema_name="pinnet.JournalOp")
    rec.close()
    return n_false


def _keyframe_ate(server, gt: dict) -> float:
    est, ref = {}, {}
    for robot, (seqs, poses) in server.graph.keyframe_poses().items():
        est[robot] = poses
        ref[robot] = gt[robot][[server._kf_info[(robot, int(s))].frame_index for s in seqs]]
    return joint_absolute_trajectory_error(est, ref).rmse


@pytest.mark.timeout(300)
def test_twenty_percent_false_loops_in_the_live_servers_log_change_the_ate_by_less_than_five_percent(
        replayed, tmp_path) -> None:
    """The replay's own server log, with 20 % false loops written into its journal as ACCEPTED
    verdicts (harder than candidates: they skip geometric verification), resumed by a real
    server: the robust back end (GNC-TLS) keeps the final ATE within 5 %."""
    from conftest import free_tcp_endpoint
    from mapserver.graph import GraphConfig
    from mapserver.server import MapServer, ServerConfig, ZenohConfig

    out, _, gt = replayed
    doctored = tmp_path / "doctored.mcap"
    n_false = _doctor_log(out / "run.mcap", doctored, gt, 0.2, seed=3)
    assert n_false >= 2

    def resumed(log: Path, name: str, **cfg) -> float:
        server = MapServer(ServerConfig(fleet="replay", record=tmp_path / f"{name}.mcap", resume=log,
                                        out=tmp_path / name, zenoh=ZenohConfig(listen=(free_tcp_endpoint(),)), **cfg))
        server.start()
        server.stop()                               # the final, fully judged map (export)
        return _keyframe_ate(server, gt)

    clean, dirty = resumed(out / "run.mcap", "clean"), resumed(doctored, "dirty")
    assert abs(dirty - clean) < 0.05 * clean, f"ATE {dirty:.4f} m with {n_false} false loops vs {clean:.4f} m"
    report = json.loads((tmp_path / "dirty" / "report.json").read_text())
    weights = {(ra, sa, rb, sb): w for ra, sa, rb, sb, w in report["loop_weights"]}
    assert len(weights) >= n_false
    # the same log without robust handling is wrecked by them: the test has teeth
    plain = resumed(doctored, "plain", graph=GraphConfig(robust="none"))
    print(f"\nfalse loops: {n_false} added to {len(weights) - n_false} accepted; keyframe ATE {clean:.4f} m clean, "
          f"{dirty:.4f} m with them ({100 * (dirty - clean) / clean:+.2f} %), {plain:.3f} m without GNC")
    assert plain > 3 * clean, f"non-robust ATE {plain:.3f} m vs {clean:.3f} m"
