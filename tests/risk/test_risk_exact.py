"""Exact values on hand-made weighted atoms (ties, fractional boundary atom, zero weights),
EVaR's degenerate case, magnitude 1e6, broadcasting, and the string form / value-object API."""

from __future__ import annotations

import math

import numpy as np
import pytest
from risk_cases import ALL_MEASURES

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
    risk_measure,
)

# sorted: 1 (0.2), 1 (0.4), 2 (0.3), 3 (0.1) -- a tie at the bottom
V = np.array([3.0, 1.0, 2.0, 1.0])
W = np.array([0.1, 0.2, 0.3, 0.4])


def test_cvar_fractional_boundary_atom_and_ties():
    assert CVaR(0.7)(V, W) == pytest.approx((0.6 * 1 + 0.1 * 2) / 0.7, abs=1e-15)
    assert CVaR(0.5)(V, W) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(CVaR(0.7).envelope(V, W), [0, 0.2 / 0.7, 0.1 / 0.7, 0.4 / 0.7],
                               atol=1e-15)
    # equally weighted: mass 0.3 of 4 atoms = 1.2 atoms -> lowest atom + 0.2 of the next
    assert CVaR(0.3)(np.array([4.0, 1.0, 3.0, 2.0])) == pytest.approx(1.4 / 1.2, abs=1e-15)
    np.testing.assert_allclose(CVaR(0.3).envelope(np.array([4.0, 1.0, 3.0, 2.0])),
                               [0, 1 / 1.2, 0, 0.2 / 1.2], atol=1e-15)


def test_var_boundaries():
    assert VaR(0.6)(V, W) == 1.0  # c = 0.6 reaches alpha exactly at the tied atoms
    assert VaR(0.6000001)(V, W) == 2.0
    assert VaR(0.9)(V, W) == 2.0 and VaR(0.95)(V, W) == 3.0
    assert VaR(0.1)(np.arange(10.0)) == 0.0  # c_1 = 1/10 = alpha
    assert VaR(0.2)(np.arange(10.0)[::-1]) == 1.0


def test_zero_weight_atoms_are_ignored():
    v = np.array([-1e9, 1.0, 2.0, 1e9])
    w = np.array([0.0, 0.5, 0.5, 0.0])
    ref = np.array([1.0, 2.0])
    for rho in ALL_MEASURES:
        assert rho(v, w) == pytest.approx(rho(ref), abs=1e-12), rho
        if rho.is_coherent:
            q = rho.envelope(v, w)
            assert q[0] == 0.0 and q[3] == 0.0, rho
    assert WorstCase()(v, w) == 1.0


def test_evar_degenerate_case_returns_the_min():
    v = np.array([0.0, 0.0, 1.0, 2.0])  # P(Z = min Z) = 0.5
    for alpha in (0.5, 0.3, 1e-6):
        assert EVaR(alpha)(v) == 0.0
        np.testing.assert_array_equal(EVaR(alpha).envelope(v), [0.5, 0.5, 0, 0])
    w = np.array([0.1, 0.3, 0.6, 0.0])
    assert EVaR(0.4)(v, w) == 0.0 and EVaR(0.41)(v, w) > 0.0
    # continuity just above the degenerate level, and the envelope stays feasible
    for alpha in (0.5 + 1e-9, 0.5 + 1e-6, 0.55):
        value = EVaR(alpha)(v)
        assert 0.0 < value <= CVaR(alpha)(v)
        q = EVaR(alpha).envelope(v)
        kl = float(np.sum(np.where(q > 0, q * np.log(np.where(q > 0, q, 1) / 0.25), 0)))
        assert kl <= math.log(1 / alpha) + 1e-9
        assert (q * v).sum() == pytest.approx(value, abs=1e-9)
    assert EVaR(0.5 + 1e-9)(v) < 1e-6


def test_evar_degenerate_when_p_min_rounds_one_ulp_below_alpha():
    """P(Z = min Z) = alpha exactly, but count * (1 / n) or renormalised weights put it one
    ulp below alpha: EVaR is still min Z (it was NaN), with the envelope on the minima."""
    for n, c in ((70, 7), (110, 11), (140, 14)):  # 7 * (1 / 70) < 0.1
        v = np.r_[np.zeros(c), np.ones(n - c)]
        assert EVaR(c / n)(v) == 0.0
        np.testing.assert_allclose(EVaR(c / n).envelope(v), np.r_[np.full(c, 1 / c), np.zeros(n - c)])
    v = np.r_[0.0, 0.0, np.arange(1, 19.0)]
    w = np.full(20, 1 / 20)  # sums to 1 + 2e-16: renormalised
    assert EVaR(0.1)(v, w) == 0.0
    np.testing.assert_allclose(EVaR(0.1).envelope(v, w)[:3], [0.5, 0.5, 0.0])
    assert EVaR(0.05000000000000001)([0.0, 1.0], [0.05, 0.95]) == 0.0
    n_bad = 0  # every tie count c of n <= 60 atoms, alpha = c / n
    for n in range(2, 61):
        for c in range(1, n):
            n_bad += EVaR(c / n)(np.r_[np.zeros(c), np.arange(1.0, n - c + 1)]) != 0.0
    assert n_bad == 0


def test_evar_of_subnormal_magnitude_values():
    """EVaR(c Z) = c EVaR(Z): values of order 1e-310 (1 / sigma overflows) are rescaled."""
    x = np.random.default_rng(3).normal(size=5)
    ref = EVaR(0.3)(x)
    assert EVaR(0.3)(1e-310 * x) / 1e-310 == pytest.approx(ref, rel=1e-12)
    np.testing.assert_allclose(EVaR(0.3).envelope(1e-310 * x), EVaR(0.3).envelope(x), rtol=1e-12)
    rows = np.stack([1e-310 * x, x, 1e-300 * x])  # one block, rows of every magnitude
    np.testing.assert_allclose(EVaR(0.3)(rows) / [1e-310, 1.0, 1e-300], ref, rtol=1e-12)
    w = np.r_[0.0, np.full(4, 0.25)]  # a zero-weight atom of large value is ignored
    got = EVaR(0.3)(np.r_[1e300, 1e-310 * x[1:]], w) / 1e-310
    assert got == pytest.approx(EVaR(0.3)(x[1:]), rel=1e-12)


def test_entropic_risk_small_theta_keeps_every_digit():
    """rho -> E Z as theta -> 0, never above it (log(E e^t) used to cancel: 3e-5 off at
    theta = 1e-12, above the mean at 1e-14)."""
    v = np.random.default_rng(0).normal(size=1000)
    mean = v.mean()
    var = v.var()
    for theta in (1e-14, 1e-12, 1e-9, 1e-6):
        rho = EntropicRisk(theta)(v)
        assert rho <= mean
        # rho = mean - theta var / 2 + O(theta^2)
        assert rho == pytest.approx(mean - theta * var / 2, abs=1e-15 + theta**2 * 10)
    # large theta with a tiny minimal weight: -log(p_min) / theta (no loss of p_min)
    assert EntropicRisk(1e3)([0.0, 1.0], [1e-20, 1 - 1e-20]) == pytest.approx(
        -math.log(1e-20 + (1 - 1e-20) * math.exp(-1e3)) / 1e3, rel=1e-12)


def test_means_of_atoms_near_float_max():
    v = np.array([1e308, 1.5e308])  # finite, but their sum overflows
    assert Expectation()(v) == 1.25e308 == Expectation()(v, [0.5, 0.5])
    assert MeanSemideviation(1.0, 2.0)(v) == pytest.approx(MeanSemideviation(1.0, 2.0)(v, [0.5, 0.5]))
    # closed form: 1.25e308 - sqrt(0.5 * 0.25e308^2) = 1.25e308 - 0.25e308 / sqrt(2)
    assert MeanSemideviation(1.0, 2.0)(v) == pytest.approx(1.25e308 - 0.25e308 / math.sqrt(2),
                                                           rel=1e-14)


def test_cvar_tail_mass_exact_for_alpha_far_below_an_ulp_of_the_weights():
    """A weight of 0.3 beside one of 1e-13 used to lose ulps of 0.3 in cumsum - p: 2.4e-5
    off at alpha = 1e-12, and 25 off after a shift of 1e6 (translation equivariance)."""
    v, w = np.array([-1.0, 1.0, 2.0]), np.array([1e-13, 0.3, 0.7 - 1e-13])
    rho = CVaR(1e-12)
    # mass 1e-13 at -1, the remaining 9e-13 at 1: (-1e-13 + 9e-13) / 1e-12 = 0.8
    assert rho(v, w) == pytest.approx(0.8, rel=1e-12)
    assert rho.envelope(v, w).sum() == pytest.approx(1.0, abs=1e-15)
    assert rho(v + 1e6, w) - 1e6 == pytest.approx(0.8, abs=1e-6)
    assert rho([-1.0, 1.0], [1e-15, 1 - 1e-15]) == pytest.approx(0.998, rel=1e-12)
    u = np.random.default_rng(0).normal(size=10**6)  # equal weights: exact masses
    assert CVaR(0.5).envelope(u).sum() == pytest.approx(1.0, abs=1e-14)


def test_cvar_evar_meanvariance_near_the_ends_of_float64():
    """Finite atoms whose sums (CVaR), ranges (EVaR) or squares (MeanVariance) leave
    float64's range, or whose range is near its bottom: the value, never inf or NaN."""
    big = np.array([1.7e308] * 3 + [1e308])
    assert CVaR(0.9)(np.array([1e308, 1e308])) == 1e308
    assert CVaR(0.5)(big) == pytest.approx(1.35e308) and CVaR(1.0)(big) == pytest.approx(1.525e308)
    assert CVaR(0.5)(-big) == -1.7e308
    wide = np.array([-1e308, 0.0, 1e308])  # max - min overflows
    assert EVaR(0.5)(wide) == pytest.approx(1e308 * EVaR(0.5)([-1.0, 0.0, 1.0]), rel=1e-12)
    assert EVaR(1.0)(wide) == 0.0 and EVaR(1.0)(big) == pytest.approx(1.525e308)
    np.testing.assert_allclose(EVaR(1.0).envelope([-1.7e308, 1.7e308]), [0.5, 0.5])
    # a range of 2e-300 with a tiny weight: the moments underflowed (NaN)
    w = np.array([1 - 1e-24, 1e-24])
    assert EVaR(0.5)([1e-300, -1e-300], w) == pytest.approx(
        1e-300 * EVaR(0.5)([1.0, -1.0], w), rel=1e-12, abs=0)
    np.testing.assert_allclose(EVaR(0.5).envelope([1e-300, -1e-300], w),
                               EVaR(0.5).envelope([1.0, -1.0], w), rtol=1e-12)
    assert MeanVariance(0.0)([1e300, -1e300]) == 0.0  # lam = 0: the mean (not 0 * inf)
    assert MeanVariance(1.0)([1e200, 0.0], [0.0, 1.0]) == 0.0  # zero weight: ignored
    assert MeanVariance(1.0)([1e300, -1e300]) == -np.inf  # its limit: -1e600


def test_no_overflow_at_magnitude_1e6():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 30)) * 1e6
    for rho in ALL_MEASURES:
        assert np.all(np.isfinite(rho(v))), rho
        if rho.is_coherent:  # positive homogeneity, at this magnitude too
            np.testing.assert_allclose(rho(v), 1e6 * rho(v / 1e6), rtol=1e-10, err_msg=repr(rho))
    assert EntropicRisk(1.0)(np.array([-1e6, 0.0])) == pytest.approx(-1e6 + math.log(2), rel=1e-15)
    assert EntropicRisk(1.0)(np.array([0.0, 1e6])) == pytest.approx(math.log(2), rel=1e-12)
    x = rng.normal(size=(20, 30))
    for rho in (EVaR(0.1), EVaR(0.5), MeanSemideviation(0.5, 8.0), WangTransform(1.0)):
        np.testing.assert_allclose(rho(1e6 * x), 1e6 * rho(x), rtol=1e-10)


def test_weights_broadcast_against_values():
    """One vector of next-state values against a batch of transition kernels."""
    rng = np.random.default_rng(1)
    values = rng.normal(size=5)
    kernels = rng.dirichlet(np.ones(5), size=(3, 4))
    out = CVaR(0.3)(values, kernels)
    assert out.shape == (3, 4)
    assert out[2, 1] == CVaR(0.3)(values, kernels[2, 1])
    assert CVaR(0.3).envelope(values, kernels).shape == (3, 4, 5)


def test_integer_and_list_input():
    assert CVaR(0.5)([1, 2, 3, 4]) == 1.5
    assert isinstance(Expectation()([1, 2]), np.floating)


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("mean", Expectation()), ("expectation", Expectation()), ("cvar:0.1", CVaR(0.1)),
        (" CVaR : 0.25 ", CVaR(0.25)), ("es:0.2", CVaR(0.2)), ("evar:0.05", EVaR(0.05)),
        ("var:0.1", VaR(0.1)), ("worst", WorstCase()), ("min", WorstCase()),
        ("wang:0.75", WangTransform(0.75)), ("power:0.5", PowerDistortion(0.5)),
        ("semidev:0.5", MeanSemideviation(0.5)), ("semidev:0.5:2", MeanSemideviation(0.5, 2)),
        ("entropic:2", EntropicRisk(2.0)), ("meanvar:0.1", MeanVariance(0.1)),
    ],
)
def test_risk_strings(spec, expected):
    rho = risk_measure(spec)
    assert rho == expected and type(rho) is type(expected)
    assert risk_measure(rho.spec_string()) == rho
    assert risk_measure(rho) is rho


def test_spec_strings_and_reprs():
    assert CVaR(0.1).spec_string() == "cvar:0.1"
    assert MeanSemideviation(0.5).spec_string() == "semidev:0.5"
    assert MeanSemideviation(0.5, 2).spec_string() == "semidev:0.5:2.0"
    assert Expectation().spec_string() == "mean"
    assert repr(CVaR(0.1)) == "CVaR(alpha=0.1)"
    assert repr(MeanSemideviation(0.5, 2)) == "MeanSemideviation(kappa=0.5, order=2.0)"
    assert CVaR(np.float64(0.1)) == CVaR(0.1) != CVaR(0.2)
    assert CVaR(0.1) != VaR(0.1)
    assert len({CVaR(0.1), CVaR(0.1), EVaR(0.1)}) == 2
    assert CVaR(0.1).get_params() == {"alpha": 0.1}
    third = 1 / 3
    assert risk_measure(CVaR(third).spec_string()).alpha == third  # exact round trip


def test_cvar_of_a_subnormal_tail_is_the_lowest_atom():
    """alpha * |v| subnormal: CVaR(5e-324) gave -1.0 for a minimum of -1.37 (and values below
    the minimum at 1e-320); a tail within the lowest atom is that atom, exactly."""
    from riskrl.risk import CVaR

    v, w = np.array([-1.37, 0.5, 2.0]), np.array([0.2, 0.3, 0.5])
    for alpha in (5e-324, 1e-320, 1e-310, 1e-300, 1e-17):
        assert CVaR(alpha)(v, w) == -1.37
        assert CVaR(alpha)(v) == -1.37
        assert float(CVaR(alpha).envelope(v, w) @ v) == -1.37
    # weighted, an ordinary alpha within the lowest atom's weight: -3.1000000000000005 before
    rng = np.random.default_rng(0)
    assert CVaR(0.1)(np.array([-3.1, 0.5, 2.0]), w) == -3.1
    for _ in range(200):
        x = rng.normal(size=5)
        p = rng.dirichlet(np.ones(5))
        a = p[np.argmin(x)] * rng.random()
        assert CVaR(a)(x, p) == x.min() and CVaR(a / 5)(x) == x.min()
    tiny = np.array([-3.649087780262811e-300, 1e-300])
    assert CVaR(1e-17)(tiny) == tiny[0]
    assert CVaR(0.3)(v) == pytest.approx(-1.37, abs=0)  # (0.9 atoms: still the lowest)
    assert CVaR(0.5)(v) == pytest.approx((-1.37 + 0.5 * 0.5) / 1.5, rel=1e-15)


def test_no_stray_warning_near_the_float64_range():
    import warnings

    from riskrl.risk import Expectation, MeanSemideviation

    x = np.random.default_rng(0).normal(size=1000) * 2e307
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert Expectation()(x) == pytest.approx(2e307 * (x / 2e307).mean(), rel=1e-13)
        assert MeanSemideviation(0.5)(x) == pytest.approx(
            2e307 * MeanSemideviation(0.5)(x / 2e307), rel=1e-12)
