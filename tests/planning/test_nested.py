"""Nested (iterated) risk planning: value iteration, brute force, closed-form instances."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from riskrl.envs.tabular import (
    TabularMDPEnv,
    TabularModel,
    du_lower_bound_chain,
    random_mdp,
    risky_shortcut,
)
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError, UnknownNameError
from riskrl.planning import _brute
from riskrl.planning.nested import nested_policy_value, nested_value_iteration, policies_differ
from riskrl.risk import CVaR, Expectation, risk_measure


def _models():
    """Tiny random models: S in {2, 3}, A = 2, H in {2, 3}, some with a random start."""
    out = []
    for seed, (S, H) in enumerate(itertools.product((2, 3), (2, 3))):
        out.append(random_mdp(S, 2, H, seed, concentration=0.7))
        m = random_mdp(S, 2, H, 100 + seed, reward_low=-1.0)
        out.append(TabularModel(m.P, m.R, initial_state=np.full(S, 1.0 / S)))
    return out


def _value_iteration_loops(model):
    """Ordinary (risk-neutral) value iteration written with plain loops."""
    H, S, A = model.horizon, model.n_states, model.n_actions
    V = np.zeros((H + 1, S))
    for h in reversed(range(H)):
        for s in range(S):
            best = -np.inf
            for a in range(A):
                q = model.R[h, s, a]
                for t in range(S):
                    q += model.P[h, s, a, t] * V[h + 1, t]
                best = max(best, q)
            V[h, s] = best
    return V


@pytest.mark.parametrize("seed", range(4))
def test_expectation_equals_ordinary_value_iteration(seed):
    model = random_mdp(4, 3, 5, seed)
    Q, V, pi = nested_value_iteration(model, Expectation())
    np.testing.assert_allclose(V, _value_iteration_loops(model), rtol=0, atol=1e-12)
    assert Q.shape == (5, 4, 3) and V.shape == (6, 4) and pi.shape == (5, 4)
    np.testing.assert_array_equal(V[5], 0.0)
    np.testing.assert_allclose(Q[np.arange(5)[:, None], np.arange(4)[None], pi], V[:5])
    np.testing.assert_allclose(nested_policy_value(model, "mean", pi), V, atol=1e-12)
    # CVaR_1 is the mean
    np.testing.assert_allclose(nested_value_iteration(model, CVaR(1.0))[1], V, atol=1e-12)


RISKS = ["cvar:0.1", "cvar:0.35", "cvar:0.8", "worst", "evar:0.3", "wang:0.7", "mean"]


@pytest.mark.parametrize("risk", RISKS)
def test_nested_optimum_equals_brute_force_over_markov_policies(risk):
    try:
        rho = risk_measure(risk)
    except UnknownNameError:
        pytest.skip(f"{risk} not available in riskrl.risk yet")
    for model in _models():
        _, V, pi = nested_value_iteration(model, rho)
        values, policies = _brute.markov_nested_values(model, rho)
        # the optimum is attained by a Markov policy, in every start state at once
        np.testing.assert_allclose(V[0], values.max(axis=0), rtol=0, atol=1e-10)
        np.testing.assert_allclose(nested_policy_value(model, rho, pi)[0], V[0], atol=1e-10)
        # policy evaluation agrees with the brute-force evaluation on arbitrary policies
        for k in (0, len(policies) // 3, len(policies) - 1):
            np.testing.assert_allclose(nested_policy_value(model, rho, policies[k])[0],
                                       values[k], atol=1e-10)


def test_cvar_backup_by_hand():
    # one step: next-state values 0, 10, 20 with probabilities 0.05, 0.15, 0.8
    P = np.zeros((1, 1, 1, 3))
    P[0, 0, 0] = [0.05, 0.15, 0.8]
    P2 = np.zeros((2, 3, 1, 3))
    P2[0] = P[0, 0]  # step 0 from every state
    P2[1, :, 0, 0] = 1.0
    R = np.zeros((2, 3, 1))
    R[1, :, 0] = [0.0, 10.0, 20.0]
    model = TabularModel(P2, R, initial_state=0)
    Q, V, _ = nested_value_iteration(model, CVaR(0.1))
    assert V[0, 0] == pytest.approx((0.05 * 0 + 0.05 * 10) / 0.1)
    assert nested_value_iteration(model, "worst")[1][0, 0] == 0.0
    assert nested_value_iteration(model, "mean")[1][0, 0] == pytest.approx(17.5)


def test_ties_go_to_the_lowest_action():
    m = random_mdp(3, 1, 3, 0)
    P = np.repeat(m.P, 3, axis=2)
    R = np.repeat(m.R, 3, axis=2)
    for rho in (Expectation(), CVaR(0.2)):
        _, _, pi = nested_value_iteration(TabularModel(P, R), rho)
        np.testing.assert_array_equal(pi, 0)
    R2 = R.copy()
    R2[:, :, 2] += 1e-3  # a real difference is not a tie
    np.testing.assert_array_equal(nested_value_iteration(TabularModel(P, R2), "mean")[2], 2)


def test_risky_shortcut_optima_differ_as_documented():
    m = risky_shortcut()
    _, V_mean, pi_mean = nested_value_iteration(m, Expectation())
    _, V_cvar, pi_cvar = nested_value_iteration(m, CVaR(0.1))
    assert pi_mean[0, 0] == 1 and V_mean[0, 0] == pytest.approx(1.8)
    assert pi_cvar[0, 0] == 0 and V_cvar[0, 0] == pytest.approx(1.0)
    assert nested_policy_value(m, CVaR(0.1), pi_mean)[0, 0] == pytest.approx(0.0, abs=1e-12)
    assert nested_policy_value(m, "mean", pi_cvar)[0, 0] == pytest.approx(1.0)
    assert nested_value_iteration(m, CVaR(0.3))[2][0, 0] == 1  # alpha > 0.2: shortcut again
    assert policies_differ(m, 0.1) and policies_differ(m, 0.1, objective="static")
    assert policies_differ(m, 0.1, criterion="start_action")
    assert not policies_differ(m, 0.5) and not policies_differ(m, 0.5, objective="static")


@pytest.mark.parametrize("alpha, n, A, H, a_star", [
    (0.1, 3, 2, 10, 0), (0.25, 2, 3, 6, 2), (1 / 3, 4, 2, 9, 1), (0.05, 5, 4, 30, 3)])
def test_du_chain_values_as_derived(alpha, n, A, H, a_star):
    m = du_lower_bound_chain(alpha, n_chain=n, n_actions=A, horizon=H, optimal_action=a_star)
    eta = min(alpha / 2, 0.5 * alpha * (n - 1) / (3 * (H - n)))
    Q, V, pi = nested_value_iteration(m, CVaR(alpha))
    bandit = n - 1
    expected_q = np.full(A, 0.2 * (H - n))
    expected_q[a_star] = (0.2 + 0.6 * eta / alpha) * (H - n)
    np.testing.assert_allclose(Q[n - 1, bandit], expected_q, atol=1e-12)
    assert pi[n - 1, bandit] == a_star
    assert V[0, 0] == pytest.approx(min(expected_q[a_star], 0.2 * (H - 1)), abs=1e-12)
    wrong = pi.copy()
    wrong[n - 1, bandit] = (a_star + 1) % A
    if A > 1:
        assert nested_policy_value(m, CVaR(alpha), wrong)[0, 0] == pytest.approx(0.2 * (H - n))
        assert V[0, 0] - 0.2 * (H - n) == pytest.approx(0.1 * (n - 1))  # default-eta regret
    # eta above the threshold: the optimal start value saturates at 0.2 (H - 1)
    big = min(0.99 * alpha, 3 * alpha * (n - 1) / (3 * (H - n)))
    if big > alpha * (n - 1) / (3 * (H - n)):
        m2 = du_lower_bound_chain(alpha, n, A, H, eta=big, optimal_action=a_star)
        assert nested_value_iteration(m2, CVaR(alpha))[1][0, 0] == pytest.approx(0.2 * (H - 1))


def test_fraction_of_random_models_where_optima_differ():
    """Measured on seeds 0-199: plain 67% ("value") / 15% ("start_action"); planted 100% / 66%."""
    seeds = range(60)
    plain = [random_mdp(4, 3, 6, s) for s in seeds]
    planted = [random_mdp(4, 3, 6, s, plant_risky_action=True) for s in seeds]
    f = {(name, crit): np.mean([policies_differ(m, 0.1, criterion=crit) for m in models])
         for name, models in (("plain", plain), ("planted", planted))
         for crit in ("value", "start_action")}
    assert f["planted", "value"] >= 0.95
    assert 0.4 <= f["plain", "value"] <= 0.85
    assert f["plain", "start_action"] <= 0.3
    assert f["planted", "start_action"] >= 0.5


def test_greedy_ties_are_absolute_near_zero_and_relative_far_from_it():
    """Q within tol * max(1, |max Q|) of the best is a tie (lowest index wins): rounding
    noise around Q = 0 must not pick an arbitrary action."""
    from riskrl.planning.nested import greedy

    assert greedy(np.array([-1e-11, 0.0])) == 0  # |gap| 1e-11 < 1e-10 * max(1, 0)
    assert greedy(np.array([-1e-9, 0.0])) == 1
    assert greedy(np.array([1e6 - 1e-5, 1e6])) == 0  # relative: 1e-5 < 1e-10 * 1e6
    assert greedy(np.array([1e6 - 1e-3, 1e6])) == 1
    # in the planner the tolerance is relative to the model's return scale H max|R|: a gap
    # of 1e-11 is a tie among rewards of order 1, not among rewards of order 1e-11
    P = np.ones((1, 2, 1))
    _, V, pi = nested_value_iteration(TabularModel(P, np.array([[-1e-11, 0.0]]), horizon=1),
                                      CVaR(0.5))
    assert pi[0, 0] == 1 and V[0, 0] == 0.0
    P = np.ones((2, 2, 2)) / 2
    R = np.array([[-1e-11, 0.0], [1.0, 1.0]])  # scale 1
    _, V, pi = nested_value_iteration(TabularModel(P, R, horizon=1), CVaR(0.5))
    assert pi[0, 0] == 0
    m = TabularModel(np.ones((1, 1, 2, 1)), np.array([[[1e-11, 3e-11]]]))
    _, V, pi = nested_value_iteration(m, Expectation())
    assert pi[0, 0] == 1 and V[0, 0] == 3e-11


def test_static_plan_at_any_reward_scale():
    """Returns of order 1e-300 used to merge into one atom (an absolute tolerance 1e-9)."""
    from riskrl.planning import static_cvar_plan

    R = np.array([[[1e-300, 0.0], [0.0, 2e-300]]] * 2)
    m = TabularModel(np.full((2, 2, 2, 2), 0.5), R)
    ref = TabularModel(np.full((2, 2, 2, 2), 0.5), R * 1e300)
    for alpha in (1.0, 0.5):
        assert static_cvar_plan(m, alpha).value == pytest.approx(
            1e-300 * static_cvar_plan(ref, alpha).value, rel=1e-12, abs=0)
    assert static_cvar_plan(ref, 1.0).value == pytest.approx(2.5)
    assert static_cvar_plan(ref, 0.5).value == pytest.approx(2.0)


def test_planner_input_errors():
    m = random_mdp(3, 2, 2, 0)
    with pytest.raises(InvalidParameterTypeError, match="env.unwrapped.model"):
        nested_value_iteration(TabularMDPEnv(m), CVaR(0.1))
    with pytest.raises(InvalidParameterTypeError, match="'risk' parameter"):
        nested_value_iteration(m, 0.1)
    with pytest.raises(UnknownNameError):
        nested_value_iteration(m, "cvr:0.1")
    with pytest.raises(InvalidParameterTypeError, match="shape \\(2, 3\\)"):
        nested_policy_value(m, CVaR(0.1), np.zeros((3, 2), dtype=int))
    with pytest.raises(InvalidParameterTypeError, match="int array"):
        nested_policy_value(m, CVaR(0.1), np.zeros((2, 3)))
    with pytest.raises(InvalidParameterError, match="values in \\[0, 1\\]"):
        nested_policy_value(m, CVaR(0.1), np.full((2, 3), 2))
    with pytest.raises(InvalidParameterTypeError, match="history-dependent .*trajectory_policy_value"):
        nested_policy_value(m, CVaR(0.1), lambda step, state, history: 0)
    with pytest.raises(InvalidParameterError, match="'objective'"):
        policies_differ(m, 0.1, objective="both")
    with pytest.raises(InvalidParameterError, match="'alpha'"):
        policies_differ(m, 1.5)
