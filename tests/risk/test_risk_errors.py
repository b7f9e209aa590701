"""Bad parameters and bad input raise clear errors naming the parameter (parametrized)."""

from __future__ import annotations

import numpy as np
import pytest

from riskrl.errors import InvalidParameterError, InvalidParameterTypeError, UnknownNameError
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
    risk_measure,
)


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: CVaR(1.5), r"The 'alpha' parameter of CVaR must be a float in \(0, 1\]\. Got 1\.5"),
        (lambda: CVaR(0), r"'alpha' parameter of CVaR must be a float in \(0, 1\]\. Got 0\.0"),
        (lambda: CVaR(-0.1), r"'alpha' parameter of CVaR .* Got -0\.1"),
        (lambda: CVaR(float("nan")), r"'alpha' parameter of CVaR .* Got nan"),
        (lambda: CVaR("0.1"), r"'alpha' parameter of CVaR .* Got '0\.1'"),
        (lambda: CVaR(True), r"'alpha' parameter of CVaR"),
        (lambda: EVaR(0.0), r"'alpha' parameter of EVaR must be a float in \(0, 1\]"),
        (lambda: VaR(2), r"'alpha' parameter of VaR must be a float in \(0, 1\]"),
        (lambda: WangTransform(-1), r"'lam' parameter of WangTransform must be a float in \[0, inf\)"),
        (lambda: PowerDistortion(1.5), r"'gamma' parameter of PowerDistortion .* \(0, 1\]"),
        (lambda: MeanSemideviation(1.5), r"'kappa' parameter of MeanSemideviation .* \[0, 1\]"),
        (lambda: MeanSemideviation(0.5, 0.5), r"'order' parameter of MeanSemideviation .* \[1, inf\)"),
        (lambda: EntropicRisk(0), r"'theta' parameter of EntropicRisk .* \(0, inf\)"),
        (lambda: MeanVariance(-1), r"'lam' parameter of MeanVariance .* \[0, inf\)"),
        (lambda: Distortion("sqrt"), r"'g' parameter of Distortion must be a callable"),
        (lambda: Distortion(lambda u: 2 * u), r"g\(0\) = 0 and g\(1\) = 1\. Got g\(0\) = 0\.0 "
                                              r"and g\(1\) = 2\.0"),
        # NaN values were reported as a shape error naming the right shape
        (lambda: Distortion(lambda u: np.where(u > 0.5, np.nan, u)),
         r"must be finite on \[0, 1\]\. Got g\(0\.501\) = nan"),
        (lambda: Distortion(lambda u: 0.5), r"same shape"),
        (lambda: Distortion(lambda u: np.sin(3 * u) / np.sin(3)), r"non-decreasing"),
        (lambda: Distortion(lambda u: u.nosuch), r"vectorised function .* AttributeError"),
    ],
)
def test_bad_parameters(build, match):
    with pytest.raises((InvalidParameterError, InvalidParameterTypeError), match=match):
        build()


@pytest.mark.parametrize(
    ("build", "exc", "match"),
    [
        (lambda: CVaR("0.1"), InvalidParameterTypeError,
         r"'alpha' parameter of CVaR must be a float in \(0, 1\]\. Got '0\.1'"),
        (lambda: EVaR(None), InvalidParameterTypeError, r"'alpha' parameter of EVaR"),
        (lambda: CVaR(10**400), InvalidParameterError,
         r"'alpha' parameter of CVaR must be a float in \(0, 1\]\. Got 1000"),
        (lambda: MeanSemideviation(0.5, 10**400), InvalidParameterError,
         r"'order' parameter of MeanSemideviation .* \[1, inf\)"),
        (lambda: CVaR(1.5), InvalidParameterError, r"'alpha' parameter of CVaR"),
    ],
)
def test_bad_parameter_error_types(build, exc, match):
    """A str where a number is due is a TypeError; a number out of range (an int too large
    for a float too) a ValueError."""
    with pytest.raises(exc, match=match) as info:
        build()
    if exc is InvalidParameterError:
        assert not isinstance(info.value, TypeError)


V = np.array([[1.0, 2.0, 3.0], [0.0, -1.0, 5.0]])
W = np.array([[0.2, 0.3, 0.5], [0.6, 0.2, 0.2]])


@pytest.mark.parametrize("rho", [CVaR(0.2), EVaR(0.2), VaR(0.2), MeanVariance(1.0)], ids=repr)
@pytest.mark.parametrize(
    ("values", "weights", "kwargs", "match"),
    [
        (np.where(V == 2, np.nan, V), None, {}, r"'values' passed to .* must be finite\. Got 1 NaN and 0 infinite"),
        (np.where(V == 5, np.inf, V), W, {}, r"'values' .* must be finite\. Got 0 NaN and 1 infinite"),
        (np.where(V == 0, -np.inf, V), None, {}, r"'values' .* must be finite"),
        (V, np.where(W == 0.3, np.nan, W), {}, r"'weights' .* must be finite"),
        (V, W * [[1, -1, 1], [1, 1, 1]], {}, r"'weights' .* must be non-negative\. Got a weight of -0\.3"),
        (V, W * 1.01, {}, r"'weights' .* must sum to 1 along axis -1 \(within 1e-09\)\. Got a sum of 1\.01"),
        (V, W[:, :2], {}, r"'weights' .* must have the shape of 'values' \(2, 3\) .* Got shape \(2, 2\)"),
        (V, None, {"axis": 2}, r"'axis' parameter of .* must be in \[-2, 1\] .* Got 2"),
        (V, None, {"axis": 1.0}, r"'axis' parameter of .* must be an int"),
        (np.zeros((2, 0)), None, {}, r"'values' .* at least one atom"),
        (3.0, None, {}, r"'values' .* at least one dimension"),
        (np.array(["a", "b"]), None, {}, r"'values' .* array of real numbers\. Got an array of dtype <U1"),
        (np.array([1 + 1j]), None, {}, r"'values' .* array of real numbers"),
    ],
)
def test_bad_input(rho, values, weights, kwargs, match):
    with pytest.raises((InvalidParameterError, InvalidParameterTypeError), match=match):
        rho(values, weights, **kwargs)


def test_weights_within_tolerance_are_renormalised():
    w = W * (1 + 5e-10)
    np.testing.assert_allclose(CVaR(0.2)(V, w), CVaR(0.2)(V, W), rtol=1e-15)
    tiny_negative = np.array([0.5, 0.5 + 1e-13, -1e-13])
    assert CVaR(0.5)(np.array([1.0, 2.0, -100.0]), tiny_negative) == pytest.approx(1.0, abs=1e-12)


def test_float32_weights_sum_to_one_within_their_precision():
    """A float32 softmax sums to 1 only to float32 precision (the check used to reject every
    float32 weight vector: its tolerance was 1e-9, below float32's rounding)."""
    assert CVaR(0.1)(np.arange(10.0), np.full(10, 0.1, np.float32)) == 0.0
    x = np.random.default_rng(0).normal(size=10_000).astype(np.float32)
    w = np.exp(x) / np.exp(x).sum()
    assert w.dtype == np.float32 and abs(float(w.astype(np.float64).sum()) - 1) > 1e-9
    v = np.random.default_rng(1).normal(size=10_000)
    w64 = w.astype(np.float64) / w.astype(np.float64).sum()
    assert CVaR(0.2)(v, w) == pytest.approx(CVaR(0.2)(v, w64), rel=1e-14)
    with pytest.raises(InvalidParameterError, match=r"must sum to 1 .* Got a sum of 1\.1"):
        CVaR(0.1)([1.0, 2.0], np.array([0.5, 0.6], np.float32))
    with pytest.raises(InvalidParameterError, match=r"must sum to 1 .*\(within 1e-09\)"):
        CVaR(0.1)([1.0, 2.0], np.array([0.5, 0.5 + 1e-8]))  # float64 keeps its 1e-9


@pytest.mark.parametrize(("values", "weights", "name"), [
    ([[1.0, 2.0], [3.0]], None, "values"),
    ([1.0, 2.0], [[0.5], [0.25, 0.25]], "weights"),
])
def test_ragged_input_names_the_parameter(values, weights, name):
    with pytest.raises(InvalidParameterError, match=rf"The '{name}' passed to .* rectangular array"):
        CVaR(0.1)(values, weights)


def test_int_beyond_float_range_names_the_parameter():
    with pytest.raises(InvalidParameterTypeError, match=r"The 'values' .* array of real numbers"):
        CVaR(0.1)([10**400, 1])


@pytest.mark.parametrize(
    ("spec", "error", "match"),
    [
        ("cvr:0.1", UnknownNameError,
         r"Unknown risk measure 'cvr:0\.1'\. Did you mean 'cvar'\? Valid forms are: mean, cvar:ALPHA, var:ALPHA, worst, evar:ALPHA, wang:LAM"),
        ("entropy:1", UnknownNameError, r"Did you mean 'entropic'\?.*meanvar:LAM"),
        ("cvar", InvalidParameterError, r"'cvar' must have the form 'cvar:ALPHA' \(1 parameter\)\. Got 0"),
        ("mean:1", InvalidParameterError, r"'mean:1' must have the form 'mean'"),
        ("semidev:0.5:2:3", InvalidParameterError, r"form 'semidev:KAPPA\[:ORDER\]'"),
        ("cvar:abc", InvalidParameterError, r"The 'alpha' of the risk measure 'cvar:abc' must be a number .* Got 'abc'"),
        ("cvar:1.5", InvalidParameterError, r"The 'alpha' parameter of CVaR must be a float in \(0, 1\]"),
        ("wang:-2", InvalidParameterError, r"'lam' parameter of WangTransform"),
        (42, InvalidParameterTypeError, r"string such as 'cvar:0\.1' or a RiskMeasure\. Got 42 of type int"),
    ],
)
def test_bad_risk_strings(spec, error, match):
    with pytest.raises(error, match=match):
        risk_measure(spec)


@pytest.mark.parametrize("rho", [VaR(0.1), EntropicRisk(1.0), MeanVariance(1.0),
                                 Distortion(np.square)], ids=repr)
def test_envelope_of_a_non_coherent_measure(rho):
    with pytest.raises(InvalidParameterTypeError, match=r"is not coherent, so it has no risk envelope"):
        rho.envelope(V)


def test_custom_distortion_has_no_string_form():
    with pytest.raises(InvalidParameterTypeError, match="custom distortion and has no string form"):
        Distortion(np.sqrt).spec_string()


def test_mildly_convex_distortion_is_not_coherent():
    """g'' = 8e-4 > 0: convex, so super-additivity fails (the check read second differences
    up to 1e-9 on its 1e-3 grid as concave, i.e. curvatures up to 1e-3)."""
    convex = Distortion(lambda u: u - 4e-4 * u * (1 - u))
    assert not convex.is_coherent
    assert convex(np.array([0.0, 1.0])) > 0.5  # above the mean: not risk averse
    assert Distortion(lambda u: u + 4e-4 * u * (1 - u)).is_coherent  # concave
    assert Distortion(lambda u: u).is_coherent and WangTransform(1e-6).is_coherent


def test_measures_are_immutable_after_construction():
    """A value object: setting alpha afterwards used to skip validation (alpha = 2 was kept)
    and change the hash of a measure already used as a key."""
    rho = CVaR(0.1)
    with pytest.raises(AttributeError, match=r"CVaR is immutable: its 'alpha' cannot be set .* CVaR\(alpha=2\.0\)"):
        rho.alpha = 2.0
    assert rho.alpha == 0.1 and rho == CVaR(0.1) and hash(rho) == hash(CVaR(0.1))
    with pytest.raises(AttributeError, match=r"immutable"):
        WangTransform(0.5).lam = -1.0
    with pytest.raises(AttributeError, match=r"immutable"):
        Distortion(lambda u: u).g = None
    import copy
    import pickle

    assert copy.deepcopy(rho) == rho and pickle.loads(pickle.dumps(EVaR(0.2))) == EVaR(0.2)


def test_weights_summing_below_one_are_rejected():
    """The sum check is two-sided: weights summing to 0.5 are an error, not renormalised."""
    with pytest.raises(InvalidParameterError, match=r"must sum to 1 .* Got a sum of 0\.5 instead"):
        CVaR(0.5)([1.0, 2.0], weights=[0.25, 0.25])
    with pytest.raises(InvalidParameterError, match=r"Got a sum of 0\.9"):
        CVaR(0.2)(V, W * 0.9)


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("ES:0.1", CVaR(0.1)),
        ("es:0.1", CVaR(0.1)),
        (" Es : 0.25 ", CVaR(0.25)),
        ("CVaR:0.1", CVaR(0.1)),
        ("Mean-Variance:2", MeanVariance(2.0)),
        ("SemiDeviation:0.5:2", MeanSemideviation(0.5, 2.0)),
    ],
)
def test_risk_string_names_and_aliases_are_case_insensitive(spec, expected):
    assert risk_measure(spec) == expected


def test_alias_lookup_for_mean_and_worst():
    from riskrl.risk import Expectation, WorstCase

    for spec in ("EXPECTATION", "Neutral", "mean"):
        assert risk_measure(spec) == Expectation()
    for spec in ("MIN", "WorstCase", "Worst-Case", "worst"):
        assert risk_measure(spec) == WorstCase()
