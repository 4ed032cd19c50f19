"""Keyframe selection: the first frame always, then every `min_distance` of displacement or
`min_rotation_deg` of turn since the last keyframe (optionally also after `max_interval_s`)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agents.keyframes import KeyframeConfig, KeyframeSelector


def _pose(x: float = 0.0, y: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = [x, y, 0.0]
    return T


def test_first_frame_is_always_a_keyframe():
    selector = KeyframeSelector(KeyframeConfig(min_distance=100.0, min_rotation_deg=180.0))
    assert selector.is_keyframe(_pose(3.0, 4.0, 30.0), 12.0)
    assert not selector.is_keyframe(_pose(3.0, 4.0, 30.0), 12.1)


def test_a_keyframe_every_min_distance_along_a_straight_drive():
    selector = KeyframeSelector(KeyframeConfig(min_distance=1.5, min_rotation_deg=15.0))
    xs = np.arange(0.0, 10.01, 0.1)                       # 10 m at 0.1 m per frame
    chosen = [x for i, x in enumerate(xs) if selector.is_keyframe(_pose(x), 0.1 * i)]
    np.testing.assert_allclose(chosen, [0.0, 1.5, 3.0, 4.5, 6.0, 7.5, 9.0], atol=1e-9)


def test_turning_on_the_spot_makes_keyframes_by_rotation():
    selector = KeyframeSelector(KeyframeConfig(min_distance=1.5, min_rotation_deg=15.0))
    yaws = np.arange(0.0, 91.0, 5.0)
    chosen = [y for i, y in enumerate(yaws) if selector.is_keyframe(_pose(yaw_deg=y), float(i))]
    assert chosen == [0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0]


def test_odometry_jitter_while_standing_still_makes_no_keyframes():
    """Displacement, not path length: 200 frames of 5 cm noise add 10 m of path, 0 m of motion."""
    rng = np.random.default_rng(0)
    selector = KeyframeSelector(KeyframeConfig(min_distance=1.5, min_rotation_deg=15.0))
    made = sum(selector.is_keyframe(_pose(*rng.normal(0, 0.05, 2), rng.normal(0, 1.0)), 0.1 * i) for i in range(200))
    assert made == 1


def test_max_interval_adds_keyframes_for_a_parked_robot():
    selector = KeyframeSelector(KeyframeConfig(max_interval_s=5.0))
    made = [t for t in np.arange(0.0, 20.0, 1.0) if selector.is_keyframe(_pose(), t)]
    assert made == [0.0, 5.0, 10.0, 15.0]


def test_a_resumed_selector_continues_from_the_last_keyframe():
    selector = KeyframeSelector(KeyframeConfig(min_distance=1.5), last_pose=_pose(10.0), last_stamp=3.0)
    assert not selector.is_keyframe(_pose(11.0), 3.1)
    assert selector.is_keyframe(_pose(11.5), 3.2)


def test_negative_thresholds_are_refused():
    with pytest.raises(ValueError, match=">= 0"):
        KeyframeSelector(KeyframeConfig(min_distance=-1.0))
