"""np.linalg.cholesky / inv, np.clip and ndarray.sum without their Python wrappers, bit for bit.

np.linalg.cholesky / inv spend most of a 7x7 call in Python checks and
wrapping around one LAPACK gufunc. These call the same gufunc (so the
results are bit for bit the same); a failed call comes back NaN-filled and
is redone through numpy's public function, which raises its LinAlgError.
Used by the UKF's filterpy backend on every sigma-point evaluation and by
the filter's square root of a covariance.
"""
from __future__ import annotations

import numpy as np

try:
    from numpy.linalg import _umath_linalg as _ula

    _cholesky_lo, _inv_gufunc = _ula.cholesky_lo, _ula.inv
except (ImportError, AttributeError):  # pragma: no cover - other numpy layouts
    _cholesky_lo = _inv_gufunc = None
try:
    from numpy._core.umath import clip as uclip  # what np.clip calls for float arrays
except ImportError:  # pragma: no cover - numpy < 2
    uclip = np.clip

add_reduce = np.add.reduce  # what ndarray.sum calls


def chol_lower(M: np.ndarray) -> np.ndarray:
    """np.linalg.cholesky(M) for a float64 (n, n) matrix."""
    if _cholesky_lo is None:  # pragma: no cover
        return np.linalg.cholesky(M)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
        L = _cholesky_lo(M, signature="d->d")
    if L[-1, -1] != L[-1, -1]:  # failed (numpy fills the factor with NaN) or NaN input:
        return np.linalg.cholesky(M)  # numpy's own LinAlgError / result
    return L


def inv(M: np.ndarray) -> np.ndarray:
    """np.linalg.inv(M) for a float64 (n, n) matrix."""
    if _inv_gufunc is None:  # pragma: no cover
        return np.linalg.inv(M)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
        A = _inv_gufunc(M, signature="d->d")
    if A[0, 0] != A[0, 0]:  # singular (NaN-filled) or NaN input:
        return np.linalg.inv(M)  # numpy's own LinAlgError / result
    return A
