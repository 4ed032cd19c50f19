"""Picking a describer by name for the batch tools: ``pinnet`` (the trained network) or
``fpfh`` (the handcrafted baseline), plus the per-describer numbers the engine needs
(descriptor dimension, keypoint cap)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

from pinnet.description import Describer

__all__ = ["LOCAL_DESCRIBERS", "DescriberUnavailable", "LocalDescriber", "make_describer"]

LOCAL_DESCRIBERS = ("pinnet", "fpfh")
PINNET_KEYPOINT_CAP = 384  # the fleet contract's default saliency cap for PinNet keyframes


class DescriberUnavailable(ValueError):
    """The describer cannot be built (no weights, a bad checkpoint); the message says what to do."""


@dataclass
class LocalDescriber:
    """A describer and what a descriptor database needs to know about its output."""

    describer: Describer
    name: str
    dim: int                 # descriptor dimension
    max_keypoints: int       # saliency cap: the database's row width
    threads: int | None

    def describe(self, points):  # noqa: ANN001, ANN201 - Describer protocol
        if self.name == "fpfh" and self.threads is not None:
            with _open3d_threads(self.threads):
                return self.describer.describe(points)
        return self.describer.describe(points)   # PinNet scopes its torch threads itself


def make_describer(name: str, weights: str | PathLike[str] | None = None, threads: int | None = None) -> LocalDescriber:
    """``name`` in :data:`LOCAL_DESCRIBERS`; ``weights`` a PinNet checkpoint (default: PinNet's
    default location or ``PINNET_WEIGHTS``); ``threads`` torch / open3d threads (None: leave)."""
    if name == "fpfh":
        from pinnet.describers import FPFHConfig, FPFHDescriber

        if weights is not None:
            raise DescriberUnavailable("--weights is only for --describer pinnet (FPFH has no weights)")
        cfg = FPFHConfig()
        return LocalDescriber(FPFHDescriber(cfg), "fpfh", 33, cfg.max_keypoints or 1000, threads)
    if name == "pinnet":
        from pinnet.model import PinNet

        try:
            net = PinNet.load(None if weights is None else Path(weights))
        except FileNotFoundError as exc:
            where = str(exc).split(". ", 1)[0]
            raise DescriberUnavailable(
                f"{where}. No trained PinNet weights are available yet: pass a checkpoint with --weights W "
                "(or set PINNET_WEIGHTS), or use the handcrafted describer with --describer fpfh.") from None
        except ValueError as exc:
            raise DescriberUnavailable(f"{exc}; pass another checkpoint with --weights or use --describer fpfh") \
                from None
        if threads is not None:
            net.cfg = net.cfg.replace(num_threads=threads)  # describe() runs on cfg.num_threads
        return LocalDescriber(net, "pinnet", net.cfg.descriptor_dim, PINNET_KEYPOINT_CAP, threads)
    raise DescriberUnavailable(f"unknown describer {name!r}; choose one of {', '.join(LOCAL_DESCRIBERS)}")


@contextmanager
def _open3d_threads(n: int) -> Iterator[None]:
    """open3d's (TBB) thread limit for the block, then the previous one back (process-wide)."""
    import open3d as o3d

    get, set_ = getattr(o3d.utility, "get_max_threads", None), getattr(o3d.utility, "set_max_threads", None)
    if get is None or set_ is None:
        yield
        return
    old = int(get())
    set_(int(n))
    try:
        yield
    finally:
        set_(old)
