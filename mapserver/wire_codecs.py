"""The wire codecs a map server decodes compact keyframes with (``protocol.Keyframe``'s
schema-2 form: int16 keypoints, uint8 scores, uint8 descriptor codes named by
``descriptor_codec``), and the one conversion of any keyframe into the engine's Description.

Codecs are known by their id (``pinnet.retrieval.codec_file.codec_id``): the files given with
``--codec`` are loaded at start (a bad file stops the server there, not at the first
keyframe), the packaged one (``PINNET_CODEC`` or pinnet/weights/pinnet-cpu.codec.npz) the
first time a compact keyframe arrives. A keyframe coded with a codec this server does not
hold is refused as ``unknown_codec``; nothing is guessed.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pinnet.description import Description
from protocol import Keyframe

log = logging.getLogger(__name__)

__all__ = ["WireCodecs", "UnknownCodec", "DescriptorMismatch"]


class UnknownCodec(ValueError):
    """A compact keyframe whose codec this server does not hold (or holds for another
    dimension, or whose codes have another width)."""


class DescriptorMismatch(ValueError):
    """Descriptor values of another dimension than this server's describer."""


class WireCodecs:
    def __init__(self, paths: Sequence[Path] = (), *, packaged: bool = True) -> None:
        from pinnet.retrieval.codec_file import load_codec

        self._codecs: dict[str, Any] = {}
        for p in paths:
            codec, meta = load_codec(Path(p))   # FileNotFoundError / CodecFileError: the caller's to report
            self._codecs[meta["id"]] = codec
        self._packaged_pending = packaged
        self._lock = threading.Lock()   # ingest and the worker may ask first at the same time

    @property
    def ids(self) -> list[str]:
        return sorted(self._codecs)

    def _load_packaged(self) -> None:
        from pinnet.retrieval.codec_file import CodecFileError, default_codec_path, load_codec

        self._packaged_pending = False
        path = default_codec_path()
        try:
            codec, meta = load_codec(path)
        except (FileNotFoundError, CodecFileError) as exc:
            log.warning("no packaged wire codec (%s): compact keyframes need --codec", exc)
            return
        self._codecs.setdefault(meta["id"], codec)

    def codec(self, codec_id: str, dim: int) -> Any:
        """The codec of ``codec_id`` for ``dim``-d descriptors, or UnknownCodec."""
        if codec_id not in self._codecs and self._packaged_pending:
            with self._lock:
                if self._packaged_pending:
                    self._load_packaged()
        codec = self._codecs.get(codec_id)
        if codec is None:
            held = ", ".join(self.ids) or "none"
            raise UnknownCodec(f"descriptor codec {codec_id!r} is not one this server holds ({held}; --codec)")
        if codec.dim != dim:
            raise UnknownCodec(f"descriptor codec {codec_id!r} codes {codec.dim}-d descriptors, this server "
                               f"expects {dim}")
        return codec

    def check(self, kf: Keyframe, dim: int) -> None:
        """Raise UnknownCodec / DescriptorMismatch unless this server can read ``kf``'s
        descriptors as ``dim``-d ones. Run where a keyframe enters (ingest, ``--merge-log``,
        ``--resume``), so a keyframe is refused before it is acknowledged or logged."""
        if not kf.coded:
            if kf.descriptor_dim != dim:
                raise DescriptorMismatch(f"descriptor dimension {kf.descriptor_dim}, this server expects {dim}")
            return
        assert kf.descriptor_codec is not None  # guaranteed by validation
        codec = self.codec(kf.descriptor_codec, dim)
        want = codec.config.descriptor_bytes(codec.dim)
        if kf.descriptors.shape[1] != want:
            raise UnknownCodec(f"descriptor codes are {kf.descriptors.shape[1]} bytes, codec "
                               f"{kf.descriptor_codec!r} writes {want}")

    def description(self, kf: Keyframe, dim: int) -> Description:
        """The keyframe as the loop closer takes it: float32 keypoints and scores, descriptors
        as sent (fp16 / fp32 / de-scaled int8) or, for codes, the codec's reconstructions in
        fp16 (the precision fp16 keyframes are held in)."""
        self.check(kf, dim)
        keypoints, scores = kf.float_keypoints(), kf.float_scores()
        normals = None if kf.normals is None else np.array(kf.normals)
        if not kf.coded:
            # fp16 stays fp16 (the loop closer then holds half the memory); int8 must be
            # de-scaled, its raw integers are not descriptor values.
            descriptors = np.array(kf.descriptors) if kf.descriptors.dtype != np.int8 else kf.float_descriptors()
            return Description(np.array(keypoints), descriptors, np.array(scores), normals)
        codec = self.codec(kf.descriptor_codec, dim)  # type: ignore[arg-type]
        descriptors = codec.decode_descriptors(np.ascontiguousarray(kf.descriptors)).astype(np.float16)
        return Description(np.array(keypoints), descriptors, np.array(scores), normals)
