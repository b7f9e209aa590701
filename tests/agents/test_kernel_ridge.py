"""The incremental kernel ridge regression blocks of the kernel learners, against dense
linear algebra (riskrl.agents._kernel_ridge)."""

from __future__ import annotations

import numpy as np
import pytest

from riskrl.agents._kernel_ridge import ExactGroup, _Cholesky, quad_terms
from riskrl.agents._kernels import StateKernel


def _gram(n, seed=0):
    X = np.random.default_rng(seed).random((n, 2)) * 3
    return X, StateKernel("rbf", 1.0)(X, X)


def test_bordered_inverse_factor_equals_dense():
    """40 borderings (through two buffer growths) give L^-1 of chol(K + lam I), A^-1 b and
    the Schur complements of dense linear algebra."""
    X, K = _gram(40)
    A = K + 0.7 * np.eye(40)
    chol = _Cholesky()
    for i in range(40):
        w, schur = chol.border(A[:i, i], A[i, i])
        if i:
            np.testing.assert_allclose(w, np.linalg.solve(A[:i, :i], A[:i, i]), rtol=1e-10)
            want = A[i, i] - A[:i, i] @ np.linalg.solve(A[:i, :i], A[:i, i])
            np.testing.assert_allclose(schur, want, rtol=1e-10)
    L = np.linalg.cholesky(A)
    np.testing.assert_allclose(chol.Finv, np.linalg.inv(L), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(chol.factor(), L, rtol=1e-10, atol=1e-12)
    b = np.arange(40.0)
    np.testing.assert_allclose(chol.solve(b), np.linalg.solve(A, b), rtol=1e-10)
    assert chol.Finv.shape == (40, 40) and not chol.Finv.flags.f_contiguous  # a buffer view


def test_exact_group_variance_and_update_match_gp_formulas():
    """quad = k^T (K + lam I)^-1 k, and the returned rank-one update turns the variance of a
    fixed point before the new center into the variance after it."""
    lam = 1.3
    X, K = _gram(30, seed=1)
    kern = StateKernel("rbf", 1.0)
    Z = np.random.default_rng(2).random((9, 2)) * 3  # probe points
    group = ExactGroup(lam)
    s_tracked = None
    for i in range(30):
        kvec = K[i, :i]
        _, [(v, coef)] = group.add(kvec, 1.0, X[i], 0, None)
        Kz = kern(Z, X[: i + 1])
        s_dense = 1.0 - np.einsum("ij,ji->i", Kz, np.linalg.solve(K[: i + 1, : i + 1]
                                                                  + lam * np.eye(i + 1), Kz.T))
        if s_tracked is not None:
            s_tracked = s_tracked + coef * (Kz @ v) ** 2
            np.testing.assert_allclose(s_tracked, s_dense, rtol=1e-9, atol=1e-12)
        s_tracked = s_dense.copy() if s_tracked is None else s_tracked
        np.testing.assert_allclose(1.0 - quad_terms(group.inverse_terms(), Kz.copy()), s_dense,
                                   rtol=1e-9, atol=1e-12)
    y = np.sin(X[:, 0])
    np.testing.assert_allclose(group.coefficients(y), np.linalg.solve(K + lam * np.eye(30), y),
                               rtol=1e-10)


@pytest.mark.parametrize("n, p, d", [(1, 1, 1), (50000, 1, 2), (1, 40, 2), (50, 800, 2),
                                     (33, 17, 5)])
def test_rbf_kernel_matches_the_pairwise_formula(n, p, d):
    """The augmented product (feature-major work arrays, reused per thread) against
    exp(-|a - b|^2 / 2) summed coordinate by coordinate, also written into a given view."""
    rng = np.random.default_rng(n + p + d)
    A, B = 3 * rng.random((n, d)), 3 * rng.random((p, d)) + 1
    kern = StateKernel("rbf", 0.7)
    As, Bs = kern.scale(A), kern.scale(B)
    want = np.exp(-0.5 * sum((As[:, None, j] - Bs[None, :, j]) ** 2 for j in range(d)))
    np.testing.assert_allclose(kern(As, Bs), want, rtol=1e-13, atol=1e-300)
    buf = np.full((p + 1, n * p + 2), np.nan)
    view = buf[0, 1:n * p + 1].reshape(n, p)
    assert kern(As, Bs, out=view) is view
    np.testing.assert_allclose(view, want, rtol=1e-13, atol=1e-300)
    assert np.isnan(buf[0, 0]) and np.isnan(buf[0, n * p + 1]) and np.isnan(buf[1:]).all()
