"""The GIL-free triangular product of the kernel learners (riskrl.agents._blas)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from scipy.linalg.blas import dtrmm

from riskrl.agents import _blas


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


@pytest.mark.skipif(not _blas.nogil_available(), reason="numpy's OpenBLAS symbol not found")
def test_releases_the_gil():
    """A Python loop on the main thread keeps running while the product runs on another."""
    F, K = _case(6000, 1500)
    th = threading.Thread(target=_blas.trmm_right_transposed, args=(F, K))
    count = 0
    th.start()
    t0 = time.perf_counter()
    while th.is_alive():
        count += 1
    assert time.perf_counter() - t0 > 0.02 and count > 1000
