"""The paper's training augmentation (section IV-A): random yaw in +-180 deg, roll and pitch in
+-3 deg, translation up to +-2 / +-2 / +-1 m, 10 % of points dropped, N(0, 0.01) jitter.

Beyond the paper, optionally a scene-scale factor (``scale``, off by default): both scans of a
pair are shrunk or grown together, as if the same place were built smaller or larger, so the
network learns descriptors that survive the scene sizes real sensors meet (a courtyard is
not a street; bench/scene_scale.py). The factor is drawn log-uniformly."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class AugmentConfig:
    yaw_deg: float = 180.0
    roll_pitch_deg: float = 3.0
    translation: tuple[float, float, float] = (2.0, 2.0, 1.0)
    dropout: float = 0.1
    jitter_sigma: float = 0.01
    scale: tuple[float, float] = (1.0, 1.0)   # (min, max) common scene-scale factor; (1, 1) = off

    def __post_init__(self) -> None:
        lo, hi = self.scale
        if not 0 < lo <= hi:
            raise ValueError(f"scale augmentation needs 0 < min <= max, got {self.scale}")


def random_rigid(rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    ang = np.deg2rad([rng.uniform(-cfg.yaw_deg, cfg.yaw_deg), rng.uniform(-cfg.roll_pitch_deg, cfg.roll_pitch_deg),
                      rng.uniform(-cfg.roll_pitch_deg, cfg.roll_pitch_deg)])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", ang).as_matrix()
    T[:3, 3] = rng.uniform(-1.0, 1.0, 3) * np.asarray(cfg.translation)
    return T


def augment_scan(points: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> tuple[np.ndarray, np.ndarray]:
    """Returns the augmented points and the transform A applied (new = A @ old)."""
    A = random_rigid(rng, cfg)
    keep = rng.random(len(points)) >= cfg.dropout
    p = points[keep, :3] @ A[:3, :3].T + A[:3, 3]
    p = p + rng.normal(0.0, cfg.jitter_sigma, p.shape)
    return p.astype(np.float32), A


@dataclass
class AugmentedPair:
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    source_viewpoint: np.ndarray   # where each sensor now sits: normals are oriented towards it
    target_viewpoint: np.ndarray


def augment_pair(src: np.ndarray, tgt: np.ndarray, T_tgt_src: np.ndarray, rng: np.random.Generator,
                 cfg: AugmentConfig) -> AugmentedPair:
    """Augment both scans independently; the ground truth becomes T' = A_t @ T @ inv(A_s).
    With scale augmentation both scans are first multiplied by one factor c (T's translation
    too); nothing is drawn for it when it is off, so older runs resume exactly."""
    lo, hi = cfg.scale
    if (lo, hi) != (1.0, 1.0):
        c = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        src, tgt = src[:, :3] * c, tgt[:, :3] * c
        T_tgt_src = T_tgt_src.copy()
        T_tgt_src[:3, 3] *= c
    s, A_s = augment_scan(src, rng, cfg)
    t, A_t = augment_scan(tgt, rng, cfg)
    return AugmentedPair(s, t, A_t @ T_tgt_src @ np.linalg.inv(A_s), A_s[:3, 3].copy(), A_t[:3, 3].copy())
