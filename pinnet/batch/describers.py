"""Picking a describer by name for the batch tools: ``pinnet`` (the trained network) or
``fpfh`` (the handcrafted baseline), plus the per-describer numbers the engine needs
(descriptor dimension, keypoint cap).

With a wire codec (``pinnet detect-loops --wire-codec``), every description is encoded and
decoded by the fleet's codec before the engine sees it, so the batch tools measure what a map
server holds of a compact keyframe: the saliency cap, quantised keypoints and scores, PQ-decoded
descriptors, no normals or covariances (the registration's GICP works on the scans' own clouds
either way)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING

from pinnet.description import Describer, Description

if TYPE_CHECKING:
    from pinnet.retrieval.compression import KeyframeCodec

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
    wire: KeyframeCodec | None = None   # descriptions go through this codec (module docstring)

    @property
    def frames_at_once(self) -> int:
        """How many frames the batch tools describe at once (``pinnet.batch.ahead``): PinNet
        ``threads`` scans side by side, each on one torch thread -- its many small kernels gain
        little from a second thread, so on 2 cores two VLP-16 scans at once took about half the
        time of one after the other on both threads (docs/BENCHMARKS.md, "Two scans at once");
        FPFH one scan at a time on ``threads`` open3d threads."""
        return max(1, self.threads or 1) if self.name == "pinnet" else 1

    def describe(self, points, *, side_by_side: bool = False) -> Description:  # noqa: ANN001 - Describer protocol
        """``side_by_side``: this call is one of :attr:`frames_at_once` running at once (PinNet
        then uses one thread; its output does not depend on the thread count)."""
        if self.name == "fpfh" and self.threads is not None:
            with _open3d_threads(self.threads):
                description = self.describer.describe(points)
        elif side_by_side and self.name == "pinnet":
            description = self.describer.describe(points, threads=1)
        else:
            description = self.describer.describe(points)   # PinNet scopes its torch threads itself
        return description if self.wire is None else self.wire.decode(self.wire.encode(description))


def side_by_side(describer) -> tuple[int, Callable[..., Description]]:  # noqa: ANN001
    """(how many frames a batch tool describes at once, the call that describes one of them)
    (``LocalDescriber.frames_at_once``); a describer of the caller's without that attribute
    runs one frame at a time through its own ``describe``."""
    at_once = getattr(describer, "frames_at_once", 1)
    if at_once > 1:
        return at_once, lambda points: describer.describe(points, side_by_side=True)
    return 1, describer.describe


def make_describer(name: str, weights: str | PathLike[str] | None = None, threads: int | None = None,
                   wire_codec: str | PathLike[str] | None = None) -> LocalDescriber:
    """``name`` in :data:`LOCAL_DESCRIBERS`; ``weights`` a PinNet checkpoint (default: PinNet's
    default location or ``PINNET_WEIGHTS``); ``threads`` torch / open3d threads (None: leave);
    ``wire_codec`` a codec file (``pinnet fit-codec``) or ``"default"`` (``PINNET_CODEC`` or the
    packaged one) that every description passes through (module docstring)."""
    local = _make_describer(name, weights, threads)
    if wire_codec is not None:
        local.wire = _wire_codec(wire_codec, local)
        local.max_keypoints = min(local.max_keypoints, local.wire.config.max_keypoints or local.max_keypoints)
    return local


def _wire_codec(path: str | PathLike[str], local: LocalDescriber) -> KeyframeCodec:
    from pinnet.retrieval.codec_file import CodecFileError, default_codec_path, load_codec

    where = default_codec_path() if str(path) == "default" else Path(path)
    try:
        codec, _ = load_codec(where)
    except FileNotFoundError:
        raise DescriberUnavailable(f"no wire codec at {where}: fit one with pinnet fit-codec") from None
    except CodecFileError as exc:
        raise DescriberUnavailable(str(exc)) from None
    if codec.dim != local.dim:
        raise DescriberUnavailable(f"the wire codec {where} is for {codec.dim}-d descriptors, "
                                   f"{local.name} gives {local.dim}-d")
    return codec


def _make_describer(name: str, weights: str | PathLike[str] | None, threads: int | None) -> LocalDescriber:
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
