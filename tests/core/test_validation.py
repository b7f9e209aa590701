"""The declarative parameter validation and the error helpers."""

from __future__ import annotations

from numbers import Integral, Real

import numpy as np
import pytest

from riskrl._validation import (
    InstanceOf,
    Interval,
    Options,
    StrOptions,
    check_observations,
    check_random_state,
    get_params,
    validate_parameter,
    validate_params,
)
from riskrl.errors import (
    InvalidParameterError,
    InvalidParameterTypeError,
    UnknownNameError,
    did_you_mean,
    unknown_name,
)


class _Toy:
    _parameter_constraints = {
        "alpha": [Interval(Real, 0, 1, closed="right")],
        "n": [Interval(Integral, 1, None, closed="left")],
        "kind": [StrOptions({"rbf", "matern"})],
    }

    def __init__(self, alpha=0.5, n=3, kind="rbf"):
        self.alpha = alpha
        self.n = n
        self.kind = kind


@pytest.mark.parametrize(
    ("interval", "value", "ok"),
    [
        (Interval(Real, 0, 1, closed="right"), 1.0, True),
        (Interval(Real, 0, 1, closed="right"), 0.0, False),
        (Interval(Real, 0, 1, closed="right"), 1e-12, True),
        (Interval(Real, 0, 1, closed="left"), 1.0, False),
        (Interval(Real, 0, 1, closed="neither"), 0.5, True),
        (Interval(Real, 0, 1, closed="both"), float("nan"), False),
        (Interval(Real, 0, None, closed="left"), np.float32(3.0), True),
        (Interval(Integral, 1, None, closed="left"), 1, True),
        (Interval(Integral, 1, None, closed="left"), 1.0, False),
        (Interval(Integral, 1, None, closed="left"), np.int64(5), True),
        (Interval(Integral, 1, None, closed="left"), True, False),
        (Interval(Real, 0, None, closed="left"), float("inf"), False),
        (Interval(Real, None, None), -np.inf, False),
        (Interval(Real, None, None), np.float64(-1e308), True),
    ],
)
def test_interval(interval, value, ok):
    assert interval.is_satisfied_by(value) is ok


def test_interval_str():
    assert str(Interval(Real, 0, 1, closed="right")) == "a float in (0, 1]"
    assert str(Interval(Integral, 1, None, closed="left")) == "an int in [1, inf)"
    assert str(Interval(Integral, 1, None, closed="both")) == "an int in [1, inf)"
    assert str(Interval(Real, None, None)) == "a float in (-inf, inf)"


@pytest.mark.parametrize(
    ("params", "exc", "match"),
    [
        ({"alpha": 1.5}, InvalidParameterError, r"'alpha' parameter of _Toy must be a float in \(0, 1\]. Got 1.5"),
        ({"alpha": 0.0}, InvalidParameterError, r"Got 0.0 instead"),
        ({"n": 0}, InvalidParameterError, r"'n' parameter .* an int in \[1, inf\)"),
        ({"kind": "rfb"}, InvalidParameterError, r"Did you mean 'rbf'\?"),
        ({"alpha": [0.1]}, InvalidParameterTypeError, r"'alpha'"),
    ],
)
def test_validate_params_messages(params, exc, match):
    toy = _Toy(**params)
    with pytest.raises(exc, match=match):
        validate_params(toy)


def test_valid_params_pass_and_get_params():
    toy = _Toy(alpha=1.0, n=2, kind="matern")
    validate_params(toy)
    assert get_params(toy) == {"alpha": 1.0, "n": 2, "kind": "matern"}


def test_errors_are_builtin_subclasses():
    assert issubclass(InvalidParameterError, ValueError)
    assert issubclass(InvalidParameterTypeError, TypeError)
    err = unknown_name("risk measure", "cvr", ["cvar", "evar", "mean"])
    assert isinstance(err, UnknownNameError)
    assert "Did you mean 'cvar'?" in str(err)
    assert "cvar, evar, mean" in str(err)
    assert did_you_mean("zzzzzz", ["cvar"]) == ""


def test_validate_parameter_accepts_any_matching_constraint():
    validate_parameter("x", "rbf", [Interval(Real, 0, 1), StrOptions({"rbf"})], "Owner")
    with pytest.raises(InvalidParameterError, match="a float in .* or a str among"):
        validate_parameter("x", "no", [Interval(Real, 0, 1), StrOptions({"rbf"})], "Owner")


def test_check_random_state_reproducible_and_no_global_state():
    a = check_random_state(3).random(4)
    b = check_random_state(3).random(4)
    np.testing.assert_array_equal(a, b)
    gen = np.random.default_rng(1)
    assert check_random_state(gen) is gen
    ss = np.random.SeedSequence(7)
    np.testing.assert_array_equal(
        check_random_state(ss).random(2), np.random.default_rng(np.random.SeedSequence(7)).random(2)
    )
    for bad in (-1, 1.5, "x", True):
        with pytest.raises(InvalidParameterError, match="'seed' parameter"):
            check_random_state(bad)


def test_check_observations_box_and_discrete():
    one = check_observations([0.5, 1.0], "A.act", shape=(2,))
    assert one.shape == (1, 2) and one.dtype == np.float64
    assert check_observations(np.ones((3, 2), dtype=np.float32), "A.act", shape=(2,)).shape == (3, 2)
    for bad, match in [(np.ones(3), r"shape \(2,\) \(or \(N, 2\) for a batch\). Got shape \(3,\)"),
                       (np.ones((2, 2, 2)), "Got shape"), ([0.0, np.nan], "finite"),
                       ([np.inf, 0.0], "finite")]:
        with pytest.raises(InvalidParameterError, match=match):
            check_observations(bad, "A.act", shape=(2,))
    with pytest.raises(InvalidParameterTypeError, match="real numbers"):
        check_observations(np.array(["a", "b"]), "A.act", shape=(2,))
    np.testing.assert_array_equal(check_observations(2, "A.act", n_states=3), [2])
    np.testing.assert_array_equal(check_observations([0, 2.0], "A.act", n_states=3), [0, 2])
    for bad in (3, -1, 1.5, np.nan, True, [[0]]):
        with pytest.raises(InvalidParameterError, match=r"A.act must be a state .*\[0, 2\]"):
            check_observations(bad, "A.act", n_states=3)


def test_an_int_beyond_a_float_gets_the_parameter_message():
    assert Interval(Integral, 1, None, closed="left").is_satisfied_by(10**400) is False
    assert Interval(Real, 0, 1).is_satisfied_by(-(10**400)) is False
    match = r"'n' parameter of X must be an int in \[1, inf\)"
    with pytest.raises(InvalidParameterError, match=match):
        validate_parameter("n", 10**400, [Interval(Integral, 1, None)], "X")


@pytest.mark.parametrize("value", [np.array([0.5]), np.array(0.5), [0.5], {"a": 1}])
def test_options_rejects_unhashable_values(value):
    assert Options((0.5, 1.5)).is_satisfied_by(value) is False
    match = r"'nu' parameter of X must be one of 0\.5, 1\.5"
    with pytest.raises(InvalidParameterError, match=match):
        validate_parameter("nu", value, [Options((0.5, 1.5))], "X")
    assert Options((0.5, 1.5)).is_satisfied_by(np.float64(1.5)) is True


def test_a_str_is_a_wrong_type_where_only_numbers_are_allowed():
    for value in ("0.1", np.str_("0.1"), None, [0.1]):
        with pytest.raises(InvalidParameterTypeError, match="'alpha' parameter of X must be"):
            validate_parameter("alpha", value, [Interval(Real, 0, 1)], "X")
    for value in (1.5, np.float32(2.0), True, np.int64(-1)):  # numbers out of range: a ValueError
        with pytest.raises(InvalidParameterError) as info:
            validate_parameter("alpha", value, [Interval(Real, 0, 1)], "X")
        assert not isinstance(info.value, TypeError)
    # where a str or an instance is allowed too, a wrong str is a wrong value
    for constraints in ([Interval(Real, 0, 1), StrOptions({"auto"})],
                        [Interval(Real, 0, 1), InstanceOf(np.random.Generator)]):
        with pytest.raises(InvalidParameterError) as info:
            validate_parameter("alpha", "0.1", constraints, "X")
        assert not isinstance(info.value, TypeError)


def test_dir_of_lazy_packages_lists_every_public_name():
    """__dir__ returned only the lazily loaded names: ENV_IDS and has_weak_simulator, which
    riskrl.envs defines itself, were missing from dir()."""
    import riskrl.agents
    import riskrl.envs

    for module in (riskrl.envs, riskrl.agents):
        assert set(module.__all__) <= set(dir(module))
    assert {"ENV_IDS", "has_weak_simulator", "RobotNavigationEnv"} <= set(dir(riskrl.envs))


def test_instance_of_names_each_type_once():
    """numpy.bool_ is also called 'bool': the message read 'an instance of bool or bool'."""
    assert str(InstanceOf((bool, np.bool_))) == "an instance of bool"
    assert str(InstanceOf((int, np.integer))) == "an instance of int or integer"


def test_check_state_asks_for_one_state():
    """An out-of-range state passed to act was told it could be 'a 1-d array of them', which
    act then refused."""
    from riskrl._validation import check_observations, check_state

    with pytest.raises(InvalidParameterError, match=r"must be a state \(an int\) in \[0, 2\]\. "
                                                    r"Got 7\.$"):
        check_state(7, 3, "X.act")
    with pytest.raises(InvalidParameterError, match=r"in \[0, 2\], or a 1-d array of them"):
        check_observations([7], "X.q_values", n_states=3)
    assert check_state(np.int64(2), 3, "X.act") == 2
