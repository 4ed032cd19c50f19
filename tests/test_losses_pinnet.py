"""PinNet training losses on a simulated scan pair: the patch-overlap ground truth, gradients to
every parameter, finite skipped terms without positives, a differentiable Kabsch fit and a short
training run that lowers the loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pinnet.model import PinNet, PinNetConfig
from pinnet.model.pinnet import crop_scan
from pinnet.training.losses import (
    LossConfig,
    circle_loss,
    patch_overlap,
    pinnet_loss,
    transform_points,
    weighted_kabsch,
)

CROP = 25.0


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def pair(town_drive, town_scan):
    """(source points, target points, T_target_source): two VLP-16 scans ~5 m apart."""
    i, j = 0, 25
    src, tgt = town_scan(i), town_scan(j)
    T = torch.from_numpy(np.linalg.inv(town_drive[j]) @ town_drive[i]).float()
    return torch.from_numpy(crop_scan(src, CROP)), torch.from_numpy(crop_scan(tgt, CROP)), T


@pytest.fixture(scope="module")
def cfg() -> PinNetConfig:
    return PinNetConfig.preset("tiny")


def _rigid(yaw: float, t) -> torch.Tensor:
    c, s = np.cos(yaw), np.sin(yaw)
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = torch.tensor(t)
    return T


def test_patch_overlap_is_one_for_identical_patches_and_zero_far_apart():
    g = torch.Generator().manual_seed(0)
    dense = torch.rand(3000, 3, generator=g) * torch.tensor([30.0, 30.0, 0.1])
    kp = dense[::100]
    same = patch_overlap(kp, dense, kp, dense, patch_radius=1.5, match_radius=0.3)
    assert same.shape == (len(kp), len(kp))
    torch.testing.assert_close(same.diagonal(), torch.ones(len(kp)))
    torch.testing.assert_close(same, same.T)
    assert (same >= 0).all() and (same <= 1 + 1e-6).all()
    moved = patch_overlap(kp + 100.0, dense + 100.0, kp + 100.0, dense + 100.0, patch_radius=1.5, match_radius=0.3)
    torch.testing.assert_close(moved, same)
    far = patch_overlap(kp, dense, kp + 100.0, dense + 100.0, patch_radius=1.5, match_radius=0.3)
    assert far.max() == 0.0
    above = patch_overlap(kp, dense, kp, dense + torch.tensor([0.0, 0.0, 5.0]), 1.5, 0.3)
    assert above.max() == 0.0  # keypoints in place, but their target patches moved away
    # Half of a patch matched in one direction, all of it in the other: overlap 0.75.
    a = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    b = torch.tensor([[0.0, 0.0, 0.0]])
    half = patch_overlap(a[:1], a, b, b, patch_radius=2.0, match_radius=0.1)
    torch.testing.assert_close(half, torch.tensor([[0.75]]))


def test_gradients_reach_every_parameter_through_the_total_loss(pair, cfg):
    src, tgt, T = pair
    net = PinNet.from_config(cfg, seed=0).train()
    gen = torch.Generator().manual_seed(1)
    terms = pinnet_loss(net(src, generator=gen), net(tgt, generator=gen), T, LossConfig())
    assert terms["num_positives"] > 0 and terms["circle_used"] == 1 and terms["chamfer_used"] == 1
    assert terms["transform_used"] == 1
    for key in ("circle", "transform", "chamfer", "total"):
        assert torch.isfinite(terms[key]), key
    terms["total"].backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None]
    zero = [n for n, p in net.named_parameters() if p.grad is not None and not p.grad.abs().max() > 0]
    bad = [n for n, p in net.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    assert not missing and not zero and not bad, (missing, zero, bad)


def test_losses_are_finite_and_skipped_terms_are_zero_without_positives(pair, cfg):
    src, tgt, T = pair
    net = PinNet.from_config(cfg, seed=0).train()
    far = _rigid(0.3, (500.0, -800.0, 0.0)) @ T  # the target pretends to be 1 km away
    terms = pinnet_loss(net(src), net(tgt), far)
    assert terms["num_positives"] == 0 and terms["num_overlap_keypoints"] == 0
    assert terms["circle_used"] == 0 and terms["chamfer_used"] == 0
    assert terms["circle"] == 0 and terms["chamfer"] == 0
    for value in terms.values():
        assert torch.isfinite(value).all()
    terms["total"].backward()
    for _, p in net.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all()


def test_weighted_kabsch_recovers_a_known_transform_and_ignores_zero_weights():
    g = torch.Generator().manual_seed(2)
    src = torch.randn(50, 3, generator=g) * 10
    T = _rigid(0.7, (1.0, -2.0, 0.5))
    tgt = transform_points(T, src)
    w = torch.rand(50, generator=g)
    tgt_noisy = tgt.clone()
    tgt_noisy[:10] += 30.0  # outliers with zero weight
    w[:10] = 0.0
    torch.testing.assert_close(weighted_kabsch(src, tgt_noisy, w), T, atol=1e-4, rtol=0)
    # Differentiable: a perturbed target pulls the fit towards it.
    src.requires_grad_(True)
    fit = weighted_kabsch(src, tgt, torch.ones(50))
    (fit[:3, 3] - torch.tensor([2.0, 0.0, 0.0])).square().sum().backward()
    assert src.grad is not None and torch.isfinite(src.grad).all() and src.grad.abs().max() > 0
    # Degenerate (all points equal): finite, no NaN gradients.
    same = torch.zeros(5, 3, requires_grad=True)
    out = weighted_kabsch(same, same + 1.0, torch.ones(5))
    out.sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(same.grad).all()


def test_circle_loss_is_lower_when_positive_descriptors_agree():
    g = torch.Generator().manual_seed(3)
    f = torch.nn.functional.normalize(torch.randn(30, 16, generator=g), dim=1)
    overlap = torch.eye(30) * 0.8
    matched = circle_loss(f, f, overlap, LossConfig())
    shuffled = circle_loss(f, f[torch.randperm(30, generator=g)], overlap, LossConfig())
    assert matched is not None and shuffled is not None and matched < shuffled
    assert circle_loss(f, f, torch.zeros(30, 30), LossConfig()) is None


def test_a_short_training_run_lowers_the_loss(pair, cfg):
    src, tgt, T = pair
    net = PinNet.from_config(cfg, seed=0)

    def evaluate() -> dict[str, float]:
        net.eval()
        with torch.no_grad():
            terms = pinnet_loss(net(src), net(tgt), T)
        net.train()
        return {k: float(v) for k, v in terms.items()}

    before = evaluate()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(12):
        terms = pinnet_loss(net(src, generator=gen), net(tgt, generator=gen), T)
        opt.zero_grad()
        terms["total"].backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
    after = evaluate()
    assert after["total"] < 0.5 * before["total"], (before, after)
    assert after["rotation_error_deg"] < before["rotation_error_deg"]
