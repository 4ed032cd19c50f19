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
