"""Static CVaR planning (Bäuerle-Ott) and exact return distributions, against brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import stats

from riskrl.envs.tabular import TabularMDPEnv, TabularModel, random_mdp, risky_shortcut
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError
from riskrl.planning import _brute
from riskrl.planning.nested import nested_value_iteration
from riskrl.planning.static import StaticCVaRPlan, static_cvar_plan, static_policy_distribution

ALPHAS = (0.05, 0.2, 0.5, 1.0)


def _tiny_models():
    """S in {2, 3}, A = 2, H in {2, 3}; a spread-out start where brute force stays small."""
    out = []
    for seed, (S, H) in enumerate(itertools.product((2, 3), (2, 3))):
        out.append(random_mdp(S, 2, H, 10 + seed, concentration=0.8))
        if S == 2 or H == 2:
            m = random_mdp(S, 2, H, 50 + seed, reward_low=-1.0)
            mu = np.arange(1.0, S + 1.0) / (S * (S + 1) / 2)
            out.append(TabularModel(m.P, m.R, initial_state=mu))
    # repeated rewards: partial returns coincide, exercising the merging of levels
    m = random_mdp(3, 2, 3, 7)
    out.append(TabularModel(m.P, np.round(m.R * 2) / 2))
    return out


@pytest.mark.parametrize("index", range(8))
def test_static_cvar_equals_brute_force_over_history_dependent_policies(index):
    model = _tiny_models()[index]
    brutes = _brute.brute_static_cvar(model, ALPHAS)
    for alpha, (brute, _) in zip(ALPHAS, brutes):
        plan = static_cvar_plan(model, alpha)
        assert plan.value == pytest.approx(brute, abs=1e-10)
        # the plan's own policy attains its value
        values, probs = static_policy_distribution(model, plan)
        assert _brute.cvar_of_atoms(values, probs, alpha) == pytest.approx(plan.value, abs=1e-10)
        assert np.any(np.isclose(values, plan.budget))  # the optimal b is an attainable return
    # history-dependent policies can beat every Markov policy; never the other way round
    best_markov = max(_brute.cvar_of_atoms(v, p, 0.2)
                      for v, p in _brute.markov_return_distributions(model))
    assert static_cvar_plan(model, 0.2).value >= best_markov - 1e-12


def _catch_up_model():
    """Start -> lucky (+2) or unlucky (0), each w.p. 1/2 -> junction, where action 0 pays 0
    and action 1 gambles: +1 or -0.5 w.p. 1/2 each (H = 4, rewards on states)."""
    S, A = 7, 2
    P = np.zeros((S, A, S))
    P[0, :, 1] = P[0, :, 2] = 0.5
    P[1, :, 3] = P[2, :, 3] = 1.0
    P[3, 0, 6] = 1.0
    P[3, 1, 4] = P[3, 1, 5] = 0.5
    for x in (4, 5, 6):
        P[x, :, x] = 1.0
    R = np.zeros((S, A))
    R[1], R[4], R[5] = 2.0, 1.0, -0.5
    return TabularModel(P, R, horizon=4)


def test_history_dependence_strictly_helps_as_derived():
    # Markov policies choose once at the junction: safe {0, 2} or gamble {3, 1.5, 1, -0.5};
    # gambling only after the unlucky branch gives {2: 1/2, 1: 1/4, -0.5: 1/4}.
    # CVaR_0.75: safe (0/2 + 2/4) / 0.75 = 2/3, gamble (-0.5 + 1 + 1.5) / 4 / 0.75 = 2/3,
    # gamble-if-unlucky (-0.5 + 1 + 2) / 4 / 0.75 = 5/6.
    model = _catch_up_model()
    # actions differ only at the junction, reached at step 2 alone: two Markov behaviours
    safe, gamble = np.zeros((2, 4, 7), dtype=int)
    gamble[2, 3] = 1
    best_markov = max(_brute.cvar_of_atoms(v, p, 0.75)
                      for v, p in _brute.markov_return_distributions(model, [safe, gamble]))
    plan = static_cvar_plan(model, 0.75)
    assert best_markov == pytest.approx(2 / 3) and plan.value == pytest.approx(5 / 6)
    assert plan.budget == pytest.approx(2.0)
    # a float is the remaining budget b - accumulated: 2 - 2 after the lucky branch (safe),
    # 2 - 0 after the unlucky one (gamble)
    assert plan.act(3, 2, plan.budget - 2.0) == 0 and plan.act(3, 2, plan.budget) == 1
    assert plan.act(3, 2, [(0, 0, 0.0), (1, 0, 2.0)]) == 0 and plan.act(3, 2, 0.0) == 0
    assert _brute.brute_static_cvar(model, 0.75)[0] == pytest.approx(5 / 6)


def test_budget_is_the_smallest_maximiser():
    """Return 0 or 1 w.p. 1/2, alpha = 1/2: f(b) = b - E[(b - G)^+] / alpha is 0 at both
    b = 0 and b = 1; the plan's budget is the smallest, the lower alpha-quantile VaR = 0."""
    P = np.zeros((3, 1, 3))
    P[0, 0, 1] = P[0, 0, 2] = 0.5
    P[1, 0, 1] = P[2, 0, 2] = 1.0
    R = np.zeros((2, 3, 1))
    R[1, 2, 0] = 1.0
    plan = static_cvar_plan(TabularModel(P, R, horizon=2), 0.5)
    assert plan.value == pytest.approx(0.0, abs=1e-12)
    assert plan.budget == 0.0


def test_alpha_one_is_the_mean_optimum():
    for model in _tiny_models():
        _, V, _ = nested_value_iteration(model, "mean")
        assert static_cvar_plan(model, 1.0).value == pytest.approx(
            V[0] @ model.initial_distribution, abs=1e-10)


def test_risky_shortcut_static_optima_as_documented():
    m = risky_shortcut()
    plan = static_cvar_plan(m, 0.1)
    assert plan.value == pytest.approx(1.0) and plan.act(0, 0) == 0
    assert plan.act(0, 0, plan.budget) == plan.act(0, 0, []) == 0
    mean_plan = static_cvar_plan(m, 1.0)
    assert mean_plan.value == pytest.approx(1.8) and mean_plan.act(0, 0) == 1
    shortcut = np.zeros((3, 4), dtype=int)
    shortcut[0, 0] = 1
    values, probs = static_policy_distribution(m, shortcut)
    np.testing.assert_allclose(values, [-2.0, 2.0])
    np.testing.assert_allclose(probs, [0.05, 0.95])
    np.testing.assert_allclose(static_policy_distribution(m, np.zeros((3, 4), int))[0], [1.0])
    assert static_cvar_plan(m, 0.3).act(0, 0) == 1  # alpha > 0.2: the shortcut


def test_markov_distribution_matches_enumeration_and_callable_form():
    model = random_mdp(3, 3, 4, 3, concentration=0.5)
    rng = np.random.default_rng(0)
    pi = rng.integers(0, 3, size=(4, 3))
    values, probs = static_policy_distribution(model, pi)
    assert np.all(np.diff(values) > 0) and np.all(probs > 0)
    assert probs.sum() == pytest.approx(1.0, abs=1e-12)
    tr = _brute.trajectories(model, pi)
    ref_v, inverse = np.unique(np.round(tr["rewards"].sum(1), 9), return_inverse=True)
    ref_p = np.bincount(inverse.ravel(), weights=tr["probs"])
    np.testing.assert_allclose(values, ref_v, atol=1e-8)
    np.testing.assert_allclose(probs, ref_p, atol=1e-12)
    seen = []

    def as_callable(step, state, history):
        seen.append(len(history) == step and all(len(x) == 3 for x in history))
        return int(pi[step, state])

    v2, p2 = static_policy_distribution(model, as_callable)
    np.testing.assert_allclose(v2, values, atol=1e-12)
    np.testing.assert_allclose(p2, probs, atol=1e-12)
    assert all(seen)


def test_distribution_matches_monte_carlo():
    model = random_mdp(3, 2, 4, 5, concentration=0.4)
    pi = np.array([[0, 1, 1], [1, 0, 1], [0, 0, 1], [1, 1, 0]])
    values, probs = static_policy_distribution(model, pi)
    rng = np.random.default_rng(42)
    n = 40_000
    s = model.sample_initial(rng, size=n)
    G = np.zeros(n)
    for h in range(model.horizon):
        a = pi[h, s]
        G += model.R[h, s, a]
        s = model.sample_next(h, s, a, rng)
    idx = np.searchsorted(values, G - 1e-9)
    np.testing.assert_allclose(values[idx], G, atol=1e-9)  # every simulated return is an atom
    counts = np.bincount(idx, minlength=len(values))
    big = n * probs >= 5
    obs = np.append(counts[big], counts[~big].sum())
    exp = np.append(n * probs[big], n * probs[~big].sum())
    keep = exp > 0
    assert stats.chisquare(obs[keep], exp[keep]).pvalue > 1e-3


def test_plan_acts_on_history_or_accumulated_reward_in_the_env():
    model = random_mdp(3, 2, 3, 11, reward_low=-1.0)
    plan = static_cvar_plan(model, 0.25)
    assert isinstance(plan, StaticCVaRPlan) and plan.horizon == 3
    env = TabularMDPEnv(model)
    returns = []
    env.reset(seed=0)
    for episode in range(2000):
        s, _ = env.reset()
        history, total = [], 0.0
        for h in range(3):
            a = plan.act(s, h, history)
            if episode < 100:
                assert a == plan.act(s, h, plan.budget - total) == plan(h, s, history)
            s2, r, *_ = env.step(a)
            history.append((s, a, r))
            total += r
            s = s2
        returns.append(total)
    values, probs = static_policy_distribution(model, plan)
    counts = np.array([np.sum(np.isclose(returns, v)) for v in values])
    assert counts.sum() == 2000
    big = 2000 * probs >= 5
    assert stats.chisquare(np.append(counts[big], counts[~big].sum()),
                           2000 * np.append(probs[big], probs[~big].sum())).pvalue > 1e-3


def test_static_input_errors():
    m = random_mdp(3, 2, 2, 0)
    for bad in (0.0, 1.5, "0.1"):
        with pytest.raises((InvalidParameterError, InvalidParameterTypeError), match="'alpha'"):
            static_cvar_plan(m, bad)
    plan = static_cvar_plan(m, 0.3)
    with pytest.raises(InvalidParameterError, match="not attainable"):
        plan.act(0, 1, 123.0)
    with pytest.raises(InvalidParameterError, match="'step'"):
        plan.act(0, 2)
    with pytest.raises(InvalidParameterError, match="'state'"):
        plan.act(3, 0)
    with pytest.raises(InvalidParameterTypeError, match="history_or_budget"):
        plan.act(0, 0, True)
    with pytest.raises(InvalidParameterTypeError, match="history_or_budget"):
        plan.act(0, 0, {"r": 1})
    with pytest.raises(InvalidParameterError, match="must return an int in \\[0, 1\\]"):
        static_policy_distribution(m, lambda step, state, history: 5)
    with pytest.raises(InvalidParameterTypeError, match="shape \\(2, 3\\)"):
        static_policy_distribution(m, np.zeros(3, dtype=int))
    with pytest.raises(InvalidParameterTypeError, match="TabularModel"):
        static_cvar_plan(TabularMDPEnv(m), 0.1)


def test_one_pass_shortfall_functions_match_one_dp_per_budget():
    from riskrl.planning import static as st

    for seed, (S, A, H) in enumerate([(3, 2, 4), (2, 3, 4), (4, 3, 3)]):
        m = random_mdp(S, A, H, seed, reward_low=-1.0, concentration=0.5)
        tol = st._scale_tol(m)
        reach = st._reachable(m)
        levels = st._attainable_levels(m, reach, tol)
        w0 = st._shortfall_functions(m, tol)
        budgets = levels[-1][:: max(1, len(levels[-1]) // 60)]
        one_pass = sum(m.initial_distribution[s] * st._pl_eval(*w0[s], budgets) for s in w0)
        per_budget = [st._budget_policy(m, b, levels, reach)[0] for b in budgets]
        np.testing.assert_allclose(one_pass, per_budget, rtol=0, atol=1e-10)
        # and the plan's policy has exactly the planned CVaR
        plan = static_cvar_plan(m, 0.15)
        v, p = static_policy_distribution(m, plan)
        assert _brute.cvar_of_atoms(v, p, 0.15) == pytest.approx(plan.value, abs=1e-10)


def test_plan_act_refuses_a_nan_accumulated_reward():
    """abs(level - nan) > tol is False: a NaN budget used to pass the attainability check."""
    plan = static_cvar_plan(random_mdp(2, 2, 3, rng=0), 0.5)
    with pytest.raises(InvalidParameterError, match=r"'history_or_budget' .* finite .* Got nan"):
        plan.act(0, 1, float("nan"))
    with pytest.raises(InvalidParameterError, match=r"finite"):
        plan.act(0, 1, [(0, 0, float("nan"))])


def _rare_disaster(eps):
    """a0 at step 0: +0.5, then +1 with probability 1 - eps or -10 with eps; a1: 0, then +1."""
    P = np.zeros((2, 3, 2, 3))
    P[0, 0, 0] = [0, 1 - eps, eps]
    P[0, 0, 1] = [0, 1, 0]
    P[:, 1:, :, 1] = 1
    P[1, 0, :, 0] = 1
    R = np.zeros((2, 3, 2))
    R[0, 0, 0], R[1, 1, :], R[1, 2, :] = 0.5, 1.0, -10.0
    return TabularModel(P, R)


def _rare_disaster_value(eps, alpha):
    """By hand: a1 returns 1 surely; a0 returns 1.5 w.p. 1 - eps and -9.5 w.p. eps."""
    a0 = -9.5 if eps >= alpha else (eps * -9.5 + (alpha - eps) * 1.5) / alpha
    return max(1.0, a0)


@pytest.mark.parametrize("alpha", [1e-6, 1e-8, 1e-10, 1e-12])
@pytest.mark.parametrize("ratio", [0.05, 0.9, 1.1, 50.0])
def test_tiny_alpha_against_the_hand_value(alpha, ratio):
    """The shortfall ties used TIE_TOL * scale, which the value divides by alpha: at alpha =
    1e-12 the plan took the risky action and reported -1049 (returns lie in [-9.5, 1.5])."""
    eps = ratio * alpha
    plan = static_cvar_plan(_rare_disaster(eps), alpha)
    assert plan.value == pytest.approx(_rare_disaster_value(eps, alpha), abs=1e-6)
