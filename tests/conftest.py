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
