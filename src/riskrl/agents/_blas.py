"""Two BLAS calls that release the GIL, through numpy's own OpenBLAS (ctypes).

``scipy.linalg.blas.dtrmm`` holds the GIL for the whole call (measured: a second Python
thread makes no progress during it), while numpy's own products release it. The variance
tiles of the kernel learners are dominated by one triangular product each, so this module
calls the CBLAS ``dtrmm`` of the OpenBLAS that numpy ships with through ``ctypes`` (whose
foreign calls release the GIL), and falls back to scipy's wrapper, with the same numbers,
where that library or symbol is not found (another BLAS, another build).

Two operations are offered:

- :func:`trmm_right_transposed`: ``Z = K F^T`` in place for a C-ordered K (N, n) and a lower
  triangular F (n, n) stored in Fortran order, i.e. ``Z^T = F K^T``;
- :func:`rows_product`: ``W @ B`` for a few coefficient rows W (k, n) and a tall-and-wide
  C-ordered block B (n, R), accumulated over panels of a few rows of B (``dgemm`` with
  ``beta = 1``). The (k, R) output stays in L2 while each panel of B is read once from
  memory. Measured here (OpenBLAS 0.3.31, one thread, blocks of 150-1000 x 30,000-50,000,
  inside the solver): 11.5-13 GB/s for k = 2 and 12.5-14.5 GB/s for k = 1, against 14-16.5
  GB/s for a numpy sum of the same bytes. numpy's ``W @ B`` for k = 2 (OpenBLAS's small-M
  dgemm, which packs B first) reaches 7-9 GB/s.
"""

from __future__ import annotations

import ctypes
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.linalg.blas import dtrmm as _scipy_dtrmm

__all__ = ["trmm_right_transposed", "rows_product", "nogil_available"]

# CBLAS enums
_ROW_MAJOR, _RIGHT, _UPPER, _NO_TRANS, _NON_UNIT = 101, 142, 121, 111, 131
_PREFIXES = (("scipy_cblas_", "64_", ctypes.c_int64), ("cblas_", "64_", ctypes.c_int64),
              ("scipy_cblas_", "", ctypes.c_int32), ("cblas_", "", ctypes.c_int32))
PANEL_ROWS = 8
"""Rows of the block per accumulated ``dgemm`` in :func:`rows_product` (8 measured best; 4 and 16 within 10%)."""


def _numpy_openblas() -> list[Any]:
    from threadpoolctl import threadpool_info

    paths = [i["filepath"] for i in threadpool_info()
             if i.get("internal_api") == "openblas" and "numpy" in i.get("filepath", "")]
    return [ctypes.CDLL(path) for path in paths]


def _find(name: str, argtypes: Any, check: Any) -> Any:
    """numpy's OpenBLAS ``cblas_<name>`` through ctypes (passing ``check``), or None."""
    try:
        for lib in _numpy_openblas():
            for pre, suf, blasint in _PREFIXES:
                fn = getattr(lib, pre + name + suf, None)
                if fn is None:
                    continue
                fn.argtypes = argtypes(blasint)
                fn.restype = None
                if check(fn):
                    return fn
    except Exception:  # pragma: no cover - any failure means: use the numpy/scipy fallback
        return None
    return None  # pragma: no cover - numpy without OpenBLAS


@lru_cache(maxsize=1)
def _cblas_dtrmm() -> Any:
    c_int, ptr = ctypes.c_int, ctypes.c_void_p
    return _find("dtrmm", lambda bi: [c_int, c_int, c_int, c_int, c_int, bi, bi,
                                      ctypes.c_double, ptr, bi, ptr, bi], _self_check)


@lru_cache(maxsize=1)
def _cblas_dgemm() -> Any:
    c_int, ptr, dbl = ctypes.c_int, ctypes.c_void_p, ctypes.c_double
    return _find("dgemm", lambda bi: [c_int, c_int, c_int, bi, bi, bi, dbl, ptr, bi, ptr, bi,
                                      dbl, ptr, bi], _self_check_gemm)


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


def _gemm_panels(fn: Any, W: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    k, n = W.shape
    R = out.shape[1]
    lda, ldb, ldc = (max(1, x.strides[0] // 8) for x in (W, B, out))
    wp, bp, op = W.ctypes.data, B.ctypes.data, out.ctypes.data
    for s in range(0, n, PANEL_ROWS):
        r = min(PANEL_ROWS, n - s)
        fn(_ROW_MAJOR, _NO_TRANS, _NO_TRANS, k, R, r, 1.0, wp + 8 * s, lda, bp + 8 * s * ldb,
           ldb, 1.0 if s else 0.0, op, ldc)


def _self_check_gemm(fn: Any) -> bool:
    rng = np.random.default_rng(0)
    W, B = rng.random((2, 9)), rng.random((9, 13))
    out = np.full((2, 11), np.nan)
    _gemm_panels(fn, W, B[:, :11], out)
    return bool(np.allclose(out, W @ B[:, :11], rtol=1e-13, atol=1e-13))


def nogil_available() -> bool:
    """Whether the GIL-free products are in use (else numpy's and scipy's wrappers)."""
    return _cblas_dtrmm() is not None and _cblas_dgemm() is not None


def rows_product(W: np.ndarray, B: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``W @ B`` streaming B once, in panels of :data:`PANEL_ROWS` rows (GIL released).

    Parameters
    ----------
    W : ndarray of shape (k, n), float64 (k small: 1 to a few rows)
    B : ndarray of shape (n, R), float64
    out : ndarray of shape (k, R), float64, optional (overwritten)

    All three take the fast path when their columns are contiguous (C arrays, or row or
    column slices of them), otherwise numpy's product.

    Returns
    -------
    out : ndarray of shape (k, R)
    """
    k, n = W.shape
    R = B.shape[1]
    if B.shape[0] != n:
        raise ValueError(f"W has {n} columns but B has {B.shape[0]} rows")
    if out is None:
        out = np.empty((k, R))
    if out.shape != (k, R):
        raise ValueError(f"out must have shape {(k, R)}, got {out.shape}")
    fn = _cblas_dgemm()
    arrays = (W, B, out)
    if (fn is None or n == 0 or R == 0 or k == 0
            or any(x.dtype != np.float64 or x.strides[1] != 8 or x.strides[0] < 8 * x.shape[1]
                   for x in arrays)):
        return np.matmul(W, B, out=out)
    _gemm_panels(fn, W, B, out)
    return out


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
