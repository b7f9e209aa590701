"""ICVaR-RM: the planning step against the exact nested planner, optimism, learning with
sublinear regret on a tabular model, the env and model forms, the agent checks."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import riskrl  # noqa: F401
from riskrl.agents import ICVaRRM
from riskrl.agents.checks import check_agent
from riskrl.envs.tabular import random_mdp, risky_shortcut
from riskrl.errors import InvalidParameterError
from riskrl.planning import nested_value_iteration
from riskrl.risk import CVaR


def test_plan_with_exact_counts_is_the_nested_planner():
    """With (huge) counts proportional to the true P and no bonus, Qbar is the exact nested
    CVaR Q* (capped at the return range, which Q* never exceeds)."""
    model = random_mdp(4, 3, 5, 2)
    agent = ICVaRRM(model, alpha=0.25, bonus_scale=0.0)
    agent._model, agent._pooled = model, False
    Q = agent._plan(model.P * 1e12, n_episodes=10)
    Q_star, _, _ = nested_value_iteration(model, CVaR(0.25))
    np.testing.assert_allclose(Q, Q_star, rtol=1e-9, atol=1e-9)


def test_bonus_and_cap_at_the_last_step():
    """At h = H - 1 (V_H = 0): Qbar = min(R + c (H span / alpha) sqrt(L / n), hi) with
    L = log(K H S A / delta') with the paper's delta' = delta / 5, and the cap hi for unvisited
    pairs."""
    model = random_mdp(3, 2, 4, 0)
    H, S, A = 4, 3, 2
    agent = ICVaRRM(model, alpha=0.2, delta=0.05, bonus_scale=0.01)
    agent._model, agent._pooled = model, False
    counts = np.zeros((H, S, A, S))
    counts[H - 1, 0, 1] = [3, 1, 0]  # n = 4
    counts[H - 1, 2, 0] = [0, 0, 50]  # n = 50
    Q = agent._plan(counts, n_episodes=100)
    r_min, r_max = model.reward_bounds
    L = np.log(100 * H * S * A / (0.05 / 5))  # Du et al., Algorithm 1: delta' = delta / 5
    for (s, a), n in {(0, 1): 4, (2, 0): 50}.items():
        bonus = 0.01 * H * (r_max - r_min) / 0.2 * np.sqrt(L / n)
        assert np.isclose(Q[H - 1, s, a], min(model.R[H - 1, s, a] + bonus, r_max))
    assert Q[H - 1, 1, 0] == r_max  # unvisited: the cap
    assert np.all(Q[0] <= H * r_max + 1e-12)


@pytest.mark.slow
def test_learns_with_sublinear_regret():
    """random_mdp(3, 2, 3, seed 0), nested CVaR_0.2, bonus_scale 0.05. Measured here:
    regret(800) / regret(400) = 1.37 (linear would be 2; 1.29 before the paper's delta' =
    delta / 5 made the bonus 5% larger); the last 200 episodes' mean regret (0.046) is
    0.22 of the first 200's (0.213)."""
    model = random_mdp(3, 2, 3, 0)
    hist = ICVaRRM(model, alpha=0.2, bonus_scale=0.05, seed=0).learn(800)
    cum = np.cumsum(hist.regret)
    assert cum[-1] / cum[399] < 1.5, cum[-1] / cum[399]
    assert hist.regret[-200:].mean() < 0.3 * hist.regret[:200].mean()
    assert np.all(hist.regret >= -1e-12)


def test_env_and_model_forms_learn():
    """Through riskrl/TabularMDP-v0 or simulating the model: on risky_shortcut both end on
    the safe road (the CVaR_0.1-optimal first action) with zero regret (measured: the last
    risky episode is 38 and 69 of 150)."""
    model = risky_shortcut()
    env = gymnasium.make("riskrl/TabularMDP-v0", model=model)
    for source in (model, env):
        agent = ICVaRRM(source, alpha=0.1, bonus_scale=0.01, seed=1)
        hist = agent.learn(150)
        assert hist.regret[-50:].max() == 0.0
        assert agent.act(0, 0) == 0  # safe road


def test_check_agent_model_and_env():
    model = random_mdp(3, 2, 3, 1)
    check_agent(lambda m, seed: ICVaRRM(m, alpha=0.3, seed=seed), model)
    env = gymnasium.make("riskrl/TabularMDP-v0", model=model)
    check_agent(lambda e, seed: ICVaRRM(e, alpha=0.3, seed=seed), env)


@pytest.mark.parametrize("params, match", [
    (dict(alpha=0.0), r"'alpha'.*\(0, 1\]"),
    (dict(alpha=1.5), r"'alpha'"),
    (dict(delta=1.0), r"'delta'"),
    (dict(bonus_scale=-1.0), r"'bonus_scale'"),
    (dict(stationary="yes"), r"'stationary'"),
])
def test_bad_parameters(params, match):
    with pytest.raises(InvalidParameterError, match=match):
        ICVaRRM(random_mdp(3, 2, 3, 0), **params).learn(1)


def test_bad_model_and_act():
    with pytest.raises(InvalidParameterError, match="TabularModel"):
        ICVaRRM(gymnasium.make("CartPole-v1")).learn(1)
    agent = ICVaRRM(random_mdp(3, 2, 3, 0))
    agent.learn(2)
    with pytest.raises(InvalidParameterError, match="'step'"):
        agent.act(0, 3)
    with pytest.raises(InvalidParameterError, match="state"):
        agent.act(5, 0)
    for bad in (-1, 1.5, np.nan, [0, 1]):
        with pytest.raises(InvalidParameterError, match="state"):
            agent.act(bad, 0)
    assert agent.act(np.int64(2), 0) == agent.act(2.0, 0)


def test_greedy_with_priority_breaks_ties_by_priority_only():
    from riskrl.agents._base import greedy_with_priority

    q = np.array([[1.0, 3.0, 3.0, 2.0],    # tie between 1 and 2
                  [5.0, 1.0, 0.0, 4.0],    # clear maximum at 0
                  [2.0, 2.0, 2.0, 2.0]])   # all tied
    prio = np.array([0.9, 0.2, 0.7, 0.99])
    np.testing.assert_array_equal(greedy_with_priority(q, prio), [2, 0, 3])
    # broadcasting over leading axes: (H, S, A) values with (H, 1, A) priorities
    Q = np.stack([q, q])
    P = np.stack([prio, prio[::-1]])[:, None, :]
    np.testing.assert_array_equal(greedy_with_priority(Q, P), [[2, 0, 3], [1, 0, 0]])


def test_cap_is_the_largest_return_of_the_remaining_steps_for_negative_rewards():
    """Tabular models never end early, so an unvisited pair's Qbar is (H - h) r_max; with
    rewards in [-1, -0.5] that is below one step's r_max (the earlier max(r_max, (H - h)
    r_max) capped every step at r_max)."""
    model = random_mdp(3, 2, 4, 0, reward_low=-1.0, reward_high=-0.5)
    agent = ICVaRRM(model, alpha=0.2)
    agent._model, agent._pooled = model, False
    Q = agent._plan(np.zeros((4, 3, 2, 3)), n_episodes=10)
    r_max = model.reward_bounds[1]
    for h in range(4):
        np.testing.assert_allclose(Q[h], (4 - h) * r_max)


def test_an_env_with_a_trajectory_reward_is_refused():
    from riskrl.envs.tabular import TabularMDPEnv
    from riskrl.preferences import visit_count_embedding

    model = random_mdp(3, 2, 4, 0)
    env = TabularMDPEnv(model, trajectory_reward=(visit_count_embedding(model), np.ones(6)))
    with pytest.raises(InvalidParameterError, match="trajectory reward"):
        ICVaRRM(env)


def test_regret_is_re_derivable_from_the_recorded_start_states():
    """With a random initial distribution the regret of episode k is measured from its own
    start state, which the history now records (it could only be guessed)."""
    from riskrl.planning import nested_policy_value

    model = random_mdp(3, 2, 3, 5)
    mu = np.array([0.5, 0.3, 0.2])
    model = type(model)(model.P, model.R, initial_state=mu)
    agent = ICVaRRM(model, alpha=0.2, seed=0)
    hist = agent.learn(20)
    starts = hist.extra["start_state"]
    assert starts.shape == (20,) and len(set(starts.tolist())) > 1
    rho = CVaR(0.2)
    _, V_star, _ = nested_value_iteration(model, rho)
    for k in range(20):
        V_pi = nested_policy_value(model, rho, hist.extra["policy"][k])
        assert hist.regret[k] == pytest.approx(V_star[0, starts[k]] - V_pi[0, starts[k]],
                                               abs=1e-12)


def test_a_save_from_the_callback_holds_the_plan_of_its_counts(tmp_path):
    """q_ was planned only after the last episode: a callback's save paired the counts so far
    with the previous learn's Qbar (or none: the loaded agent said 'not trained')."""
    model = random_mdp(3, 2, 3, 0)
    saved = {}

    def save_at_9(agent, k):
        if k == 9:
            agent.save(tmp_path / "mid")
            saved["q"] = agent._plan(agent.counts_.copy(), 20)

    fresh = ICVaRRM(model, alpha=0.3, bonus_scale=0.05)
    fresh.learn(20, callback=save_at_9)
    back = ICVaRRM.load(tmp_path / "mid", model)
    assert back.counts_.sum() == 10 * model.horizon
    np.testing.assert_array_equal(back.q_, saved["q"])
    assert back.act(0, 0) == int(np.argmax(saved["q"][0, 0]))
    # the same run without the callback: same returns, and q_ is the plan of all 20 episodes
    again = ICVaRRM(model, alpha=0.3, bonus_scale=0.05)
    np.testing.assert_array_equal(again.learn(20).returns, fresh.history_.returns)
    np.testing.assert_array_equal(again.q_, again._plan(again.counts_, 20))


def test_load_refuses_a_model_of_another_size(tmp_path):
    """A model with another S, A or H used to load: with A = 3 the evaluation ran on it, with
    S = 5 it failed later saying the state must be in [0, 2]."""
    agent = ICVaRRM(random_mdp(3, 2, 3, 0))
    agent.learn(3)
    agent.save(tmp_path / "a")
    ICVaRRM.load(tmp_path / "a", random_mdp(3, 2, 3, 5))  # another model of the same size
    for S, A, H in [(3, 3, 3), (5, 2, 3), (3, 2, 4)]:
        with pytest.raises(InvalidParameterError, match=rf"model passed has \(H, S, A\) = "
                                                        rf"\({H}, {S}, {A}\), but the saved "
                                                        r"agent was trained on one with \(H, S, A\) "
                                                        r"= \(3, 3, 2\)"):
            ICVaRRM.load(tmp_path / "a", random_mdp(S, A, H, 0))


def test_load_names_inconsistent_counts(tmp_path):
    """counts_ of the wrong shape beside a matching q_ printed the same (H, S, A) twice."""
    import json

    from riskrl._io import read_npz, write_npz

    model = random_mdp(3, 2, 3, 0)
    ICVaRRM(model).learn(2)
    agent = ICVaRRM(model)
    agent.learn(2)
    agent.save(tmp_path / "a")
    meta = json.loads((tmp_path / "a" / "params.json").read_text())
    del meta["state_sha256"]  # (a file of an older version: checked array by array)
    (tmp_path / "a" / "params.json").write_text(json.dumps(meta))
    arrays = read_npz(tmp_path / "a" / "state.npz")
    write_npz(tmp_path / "a" / "state.npz", {**arrays, "counts_": arrays["counts_"][:, :2]})
    with pytest.raises(InvalidParameterError, match=r"saved counts_ have shape \(3, 2, 2, 3\), "
                                                    r"not \(H or 1, S, A, S\) = \(3 or 1, 3, 2, 3\)"):
        ICVaRRM.load(tmp_path / "a", model)
