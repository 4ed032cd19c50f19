"""What every describer returns for one scan, and the interface describers share.

The loop-closure engine, the descriptor database and the fleet service only ever see a
`Description`, so PinNet, FPFH and any later describer are interchangeable behind it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Description:
    keypoints: np.ndarray                 # (K, 3) float32, in the scan's frame
    descriptors: np.ndarray               # (K, D) float32, L2-normalised rows
    scores: np.ndarray                    # (K,) float32 saliency, higher = more distinctive
    normals: np.ndarray | None = None     # (K, 3) float32
    covariances: np.ndarray | None = None # (K, 3, 3) float32, of the neighbourhood of each keypoint

    def __post_init__(self) -> None:
        k = len(self.keypoints)
        if self.keypoints.shape != (k, 3) or self.descriptors.ndim != 2 or len(self.descriptors) != k \
                or self.scores.shape != (k,):
            raise ValueError(f"inconsistent description: keypoints {self.keypoints.shape}, "
                             f"descriptors {self.descriptors.shape}, scores {self.scores.shape}")

    def __len__(self) -> int:
        return len(self.keypoints)

    def top(self, k: int) -> "Description":
        """The k most salient keypoints (all of them when there are fewer)."""
        if len(self) <= k:
            return self
        idx = np.sort(np.argsort(-self.scores, kind="stable")[:k])
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        return Description(self.keypoints[idx], self.descriptors[idx], self.scores[idx], pick(self.normals),
                           pick(self.covariances))


class Describer(Protocol):
    """Turns one scan (N, 3|4) into a Description; deterministic, no gradient."""

    name: str

    def describe(self, points: np.ndarray) -> Description: ...
