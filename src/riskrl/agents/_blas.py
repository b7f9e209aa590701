"""Two BLAS calls that release the GIL, through numpy's own OpenBLAS (ctypes).

``scipy.linalg.blas.dtrmm`` holds the GIL for the whole call (measured: a second Python
thread makes no progress during it), while numpy's own products release it. The variance
tiles of the kernel learners are dominated by one triangular product each, so this module
calls the CBLAS ``dtrmm`` of the OpenBLAS that numpy ships with through ``ctypes`` (whose
foreign calls release the GIL), and falls back to scipy's wrapper, with the same numbers,
where that library or symbol is not found (another BLAS, another build).

Three operations are offered:

- :func:`trmv_lower`: ``F x`` or ``F^T x`` in place for a lower triangular F stored
  column-major (a leading block of a Fortran buffer with spare capacity): reads the triangle
  only, where numpy's product reads the full square, zeros included (the solves of the
  incremental Cholesky factors, one per action block and step at every episode);
- :func:`trmm_right_transposed`: ``Z = K F^T`` in place for a C-ordered K (N, n) and a lower
  triangular F (n, n) stored in Fortran order, i.e. ``Z^T = F K^T``;
- :func:`rows_product`: ``W @ B`` for a few coefficient rows W (k, n) and a tall-and-wide
  C-ordered block B (n, R), reading B once: one ``dgemv`` for k = 1, and for k >= 2 a ``dgemm``
  with ``beta = 1`` accumulated over panels of a few rows of B (the (k, R) output stays in L2
  while each panel of B is read once from memory). Measured here (OpenBLAS 0.3.31, one
  thread, blocks of 250 x 50,000, 15 Dec on a quiet machine): 13.8-14.8 GB/s for k = 1
  (the panels: 12.9-14.6) and 12.5-13.2 GB/s for k = 2, against 16.4-16.8 GB/s for a numpy
  sum of the same bytes. numpy's ``W @ B`` for k = 2 (OpenBLAS's small-M dgemm, which packs
  B first) reaches 7-9 GB/s. The single call for k = 1 also needs no GIL between panels,
  which matters when several threads stream at once.
  The kernel cache's one- and two-row products use the compiled loops of
  :mod:`riskrl.agents._row_products` instead (16.8-17.2 GB/s on the same blocks); this
  function serves three rows or more (a dense action kernel).
"""

from __future__ import annotations

import ctypes
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.linalg.blas import dtrmm as _scipy_dtrmm

__all__ = ["trmm_right_transposed", "trmv_lower", "rows_product", "nogil_available"]

# CBLAS enums
_ROW_MAJOR, _RIGHT, _UPPER, _NO_TRANS, _NON_UNIT = 101, 142, 121, 111, 131
_COL_MAJOR, _LOWER, _TRANS = 102, 122, 112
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


@lru_cache(maxsize=1)
def _cblas_dgemv() -> Any:
    c_int, ptr, dbl = ctypes.c_int, ctypes.c_void_p, ctypes.c_double
    return _find("dgemv", lambda bi: [c_int, c_int, bi, bi, dbl, ptr, bi, ptr, bi, dbl, ptr,
                                      bi], _self_check_gemv)


def _gemv_rows(fn: Any, w: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """``out = w @ B`` for one row w, a row-major B (n, R): one BLAS call (``B^T w``)."""
    n, R = B.shape
    fn(_ROW_MAJOR, _TRANS, n, R, 1.0, B.ctypes.data, max(1, B.strides[0] // 8), w.ctypes.data,
       max(1, w.strides[0] // 8) if w.ndim == 1 else 1, 0.0, out.ctypes.data, 1)


def _self_check_gemv(fn: Any) -> bool:
    rng = np.random.default_rng(0)
    w, B = rng.random(9), rng.random((9, 13))
    out = np.full(11, np.nan)
    _gemv_rows(fn, w, B[:, :11], out)
    return bool(np.allclose(out, w @ B[:, :11], rtol=1e-13, atol=1e-13))


@lru_cache(maxsize=1)
def _cblas_dtrmv() -> Any:
    c_int, ptr = ctypes.c_int, ctypes.c_void_p
    return _find("dtrmv", lambda bi: [c_int, c_int, c_int, c_int, bi, ptr, bi, ptr, bi],
                 _self_check_trmv)


def _trmv(fn: Any, F: np.ndarray, x: np.ndarray, trans: bool) -> None:
    n = F.shape[0]
    fn(_COL_MAJOR, _LOWER, _TRANS if trans else _NO_TRANS, _NON_UNIT, n, F.ctypes.data,
       max(1, F.strides[1] // 8) if n > 1 else 1, x.ctypes.data, 1)


def _self_check_trmv(fn: Any) -> bool:
    rng = np.random.default_rng(0)
    buf = np.zeros((7, 7), order="F")
    buf[:5, :5] = np.tril(rng.random((5, 5))) + np.eye(5)
    F = buf[:5, :5]
    x = rng.random(5)
    y, z = x.copy(), x.copy()
    _trmv(fn, F, y, False)
    _trmv(fn, F, z, True)
    return bool(np.allclose(y, F @ x, rtol=1e-13, atol=1e-13)
                and np.allclose(z, F.T @ x, rtol=1e-13, atol=1e-13))


def trmv_lower(F: np.ndarray, x: np.ndarray, trans: bool = False) -> np.ndarray:
    """``F @ x`` (or ``F.T @ x`` with ``trans``) for a lower triangular F, in place in x.

    Parameters
    ----------
    F : ndarray of shape (n, n), lower triangular, column-major (Fortran-ordered, or a leading
        block of a Fortran-ordered buffer); its upper triangle is not read
    x : ndarray of shape (n,), contiguous float64 (overwritten)

    Returns
    -------
    x
    """
    _check_square(F, x.shape, "x has shape")
    fn = _cblas_dtrmv()
    n = F.shape[0]
    if fn is None or not (_column_major(F) and x.flags.c_contiguous and x.dtype == np.float64):
        T = np.tril(F)
        x[...] = (T.T if trans else T) @ x
        return x
    if n:
        _trmv(fn, F, x, trans)
    return x


def _call(fn: Any, Finv: np.ndarray, K: np.ndarray) -> None:
    N, n = K.shape
    # Row-major view: Finv (column-major, lower, leading dimension lda) is Finv^T (row-major,
    # upper); K := K @ Finv^T.
    lda = max(1, Finv.strides[1] // 8) if n > 1 else 1
    fn(_ROW_MAJOR, _RIGHT, _UPPER, _NO_TRANS, _NON_UNIT, N, n, 1.0,
       Finv.ctypes.data, lda, K.ctypes.data, n)


def _check_square(F: np.ndarray, shape: tuple, what: str) -> None:
    """F must be an (n, n) matrix and ``shape`` (that of the operand) end in n: the ctypes
    calls read and write by these sizes, so a mismatch would corrupt memory, not raise."""
    if F.ndim != 2 or F.shape[0] != F.shape[1] or tuple(shape[-1:]) != F.shape[:1]:
        raise ValueError(f"the triangular factor has shape {F.shape} but {what} "
                         f"{tuple(shape)}: sizes must match")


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
    return all(f() is not None for f in (_cblas_dtrmm, _cblas_dgemm, _cblas_dgemv, _cblas_dtrmv))


def rows_product(W: np.ndarray, B: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``W @ B`` streaming B once: one ``dgemv`` for a single row, else ``dgemm`` over panels
    of :data:`PANEL_ROWS` rows of B (GIL released).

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
    fn = _cblas_dgemm() if k > 1 else _cblas_dgemv()
    arrays = (W, B, out)
    if (fn is None or n == 0 or R == 0 or k == 0
            or any(x.dtype != np.float64 or x.strides[1] != 8 or x.strides[0] < 8 * x.shape[1]
                   for x in arrays)):
        return np.matmul(W, B, out=out)
    if k == 1:  # one BLAS call for the whole block: no GIL needed until it returns
        _gemv_rows(fn, W[0], B, out[0])
    else:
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
    _check_square(Finv, K.shape[1:], "K's rows have shape")
    fn = _cblas_dtrmm()
    if fn is None or not (K.flags.c_contiguous and _column_major(Finv)):
        return _scipy_dtrmm(1.0, np.asfortranarray(Finv), K.T, side=0, lower=1, overwrite_b=1)
    if K.size:
        _call(fn, Finv, K)
    return K.T
