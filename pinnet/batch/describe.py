"""``pinnet describe``: one scan file (.bin / .pcd / .ply) -> an .npz of its description.

Arrays: ``keypoints`` (K, 3), ``descriptors`` (K, D), ``scores`` (K,), and, when the
describer provides them (PinNet and FPFH both do), ``normals`` (K, 3) and ``covariances``
(K, 3, 3); all float32, in the scan's frame, rows in the describer's order. Written through a
temporary file and renamed, so an existing output is only replaced by a complete one.
"""

from __future__ import annotations

import os
import time
from os import PathLike
from pathlib import Path

import numpy as np

from pinnet.batch.describers import LocalDescriber
from pinnet.datasets import load_scan
from pinnet.description import Description

__all__ = ["description_arrays", "describe_file"]


def description_arrays(d: Description) -> dict[str, np.ndarray]:
    arrays = {"keypoints": d.keypoints, "descriptors": d.descriptors, "scores": d.scores}
    for name in ("normals", "covariances"):
        value = getattr(d, name)
        if value is not None:
            arrays[name] = value
    return {k: np.ascontiguousarray(v, np.float32) for k, v in arrays.items()}


def describe_file(scan: str | PathLike[str], out: str | PathLike[str], describer: LocalDescriber) -> dict:
    """Describe ``scan`` and write ``out``; returns {"out", "keypoints", "dim", "describe_ms"}."""
    points = load_scan(scan)
    t0 = time.perf_counter()
    d = describer.describe(points)
    ms = (time.perf_counter() - t0) * 1e3
    out = Path(out)
    if out.suffix != ".npz":
        raise ValueError(f"{out}: --out must end in .npz")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".partial.npz")
    np.savez(tmp, **description_arrays(d))
    os.replace(tmp, out)
    return {"out": str(out), "keypoints": len(d), "dim": int(d.descriptors.shape[1]), "describe_ms": round(ms, 1)}
