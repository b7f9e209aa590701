"""``check_agent``: the conformance checks every riskrl learner must pass.

Like scikit-learn's ``check_estimator``/``parametrize_with_checks`` and Gymnasium's env
checker, one function runs the contract of :class:`riskrl.agents._base.BaseAgent` on any
agent::

    from riskrl.agents.checks import check_agent
    check_agent(lambda env, seed: RAUCB(env, n_samples=5, seed=seed), env)

Checks (each raises ``AssertionError`` naming the agent and what failed):

- ``parameters``: every constructor parameter after the first (the env or model) has an entry
  in ``_parameter_constraints`` (or is marked ``"no_validation"``), and
  ``type(agent)(**agent.get_params())`` stores every argument as given (the same object);
- ``invalid_parameters``: for every constrained parameter, values that satisfy none of its
  constraints make ``learn`` raise a ``ValueError``/``TypeError`` whose message names the
  parameter (validation happens before any numerics);
- ``not_fitted``: ``act`` before ``learn`` raises;
- ``learn``: ``learn(n_episodes)`` returns a :class:`History` of that length with finite
  returns and non-decreasing wall times, and ``act`` gives valid actions;
- ``determinism``: the same seed gives identical histories (returns, regret, extra arrays;
  not wall time) and identical actions; a different seed gives a different history or
  different actions (``seeds_differ=False`` to skip, e.g. for deterministic problems);
- ``save_load``: ``save`` then ``type(agent).load(path, env_or_model)`` gives the same
  parameters and the same actions.

Agents whose ``learn`` needs more than the number of episodes (the preference learners take
a teacher: ``learn(n_episodes, teacher)``) get it from ``make_teacher``::

    check_agent(lambda m, seed: RAPbRL(m, embedding=emb, seed=seed), model,
                make_teacher=lambda agent: BradleyTerryTeacher(w, emb, rng=0))
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from riskrl._validation import _init_parameter_names

__all__ = ["check_agent", "probe_points", "invalid_values"]

_CANDIDATES: tuple = (
    None, "__not_an_option__", -1, -1.5, 0, 0.0, 0.5, 1, 1.5, 7, 10**9, float("nan"),
    float("inf"), float("-inf"), True, object(), [], [[1.0, 2.0]], (0.0, -1.0), {"a": 1},
)


def invalid_values(constraints: list, limit: int = 4) -> list:
    """Up to ``limit`` values from a fixed pool that satisfy none of ``constraints``."""
    out = []
    for value in _CANDIDATES:
        if not any(c.is_satisfied_by(value) for c in constraints):
            out.append(value)
        if len(out) >= limit:
            break
    return out


def _fail(agent_name: str, check: str, message: str) -> None:
    raise AssertionError(f"check_agent[{check}] failed for {agent_name}: {message}")


def probe_points(env_or_model: Any, n: int = 16, seed: int = 0) -> list[tuple[Any, int]]:
    """(observation, step) pairs to compare actions on: states of a tabular model or of a
    Discrete space, else seeded samples of the observation space and reset observations."""
    base = getattr(env_or_model, "unwrapped", env_or_model)
    H = int(getattr(base, "horizon", 1))
    steps = sorted({0, H // 2, max(H - 1, 0)})
    if hasattr(base, "n_states") and not hasattr(base, "observation_space"):
        obs = list(range(int(base.n_states)))
    else:
        space = env_or_model.observation_space
        if hasattr(space, "n"):
            obs = list(range(int(space.n)))[:n]
        else:
            space.seed(seed)
            obs = [space.sample() for _ in range(n)]
            first, _ = env_or_model.reset(seed=seed)
            obs.append(first)
    return [(o, h) for o in obs for h in steps]


def _same(a: Any, b: Any) -> bool:
    if hasattr(a, "spec_string") or hasattr(b, "spec_string"):
        sa = a.spec_string() if hasattr(a, "spec_string") else a
        sb = b.spec_string() if hasattr(b, "spec_string") else b
        return sa == sb
    if isinstance(a, np.ndarray | list | tuple) or isinstance(b, np.ndarray | list | tuple):
        try:
            return np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        except (TypeError, ValueError):
            return False
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return bool(a == b)


def _history_arrays(history: Any) -> dict[str, np.ndarray]:
    out = {"returns": np.asarray(history.returns)}
    if history.regret is not None:
        out["regret"] = np.asarray(history.regret)
    for key, value in (history.extra or {}).items():
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError):
            continue
        if arr.dtype.kind in "biuf":
            out[f"extra[{key!r}]"] = arr
    return out


def _actions(agent: Any, probes: Iterable[tuple[Any, int]]) -> list[Any]:
    # Plain Python values, so that discrete (int) and continuous (array) actions both compare.
    return [np.asarray(agent.act(o, h)).tolist() for o, h in probes]


def check_agent(
    make_agent: Callable[[Any, int], Any],
    env_or_model: Any,
    *,
    n_episodes: int = 3,
    seeds: tuple[int, int] = (0, 1),
    seeds_differ: bool = True,
    checks: Iterable[str] | None = None,
    max_invalid_per_param: int = 3,
    make_teacher: Callable[[Any], Any] | None = None,
) -> None:
    """Run the agent conformance checks (see the module docstring).

    Parameters
    ----------
    make_agent : callable (env_or_model, seed) -> agent
        Builds an untrained agent with the given seed (small, fast settings).
    env_or_model : gymnasium.Env or TabularModel
        What the agent's first constructor parameter takes.
    n_episodes : int, default=3
        Episodes per ``learn`` call (each check trains a few agents).
    seeds : tuple of two ints, default=(0, 1)
    seeds_differ : bool, default=True
        Require different seeds to give different histories or actions.
    checks : iterable of str or None, default=None
        A subset of {"parameters", "invalid_parameters", "not_fitted", "learn",
        "determinism", "save_load"}; None runs them all.
    max_invalid_per_param : int, default=3
    make_teacher : callable agent -> teacher, or None, default=None
        For agents that learn from a teacher (the preference learners'
        ``learn(n_episodes, teacher)``): called before every ``learn`` with the agent about
        to learn, and its result passed as the second argument. Return a fresh, seeded
        teacher each time, so that the same seed gives the same answers (the determinism
        check). None calls ``learn(n_episodes)``.

    Raises
    ------
    AssertionError
        On the first failed check, with its name and what went wrong.
    """
    all_checks = ("parameters", "invalid_parameters", "not_fitted", "learn", "determinism",
                  "save_load")
    if isinstance(checks, str):  # (a bare string would be split into its characters)
        checks = (checks,)
    todo = set(all_checks if checks is None else checks)
    unknown = todo - set(all_checks)
    if unknown:
        from riskrl.errors import unknown_name

        raise unknown_name("check", sorted(unknown)[0], all_checks)
    def learn(agent: Any, n: int) -> Any:
        if make_teacher is None:
            return agent.learn(n)
        return agent.learn(n, make_teacher(agent))

    agent = make_agent(env_or_model, seeds[0])
    cls = type(agent)
    name = cls.__name__
    params = agent.get_params()
    names = _init_parameter_names(cls)
    first = names[0] if names else None
    if "parameters" in todo:
        constraints = getattr(cls, "_parameter_constraints", {})
        missing = [p for p in names[1:] if p not in constraints]
        if missing:
            _fail(name, "parameters", f"no _parameter_constraints entry for {missing}.")
        clone = cls(**params)  # __init__ must store its arguments unchanged (sklearn's rule)
        for key, value in clone.get_params().items():
            if value is not params[key]:
                _fail(name, "parameters", f"__init__ did not store {key!r} as given: "
                                          f"{params[key]!r} -> {value!r}.")
    if "invalid_parameters" in todo:
        for key, cons in getattr(cls, "_parameter_constraints", {}).items():
            if key == first or cons == "no_validation":
                continue
            for bad in invalid_values(cons, max_invalid_per_param):
                try:  # riskrl's agents refuse it at construction, others in learn
                    learn(cls(**{**params, key: bad}), 1)
                except (ValueError, TypeError) as exc:
                    if repr(key) not in str(exc):  # the quoted name: 'nu', not "number"
                        _fail(name, "invalid_parameters",
                              f"{key}={bad!r} raised, but the message does not name {key!r}: {exc}")
                    continue
                _fail(name, "invalid_parameters", f"{key}={bad!r} was accepted by the constructor and "
                                                 "learn().")
    probes = probe_points(env_or_model)
    if "not_fitted" in todo:
        fresh = make_agent(env_or_model, seeds[0])
        try:
            fresh.act(*probes[0])
        except Exception:  # any clear error is acceptable here
            pass
        else:
            _fail(name, "not_fitted", "act() before learn() returned instead of raising.")
    if todo & {"learn", "determinism", "save_load"}:
        a = make_agent(env_or_model, seeds[0])
        hist_a = learn(a, n_episodes)
        acts_a = _actions(a, probes)
    if "learn" in todo:
        if len(hist_a) != n_episodes:
            _fail(name, "learn", f"learn({n_episodes}) returned a history of {len(hist_a)}.")
        if not np.all(np.isfinite(hist_a.returns)):
            _fail(name, "learn", f"non-finite returns {hist_a.returns!r}.")
        if np.any(np.diff(np.asarray(hist_a.wall_time)) < 0):
            _fail(name, "learn", "wall_time decreases.")
        space = getattr(env_or_model, "action_space", None)
        if space is not None:  # a Gymnasium env: its own space decides (Box, Discrete(start))
            raw = [a.act(o, h) for o, h in probes]
            bad = [x for x in raw if not space.contains(
                np.asarray(x, dtype=space.dtype) if isinstance(x, list | np.ndarray) else x)]
            if bad:
                _fail(name, "learn", f"act() returned actions outside {space}: {bad}.")
        else:  # a tabular model: ints in [0, n_actions)
            n_act = getattr(env_or_model, "n_actions", None)
            if n_act is not None and not all(
                    isinstance(x, int) and not isinstance(x, bool) and 0 <= x < int(n_act)
                    for x in acts_a):
                _fail(name, "learn", f"act() returned actions that are not ints in "
                                     f"[0, {n_act}): {acts_a}.")
    if "determinism" in todo:
        b = make_agent(env_or_model, seeds[0])
        hist_b = learn(b, n_episodes)
        arr_a, arr_b = _history_arrays(hist_a), _history_arrays(hist_b)
        for key in arr_a:
            if key not in arr_b or not np.array_equal(arr_a[key], arr_b[key], equal_nan=True):
                _fail(name, "determinism", f"the same seed gave different history {key}.")
        if _actions(b, probes) != acts_a:
            _fail(name, "determinism", "the same seed gave different actions.")
        if seeds_differ:
            c = make_agent(env_or_model, seeds[1])
            hist_c = learn(c, n_episodes)
            arr_c = _history_arrays(hist_c)
            same = all(np.array_equal(arr_a[k], arr_c.get(k), equal_nan=True) for k in arr_a)
            if same and _actions(c, probes) == acts_a:
                _fail(name, "determinism",
                      f"seeds {seeds[0]} and {seeds[1]} gave identical histories and actions.")
    if "save_load" in todo:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "agent"
            a.save(path)
            loaded = cls.load(path, env_or_model)
        for key, value in a.get_params().items():
            if key == first:
                continue
            if not _same(value, loaded.get_params()[key]):
                _fail(name, "save_load", f"parameter {key!r} changed: {value!r} -> "
                                         f"{loaded.get_params()[key]!r}.")
        if _actions(loaded, probes) != acts_a:
            _fail(name, "save_load", "the loaded agent acts differently.")
