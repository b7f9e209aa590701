"""The documented recipe for a user's own risk measure (RiskMeasure's docstring) runs as
written and gives a measure the conformance checks and the learners accept."""

from __future__ import annotations

import doctest
import json
import subprocess
import sys
import textwrap
from numbers import Real
from pathlib import Path

import numpy as np
import pytest

import riskrl.risk._base as base_module
from riskrl.errors import InvalidParameterError, UnknownNameError
from riskrl.risk import (
    CVaR,
    Expectation,
    Interval,
    RiskMeasure,
    check_risk_measure,
    registered_measures,
    risk_measure,
)


def test_the_recipe_in_the_docstring_runs():
    finder = doctest.DocTestFinder()
    tests = [t for t in finder.find(base_module) if t.name.endswith("RiskMeasure")]
    assert tests and tests[0].examples, "RiskMeasure's docstring lost its example"
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for test in tests:
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0 and result.attempted == 6, result
    assert RiskMeasure.__doc__ and "_value(v, w, owner)" in RiskMeasure.__doc__


# --- a user's measure with its own string form (registered by _spec_name) ------------------

MODULE = '''
from numbers import Real
from riskrl.risk import CVaR, Expectation, Interval, RiskMeasure

class CVaRMean(RiskMeasure):
    """lam CVaR_alpha + (1 - lam) E: coherent (a convex combination)."""
    _parameter_constraints = {"alpha": [Interval(Real, 0, 1, closed="right")],
                              "lam": [Interval(Real, 0, 1, closed="both")]}
    _spec_name = "{name}"

    def __init__(self, alpha, lam=0.5):
        self.alpha, self.lam = alpha, lam
        self._validate()

    def _value(self, v, w, owner):
        return self.lam * CVaR(self.alpha)(v, w) + (1 - self.lam) * Expectation()(v, w)

    def _envelope(self, v, w, owner):
        return (self.lam * CVaR(self.alpha).envelope(v, w)
                + (1 - self.lam) * Expectation().envelope(v, w))
'''


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """An importable module ``riskrl_user_measure_<n>`` defining CVaRMean under a fresh name."""
    names = []

    def make(name: str) -> str:
        module = f"riskrl_user_measure_{name}"
        (tmp_path / f"{module}.py").write_text(MODULE.replace("{name}", name))
        names.append((module, name))
        return module

    monkeypatch.syspath_prepend(str(tmp_path))
    yield make
    for module, name in names:
        sys.modules.pop(module, None)
        base_module._REGISTRY.pop(name, None)


def _cvar_mean(alpha, lam, v):
    """The same measure by hand: lam * (mean of the k lowest) + (1 - lam) * mean."""
    k = int(alpha * v.shape[-1])
    return lam * np.sort(v, axis=-1)[..., :k].mean(-1) + (1 - lam) * v.mean(-1)


def test_module_form_imports_the_module_and_builds_the_measure(user_module):
    module = user_module("cvarmean_a")
    assert "cvarmean_a" not in registered_measures()
    rho = risk_measure(f"{module}:cvarmean_a:0.2:0.25")  # imports the module first
    assert type(rho).__name__ == "CVaRMean" and (rho.alpha, rho.lam) == (0.2, 0.25)
    assert "cvarmean_a" in registered_measures()
    # its string form names the module, so that a fresh process can import it
    assert rho.spec_string() == f"{module}:cvarmean_a:0.2:0.25"
    assert risk_measure(f"{module}:cvarmean_a:0.2").spec_string() == f"{module}:cvarmean_a:0.2"
    assert risk_measure("cvarmean_a:0.2:0.25") == rho  # bare name once defined
    check_risk_measure(rho, np.random.default_rng(0))  # the string round trip included
    v = np.random.default_rng(1).normal(size=(7, 10))
    np.testing.assert_allclose(rho(v), _cvar_mean(0.2, 0.25, v), rtol=1e-14)


def test_string_form_errors_name_the_form_and_the_module(user_module):
    module = user_module("cvarmean_b")
    with pytest.raises(InvalidParameterError, match=r"form 'cvarmean_b:ALPHA:LAM' \(1 to 2"):
        risk_measure(f"{module}:cvarmean_b")
    with pytest.raises(InvalidParameterError, match="'alpha' of the risk measure"):
        risk_measure("cvarmean_b:x")
    with pytest.raises(InvalidParameterError, match="'alpha' parameter of CVaRMean"):
        risk_measure("cvarmean_b:1.5")
    with pytest.raises(UnknownNameError, match=f"Module '{module}' was imported but registers "
                                               "no measure 'nope'"):
        risk_measure(f"{module}:nope:0.1")
    with pytest.raises(UnknownNameError, match="Did you mean 'cvarmean_b'"):
        risk_measure("cvarmean_c:0.1")
    with pytest.raises(UnknownNameError, match="Did you mean 'cvar'"):  # not a module either
        risk_measure("cvr:0.1")


def test_registration_names_and_collisions(user_module):
    module = user_module("cvarmean_d")
    first = type(risk_measure(f"{module}:cvarmean_d:0.5"))

    def define(name, module="elsewhere"):
        return type("Other", (base_module.RiskMeasure,), {"_spec_name": name,
                                                        "__module__": module})

    with pytest.raises(InvalidParameterError, match="one of riskrl's own measures"):
        define("cvar")
    with pytest.raises(InvalidParameterError, match="one of riskrl's own measures"):
        define("es")  # an alias
    for bad in ("", "Mix", "a:b", "a b"):
        with pytest.raises(InvalidParameterError, match="_spec_name must be a non-empty "
                                                        "lower-case"):
            define(bad)
    with pytest.raises(TypeError, match="_spec_name must be a str"):
        define(3)
    # a subclass inherits the name without taking it over
    type("Sub", (first,), {"__module__": "elsewhere"})
    assert registered_measures()["cvarmean_d"] is first
    # a redefinition of the same class (a re-run notebook cell) replaces it silently; another
    # class (e.g. the same module imported under a second name) replaces it with a warning
    again = type("CVaRMean", (base_module.RiskMeasure,), {
        "_spec_name": "cvarmean_d", "__module__": first.__module__, "__qualname__": "CVaRMean"})
    assert registered_measures()["cvarmean_d"] is again
    with pytest.warns(UserWarning, match=f"'cvarmean_d' of {module}.CVaRMean now builds "
                                         "pkg.riskrl_user_measure_cvarmean_d.Other"):
        other = define("cvarmean_d", module=f"pkg.{module}")
    assert registered_measures()["cvarmean_d"] is other


def test_only_a_form_that_builds_the_measure_back_is_a_string_form(user_module):
    """A subclass's inherited _spec_name rebuilt its parent (a saved agent reloaded as the
    parent, silently); an int parameter came back as a float the constraint refuses (the
    saved agent could not be loaded at all)."""
    from numbers import Integral

    from riskrl.errors import InvalidParameterTypeError

    module = user_module("cvarmean_f")
    parent = type(risk_measure(f"{module}:cvarmean_f:0.2"))
    child = type("Child", (parent,), {"__module__": module})(0.2)
    with pytest.raises(InvalidParameterTypeError, match="has no string form .* a subclass "
                                                        "needs its own _spec_name"):
        child.spec_string()
    mine = type("MyCVaR", (CVaR,), {"__module__": module})(0.2)  # (a subclass of riskrl's)
    with pytest.raises(InvalidParameterTypeError, match="has no string form"):
        mine.spec_string()

    class PowK(base_module.RiskMeasure):
        _parameter_constraints = {"k": [Interval(Integral, 1, None)]}
        _spec_name = "riskrl_test_powk"

        def __init__(self, k=2):
            self.k = k
            self._validate()

        def _value(self, v, w, owner):
            return Expectation()(v, w)

        def _envelope(self, v, w, owner):
            return Expectation().envelope(v, w)

    class IntOnly(PowK):  # an int parameter the constraints do not declare
        _parameter_constraints = {"k": ["no_validation"]}
        _spec_name = "riskrl_test_intonly"

    try:  # declared ints round trip as ints; undeclared ones have no string form (learners
        # then save the repr, and load takes the measure back by name)
        assert PowK(3).spec_string().endswith(":riskrl_test_powk:3")  # (module:name:k)
        back = risk_measure(PowK(3).spec_string())
        assert type(back.k) is int and back == PowK(3)
        with pytest.raises(InvalidParameterTypeError, match="string forms hold float"):
            IntOnly(3).spec_string()
    finally:
        base_module._REGISTRY.pop("riskrl_test_powk", None)
        base_module._REGISTRY.pop("riskrl_test_intonly", None)
    with pytest.raises(InvalidParameterError, match=r"'alpha' of the risk measure 'cvar:0_1' "
                                                    r"must be a number"):
        risk_measure("cvar:0_1")  # (float() reads it as 1.0)
    assert CVaR(0.2).spec_string() == "cvar:0.2"  # riskrl's own are unchanged


def test_a_word_before_a_number_is_not_imported():
    """'random:0.5' imported the random module ('this:0.1' printed the Zen of Python)."""
    before = set(sys.modules)
    for text in ("random:0.5", "this:0.1", "csv:1"):
        with pytest.raises(UnknownNameError, match="Unknown risk measure"):
            risk_measure(text)
    assert "this" not in set(sys.modules) - before
    with pytest.raises(UnknownNameError, match=r"No module 'riskrl_no_such_module' to import "
                                               r"for its measure 'mix' \(is it on PYTHONPATH"):
        risk_measure("riskrl_no_such_module:mix:0.1")


class _Mine(base_module.RiskMeasure):
    """A measure of a script's own (registered at import, by its _spec_name): a class of
    ``__main__`` has the bare string form, which another process cannot import."""

    __module__ = "__main__"
    _parameter_constraints = {"alpha": [Interval(Real, 0, 1, closed="right")]}
    _spec_name = "riskrl_test_mine"

    def __init__(self, alpha=0.3):
        self.alpha = alpha
        self._validate()

    def _value(self, v, w, owner):
        return CVaR(self.alpha)(v, w)

    def _envelope(self, v, w, owner):
        return CVaR(self.alpha).envelope(v, w)


def test_a_learner_saves_the_string_form_and_loads_it_back(user_module, tmp_path):
    sys.path.insert(0, str(Path(__file__).parents[1] / "agents"))
    from _synthetic import SyntheticMDP

    from riskrl.agents import RAUCB

    module = user_module("cvarmean_e")
    rho = risk_measure(f"{module}:cvarmean_e:0.2:0.4")
    agent = RAUCB(SyntheticMDP(), risk=rho, n_samples=5, length_scale=0.3, seed=1)
    agent.learn(4)
    agent.save(tmp_path / "ag")
    params = json.loads((tmp_path / "ag" / "params.json").read_text())
    assert params["params"]["risk"] == f"{module}:cvarmean_e:0.2:0.4"
    X = np.random.default_rng(0).random((9, 2))
    # a fresh process imports the module from the string (nothing else defines the class)
    code = textwrap.dedent(f"""
        import sys
        sys.path[:0] = [{str(tmp_path)!r}, {sys.path[0]!r}]
        import numpy as np
        from _synthetic import SyntheticMDP
        from riskrl.agents import RAUCB
        agent = RAUCB.load({str(tmp_path / 'ag')!r}, SyntheticMDP())
        print(repr(agent.risk))
        np.save({str(tmp_path / 'q.npy')!r}, agent.q_values(np.array({X.tolist()!r}), 0))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "CVaRMean(alpha=0.2, lam=0.4)"
    np.testing.assert_array_equal(np.load(tmp_path / "q.npy"), agent.q_values(X, 0))

    # a measure whose class the loading process does not define: a clear message, and it
    # can be passed back by name (a warning when it differs)
    mine = RAUCB(SyntheticMDP(), risk=_Mine(0.2), n_samples=5, length_scale=0.3, seed=1)
    mine.learn(3)
    mine.save(tmp_path / "mine")
    base_module._REGISTRY.pop("riskrl_test_mine")
    try:
        with pytest.raises(InvalidParameterError, match=r"records risk='riskrl_test_mine:0\.2', "
                                                        "which does not parse here"):
            RAUCB.load(tmp_path / "mine", SyntheticMDP())
        with pytest.warns(UserWarning, match="differs from the saved agent's"):
            back = RAUCB.load(tmp_path / "mine", SyntheticMDP(), risk=Expectation())
        assert back.risk == Expectation()
    finally:
        base_module._REGISTRY["riskrl_test_mine"] = _Mine
    assert RAUCB.load(tmp_path / "mine", SyntheticMDP()).risk == _Mine(0.2)


class _Half(base_module.RiskMeasure):
    """A measure of the recipe with one part missing or wrong (``kind``)."""

    _parameter_constraints = {"kind": ["no_validation"]}

    def __init__(self, kind="none"):
        self.kind = kind
        self._validate()

    def _value(self, v, w, owner):
        if self.kind == "keepdims":
            return v.mean(-1, keepdims=True)
        if self.kind == "scalar":
            return float(v.mean())
        if self.kind == "nan":
            return np.full(v.shape[:-1], np.nan)
        return v.mean(-1) if w is None else (v * w).sum(-1)


def test_a_measure_with_a_missing_or_wrong_part_is_named():
    """A missing _envelope gave a bare NotImplementedError; a _value of the wrong shape was
    broadcast on silently by the learners (or crashed in them with an IndexError)."""
    v = np.arange(15.0).reshape(3, 5)
    with pytest.raises(NotImplementedError, match="_Half is coherent .* defines no _envelope"):
        _Half().envelope(v)
    with pytest.raises(NotImplementedError, match="defines no _envelope"):
        check_risk_measure(_Half(), np.random.default_rng(0))
    with pytest.raises(InvalidParameterError, match=r"_Half\(kind='keepdims'\)\._value returned "
                                                    r"shape \(3, 1\) for values of shape "
                                                    r"\(3, 5\) .* must return shape \(3,\)"):
        _Half("keepdims")(v)
    with pytest.raises(InvalidParameterError, match=r"returned shape \(\) .* shape \(3,\)"):
        _Half("scalar")(v)
    with pytest.raises(InvalidParameterError, match=r"_value returned NaN for finite values"):
        _Half("nan")(v)
    np.testing.assert_array_equal(_Half()(v), [2.0, 7.0, 12.0])
    assert _Half()(np.arange(5.0)) == 2.0  # one distribution: a scalar


def test_misspelt_axioms_are_refused_and_a_missing_declaration_is_hinted():
    """_axioms = {"monotonic", ...} passed check_risk_measure without ever testing
    monotonicity; a non-coherent measure without _axioms failed 'super-additivity' with no
    hint that it claims every axiom by default."""
    with pytest.raises(InvalidParameterError, match=r"_axioms holds \['monotonic'\], which "
                                                    r"check_risk_measure does not know"):
        type("Typo", (RiskMeasure,), {"_axioms": frozenset({"monotonic", "translation"}),
                                      "__module__": "elsewhere"})

    class Quantile(RiskMeasure):  # the lower median: not super-additive
        is_coherent = False

        def __init__(self):
            self._validate()

        def _value(self, v, w, owner):
            from riskrl.risk import VaR

            return VaR(0.5)(v, w)

    with pytest.raises(AssertionError, match=r"failed super-additivity: .* unless its class "
                                             r"sets _axioms"):
        check_risk_measure(Quantile(), np.random.default_rng(0))
    Quantile._axioms = frozenset({"monotone", "translation", "homogeneous"})
    check_risk_measure(Quantile(), np.random.default_rng(0))
