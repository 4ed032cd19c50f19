"""Every hyper-parameter of the PinNet network in one typed dataclass, and the named presets.

Presets (``PinNetConfig.preset(name)``):

``paper``  the paper's sizes (Sec. IV-A): 0.3 m input voxel, 4 levels (0.3 / 0.6 / 1.2 / 2.4 m,
           about 19.6k / 8.1k / 3.0k / 978 points on a 60 m-cropped HDL-64E scan, APIS.md
           section 10), KPConv-FPN channels as GeoTransformer's (64 -> 128/256/512/1024, dense
           features 256), k = 64 keypoint neighbours, 256-d descriptors, N_sa = 3,
           beta_d = 1/4.8, beta_n = 1/15 deg. About 0.7 s per scan on 2 CPU cores.
``cpu``    the default: sized so that ``describe`` of a real HDL-64E scan takes <= 150 ms on 2
           cores (bench/describe_speed.py: 86-103 ms median when the cores are not shared).
           First voxel 0.6 m (levels 0.6 / 1.2 / 2.4 / 4.8 m, ~8.1k / 3.0k / 978 / 351 points),
           channels 16 -> 32/64/128/256, K = 16-24 neighbours; keypoint module (k = 64) and
           transformer (256-d, 4 heads, 3 layers) as in the paper; at inference at most the 384
           most salient keypoints go through the transformer (``max_keypoints``; paper: all).
``tiny``   for tests: 0.8 m first voxel, 8 -> 16..64 channels, k = 12, a 2-layer 32-d transformer.

Environment overrides (read by :meth:`PinNetConfig.with_env`, never at import):
``PINNET_THREADS`` (torch threads used by ``describe``), ``PINNET_CROP`` (metres),
``PINNET_FIRST_VOXEL`` (metres), ``PINNET_SCENE_SCALE`` (``auto``, ``off`` or a factor),
``PINNET_MAX_KEYPOINTS`` (a count, or ``off`` for all).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["PinNetConfig", "PRESETS"]

NormalAngle = Literal["unsigned", "signed"]


@dataclass(frozen=True)
class PinNetConfig:
    # --- preprocessing (describe only; forward() takes an already cropped cloud) -------------
    crop_radius: float | None = 60.0     # m around the sensor; None keeps every point
    min_range: float = 0.0               # m, drop returns closer than this (ego vehicle)
    num_threads: int | None = 2          # torch threads inside describe(); None leaves torch's
    # Scene-scale normalisation (scene_scale.py; ours): "auto" magnifies scenes smaller than
    # the training worlds (extent < scene_extent m) by up to 1 / min_scene_scale; "off" or a
    # fixed factor s (the cloud is divided by s) instead.
    scene_scale: Literal["auto", "off"] | float = "auto"
    # m; chosen per weights by bench/scene_scale.py's rule and stored in the checkpoint: the
    # shipped weights (scale-augmented) carry 20.6, the training scans' median; 16.5 (their 5th
    # percentile) is what the un-augmented cpu-b weights were given, and what a checkpoint
    # without the field gets.
    scene_extent: float = 16.5
    scene_extent_crop: float = 60.0      # m, the extent is measured within this range, whatever crop_radius is
    min_scene_scale: float = 0.25

    # --- KPConv-FPN backbone (Sec. III-B, KPConv, GeoTransformer) ------------------------------
    first_voxel: float = 0.6             # m, level-0 voxel; doubled per level
    num_levels: int = 4                  # pyramid levels; the last one gives P-hat
    radius_factor: float = 2.5           # conv radius in voxels (KPConv / GeoTransformer 3DMatch)
    sigma_factor: float = 2.0            # kernel-point influence extent in voxels (GeoTransformer)
    kernel_shell: float = 0.66           # kernel shell radius / conv radius (KPConv's 0.66 ratio)
    max_neighbors: tuple[int, ...] = (16, 20, 24, 24)  # K per level (APIS.md 10: 16-24 suffice)
    init_dim: int = 16                   # width of the first KPConv (input feature is a constant 1)
    level_dims: tuple[int, ...] = (32, 64, 128, 256)   # encoder output width per level
    blocks_per_level: int = 2            # residual blocks after the strided one (GeoTransformer)
    dense_level: int = 1                 # decoder output level ("first downsampled layer")
    dense_dim: int = 64                  # d-tilde, width of the dense features F-tilde
    norm_groups: int = 8                 # GroupNorm groups (GeoTransformer uses 32)
    leaky_slope: float = 0.1             # LeakyReLU slope (KPConv / GeoTransformer)

    # --- consistent keypoint detection (Sec. III-B, RSKDD-Net) -----------------------------
    keypoint_detection: bool = True      # ablation (Table III): False uses P-hat / F-hat directly
    keypoint_k: int = 64                 # k dense neighbours per sparse point (paper: 64)
    random_dilation: bool = True         # training: 2k nearest, then k at random (RSKDD-Net)
    keypoint_hidden: tuple[int, ...] = (32, 32)  # shared MLP on the (d-tilde + 4) group features
    keypoint_dim: int = 256              # width of the keypoint feature f-bar
    # Inference only: keep the max_keypoints most salient keypoints before the transformer
    # (None keeps all). Its attention is quadratic in them, and a keyframe keeps no more anyway
    # (the wire codec's saliency cap, 384): 0.79-0.93x the describe time of dense campus scans
    # (bench/keypoint_cap.py), the same verdicts on validation worlds (docs/BENCHMARKS.md,
    # "A keypoint cap before the transformer"). Training always sees every keypoint.
    max_keypoints: int | None = 384

    # --- plane-based geometric transformer (Sec. III-C, GeoTransformer) ----------------------
    plane_embeddings: bool = True        # ablation (Table III): False keeps Euclidean + angular
    model_dim: int = 256                 # d-bar
    num_heads: int = 4
    num_layers: int = 3                  # N_sa
    ffn_factor: int = 2                  # feed-forward width / d-bar (GeoTransformer)
    descriptor_dim: int = 256
    dropout: float = 0.0
    covariance_k: int = 20               # nearest level-0 points per keypoint covariance (paper: 20)
    beta_distance: float = 1.0 / 4.8     # Euclidean distance, per metre (GeoTransformer KITTI)
    beta_mahalanobis: float = 1.0 / 4.8  # beta_d (paper Sec. IV-A)
    beta_normal: float = 1.0 / 15.0      # beta_n, per degree
    beta_angle: float = 1.0 / 15.0       # triplet angle, per degree (GeoTransformer KITTI)
    angle_k: int = 3                     # nearest keypoints of the triplet angle (GeoTransformer)
    normal_angle: NormalAngle = "unsigned"  # "unsigned": arccos|n_i.n_j| (LiDAR normal sign ambiguity)
    distance_max: float = 130.0          # m, Euclidean distance table range (2 x crop + margin)
    mahalanobis_form: Literal["sqrt", "quadratic"] = "sqrt"  # see embeddings.py (paper: quadratic)
    mahalanobis_max: float = 150.0       # clamp of the (unbounded) Mahalanobis distance
    table_step: float = 0.1              # rad of the fastest sinusoid per table cell (see embeddings.py)

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------------------------------
    def validate(self) -> None:
        if self.num_levels < 2:
            raise ValueError("num_levels must be >= 2 (dense and sparse level)")
        for name in ("max_neighbors", "level_dims"):
            if len(getattr(self, name)) != self.num_levels:
                raise ValueError(f"{name} needs {self.num_levels} entries, got {getattr(self, name)}")
        if not 0 <= self.dense_level < self.num_levels - 1:
            raise ValueError("dense_level must lie below the sparse (last) level")
        if self.model_dim % self.num_heads:
            raise ValueError("model_dim must be divisible by num_heads")
        for name in ("model_dim", "descriptor_dim", "keypoint_dim"):
            if getattr(self, name) % 2:
                raise ValueError(f"{name} must be even (sinusoidal pairs)")
        if self.first_voxel <= 0 or self.keypoint_k < 1 or self.covariance_k < 3:
            raise ValueError("first_voxel > 0, keypoint_k >= 1 and covariance_k >= 3 required")
        if self.mahalanobis_form not in ("sqrt", "quadratic"):
            raise ValueError(f"mahalanobis_form must be 'sqrt' or 'quadratic', got {self.mahalanobis_form!r}")
        if self.normal_angle not in ("unsigned", "signed"):
            raise ValueError(f"normal_angle must be 'unsigned' or 'signed', got {self.normal_angle!r}")
        if isinstance(self.scene_scale, str):
            if self.scene_scale not in ("auto", "off"):
                raise ValueError(f"scene_scale must be 'auto', 'off' or a factor > 0, got {self.scene_scale!r}")
        elif not self.scene_scale > 0:
            raise ValueError(f"scene_scale must be 'auto', 'off' or a factor > 0, got {self.scene_scale!r}")
        if not (self.scene_extent > 0 and self.scene_extent_crop > 0 and 0 < self.min_scene_scale <= 1.0):
            raise ValueError("scene_extent > 0, scene_extent_crop > 0 and 0 < min_scene_scale <= 1 required")
        if not 0 < self.table_step <= 1.0:
            raise ValueError("table_step must be in (0, 1] rad")
        if self.max_keypoints is not None and self.max_keypoints < 1:
            raise ValueError(f"max_keypoints must be None or >= 1, got {self.max_keypoints}")
        for c in (*self.level_dims, self.init_dim, self.dense_dim):
            if c % self.norm_groups:
                raise ValueError(f"channel width {c} is not a multiple of norm_groups={self.norm_groups}")
        for c in self.level_dims:
            if (c // 4) % self.norm_groups:
                raise ValueError(f"bottleneck width {c // 4} is not a multiple of norm_groups")

    # ------------------------------------------------------------------------------------------
    @property
    def voxel_sizes(self) -> tuple[float, ...]:
        return tuple(self.first_voxel * 2.0**level for level in range(self.num_levels))

    @property
    def dense_voxel(self) -> float:
        return self.voxel_sizes[self.dense_level]

    @property
    def sparse_voxel(self) -> float:
        return self.voxel_sizes[-1]

    def replace(self, **changes: Any) -> PinNetConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PinNetConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown PinNetConfig fields: {sorted(unknown)}")
        fixed = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**fixed)

    @classmethod
    def preset(cls, name: str) -> PinNetConfig:
        try:
            return PRESETS[name]
        except KeyError:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None

    def with_env(self, environ: dict[str, str] | None = None) -> PinNetConfig:
        """Copy with ``PINNET_THREADS`` / ``PINNET_CROP`` / ``PINNET_FIRST_VOXEL`` /
        ``PINNET_SCENE_SCALE`` / ``PINNET_MAX_KEYPOINTS`` applied."""
        env = os.environ if environ is None else environ
        readers = {
            "PINNET_THREADS": ("num_threads", int),
            "PINNET_CROP": ("crop_radius", lambda v: None if v in ("none", "0", "off") else float(v)),
            "PINNET_FIRST_VOXEL": ("first_voxel", float),
            "PINNET_SCENE_SCALE": ("scene_scale", lambda v: v if v in ("auto", "off") else float(v)),
            "PINNET_MAX_KEYPOINTS": ("max_keypoints", lambda v: None if v in ("none", "0", "off") else int(v)),
        }
        changes: dict[str, Any] = {}
        for var, (name, read) in readers.items():
            text = env.get(var, "").strip().lower()
            if text:
                try:
                    changes[name] = read(text)
                except ValueError:
                    raise ValueError(f"{var}={text!r} is not a valid {name}") from None
        try:
            return self.replace(**changes) if changes else self
        except ValueError as exc:   # e.g. PINNET_SCENE_SCALE=0
            raise ValueError(f"{', '.join(v for v in readers if env.get(v))}: {exc}") from None


def _paper() -> PinNetConfig:
    return PinNetConfig(
        first_voxel=0.3,
        max_neighbors=(24, 24, 24, 24),
        init_dim=64,
        level_dims=(128, 256, 512, 1024),
        dense_dim=256,
        norm_groups=32,
        keypoint_k=64,
        keypoint_hidden=(128, 128),
        max_keypoints=None,   # the paper describes every keypoint
        num_threads=2,
    )


def _tiny() -> PinNetConfig:
    return PinNetConfig(
        crop_radius=40.0,
        first_voxel=0.8,
        max_neighbors=(12, 12, 12, 12),
        init_dim=8,
        level_dims=(16, 32, 32, 64),
        blocks_per_level=1,
        dense_dim=16,
        norm_groups=4,
        keypoint_k=12,
        keypoint_hidden=(16, 16),
        keypoint_dim=32,
        model_dim=32,
        num_heads=2,
        num_layers=2,
        descriptor_dim=32,
        distance_max=90.0,
        num_threads=None,
    )


PRESETS: dict[str, PinNetConfig] = {"cpu": PinNetConfig(), "paper": _paper(), "tiny": _tiny()}
