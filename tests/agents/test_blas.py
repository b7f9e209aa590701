"""The GIL-free triangular product of the kernel learners (riskrl.agents._blas)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg.blas import dtrmm

from riskrl.agents import _blas

try:
    from ._gil import assert_releases_the_gil
except ImportError:  # tests/agents is not a package
    from _gil import assert_releases_the_gil


def _case(N, n, seed=0):
    rng = np.random.default_rng(seed)
    F = np.asfortranarray(np.tril(rng.normal(size=(n, n))) + n * np.eye(n))
    return F, rng.normal(size=(N, n))


@pytest.mark.parametrize("N, n", [(1, 1), (7, 3), (2048, 64), (300, 257)])
def test_equals_scipy_dtrmm_bitwise(N, n):
    F, K = _case(N, n)
    want = dtrmm(1.0, F, K.T.copy(order="F"), side=0, lower=1)
    np.testing.assert_allclose(want, F @ K.T, rtol=1e-12, atol=1e-9)
    got = _blas.trmm_right_transposed(F, K.copy())
    np.testing.assert_array_equal(got, want)


def test_fallback_without_the_symbol(monkeypatch):
    F, K = _case(50, 20)
    want = _blas.trmm_right_transposed(F, K.copy())
    monkeypatch.setattr(_blas, "_cblas_dtrmm", lambda: None)
    np.testing.assert_array_equal(_blas.trmm_right_transposed(F, K.copy()), want)
    # a non-contiguous K also goes through scipy's wrapper
    np.testing.assert_allclose(_blas.trmm_right_transposed(F, np.asfortranarray(K)), want,
                               rtol=1e-13)


def _trmm_args():
    return _blas.trmm_right_transposed, _case(6000, 1500)


def _rows_product_args():
    rng = np.random.default_rng(5)
    return _blas.rows_product, (rng.normal(size=(2, 2000)), rng.normal(size=(2000, 20000)))


@pytest.mark.skipif(not _blas.nogil_available(), reason="numpy's OpenBLAS symbol not found")
@pytest.mark.parametrize("make", [_trmm_args, _rows_product_args], ids=["trmm", "rows_product"])
def test_releases_the_gil(make):
    """A Python loop on the main thread keeps running while the product runs on another."""
    fn, args = make()
    assert_releases_the_gil(fn, args, min_seconds=0.01)


# --- rows_product: W @ B in one pass over B (accumulated dgemm over panels of rows) ---------

@pytest.mark.parametrize("k, n, R", [(1, 1, 1), (1, 7, 33), (2, 3, 5), (2, 8, 64),
                                     (2, 19, 1000), (3, 257, 130), (5, 40, 7)])
def test_rows_product_equals_matmul(k, n, R):
    rng = np.random.default_rng(k * 1000 + n)
    buf = rng.normal(size=(n + 3, R + 11))  # a leading block of a larger buffer, as the cache
    B = buf[:n, :R]
    W = rng.normal(size=(k, n))
    want = np.einsum("kn,nr->kr", W, B)  # an independent summation order
    got = _blas.rows_product(W, B)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13 * (np.abs(W) @ np.abs(B)).max())
    np.testing.assert_array_equal(_blas.rows_product(W, B), got)  # deterministic
    out = np.full((k, R + 4), np.nan)  # a column slice of a larger output
    _blas.rows_product(W, B, out[:, 2:R + 2])
    np.testing.assert_array_equal(out[:, 2:R + 2], got)
    assert np.isnan(out[:, :2]).all() and np.isnan(out[:, R + 2:]).all()


def test_rows_product_panels_accumulate_exactly():
    """With integer data every sum is exact: any wrong panel offset, stride or beta shows."""
    rng = np.random.default_rng(3)
    n = 4 * _blas.PANEL_ROWS + 3  # whole panels and a ragged last one
    B = rng.integers(-8, 9, size=(n, 301)).astype(np.float64)
    W = rng.integers(-8, 9, size=(2, n)).astype(np.float64)
    out = np.full((2, 301), 1e300)  # beta = 0 on the first panel: old contents are ignored
    np.testing.assert_array_equal(_blas.rows_product(W, B, out), W.astype(int) @ B.astype(int))


def test_rows_product_fallbacks_and_checks(monkeypatch):
    rng = np.random.default_rng(4)
    W, B = rng.normal(size=(2, 30)), rng.normal(size=(30, 50))
    fast = _blas.rows_product(W, B)
    tol = dict(rtol=1e-13, atol=1e-13 * (np.abs(W) @ np.abs(B)).max())  # (cancellation)
    np.testing.assert_allclose(_blas.rows_product(np.asfortranarray(W), B), fast, **tol)
    np.testing.assert_allclose(_blas.rows_product(W, np.asfortranarray(B)), fast, **tol)
    np.testing.assert_array_equal(_blas.rows_product(W[:, :0], B[:0]), np.zeros((2, 50)))
    monkeypatch.setattr(_blas, "_cblas_dgemm", lambda: None)
    np.testing.assert_allclose(_blas.rows_product(W, B), fast, **tol)
    with pytest.raises(ValueError, match="W has 30 columns but B has 29 rows"):
        _blas.rows_product(W, B[:29])
    with pytest.raises(ValueError, match=r"out must have shape \(2, 50\)"):
        _blas.rows_product(W, B, np.empty((2, 49)))


# --- trmv_lower: F x and F^T x for a lower triangular F in a Fortran buffer ------------------

@pytest.mark.parametrize("n", [1, 2, 9, 300])
@pytest.mark.parametrize("trans", [False, True])
def test_trmv_lower_equals_matmul_and_ignores_the_upper_triangle(n, trans, monkeypatch):
    rng = np.random.default_rng(n)
    buf = np.full((n + 5, n + 5), np.nan, order="F")  # spare capacity, as the factors keep
    L = np.tril(rng.normal(size=(n, n))) + n * np.eye(n)
    buf[:n, :n] = L
    buf[:n, :n][np.triu_indices(n, 1)] = np.nan  # never read
    F = buf[:n, :n]
    x = rng.normal(size=n)
    want = (L.T if trans else L) @ x
    tol = dict(rtol=1e-13, atol=1e-13 * np.abs(L).sum())
    np.testing.assert_allclose(_blas.trmv_lower(F, x.copy(), trans=trans), want, **tol)
    monkeypatch.setattr(_blas, "_cblas_dtrmv", lambda: None)  # the fallback: same numbers
    np.testing.assert_allclose(_blas.trmv_lower(F, x.copy(), trans=trans), want, **tol)


def test_single_row_product_takes_gemv_and_matches_the_panels(monkeypatch):
    """k = 1 is one dgemv; it equals the panel dgemm's numbers to rounding."""
    if _blas._cblas_dgemv() is None or _blas._cblas_dgemm() is None:
        pytest.skip("numpy's OpenBLAS symbols not found")
    rng = np.random.default_rng(7)
    buf = rng.normal(size=(300, 5000))
    B, w = buf[:257, :4093], rng.normal(size=(1, 257))
    calls = []
    real = _blas._gemv_rows
    monkeypatch.setattr(_blas, "_gemv_rows", lambda *a: calls.append(1) or real(*a))
    got = _blas.rows_product(w, B)
    assert calls == [1]
    panels = np.empty((1, 4093))
    _blas._gemm_panels(_blas._cblas_dgemm(), w, B, panels)
    np.testing.assert_allclose(got, panels, rtol=1e-12, atol=1e-12)


def test_mismatched_sizes_raise_instead_of_corrupting_memory():
    """trmv/trmm read and write by the factor's size through ctypes: a factor larger than the
    vector (a tampered saved agent) used to write past its end ('malloc(): invalid size')."""
    F = np.asfortranarray(np.tril(np.ones((5, 5))))
    with pytest.raises(ValueError, match=r"factor has shape \(5, 5\) but x has shape \(3,\)"):
        _blas.trmv_lower(F, np.ones(3))
    with pytest.raises(ValueError, match=r"factor has shape \(5, 5\) but K's rows have shape \(4,\)"):
        _blas.trmm_right_transposed(F, np.ones((2, 4)))
    with pytest.raises(ValueError, match=r"factor has shape \(5, 4\)"):
        _blas.trmv_lower(np.asfortranarray(np.ones((5, 4))), np.ones(5))
    x = np.arange(5.0)
    assert np.array_equal(_blas.trmv_lower(F, x.copy()), np.cumsum(x))
