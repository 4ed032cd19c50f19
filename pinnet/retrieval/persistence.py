"""One-file save / load of a DescriptorDatabase: an uncompressed .npz, no pickle.

Members: ``magic`` and ``version``; ``meta_json`` (config, dimension, robot names); the row
metadata ``meta/*``; the encoded store ``store/*``; the fitted codec ``codec/*`` and key
whitening ``key/*``; and the faiss
index serialised to bytes (``faiss.serialize_index``) as ``index``, so loading does not
rebuild HNSW (~15 s at 100k keys) and queries after load are identical to before.

Integrity: every zip member carries a CRC-32 that ``zipfile`` checks when the member is read
in full, and every member is read in full here *before* faiss sees the index bytes (faiss
may crash rather than raise on garbage). Any failure becomes :class:`DatabaseFormatError`
naming the file and the reason. Writes go to a temporary file renamed into place, so a crash
mid-save leaves the previous file intact.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from pinnet.retrieval.compression import KeyframeCodec
from pinnet.retrieval.database import DatabaseConfig, DescriptorDatabase, _Meta
from pinnet.retrieval.global_key import GlobalKeyModel
from pinnet.retrieval.index import KeyIndex
from pinnet.retrieval.store import KeyframeStore

__all__ = ["MAGIC", "FORMAT_VERSION", "DatabaseFormatError", "save_database", "load_database"]

MAGIC = "pinnet-descriptor-db"
FORMAT_VERSION = 1
_META = ("key_id", "robot", "frame", "alive")
_STORE = ("keypoints", "descriptors", "scores", "header", "count")


class DatabaseFormatError(ValueError):
    """A file that is not a (readable, consistent, this-version) descriptor database."""


def save_database(db: DescriptorDatabase, path: Path) -> None:
    meta = {"dim": db.dim, "robots": db.robots, "config": db.config.to_dict()}
    arrays: dict[str, np.ndarray] = {
        "magic": np.array(MAGIC),
        "version": np.array(FORMAT_VERSION, np.int64),
        "meta_json": np.array(json.dumps(meta)),
        "index": db._index.serialize(),
    }
    arrays.update({f"meta/{k}": v for k, v in db._meta.columns().items()})
    arrays.update({f"store/{k}": v for k, v in db._store.arrays().items()})
    arrays.update({f"codec/{k}": v for k, v in db.codec.state().items()})
    arrays.update({f"key/{k}": v for k, v in db.key_model.state().items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def _read_all(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {name: z[name] for name in z.files}   # full reads: CRC-32 checked here
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as e:
        raise DatabaseFormatError(f"{path}: not a readable descriptor database ({type(e).__name__}: {e})") from e


def load_database(path: Path) -> DescriptorDatabase:
    a = _read_all(path)

    def need(name: str) -> np.ndarray:
        if name not in a:
            raise DatabaseFormatError(f"{path}: missing member {name!r}")
        return a[name]

    if "magic" not in a or str(a["magic"]) != MAGIC:
        raise DatabaseFormatError(f"{path}: not a PinNet descriptor database (no {MAGIC!r} marker)")
    version = int(need("version"))
    if version != FORMAT_VERSION:
        raise DatabaseFormatError(f"{path}: format version {version}; this code reads version {FORMAT_VERSION}")
    try:
        meta = json.loads(str(need("meta_json")))
        config = DatabaseConfig.from_dict(meta["config"])
        dim, robots = int(meta["dim"]), [str(r) for r in meta["robots"]]
        state = {k[len("codec/"):]: v for k, v in a.items() if k.startswith("codec/")}
        codec = KeyframeCodec(config.compression, dim, **state)
        key_state = {k[len("key/"):]: v for k, v in a.items() if k.startswith("key/")}
        db = DescriptorDatabase(dim, config, codec, GlobalKeyModel(config.global_key, dim, **key_state))
        cols = {k: need(f"meta/{k}") for k in _META}
        store = {k: need(f"store/{k}") for k in _STORE}
        n = len(cols["key_id"])
        if any(len(v) != n for v in (*cols.values(), *store.values())):
            raise ValueError(f"row arrays disagree on the number of rows ({n})")
        if n and (cols["robot"].min() < 0 or cols["robot"].max() >= len(robots)):
            raise ValueError("robot codes out of range")
        db._store = KeyframeStore(db._store.layout, db._store.block_rows)
        db._store.append_many(store)
        db._meta = _Meta.from_columns(cols)
        db._robots, db._robot_code = robots, {r: i for i, r in enumerate(robots)}
        db._robot_alive = np.bincount(cols["robot"][cols["alive"]], minlength=len(robots)).astype(np.int64)
        live = np.flatnonzero(cols["alive"])
        db._rows = {int(k): int(r) for k, r in zip(cols["key_id"][live].tolist(), live.tolist())}
        if len(db._rows) != len(live):
            raise ValueError("duplicate live key ids")
        db._index = KeyIndex.deserialize(need("index"), db.key_model.dim_out, config.index)
        if len(db._index) != n:
            raise ValueError(f"index holds {len(db._index)} keys for {n} rows")
    except DatabaseFormatError:
        raise
    except (ValueError, KeyError, TypeError, RuntimeError, json.JSONDecodeError) as e:
        raise DatabaseFormatError(f"{path}: inconsistent descriptor database ({type(e).__name__}: {e})") from e
    return db
