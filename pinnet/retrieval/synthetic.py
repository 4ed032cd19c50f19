"""Synthetic clustered local descriptors with planted revisits, for tests and benchmarks.

There is no trained network yet, so retrieval and compression are measured on a generative
model with the properties that matter to them:

* a vocabulary of ``vocabulary`` "words" (recurring local structures: poles, wall corners,
  kerbs), used with Zipf frequencies, so global keys of unrelated places are correlated;
* a place is a set of landmarks, each a word plus a place-specific perturbation
  (``place_spread``): same-word landmarks of different places are near but not equal;
* a scan of a place observes ``overlap * keypoints`` of the place's shared landmarks, each
  with observation noise (``observation_noise``), plus scan-specific keypoints that no other
  scan sees (non-overlapping regions, dynamic objects);
* saliency scores are higher, on average, for the shared landmarks (``saliency_gap``), so
  capping by saliency keeps more of what matches;
* variance decays over the latent dimensions as ``(k + 1) ** -spectrum_decay`` and a fixed
  random rotation mixes them, like learned descriptors whose PCA spectrum decays (with
  decay 1, the top quarter of the dimensions hold ~77 % of the variance).

All randomness derives from ``(seed, place, view)``, so a scan is reproducible on its own.
Keypoints of a shared landmark sit at the same place in every view (identity pose), so a
correct correspondence is one that links the same landmark.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pinnet.description import Description

__all__ = ["SyntheticConfig", "SyntheticWorld", "small_config"]


@dataclass(frozen=True)
class SyntheticConfig:
    dim: int = 256
    keypoints: int = 512
    vocabulary: int = 512
    zipf: float = 1.0
    spectrum_decay: float = 1.0
    place_spread: float = 0.6       # landmark offset from its word, relative to word norm
    observation_noise: float = 0.45  # per-view noise, relative to landmark norm
    overlap: float = 0.5            # fraction of a scan's keypoints shared with other views
    saliency_gap: float = 0.15      # mean score advantage of shared landmarks (scores ~ U + gap)
    extent_m: float = 40.0
    seed: int = 0


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


class SyntheticWorld:
    """Generates scans of numbered places; ``scan(p, v)`` is view ``v`` of place ``p``."""

    def __init__(self, config: SyntheticConfig | None = None) -> None:
        self.config = cfg = config or SyntheticConfig()
        rng = np.random.default_rng([cfg.seed, 0x5EED])
        k = np.arange(cfg.dim)
        self._sd = ((k + 1.0) ** (-cfg.spectrum_decay / 2)).astype(np.float32)
        self._sd /= np.sqrt((self._sd**2).sum())          # a shaped draw has unit expected norm
        q, _ = np.linalg.qr(rng.normal(size=(cfg.dim, cfg.dim)))
        self._rotation = q.astype(np.float32)             # latent -> descriptor space
        self.words = _unit(self._shaped(rng, cfg.vocabulary))  # latent space
        p = 1.0 / (np.arange(1, cfg.vocabulary + 1) ** cfg.zipf)
        self._word_p = p / p.sum()

    @property
    def shared_per_scan(self) -> int:
        return int(round(self.config.overlap * self.config.keypoints))

    def _shaped(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.normal(size=(n, self.config.dim)).astype(np.float32) * self._sd

    def _landmarks(self, rng: np.random.Generator, n: int) -> np.ndarray:
        w = rng.choice(self.config.vocabulary, size=n, p=self._word_p)
        return _unit(self.words[w] + self.config.place_spread * self._shaped(rng, n))

    def place_landmarks(self, place: int) -> tuple[np.ndarray, np.ndarray]:
        """The shared landmarks of a place: latent descriptors (L, D), positions (L, 3)."""
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, 1, place])
        n = self.shared_per_scan
        pos = rng.uniform(-cfg.extent_m, cfg.extent_m, size=(n, 3)).astype(np.float32)
        pos[:, 2] *= 0.1
        return self._landmarks(rng, n), pos

    def scan(self, place: int, view: int) -> Description:
        """One scan: shared landmarks first (observed with noise), then scan-specific ones."""
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, 2, place, view])
        lm, lm_pos = self.place_landmarks(place)
        n_sh, n_own = len(lm), cfg.keypoints - len(lm)
        shared = _unit(lm + cfg.observation_noise * self._shaped(rng, n_sh))
        own = self._landmarks(rng, n_own)
        desc = _unit(np.concatenate([shared, own]) @ self._rotation.T)
        pos = np.concatenate([
            lm_pos + rng.normal(scale=0.05, size=lm_pos.shape).astype(np.float32),
            rng.uniform(-cfg.extent_m, cfg.extent_m, size=(n_own, 3)).astype(np.float32) * [1, 1, 0.1],
        ]).astype(np.float32)
        scores = rng.uniform(size=cfg.keypoints).astype(np.float32)
        scores[:n_sh] += cfg.saliency_gap
        return Description(pos, desc, scores)

    def random_landmarks(self, n: int, seed: int = 0) -> np.ndarray:
        """n keypoint descriptors (n, D) of unrelated places, distributed like the rows of a
        scan: a fraction ``overlap`` observed with noise, the rest as generated (word + place
        spread, Zipf words). The building blocks of cheap distractor keyframes."""
        rng = np.random.default_rng([self.config.seed, 3, seed])
        x = self._landmarks(rng, n)
        noisy = rng.uniform(size=n) < self.config.overlap
        x[noisy] = _unit(x[noisy] + self.config.observation_noise * self._shaped(rng, int(noisy.sum())))
        return _unit(x @ self._rotation.T)

    def is_shared(self, index: np.ndarray) -> np.ndarray:
        """Whether keypoint rows of an (uncapped) scan are shared landmarks."""
        return np.asarray(index) < self.shared_per_scan


def small_config(seed: int = 0) -> SyntheticConfig:
    """A small, easy world for fast tests: 64-d, 64 keypoints, revisits clearly separable
    (whitened keys put the revisit first among 1000 places; 32-d keys only ~60 % of the time)."""
    return SyntheticConfig(dim=64, keypoints=64, vocabulary=64, place_spread=0.8, observation_noise=0.15,
                           overlap=0.7, saliency_gap=0.3, seed=seed)
