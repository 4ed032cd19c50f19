"""The describer of a descriptor map, by name, and what the map records about it.

A descriptor map only works with the describer that built it (same kind, same settings, same
weights), so the map stores a :class:`DescriberSpec` and localisation rebuilds the describer
from it: ``fpfh`` from its stored configuration, ``pinnet`` from a checkpoint whose SHA-256
must equal the one recorded at build time. Both crop to the submap radius, so a query scan
and a virtual scan of the map describe the same extent (PinNet without scene-scale
normalisation, for the same reason).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from os import PathLike
from pathlib import Path

from pinnet.description import Describer

DESCRIBERS = ("fpfh", "pinnet")


class DescriberUnavailable(ValueError):
    """The describer cannot be built (unknown name, no weights, wrong weights): the message says what to do."""


@dataclass(frozen=True)
class DescriberSpec:
    name: str
    config: dict            # the describer's own configuration (FPFHConfig / PinNetConfig fields)
    weights_sha256: str = ""  # pinnet only: the checkpoint the map was built with

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "DescriberSpec":
        d = json.loads(text)
        return cls(str(d["name"]), dict(d["config"]), str(d.get("weights_sha256", "")))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _load_pinnet(weights: str | PathLike[str] | None, radius: float):
    from pinnet.model import DEFAULT_WEIGHTS, PinNet

    import os

    path = Path(weights) if weights is not None else Path(os.environ.get("PINNET_WEIGHTS") or DEFAULT_WEIGHTS)
    try:
        net = PinNet.load(path)
    except FileNotFoundError:
        raise DescriberUnavailable(
            f"no PinNet weights at {path}: the network is not trained yet. Train it (pinnet train), pass a "
            "checkpoint with --weights W (or set PINNET_WEIGHTS), or use --describer fpfh.") from None
    except ValueError as exc:
        raise DescriberUnavailable(f"{exc}; pass another checkpoint with --weights, or use --describer fpfh") from None
    # Scene-scale normalisation stays off here: a query and a virtual scan of the map measure
    # different extents (the virtual scan ends at the submap radius), and a network trained at
    # one scale does not forgive describing them at two. No keypoint cap either: a submap holds
    # more keypoints than one keyframe, and the map's windows are scored with all of them.
    net.cfg = net.cfg.replace(crop_radius=float(radius), scene_scale="off", max_keypoints=None)
    return net, path


def make_describer(name: str, radius: float, weights: str | PathLike[str] | None = None,
                   max_keypoints: int | None = None) -> tuple[Describer, DescriberSpec]:
    """A new describer that crops to ``radius`` m, and the spec a map records about it."""
    if name == "fpfh":
        from pinnet.describers import FPFHConfig, FPFHDescriber

        if weights is not None:
            raise DescriberUnavailable("--weights is for --describer pinnet (FPFH has no weights)")
        cfg = FPFHConfig(max_range=float(radius), **({} if max_keypoints is None else {"max_keypoints": max_keypoints}))
        return FPFHDescriber(cfg), DescriberSpec("fpfh", asdict(cfg))
    if name == "pinnet":
        net, path = _load_pinnet(weights, radius)
        return net, DescriberSpec("pinnet", net.cfg.to_dict(), _sha256(path))
    raise DescriberUnavailable(f"unknown describer {name!r}; choose one of {', '.join(DESCRIBERS)}")


def describer_from_spec(spec: DescriberSpec, weights: str | PathLike[str] | None = None) -> Describer:
    """The describer a map was built with (``weights``: where its PinNet checkpoint is now)."""
    if spec.name == "fpfh":
        from pinnet.describers import FPFHConfig, FPFHDescriber

        if weights is not None:
            raise DescriberUnavailable("this map was built with FPFH, which has no weights; leave out --weights")
        return FPFHDescriber(FPFHConfig(**spec.config))
    if spec.name == "pinnet":
        from pinnet.model import PinNetConfig

        net, path = _load_pinnet(weights, float(spec.config.get("crop_radius") or 0.0) or 1.0)
        digest = _sha256(path)
        if digest != spec.weights_sha256:
            raise DescriberUnavailable(
                f"{path} is not the checkpoint this map was built with (SHA-256 {digest[:12]}..., the map "
                f"expects {spec.weights_sha256[:12]}...): pass that checkpoint with --weights, or rebuild the map")
        # maps built before scene-scale normalisation or the keypoint cap existed had neither
        net.cfg = PinNetConfig.from_dict({"scene_scale": "off", "max_keypoints": None, **spec.config})
        return net
    raise DescriberUnavailable(f"this map was built with an unknown describer {spec.name!r}")
