"""Contract checks of the preference-based stack, re-derived independently of its internals.

- trajectory planners (RA-PbRL Eqs. 4 and 6) against an independent recursive enumeration
  of every deterministic history-dependent policy, for a non-additive embedding;
- with per-step rewards, agreement with the per-step planners (RA-PbRL Lemmas 3.6-3.7);
- the Bradley-Terry teacher's answer frequencies;
- RA-PbRL's bad-input contract and its exact-regret history.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from riskrl.envs.tabular import TabularModel, random_mdp
from riskrl.planning import nested_value_iteration, static_cvar_plan
from riskrl.planning.trajectory import nested_trajectory_plan, static_trajectory_plan
from riskrl.preferences import (
    BradleyTerryTeacher,
    visit_count_embedding,
    visited_indicator_embedding,
)
from riskrl.risk import CVaR


def _cvar_atoms(values, probs, alpha):
    """CVaR_alpha of a discrete law by the greedy lower-tail fill (independent of riskrl.risk)."""
    order = np.argsort(values, kind="stable")
    v, p = np.asarray(values)[order], np.asarray(probs)[order]
    need, acc = alpha, 0.0
    for vi, pi in zip(v, p):
        take = min(pi, need)
        acc += take * vi
        need -= take
        if need <= 1e-15:
            break
    return acc / alpha


def _all_policy_laws(model, reward_of, s0):
    """Return laws (list of (values, probs)) of every deterministic history-dependent policy.

    Recursion over the history tree: at a decision node a policy picks an action and, for each
    next state, an independent sub-policy; the laws are combined over the Cartesian product.
    """
    H, S = model.horizon, model.n_states
    P = model.P

    def node(h, states, actions):
        if h == H:
            return [([reward_of(np.array(states), np.array(actions))], [1.0])]
        laws = []
        for a in range(model.n_actions):
            succ = [s for s in range(S) if P[h, states[-1], a, s] > 0]
            children = [node(h + 1, [*states, s], [*actions, a]) for s in succ]
            for combo in itertools.product(*children):
                vals, probs = [], []
                for s, (cv, cp) in zip(succ, combo):
                    vals.extend(cv)
                    probs.extend(np.asarray(cp) * P[h, states[-1], a, s])
                laws.append((vals, probs))
        return laws

    return node(0, [s0], [])


def _tiny_model(seed, S=2, A=2, H=3):
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.ones(S), size=(H, S, A))
    R = rng.uniform(size=(H, S, A))
    return TabularModel(P, R, initial_state=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("alpha", [0.1, 0.4, 1.0])
def test_static_trajectory_plan_equals_enumeration_non_additive(seed, alpha):
    model = _tiny_model(seed)
    emb = visited_indicator_embedding(model)
    w = np.random.default_rng(seed + 10).normal(size=emb.dim)
    laws = _all_policy_laws(model, lambda s, a: float(w @ emb((s, a))), 0)
    best = max(_cvar_atoms(v, p, alpha) for v, p in laws)
    plan = static_trajectory_plan(model, w, emb, alpha=alpha)
    assert plan.value == pytest.approx(best, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("seed", [0, 3])
@pytest.mark.parametrize("alpha", [0.2, 0.6])
def test_nested_trajectory_plan_equals_recursion_non_additive(seed, alpha):
    model = _tiny_model(seed)
    emb = visited_indicator_embedding(model)
    w = np.random.default_rng(seed + 20).normal(size=emb.dim)
    H, S = model.horizon, model.n_states

    def value(h, states, actions):  # Eq. 4 by plain recursion over histories
        if h == H:
            return float(w @ emb((np.array(states), np.array(actions))))
        best = -np.inf
        for a in range(model.n_actions):
            nxt = np.array([value(h + 1, [*states, s], [*actions, a]) for s in range(S)])
            probs = model.P[h, states[-1], a]
            keep = probs > 0
            best = max(best, _cvar_atoms(nxt[keep], probs[keep], alpha))
        return best

    plan = nested_trajectory_plan(model, w, emb, risk=CVaR(alpha))
    assert plan.value == pytest.approx(value(0, [0], []), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("alpha", [0.1, 0.5])
def test_per_step_rewards_agree_with_per_step_planners(alpha):
    model = random_mdp(3, 2, 3, rng=np.random.default_rng(5))
    emb = visit_count_embedding(model, per_step=True)  # cell (h, s, a) -> h*S*A + s*A + a
    w = model.R.reshape(-1)
    _, V, _ = nested_value_iteration(model, CVaR(alpha))
    nested = nested_trajectory_plan(model, w, emb, risk=CVaR(alpha))
    assert nested.value == pytest.approx(V[0, 0], rel=1e-9)
    static = static_trajectory_plan(model, w, emb, alpha=alpha)
    assert static.value == pytest.approx(static_cvar_plan(model, alpha).value, rel=1e-9)


def test_teacher_frequencies_follow_the_logistic_link():
    model = _tiny_model(0)
    emb = visit_count_embedding(model)
    w = np.zeros(emb.dim)
    w[0] = 1.0
    teacher = BradleyTerryTeacher(w, emb, temperature=0.5, rng=np.random.default_rng(0))
    n = 20_000
    phi1 = np.zeros((n, emb.dim))
    phi1[:, 0] = 1.0  # r1 - r2 = 1, so P(o = 1) = sigma(1 / 0.5)
    answers = teacher.prefer_features(phi1, np.zeros((n, emb.dim)))
    p = 1.0 / (1.0 + np.exp(-2.0))
    assert set(np.unique(answers)) <= {0, 1}
    assert abs(answers.mean() - p) < 4 * np.sqrt(p * (1 - p) / n)
    flipped = BradleyTerryTeacher(w, emb, temperature=0.5, mistake_prob=1.0,
                                  rng=np.random.default_rng(0))
    assert abs(flipped.prefer_features(phi1, np.zeros((n, emb.dim))).mean() - (1 - p)) < 0.02


def test_rapbrl_bad_inputs():
    from riskrl.agents import RAPbRL

    model = _tiny_model(1)
    emb = visit_count_embedding(model)
    good = BradleyTerryTeacher(np.ones(emb.dim), emb, rng=np.random.default_rng(0))
    for kwargs, match in [({"alpha": 0.0}, "alpha"), ({"alpha": 1.5}, "alpha"),
                          ({"delta": 0.0}, "delta"), ({"delta": 1.0}, "delta")]:
        with pytest.raises(ValueError, match=match):
            RAPbRL(model, embedding=emb, **kwargs).learn(n_episodes=2, teacher=good)
    with pytest.raises(ValueError, match="dim"):
        BradleyTerryTeacher(np.ones(emb.dim + 1), emb)

    class Bad(BradleyTerryTeacher):
        def prefer(self, traj1, traj2):
            return 2

        def prefer_features(self, phi1, phi2):
            return np.full(np.shape(phi1)[:-1], 2)

    bad = Bad(np.ones(emb.dim), emb, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="0/1|0 or 1|teacher"):
        RAPbRL(model, embedding=emb).learn(n_episodes=2, teacher=bad)


@pytest.mark.parametrize("objective", ["static", "nested"])
def test_rapbrl_history_records_exact_nonnegative_regret(objective):
    from riskrl.agents import RAPbRL

    model = _tiny_model(2)
    emb = visit_count_embedding(model)
    teacher = BradleyTerryTeacher(np.random.default_rng(3).uniform(size=emb.dim), emb,
                                  rng=np.random.default_rng(4))
    agent = RAPbRL(model, objective=objective, alpha=0.2, embedding=emb, seed=0)
    history = agent.learn(n_episodes=20, teacher=teacher)
    assert history.regret.shape == (20,)
    assert np.all(history.regret >= -1e-9)
    np.testing.assert_allclose(history.cumulative_regret, np.cumsum(history.regret))


def test_transition_radii_are_weissman_capped_at_the_simplex_diameter():
    """r(h, s, a) = scale sqrt(2 S log(2 T H S A / delta) / n), capped at 2 (the L1 diameter
    of the simplex), and 2 for unvisited pairs (independent re-derivation)."""
    from riskrl.agents._pbrl_common import TransitionConfidence

    S, A, H, T, delta = 3, 2, 2, 50, 0.1
    conf = TransitionConfidence(S, A, H, stationary=False, delta=delta, n_episodes=T)
    states = np.array([[0, 1, 2]] * 400 + [[0, 2, 1]])
    actions = np.array([[1, 0]] * 400 + [[0, 0]])
    conf.update(states, actions)
    r = np.asarray(conf.radius())
    log_term = np.log(2 * T * H * S * A / delta)
    assert r[0, 0, 1] == pytest.approx(np.sqrt(2 * S * log_term / 400))  # 400 visits
    assert r[0, 0, 0] == 2.0 and np.sqrt(2 * S * log_term / 1) > 2  # 1 visit: capped
    assert r[0, 1, 1] == 2.0  # unvisited
    assert r.max() <= 2.0


@pytest.mark.parametrize("kwargs", [{"reg": 1e-300}, {"temperature": 1e-12},
                                    {"temperature": 1e-300},
                                    {"link": "linear", "temperature": 1e-12}])
@pytest.mark.parametrize("learner", ["RAPbRL", "PbOP", "ICVaRRLHF"])
def test_a_singular_preference_fit_names_reg_and_temperature(learner, kwargs):
    """reg = 1e-300 or a tiny temperature raised numpy's raw LinAlgError ('Singular matrix',
    'Eigenvalues did not converge'), or ran on infinities with overflow warnings."""
    import riskrl.agents as agents
    from riskrl.errors import InvalidParameterError

    model = random_mdp(2, 2, 2, rng=1)
    emb = visit_count_embedding(model)
    teacher = BradleyTerryTeacher(np.linspace(-1, 1, emb.dim), emb, rng=0)
    with pytest.raises(InvalidParameterError, match=r"least-squares system is singular: the "
                                                    r"'reg' parameter \(.+\) is too small .+ "
                                                    r"\(temperature="):
        getattr(agents, learner)(model, **kwargs).learn(6, teacher)
    history = getattr(agents, learner)(model, temperature=1e-7).learn(6, teacher)
    assert np.isfinite(history.returns).all()
