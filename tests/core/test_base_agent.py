"""BaseAgent: parameters from the signature, plain-format save/load."""

from __future__ import annotations

from numbers import Real

import numpy as np
import pytest

from riskrl._validation import Interval
from riskrl.agents._base import BaseAgent, History
from riskrl.errors import InvalidParameterError, UnknownNameError


class _Agent(BaseAgent):
    _parameter_constraints = {"env": ["no_validation"], "beta": [Interval(Real, 0, None)]}
    _state_attributes = ("table_",)

    def __init__(self, env, beta=1.0, seed=0):
        self.env = env
        self.beta = beta
        self.seed = seed

    def learn(self, n):
        self._validate_params()
        self.table_ = np.arange(n, dtype=float) * self.beta
        return History(returns=self.table_, wall_time=np.zeros(n), regret=np.ones(n))


def test_params_and_repr():
    agent = _Agent("ENV", beta=2.0)
    assert agent.get_params() == {"env": "ENV", "beta": 2.0, "seed": 0}
    assert repr(agent) == "_Agent(beta=2.0, seed=0)"
    agent.set_params(beta=3.0)
    assert agent.beta == 3.0
    with pytest.raises(UnknownNameError, match="Did you mean 'beta'"):
        agent.set_params(betta=1.0)


def test_validation_runs_at_construction_and_in_learn():
    with pytest.raises(InvalidParameterError, match="'beta' parameter of _Agent"):
        _Agent("ENV", beta=-1.0)
    agent = _Agent("ENV").set_params(beta=-1.0)  # set_params does not check: learn does
    with pytest.raises(InvalidParameterError, match="'beta' parameter of _Agent"):
        agent.learn(3)


def test_construction_check_waits_for_the_most_derived_init():
    """A subclass's own parameters exist when the check runs: it runs once, after the most
    derived __init__, whatever the chain of super().__init__ calls."""
    calls = []

    class Child(_Agent):
        _parameter_constraints = {**_Agent._parameter_constraints,
                                  "gamma": [Interval(Real, 0, 1)]}

        def __init__(self, env, beta=1.0, seed=0, gamma=0.5):
            super().__init__(env, beta, seed)
            self.gamma = gamma

        def _validate_params(self):
            calls.append(self.gamma)
            super()._validate_params()

    Child("E", gamma=0.25)
    assert calls == [0.25]
    with pytest.raises(InvalidParameterError, match="'gamma' parameter of Child"):
        Child("E", gamma=2.0)
    assert Child.__init__.__wrapped__.__qualname__.endswith("Child.__init__")
    import inspect

    assert list(inspect.signature(Child).parameters) == ["env", "beta", "seed", "gamma"]


def test_unchecked_construction_skips_the_check_only_inside():
    from riskrl.agents._base import unchecked_construction

    with unchecked_construction():
        agent = _Agent("E", beta=-1.0)
    assert agent.beta == -1.0
    with pytest.raises(InvalidParameterError):
        _Agent("E", beta=-1.0)


def test_history_cumulative_regret():
    history = _Agent("E").learn(4)
    np.testing.assert_array_equal(history.cumulative_regret, [1, 2, 3, 4])
    assert len(history) == 4


def test_save_load_round_trip(tmp_path):
    agent = _Agent("ENV", beta=0.5, seed=3)
    agent.learn(5)
    agent.save(tmp_path / "agent")
    back = _Agent.load(tmp_path / "agent", env="ENV2")
    assert back.env == "ENV2" and back.beta == 0.5 and back.seed == 3
    np.testing.assert_array_equal(back.table_, agent.table_)


def test_load_refuses_a_state_from_another_save(tmp_path):
    """params.json records a SHA-256 of state.npz's arrays: a state.npz edited after saving,
    or copied from another save, used to load as if it were the agent's own."""
    import hashlib
    import json

    a, b = _Agent("E", beta=0.5), _Agent("E", beta=0.5)
    a.learn(5), b.learn(6)
    a.save(tmp_path / "a"), b.save(tmp_path / "b")
    meta = json.loads((tmp_path / "a" / "params.json").read_text())
    digest = hashlib.sha256(b"table_\0<f8\0(5,)\0" + a.table_.tobytes()).hexdigest()
    assert meta["state_sha256"] == digest  # an independent re-derivation of the recorded sum
    (tmp_path / "a" / "state.npz").write_bytes((tmp_path / "b" / "state.npz").read_bytes())
    with pytest.raises(InvalidParameterError, match=r"state.npz' does not match .*params.json' "
                                                    r"\(its checksum differs\)"):
        _Agent.load(tmp_path / "a", env="E")
    # a 0-d array and a 1-element array hash apart (ascontiguousarray made both (1,))
    from riskrl._io import arrays_digest

    assert arrays_digest({"x": np.array(1.5)}) != arrays_digest({"x": np.array([1.5])})
    assert arrays_digest({"t": np.array(["2026-12-15"], dtype="datetime64[D]")})  # (no error)
    del meta["state_sha256"]  # a file of an older version: no checksum, loaded as it is
    (tmp_path / "a" / "params.json").write_text(json.dumps(meta))
    np.testing.assert_array_equal(_Agent.load(tmp_path / "a", env="E").table_, b.table_)


def test_load_refuses_other_class(tmp_path):
    class Other(_Agent):
        pass

    _Agent("E").save(tmp_path / "a")
    with pytest.raises(InvalidParameterError, match="holds a '_Agent' agent"):
        Other.load(tmp_path / "a", env="E")


def test_load_of_missing_or_corrupt_files_names_the_file(tmp_path):
    agent = _Agent("ENV", beta=0.5)
    agent.learn(3)
    with pytest.raises(FileNotFoundError, match="no saved agent at .*nowhere"):
        _Agent.load(tmp_path / "nowhere", env="E")
    cases = [("params.json", b"{bad", InvalidParameterError, "params.json' is not valid JSON"),
             ("params.json", b"[1, 2]", InvalidParameterError, "a JSON object with 'class'"),
             ("state.npz", b"xx", InvalidParameterError, "state.npz' is corrupt"),
             ("state.npz", None, FileNotFoundError, "state.npz is missing"),
             ("params.json", None, FileNotFoundError, "params.json is missing")]
    for name, content, error, match in cases:
        folder = agent.save(tmp_path / f"a_{len(list(tmp_path.iterdir()))}")
        if content is None:
            (folder / name).unlink()
        else:
            (folder / name).write_bytes(content)
        with pytest.raises(error, match=match):
            _Agent.load(folder, env="E")
