"""Training pair sets: overlapping scans whose ground-truth transform really aligns them,
stored compactly and reloaded exactly."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pinnet.training.pairs import PairSet, PairSetConfig, simulated_pair_set
from pinnet.training.splits import EVALUATION_SEEDS, TRAIN_SEEDS, VALIDATION_SEEDS, split_of


@pytest.fixture(scope="module")
def pair_set():
    return simulated_pair_set([7], ["town"], ["vlp16"], PairSetConfig(pairs_per_scan=3), robots=2, frames=120,
                              stride=10, progress=False)


def test_pairs_join_nearby_scans_of_one_world_and_their_transform_aligns_them(pair_set):
    assert len(pair_set) > 10
    d = np.linalg.norm(pair_set.poses[pair_set.pairs[:, 0], :3, 3] - pair_set.poses[pair_set.pairs[:, 1], :3, 3], axis=1)
    assert d.max() <= 10.0 + 1e-9
    for q in range(0, len(pair_set), max(1, len(pair_set) // 5)):
        src, tgt, T = pair_set.pair(q)
        moved = src @ T[:3, :3].T + T[:3, 3]
        near, _ = cKDTree(tgt).query(moved)
        # the same transform off by 1.5 m sideways leaves the clouds clearly further apart
        wrong, _ = cKDTree(tgt).query(moved + np.array([0.0, 1.5, 0.0]))
        assert np.median(near) < 0.6 * np.median(wrong)


def test_pair_set_round_trips_through_disk_and_rejects_a_corrupt_file(pair_set, tmp_path):
    pair_set.save(tmp_path / "p.npz")
    back = PairSet.load(tmp_path / "p.npz")
    assert np.array_equal(back.points, pair_set.points) and np.array_equal(back.pairs, pair_set.pairs)
    assert back.meta["worlds"][0]["seed"] == 7
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a PinNet pair set"):
        PairSet.load(tmp_path / "bad.npz")


def test_concatenated_sets_never_pair_scans_across_worlds(pair_set):
    both = PairSet.concatenate([pair_set, pair_set])
    assert both.num_scans == 2 * pair_set.num_scans and len(both) == 2 * len(pair_set)
    assert np.all(both.world[both.pairs[:, 0]] == both.world[both.pairs[:, 1]])


def test_training_validation_and_evaluation_seeds_are_disjoint():
    assert not set(TRAIN_SEEDS) & set(VALIDATION_SEEDS)
    assert not set(TRAIN_SEEDS) & set(EVALUATION_SEEDS)
    assert not set(VALIDATION_SEEDS) & set(EVALUATION_SEEDS)
    assert split_of(7) == "train" and split_of(150) == "validation" and split_of(250) == "evaluation"
    assert split_of(350) == "evaluation" and split_of(400) == "other"   # extended to 399 (splits.py)


def test_the_codec_fit_refuses_every_evaluation_world():
    from pinnet.training.drives import drive_scans

    for seed in (200, 399):
        with pytest.raises(ValueError, match="evaluation worlds"):
            drive_scans([seed])


def test_far_pair_sets_keep_only_pairs_in_the_distance_band():
    from pinnet.training.pairs import select_pairs

    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (200, 1, 1))
    poses[:, :2, 3] = rng.uniform(0, 60, (200, 2))
    world = np.zeros(200, np.int64)
    cfg = PairSetConfig(min_pair_distance=10.0, max_pair_distance=20.0, pairs_per_scan=50)
    pairs = select_pairs(poses, world, cfg, np.random.default_rng(1))
    d = np.linalg.norm(poses[pairs[:, 0], :3, 3] - poses[pairs[:, 1], :3, 3], axis=1)
    assert len(pairs) > 100 and d.min() >= 10.0 and d.max() <= 20.0


def test_make_pairs_refuses_an_empty_distance_band(tmp_path):
    from typer.testing import CliRunner

    from pinnet.cli import app

    res = CliRunner().invoke(app, ["make-pairs", "--out", str(tmp_path / "p.npz"), "--min-distance", "12",
                                   "--max-distance", "10"])
    assert res.exit_code == 2 and "must be below" in res.output and not (tmp_path / "p.npz").exists()
