"""Correlative bird's-eye-view search: a registration that needs no descriptor correspondences
(ours; the idea is correlative scan matching, Olson, ICRA 2009, applied to the scans'
vertical structure seen from above).

Both prepared clouds' structure voxels (surfaces that are not horizontal: walls, trunks,
poles; ``PreparedCloud.structure``) are rasterised into occupancy images of ``cell`` metres.
For every yaw of a coarse grid the turned source image is cross-correlated with the
(slightly dilated) target image by FFT, which scores every horizontal translation at once;
the best peaks of well-separated yaws are searched again on a finer yaw grid, and each
becomes a coarse pose (yaw + translation, level) that GICP refines. Of the refinements,
``pipeline.better_of`` keeps one (a pose consistent with free space before one that
contradicts it, then the one leaving the most source structure on the target).

Why: on sparse 16-beam pairs far apart both describers' correspondences can all be wrong
(docs/BENCHMARKS.md, "Registration cascade"), while the scans' layout from above still agrees.
It assumes upright sensors (ground robots; roll and pitch are left to GICP), as the upright
hypothesis does, and a scene with vertical structure. It costs ~0.2-0.3 s per VLP-16 pair with
its yaws on two threads (``bench/correlative_search.py``; ~0.35 s on one), so the cascade tries
it last (``cascade.py``).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .gicp import PreparedCloud
from .matching import Matches
from .pipeline import CoarseAlignment, RegistrationConfig, better_of, refine
from .results import RegistrationResult
from .robust import RobustFit


@dataclass(frozen=True)
class CorrelativeConfig:
    cell: float = 0.5              # m, raster cell (the GICP voxel is 0.4 m)
    extent: float = 48.0           # m, half-width of the images: structure farther out is left out
    yaw_step: float = 5.0          # deg, coarse yaw grid over the full turn
    fine_step: float = 1.0         # deg, refined grid within +- one coarse step of a peak
    hypotheses: int = 3            # coarse peaks refined (and GICP'd), best first
    separation: float = 20.0       # deg, peaks closer in yaw than this count as one
    # 1-sigma of the coarse pose, for the chi^2 of the GICP correction: a cell in x / y, the
    # fine yaw step, and the tilt / height a level hypothesis ignores.
    sigma_xy: float = 0.5
    sigma_z: float = 0.5
    sigma_yaw_deg: float = 1.0
    sigma_tilt_deg: float = 3.0
    # threads sharing the yaws' FFTs: 2 took the search from 353 to 268 ms a VLP-16 pair on the
    # 2-core machine, the same poses bit for bit (docs/BENCHMARKS.md, "The search's yaws on two threads")
    workers: int = 2


def correlative_register(source_cloud: PreparedCloud, target_cloud: PreparedCloud,
                         config: RegistrationConfig = RegistrationConfig(),
                         search: CorrelativeConfig = CorrelativeConfig(), other_than: np.ndarray | None = None,
                         within: tuple[float, float] = (1.0, 5.0)) -> RegistrationResult:
    """Register a pair from its clouds alone (module docstring). The result counts no
    correspondences (``num_correspondences`` = 0, ``descriptor_distance`` NaN).

    ``other_than`` (a target-from-source pose): a peak within ``within`` (metres in the plane,
    degrees of yaw) of it is not refined, unless every peak is -- for a challenge, which only
    asks whether a *different* pose explains the scans better (``cascade.RivalConfig``), and GICP
    from a peak that close is expected back at the pose challenged, which cannot rival itself
    (expected, not guaranteed: the peak is judged before GICP; on 390 validation and 290
    held-out candidates no verdict changed, docs/BENCHMARKS.md). It saves
    the cheapest of the refinements (one starting at the answer): 0.94x the search's time
    (``bench/correlative_search.py``)."""
    from scipy import fft as scipy_fft

    src_xy, tgt_xy = _structure_xy(source_cloud), _structure_xy(target_cloud)
    grid = _Grid(search.cell, search.extent)
    target_f = scipy_fft.rfft2(grid.dilated(grid.raster(tgt_xy)), grid.padded)

    def best_shifts(yaws: np.ndarray) -> list[tuple[float, float, float, float]]:
        return list(pool.map(lambda yaw: _best_shift(src_xy, target_f, grid, yaw), yaws))

    # The yaws are independent and their FFTs release the GIL: ``workers`` threads share them
    # (threads per image, not one batched FFT: batches of padded images ran slower here)
    with ThreadPoolExecutor(max(1, search.workers)) as pool:
        coarse = best_shifts(np.radians(np.arange(0.0, 360.0, search.yaw_step)))
        peaks = _separated_peaks(coarse, search.hypotheses, np.radians(search.separation))
        offsets = np.radians(np.arange(-search.yaw_step + search.fine_step, search.yaw_step, search.fine_step))
        fine = best_shifts(np.concatenate([peak[1] + offsets for peak in peaks]))   # every peak's at once
    # the first best of each peak's own fine yaws
    starts = [max(fine[k * len(offsets):(k + 1) * len(offsets)], key=lambda p: p[0]) for k in range(len(peaks))]
    if other_than is not None:
        starts = [p for p in starts if not _near(p, other_than, *within)] or starts
    result = None
    for _, yaw, tx, ty in starts:
        other = refine(_coarse_alignment(yaw, tx, ty, search), source_cloud, target_cloud, config)
        result = other if result is None else better_of(result, other, config.inlier_radius)
    assert result is not None
    return result


class _Grid:
    """Occupancy images of ``2 * extent`` metres square; FFTs padded to twice the size so the
    correlation does not wrap around."""

    def __init__(self, cell: float, extent: float):
        self.cell, self.extent = cell, extent
        self.n = int(np.ceil(2.0 * extent / cell))
        self.padded = (2 * self.n, 2 * self.n)

    def raster(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor((xy + self.extent) / self.cell).astype(np.int64)
        inside = ((ij >= 0) & (ij < self.n)).all(axis=1)
        flat = np.bincount(ij[inside, 0] * self.n + ij[inside, 1], minlength=self.n * self.n)
        return (flat > 0).astype(np.float32).reshape(self.n, self.n)

    @staticmethod
    def dilated(image: np.ndarray) -> np.ndarray:
        """Each occupied cell spread to its 8 neighbours (weights 1/2 and 1/4, capped at 1), so
        a structure a fraction of a cell off still scores."""
        from scipy.ndimage import convolve

        kernel = np.outer([0.5, 1.0, 0.5], [0.5, 1.0, 0.5]).astype(np.float32)
        return np.minimum(convolve(image, kernel, mode="constant"), 1.0)


def _structure_xy(cloud: PreparedCloud) -> np.ndarray:
    pts = cloud.structure_points()
    return np.asarray(pts[:, :2], np.float64)


def _best_shift(src_xy: np.ndarray, target_f: np.ndarray, grid: _Grid, yaw: float) -> tuple[float, float, float, float]:
    """(score, yaw, tx, ty): the translation whose turned source image overlaps the target most."""
    from scipy import fft as scipy_fft

    c, s = np.cos(yaw), np.sin(yaw)
    turned = src_xy @ np.array([[c, -s], [s, c]]).T
    source_f = scipy_fft.rfft2(grid.raster(turned), grid.padded)
    corr = scipy_fft.irfft2(np.conj(source_f) * target_f, grid.padded)   # corr[d] = sum_x S(x) T(x + d)
    # The scores are sums of the dilation's weights, multiples of 1/4: rounded to them, a tie
    # goes to the first shift whatever the FFT's rounding (single precision: the padded forward
    # transform ~6x faster than numpy's double one here)
    corr = np.rint(corr * 4.0)
    i, j = divmod(int(np.argmax(corr)), grid.padded[1])
    di = i if i < grid.n else i - grid.padded[0]
    dj = j if j < grid.n else j - grid.padded[1]
    return float(corr[i, j]) / 4.0, float(yaw), di * grid.cell, dj * grid.cell


def _separated_peaks(peaks: list[tuple[float, float, float, float]], k: int, separation: float) -> list:
    """The k best peaks, each at least ``separation`` rad of yaw from the better ones."""
    out: list = []
    for p in sorted(peaks, key=lambda q: -q[0]):
        if all(abs((p[1] - q[1] + np.pi) % (2 * np.pi) - np.pi) >= separation for q in out):
            out.append(p)
            if len(out) == k:
                break
    return out


def _near(peak: tuple[float, float, float, float], T: np.ndarray, metres: float, degrees: float) -> bool:
    """A peak's level pose within ``metres`` (in the plane) and ``degrees`` (of yaw) of ``T``."""
    _, yaw, tx, ty = peak
    turn = (yaw - np.arctan2(T[1, 0], T[0, 0]) + np.pi) % (2 * np.pi) - np.pi
    return bool(np.hypot(tx - T[0, 3], ty - T[1, 3]) < metres and abs(turn) < np.radians(degrees))


def _coarse_alignment(yaw: float, tx: float, ty: float, search: CorrelativeConfig) -> CoarseAlignment:
    from .se3 import se3_exp

    T = se3_exp(np.r_[0.0, 0.0, yaw, 0.0, 0.0, 0.0])
    T[:2, 3] = tx, ty
    tilt, yaw_sd = np.radians(search.sigma_tilt_deg), np.radians(search.sigma_yaw_deg)
    cov = np.diag([tilt ** 2, tilt ** 2, yaw_sd ** 2, search.sigma_xy ** 2, search.sigma_xy ** 2, search.sigma_z ** 2])
    none = np.zeros(0, np.int64)
    matches = Matches(none, none, np.zeros(0, np.float32), float("nan"))
    return CoarseAlignment(T, matches, RobustFit(T, np.zeros(0, bool), True), cov)
