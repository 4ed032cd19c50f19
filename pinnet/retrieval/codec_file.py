"""The fleet's wire codec as one file: a fitted :class:`KeyframeCodec` every robot and the map
server load, so that a keyframe can travel as ~33-byte descriptor codes instead of 512-byte
fp16 vectors (``protocol.Keyframe``'s compact form).

File: an uncompressed ``.npz`` without pickle: ``magic``, ``version``, ``meta_json`` (the
``CompressionConfig``, the descriptor dimension, and where the codebooks came from: weights
digest, training worlds) and the fitted arrays ``codec/*`` (OPQ rotation 256 x 256, PQ
centroids 32 x 256 x 8: 0.5 MiB).

Identity: :func:`codec_id` is a short token derived from the configuration and the exact
codebook bytes. It travels in ``Keyframe.descriptor_codec``, and a receiver decodes codes only
with the codec of that id: two codebooks fitted on different data give different ids, so
they cannot be confused silently.

The shipped file, ``pinnet/weights/pinnet-cpu.codec.npz``, is fitted for the shipped weights by
``pinnet fit-codec`` on scans of training worlds (docs/TRAINING.md); ``PINNET_CODEC`` overrides
the path.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from pinnet.retrieval.compression import CompressionConfig, KeyframeCodec

__all__ = ["DEFAULT_CODEC", "CODEC_MAGIC", "CodecFileError", "codec_id", "save_codec", "load_codec",
           "default_codec_path"]

DEFAULT_CODEC = Path(__file__).resolve().parents[1] / "weights" / "pinnet-cpu.codec.npz"
CODEC_MAGIC = "pinnet-keyframe-codec"
_VERSION = 1


class CodecFileError(ValueError):
    """A file that is not a readable keyframe codec of this version."""


def codec_id(codec: KeyframeCodec) -> str:
    """``<scheme>-<12 hex digits>``: the scheme for people (e.g. ``pq32x8e``), the digest of the
    configuration and every fitted array for machines."""
    cfg = codec.config
    h = hashlib.sha256(json.dumps({"dim": codec.dim, **cfg.to_dict()}, sort_keys=True).encode())
    for name, arr in sorted(codec.state().items()):
        h.update(name.encode())
        h.update(np.ascontiguousarray(arr, np.float32).tobytes())
    if cfg.descriptors == "pq":
        scheme = f"pq{cfg.pq_subquantizers}x{cfg.pq_bits}{'e' if cfg.corrects_error else ''}"
    else:
        scheme = cfg.descriptors.replace("_", "")
    return f"{scheme}-{h.hexdigest()[:12]}"


def save_codec(codec: KeyframeCodec, path: Path, provenance: dict[str, Any] | None = None) -> None:
    """Write the codec (temporary file renamed into place)."""
    if not codec.fitted:
        raise ValueError("only a fitted codec can be saved (KeyframeCodec.fit)")
    meta = {"dim": codec.dim, "config": codec.config.to_dict(), "id": codec_id(codec),
            "provenance": provenance or {}}
    arrays: dict[str, np.ndarray] = {"magic": np.array(CODEC_MAGIC), "version": np.array(_VERSION, np.int64),
                                     "meta_json": np.array(json.dumps(meta))}
    arrays.update({f"codec/{k}": v for k, v in codec.state().items()})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def load_codec(path: Path) -> tuple[KeyframeCodec, dict[str, Any]]:
    """The codec and its metadata (``id``, ``provenance``); CodecFileError for anything else."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {name: z[name] for name in z.files}   # full reads: each member's CRC-32 is checked
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as e:
        raise CodecFileError(f"{path}: not a readable keyframe codec ({type(e).__name__}: {e})") from e
    if "magic" not in a or str(a["magic"]) != CODEC_MAGIC:
        raise CodecFileError(f"{path}: not a keyframe codec (no {CODEC_MAGIC!r} magic)")
    if "version" not in a or int(a["version"]) != _VERSION:
        raise CodecFileError(f"{path}: codec file version {a.get('version')}, this build reads {_VERSION}")
    try:
        meta = json.loads(str(a["meta_json"]))
        config = CompressionConfig(**meta["config"])
        state = {k.split("/", 1)[1]: v for k, v in a.items() if k.startswith("codec/")}
        codec = KeyframeCodec(config, int(meta["dim"]), **state)
    except (KeyError, TypeError, ValueError) as e:
        raise CodecFileError(f"{path}: inconsistent keyframe codec ({type(e).__name__}: {e})") from e
    if not codec.fitted:
        raise CodecFileError(f"{path}: the codec's fitted arrays are missing")
    if codec_id(codec) != meta.get("id"):
        raise CodecFileError(f"{path}: codebooks do not match the recorded id {meta.get('id')!r} (damaged file?)")
    return codec, meta


def default_codec_path() -> Path:
    """``PINNET_CODEC`` or the shipped file (which may not exist in a source checkout)."""
    return Path(os.environ.get("PINNET_CODEC") or DEFAULT_CODEC)
