"""DescriptorDatabase: finds planted revisits, respects its filters, forgets removed keyframes."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.retrieval.compression import CompressionConfig
from pinnet.retrieval.database import DatabaseConfig, DescriptorDatabase
from pinnet.retrieval.distance import scan_distance
from pinnet.retrieval.index import IndexConfig
from pinnet.retrieval.synthetic import SyntheticWorld, small_config

DIM, CAP, S = 64, 48, 32
INT8 = CompressionConfig(CAP, "int8_vector")
PQ = CompressionConfig(CAP, "pq", pq_subquantizers=16, pq_bits=4, pq_rotation="none")
TARGET = 123_456  # the planted place


@pytest.fixture(scope="module")
def world() -> SyntheticWorld:
    return SyntheticWorld(small_config(seed=0))


@pytest.fixture(scope="module")
def training(world: SyntheticWorld) -> list:
    return [world.scan(10_000_000 + p, 0) for p in range(300)]


@pytest.fixture(scope="module")
def distractors(world: SyntheticWorld) -> list:
    return [world.scan(p, 0) for p in range(1000)]


def _db(training: list, compression: CompressionConfig = INT8, **kw: object) -> DescriptorDatabase:
    index = kw.pop("index", IndexConfig())
    cfg = DatabaseConfig(s=S, compression=compression, index=index, **kw)  # type: ignore[arg-type]
    return DescriptorDatabase.fitted(DIM, training, cfg)


@pytest.mark.parametrize("compression,index", [
    (INT8, IndexConfig()),                                            # flat key index
    (INT8, IndexConfig(hnsw_min_rows=500)),                           # switched to HNSW
    (PQ, IndexConfig(hnsw_min_rows=500, filter_mode="selector")),
])
def test_planted_revisit_is_found_among_1000_distractors(world, training, distractors, compression, index) -> None:
    db = _db(training, compression, index=index)
    for i, d in enumerate(distractors[:500]):
        db.add(i, "a", i, d)
    db.add(5000, "b", 7, world.scan(TARGET, 0))
    for i, d in enumerate(distractors[500:], start=500):
        db.add(i, "a", i, d)
    assert len(db) == 1001 and db.index_kind == ("hnsw" if index.hnsw_min_rows == 500 else "flat")
    query = world.scan(TARGET, 1)
    best = db.query(query, top=3)
    assert [c.key_id for c in best][0] == 5000
    assert (best[0].robot, best[0].frame_index) == ("b", 7)
    assert best[0].distance < best[1].distance <= best[2].distance
    # the reported distance estimates the fp32 paper distance between the capped scans
    want, _ = scan_distance(query.top(CAP).descriptors, world.scan(TARGET, 0).top(CAP).descriptors, S)
    assert best[0].distance == pytest.approx(want, abs=0.01 if compression is INT8 else 0.1)


def test_correspondences_index_the_query_and_the_stored_keypoints(world, training) -> None:
    db = _db(training)
    for p in range(50):
        db.add(p, "a", p, world.scan(p, 0))
    query = world.scan(17, 1)
    best = db.query(query)[0]
    assert best.key_id == 17 and best.correspondences.shape == (S, 2)
    stored = db.description(17)
    q_idx, s_idx = best.correspondences.T
    assert q_idx.max() < len(query) and s_idx.max() < len(stored)
    # synthetic landmarks keep their position between views: correct pairs sit close together
    gap = np.linalg.norm(query.keypoints[q_idx] - stored.keypoints[s_idx], axis=1)
    assert (gap < 0.5).mean() > 0.9
    np.testing.assert_allclose(best.pair_distances, np.sort(best.pair_distances))


def _parked_robot(world: SyntheticWorld, training: list, **kw: object) -> DescriptorDatabase:
    """Robot a: frames 0..99, frames 60..99 all see place X (parked), frame 5 saw X long ago;
    robot b saw X at its frame 500; everything else is other places."""
    db = _db(training, **kw)
    x = 777_777
    for f in range(100):
        place = x if (f >= 60 or f == 5) else 2_000 + f
        db.add(f, "a", f, world.scan(place, f))
    db.add(1000, "b", 500, world.scan(x, 1000))
    for f in range(20):
        db.add(2000 + f, "b", f, world.scan(3_000 + f, 0))
    return db


def test_exclusion_window_applies_to_the_robots_own_recent_frames_only(world, training) -> None:
    db = _parked_robot(world, training)
    query = world.scan(777_777, 100)
    found = db.query(query, robot="a", frame_index=100, top=10, k_shortlist=40)
    assert {(c.robot, c.frame_index) for c in found[:2]} == {("a", 5), ("b", 500)}
    for c in found:
        assert c.robot != "a" or c.frame_index < 100 - 50
    # a shorter window lets the parked frames in; other robots' frames were never excluded
    short = db.query(query, robot="a", frame_index=100, exclude=10, top=60, k_shortlist=60)
    assert {c.frame_index for c in short if c.robot == "a"} >= set(range(60, 90))
    assert all(c.frame_index < 90 for c in short if c.robot == "a")
    # no robot given: nothing is excluded
    assert db.query(query, top=1)[0].robot == "a" and db.query(query, top=1)[0].frame_index >= 60


@pytest.mark.parametrize("mode", ["overfetch", "selector"])
def test_other_robots_only_never_returns_the_querying_robot(world, training, mode) -> None:
    db = _parked_robot(world, training, index=IndexConfig(filter_mode=mode))
    query = world.scan(777_777, 100)
    found = db.query(query, robot="a", frame_index=100, other_robots_only=True, top=30, k_shortlist=30)
    assert found[0].robot == "b" and found[0].frame_index == 500
    assert len(found) == 21 and all(c.robot == "b" for c in found)
    with pytest.raises(ValueError, match="querying robot"):
        db.query(query, other_robots_only=True)


@pytest.mark.parametrize("mode", ["overfetch", "selector"])
def test_every_returned_candidate_is_eligible(world, training, mode) -> None:
    rng = np.random.default_rng(0)
    db = _db(training, index=IndexConfig(filter_mode=mode, hnsw_min_rows=200))
    robots = rng.choice(["a", "b", "c"], size=400, p=[0.8, 0.1, 0.1])
    frames = rng.integers(0, 300, size=400)
    for i in range(400):
        db.add(i, str(robots[i]), int(frames[i]), world.scan(i % 37, i))  # many near-duplicates
    for q in range(5):
        frame = int(rng.integers(100, 300))
        found = db.query(world.scan(q, 10_000), robot="a", frame_index=frame, top=25, k_shortlist=25)
        assert len(found) == 25
        assert all(c.robot != "a" or c.frame_index < frame - 50 for c in found)


def test_removed_keyframes_are_never_returned(world, training, distractors) -> None:
    db = _db(training, compact_min_dead=10, compact_dead_fraction=0.2, index=IndexConfig(hnsw_min_rows=100))
    for i, d in enumerate(distractors[:200]):
        db.add(i, "a", i, d)
    query = world.scan(150, 1)
    assert db.query(query)[0].key_id == 150
    db.remove(150)
    assert 150 not in db and len(db) == 199
    assert 150 not in [c.key_id for c in db.query(query, top=50, k_shortlist=50)]
    with pytest.raises(KeyError):
        db.remove(150)
    # enough removals to trigger compaction (dead > 20 % of rows): index rebuilt from live keys
    gone = list(range(0, 100, 2))
    for k in gone:
        db.remove(k)
    assert db.dead_rows < len(gone) and len(db) == 149
    returned = {c.key_id for q in (3, 51, 150) for c in db.query(world.scan(q, 1), top=40, k_shortlist=40)}
    assert returned.isdisjoint(gone + [150])
    assert db.query(world.scan(51, 1))[0].key_id == 51
    db.add(150, "a", 150, world.scan(150, 0))  # an id can come back after removal
    assert db.query(query)[0].key_id == 150


def test_encoded_wire_form_is_stored_like_a_description(world, training) -> None:
    a, b = _db(training), _db(training)
    for p in range(30):
        d = world.scan(p, 0)
        a.add(p, "r", p, d)
        b.add_encoded(p, "r", p, b.codec.encode(d), b.key_model.key(d.top(CAP)))
    q = world.scan(12, 1)
    ra, rb = a.query(q, top=5), b.query(q, top=5)
    assert [c.key_id for c in ra] == [c.key_id for c in rb]
    np.testing.assert_allclose([c.distance for c in ra], [c.distance for c in rb], rtol=1e-6)


def test_bad_input_is_refused(world, training) -> None:
    db = _db(training)
    assert db.query(world.scan(0, 0)) == []
    db.add(1, "a", 0, world.scan(0, 0))
    with pytest.raises(ValueError, match="already"):
        db.add(1, "a", 1, world.scan(1, 0))
    with pytest.raises(ValueError, match="dimension"):
        db.add(2, "a", 1, world.scan(1, 0).__class__(np.zeros((3, 3), np.float32), np.ones((3, 8), np.float32),
                                                        np.ones(3, np.float32)))
    with pytest.raises(ValueError, match="robot"):
        db.add(3, "", 1, world.scan(1, 0))
    with pytest.raises(ValueError, match="fitted"):
        DescriptorDatabase(DIM, DatabaseConfig(s=S, compression=PQ))
    assert db.query(world.scan(0, 1), max_distance=1e-6) == []
