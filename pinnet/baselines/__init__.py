"""Baselines the paper compares against, reimplemented from their papers (no third-party code)."""

from pinnet.baselines.scancontext import (
    ScanContext,
    ScanContextConfig,
    ScanContextMatch,
    detect_loops,
    scan_context_descriptor,
    scan_context_distance,
    to_loop_results,
)

__all__ = [
    "ScanContext",
    "ScanContextConfig",
    "ScanContextMatch",
    "detect_loops",
    "scan_context_descriptor",
    "scan_context_distance",
    "to_loop_results",
]
