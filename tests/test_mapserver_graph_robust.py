"""FleetGraph robustness: 20 % false loops (wrong transforms) barely move the ATE, and a
drifting odometry with many loops ends far more accurate than the odometry itself."""

from __future__ import annotations

import pytest

from mapserver.graph import FleetGraph, GraphConfig
from pinnet.evaluation import joint_absolute_trajectory_error

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def drifting_fleet(synthetic_fleet):
    return synthetic_fleet(robots=3, keyframes=100, seed=5, drift=0.01)


def test_twenty_percent_false_loops_change_the_ate_by_less_than_five_percent(drifting_fleet):
    fleet = drifting_fleet
    clean = fleet.sample_loops(32, seed=2)
    dirty = fleet.sample_loops(32, false_fraction=0.2, seed=2)
    n_false = sum(not lp[6] for lp in dirty)
    assert n_false == 8 and len(dirty) == 40
    g_clean = fleet.feed(FleetGraph(), clean, optimize_every=2)
    g_dirty = fleet.feed(FleetGraph(), dirty, optimize_every=2)
    for g in (g_clean, g_dirty):
        g.optimize(full=True)   # the final map: every loop judged
    ate_clean, ate_dirty = fleet.joint_ate(g_clean), fleet.joint_ate(g_dirty)
    assert all(g_dirty.merged().values())
    assert abs(ate_dirty - ate_clean) < 0.05 * ate_clean, f"ATE {ate_dirty:.4f} m vs {ate_clean:.4f} m without"
    # every false loop rejected, every true one kept
    truth = {(lp[0], lp[1], lp[2], lp[3]): lp[6] for lp in dirty}
    for ra, sa, rb, sb, w in g_dirty.loop_weights():
        assert (w >= 0.5) == truth[(ra, sa, rb, sb)], (ra, sa, rb, sb, w)
    # the same false loops wreck a graph without robust handling: the test has teeth
    g_plain = fleet.feed(FleetGraph(GraphConfig(robust="none")), dirty, optimize_every=2)
    assert fleet.joint_ate(g_plain) > 5 * ate_clean


def test_drifting_odometry_with_many_loops_is_three_times_better_than_the_odometry(synthetic_fleet):
    fleet = synthetic_fleet(robots=3, keyframes=100, seed=6, drift=0.03)
    odo = joint_absolute_trajectory_error(fleet.odometry_at_true_starts(), fleet.gt).rmse
    g = fleet.feed(FleetGraph(), fleet.sample_loops(60, seed=3), optimize_every=3)
    ate = fleet.joint_ate(g)
    assert all(g.merged().values())
    assert ate <= 0.5, f"joint ATE {ate:.3f} m"
    assert ate * 3 <= odo, f"joint ATE {ate:.3f} m against the odometry's {odo:.3f} m"


def test_provisional_loops_between_gnc_runs_sit_behind_a_kernel(drifting_fleet):
    """With GNC only every many loops, a false loop waiting for its judgement still cannot
    drag the map far: it enters iSAM2 behind the Cauchy kernel."""
    fleet = drifting_fleet
    loops = fleet.sample_loops(32, seed=2)
    g = fleet.feed(FleetGraph(GraphConfig(gnc_min_new_loops=10_000)), loops, upto=100)
    g.optimize(full=True)   # judged: the reference
    reference = fleet.joint_ate(g)
    false = fleet.sample_loops(1, false_fraction=0.5, seed=9)
    false = [lp for lp in false if not lp[6]][0]
    g.add_loop(*false[:6])
    g.optimize()            # not judged yet: provisional
    assert g.loop_status()[-1] == "provisional"
    assert fleet.joint_ate(g) < 2 * reference
    g.optimize(full=True)
    assert g.loop_status()[-1] == "outlier" and g.loop_weights()[-1][-1] == 0.0
    assert fleet.joint_ate(g) == pytest.approx(reference, rel=1e-3)
