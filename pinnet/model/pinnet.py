"""The PinNet network (paper Sec. III): KPConv-FPN -> consistent keypoints -> plane-based
geometric transformer, its checkpoint format and the ``describe`` inference API.

    net = PinNet.load()                         # pinnet/weights/pinnet-cpu.pt (or PINNET_WEIGHTS)
    net = PinNet.from_config(PinNetConfig.preset("cpu"), seed=0)   # untrained, reproducible
    desc = net.describe(scan)                   # (N, 3|4) numpy -> pinnet.description.Description
    out = net(points)                           # (N, 3) tensor -> PinNetOutput (training)

``forward`` takes one (already cropped) scan per call and is differentiable (the losses in
pinnet.training.losses take the outputs of a source and a target scan). ``describe`` crops,
runs in eval mode without gradients on ``num_threads`` torch threads (``PINNET_THREADS``
overrides; a ``threads`` argument for one call) and is deterministic: the same scan gives
bit-identical output. It may be called from several threads at once on an eval-mode network. Scenes smaller
than the training worlds are magnified before the network and mapped back to metres after it
(``PinNetConfig.scene_scale``, scene_scale.py).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from pinnet.datasets.returns import real_returns
from pinnet.description import Description
from pinnet.ops import Pyramid, build_pyramid, local_covariances

from .backbone import KPConvFPN
from .config import PinNetConfig
from .embeddings import build_table_plan, pair_geometry
from .keypoints import KeypointDetector, SaliencyHead
from .scene_scale import scene_scale_for
from .transformer import PlaneTransformer

__all__ = ["CHECKPOINT_VERSION", "DEFAULT_WEIGHTS", "PinNet", "PinNetOutput", "crop_scan"]

CHECKPOINT_FORMAT = "pinnet-checkpoint"
CHECKPOINT_VERSION = 1
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "pinnet-cpu.pt"


@dataclass
class PinNetOutput:
    """Everything one forward pass produces for one scan (n keypoints, m dense points)."""

    keypoints: Tensor          # (n, 3) p-bar (= P-hat with keypoint_detection=False)
    descriptors: Tensor        # (n, descriptor_dim) L2-normalised
    scores: Tensor             # (n,) saliency 1 / sigma, higher = more reliable
    sigmas: Tensor             # (n,) learned keypoint uncertainty (probabilistic Chamfer loss)
    normals: Tensor            # (n, 3) smallest eigenvector of the keypoint covariance, sensor-facing
    covariances: Tensor        # (n, 3, 3) regularised covariance of the 20 nearest level-0 points
    dense_points: Tensor       # (m, 3) P-tilde
    dense_features: Tensor     # (m, dense_dim) F-tilde
    sparse_points: Tensor      # (n, 3) P-hat
    sparse_features: Tensor    # (n, level_dims[-1]) F-hat
    keypoint_features: Tensor  # (n, keypoint_dim | level_dims[-1]) f-bar, the transformer input
    keypoint_weights: Tensor | None  # (n, k) softmax weights of the group, None without detection
    keypoint_groups: Tensor | None   # (n, k) dense-point indices of the group (shadow = m)
    dense_voxel: float
    sparse_voxel: float
    timings_ms: dict[str, float] = field(default_factory=dict)
    pyramid: Pyramid | None = field(default=None, repr=False)  # in network units (/ scene_scale)
    scene_scale: float = 1.0   # the cloud was divided by this before the network (scene_scale.py)

    def in_metres(self, scale: float) -> PinNetOutput:
        """The output of a cloud that was divided by ``scale``, mapped back to metres: points
        x scale, covariances x scale^2; descriptors, scores and normals do not change (nor do
        ``sigmas`` and ``pyramid``, which stay in network units)."""
        if scale == 1.0:
            return self
        return dataclasses.replace(
            self, keypoints=self.keypoints * scale, covariances=self.covariances * scale**2,
            dense_points=self.dense_points * scale,
            sparse_points=self.sparse_points * scale, dense_voxel=self.dense_voxel * scale,
            sparse_voxel=self.sparse_voxel * scale, scene_scale=self.scene_scale * scale,
        )

    def __len__(self) -> int:
        return len(self.keypoints)

    def to_description(self) -> Description:
        def np32(t: Tensor) -> np.ndarray:
            return np.ascontiguousarray(t.detach().to("cpu", torch.float32).numpy())

        return Description(
            keypoints=np32(self.keypoints),
            descriptors=np32(self.descriptors),
            scores=np32(self.scores),
            normals=np32(self.normals),
            covariances=np32(self.covariances),
        )


def crop_scan(points: np.ndarray, crop_radius: float | None, min_range: float = 0.0) -> np.ndarray:
    """(N, 3|4+) array -> (M, 3) float32 finite points with min_range <= |p| <= crop_radius.

    Points exactly at the origin always go (``real_returns``: a driver's "no return")."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"points must be (N, 3) or (N, 4), got {arr.shape}")
    xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float32)
    r2 = np.einsum("ij,ij->i", xyz, xyz)
    keep = real_returns(xyz) & (r2 >= min_range * min_range)
    if crop_radius is not None:
        keep &= r2 <= crop_radius * crop_radius
    return xyz if keep.all() else np.ascontiguousarray(xyz[keep])


def most_salient(sigmas: Tensor, k: int) -> Tensor:
    """Indices (ascending) of the k keypoints of highest saliency 1 / sigma: the rule of
    ``Description.top``, so capping here keeps the keypoints a keyframe's cap would keep."""
    order = torch.sort(-(1.0 / sigmas.detach()), stable=True).indices[:k]
    return torch.sort(order).values


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    old = torch.get_num_threads()
    if n is None or n == old:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


class PinNet(nn.Module):
    name = "pinnet"  # pinnet.description.Describer

    def __init__(self, config: PinNetConfig | None = None) -> None:
        super().__init__()
        self.cfg = config or PinNetConfig()
        cfg = self.cfg
        self.backbone = KPConvFPN(cfg)
        self.detector = KeypointDetector(cfg) if cfg.keypoint_detection else None
        feat_dim = cfg.keypoint_dim if cfg.keypoint_detection else cfg.level_dims[-1]
        self.saliency = SaliencyHead(feat_dim)
        self.transformer = PlaneTransformer(cfg, feat_dim)

    @property
    def config(self) -> PinNetConfig:
        return self.cfg

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # ------------------------------------------------------------------------------------------
    def build_pyramid(self, points: Tensor) -> Pyramid:
        cfg = self.cfg
        return build_pyramid(
            points, cfg.first_voxel, cfg.num_levels, radius_factor=cfg.radius_factor, max_neighbors=cfg.max_neighbors
        )

    def forward(
        self,
        points: Tensor,
        *,
        viewpoint: Sequence[float] | Tensor | None = (0.0, 0.0, 0.0),
        generator: torch.Generator | None = None,
        keep_pyramid: bool = False,
        max_keypoints: int | None = None,
    ) -> PinNetOutput:
        """One scan (N, 3) float tensor in the sensor frame -> :class:`PinNetOutput`.

        ``viewpoint`` orients the keypoint normals (the sensor; None for n_z >= 0);
        ``generator`` drives the random dilation while training; ``max_keypoints`` keeps only
        that many of the most salient keypoints for the transformer (``describe`` passes
        ``cfg.max_keypoints``; training keeps all).
        """
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
        if len(points) == 0:
            raise ValueError("PinNet needs at least one point")
        cfg = self.cfg
        points = points.float()
        timings: dict[str, float] = {}
        clock = time.perf_counter
        t0 = clock()
        pyr = self.build_pyramid(points)
        t1 = clock()
        timings["pyramid"] = (t1 - t0) * 1e3
        bb = self.backbone(pyr)
        t2 = clock()
        timings["backbone"] = (t2 - t1) * 1e3
        weights = groups = None
        if self.detector is not None:
            kp = self.detector(
                bb.sparse_points, bb.sparse_features, bb.dense_points, bb.dense_features,
                pyr.trees[cfg.dense_level], generator=generator,
            )
            keypoints, features, weights, groups = kp.keypoints, kp.features, kp.weights, kp.group
        else:  # ablation "w/o keypoint detection": the voxel points P-hat and F-hat directly
            keypoints, features = bb.sparse_points, bb.sparse_features
        sigmas = self.saliency(features)
        sparse_points, sparse_features = bb.sparse_points, bb.sparse_features
        if max_keypoints is not None and len(sigmas) > max_keypoints:
            keep = most_salient(sigmas, max_keypoints)   # the sparse points too: one row per keypoint
            keypoints, features, sigmas = keypoints[keep], features[keep], sigmas[keep]
            sparse_points, sparse_features = sparse_points[keep], sparse_features[keep]
            if weights is not None and groups is not None:
                weights, groups = weights[keep], groups[keep]
        t3 = clock()
        timings["keypoints"] = (t3 - t2) * 1e3
        shape = local_covariances(keypoints.detach(), pyr.trees[0], k=cfg.covariance_k, viewpoint=viewpoint)
        t4 = clock()
        timings["covariances"] = (t4 - t3) * 1e3
        geom = pair_geometry(keypoints, cfg, shape.covariances, shape.normals)
        plan = build_table_plan(geom, cfg)
        t5 = clock()
        timings["embedding_plan"] = (t5 - t4) * 1e3
        descriptors = self.transformer(features, plan)
        t6 = clock()
        timings["attention"] = (t6 - t5) * 1e3
        timings["transformer"] = (t6 - t4) * 1e3
        timings["total"] = (t6 - t0) * 1e3
        return PinNetOutput(
            keypoints=keypoints,
            descriptors=descriptors,
            scores=1.0 / sigmas,
            sigmas=sigmas,
            normals=shape.normals,
            covariances=shape.covariances,
            dense_points=bb.dense_points,
            dense_features=bb.dense_features,
            sparse_points=sparse_points,
            sparse_features=sparse_features,
            keypoint_features=features,
            keypoint_weights=weights,
            keypoint_groups=groups,
            dense_voxel=cfg.dense_voxel,
            sparse_voxel=cfg.sparse_voxel,
            timings_ms=timings,
            pyramid=pyr if keep_pyramid else None,
        )

    # ------------------------------------------------------------------------------------------
    def threads(self) -> int | None:
        """Torch threads used by :meth:`describe`: ``PINNET_THREADS`` or ``cfg.num_threads``."""
        env = os.environ.get("PINNET_THREADS", "").strip()
        return int(env) if env else self.cfg.num_threads

    def scene_scale(self, points: np.ndarray) -> float:
        """The factor ``describe`` divides this (N, 3|4) cloud by (``cfg.scene_scale``): with
        "auto", 1 for scenes of training size and less for smaller ones, the extent measured
        within ``cfg.scene_extent_crop`` of the sensor (60 m, as on the training scans, whatever
        the crop: ``scene_extent`` was fitted there; scene_scale.py)."""
        cfg = self.cfg
        if cfg.scene_scale == "off":
            return 1.0
        if cfg.scene_scale == "auto":
            return scene_scale_for(crop_scan(points, cfg.scene_extent_crop, cfg.min_range), cfg.first_voxel,
                                   cfg.scene_extent, cfg.min_scene_scale)
        return float(cfg.scene_scale)

    def preprocess(self, points: np.ndarray) -> tuple[Tensor, float]:
        """Crop and normalise the scale as configured: (N, 3|4) numpy -> ((M, 3) float32
        tensor in network units, the scene scale s it was divided by). A magnified small scene
        is cropped in network units, so it keeps the distances the network knows."""
        cfg = self.cfg
        kept = crop_scan(points, None, cfg.min_range)
        scale = self.scene_scale(kept)
        return torch.from_numpy(crop_scan(kept if scale == 1.0 else kept / np.float32(scale), cfg.crop_radius)), scale

    def describe_output(self, points: np.ndarray, *, threads: int | None = None) -> PinNetOutput:
        """``describe`` without the conversion to numpy (timings include ``preprocess``)."""
        # Only a training network is switched (and back): an eval-mode one is left untouched,
        # so calls in several threads at once cannot switch each other's mode mid-forward.
        was_training = self.training
        if was_training:
            self.eval()
        try:
            with _torch_threads(threads or self.threads()), torch.no_grad():
                t = time.perf_counter()
                xyz, scale = self.preprocess(points)
                pre = (time.perf_counter() - t) * 1e3
                if len(xyz) == 0:
                    raise ValueError("no points left to describe after cropping")
                out = self(xyz.to(self.device), max_keypoints=self.cfg.max_keypoints).in_metres(scale)
            out.timings_ms = {"preprocess": pre, **out.timings_ms, "total": pre + out.timings_ms["total"]}
            return out
        finally:
            if was_training:
                self.train()

    def describe(self, points: np.ndarray, *, threads: int | None = None) -> Description:
        """One scan (N, 3|4) numpy, sensor frame -> :class:`~pinnet.description.Description`.

        ``threads`` overrides :meth:`threads` for this call (e.g. 1 in each of several threads
        describing scans at once, pinnet.batch.ahead); the output does not depend on it."""
        return self.describe_output(points, threads=threads).to_description()

    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_config(cls, config: PinNetConfig | str | None = None, seed: int = 0) -> PinNet:
        """A freshly initialised network; the same seed gives the same weights. Leaves the
        global RNG untouched."""
        cfg = PinNetConfig.preset(config) if isinstance(config, str) else (config or PinNetConfig())
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return cls(cfg)

    def save(self, path: str | os.PathLike[str], **meta: object) -> Path:
        """Write a checkpoint: {"format", "version", "config", "state_dict", "meta"}."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu() for k, v in self.state_dict().items()}
        torch.save(
            {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "config": self.cfg.to_dict(),
             "state_dict": state, "meta": dict(meta)},
            path,
        )
        return path

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str] | None = None,
        config: PinNetConfig | None = None,
        device: str | torch.device = "cpu",
        env: bool = True,
    ) -> PinNet:
        """Load a checkpoint (default: ``PINNET_WEIGHTS`` or pinnet/weights/pinnet-cpu.pt).

        ``config`` replaces the stored one (e.g. another crop or thread count); its
        architecture must match the weights. Without it, the stored one with the
        ``PINNET_*`` environment overrides (``PinNetConfig.with_env``) unless ``env`` is
        False. Raises FileNotFoundError when there is no file.
        """
        if path is None:
            path = os.environ.get("PINNET_WEIGHTS") or DEFAULT_WEIGHTS
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"PinNet weights not found at {path}. No pretrained checkpoint ships with this "
                "release yet: train one (pair sets from pinnet.training.pairs, losses from "
                "pinnet.training.losses) and write it with PinNet.save(path) -- the default "
                f"location is {DEFAULT_WEIGHTS}, or set PINNET_WEIGHTS -- or use "
                "PinNet.from_config(PinNetConfig.preset('cpu'), seed=0) for an untrained network."
            )
        try:
            ckpt = torch.load(path, map_location=device, weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unpickling problem means "not a checkpoint"
            raise ValueError(f"{path}: not a PinNet checkpoint ({exc})") from None
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{path}: not a PinNet checkpoint")
        if ckpt.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"{path}: checkpoint version {ckpt.get('version')}, this code reads {CHECKPOINT_VERSION}")
        stored = PinNetConfig.from_dict(ckpt["config"])
        cfg = config or (stored.with_env() if env else stored)
        net = cls(cfg)
        try:
            net.load_state_dict(ckpt["state_dict"])
        except RuntimeError as exc:
            raise ValueError(f"{path}: weights do not fit the configuration ({exc})") from None
        return net.to(device).eval()
