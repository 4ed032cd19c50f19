"""The table-based geometric attention equals the literal formula of the paper (eps_ij built
as an n x n x d tensor, then projected) on small n, in values and in gradients; the pair
scalars follow their definitions."""

from __future__ import annotations

import math

import pytest
import torch

from pinnet.model import PinNet, PinNetConfig
from pinnet.model.embeddings import (
    build_table_plan,
    mahalanobis_pairs,
    pair_geometry,
    sinusoidal,
    table_lookup,
    term_specs,
)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _keypoints(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(n, 3, generator=g) * torch.tensor([15.0, 15.0, 2.0])
    a = torch.randn(n, 3, 3, generator=g) * 0.4
    cov = a @ a.transpose(1, 2) + 0.01 * torch.eye(3)
    normals = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
    return points, cov, normals


CONFIGS = {
    "paper-embedding": PinNetConfig.preset("tiny"),
    "no-plane": PinNetConfig.preset("tiny").replace(plane_embeddings=False),
    "signed-quadratic": PinNetConfig.preset("tiny").replace(normal_angle="signed", mahalanobis_form="quadratic"),
    "cpu-widths": PinNetConfig.preset("cpu"),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_table_scores_equal_the_literal_embedding_formula(name):
    cfg = CONFIGS[name]
    net = PinNet.from_config(cfg, seed=3).eval()
    tr = net.transformer
    n = 40
    points, cov, normals = _keypoints(n)
    geom = pair_geometry(points, cfg, cov, normals)
    plan = build_table_plan(geom, cfg)
    feats = torch.randn(n, tr.in_proj.in_features)
    with torch.no_grad():
        x = tr.in_proj(feats)
        layer = tr.layers[0]
        q = layer.queries(x)
        tabled = layer.embedding_scores(q, tr._grid_keys()[0], plan)
        eps = tr.embedding.literal(geom)  # (n, n, d): the paper's eps_ij
        assert eps.shape == (n, n, cfg.model_dim)
        r = layer.r_proj(eps).view(n, n, layer.heads, layer.head_dim)
        literal = torch.einsum("hic,ijhc->hij", q, r)
        rel = (tabled - literal).abs().max() / literal.abs().max()
        assert rel < 1e-3, float(rel)  # measured ~1.5e-4 (APIS.md section 10: ~1e-4)
        a = tr(feats, plan)
        b = tr.forward_literal(feats, geom)
    torch.testing.assert_close(a, b, atol=2e-5, rtol=0)
    torch.testing.assert_close(a.norm(dim=1), torch.ones(n))


def test_table_gradients_equal_the_literal_gradients():
    cfg = CONFIGS["paper-embedding"]
    net = PinNet.from_config(cfg, seed=4).train()
    tr = net.transformer
    n = 24
    points, cov, normals = _keypoints(n, seed=1)
    geom = pair_geometry(points, cfg, cov, normals)
    plan = build_table_plan(geom, cfg)
    feats = torch.randn(n, tr.in_proj.in_features, requires_grad=True)
    target = torch.randn(n, cfg.descriptor_dim)
    grads = []
    for run in (lambda: tr(feats, plan), lambda: tr.forward_literal(feats, geom)):
        net.zero_grad()
        feats.grad = None
        (run() * target).sum().backward()
        grads.append({"feats": feats.grad.clone(), **{k: p.grad.clone() for k, p in tr.named_parameters()}})
    table, literal = grads
    for key in literal:
        err = (table[key] - literal[key]).abs().max()
        assert err <= 5e-3 * literal[key].abs().max() + 1e-6, key


def test_sinusoidal_embedding_follows_equation_1():
    d, beta = 8, 1 / 4.8
    x = torch.tensor([0.0, 3.0, 50.0])
    emb = sinusoidal(x, d, beta)
    for k in range(d // 2):
        c = 1e4 ** (2 * k / d)
        torch.testing.assert_close(emb[:, 2 * k], torch.sin(beta * x / c))
        torch.testing.assert_close(emb[:, 2 * k + 1], torch.cos(beta * x / c))


def test_pair_scalars_follow_their_definitions():
    cfg = PinNetConfig.preset("tiny").replace(normal_angle="signed")
    n = 12
    points, cov, normals = _keypoints(n, seed=2)
    geom = pair_geometry(points, cfg, cov, normals)
    p64, c64 = points.double(), cov.double()
    for i in range(n):
        for j in range(n):
            dp = p64[i] - p64[j]
            quad = dp @ torch.linalg.solve(c64[i] + c64[j], dp)
            assert math.isclose(float(geom.mahalanobis[i, j]), min(float(quad.sqrt()), cfg.mahalanobis_max),
                                rel_tol=1e-3, abs_tol=1e-4)
            assert math.isclose(float(geom.distance[i, j]), float(dp.norm()), rel_tol=1e-4, abs_tol=1e-3)
            cos = float(normals[i] @ normals[j])
            assert math.isclose(float(geom.normal_angle[i, j]), math.degrees(math.acos(max(-1, min(1, cos)))),
                                abs_tol=0.05)
    # Triplet angle (GeoTransformer): at anchor i, between p_x - p_i (x: its 3 nearest) and p_j - p_i.
    d = torch.cdist(p64, p64)
    knn = d.topk(4, largest=False).indices[:, 1:]
    for i in range(n):
        for x_rank, x in enumerate(knn[i]):
            r = p64[x] - p64[i]
            for j in range(n):
                v = p64[j] - p64[i]
                angle = math.degrees(math.atan2(float(torch.linalg.cross(r, v).norm()), float(r @ v)))
                assert abs(float(geom.triplet_angle[x_rank, i, j]) - angle) < 0.05
    unsigned = pair_geometry(points, cfg.replace(normal_angle="unsigned"), cov, normals)
    assert float(unsigned.normal_angle.max()) <= 90.0 + 1e-4
    flipped = pair_geometry(points, cfg.replace(normal_angle="unsigned"), cov, -normals * torch.tensor(
        [[1.0], [-1.0]]).repeat(n // 2, 1))
    torch.testing.assert_close(flipped.normal_angle, unsigned.normal_angle)  # sign-ambiguity proof


def test_mahalanobis_is_clamped_and_quadratic_form_available():
    cfg = PinNetConfig.preset("tiny").replace(mahalanobis_form="quadratic", mahalanobis_max=50.0)
    points, cov, normals = _keypoints(30, seed=5)
    geom = pair_geometry(points, cfg, cov, normals)
    raw = mahalanobis_pairs(points, cov)
    torch.testing.assert_close(geom.mahalanobis, raw.clamp_max(50.0))
    assert float(geom.mahalanobis.max()) == 50.0 and float(raw.max()) > 50.0


def test_table_grids_resolve_the_fastest_sinusoid():
    cfg = PinNetConfig()
    for spec in term_specs(cfg):
        step = spec.beta * spec.max_value / (spec.size - 1)
        assert step <= cfg.table_step + 1e-9, spec
    plan = build_table_plan(pair_geometry(*_keypoints(10)[:1], cfg, *_keypoints(10)[1:]), cfg)
    assert plan.nnz_per_row == 12  # 2 per scalar: distance, 3 triplet angles, Mahalanobis, normal
    tables = torch.zeros(2, 10, plan.total)
    assert table_lookup(tables, plan).shape == (2, 10, 10)
