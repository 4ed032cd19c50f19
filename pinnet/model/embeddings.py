"""Geometric pair embeddings of the plane-based transformer (paper Sec. III-C, GeoTransformer).

Four scalars per keypoint pair (i, j), each turned into a sinusoidal embedding and projected:

    E  Euclidean distance        |p_i - p_j|                         beta = 1/4.8 per m
    M  Mahalanobis distance      sqrt(dp^T (S_i + S_j)^-1 dp), clamp  beta_d = 1/4.8
                                 (the paper: no square root; see below)
    N  surface-normal angle      arccos |n_i . n_j|  (degrees)        beta_n = 1/15 per deg
    A  triplet angle             angle at p_i between p_x - p_i and   1/15 per deg
                                 p_j - p_i, x the 3 nearest keypoints of i (GeoTransformer)

    eps_ij = eps^M W^M + eps^E W^E + eps^N W^N + mean_x eps^A_ijx W^A   (paper: eq. after (1))
    eps_{2k} = sin(beta s / c_k), eps_{2k+1} = cos(beta s / c_k), c_k = 1e4^(2k / d)   (eq. 1)

Never materialised as an (n, n, d) tensor (APIS.md section 10): the score term of a head,
q_i . (eps_ij W^R)_h, is for each term a smooth function of its scalar s_ij alone. So per head
and query i we tabulate g_t(s) = q_i . (sinusoid_t(s) W^t W^R)_h on a uniform grid of M points
over [0, s_max] and interpolate linearly. The grid-side product sinusoid(grid) W^t is weights-
only; the (n, M) table costs one matmul per layer; the look-up plan, a sparse (n^2, n M)
matrix with 2 weights per scalar (12 per pair with all terms), is built once per scan and
shared by all layers and heads.
Grid size: one cell spans ``table_step`` = 0.1 rad of the fastest sinusoid (c_0 = 1), so the
linear-interpolation error of that component is <= 0.1^2 / 8 = 1.3e-3 and, averaged over the
d/2 geometrically spaced frequencies, ~1e-4 of the score term (APIS.md section 10: M = 256,
~1e-4). Sizes: distance 272, Mahalanobis 314, triplet angle 121, normal angle 61 (cpu preset).
:func:`literal_embedding` is the formula as written, for tests.

Choices (and deviations) recorded here:
- Triplet angle: mean over the k = 3 neighbours instead of GeoTransformer's max. The max sits
  after the projection and would force the n x n x k x d tensor; the mean commutes with the
  (linear) projection, so it is three table look-ups (APIS.md section 10).
- Surface angle: LiDAR normals have no intrinsic sign (pinnet.ops orients them to the sensor,
  which flips between the two sides of a thin structure and differs between scans), so we use
  arccos |n_i . n_j| in [0, 90] deg ("unsigned"); ``normal_angle="signed"`` keeps the paper's
  arccos(n_i . n_j) with the sensor-facing normals.
- Mahalanobis distance: by default the distance sqrt(dp^T (S_i + S_j)^-1 dp), not the
  paper's quadratic form (``mahalanobis_form="quadratic"`` restores it). Measured on a real
  HDL-64E scan (cpu preset, 351 keypoints, regularised covariances of pinnet.ops, condition
  <= 1e3): the quadratic form has pair quantiles p10 / p50 / p90 = 127 / 1231 / 5591, so with
  beta_d = 1/4.8 (GeoTransformer's per-metre beta) 92 % of the pairs would saturate any clamp
  a table can resolve; the square root has 11 / 35 / 75 against 14 / 39 / 76 m for the
  Euclidean distance, i.e. the scale beta_d = 1/4.8 was chosen for. Clamped to
  [0, mahalanobis_max = 150] (it is unbounded: thin planes make it huge).
- Euclidean distance clamped to [0, distance_max] (2 x crop radius + margin), so the table range
  is fixed and the tables can be cached with the weights at inference.
- No bias in W^t / W^R: a bias adds q_i . b, constant over j, which the softmax removes.
- The geometry is treated as constant (no gradient to the keypoint positions through the
  embedding, as in GeoTransformer, where the superpoints are fixed); keypoints are trained by
  the Chamfer and transformation losses.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .config import PinNetConfig

__all__ = [
    "GeometricEmbedding",
    "PairGeometry",
    "TablePlan",
    "build_table_plan",
    "literal_embedding",
    "mahalanobis_pairs",
    "pair_geometry",
    "sinusoidal",
    "table_lookup",
]


def sinusoidal(x: Tensor, dim: int, beta: float) -> Tensor:
    """(..., dim) with [2k] = sin(beta x / c_k), [2k+1] = cos(beta x / c_k), c_k = 1e4^(2k/dim)."""
    k = torch.arange(dim // 2, dtype=torch.float64, device=x.device)
    freq = (beta / torch.pow(1e4, 2.0 * k / dim)).to(x.dtype)
    arg = x.unsqueeze(-1) * freq
    return torch.stack([torch.sin(arg), torch.cos(arg)], dim=-1).flatten(-2)


# ----------------------------------------------------------------------------------------------
@dataclass
class PairGeometry:
    """The pair scalars of n keypoints (float32; angles in degrees)."""

    distance: Tensor               # (n, n) metres, clamped to distance_max
    triplet_angle: Tensor          # (a, n, n) degrees, [x, i, j]; a = min(angle_k, n - 1)
    mahalanobis: Tensor | None     # (n, n) clamped; None without plane embeddings
    normal_angle: Tensor | None    # (n, n) degrees


def mahalanobis_pairs(points: Tensor, covariances: Tensor) -> Tensor:
    """(n, n) dp^T (S_i + S_j)^-1 dp via the closed-form 3x3 adjugate (no n^2 solves).

    float32 suffices: the covariances are regularised to condition <= 1e3, so the adjugate
    loses at most ~1e3 x 6e-8 relative precision.
    """
    n = len(points)
    c = covariances.float()
    p = points.float()

    def pairsum(u: int, v: int) -> Tensor:  # (S_i + S_j)[u, v] as a contiguous (n, n) array
        x = c[:, u, v]
        return x.view(n, 1) + x.view(1, n)

    a, b, cc, d, e, f = (pairsum(u, v) for u, v in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
    A00, A01, A02 = d * f - e * e, cc * e - b * f, b * e - cc * d
    A11, A12, A22 = a * f - cc * cc, b * cc - a * e, a * d - b * b
    det = a * A00 + b * A01 + cc * A02
    x, y, z = ((p[:, k].view(1, n) - p[:, k].view(n, 1)) for k in range(3))
    quad = A00 * x * x + A11 * y * y + A22 * z * z + 2.0 * (A01 * x * y + A02 * x * z + A12 * y * z)
    return (quad / det.clamp_min(1e-30)).clamp_min_(0.0).to(points.dtype)


def pair_geometry(
    points: Tensor,
    cfg: PinNetConfig,
    covariances: Tensor | None = None,
    normals: Tensor | None = None,
) -> PairGeometry:
    """All pair scalars of ``points`` (n, 3); covariances (n, 3, 3) / normals (n, 3) are needed
    when ``cfg.plane_embeddings``."""
    with torch.no_grad():
        # float64 and centred: the Gram-trick distances and r.(p_j - p_i) below cancel
        # digits (float32 gave 0.2 deg triplet-angle and ~2 cm distance errors at 60 m).
        p = points.detach().double()
        p = p - p.mean(dim=0)
        n = len(p)
        sq = p.square().sum(-1)
        # |p_j - p_i|^2 by the Gram trick (one small matmul), exact on the diagonal.
        d2 = (sq.view(n, 1) + sq.view(1, n) - 2.0 * p @ p.T).clamp_min_(0.0)
        d2.fill_diagonal_(0.0)
        dist = d2.sqrt()
        a = min(cfg.angle_k, max(n - 1, 0))
        if a > 0:
            # GeoTransformer: the angle at anchor i between r = p_x - p_i, x in kNN(i), and
            # v = p_j - p_i: atan2(|r x v|, r.v) with |r x v| = sqrt(|r|^2 |v|^2 - (r.v)^2).
            # Laid out (x, i, j) so every array is contiguous (strided elementwise ops were 10x slower).
            knn = d2.topk(a + 1, dim=1, largest=False).indices[:, 1:]  # drop i itself
            r = (p.index_select(0, knn.T.reshape(-1)).view(a, n, 3) - p).contiguous()  # (a, n, 3)
            rv = torch.matmul(r, p.T).sub_((r * p).sum(-1, keepdim=True))  # (a, n, n)
            rv.diagonal(dim1=1, dim2=2).zero_()  # j = i: v = 0, angle atan2(0, 0) = 0 exactly
            rr = r.square().sum(-1, keepdim=True)  # (a, n, 1)
            sin = (rr * d2).sub_(rv.square()).clamp_min_(0.0).sqrt_()
            triplet = torch.atan2(sin, rv).rad2deg_().float()
        else:
            triplet = points.new_zeros((0, n, n))
        maha = nrm = None
        if cfg.plane_embeddings:
            if covariances is None or normals is None:
                raise ValueError("plane embeddings need keypoint covariances and normals")
            maha = mahalanobis_pairs(p.float(), covariances.detach())
            if cfg.mahalanobis_form == "sqrt":
                maha = maha.sqrt_()
            maha = maha.clamp_max_(cfg.mahalanobis_max)
            nn_ = normals.detach().float()
            cos_n = nn_ @ nn_.T
            if cfg.normal_angle == "unsigned":
                cos_n = cos_n.abs_()
            nrm = torch.rad2deg(torch.arccos(cos_n.clamp_(-1.0, 1.0)))
        return PairGeometry(dist.clamp_max_(cfg.distance_max).float(), triplet, maha, nrm)


# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TermSpec:
    name: str          # "distance", "angle", "mahalanobis", "normal"
    beta: float
    max_value: float
    size: int          # grid points


def _grid_size(beta: float, max_value: float, step: float) -> int:
    """Grid points so that one cell spans ``step`` radians of the fastest sinusoid (c_0 = 1)."""
    return max(2, math.ceil(beta * max_value / step) + 1)


def term_specs(cfg: PinNetConfig) -> list[TermSpec]:
    values = [("distance", cfg.beta_distance, cfg.distance_max), ("angle", cfg.beta_angle, 180.0)]
    if cfg.plane_embeddings:
        values += [
            ("mahalanobis", cfg.beta_mahalanobis, cfg.mahalanobis_max),
            ("normal", cfg.beta_normal, 90.0 if cfg.normal_angle == "unsigned" else 180.0),
        ]
    return [TermSpec(name, beta, vmax, _grid_size(beta, vmax, cfg.table_step)) for name, beta, vmax in values]


def _term_scalars(geom: PairGeometry, name: str) -> tuple[list[Tensor], float]:
    """The (n, n) scalar arrays of one term and the weight of each (1/a for the triplet mean)."""
    if name == "distance":
        return [geom.distance], 1.0
    if name == "angle":
        a = geom.triplet_angle.shape[0]
        return list(geom.triplet_angle.unbind(0)), (1.0 / a if a else 0.0)
    value = geom.mahalanobis if name == "mahalanobis" else geom.normal_angle
    if value is None:
        raise ValueError(f"geometry has no {name} values")
    return [value], 1.0


@dataclass
class TablePlan:
    """Linear interpolation as a sparse (n^2, n M_total) operator with P non-zeros per row:
    term(i, j) = sum_p values[ij, p] * table[i, columns[ij, p]], the tables of all terms side
    by side (M_total columns per query row i)."""

    matrix: Tensor     # sparse CSR (n^2, n * total)
    columns: Tensor    # (n^2 * P,) int32, row-major (the CSR column indices)
    values: Tensor     # (n^2 * P,) float32 interpolation weights (x 1/3 for the triplet mean)
    nnz_per_row: int
    n: int
    total: int         # M_total = sum of the grid sizes


def build_table_plan(geom: PairGeometry, cfg: PinNetConfig) -> TablePlan:
    """The look-up operator of one scan; built once, shared by all layers and heads.

    All scalars are handled at once in a (n^2, r) pair-major layout (r = 6 with all terms), so
    the CSR rows come out grouped without a transposed copy of the index arrays (stacking
    int64 index rows cost 4-11 ms).
    """
    n = geom.distance.shape[0]
    specs = term_specs(cfg)
    total = sum(s.size for s in specs)
    arrays, limits, scales, offsets, weights = [], [], [], [], []
    offset = 0
    for spec in specs:
        scalars, weight = _term_scalars(geom, spec.name)
        for value in scalars:
            arrays.append(value.reshape(-1))
            limits.append(spec.max_value)
            scales.append((spec.size - 1) / spec.max_value)
            offsets.append(offset + 0.0)
            weights.append(weight)
        offset += spec.size
    dev = geom.distance.device

    def const(v: list[float]) -> Tensor:
        return torch.tensor(v, dtype=torch.float32, device=dev)

    if n * total >= 2**31 or n * n * 2 * len(arrays) >= 2**31:
        raise ValueError(f"{n} keypoints x {total} table cells exceed int32 CSR indices")
    u = torch.stack(arrays, dim=1).float()  # (n^2, r)
    u = torch.minimum(u.clamp_min_(0.0), const(limits)).mul_(const(scales))  # grid units
    size_m2 = torch.tensor([int(round(sc * lim)) - 1 for sc, lim in zip(scales, limits)], dtype=torch.int32,
                           device=dev)  # size - 2 per scalar
    lo = torch.minimum(u.to(torch.int32), size_m2)  # truncation = floor (u >= 0)
    frac = u.sub_(lo)
    base = torch.arange(n, device=dev, dtype=torch.int32).mul_(total).unsqueeze(1)  # row i's tables
    lo.add_(torch.tensor([int(o) for o in offsets], dtype=torch.int32, device=dev))
    lo.view(n, -1).add_(base)  # (n, n r) view: a long inner dimension broadcasts fast
    # Row-grouped CSR entries [lo_1..lo_r, hi_1..hi_r] by concatenation; interleaving (lo, hi)
    # pairs through a broadcast over a trailing dim of 2 was 3x slower.
    col = torch.cat([lo, lo + 1], dim=1).view(-1)
    w = const(weights)
    val = torch.cat([(1.0 - frac).mul_(w), frac.mul_(w)], dim=1).view(-1)
    nnz = 2 * len(arrays)
    # int32 CSR indices: the SpMM ran 1.3 ms against 2.5 ms with int64 (n = 351, 1 thread).
    crow = torch.arange(0, n * n + 1, device=dev, dtype=torch.int32) * nnz
    with warnings.catch_warnings():  # "sparse CSR support is in beta": plain mm is all we use
        warnings.simplefilter("ignore")
        matrix = torch.sparse_csr_tensor(crow, col, val, size=(n * n, n * total))
    return TablePlan(matrix, col, val, nnz, n, total)


class _TableLookup(torch.autograd.Function):
    """CSR SpMM forward; the backward scatters with index_add (torch's own CSR mm backward
    transposes the sparse matrix on every call)."""

    @staticmethod
    def forward(ctx, tables: Tensor, plan: TablePlan) -> Tensor:  # type: ignore[override]
        ctx.plan = plan
        ctx.rows = tables.shape[0]
        return plan.matrix @ tables

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        plan: TablePlan = ctx.plan
        per_nnz = grad.repeat_interleave(plan.nnz_per_row, dim=0) * plan.values.unsqueeze(1)
        out = grad.new_zeros((ctx.rows, grad.shape[1])).index_add_(0, plan.columns, per_nnz)
        return out, None


def table_lookup(tables: Tensor, plan: TablePlan) -> Tensor:
    """(H, n, M_total) per-head tables -> (H, n, n) interpolated score terms (a strided view).

    Measured per layer (n = 351, M_total = 664, 4 heads, 12 look-ups per pair, 1 thread): CSR
    SpMM on the (n M, H) layout 2.7 ms + 0.5 ms for the transposed copy, against 4.1 ms for
    12 index_select + addcmul on the head-major layout and 47 ms for torch.gather.
    """
    h = tables.shape[0]
    flat = tables.permute(1, 2, 0).contiguous().view(plan.n * plan.total, h)
    if flat.requires_grad and torch.is_grad_enabled():
        out = _TableLookup.apply(flat, plan)
    else:
        out = plan.matrix @ flat
    return out.view(plan.n, plan.n, h).permute(2, 0, 1)


# ----------------------------------------------------------------------------------------------
class GeometricEmbedding(nn.Module):
    """The projections W^E, W^A (, W^M, W^N) and their grids; shared by all attention layers
    (GeoTransformer computes the embedding once and projects it per layer)."""

    def __init__(self, cfg: PinNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.specs = term_specs(cfg)
        d = cfg.model_dim
        self.proj = nn.ModuleDict({s.name: nn.Linear(d, d, bias=False) for s in self.specs})
        for spec in self.specs:
            grid = torch.linspace(0.0, spec.max_value, spec.size, dtype=torch.float64)
            self.register_buffer(f"grid_{spec.name}", sinusoidal(grid, d, spec.beta).float(), persistent=False)

    @property
    def table_total(self) -> int:
        return sum(s.size for s in self.specs)

    def grid_features(self) -> Tensor:
        """(M_total, d): sinusoid(grid_t) W^t stacked over the terms, in plan order."""
        return torch.cat([self.proj[s.name](getattr(self, f"grid_{s.name}")) for s in self.specs], dim=0)

    def literal(self, geom: PairGeometry) -> Tensor:
        """(n, n, d) eps_ij exactly as the paper writes it (tests / reference only)."""
        d = self.cfg.model_dim
        out: Tensor | float = 0.0
        for spec in self.specs:
            scalars, weight = _term_scalars(geom, spec.name)
            for value in scalars:
                emb = sinusoidal(value.clamp(0.0, spec.max_value), d, spec.beta)  # (n, n, d)
                out = out + self.proj[spec.name](emb) * weight
        return out  # type: ignore[return-value]


def literal_embedding(embedding: GeometricEmbedding, geom: PairGeometry) -> Tensor:
    return embedding.literal(geom)


def interpolation_error_bound(beta: float, max_value: float, size: int) -> float:
    """Worst-case absolute error of linear interpolation of sin(beta s) on the grid: h^2 w^2 / 8."""
    h = max_value / (size - 1)
    return (h * beta) ** 2 / 8.0
