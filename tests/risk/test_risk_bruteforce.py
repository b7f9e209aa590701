"""Brute force on small random weighted distributions (ties, zero weights): every value and
every envelope against the linear (or convex) program of its dual definition, solved by
scipy, and EVaR against a direct 1-D maximisation."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.optimize import brentq, linprog, minimize, minimize_scalar
from scipy.special import logsumexp

from riskrl.risk import (
    CVaR,
    Distortion,
    EntropicRisk,
    EVaR,
    MeanSemideviation,
    MeanVariance,
    PowerDistortion,
    VaR,
    WangTransform,
    WorstCase,
)


def small_cases(seed, count=25):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        n = int(rng.integers(1, 7))
        v = np.round(rng.normal(size=n) * 3, int(rng.integers(0, 2)))  # ties
        w = rng.dirichlet(np.full(n, 0.8))
        if n > 1 and rng.random() < 0.4:
            w[rng.integers(n)] = 0.0
            w /= w.sum()
        yield v, w


def lp_min(v, A_ub=None, b_ub=None, bounds=None):
    """min_q sum(q v) s.t. A_ub q <= b_ub, sum(q) = 1, bounds."""
    n = len(v)
    res = linprog(v, A_ub=A_ub, b_ub=b_ub, A_eq=np.ones((1, n)), b_eq=[1.0],
                  bounds=bounds or [(0, None)] * n, method="highs")
    assert res.status == 0
    return res.fun


def assert_envelope_attains(rho, v, w, target):
    q = rho.envelope(v, w)
    assert np.all(q >= -1e-15) and q.sum() == pytest.approx(1.0, abs=1e-12)
    assert (q * v).sum() == pytest.approx(target, abs=1e-9)
    return q


@pytest.mark.parametrize("alpha", [1.0, 0.6, 0.25, 0.1])
def test_cvar_against_lp_and_the_sup_formula(alpha):
    rho = CVaR(alpha)
    for v, w in small_cases(1):
        lp = lp_min(v, bounds=[(0, p / alpha) for p in w])
        assert rho(v, w) == pytest.approx(lp, abs=1e-10)
        # sup_b { b - E[(b - Z)^+] / alpha } is attained at an atom
        sup = max(b - (w * np.maximum(b - v, 0)).sum() / alpha for b in v[w > 0])
        assert rho(v, w) == pytest.approx(sup, abs=1e-10)
        q = assert_envelope_attains(rho, v, w, lp)
        assert np.all(q <= w / alpha + 1e-12)


def core_lp(v, w, g):
    """min E_q v over the core {q(A) <= g(p(A)) for every subset A} of a distortion."""
    n = len(v)
    rows, rhs = [], []
    for r in range(1, n):
        for subset in itertools.combinations(range(n), r):
            row = np.zeros(n)
            row[list(subset)] = 1.0
            rows.append(row)
            rhs.append(float(g(np.array([w[list(subset)].sum()]))[0]))
    if not rows:
        return lp_min(v), np.zeros((0, n)), np.zeros(0)
    A, b = np.array(rows), np.array(rhs)
    return lp_min(v, A, b), A, b


@pytest.mark.parametrize(
    ("rho", "g"),
    [
        (WangTransform(0.75), WangTransform(0.75)._g),
        (PowerDistortion(0.4), lambda u: u**0.4),
        (Distortion(np.sqrt), np.sqrt),
        (CVaR(0.3), lambda u: np.minimum(u / 0.3, 1.0)),
    ],
    ids=["wang", "power", "distortion-sqrt", "cvar"],  # (lambdas' reprs differ per process)
)
def test_distortion_envelopes_against_the_core_lp(rho, g):
    for v, w in small_cases(2):
        lp, A, b = core_lp(v, w, g)
        assert rho(v, w) == pytest.approx(lp, abs=1e-9)
        q = assert_envelope_attains(rho, v, w, lp)
        assert np.all(A @ q <= b + 1e-9)


def test_worst_case_against_lp():
    for v, w in small_cases(3):
        lp = lp_min(v, bounds=[(0, None if p > 0 else 0) for p in w])
        assert WorstCase()(v, w) == lp
        assert_envelope_attains(WorstCase(), v, w, lp)


@pytest.mark.parametrize("kappa", [0.0, 0.4, 1.0])
def test_mean_semideviation_order1_against_lp(kappa):
    """Dual set for s = 1: xi = 1 + h - E h with 0 <= h <= kappa; an LP in h."""
    rho = MeanSemideviation(kappa)
    for v, w in small_cases(4):
        m = (w * v).sum()
        res = linprog(w * (v - m), bounds=[(0, kappa)] * len(v), method="highs")
        assert rho(v, w) == pytest.approx(m + res.fun, abs=1e-10)
        assert_envelope_attains(rho, v, w, m + res.fun)


def test_mean_semideviation_order2_against_convex_program():
    """Dual set for s = 2: xi = 1 + h - E h, h >= 0, E[h^2] <= kappa^2."""
    kappa = 0.7
    rho = MeanSemideviation(kappa, 2.0)
    for v, w in small_cases(5, count=12):
        m = (w * v).sum()
        c = w * (v - m)
        res = minimize(lambda h, c=c: (c * h).sum(), np.full(len(v), 0.1),
                       jac=lambda h, c=c: c, method="SLSQP", bounds=[(0, None)] * len(v),
                       constraints=[{"type": "ineq",
                                     "fun": lambda h, w=w: kappa**2 - (w * h * h).sum()}],
                       options={"ftol": 1e-14, "maxiter": 500})
        assert rho(v, w) == pytest.approx(m + res.fun, abs=1e-6)
        assert_envelope_attains(rho, v, w, rho(v, w))


def evar_direct(v, w, alpha):
    """sup_{z > 0} -(1/z) log(E e^{-z Z} / alpha) by a bounded 1-D search over log z."""
    pos = w > 0
    v, w = v[pos], w[pos]
    a = math.log(1.0 / alpha)

    def neg(t):
        z = math.exp(t)
        return (logsumexp(-z * v, b=w) + a) / z

    best = minimize_scalar(neg, bounds=(-12, 12), method="bounded",
                           options={"xatol": 1e-12})
    return max(-best.fun, v.min())  # the supremum approaches min Z from below if degenerate


@pytest.mark.parametrize("alpha", [0.9, 0.5, 0.2, 0.05])
def test_evar_against_direct_1d_maximisation(alpha):
    rho = EVaR(alpha)
    for v, w in small_cases(6):
        value = rho(v, w)
        assert value == pytest.approx(evar_direct(v, w, alpha), abs=1e-7)
        q = assert_envelope_attains(rho, v, w, value)
        kl = np.sum(np.where(q > 0, q * np.log(np.where(q > 0, q, 1) / np.where(w > 0, w, 1)), 0))
        assert kl <= math.log(1 / alpha) + 1e-9


@pytest.mark.parametrize("alpha", [1.0, 0.6, 0.3, 0.1])
def test_var_by_definition(alpha):
    for v, w in small_cases(7):
        order = np.argsort(v)
        c = np.cumsum(w[order])
        brute = v[order][next(i for i in range(len(v)) if c[i] >= alpha - 1e-12)]
        assert VaR(alpha)(v, w) == brute


def test_entropic_and_mean_variance_by_definition():
    for v, w in small_cases(8):
        theta = 0.7
        assert EntropicRisk(theta)(v, w) == pytest.approx(
            -logsumexp(-theta * v, b=w) / theta, abs=1e-10)
        m = (w * v).sum()
        assert MeanVariance(0.3)(v, w) == pytest.approx(m - 0.3 * (w * (v - m) ** 2).sum(),
                                                        abs=1e-10)


def two_point_evar(eps, alpha):
    """EVaR of Z in {0, 1} with weights proportional to (eps, 1), from the dual: the least
    t = q(Z = 1) with KL((1 - t, t) || p) <= log(1/alpha), a 1-D root (brentq)."""
    log_p0, log_p1 = math.log(eps) - math.log1p(eps), -math.log1p(eps)
    a = math.log(1.0 / alpha)

    def kl_minus_a(t):
        low = (1.0 - t) * (math.log1p(-t) - log_p0) if t < 1.0 else 0.0
        return low + (t * (math.log(t) - log_p1) if t > 0.0 else 0.0) - a

    return brentq(kl_minus_a, 0.0, math.exp(log_p1), xtol=1e-300, rtol=1e-15, maxiter=500)


def kl_divergence(q, p):
    pos = q > 0
    return float(np.sum(q[pos] * (np.log(q[pos]) - np.log(p[pos]))))


@pytest.mark.parametrize("alpha", [1e-8, 0.5, 0.999])
def test_evar_when_one_atom_off_the_minimum_holds_almost_all_the_mass(alpha):
    """P(Z = min Z) from 1e-10 down to subnormal weights: the standard deviation is then
    tiny next to the range (the scaled values once overflowed float32, and the tilted
    weights at the root fall below 2^-1000)."""
    v = np.array([0.0, 1.0])
    for k in (10, 30, 55, 61, 66, 68, 70, 80, 150, 250, 300, 305, 310, 320, 323):
        w = np.array([10.0**-k, 1.0])  # (normalised within the 1e-9 tolerance)
        expected = two_point_evar(10.0**-k, alpha)
        value = EVaR(alpha)(v, w)
        assert value == pytest.approx(expected, abs=1e-12), k
        assert 0.0 <= value <= 1.0
        q = EVaR(alpha).envelope(v, w)
        assert q.min() >= 0.0 and q.sum() == pytest.approx(1.0, abs=1e-15)
        assert q[1] == pytest.approx(expected, abs=1e-12), k
        assert kl_divergence(q, w / w.sum()) <= math.log(1.0 / alpha) * (1 + 1e-12) + 1e-12


def test_evar_mass_concentrated_on_a_non_minimal_atom_against_1d_maximisation():
    """Three atoms, the minimal one of weight eps, and a batch in which such rows sit next
    to ordinary ones (each row is solved as if alone)."""
    rng = np.random.default_rng(11)
    v = np.array([0.0, 1.0, 2.0])
    rows, weights = [], []
    for eps in (1e-20, 1e-40, 1e-60, 1e-100, 1e-200):
        for alpha in (1e-8, 0.5, 0.9):
            w = np.array([eps, 0.5, 0.5 - eps])
            assert EVaR(alpha)(v, w) == pytest.approx(evar_direct(v, w, alpha), abs=1e-10)
            q = EVaR(alpha).envelope(v, w)
            assert (q * v).sum() == pytest.approx(EVaR(alpha)(v, w), abs=1e-12)
            assert kl_divergence(q, w) <= math.log(1 / alpha) * (1 + 1e-12) + 1e-12
        rows.append(v)
        weights.append(np.array([eps, 0.5, 0.5 - eps]))
        rows.append(rng.normal(size=3))
        weights.append(rng.dirichlet(np.ones(3)))
    V, W = np.array(rows), np.array(weights)
    alone = np.array([EVaR(0.3)(x, p) for x, p in zip(V, W)])
    np.testing.assert_allclose(EVaR(0.3)(V, W), alone, rtol=0, atol=1e-13)
    q = EVaR(0.3).envelope(V, W)
    np.testing.assert_allclose((q * V).sum(-1), alone, rtol=0, atol=1e-12)
