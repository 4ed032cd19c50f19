"""Local covariances: plane normals, sensor-facing orientation, finite output when degenerate."""

from __future__ import annotations

import torch

from pinnet.ops import KDTree, local_covariances, shape_from_neighborhoods


def _plane(n: int, normal: torch.Tensor, offset: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """n points on the plane through ``offset`` with unit ``normal`` (two in-plane axes)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.linalg.cross(normal, torch.tensor([0.3, 0.5, 0.8]))
    a = a / a.norm()
    b = torch.linalg.cross(normal, a)
    uv = torch.rand(n, 2, generator=g) * 10.0 - 5.0
    return offset + uv[:, :1] * a + uv[:, 1:] * b


def test_normals_of_points_on_a_plane_equal_the_plane_normal() -> None:
    normal = torch.tensor([1.0, -2.0, 0.5])
    normal = normal / normal.norm()
    offset = torch.tensor([4.0, 6.0, -1.0])
    support = _plane(2000, normal, offset)
    queries = support[:100]
    shape = local_covariances(queries, support, k=20)
    # Oriented towards the sensor at the origin: n . (0 - p) >= 0.
    expected = normal if float(normal @ -offset) > 0 else -normal
    torch.testing.assert_close(shape.normals, expected.expand(100, 3), atol=1e-4, rtol=0)
    assert (shape.eigenvalues[:, 0] < 1e-8).all()
    # planarity = (l1 - l0) / l2 -> l1 / l2 when l0 = 0 (the in-plane anisotropy of the patch).
    ev = shape.eigenvalues
    torch.testing.assert_close(shape.planarity, ev[:, 1] / ev[:, 2], atol=1e-5, rtol=0)
    assert (shape.planarity > 0.1).all() and (shape.planarity <= 1.0 + 1e-6).all()
    assert shape.neighbors.shape == (100, 20)
    # Regularised covariance: smallest eigenvalue lifted to eps_rel * l_max + eps_abs.
    lam = torch.linalg.eigvalsh(shape.covariances.double())
    floor = 1e-3 * shape.eigenvalues[:, 2].double() + 1e-6
    torch.testing.assert_close(lam[:, 0], floor, rtol=1e-3, atol=1e-9)


def test_normals_face_the_given_viewpoint() -> None:
    support = _plane(500, torch.tensor([0.0, 0.0, 1.0]), torch.zeros(3))
    below = local_covariances(support[:10], support, viewpoint=(0.0, 0.0, -5.0))
    above = local_covariances(support[:10], KDTree(support), viewpoint=(0.0, 0.0, 5.0))
    assert (below.normals[:, 2] < -0.999).all() and (above.normals[:, 2] > 0.999).all()
    none = local_covariances(support[:10], support, viewpoint=None)
    assert (none.normals[:, 2] > 0.999).all()  # fallback convention n_z >= 0
    assert torch.equal(above.eigenvectors[:, :, 0], above.normals)


def test_matches_float64_reference_covariance() -> None:
    g = torch.Generator().manual_seed(3)
    support = torch.randn(400, 3, generator=g) * torch.tensor([3.0, 1.0, 0.2])
    queries = support[::40]
    shape = local_covariances(queries, support, k=20, eps_rel=0.0, eps_abs=0.0)
    d = torch.cdist(queries.double(), support.double())
    idx = d.topk(20, largest=False).indices
    hood = support.double()[idx]
    c = hood - hood.mean(1, keepdim=True)
    ref = c.transpose(1, 2) @ c / 20
    torch.testing.assert_close(shape.covariances.double(), ref, atol=1e-5, rtol=1e-4)


def test_degenerate_neighbourhoods_are_finite() -> None:
    same = torch.full((1, 20, 3), 2.0)  # 20 copies of one point
    two = torch.cat([torch.zeros(1, 10, 3), torch.ones(1, 10, 3)], dim=1)  # 2 distinct points
    line = (torch.linspace(0, 1, 20)[:, None] * torch.tensor([1.0, 2.0, 3.0]))[None]  # collinear
    hoods = torch.cat([same, two, line])
    centers = hoods[:, 0]
    shape = shape_from_neighborhoods(hoods, centers)
    for t in (shape.covariances, shape.eigenvalues, shape.eigenvectors, shape.normals,
              shape.planarity):
        assert torch.isfinite(t).all()
    torch.testing.assert_close(shape.normals.norm(dim=1), torch.ones(3))
    assert (torch.linalg.eigvalsh(shape.covariances.double()) > 0).all()  # invertible
    assert torch.equal(shape.planarity[0], torch.tensor(0.0))
    # The normal of a line is orthogonal to it.
    direction = torch.tensor([1.0, 2.0, 3.0]) / torch.tensor(14.0).sqrt()
    assert abs(float(shape.normals[2] @ direction)) < 1e-5
    # Support smaller than k: k is clamped, still finite.
    tiny = local_covariances(torch.zeros(2, 3), torch.tensor([[1.0, 0, 0], [0, 1.0, 0]]), k=20)
    assert tiny.neighbors.shape == (2, 2) and torch.isfinite(tiny.covariances).all()
