"""The batch tools behind ``pinnet describe | detect-loops | register-pairs | evaluate``.

One module per tool, plus what they share:
``scans`` (pose-free sequence opening, GT poses, pair lists), ``describers`` (pick PinNet /
FPFH by name), ``engine`` (descriptor database + registration + verification over one
sequence), ``describe``, ``detect_loops``, ``register_pairs``, ``evaluate``, ``jsonl``
(safe JSON Lines output), ``timing`` (per-stage times).

Names resolve lazily (PEP 562): importing this package imports neither torch nor open3d.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pinnet._lazy import lazy_exports

_EXPORTS = {
    "DescriberUnavailable": "describers",
    "make_describer": "describers",
    "describe_file": "describe",
    "EngineConfig": "engine",
    "LoopEngine": "engine",
    "DetectLoopsConfig": "detect_loops",
    "detect_loops": "detect_loops",
    "RegisterPairsConfig": "register_pairs",
    "register_pairs": "register_pairs",
    "evaluate_loops": "evaluate",
    "evaluate_pairs": "evaluate",
    "open_scans": "scans",
    "ground_truth_poses": "scans",
    "read_pairs": "scans",
}

__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:
    from .describe import describe_file
    from .describers import DescriberUnavailable, make_describer
    from .detect_loops import DetectLoopsConfig, detect_loops
    from .engine import EngineConfig, LoopEngine
    from .evaluate import evaluate_loops, evaluate_pairs
    from .register_pairs import RegisterPairsConfig, register_pairs
    from .scans import ground_truth_poses, open_scans, read_pairs


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
