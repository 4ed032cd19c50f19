"""The shipped PinNet weights: small, loaded by default, and trained -- on a loop pair of a
simulated world never trained on, their descriptor correspondences are far more often right
than those of the untrained network."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.model import DEFAULT_WEIGHTS, PinNet
from pinnet.registration.matching import match_descriptors
from pinnet.registration.simulated import simulated_pairs


def _right_fraction(net: PinNet, pair) -> float:  # noqa: ANN001
    """Of the top-256 correspondences (eq. 3), the fraction within 1 m under the true pose."""
    a, b = net.describe(pair.source), net.describe(pair.target)
    m = match_descriptors(a.descriptors, b.descriptors, 256, "topk")
    moved = a.keypoints[m.source_idx] @ pair.T_gt[:3, :3].T + pair.T_gt[:3, 3]
    return float((np.linalg.norm(moved - b.keypoints[m.target_idx], axis=1) < 1.0).mean())


def test_the_weights_ship_under_20_mb_and_load_by_default(monkeypatch):
    monkeypatch.delenv("PINNET_WEIGHTS", raising=False)
    assert DEFAULT_WEIGHTS.is_file(), "pinnet/weights/pinnet-cpu.pt is part of the package"
    assert DEFAULT_WEIGHTS.stat().st_size < 20 * 2**20
    net = PinNet.load()
    assert not net.training and net.cfg == PinNet.load(DEFAULT_WEIGHTS).cfg


@pytest.mark.timeout(300)
def test_shipped_weights_match_far_better_than_an_untrained_network(monkeypatch, one_torch_thread):
    monkeypatch.delenv("PINNET_WEIGHTS", raising=False)
    # validation world 150 (never trained on), 64-beam loop pairs within 5 m
    pairs = [p for p in simulated_pairs(150, sensor="hdl64", style="town", true_pairs=3, false_pairs=0)
             if p.is_loop]
    trained, untrained = PinNet.load(), PinNet.from_config("cpu", seed=0).eval()
    ours = np.mean([_right_fraction(trained, p) for p in pairs])
    theirs = np.mean([_right_fraction(untrained, p) for p in pairs])
    assert ours > 0.2 and ours > 3 * theirs, (ours, theirs)
