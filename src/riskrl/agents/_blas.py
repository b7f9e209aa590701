"""A triangular matrix product that releases the GIL (so that tiles can run on threads).

``scipy.linalg.blas.dtrmm`` holds the GIL for the whole call (measured: a second Python
thread makes no progress during it), while numpy's own products release it. The variance
tiles of the kernel learners are dominated by one triangular product each, so this module
calls the CBLAS ``dtrmm`` of the OpenBLAS that numpy ships with through ``ctypes`` (whose
foreign calls release the GIL), and falls back to scipy's wrapper, with the same numbers,
where that library or symbol is not found (another BLAS, another build).

Only one operation is offered: ``Z = K F^T`` in place for a C-ordered K (N, n) and a lower
triangular F (n, n) stored in Fortran order, i.e. ``Z^T = F K^T``.
"""

from __future__ import annotations

import ctypes
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.linalg.blas import dtrmm as _scipy_dtrmm

__all__ = ["trmm_right_transposed", "nogil_available"]

# CBLAS enums
_ROW_MAJOR, _RIGHT, _UPPER, _NO_TRANS, _NON_UNIT = 101, 142, 121, 111, 131
_CANDIDATES = (("scipy_cblas_dtrmm64_", ctypes.c_int64), ("cblas_dtrmm64_", ctypes.c_int64),
               ("scipy_cblas_dtrmm", ctypes.c_int32), ("cblas_dtrmm", ctypes.c_int32))


@lru_cache(maxsize=1)
def _cblas_dtrmm() -> Any:
    """numpy's OpenBLAS ``cblas_dtrmm`` through ctypes, or None."""
    try:
        from threadpoolctl import threadpool_info

        paths = [i["filepath"] for i in threadpool_info()
                 if i.get("internal_api") == "openblas" and "numpy" in i.get("filepath", "")]
        for path in paths:
            lib = ctypes.CDLL(path)
            for name, blasint in _CANDIDATES:
                fn = getattr(lib, name, None)
                if fn is None:
                    continue
                c_int, ptr = ctypes.c_int, ctypes.c_void_p
                fn.argtypes = [c_int, c_int, c_int, c_int, c_int, blasint, blasint,
                               ctypes.c_double, ptr, blasint, ptr, blasint]
                fn.restype = None
                if _self_check(fn):
                    return fn
    except Exception:  # pragma: no cover - any failure means: use scipy's wrapper
        return None
    return None  # pragma: no cover - numpy without OpenBLAS


def _call(fn: Any, Finv: np.ndarray, K: np.ndarray) -> None:
    N, n = K.shape
    # Row-major view: Finv (column-major, lower, leading dimension lda) is Finv^T (row-major,
    # upper); K := K @ Finv^T.
    lda = max(1, Finv.strides[1] // 8) if n > 1 else 1
    fn(_ROW_MAJOR, _RIGHT, _UPPER, _NO_TRANS, _NON_UNIT, N, n, 1.0,
       Finv.ctypes.data, lda, K.ctypes.data, n)


def _column_major(F: np.ndarray) -> bool:
    """Column-major with unit row stride (a Fortran array or a leading block of one)."""
    return F.dtype == np.float64 and F.strides[0] == 8 and F.strides[1] >= 8 * F.shape[0]


def _self_check(fn: Any) -> bool:
    """The symbol computes what scipy's wrapper computes on a small case."""
    rng = np.random.default_rng(0)
    F = np.asfortranarray(np.tril(rng.random((5, 5))) + np.eye(5))
    K = rng.random((7, 5))
    want = K @ F.T
    _call(fn, F, K)
    return bool(np.allclose(K, want, rtol=1e-13, atol=1e-13))


def nogil_available() -> bool:
    """Whether the GIL-free product is in use (else scipy's wrapper)."""
    return _cblas_dtrmm() is not None


def trmm_right_transposed(Finv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``K @ Finv^T`` in place, returned transposed as ``Finv @ K^T`` (a Fortran view).

    Parameters
    ----------
    Finv : ndarray of shape (n, n), lower triangular, column-major (Fortran-ordered, or a
        leading block of a Fortran-ordered buffer)
    K : ndarray of shape (N, n), C-contiguous float64 (overwritten)
    """
    fn = _cblas_dtrmm()
    if fn is None or not (K.flags.c_contiguous and _column_major(Finv)):
        return _scipy_dtrmm(1.0, np.asfortranarray(Finv), K.T, side=0, lower=1, overwrite_b=1)
    if K.size:
        _call(fn, Finv, K)
    return K.T
