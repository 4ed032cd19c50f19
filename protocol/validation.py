"""Field checkers shared by the message types.

Each checker takes the value and `where` (e.g. "Keyframe.keypoints"), raises one
ProtocolError that names `where` and says what is wrong, and otherwise returns the value in
its canonical Python type (int, float, ...). Checks run cheapest first so that hostile input
is rejected before any O(n) work.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import NoReturn

import numpy as np

from . import limits
from .errors import ProtocolError

__all__ = [
    "fail",
    "check_int",
    "check_float",
    "check_bool",
    "check_token",
    "check_array",
    "check_finite",
    "check_transform",
    "check_transforms",
    "check_covariance",
    "check_unit_rows",
]

#: A symbolic (str) or fixed (int) dimension in an expected shape, e.g. ("K", 3).
Dim = int | str


def fail(where: str, what: str) -> NoReturn:
    raise ProtocolError(f"{where}: {what}")


def _is_int(value: object) -> bool:
    # numpy integers count (they are numbers.Integral); bool and numpy.bool_ do not.
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def check_int(value: object, where: str, *, lo: int = 0, hi: int = limits.MAX_INT) -> int:
    """An int in [lo, hi] (numpy integers accepted and converted)."""
    if not _is_int(value):
        fail(where, f"expected an int, got {type(value).__name__}")
    number: int = int(value)  # type: ignore[call-overload]  # Integral checked above
    if not lo <= number <= hi:
        fail(where, f"{number} is out of range [{lo}, {hi}]")
    return number


def check_float(
    value: object,
    where: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    positive: bool = False,
) -> float:
    """A finite float in [lo, hi] (and > 0 if `positive`); ints are accepted as floats."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        fail(where, f"expected a float, got {type(value).__name__}")
    try:
        number = float(value)
    except OverflowError:  # an int too large for a double
        fail(where, f"{value} does not fit a float64")
    if not np.isfinite(number):
        fail(where, f"must be finite, got {number}")
    if positive and not number > 0.0:
        fail(where, f"must be > 0, got {number}")
    if lo is not None and number < lo:
        fail(where, f"must be >= {lo}, got {number}")
    if hi is not None and number > hi:
        fail(where, f"must be <= {hi}, got {number}")
    return number


def check_bool(value: object, where: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        fail(where, f"expected a bool, got {type(value).__name__}")
    return bool(value)


_TOKEN_CHARS: frozenset[str] = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.:-")


def check_token(value: object, where: str, *, max_len: int) -> str:
    """A short machine-readable word: 1..max_len characters from [A-Za-z0-9_.:-]."""
    if not isinstance(value, str):
        fail(where, f"expected a str, got {type(value).__name__}")
    if not 1 <= len(value) <= max_len:
        fail(where, f"length {len(value)} is outside 1..{max_len}")
    if not set(value) <= _TOKEN_CHARS:
        fail(where, f"{value!r} has characters outside [A-Za-z0-9_.:-]")
    return value


def _shape_text(shape: Sequence[Dim]) -> str:
    inner = ", ".join(str(d) for d in shape)
    return f"({inner},)" if len(shape) == 1 else f"({inner})"


def check_array(value: object, where: str, *, dtypes: Sequence[str], shape: Sequence[Dim]) -> np.ndarray:
    """A numpy array with one of `dtypes` and a shape matching `shape`.

    Int entries of `shape` must match exactly; str entries (e.g. "K") match any size and
    only name the dimension in the error text. Sizes limits and cross-field agreement are
    the caller's business.
    """
    if not isinstance(value, np.ndarray):
        fail(where, f"expected a numpy array, got {type(value).__name__}")
    if value.dtype.name not in dtypes:
        wanted = " or ".join(dtypes)
        fail(where, f"expected dtype {wanted}, got {value.dtype.name}")
    if value.ndim != len(shape) or any(
        isinstance(want, int) and got != want for got, want in zip(value.shape, shape, strict=True)
    ):
        fail(where, f"expected shape {_shape_text(shape)}, got {tuple(value.shape)}")
    return value


def check_finite(array: np.ndarray, where: str) -> None:
    """No NaN or infinity anywhere (integer arrays are finite by construction)."""
    if array.dtype.kind != "f":
        return
    finite = np.isfinite(array)
    if not finite.all():
        index = tuple(int(i) for i in np.argwhere(~finite)[0])
        fail(where, f"non-finite value {array[index]} at index {index}")


def check_transforms(poses: np.ndarray, where: str) -> None:
    """Each of (M, 4, 4) float64 is a rigid transform: finite, orthonormal R, det +1,
    last row [0, 0, 0, 1]. The first bad one is named as where[i]."""
    _check_transforms(poses, where, indexed=True)


def check_transform(pose: np.ndarray, where: str) -> None:
    """Like check_transforms, for one (4, 4) float64 transform."""
    _check_transforms(pose[np.newaxis], where, indexed=False)


def _check_transforms(poses: np.ndarray, where: str, *, indexed: bool) -> None:
    check_finite(poses if indexed else poses[0], where)
    if poses.shape[0] == 0:
        return
    # Finite but huge entries (a flipped exponent bit) overflow to inf or nan below; the
    # "ok" masks are written so that nan counts as a failure, never as a pass.
    with np.errstate(all="ignore"):
        last_row_error = np.abs(poses[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
        rotations = poses[:, :3, :3]
        gram = np.einsum("mji,mjk->mik", rotations, rotations) - np.eye(3)
        ortho_error = np.sqrt(np.einsum("mij,mij->m", gram, gram))
        det = np.linalg.det(rotations)
        row_ok = last_row_error <= limits.LAST_ROW_TOL
        ortho_ok = ortho_error < limits.ROTATION_ORTHO_TOL
        det_ok = np.abs(det - 1.0) < limits.ROTATION_DET_TOL
    ok = row_ok & ortho_ok & det_ok
    if ok.all():
        return
    i = int(np.argmin(ok))
    at = f"{where}[{i}]" if indexed else where
    if not row_ok[i]:
        fail(at, f"last row must be [0, 0, 0, 1], got {poses[i, 3].tolist()}")
    if not ortho_ok[i]:
        fail(
            at,
            f"rotation is not orthonormal (||R^T R - I|| = {ortho_error[i]:.3g}, "
            f"limit {limits.ROTATION_ORTHO_TOL:g})",
        )
    fail(at, f"rotation has det {det[i]:.6g}, expected +1 (a reflection is not a pose)")


def check_covariance(matrix: np.ndarray, where: str) -> None:
    """A finite, symmetric, positive semi-definite square float64 matrix."""
    check_finite(matrix, where)
    scale = float(np.abs(matrix).max()) if matrix.size else 0.0
    if scale == 0.0:
        return  # the zero matrix is symmetric and PSD
    # Work on matrix / scale (entries in [-1, 1]) so that nothing can overflow; both
    # tolerances are relative to the scale anyway.
    unit = matrix / scale
    asymmetry = np.abs(unit - unit.T)
    worst = float(asymmetry.max())
    if not worst <= limits.SYMMETRY_RTOL:
        index = tuple(int(i) for i in np.unravel_index(int(np.argmax(asymmetry)), matrix.shape))
        fail(where, f"not symmetric (|C - C^T| = {worst * scale:.3g} at {index})")
    try:
        eigenvalues = np.linalg.eigvalsh(0.5 * (unit + unit.T))
    except np.linalg.LinAlgError:
        fail(where, "eigenvalues could not be computed")
    smallest = float(eigenvalues.min())
    if not smallest >= -limits.PSD_RTOL * float(np.abs(eigenvalues).max()):
        fail(where, f"not positive semi-definite (smallest eigenvalue {smallest * scale:.3g})")


def check_unit_rows(vectors: np.ndarray, where: str, *, tol: float) -> None:
    """Every row of a (K, 3) array has unit length within tol."""
    if vectors.shape[0] == 0:
        return
    norms = np.linalg.norm(vectors.astype(np.float64), axis=1)  # float32 squares fit float64
    bad = ~(np.abs(norms - 1.0) <= tol)
    if bad.any():
        i = int(np.argmax(bad))
        fail(f"{where}[{i}]", f"must have unit length, got norm {norms[i]:.6g}")
