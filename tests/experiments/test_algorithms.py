"""The algorithm registry wired to the real agents: arguments, teacher, save/load/evaluate.

Each registered learner runs a tiny cell through the runner (skipped, with the reason, while
its module is not written yet); the saved agent, loaded back, must act exactly as the one
that learned.
"""

from __future__ import annotations

import importlib.util
import inspect

import numpy as np
import pytest

from riskrl.errors import InvalidParameterError, UnknownNameError
from riskrl.experiments.algorithms import (
    ALGORITHMS,
    build_agent,
    build_env,
    build_teacher,
    cell_rng,
    check_cells,
    get_algorithm,
    load_agent_class,
)
from riskrl.experiments.config import ConfigError, expand_grid, resolve_config
from riskrl.experiments.runner import execute_cell

TABULAR = {"model": "random", "S": 3, "A": 2, "H": 4}
TINY = {
    "ra-ucb": {"n_samples": 5},
    "kovi": {},
    "icvar-rm": {},
    "ra-pbrl": {},
    "pbop": {},
    "icvar-rlhf": {},
}


def _module_missing(name: str) -> str | None:
    module = get_algorithm(name).target.partition(":")[0]
    if importlib.util.find_spec(module) is None:
        return f"{name}: module {module} is not written yet"
    return None


def _cell(algo: str, **extra):
    config = {"algo": algo, "env": "riskrl/TabularMDP-v0", "risk": "cvar:0.2", "seed": 3,
              "episodes": 4, "env_kwargs": TABULAR, "algo_kwargs": TINY.get(algo, {}), **extra}
    return expand_grid(resolve_config(config))[0]


@pytest.mark.parametrize("algo", sorted(TINY))
def test_tabular_cell_and_round_trip(algo, tmp_path):
    reason = _module_missing(algo)
    if reason:
        pytest.skip(reason)
    cell = _cell(algo)
    env, agent, learn_kwargs = build_agent(cell)
    assert agent.seed == 3
    if "risk" in agent.get_params():
        assert agent.risk.spec_string() == "cvar:0.2"
    elif "alpha" in agent.get_params():
        assert agent.alpha == pytest.approx(0.2)
    result = execute_cell(cell)
    frame = result.frame
    assert len(frame) == 4 and (frame["risk"] == cell["risk"]).all()
    assert np.isfinite(frame["regret"]).all() and (frame["regret"] >= -1e-8).all()
    # the cell is deterministic given its seed (only wall_time differs)
    again = execute_cell(cell).frame
    np.testing.assert_array_equal(frame.drop(columns="wall_time").to_numpy(),
                                  again.drop(columns="wall_time").to_numpy())
    # saved files round trip: the loaded agent acts like a freshly learned one
    for rel, data in result.agent_files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(data)
    agent.learn(cell["episodes"], **learn_kwargs)
    cls = load_agent_class(algo)
    takes_model = [*inspect.signature(cls.__init__).parameters][1] == "model"
    model = env.unwrapped.model
    loaded = cls.load(tmp_path, model if takes_model else env)
    if not takes_model:  # Markov greedy policies: the same action everywhere
        for h in range(model.horizon):
            for s in range(model.n_states):
                assert loaded.act(s, h) == agent.act(s, h)
    # history-dependent ones too (through their returns on common episode seeds)
    from riskrl.experiments.evaluation import evaluate_policy

    np.testing.assert_array_equal(evaluate_policy(env, loaded.act, 20, seed=1),
                                  evaluate_policy(env, agent.act, 20, seed=1))


def test_pbrl_teacher_weights():
    reason = _module_missing("ra-pbrl")
    if reason:
        pytest.skip(reason)
    from riskrl.preferences import visit_count_embedding

    # stationary model: w_star is the model's rewards, the trajectory reward is the return
    cell = _cell("ra-pbrl", env_kwargs={**TABULAR, "stationary": True},
                 teacher_kwargs={"mistake_prob": 0.1})
    env, agent, kw = build_agent(cell)
    model = env.unwrapped.model
    np.testing.assert_array_equal(kw["teacher"].w_star, model.R[0].ravel())
    assert kw["teacher"].mistake_prob == 0.1
    assert kw["teacher"].temperature == agent.temperature
    # non-stationary model, S*A counts: w_star ~ U[0, 1]^dim from the cell's w_star stream
    cell = _cell("ra-pbrl")
    env, agent, kw = build_agent(cell)
    dim = visit_count_embedding(env.unwrapped.model).dim
    np.testing.assert_array_equal(kw["teacher"].w_star,
                                  cell_rng(3, "w_star").uniform(0.0, 1.0, size=dim))
    with pytest.raises(InvalidParameterError, match="w_star = 'rewards' needs"):
        build_teacher(env.unwrapped.model, agent.embedding, 3, {"w_star": "rewards"})
    # a non-additive embedding by name reaches the agent and the teacher
    cell = _cell("ra-pbrl", algo_kwargs={"embedding": {"kind": "capped_visit", "cap": 1}})
    env, agent, kw = build_agent(cell)
    assert type(agent.embedding).__name__ == "CappedVisitEmbedding"


def test_models_come_from_the_seed_and_generators():
    _, m0 = build_env("riskrl/TabularMDP-v0", TABULAR, 0)
    _, m0b = build_env("riskrl/TabularMDP-v0", TABULAR, 0)
    _, m1 = build_env("riskrl/TabularMDP-v0", TABULAR, 1)
    np.testing.assert_array_equal(m0.P, m0b.P)
    assert not np.array_equal(m0.P, m1.P)
    from riskrl.envs.tabular import random_mdp, risky_shortcut

    np.testing.assert_array_equal(m0.P, random_mdp(3, 2, 4, cell_rng(0, "model")).P)
    _, default = build_env("riskrl/TabularMDP-v0", {}, 0)
    np.testing.assert_array_equal(default.P, risky_shortcut().P)
    _, shortcut = build_env("riskrl/TabularMDP-v0", {"model": "risky_shortcut",
                                                     "crash_prob": 0.1}, 0)
    np.testing.assert_array_equal(shortcut.P, risky_shortcut(crash_prob=0.1).P)
    with pytest.raises(UnknownNameError, match="Did you mean 'random'"):
        build_env("riskrl/TabularMDP-v0", {"model": "randm"}, 0)
    with pytest.raises(UnknownNameError, match="Did you mean 'concentration'"):
        build_env("riskrl/TabularMDP-v0", {**TABULAR, "concentraton": 3.0}, 0)
    with pytest.raises(InvalidParameterError, match="need a generator"):
        build_env("riskrl/TabularMDP-v0", {"S": 3}, 0)


def test_check_cells_fails_fast():
    if _module_missing("ra-ucb"):
        pytest.skip(_module_missing("ra-ucb"))
    with pytest.raises(ConfigError, match="Did you mean 'n_samples'"):
        check_cells([_cell("ra-ucb", algo_kwargs={"n_sample": 3})])
    with pytest.raises(ConfigError, match="'beta' parameter of RAUCB"):
        check_cells([_cell("ra-ucb", algo_kwargs={"beta": -1.0})])
    if not _module_missing("ra-pbrl"):
        with pytest.raises(ConfigError, match="learns on a tabular model"):
            check_cells([dict(_cell("ra-pbrl"), env="riskrl/RobotNavigation-v0",
                              env_kwargs={})])


def test_registry_names():
    assert {"ra-ucb", "kovi", "icvar-rm", "ra-pbrl", "pbop", "icvar-rlhf",
            "deep-pbrl"} <= set(ALGORITHMS)
    assert get_algorithm("kovi").risk_neutral and not get_algorithm("ra-ucb").risk_neutral
    with pytest.raises(UnknownNameError, match="Did you mean 'icvar-rm'"):
        get_algorithm("icvar_rm")


def test_deep_pbrl_arguments():
    reason = _module_missing("deep-pbrl")
    if reason:
        pytest.skip(reason)
    pytest.importorskip("torch")
    pytest.importorskip("mujoco")
    base = {"env": "riskrl/RiskyHalfCheetah-v0", "seed": 1, "episodes": 1}
    cell = expand_grid(resolve_config({**base, "algo": "deep-pbrl", "risk": "cvar:0.25"}))[0]
    env, agent, _ = build_agent(cell)
    env.close()
    assert (agent.objective, agent.alpha, agent.seed) == ("cvar", 0.25, 1)
    cell = expand_grid(resolve_config({**base, "algo": "deep-pbrl-neutral",
                                       "risk": "cvar:0.25"}))[0]
    env, agent, _ = build_agent(cell)
    env.close()
    assert cell["risk"] == "mean" and agent.objective == "mean"


@pytest.mark.parametrize("stationary, per_step", [(True, False), (False, True), (True, True)])
def test_reward_weights_make_the_trajectory_reward_the_return(stationary, per_step):
    """w_star = "rewards": R[0].ravel() for S*A visit counts of a stationary model, R.ravel()
    for per-step H*S*A counts; then r(xi) = <w_star, phi(xi)> is the model's own return."""
    from riskrl.envs.tabular import random_mdp
    from riskrl.preferences import Trajectory, visit_count_embedding

    model = random_mdp(3, 2, 4, rng=np.random.default_rng(7), stationary=stationary)
    emb = visit_count_embedding(model, per_step=per_step)
    teacher = build_teacher(model, emb, 0, {"w_star": "rewards"})
    R = np.asarray(model.R)
    expected = R.ravel() if per_step else R[0].ravel()
    assert emb.dim == expected.size
    np.testing.assert_array_equal(teacher.w_star, expected)
    rng = np.random.default_rng(0)
    for _ in range(20):
        s, states, actions, ret = int(model.sample_initial(rng)), [], [], 0.0
        for h in range(model.horizon):
            a = int(rng.integers(model.n_actions))
            states.append(s)
            actions.append(a)
            ret += R[h, s, a]
            s = int(model.sample_next(h, s, a, rng))
        states.append(s)
        assert teacher.reward(Trajectory(np.array(states), np.array(actions))) == \
            pytest.approx(ret, rel=1e-12, abs=1e-12)
