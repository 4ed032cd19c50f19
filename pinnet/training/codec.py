"""Fitting the fleet's wire codec (``pinnet fit-codec``): PinNet describes scans of *training*
worlds, and the default :class:`~pinnet.retrieval.CompressionConfig` (384 keypoints, OPQ + PQ
32 x 8 with an error byte, int16 keypoints, uint8 scores) is fitted on their descriptors.

The scans: one robot per world, every ``every``-th of ``frames`` frames, styles and sensors
cycled like ``make-pairs`` (town / campus / industrial, hdl64 / os1-64 / vlp16). The same
scans fit the codebooks of ``bench/wire_size.py``, so the bench's default row measures the
shipped codec. Evaluation worlds (200-399) are refused; validation worlds are allowed but the
shipped file uses training worlds only.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pinnet.description import Describer, Description
from pinnet.progress import progress_bar
from pinnet.training.drives import drive_scans

if TYPE_CHECKING:
    from pinnet.retrieval.compression import KeyframeCodec

__all__ = ["training_scans", "describe_scans", "fit_wire_codec"]


def training_scans(seeds: list[int], frames: int = 600, every: int = 3) -> list[np.ndarray]:
    """Scans of the given worlds: one robot each, every ``every``-th of ``frames`` frames."""
    return [scan for drive in drive_scans(seeds, frames, every) for scan in drive.scans]


def describe_scans(describer: Describer, scans: Sequence[np.ndarray], desc: str = "describing") -> list[Description]:
    """Descriptions of ``scans`` (a list, or a lazy sequence such as ``open_scans``'), with a progress bar."""
    bar = progress_bar(len(scans), desc, "scan")
    out = []
    for i in range(len(scans)):
        out.append(describer.describe(scans[i]))
        bar.update(1)
    bar.close()
    return out


def fit_wire_codec(descriptions: list[Description], out: Path, provenance: dict[str, Any],
                   seed: int = 0) -> "KeyframeCodec":
    """Fit the default compression on ``descriptions`` and write it to ``out``; the codec."""
    from pinnet.retrieval.codec_file import save_codec
    from pinnet.retrieval.compression import CompressionConfig, KeyframeCodec

    codec = KeyframeCodec.fit_descriptions(CompressionConfig(), descriptions, seed)
    save_codec(codec, out, provenance)
    return codec
