"""The algorithm registry wired to the real agents: arguments, teacher, save/load/evaluate.

Each registered learner runs a tiny cell through the runner (skipped, with the reason, while
its module is not written yet); the saved agent, loaded back, must act exactly as the one
that learned.
"""

from __future__ import annotations

import importlib.util
import inspect

import numpy as np
import pandas as pd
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
    pd.testing.assert_frame_equal(frame.drop(columns="wall_time"),
                                  again.drop(columns="wall_time"), check_exact=True)
    # saved files round trip: the loaded agent acts like a freshly learned one
    for rel, data in result.agent_files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(data)
    history = agent.learn(cell["episodes"], **learn_kwargs)
    # the cell's columns are the agent's own history (whose regret each agent's tests
    # re-derive exactly): a regret of zeros or halved used to pass here
    np.testing.assert_array_equal(frame["regret"].to_numpy(), history.regret)
    np.testing.assert_array_equal(frame["return"].to_numpy(), history.returns)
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

    returns = evaluate_policy(env, agent.act, 20, seed=1)
    np.testing.assert_array_equal(evaluate_policy(env, loaded.act, 20, seed=1), returns)
    # and evaluate_policy against a hand loop: episode i reset with the i-th word of
    # SeedSequence(1), the model's rewards summed
    words = np.random.SeedSequence(1).generate_state(20)
    for i, word in enumerate(words):
        s, _ = env.reset(seed=int(word))
        total = 0.0
        for h in range(model.horizon):
            a = agent.act(s, h)
            total += float(model.R[h, int(s), int(a)])
            s, _, _, _, _ = env.step(a)
        assert returns[i] == pytest.approx(total, abs=1e-12)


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


# --- what the return columns measure -------------------------------------------------------
def _rollouts(env, agent, n, seed):
    """States, actions and env returns of ``n`` episodes of ``agent.act``, seeded as the
    runner seeds its evaluation episodes (re-derived here with a plain loop)."""
    seeds = np.random.SeedSequence(seed, spawn_key=(3,)).generate_state(n, dtype=np.uint32)
    out = []
    for s in seeds:
        obs, _ = env.reset(seed=int(s))
        states, actions, total, done, step = [int(obs)], [], 0.0, False, 0
        while not done:
            a = agent.act(obs, step)
            obs, r, term, trunc, _ = env.step(a)
            states.append(int(obs))
            actions.append(int(a))
            total += float(r)
            step += 1
            done = term or trunc
        out.append((np.array(states), np.array(actions), total))
    return out


@pytest.mark.parametrize("algo", ["ra-pbrl", "pbop", "icvar-rlhf"])
def test_pbrl_evaluation_is_scored_by_the_teacher_reward(algo):
    """A preference-based cell is trained and its regret measured in the teacher's
    r(xi) = <w*, phi(xi)>; its evaluation episodes must be scored by that reward too (the
    default non-stationary model: w* is random, unrelated to the env's R)."""
    reason = _module_missing(algo)
    if reason:
        pytest.skip(reason)
    cell = _cell(algo, eval_episodes=8)
    result = execute_cell(cell)
    # the same cell again (deterministic), evaluated by hand
    env, agent, kw = build_agent(cell)
    agent.learn(cell["episodes"], **kw)
    teacher = kw["teacher"]
    episodes = _rollouts(env, agent, 8, cell["seed"])
    by_teacher = [float(teacher.w_star @ agent.embedding((s, a))) for s, a, _ in episodes]
    by_env = [ret for _, _, ret in episodes]
    np.testing.assert_allclose(result.eval_frame["return"].to_numpy(), by_teacher,
                               rtol=0, atol=1e-12)
    assert not np.allclose(by_teacher, by_env)  # the old column: the env's return
    # training "return": the mean teacher reward of the episode's two trajectories
    ex = agent.history_.extra
    phi = [agent.embedding((ex[f"states{i}"][0], ex[f"actions{i}"][0])) for i in (1, 2)]
    assert result.frame["return"].iloc[0] == pytest.approx(
        0.5 * float(teacher.w_star @ (phi[0] + phi[1])), abs=1e-12)
    # and both tables say so
    assert (result.frame["reward"] == "teacher").all()
    assert (result.eval_frame["reward"] == "teacher").all()


def test_evaluation_of_env_reward_agents_is_the_env_return():
    reason = _module_missing("icvar-rm")
    if reason:
        pytest.skip(reason)
    cell = _cell("icvar-rm", eval_episodes=5)
    result = execute_cell(cell)
    env, agent, kw = build_agent(cell)
    agent.learn(cell["episodes"], **kw)
    np.testing.assert_array_equal(result.eval_frame["return"].to_numpy(),
                                  [ret for _, _, ret in _rollouts(env, agent, 5, 3)])
    assert (result.frame["reward"] == "env").all() and (result.eval_frame["reward"] == "env").all()


def test_pbrl_teacher_reward_is_the_env_return_with_w_star_rewards():
    """w_star = "rewards" on a stationary model: the teacher-scored evaluation equals the
    env's return, so PbRL and env-reward agents are comparable in one sweep."""
    reason = _module_missing("pbop")
    if reason:
        pytest.skip(reason)
    cell = _cell("pbop", eval_episodes=6, env_kwargs={**TABULAR, "stationary": True},
                 teacher_kwargs={"w_star": "rewards"})
    result = execute_cell(cell)
    env, agent, kw = build_agent(cell)
    agent.learn(cell["episodes"], **kw)
    np.testing.assert_allclose(result.eval_frame["return"].to_numpy(),
                               [ret for _, _, ret in _rollouts(env, agent, 6, 3)],
                               rtol=0, atol=1e-12)


def test_sweep_config_tabular_pbrl_teacher_is_the_models_rewards():
    """sweeps/tabular_pbrl.toml says the teacher's w* are the model's rewards: they must be
    (a stationary model, w_star = "rewards"), and the planted risky action pays most."""
    from pathlib import Path

    from riskrl.experiments.config import load_config

    path = Path(__file__).resolve().parents[2] / "sweeps" / "tabular_pbrl.toml"
    config = load_config(path)
    seen = set()
    for cell in expand_grid(config):
        if cell["algo"] in seen or _module_missing(cell["algo"]):
            continue
        seen.add(cell["algo"])
        env, agent, kw = build_agent(cell)
        model = env.unwrapped.model
        assert model.is_stationary
        R = np.asarray(model.R)
        np.testing.assert_array_equal(kw["teacher"].w_star, R[0].ravel())
        S, A = model.n_states, model.n_actions
        w = kw["teacher"].w_star.reshape(S, A)
        np.testing.assert_array_equal(w[: S - 1, A - 1], 1.0)  # risky action: reward_high
        np.testing.assert_array_equal(w[S - 1], 0.0)  # the trap pays reward_low
    assert seen
    # and a config whose embedding could not carry the rewards would fail, not fall back
    assert config["teacher_kwargs"]["w_star"] == "rewards"


@pytest.mark.parametrize("kind", ["visited_indicator", "capped_visit"])
def test_w_star_auto_is_random_for_a_non_additive_embedding(kind):
    """"auto" gives the model's rewards only where r(xi) is then the return: not for a
    non-additive embedding, even on a stationary model whose R[0] has the right size."""
    from riskrl.envs.tabular import random_mdp
    from riskrl.preferences import capped_visit_embedding, visited_indicator_embedding

    model = random_mdp(3, 2, 4, rng=np.random.default_rng(7), stationary=True)
    make = {"visited_indicator": visited_indicator_embedding,
            "capped_visit": lambda m: capped_visit_embedding(m, cap=2)}[kind]
    emb = make(model)
    assert emb.dim == np.asarray(model.R)[0].size
    teacher = build_teacher(model, emb, 5, {})
    np.testing.assert_array_equal(teacher.w_star,
                                  cell_rng(5, "w_star").uniform(0.0, 1.0, size=emb.dim))
    with pytest.raises(InvalidParameterError, match="non-additive embedding"):
        build_teacher(model, emb, 5, {"w_star": "rewards"})
    # through the runner: algo_kwargs.embedding on a stationary model
    if not _module_missing("ra-pbrl"):
        cell = _cell("ra-pbrl", env_kwargs={**TABULAR, "stationary": True},
                     algo_kwargs={"embedding": kind})
        env, agent, kw = build_agent(cell)
        assert not np.array_equal(kw["teacher"].w_star,
                                  np.asarray(env.unwrapped.model.R)[0].ravel())


@pytest.mark.parametrize("algo, key, value, where", [
    ("pbop", "alpha", 0.9, "--risk cvar:<alpha>"),
    ("icvar-rm", "alpha", 0.5, "--risk cvar:<alpha>"),
    ("ra-pbrl", "seed", 5, "--seed"),
    ("ra-ucb", "risk", "cvar:0.5", "--risk"),
    ("ra-ucb", "seed", 1, "--seed"),
])
def test_algo_kwargs_cannot_override_what_the_cell_sets(algo, key, value, where):
    """results.parquet records the cell's risk and seed: algo_kwargs must not change them."""
    reason = _module_missing(algo)
    if reason:
        pytest.skip(reason)
    cell = _cell(algo, algo_kwargs={**TINY.get(algo, {}), key: value})
    with pytest.raises(ConfigError, match=rf"algo_kwargs\.{key} = .*cannot be given.*"
                                          rf"{where.replace('<', '.').replace('>', '.')}"):
        check_cells([cell])
    with pytest.raises(InvalidParameterError, match=rf"algo_kwargs\.{key}"):
        execute_cell(cell)  # run_cell's path (no check_cells) refuses too


def test_deep_pbrl_objective_follows_the_risk_only():
    if _module_missing("deep-pbrl"):
        pytest.skip(_module_missing("deep-pbrl"))
    cell = expand_grid(resolve_config({"algo": "deep-pbrl", "env": "riskrl/RiskyHalfCheetah-v0",
                                       "risk": "cvar:0.1", "algo_kwargs": {"objective": "mean"}}
                                      ))[0]
    with pytest.raises(ConfigError, match=r"algo_kwargs\.objective = 'mean' cannot be given"):
        check_cells([cell])


def test_deep_pbrl_is_evaluated_on_the_horizon_it_trained_on():
    """algo_kwargs.horizon = 20: DeepPbRL trains 20-step episodes, and the runner's
    evaluation episodes are 20 steps too (not the env's default 1000)."""
    if _module_missing("deep-pbrl"):
        pytest.skip(_module_missing("deep-pbrl"))
    pytest.importorskip("torch")
    pytest.importorskip("mujoco")
    import gymnasium

    from riskrl.experiments.evaluation import evaluate_policy

    small = {"horizon": 20, "n_trajectories": 4, "queries_per_iteration": 2, "reward_epochs": 2,
             "n_envs": 1}
    config = {"algo": "deep-pbrl", "env": "riskrl/RiskyHalfCheetah-v0", "risk": "cvar:0.5",
              "seed": 1, "episodes": 1, "eval_episodes": 2, "save_agent": False,
              "algo_kwargs": small}
    cell = expand_grid(resolve_config(config))[0]
    result = execute_cell(cell)
    env, agent, _ = build_agent(cell)
    agent.learn(1)
    steps = []

    def counted(obs, step):
        steps.append(step)
        return agent.act(obs, step)

    seed = np.random.SeedSequence(1, spawn_key=(3,))
    ref = gymnasium.make("riskrl/RiskyHalfCheetah-v0", horizon=20)
    np.testing.assert_array_equal(result.eval_frame["return"].to_numpy(),
                                  evaluate_policy(ref, counted, 2, seed=seed))
    assert len(steps) == 40 and max(steps) == 19
    assert env.unwrapped.horizon == 20  # the env the runner evaluates on
    ref.close()
    env.close()
    # a conflicting env_kwargs.horizon is an error naming the fix, not a silent mismatch
    bad = expand_grid(resolve_config({**config, "env_kwargs": {"horizon": 50}}))[0]
    with pytest.raises(InvalidParameterError, match=r"env_kwargs.horizon = 50 .* horizon 20 .*"
                                                    r"algo_kwargs.horizon = 50"):
        build_agent(bad)


def test_a_plug_ins_horizon_parameter_does_not_set_the_envs():
    """Only agents declaring sets_env_horizon (DeepPbRL) impose their horizon on the env: a
    plug-in's 'horizon' may be a lookahead depth."""
    from riskrl.agents import DeepPbRL
    from riskrl.experiments.algorithms import agent_horizon

    class Lookahead:
        def __init__(self, env, horizon=3):
            self.env, self.horizon = env, horizon

    assert agent_horizon(Lookahead, {}) is None and agent_horizon(Lookahead, {"horizon": 5}) is None
    assert agent_horizon(DeepPbRL, {"horizon": 20}) == 20
