"""Shared fixtures: where the real scans live, and small simulated worlds."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
# The real scans ship beside the repository (../shared/data/real) on our machines and in CI;
# PINNET_REAL_DATA points elsewhere. The MIT-licensed pair is also copied into tests/data.
REAL_DATA = Path(os.environ.get("PINNET_REAL_DATA", REPO_ROOT.parent / "shared" / "data" / "real"))
TEST_DATA = REPO_ROOT / "tests" / "data"


@pytest.fixture(scope="session")
def real_data_dir() -> Path:
    if not REAL_DATA.is_dir():
        pytest.skip(f"real scans not found at {REAL_DATA} (set PINNET_REAL_DATA)")
    return REAL_DATA


@pytest.fixture(scope="session")
def small_gicp_pair_dir() -> Path:
    """The MIT-licensed real 32-beam pair, copied into the repository's test data."""
    return TEST_DATA / "small_gicp_pair"


def random_yaw_offset(rng, max_shift: float = 5.0):
    """A random yaw in [0, 360) deg and a horizontal-ish shift of up to max_shift metres (4 x 4)."""
    import numpy as np

    from pinnet.registration import se3_exp

    direction = rng.normal(size=3) * [1.0, 1.0, 0.1]
    t = direction / np.linalg.norm(direction) * rng.uniform(0.0, max_shift)
    return se3_exp(np.r_[0.0, 0.0, rng.uniform(0.0, 2.0 * np.pi), t])


@pytest.fixture(scope="session")
def fpfh_real_pair(small_gicp_pair_dir):
    """(source scan, target FPFH description, target prepared cloud, reference target-from-
    source, the describer) of the real pair."""
    import numpy as np

    from pinnet.datasets import load_scan
    from pinnet.describers import FPFHDescriber
    from pinnet.registration import prepare_cloud

    d = small_gicp_pair_dir
    src, tgt = load_scan(d / "source.ply"), load_scan(d / "target.ply")
    describer = FPFHDescriber()
    return src, describer.describe(tgt), prepare_cloud(tgt), np.loadtxt(d / "T_target_source.txt"), describer


@pytest.fixture(scope="session")
def town_world():
    from pinnet.simulator import World

    return World(3, "town")


@pytest.fixture(scope="session")
def small_fleet(tmp_path_factory):
    """Two robots x 8 frames of a VLP-16 in a town, written to disk once per test session."""
    from pinnet.simulator import SimulationConfig, simulate

    out = tmp_path_factory.mktemp("fleet")
    cfg = SimulationConfig(world_seed=11, style="town", robots=2, frames=8, sensor="vlp16", odometry_drift=0.01)
    summary = simulate(cfg, out, progress=False)
    return out, cfg, summary


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a test module: on a shared 2-core machine a busy second core
    stalls every 2-thread OpenMP region (measured 22 ms -> 80-300 ms per tiny forward pass)."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="session")
def town_drive(town_world):
    """World-frame poses (40, 4, 4) of one VLP-16 robot driving `town_world`."""
    from pinnet.simulator import SimulationConfig, plan_fleet

    cfg = SimulationConfig(world_seed=3, style="town", robots=1, frames=40, sensor="vlp16")
    return next(iter(plan_fleet(town_world, cfg).values()))


@pytest.fixture(scope="session")
def town_scan(town_world, town_drive):
    """scan(frame, seed) -> the VLP-16 scan (N, 4) of `town_drive` at that frame."""
    import numpy as np

    from pinnet.simulator import sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    lidar = LidarSimulator(town_world, sensor_profile("vlp16"))

    def scan(frame: int, seed: int | None = None):
        rng = np.random.default_rng(frame if seed is None else seed)
        return lidar.scan(town_drive[frame], frame / 10.0, frame, rng)

    return scan


# ---- mapserver pose-graph tests (helper C): synthetic fleets in numpy ---------------------------

def _so3_exp(w):
    import numpy as np

    th = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


def _perturb(T, sig_rot, sig_trans, rng):
    """T @ exp(noise), noise in [rot, trans] with the given sigmas (right perturbation)."""
    import numpy as np

    D = np.eye(4)
    D[:3, :3] = _so3_exp(rng.normal(0, sig_rot, 3))
    D[:3, 3] = rng.normal(0, sig_trans, 3)
    return T @ D


class SyntheticFleet:
    """Ground truth, odometry and loop measurements of robots driving one shared circuit.

    Each robot's odometry frame is its own first keyframe (unknown start frames: the robots
    never learn where the others started). ``loops`` holds (robot_a, i, robot_b, j, T_a_b,
    information, is_true) with T a-from-b; false loops claim two far-apart keyframes are
    near each other (a small random transform), like a wrong place-recognition match."""

    def __init__(self, robots=3, keyframes=120, seed=0, step=2.0, odo_sigmas=(0.002, 0.02),
                 drift=0.0, loop_sigmas=(0.002, 0.02), loop_radius=3.0, exclude=20):
        import numpy as np

        rng = np.random.default_rng(seed)
        self.names = [f"r{k}" for k in range(robots)]
        self.gt, self.odom, self.odom_cov = {}, {}, {}
        s = np.arange(keyframes) * step
        for k, name in enumerate(self.names):
            # a rounded-rectangle circuit (60 x 40 m, ~180 m round), phase and lane differ per robot
            u = 2 * np.pi * (s / 180.0 + k / robots)
            lane = 1.0 * k
            x = (30 + lane) * np.sign(np.cos(u)) * np.abs(np.cos(u)) ** 0.5
            y = (20 + lane) * np.sign(np.sin(u)) * np.abs(np.sin(u)) ** 0.5
            z = 0.5 * np.sin(u * 2)
            P = np.stack([x, y, z], 1)
            tang = np.gradient(P, axis=0)
            yaw = np.arctan2(tang[:, 1], tang[:, 0])
            pitch = -np.arctan2(tang[:, 2], np.linalg.norm(tang[:, :2], axis=1))
            T = np.tile(np.eye(4), (keyframes, 1, 1))
            for i in range(keyframes):
                cy, sy, cp, sp = np.cos(yaw[i]), np.sin(yaw[i]), np.cos(pitch[i]), np.sin(pitch[i])
                T[i, :3, :3] = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ \
                    np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
                T[i, :3, 3] = P[i]
            self.gt[name] = T
            # odometry: relative motions with white noise, plus (drift > 0) a scale error and a
            # yaw bias per metre -- a drifting odometry; the covariance covers both honestly
            sr, st = odo_sigmas
            scale = 1.0 + (1 if k % 2 == 0 else -1) * drift
            yaw_bias = (0.5 if k % 2 else -0.5) * drift / 10.0    # rad per metre
            odo = [np.eye(4)]
            covs = [np.eye(6) * 1e-6]
            for i in range(1, keyframes):
                rel = np.linalg.inv(T[i - 1]) @ T[i]
                d = float(np.linalg.norm(rel[:3, 3]))
                rel[:3, 3] *= scale
                rel[:3, :3] = rel[:3, :3] @ _so3_exp(np.array([0, 0, yaw_bias * d]))
                rel = _perturb(rel, sr, st, rng)
                odo.append(odo[-1] @ rel)
                cr, ct = max(sr, abs(yaw_bias) * d), max(st, drift * d)
                covs.append(np.diag([cr**2] * 3 + [ct**2] * 3))
            self.odom[name], self.odom_cov[name] = np.array(odo), np.array(covs)
        self.loop_info = np.diag([loop_sigmas[0] ** -2] * 3 + [loop_sigmas[1] ** -2] * 3)
        self.true_loops = []
        for a_idx, a in enumerate(self.names):
            for b in self.names[a_idx:]:
                pa, pb = self.gt[a][:, :3, 3], self.gt[b][:, :3, 3]
                D = np.linalg.norm(pa[:, None] - pb[None], axis=2)
                for i, j in zip(*np.nonzero(D < loop_radius)):
                    if a == b and not i - j > exclude:
                        continue
                    T_ab = np.linalg.inv(self.gt[a][i]) @ self.gt[b][j]
                    self.true_loops.append((a, int(i), b, int(j), _perturb(T_ab, *loop_sigmas, rng),
                                            self.loop_info, True))
        self._rng = rng

    def sample_loops(self, n, false_fraction=0.0, seed=1):
        """n true loops (random, sorted by the later keyframe) plus false ones so that they make
        up ``false_fraction`` of the total."""
        import numpy as np

        rng = np.random.default_rng(seed)
        pick = rng.choice(len(self.true_loops), min(n, len(self.true_loops)), replace=False)
        out = [self.true_loops[i] for i in pick]
        n_false = int(round(len(out) * false_fraction / (1 - false_fraction))) if false_fraction else 0
        while n_false:
            a, b = rng.choice(self.names, 2)
            i, j = rng.integers(0, len(self.gt[a])), rng.integers(0, len(self.gt[b]))
            if np.linalg.norm(self.gt[a][i][:3, 3] - self.gt[b][j][:3, 3]) < 20:
                continue
            T = np.eye(4)
            T[:3, :3] = _so3_exp(np.array([0, 0, rng.uniform(-0.3, 0.3)]))
            T[:3, 3] = [rng.uniform(-3, 3), rng.uniform(-3, 3), 0]
            out.append((str(a), int(i), str(b), int(j), T, self.loop_info, False))
            n_false -= 1
        return sorted(out, key=lambda lp: (max(lp[1], lp[3]), lp[0], lp[1], lp[2], lp[3]))

    def feed(self, graph, loops, optimize_every=1, upto=None):
        """Stream keyframes round-robin into a FleetGraph, each loop as soon as both its
        keyframes exist, optimising every ``optimize_every`` keyframe steps; returns graph."""
        n = len(self.gt[self.names[0]]) if upto is None else upto
        pending = sorted(loops, key=lambda lp: max(lp[1], lp[3]))
        k = 0
        for i in range(n):
            for name in self.names:
                graph.add_keyframe(name, i, self.odom[name][i], self.odom_cov[name][i])
            while k < len(pending) and max(pending[k][1], pending[k][3]) <= i:
                graph.add_loop(*pending[k][:6])
                k += 1
            if i % optimize_every == optimize_every - 1 or i == n - 1:
                graph.optimize()
        return graph

    def joint_ate(self, graph):
        """Joint ATE (m) of a graph's keyframe poses after one SE(3) alignment."""
        from pinnet.evaluation import joint_absolute_trajectory_error

        kp = graph.keyframe_poses()
        return joint_absolute_trajectory_error({n: kp[n][1] for n in self.names},
                                               {n: self.gt[n][: len(kp[n][1])] for n in self.names}).rmse

    def odometry_at_true_starts(self):
        """Each robot's dead reckoning placed at its true start pose (the baseline to beat)."""
        return {n: self.gt[n][0] @ self.odom[n] for n in self.names}


@pytest.fixture(scope="session")
def synthetic_fleet():
    """SyntheticFleet factory (kwargs as in the class); deterministic per arguments."""
    return SyntheticFleet


# ---- map server service tests (helper D): real Zenoh sessions, a hand-written robot ---------------

def free_tcp_endpoint() -> str:
    """A tcp/127.0.0.1:<port> endpoint on a port that was free a moment ago."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def zenoh_peer(listen=(), connect=()):
    """A peer session with explicit endpoints and scouting off."""
    import json

    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(c)


class FakeRobot:
    """A hand-written robot on its own Zenoh session (protocol + zenoh only, not agents/):
    publishes keyframes, collects the server's acks and answers scan queries from `scans`
    (seq -> (N, 3) float32 points)."""

    def __init__(self, fleet, name, connect=(), listen=(), scans=None, alive=True, config_file=None):
        import threading

        import zenoh

        import protocol

        self.fleet, self.name = fleet, name
        self.scans = dict(scans or {})
        self.acks: list[int] = []
        self.scan_queries: list[int] = []
        self._cond = threading.Condition()
        # config_file: a Zenoh client configuration (e.g. pinnet-fleet-access's robots/<robot>.json5)
        self.session = zenoh.open(zenoh.Config.from_file(str(config_file))) if config_file else zenoh_peer(listen, connect)
        self._sub = self.session.declare_subscriber(protocol.ack_key(fleet, name), self._on_ack)
        self._q = self.session.declare_queryable(protocol.scan_wildcard(fleet, name), self._on_scan)
        self._token = self.session.liveliness().declare_token(protocol.alive_key(fleet, name)) if alive else None

    def _on_ack(self, sample):
        import protocol

        msg = protocol.decode(sample.payload.to_bytes(), expected_kind="Ack")
        with self._cond:
            self.acks.append(msg.seq)
            self._cond.notify_all()

    def _on_scan(self, query):
        import protocol

        seq = protocol.parse_key(str(query.key_expr)).seq
        self.scan_queries.append(seq)
        if seq in self.scans:
            reply = protocol.ScanReply(robot=self.name, seq=seq, points=self.scans[seq], voxel_size=0.4)
            query.reply(str(query.key_expr), protocol.encode(reply))

    def put(self, key, data):
        import zenoh

        self.session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)

    def send(self, kf):
        import protocol

        self.put(protocol.keyframe_key(self.fleet, kf.robot, kf.seq), protocol.encode(kf))

    def send_until_acked(self, kf, timeout=10.0, resend=0.5):
        """Publish, and publish again every `resend` s, until the server acks kf.seq."""
        import time

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.send(kf)
            if self.wait_acked([kf.seq], min(resend, max(0.0, deadline - time.monotonic()))):
                return True
        return False

    def wait_acked(self, seqs, timeout=10.0):
        import time

        deadline = time.monotonic() + timeout
        with self._cond:
            while not set(seqs) <= set(self.acks):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def close(self):
        if not getattr(self, "closed", False):
            self.closed = True
            self.session.close()


def query_map_status(session, fleet, timeout=5.0):
    """The server's map/status JSON through a Zenoh get (None if nobody answered)."""
    import json

    import protocol

    for reply in session.get(protocol.map_status_key(fleet), timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def wait_for_server(session, fleet, timeout=20.0):
    """Poll map/status until the server answers (its subscribers are declared before it)."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = query_map_status(session, fleet, timeout=0.5)
        if status is not None:
            return status
        time.sleep(0.05)
    raise TimeoutError(f"no map server answered on fleet {fleet!r} within {timeout} s")


@pytest.fixture
def mapserver_factory(tmp_path):
    """start(**ServerConfig overrides) -> a started MapServer listening on a fresh endpoint
    (server.endpoint); every server still running is stopped at teardown."""
    from pathlib import Path

    from mapserver.server import MapServer, ServerConfig, ZenohConfig

    started = []

    def start(fleet="f1", record=None, endpoint=None, **overrides):
        endpoint = endpoint or free_tcp_endpoint()
        zcfg = overrides.pop("zenoh", None) or ZenohConfig(listen=(endpoint,))
        cfg = ServerConfig(fleet=fleet, record=Path(record or tmp_path / f"run{len(started)}.mcap"), zenoh=zcfg,
                           **overrides)
        server = MapServer(cfg)
        server.start()
        server.endpoint = endpoint
        started.append(server)
        return server

    yield start
    for server in started:
        server.stop()


@pytest.fixture(scope="session")
def fleet_keyframes():
    """Two robots sharing one VLP-16 drive through a town (robot r1 the even frames 0-10,
    r2 the odd ones), FPFH keyframes and 0.4 m dense scans. r2's odometry frame is rotated
    by 30 deg and shifted, so merging it needs a real inter-robot loop. Returns
    {"keyframes": {robot: [Keyframe]}, "scans": {robot: {seq: points}},
     "gt": {robot: (M, 4, 4) world-from-keyframe}, "odom_offset": {robot: world-from-odom}}."""
    import numpy as np
    import small_gicp

    import protocol
    from pinnet.describers.fpfh import FPFHDescriber
    from pinnet.simulator import SimulationConfig, World, plan_fleet, sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    world = World(3, "town")
    drive = next(iter(plan_fleet(world, SimulationConfig(world_seed=3, style="town", robots=1, frames=40,
                                                         sensor="vlp16")).values()))
    lidar = LidarSimulator(world, sensor_profile("vlp16"))
    describer = FPFHDescriber()
    yaw = np.radians(30.0)
    G = np.eye(4)
    G[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    G[:3, 3] = (5.0, -3.0, 0.2)
    frames = {"r1": list(range(0, 12, 2)), "r2": list(range(1, 12, 2))}
    out = {"keyframes": {}, "scans": {}, "gt": {}, "odom_offset": {}}
    cov = np.diag([1e-4] * 3 + [1e-2] * 3)
    for robot, idx in frames.items():
        world_from_odom = drive[idx[0]] @ (np.linalg.inv(G) if robot == "r2" else np.eye(4))
        kfs, scans = [], {}
        for seq, f in enumerate(idx):
            pts = lidar.scan(drive[f], f / 10.0, f, np.random.default_rng(f))[:, :3]
            d = describer.describe(pts)
            dense = small_gicp.voxelgrid_sampling(pts.astype(np.float64), 0.4)
            scans[seq] = np.ascontiguousarray(np.asarray(dense.points())[:, :3], dtype=np.float32)
            kfs.append(protocol.Keyframe(
                robot=robot, seq=seq, stamp=f / 10.0, frame_index=f,
                odom_pose=np.linalg.inv(world_from_odom) @ drive[f], odom_cov=cov,
                keypoints=d.keypoints, descriptors=d.descriptors.astype(np.float16), scores=d.scores,
                normals=d.normals))
        out["keyframes"][robot], out["scans"][robot] = kfs, scans
        out["gt"][robot] = drive[idx]
        out["odom_offset"][robot] = world_from_odom
    return out


def interleaved(keyframes):
    """The fleet's keyframes in one fixed global order: r1 0, r2 0, r1 1, r2 1, ..."""
    import itertools

    lists = [keyframes[r] for r in sorted(keyframes)]
    return [kf for group in itertools.zip_longest(*lists) for kf in group if kf is not None]


def drive_fleet(robots, order, timeout=30.0):
    """Stop-and-wait: send each keyframe (resending) until acked, before the next; so the
    server admits them in exactly this order."""
    for kf in order:
        if not robots[kf.robot].send_until_acked(kf, timeout=timeout):
            raise TimeoutError(f"keyframe ({kf.robot}, {kf.seq}) was never acknowledged")


class FleetRun:
    """What `fleet_run` observed; `server` is stopped (its graph stays readable)."""


@pytest.fixture(scope="session")
def fleet_run(fleet_keyframes, tmp_path_factory):
    """One uninterrupted map-server run over `fleet_keyframes` (interleaved, stop-and-wait),
    with an observer session collecting MapUpdate / AcceptedLoop and map/status; r2 then
    leaves (its session closes) before the server stops and writes its exports."""
    import threading
    import time

    import protocol
    from mapserver.server import MapServer, ServerConfig, ZenohConfig

    tmp = tmp_path_factory.mktemp("fleet_run")
    endpoint = free_tcp_endpoint()
    run = FleetRun()
    run.record, run.out, run.data = tmp / "run.mcap", tmp / "out", fleet_keyframes
    run.updates, run.loops = [], []
    lock = threading.Lock()
    server = MapServer(ServerConfig(fleet="f1", record=run.record, out=run.out, zenoh=ZenohConfig(listen=(endpoint,))))
    server.start()
    observer = zenoh_peer(connect=[endpoint])

    def on_update(sample):
        with lock:
            run.updates.append(protocol.decode(sample.payload.to_bytes(), expected_kind="MapUpdate"))

    def on_loop(sample):
        with lock:
            run.loops.append(protocol.decode(sample.payload.to_bytes(), expected_kind="AcceptedLoop"))

    subs = [observer.declare_subscriber(protocol.map_update_key("f1"), on_update),
            observer.declare_subscriber(protocol.map_loops_key("f1"), on_loop)]
    robots = {r: FakeRobot("f1", r, connect=[endpoint], scans=fleet_keyframes["scans"][r]) for r in ("r1", "r2")}
    try:
        wait_for_server(observer, "f1")
        drive_fleet(robots, interleaved(fleet_keyframes["keyframes"]))
        assert server.wait_idle(60)
        time.sleep(server.config.publish_period_s + 0.3)   # the last MapUpdate is throttled
        run.status = query_map_status(observer, "f1")
        run.scan_queries = {r: list(fr.scan_queries) for r, fr in robots.items()}
        robots["r2"].close()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            run.status_after_leave = query_map_status(observer, "f1")
            if run.status_after_leave["robots"]["r2"]["connected"] is False:
                break
            time.sleep(0.05)
    finally:
        server.stop()
        for s in subs:
            s.undeclare()
        observer.close()
        for robot in robots.values():
            robot.close()
    run.server = server
    run.poses = {r: P.copy() for r, (_, P) in server.graph.keyframe_poses().items()}
    run.loop_pairs = server.accepted_loops()
    return run

# ---- robot agent tests (helper B): a tiny fake map server and an in-process agent ---------------

def agent_free_endpoint() -> str:
    """A fresh tcp/127.0.0.1:<port> endpoint (the port was free a moment ago)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class FakeMapServer:
    """What a map server looks like to a robot agent, in ~60 lines of protocol + zenoh (not
    mapserver code): listens on `endpoint`, keeps every keyframe sample it receives (raw
    bytes, like a log), acks each one (re-acks duplicates) when `ack` is true, watches
    liveliness and status, and can query scans and publish map updates."""

    def __init__(self, endpoint: str, fleet: str = "f1", ack: bool = True, via_router: bool = False) -> None:
        import json
        import threading

        import zenoh

        import protocol

        self.fleet, self.ack, self.endpoint = fleet, ack, endpoint
        self.samples: list[tuple[str, bytes]] = []
        self.status: list = []
        self.alive: set[str] = set()
        self.lock = threading.Lock()
        c = zenoh.Config()
        c.insert_json5("mode", '"client"' if via_router else '"peer"')
        c.insert_json5("scouting/multicast/enabled", "false")
        # a peer listens where the robots connect; a client connects to the router there
        c.insert_json5("connect/endpoints" if via_router else "listen/endpoints", json.dumps([endpoint]))
        self.session = zenoh.open(c)
        s = self.session
        self._entities = [
            s.declare_subscriber(protocol.keyframe_wildcard(fleet), self._on_keyframe),
            s.declare_subscriber(protocol.status_wildcard(fleet), self._on_status),
            s.liveliness().declare_subscriber(protocol.alive_wildcard(fleet), self._on_alive, history=True),
        ]

    def _on_keyframe(self, sample) -> None:
        import protocol

        key, data = str(sample.key_expr), sample.payload.to_bytes()
        kf = protocol.decode_at(key, data)
        with self.lock:
            self.samples.append((key, data))
        if self.ack:
            self.session.put(protocol.ack_key(self.fleet, kf.robot), protocol.encode(protocol.Ack(robot=kf.robot, seq=kf.seq)))

    def _on_status(self, sample) -> None:
        import protocol

        if protocol.parse_key(str(sample.key_expr)).robot is not None:
            with self.lock:
                self.status.append(protocol.decode(sample.payload.to_bytes(), expected_kind="RobotStatus"))

    def _on_alive(self, sample) -> None:
        import zenoh

        import protocol

        robot = protocol.parse_key(str(sample.key_expr)).robot
        with self.lock:
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(robot)

    def keyframes(self) -> list:
        """Every keyframe received, decoded, in arrival order (duplicates included)."""
        import protocol

        with self.lock:
            return [protocol.decode_at(k, d) for k, d in self.samples]

    def seqs(self, robot: str) -> list[int]:
        return [kf.seq for kf in self.keyframes() if kf.robot == robot]

    def get_scan(self, robot: str, seq: int, payload: bytes | None = None, timeout: float = 5.0):
        """The decoded ScanReply, or the error reply's text (str)."""
        import protocol

        if payload is None:
            payload = protocol.encode(protocol.ScanRequest(robot=robot, seq=seq))
        for rep in self.session.get(protocol.scan_key(self.fleet, robot, seq), payload=payload, timeout=timeout):
            if rep.ok is not None:
                return protocol.decode_at(str(rep.ok.key_expr), rep.ok.payload.to_bytes())
            return rep.err.payload.to_bytes().decode()
        return None

    def put(self, key: str, data: bytes) -> None:
        self.session.put(key, data)

    def close(self) -> None:
        if self.session is None:
            return
        for e in self._entities:
            e.undeclare()
        self.session.close()
        self.session = None

    def __enter__(self) -> "FakeMapServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def agent_wait_for(condition, timeout: float, what: str, interval: float = 0.05):
    """Poll `condition()` until it is truthy; AssertionError naming `what` after `timeout` s."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class RunningAgent:
    """An Agent running in a thread of the test process; stop() ends it like SIGTERM."""

    def __init__(self, config) -> None:
        import threading

        from agents.agent import Agent

        self.agent = Agent(config)
        self.stop_event = threading.Event()
        self.result = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.result = self.agent.run(self.stop_event)

    def stop(self, timeout: float = 20.0):
        self.stop_event.set()
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "agent did not stop"
        return self.result


@pytest.fixture
def agent_harness():
    """start_agent(config) / start_server(endpoint, ack=True): agents and fake servers that are
    stopped at teardown even when the test fails (an open Zenoh session blocks interpreter exit)."""
    started: list = []

    class Harness:
        def start_agent(self, config) -> RunningAgent:
            started.append(RunningAgent(config))
            return started[-1]

        def start_server(self, endpoint: str, ack: bool = True, via_router: bool = False) -> FakeMapServer:
            started.append(FakeMapServer(endpoint, ack=ack, via_router=via_router))
            return started[-1]

        def start_router(self, endpoint: str):
            import json

            import zenoh

            router = zenoh.open(zenoh.Config.from_json5(json.dumps(
                {"mode": "router", "listen": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}})))
            started.append(router)
            return router

    yield Harness()
    for item in reversed(started):
        if isinstance(item, RunningAgent):
            item.stop_event.set()
            item.thread.join(20)
        elif not (hasattr(item, "is_closed") and item.is_closed()):
            item.close()


@pytest.fixture
def agent_config(small_fleet, tmp_path):
    """make(**changes) -> AgentConfig for robot0 of `small_fleet` (8 VLP-16 frames, ground-truth
    pose file, FPFH, every frame a keyframe, as fast as possible, short resend timeouts)."""
    from agents.agent import AgentConfig
    from agents.describer import DescriberConfig
    from agents.keyframes import KeyframeConfig
    from agents.outbox import OutboxConfig
    from agents.resend import ResendConfig
    from agents.zenoh_session import ZenohConfig

    root, _, _ = small_fleet

    def make(endpoint: str, robot: str = "robot0", **changes):
        base = dict(fleet="f1", robot=robot, source=f"kitti:{root / robot}", zenoh=ZenohConfig(connect=(endpoint,)),
                    odometry_file=root / robot / "poses.txt", describer=DescriberConfig("fpfh"), rate=None,
                    outbox=tmp_path / "outbox" / robot, progress=False,
                    keyframes=KeyframeConfig(min_distance=0.0), outbox_limits=OutboxConfig(fsync=False),
                    resend=ResendConfig(initial_timeout=0.5, max_timeout=2.0), status_period=0.2)
        base.update(changes)
        return AgentConfig(**base)

    return make


# ---- batch tools tests (helper A): a short sequence with planted revisits, GT kept apart -------

@pytest.fixture(scope="session")
def revisit_sequence(tmp_path_factory, town_world):
    """A 32-frame VLP-16 KITTI-layout sequence through `town_world`: every 10th pose of a
    300-frame drive (3-6 m apart), then two planted revisits -- frames 30 and 31 re-observe
    frames 3 and 12 from 1 m aside and turned 10 deg. Its poses.txt is garbage (any tool that
    parses it fails); the real GT (KITTI format, identity calib) is in a separate folder.
    Returns a namespace: seq, gt (folders), poses (32, 4, 4) LiDAR GT, planted {30: 3, 31: 12}."""
    from types import SimpleNamespace

    import numpy as np

    drive = _town_drive_300(town_world)[::10]
    planted = {30: 3, 31: 12}
    world_poses = np.concatenate([drive, np.stack([drive[b] @ _aside() for b in planted.values()])])
    seq, gt, rel = _write_revisits(town_world, world_poses, tmp_path_factory.mktemp("revisit_sequence"))
    return SimpleNamespace(seq=seq, gt=gt, poses=rel, planted=planted)


@pytest.fixture(scope="session")
def followed_revisit(tmp_path_factory, town_world):
    """A 13-frame VLP-16 sequence: frames 0-9 are poses 0, 30, 60, 62, 64, 66, 100, 130, 160,
    190 of the 300-frame 10 Hz drive (frames 2-5 ~1.2 m apart at its 6 m/s, the rest 15-21 m),
    then frames 10-12 re-drive poses 61, 63 and 65 1 m aside and turned 10 deg, so queries
    10-12 revisit stored frames 2-5 one short step after another. Layout and namespace as
    ``revisit_sequence`` (planted {10: 2})."""
    from types import SimpleNamespace

    import numpy as np

    full = _town_drive_300(town_world)
    stored = [0, 30, 60, 62, 64, 66, 100, 130, 160, 190]
    world_poses = np.concatenate([full[stored], np.stack([full[k] @ _aside() for k in (61, 63, 65)])])
    seq, gt, rel = _write_revisits(town_world, world_poses, tmp_path_factory.mktemp("followed_revisit"))
    return SimpleNamespace(seq=seq, gt=gt, poses=rel, planted={10: 2})


def _town_drive_300(world):
    from pinnet.simulator import SimulationConfig, plan_fleet

    return next(iter(plan_fleet(world, SimulationConfig(world_seed=3, style="town", robots=1, frames=300,
                                                        sensor="vlp16")).values()))


def _aside():
    """1 m aside and turned 10 deg: a revisit's pose relative to the first visit's."""
    import numpy as np

    yaw = np.deg2rad(10.0)
    aside = np.eye(4)
    aside[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    aside[:3, 3] = [0.6, 0.8, 0.0]
    return aside


def _write_revisits(world, world_poses, root):
    """VLP-16 scans at ``world_poses`` written as a KITTI-layout sequence whose poses.txt is
    garbage; the real GT (KITTI format, identity calib) in a separate folder. (seq, gt, poses)."""
    import shutil

    import numpy as np

    from pinnet.datasets import KittiWriter
    from pinnet.simulator import sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    rel = np.linalg.inv(world_poses[0]) @ world_poses
    seq, gt = root / "seq", root / "gt"
    lidar = LidarSimulator(world, sensor_profile("vlp16"))
    with KittiWriter(seq) as writer:
        for i, pose in enumerate(world_poses):
            writer.add(lidar.scan(pose, i * 1.0, i, np.random.default_rng([3, i])), rel[i], i * 1.0)
    gt.mkdir()
    shutil.move(seq / "poses.txt", gt / "poses.txt")
    shutil.copy(seq / "calib.txt", gt / "calib.txt")
    (seq / "poses.txt").write_text("ground truth must not be read by detect-loops / register-pairs\n")
    return seq, gt, rel


# ---------------------------------------------------------------------------------------------
# Localisation (pinnet.localization): one small mapped area, built once per session.
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def localization_area(tmp_path_factory):
    """~120 m of town street (validation world 150) driven once and accumulated into a map
    (HDL-64, a scan every 2 m), the descriptor map built from it and saved; query scans from the
    opposite direction of the same streets (the other lane, ~2.5 m aside, another time of day)
    and one from a street > 150 m from any mapped position. Returns a namespace: world, dmap,
    map_path, map_seq (KITTI-layout map drive with poses), queries [(scan, T_world_scan)],
    outside (scan, T_world_scan)."""
    from types import SimpleNamespace

    import numpy as np

    from pinnet.datasets import KittiWriter
    from pinnet.localization.describers import make_describer
    from pinnet.localization.descriptor_map import DescriptorMap
    from pinnet.localization.map_cloud import MapCloudConfig, sequence_map_cloud
    from pinnet.localization.simulated import Scanner, distance_to_drive, drive, route
    from pinnet.localization.submaps import SubmapConfig
    from pinnet.simulator import World

    world = World(150, "town")
    streets = route(world, 120.0, seed=0)
    lane = world.roads.half_width * 0.35
    mapped = drive(world, streets, lane, spacing=2.0, seed=0)
    scanner = Scanner(world, "hdl64", seed=0)
    root = tmp_path_factory.mktemp("localization")
    with KittiWriter(root / "map_drive") as writer:
        for scan, pose in scanner.scans(mapped.poses):
            writer.add(scan, pose)
    cloud = sequence_map_cloud(root / "map_drive", MapCloudConfig(), show_progress=False)
    describer, spec = make_describer("fpfh", 40.0)
    dmap = DescriptorMap.build(cloud, describer, spec, SubmapConfig(stride=10.0, radius=40.0), 0.3,
                               show_progress=False)
    map_path = dmap.save(root / "map.npz")
    # The other lane, driven the other way: 1.75 + 0.75 = 2.5 m beside the mapping drive.
    back = drive(world, streets, 0.75, spacing=2.0, seed=1, reverse=True)
    picks = [len(back.poses) // 2 - 6, len(back.poses) // 2 + 6]
    queries = [(scanner.scan(back.poses[i], 10_000 + i, 700.0 + i), back.poses[i]) for i in picks]
    far = drive(world, route(world, 400.0, seed=5), lane, spacing=5.0, seed=5)
    gap = distance_to_drive(far.poses[:, :2, 3], mapped.poses)
    k = int(np.argmax(gap))
    assert gap[k] > 150.0, "the out-of-map street is too close to the mapped area"
    outside = (scanner.scan(far.poses[k], 20_000, 900.0), far.poses[k])
    return SimpleNamespace(world=world, dmap=dmap, map_path=map_path, map_seq=root / "map_drive",
                           queries=queries, outside=outside)


# ---- protocol fuzzing: shared by the hostile-input tests ----------------------------------

def decode_or_protocol_error(data, **kwargs):
    """protocol.decode(); a ProtocolError is fine, anything else fails the test, and accepted
    input must be a fully valid message."""
    import protocol

    try:
        msg = protocol.decode(data, **kwargs)
    except protocol.ProtocolError as exc:
        assert "internal error" not in str(exc), str(exc)
        assert str(exc), "a ProtocolError must say what is wrong"
        return None
    msg.validate()
    return msg
