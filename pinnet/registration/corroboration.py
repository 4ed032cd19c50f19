"""Keypoints that corroborate a pose found without them (ours).

The correlative search (``correlative.py``) finds a pose from the scans' layout alone, so its
overlap is no evidence: it is what the search maximises, and in a town of like blocks a wrong
pose can put as many walls on walls, free space unbroken, as a right one. What such an alias
does not do is put the learned *keypoints* -- the salient points PinNet picks, corners, poles,
trunks -- of one scan onto those of the other: on the VLP-16 records of validation worlds
160-174 and of worlds 250-254 (``bench/describer_cascade.py --records``), of the correlative
poses the free-space rule would accept, the wrong ones of candidates that share almost no place
had 4-6 of a scan's 384 PinNet keypoints within 1 m of one of the other's, the right ones 22-350
(``verification.CORRELATIVE_RULE``'s comment has the figures).

So :func:`keypoint_overlap` -- the fraction of the source's keypoints with a target keypoint
within ``radius`` after the pose -- lets verification accept a correlative pose the keypoints
corroborate. It uses only the keypoints' positions, not their descriptors: the pairs that reach
the search are those whose descriptors failed to match (at the right pose their s = 256
correspondences held 0-3 right ones).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .results import RegistrationResult

RADIUS = 1.0   # m: a source keypoint is corroborated by a target keypoint this near after T


def keypoint_overlap(source_keypoints: np.ndarray, target_keypoints: np.ndarray, T: np.ndarray,
                     radius: float = RADIUS) -> float:
    """The fraction of the (m, 3) source keypoints that land within ``radius`` of one of the
    (n, 3) target keypoints after ``T`` (target-from-source); NaN without source keypoints."""
    from scipy.spatial import cKDTree

    P = np.asarray(source_keypoints, np.float64).reshape(-1, 3)
    Q = np.asarray(target_keypoints, np.float64).reshape(-1, 3)
    if len(P) == 0:
        return float("nan")
    if len(Q) == 0:
        return 0.0
    d, _ = cKDTree(Q).query(P @ T[:3, :3].T + T[:3, 3], distance_upper_bound=radius)
    return float(np.isfinite(d).mean())


def corroborated(result: RegistrationResult, source_keypoints: np.ndarray,
                 target_keypoints: np.ndarray) -> RegistrationResult:
    """``result`` with its ``keypoint_overlap`` measured at its pose."""
    return replace(result, keypoint_overlap=keypoint_overlap(source_keypoints, target_keypoints, result.T))
