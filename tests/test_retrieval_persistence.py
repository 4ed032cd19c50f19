"""Saving and loading a DescriptorDatabase: identical answers after a round trip, clear errors
for files that are corrupt, foreign or from another format version."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from pinnet.retrieval.compression import CompressionConfig
from pinnet.retrieval.database import DatabaseConfig, DescriptorDatabase
from pinnet.retrieval.index import IndexConfig
from pinnet.retrieval.persistence import DatabaseFormatError
from pinnet.retrieval.synthetic import SyntheticWorld, small_config

DIM = 64


@pytest.fixture(scope="module")
def world() -> SyntheticWorld:
    return SyntheticWorld(small_config(seed=1))


@pytest.fixture(scope="module", params=["flat", "hnsw"])
def db(request, world: SyntheticWorld) -> DescriptorDatabase:
    cfg = DatabaseConfig(s=32, compression=CompressionConfig(48, "pq", pq_subquantizers=16, pq_bits=4, pca_dim=48,
                                                             pq_rotation="none"),
                         index=IndexConfig(hnsw_min_rows=100 if request.param == "hnsw" else 10_000))
    db = DescriptorDatabase.fitted(DIM, [world.scan(50_000 + p, 0) for p in range(200)], cfg)
    for p in range(300):
        db.add(p, "ab"[p % 2], p, world.scan(p, 0))
    for p in range(0, 300, 7):  # tombstones must survive the round trip too
        db.remove(p)
    return db


def _answers(db: DescriptorDatabase, world: SyntheticWorld) -> list:
    out = []
    for q in range(1, 40, 3):
        for c in db.query(world.scan(q, 1), robot="a", frame_index=q + 60, top=5, k_shortlist=20):
            out.append((c.key_id, c.robot, c.frame_index, c.distance, c.key_distance, c.correspondences.tolist()))
    return out


@pytest.fixture(scope="module")
def saved(db: DescriptorDatabase, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("db") / "fleet.npz"
    db.save(path)
    return path


def test_save_then_load_answers_identically(db: DescriptorDatabase, saved: Path, world: SyntheticWorld) -> None:
    loaded = DescriptorDatabase.load(saved)
    assert len(loaded) == len(db) and loaded.robots == db.robots and loaded.index_kind == db.index_kind
    assert loaded.config == db.config and loaded.dead_rows == db.dead_rows
    assert _answers(loaded, world) == _answers(db, world)
    np.testing.assert_array_equal(loaded.encoded(3).descriptors, db.encoded(3).descriptors)
    # and it stays a working database
    loaded.add(10_000, "c", 0, world.scan(999, 0))
    loaded.remove(3)
    assert loaded.query(world.scan(999, 1))[0].key_id == 10_000


def _expect_format_error(path: Path, match: str) -> None:
    with pytest.raises(DatabaseFormatError, match=match) as info:
        DescriptorDatabase.load(path)
    assert str(path) in str(info.value)


def test_truncated_file_is_a_format_error(saved: Path, tmp_path: Path) -> None:
    data = saved.read_bytes()
    for cut in (10, len(data) // 2, len(data) - 30):
        bad = tmp_path / f"cut{cut}.npz"
        bad.write_bytes(data[:cut])
        _expect_format_error(bad, "not a readable")


def test_flipped_bytes_are_caught_by_the_checksums(saved: Path, tmp_path: Path) -> None:
    data = bytearray(saved.read_bytes())
    with zipfile.ZipFile(saved) as z:  # flip one byte inside each member's stored data
        infos = z.infolist()
    for info in infos:
        header = 30 + len(info.filename.encode()) + len(info.extra)
        pos = info.header_offset + header + info.compress_size // 2
        bad_data = bytearray(data)
        bad_data[pos] ^= 0xFF
        bad = tmp_path / "flipped.npz"
        bad.write_bytes(bytes(bad_data))
        with pytest.raises(DatabaseFormatError):
            DescriptorDatabase.load(bad)


def test_foreign_files_are_format_errors(tmp_path: Path) -> None:
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"definitely not a zip file" * 10)
    _expect_format_error(junk, "not a readable")
    other = tmp_path / "other.npz"
    np.savez(other, a=np.arange(3))
    _expect_format_error(other, "not a PinNet descriptor database")
    with pytest.raises(FileNotFoundError):
        DescriptorDatabase.load(tmp_path / "missing.npz")


def _rewrite(src: Path, dst: Path, **changes: np.ndarray | None) -> None:
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k.replace("__", "/"))
        else:
            arrays[k.replace("__", "/")] = v
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    dst.write_bytes(buf.getvalue())


def test_other_format_version_is_refused_by_name(saved: Path, tmp_path: Path) -> None:
    bad = tmp_path / "v2.npz"
    _rewrite(saved, bad, version=np.array(2, np.int64))
    _expect_format_error(bad, "format version 2; this code reads version 1")


def test_inconsistent_contents_are_format_errors(saved: Path, tmp_path: Path) -> None:
    bad = tmp_path / "missing.npz"
    _rewrite(saved, bad, store__count=None)
    _expect_format_error(bad, "missing member 'store/count'")
    short = tmp_path / "short.npz"
    with np.load(saved) as z:
        frames = z["meta/frame"][:-1]
    _rewrite(saved, short, meta__frame=frames)
    _expect_format_error(short, "inconsistent")
