"""Trajectory-level planners (RA-PbRL Eqs. 4 and 6) against brute force and per-step planners."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

from riskrl.envs.tabular import TabularModel, random_mdp
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError
from riskrl.planning import (
    nested_policy_value,
    nested_value_iteration,
    static_cvar_plan,
    static_policy_distribution,
)
from riskrl.planning._traj_brute import FullHistoryEmbedding, PathPolicies, path_policies_on_tree
from riskrl.planning.trajectory import (
    HistoryPolicy,
    build_history_tree,
    nested_trajectory_plan,
    nested_trajectory_value,
    sample_trajectories,
    static_trajectory_plan,
    static_trajectory_value,
    trajectory_policy_value,
    trajectory_return_distribution,
    uniform_policy_value,
)
from riskrl.preferences import (
    BradleyTerryTeacher,
    capped_visit_embedding,
    visit_count_embedding,
    visited_indicator_embedding,
)
from riskrl.risk import CVaR, risk_measure

EMBEDDINGS = {
    "counts": visit_count_embedding,
    "indicator": visited_indicator_embedding,
    "state-indicator": lambda m: capped_visit_embedding(m, cap=1, over="state"),
}


def _cvar(values, probs, alpha):
    """Greedy lower-tail CVaR, written independently of riskrl."""
    order = np.argsort(values, kind="stable")
    need, acc = alpha, 0.0
    for v, p in zip(np.asarray(values)[order], np.asarray(probs)[order]):
        take = min(p, need)
        acc += take * v
        need -= take
    return acc / alpha


@pytest.mark.parametrize("emb_name", sorted(EMBEDDINGS))
@pytest.mark.parametrize("seed", [0, 1])
def test_planners_equal_brute_force_over_all_history_policies(emb_name, seed):
    model = random_mdp(2, 2, 3, rng=seed)
    emb = EMBEDDINGS[emb_name](model)
    w = np.random.default_rng(seed + 7).normal(size=emb.dim)
    brute = PathPolicies(2, 2, 3, emb)  # all 2^7 = 128 deterministic policies, every path
    assert brute.n_policies == 128
    for alpha in (0.05, 0.3, 1.0):
        static = brute.values(model.P, w[None], "static", alpha)[:, 0]
        nested = brute.values(model.P, w[None], "nested", alpha)[:, 0]
        ps = static_trajectory_plan(model, w, emb, alpha)
        pn = nested_trajectory_plan(model, w, emb, alpha)
        assert ps.value == pytest.approx(static.max(), abs=1e-12)
        assert pn.value == pytest.approx(nested.max(), abs=1e-12)
        # The returned policies attain the optimum, by the brute-force evaluation too.
        assert static[brute.index_of(ps.policy)] == pytest.approx(ps.value, abs=1e-12)
        assert nested[brute.index_of(pn.policy)] == pytest.approx(pn.value, abs=1e-12)
        assert static_trajectory_value(model, w, emb, ps.policy, alpha) == pytest.approx(
            ps.value, abs=1e-12)
        assert nested_trajectory_value(model, w, emb, pn.policy, alpha) == pytest.approx(
            pn.value, abs=1e-12)


def test_brute_force_path_evaluation_by_independent_enumeration():
    """PathPolicies itself against a loop over action and state sequences."""
    model = random_mdp(2, 2, 3, rng=4)
    emb = visited_indicator_embedding(model)
    w = np.array([0.3, -1.0, 2.0, 0.5])
    brute = PathPolicies(2, 2, 3, emb)
    i = 37
    table = brute.tables[i]
    vals, probs = [], []
    for path in itertools.product(range(2), repeat=3):
        s, a, p = [0], [], 1.0
        for h in range(3):
            prefix = 0
            for x in path[:h]:
                prefix = prefix * 2 + x
            a.append(int(table[brute.offsets[h] + prefix]))
            p *= model.P[h, s[-1], a[-1], path[h]]
            s.append(path[h])
        vals.append(w @ emb((np.array(s), np.array(a))))
        probs.append(p)
    assert brute.values(model.P, w[None], "static", 0.25)[i, 0] == pytest.approx(
        _cvar(vals, probs, 0.25))


def test_full_history_tree_policies_match_path_policies():
    model = random_mdp(2, 2, 3, rng=2)
    emb = visit_count_embedding(model)
    w = np.random.default_rng(0).normal(size=4)
    brute = PathPolicies(2, 2, 3, emb)
    full = FullHistoryEmbedding(emb)
    policies = path_policies_on_tree(brute, build_history_tree(full))
    expect = brute.values(model.P, w[None], "nested", 0.4)[:, 0]
    got = [nested_trajectory_value(model, w, full, p, 0.4) for p in policies[::9]]
    np.testing.assert_allclose(got, expect[::9], atol=1e-12)


def test_nested_with_other_coherent_risk_measures():
    model = random_mdp(2, 2, 3, rng=5)
    emb = visited_indicator_embedding(model)
    w = np.random.default_rng(1).uniform(size=4)
    brute = PathPolicies(2, 2, 3, emb)
    for spec in ("wang:0.75", "evar:0.2", "mean"):
        rho = risk_measure(spec)
        best = brute.values(model.P, w[None], "nested", rho)[:, 0].max()
        assert nested_trajectory_plan(model, w, emb, rho).value == pytest.approx(best, rel=1e-9)


@pytest.mark.parametrize("alpha", [0.1, 0.5, 1.0])
def test_per_step_rewards_agree_with_per_step_planners(alpha):
    """RA-PbRL Lemmas 3.6-3.7: with r(xi) = sum_h R_h(s_h, a_h) the trajectory planners give
    the per-step nested value and the static CVaR of the return."""
    model = random_mdp(3, 2, 4, rng=11)
    emb = visit_count_embedding(model, per_step=True)
    w = model.R.reshape(-1)
    _, V, pi = nested_value_iteration(model, CVaR(alpha))
    plan = nested_trajectory_plan(model, w, emb, CVaR(alpha))
    assert plan.value == pytest.approx(V[0, 0], rel=1e-10)
    # Evaluating the Markov policy as a history policy gives the per-step evaluation.
    pol = nested_policy_value(model, CVaR(alpha), pi)
    assert nested_trajectory_value(model, w, emb, pi, alpha) == pytest.approx(pol[0, 0])
    static = static_trajectory_plan(model, w, emb, alpha)
    assert static.value == pytest.approx(static_cvar_plan(model, alpha).value, rel=1e-10)
    # The history policy is usable by riskrl.planning: its exact return distribution there.
    values, probs = static_policy_distribution(model, static.policy)
    assert _cvar(values, probs, alpha) == pytest.approx(static.value, rel=1e-9)


def test_stationary_rewards_with_state_action_counts():
    rng = np.random.default_rng(3)
    P = rng.dirichlet(np.ones(3), size=(3, 2))
    R = rng.uniform(size=(3, 2))
    model = TabularModel(P, R, initial_state=0, horizon=5)
    emb = visit_count_embedding(model)  # dimension S*A, w = R: the ordinary return
    w = R.ravel()
    _, V, _ = nested_value_iteration(model, CVaR(0.2))
    assert nested_trajectory_plan(model, w, emb, 0.2).value == pytest.approx(V[0, 0])
    assert static_trajectory_plan(model, w, emb, 0.2).value == pytest.approx(
        static_cvar_plan(model, 0.2).value)


def test_non_additive_optimum_is_history_dependent():
    """Visit states 1 and 2 once each: a coin sends the episode to 1 or 2, it comes back to
    0, then the action picks 1 or 2. Only a policy that remembers the coin scores 2 surely;
    every Markov policy scores 1 half of the time."""
    S, A, H = 3, 2, 4
    P = np.zeros((H, S, A, S))
    P[0, 0, :, 1] = P[0, 0, :, 2] = 0.5          # step 0: the coin
    P[1, :, :, 0] = 1.0                          # step 1: back to the start
    P[2, :, 0, 1] = P[2, :, 1, 2] = 1.0          # step 2: the choice
    P[3, :, :, 0] = 1.0
    P[0, 1:, :, 0] = 1.0
    model = TabularModel(P, np.zeros((S, A)), initial_state=0)
    emb = capped_visit_embedding(model, cap=1, over="state")
    w = np.array([0.0, 1.0, 1.0])
    for objective in ("static", "nested"):
        plan = (static_trajectory_plan if objective == "static" else nested_trajectory_plan)(
            model, w, emb, 0.3)
        assert plan.value == pytest.approx(2.0)
        tables = []
        for a in range(A):  # only step 2 in state 0 matters to a Markov policy
            table = np.zeros((H, S), dtype=int)
            table[2, 0] = a
            tables.append(table)
        markov = max(trajectory_policy_value(model, w, emb, t, objective, 0.3) for t in tables)
        assert markov == pytest.approx(1.0)
        assert plan(2, 0, [(0, 0), (1, 0)]) == 1 and plan(2, 0, [(0, 0), (2, 0)]) == 0


def test_app_c_identical_preferences_different_cvar():
    """RA-PbRL App. C: two policies that no preference probability tells apart (every
    comparison between their trajectories is won with probability 1/2), yet with different
    nested and static CVaR; the means are equal, so a mean criterion is indifferent too."""
    S, A, H = 4, 2, 2  # 0 start, 1 middle, 2 low, 3 high
    P = np.zeros((H, S, A, S))
    P[0, 0, 0, 1] = 1.0                      # safe: the middle
    P[0, 0, 1, 2] = P[0, 0, 1, 3] = 0.5      # gamble: low or high
    P[:, 1:, :, :] = np.eye(S)[1:, None, :]  # then stay
    P[1, 0, :, 0] = 1.0
    model = TabularModel(P, np.zeros((S, A)), initial_state=0)
    emb = capped_visit_embedding(model, cap=1, over="state")
    w = np.array([0.0, 0.5, 0.0, 1.0])
    safe = HistoryPolicy.from_markov(build_history_tree(emb), np.zeros((H, S), dtype=int))
    gamble = HistoryPolicy.from_markov(build_history_tree(emb),
                                       np.array([[1, 0, 0, 0], [0, 0, 0, 0]]))
    laws = [trajectory_return_distribution(model, w, emb, p) for p in (safe, gamble)]
    teacher = BradleyTerryTeacher(w, emb, rng=0)
    for (v1, p1), (v2, p2) in itertools.product(laws, laws):
        prob = sum(a * b * teacher.probability_features(np.array([[x, 0, 0, 0]]),
                                                        np.array([[y, 0, 0, 0]]))[0]
                   for x, a in zip(v1 / 1.0, p1) for y, b in zip(v2, p2))
        assert prob == pytest.approx(0.5)
    for objective in ("static", "nested"):
        v_safe = trajectory_policy_value(model, w, emb, safe, objective, 0.25)
        v_gamble = trajectory_policy_value(model, w, emb, gamble, objective, 0.25)
        assert v_safe == pytest.approx(0.5) and v_gamble == pytest.approx(0.0)
        assert trajectory_policy_value(model, w, emb, safe, objective, 1.0) == pytest.approx(
            trajectory_policy_value(model, w, emb, gamble, objective, 1.0))
    assert static_trajectory_plan(model, w, emb, 0.25).policy(0, 0) == 0


def test_uniform_policy_value_by_enumeration():
    model = random_mdp(2, 2, 3, rng=3)
    emb = visited_indicator_embedding(model)
    w = np.random.default_rng(0).normal(size=4)
    vals, probs = [], []
    for acts in itertools.product(range(2), repeat=3):
        for sts in itertools.product(range(2), repeat=3):
            s = [0, *sts]
            p = 1 / 8 * np.prod([model.P[h, s[h], acts[h], s[h + 1]] for h in range(3)])
            vals.append(w @ emb((np.array(s), np.array(acts))))
            probs.append(p)
    assert uniform_policy_value(model, w, emb, "static", 0.3) == pytest.approx(
        _cvar(vals, probs, 0.3))
    assert uniform_policy_value(model, w, emb, "nested", 1.0) == pytest.approx(
        np.dot(vals, probs))


def test_history_policy_calls_and_sampling_agree():
    model = random_mdp(3, 2, 4, rng=1)
    emb = visited_indicator_embedding(model)
    plan = static_trajectory_plan(model, np.random.default_rng(2).normal(size=6), emb, 0.2)
    states, actions = sample_trajectories(model, plan.policy, 50, np.random.default_rng(0))
    for s, a in zip(states[:10], actions[:10]):
        history = []
        for h in range(4):
            assert plan(h, s[h], history) == a[h] == plan.act(s[h], h, history)
            history.append((s[h], a[h], 0.0))
    with pytest.raises(InvalidParameterError, match="step"):
        plan.policy.act(0, 9)
    with pytest.raises(InvalidParameterError, match="pairs"):
        plan.policy.act(0, 2, [(0, 1)])


def test_exact_and_fast_at_paper_size():
    """S = 4, A = 3, H = 6: both objectives, both kinds of embedding, within seconds."""
    model = random_mdp(4, 3, 6, rng=0)
    for make, n_leaves in ((visit_count_embedding, 12376), (visited_indicator_embedding, None)):
        emb = make(model)
        w = np.random.default_rng(1).uniform(size=emb.dim)
        start = time.perf_counter()
        tree = build_history_tree(emb)
        nested = nested_trajectory_plan(model, w, emb, 0.1)
        static = static_trajectory_plan(model, w, emb, 0.1)
        elapsed = time.perf_counter() - start
        if n_leaves is not None:
            assert tree.n_nodes(6) == n_leaves
        assert elapsed < 30.0  # ~1-2 s on an idle core
        assert static_trajectory_value(model, w, emb, static.policy, 0.1) == pytest.approx(
            static.value)
        assert nested_trajectory_value(model, w, emb, nested.policy, 0.1) == pytest.approx(
            nested.value)
        # Each optimum is at least as good as the other objective's policy.
        assert static.value >= static_trajectory_value(model, w, emb, nested.policy, 0.1) - 1e-12
        assert nested.value >= nested_trajectory_value(model, w, emb, static.policy, 0.1) - 1e-12


@pytest.mark.parametrize("call, err, match", [
    (lambda m, e: static_trajectory_plan(m, np.ones(3), e, 0.1), InvalidParameterError, "'w'"),
    (lambda m, e: static_trajectory_plan(m, np.ones(4), e, 0.0), InvalidParameterError, "alpha"),
    (lambda m, e: nested_trajectory_plan(m, np.ones(4), e, 1.5), InvalidParameterError, "risk"),
    (lambda m, e: nested_trajectory_plan(m, np.ones(4), e, [1]), InvalidParameterTypeError,
     "risk"),
    (lambda m, e: nested_trajectory_plan(m, np.ones(4), object(), 0.1),
     InvalidParameterTypeError, "embedding"),
    (lambda m, e: nested_trajectory_plan(m, np.ones(6),
                                         visit_count_embedding(random_mdp(3, 2, 3, rng=0)), 0.1),
     InvalidParameterError, "embedding"),
    (lambda m, e: static_trajectory_value(m, np.ones(4), e, "policy", 0.1),
     InvalidParameterTypeError, "policy"),
    (lambda m, e: trajectory_policy_value(m, np.ones(4), e, np.zeros((3, 2), int), "static2"),
     InvalidParameterError, "objective"),
])
def test_bad_inputs(call, err, match):
    model = random_mdp(2, 2, 3, rng=0)
    with pytest.raises(err, match=match):
        call(model, visit_count_embedding(model))


def test_history_policy_and_sampling_validate_their_input():
    """act() truncated step=1.7 and state=True with int(); an action table of -1 was taken
    (it indexes the last action); sample_trajectories failed on a TrajectoryPlan and on a
    seed instead of a Generator."""
    from riskrl.preferences import visit_count_embedding

    model = random_mdp(2, 2, 3, rng=0)
    emb = visit_count_embedding(model)
    tree = build_history_tree(emb)
    plan = nested_trajectory_plan(model, np.ones(emb.dim), emb, 0.5)
    for bad in ({"step": 1.7}, {"step": True}, {"state": True}, {"state": 1.9}):
        args = {"state": 0, "step": 0, **bad}
        with pytest.raises((InvalidParameterError, InvalidParameterTypeError), match=r"HistoryPolicy.act"):
            plan.policy.act(args["state"], args["step"])
    with pytest.raises(InvalidParameterError, match=r"actions in \[0, 1\]"):
        HistoryPolicy.from_markov(tree, np.full((3, 2), -1))
    s1, a1 = sample_trajectories(model, plan, 5, 0)  # a plan and a seed
    s2, a2 = sample_trajectories(model, plan.policy, 5, np.random.default_rng(0))
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(a1, a2)
    with pytest.raises(InvalidParameterError, match=r"'n' parameter of sample_trajectories"):
        sample_trajectories(model, plan, -1, 0)
    with pytest.raises(InvalidParameterError, match=r"was built for \(S, A, H\) = \(2, 2, 3\)"):
        sample_trajectories(random_mdp(3, 2, 3, rng=0), plan, 2, 0)


# ------------------------------------------------------------- engine and tree internals
def test_maximize_budget_returns_the_smallest_maximiser():
    """F(b) = min(b, 10) on b = 0, 1, ..., 39 (more candidates than one batch of 16, so the
    branch and bound runs): the maximum 10 is attained at every b >= 10; the budget returned
    must be the least maximiser, b = 10 (the documented VaR_alpha convention)."""
    from riskrl.planning._traj_engine import maximize_budget

    value, budget, n_eval = maximize_budget(lambda b: np.minimum(b, 10.0), np.arange(40.0),
                                            0.5)
    assert value == 10.0
    assert budget == 10.0
    assert 16 <= n_eval <= 40


def test_var_of_atoms_reads_the_sorted_values():
    """Atoms 3, 1, 2 with mass 1/3 each: P(r <= 1) = 1/3 >= 0.1, so VaR_0.1 = 1 (not the
    first listed value 3); P(r <= 2) = 2/3 >= 0.5 > 1/3, so VaR_0.5 = 2."""
    from riskrl.planning._traj_engine import var_of_atoms

    assert var_of_atoms(np.array([3.0, 1.0, 2.0]), np.ones(3) / 3, 0.1) == 1.0
    assert var_of_atoms(np.array([3.0, 1.0, 2.0]), np.ones(3) / 3, 0.5) == 2.0


def test_expected_cost_l1_extremes_by_hand():
    """Costs (0, 1), p = (1/2, 1/2), L1 radius 1/2: the extremes move radius/2 = 1/4 of mass.
    sense=+1 (least cost): q = (3/4, 1/4), E = 1/4; sense=-1: q = (1/4, 3/4), E = 3/4."""
    from riskrl.planning._traj_tree import expected_cost

    c, p = np.array([0.0, 1.0]), np.array([0.5, 0.5])
    assert expected_cost(c, p, 0.5, sense=+1) == pytest.approx(0.25, abs=1e-15)
    assert expected_cost(c, p, 0.5, sense=-1) == pytest.approx(0.75, abs=1e-15)
    assert expected_cost(c, p, 0.5, sense=0) == pytest.approx(0.5, abs=1e-15)


def test_full_level_backup_cost_shift_favours_the_least_cost():
    """One node (n_h = 1), S = 2, A = 1, every (s, a) leads to the single child node whose
    costs are (0, 1) in next states 0 and 1; P = (1/2, 1/2), radius 1/2. With cost=True,
    sense=+1 is optimism, i.e. least expected cost: q = (3/4, 1/4) -> 1/4 in both states;
    sense=-1: q = (1/4, 3/4) -> 3/4. The value backup (cost=False) with sense=+1 moves mass
    to the larger value instead: mean (alpha = 1) 3/4."""
    from riskrl.planning._traj_tree import full_level_backup

    costs = np.array([[[0.0, 1.0]]])          # (m=1, n_{h+1}=1, S=2)
    child = np.zeros((1, 2, 1), dtype=np.intp)  # (n_h=1, S=2, A=1)
    P_h = np.full((2, 1, 2), 0.5)
    radius = np.full((2, 1), 0.5)
    opt = full_level_backup(costs, child, P_h, None, radius, +1, cost=True)
    pes = full_level_backup(costs, child, P_h, None, radius, -1, cost=True)
    assert opt.shape == (1, 1, 2, 1)
    np.testing.assert_allclose(opt.ravel(), [0.25, 0.25], atol=1e-15)
    np.testing.assert_allclose(pes.ravel(), [0.75, 0.75], atol=1e-15)
    val = full_level_backup(costs, child, P_h, 1.0, radius, +1)
    np.testing.assert_allclose(val.ravel(), [0.75, 0.75], atol=1e-15)


def test_policy_key_ignores_histories_after_impossible_start_states():
    """S = A = 2, H = 2, visit counts. Two tables that agree from start state 0 and differ
    only after start state 1 (step 0 in state 1: action 0 vs 1, and then different actions
    at the statistic of (1, 1)): from start 0 alone they reach the same histories with the
    same actions, so key([0]) must coincide (the agent de-duplicates its candidates by it);
    with every start state possible they differ."""
    emb = visit_count_embedding(random_mdp(2, 2, 2, rng=0))
    tree = build_history_tree(emb)
    cell = {(s, a): int(tree.lookup(1, np.eye(4, dtype=int)[s * 2 + a][None])[0])
            for s in range(2) for a in range(2)}
    assert sorted(cell.values()) == [0, 1, 2, 3]
    a0 = [np.zeros((1, 2), int), np.zeros((4, 2), int)]
    b0 = [np.zeros((1, 2), int), np.zeros((4, 2), int)]
    b0[0][0, 1] = 1                 # impossible start 1: action 1 -> statistic e_(1,1)
    b0[1][cell[(1, 1)], :] = 1      # reached only through that start
    pa, pb = HistoryPolicy(tree, a0), HistoryPolicy(tree, b0)
    # From start 0 only the statistic of (0, 0) is reachable at step 1.
    np.testing.assert_array_equal(pa.dag(np.array([0])).index[1], [cell[(0, 0)]])
    np.testing.assert_array_equal(pb.dag(np.array([0])).index[1], [cell[(0, 0)]])
    assert pa.key(np.array([0])) == pb.key(np.array([0]))
    assert pa.key() != pb.key()


def test_history_policy_refuses_action_equal_to_n_actions():
    """Actions are 0..A-1: a table holding A (= 2 here) is refused at construction (it
    would index past the tree's children later), A - 1 is accepted."""
    model = random_mdp(2, 2, 3, rng=0)
    tree = build_history_tree(visit_count_embedding(model))
    with pytest.raises(InvalidParameterError, match=r"actions in \[0, 1\]"):
        HistoryPolicy.from_markov(tree, np.full((3, 2), 2))
    pol = HistoryPolicy.from_markov(tree, np.full((3, 2), 1))
    assert pol.dag().actions[2].max() == 1


def test_uniform_policy_nested_cvar_by_brute_force_over_histories():
    """Nested CVaR of the uniformly random policy (alpha = 0.3 < 1), by recursion over the
    un-merged history tree: V_H = <w, phi(xi)>, V_h(xi) = CVaR over the joint atoms
    (a, s') with mass P_h(s'|s, a) / A of V_{h+1}(xi, a, s'), then CVaR over mu (_cvar:
    the greedy lower tail, independent of riskrl)."""
    model = random_mdp(3, 2, 3, rng=0)
    emb = visit_count_embedding(model)
    w = np.random.default_rng(5).normal(size=emb.dim)
    S, A, H, alpha = 3, 2, 3, 0.3

    def value(h, states, actions):
        if h == H:
            return w @ emb((np.array(states), np.array(actions)))
        s = states[-1]
        vals, probs = [], []
        for a in range(A):
            for s2 in range(S):
                vals.append(value(h + 1, [*states, s2], [*actions, a]))
                probs.append(model.P[h, s, a, s2] / A)
        return _cvar(vals, probs, alpha)

    mu = model.initial_distribution
    expect = _cvar([value(0, [s], []) for s in range(S)], mu, alpha)
    got = uniform_policy_value(model, w, emb, "nested", alpha)
    assert got == pytest.approx(expect, abs=1e-12)


def test_tree_lookup_of_a_statistic_beyond_the_last_key():
    """H = 1 visit counts on S = A = 2: level 1 holds the 4 unit vectors (keys 1, 2, 4, 8 in
    radix 2). (0, 0, 0, 2) encodes to 16, past every key: absent, -1 (not an IndexError);
    (0, 0, 0, 0) (key 0, before every key) is absent too; a present row gets its index."""
    tree = build_history_tree(visit_count_embedding(random_mdp(2, 2, 1, rng=0)))
    assert tree.keys is not None
    np.testing.assert_array_equal(tree.lookup(1, [[0, 0, 0, 2]]), [-1])
    np.testing.assert_array_equal(tree.lookup(1, [[0, 0, 0, 0]]), [-1])
    np.testing.assert_array_equal(tree.lookup(1, [[0, 0, 0, 1], [0, 0, 0, 2], [1, 0, 0, 0]]),
                                  [3, -1, 0])


@pytest.mark.parametrize("alpha", [1e-8, 1e-10, 1e-12])
def test_static_trajectory_plan_at_tiny_alpha(alpha):
    """Shortfall ties of TIE_TOL moved F = b - G / alpha by up to TIE_TOL / alpha: 0.4 instead
    of 1.0 (10.5 off) at alpha = 1e-12 on the rare-disaster model of test_static."""
    from riskrl.preferences import visit_count_embedding

    try:
        from .test_static import _rare_disaster, _rare_disaster_value
    except ImportError:  # tests/planning is not a package
        from test_static import _rare_disaster, _rare_disaster_value
    for ratio in (0.05, 0.9, 2.0):
        eps = ratio * alpha
        m = _rare_disaster(eps)
        plan = static_trajectory_plan(m, m.R.reshape(-1), visit_count_embedding(m, per_step=True),
                                      alpha)
        assert plan.value == pytest.approx(_rare_disaster_value(eps, alpha), abs=1e-6)
