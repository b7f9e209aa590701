"""Closed forms (SPEC §2): Normal CVaR/EVaR/Wang/entropic/semideviation, uniform power
distortion, and the limits CVaR_1 = mean, alpha -> 0 = min."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from riskrl.risk import (
    CVaR,
    EntropicRisk,
    EVaR,
    Expectation,
    MeanSemideviation,
    MeanVariance,
    PowerDistortion,
    VaR,
    WangTransform,
    WorstCase,
)

MU, SIGMA = 1.0, 2.0
N_GRID = 200_000
# a deterministic N(MU, SIGMA^2): equally weighted mid-point quantiles
GRID = MU + SIGMA * norm.ppf((np.arange(N_GRID) + 0.5) / N_GRID)


@pytest.fixture(scope="module")
def sample():
    return np.random.default_rng(2024).normal(MU, SIGMA, size=1_000_000)


def normal_cvar(alpha):
    return MU - SIGMA * norm.pdf(norm.ppf(alpha)) / alpha


def normal_evar(alpha):
    return MU - SIGMA * np.sqrt(-2.0 * np.log(alpha))


@pytest.mark.parametrize("alpha", [0.5, 0.2, 0.1, 0.05])
def test_normal_cvar(alpha, sample):
    assert CVaR(alpha)(GRID) == pytest.approx(normal_cvar(alpha), abs=1e-4)
    assert CVaR(alpha)(sample) == pytest.approx(normal_cvar(alpha), abs=1e-2)


@pytest.mark.parametrize("alpha", [0.5, 0.2, 0.1, 0.05])
def test_normal_evar(alpha, sample):
    # the grid truncates the tails at ~4.4 sigma, which biases EVaR slightly upwards
    assert EVaR(alpha)(GRID) == pytest.approx(normal_evar(alpha), abs=1e-2)
    assert EVaR(alpha)(sample) == pytest.approx(normal_evar(alpha), abs=2e-2)


def test_normal_other_measures():
    assert VaR(0.1)(GRID) == pytest.approx(MU + SIGMA * norm.ppf(0.1), abs=1e-4)
    assert WangTransform(0.75)(GRID) == pytest.approx(MU - 0.75 * SIGMA, abs=1e-4)
    assert EntropicRisk(0.3)(GRID) == pytest.approx(MU - 0.3 * SIGMA**2 / 2, abs=1e-4)
    assert MeanVariance(0.3)(GRID) == pytest.approx(MU - 0.3 * SIGMA**2, abs=1e-4)
    # E[(mu - Z)^+] = sigma / sqrt(2 pi); E[((mu - Z)^+)^2] = sigma^2 / 2
    assert MeanSemideviation(0.5)(GRID) == pytest.approx(
        MU - 0.5 * SIGMA / np.sqrt(2 * np.pi), abs=1e-5)
    assert MeanSemideviation(0.5, 2.0)(GRID) == pytest.approx(
        MU - 0.5 * SIGMA / np.sqrt(2), abs=1e-5)


@pytest.mark.parametrize("gamma", [0.2, 0.5, 1.0])
def test_power_distortion_of_uniform(gamma):
    u = (np.arange(N_GRID) + 0.5) / N_GRID
    assert PowerDistortion(gamma)(u) == pytest.approx(gamma / (1 + gamma), abs=1e-6)


def test_cvar_one_is_the_mean_and_alpha_to_zero_is_the_min():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(20, 9))
    w = rng.dirichlet(np.ones(9), size=20)
    np.testing.assert_allclose(CVaR(1.0)(v, w), (v * w).sum(-1), rtol=0, atol=1e-14)
    np.testing.assert_allclose(CVaR(1.0)(v), v.mean(-1), rtol=0, atol=1e-14)
    np.testing.assert_allclose(EVaR(1.0)(v, w), (v * w).sum(-1), rtol=0, atol=1e-14)
    for rho in (CVaR(1e-12), EVaR(1e-12), VaR(1e-12)):
        np.testing.assert_allclose(rho(v, w), v.min(-1), rtol=0, atol=1e-9)
        np.testing.assert_allclose(rho(v), v.min(-1), rtol=0, atol=1e-9)
    assert np.array_equal(WorstCase()(v, w), v.min(-1))
    # monotone convergence of CVaR to the min as alpha decreases
    alphas = [0.5, 0.2, 0.1, 0.05, 0.01]
    path = np.array([CVaR(a)(v, w) for a in alphas])
    assert np.all(np.diff(path, axis=0) <= 1e-15)


def test_expectation_is_the_weighted_mean():
    v = np.array([[1.0, 2.0, 4.0]])
    assert Expectation()(v, [[0.5, 0.25, 0.25]])[0] == 2.0


@pytest.mark.parametrize("order", [1e3, 1e8, 1e12, 1e16, 1e300])
def test_mean_semideviation_envelope_for_large_order(order):
    """Z in {1, 2, 3}, equal weights: d = (1, 0, 0), ||d||_s = 3^(-1/s), rho = 2 - 3^(-1/s)
    and q = (1 + 2c, 1 - c, 1 - c) / 3 with c = 3^(-1/s) (kappa = 1); (d / ||d||_s)^(s-1),
    a ratio rounded near 1 raised to a huge power, once gave q < 0 and sum(q v) != rho."""
    rho = MeanSemideviation(1.0, order)
    v = np.array([1.0, 2.0, 3.0])
    c = 3.0 ** (-1.0 / order)
    assert rho(v) == pytest.approx(2.0 - c, abs=1e-15)
    q = rho.envelope(v)
    np.testing.assert_allclose(q, [(1 + 2 * c) / 3, (1 - c) / 3, (1 - c) / 3], rtol=0, atol=1e-15)
    assert q.min() >= 0.0 and q.sum() == pytest.approx(1.0, abs=1e-15)
    assert (q * v).sum() == pytest.approx(rho(v), abs=1e-15)
    # weighted, with ties at the largest deviation: q stays in the dual set
    rng = np.random.default_rng(3)
    v, w = np.array([0.0, 0.0, 1.0, 5.0, 2.0]), np.array([0.1, 0.2, 0.3, 0.3, 0.1])
    q = rho.envelope(v, w)
    assert q.min() >= 0.0 and q.sum() == pytest.approx(1.0, abs=1e-15)
    assert (q * v).sum() == pytest.approx(rho(v, w), abs=1e-14)
    others = rng.normal(size=(200, 5))
    assert np.all(rho(others, np.broadcast_to(w, others.shape)) <= others @ q + 1e-12)
