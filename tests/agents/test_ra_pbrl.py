"""RA-PbRL: contract, exact regret, brute-force pair choice on tiny models, learning."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from riskrl.agents import RAPbRL
from riskrl.agents.checks import check_agent
from riskrl.agents.ra_pbrl import brute_force_pair
from riskrl.envs.tabular import TabularModel, random_mdp
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError
from riskrl.planning import static_policy_distribution
from riskrl.planning._traj_brute import PathPolicies
from riskrl.planning.trajectory import nested_trajectory_plan, static_trajectory_plan
from riskrl.preferences import (
    BradleyTerryTeacher,
    visit_count_embedding,
    visited_indicator_embedding,
)

TINY = random_mdp(2, 2, 3, rng=0)


def _teacher(emb, seed=0, **kw):
    return BradleyTerryTeacher(np.random.default_rng(seed).uniform(size=emb.dim), emb,
                               rng=seed, **kw)


@pytest.mark.parametrize("objective", ["static", "nested"])
def test_check_agent(objective):
    emb = visited_indicator_embedding(TINY)
    w = np.arange(emb.dim) / emb.dim
    check_agent(lambda m, seed: RAPbRL(m, objective=objective, alpha=0.3, embedding=emb,
                                       seed=seed), TINY, n_episodes=6,
                make_teacher=lambda agent: BradleyTerryTeacher(w, emb, rng=0))


@pytest.mark.parametrize("objective", ["static", "nested"])
def test_regret_is_exact(objective):
    """regret1/regret2 of the last pair equal a brute-force evaluation of those policies."""
    emb = visited_indicator_embedding(TINY)
    teacher = _teacher(emb, 1)
    agent = RAPbRL(TINY, objective=objective, alpha=0.25, embedding=emb, seed=3)
    h = agent.learn(12, teacher)
    brute = PathPolicies(2, 2, 3, emb)
    values = brute.values(TINY.P, teacher.w_star[None], objective, 0.25)[:, 0]
    v_star = values.max()
    assert h.extra["optimal_value"] == pytest.approx(v_star)
    pi1, pi2 = agent.pair_
    r1 = v_star - values[brute.index_of(pi1)]
    r2 = v_star - values[brute.index_of(pi2)]
    assert h.extra["regret1"][-1] == pytest.approx(r1) and h.extra["regret2"][-1] == pytest.approx(r2)
    np.testing.assert_allclose(h.regret, h.extra["regret1"] + h.extra["regret2"])
    np.testing.assert_allclose(h.cumulative_regret, np.cumsum(h.regret))
    assert np.all(h.regret >= -1e-12) and len(h) == 12
    assert set(np.unique(h.extra["preference"])) <= {0, 1}
    assert h.extra["states1"].shape == (12, 4) and h.extra["actions2"].shape == (12, 3)


@pytest.mark.slow
@pytest.mark.parametrize("K", [50, 100])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("emb_name", ["counts", "indicator"])
@pytest.mark.parametrize("objective", ["static", "nested"])
def test_pair_reaches_95_percent_of_brute_force_gap(objective, emb_name, seed, K):
    """S = A = 2, H = 3, default search: after learning, the last plan's pair reaches >= 95%
    of the brute-force optimistic gap (every deterministic history policy, on the agent's
    probe points plus 8 x 8 independent points of the confidence sets), and the true optimum
    passes the elimination test."""
    make = visit_count_embedding if emb_name == "counts" else visited_indicator_embedding
    model = random_mdp(2, 2, 3, rng=seed)
    emb = make(model)
    teacher = _teacher(emb, seed)
    agent = RAPbRL(model, objective=objective, alpha=0.2, embedding=emb, seed=seed)
    agent.learn(K, teacher)
    out = brute_force_pair(agent, n_models=8, n_weights=8, rng=0)
    assert out["kept"].sum() >= 2 and out["gap_brute"] > 0
    assert out["gap_agent"] >= 0.95 * out["gap_brute"], (out["gap_agent"], out["gap_brute"])
    plan = (static_trajectory_plan if objective == "static" else nested_trajectory_plan)(
        model, teacher.w_star, emb, 0.2)
    assert agent.in_kept_set(plan.policy)


def test_brute_force_kept_set_is_subgame_perfect():
    """The brute force counts a policy as optimal at z only if it is optimal from every
    history: the exact planners' policies are, and the count does not collapse when z makes
    histories unreachable (deterministic kernels)."""
    emb = visit_count_embedding(TINY)
    brute = PathPolicies(2, 2, 3, emb)
    w = np.random.default_rng(3).normal(size=(4, emb.dim))
    P = np.array(TINY.P)
    P_det = np.eye(2)[np.argmax(P, axis=-1)]  # every transition deterministic
    for kernel in (P, P_det):
        model = TabularModel(kernel, np.zeros((3, 2, 2)), initial_state=0)
        for objective, plan in (("static", static_trajectory_plan),
                                ("nested", nested_trajectory_plan)):
            sgp = brute.subgame_optimal(kernel, w, objective, 0.3)
            values = brute.values(kernel, w, objective, 0.3)
            for k in range(len(w)):
                assert sgp[brute.index_of(plan(model, w[k], emb, 0.3).policy), k]
                assert np.all(values[sgp[:, k], k] >= values[:, k].max() - 1e-9)
            if objective == "nested" and kernel is P_det:  # root-optimal: many; sgp: one
                root = values >= values.max(axis=0) - 1e-9
                assert np.all(sgp.sum(0) == 1) and np.all(root.sum(0) > 1)


def test_true_optimum_is_never_eliminated():
    model = random_mdp(2, 2, 3, rng=4)
    emb = visit_count_embedding(model)
    teacher = _teacher(emb, 2, temperature=0.3)
    for objective in ("static", "nested"):
        plan = (static_trajectory_plan if objective == "static" else nested_trajectory_plan)(
            model, teacher.w_star, emb, 0.3)
        agent = RAPbRL(model, objective=objective, alpha=0.3, embedding=emb,
                       transition_scale=0.3, reward_scale=0.3, seed=0)
        for K in (10, 80):
            agent.learn(K, teacher)
            assert agent.in_kept_set(plan.policy)


@pytest.mark.slow
@pytest.mark.parametrize("objective", ["static", "nested"])
def test_regret_is_sublinear_on_a_small_instance(objective):
    model = random_mdp(2, 2, 3, rng=1, stationary=True)
    emb = visit_count_embedding(model)
    teacher = BradleyTerryTeacher(np.random.default_rng(6).uniform(size=emb.dim), emb, rng=5)
    agent = RAPbRL(model, objective=objective, alpha=0.3, embedding=emb,
                   transition_scale=0.5, reward_scale=0.5, seed=0)
    r = agent.learn(400, teacher).regret
    first, last = r[:100].mean(), r[-100:].mean()
    assert first > 0.05 and last < 0.4 * first
    cum = np.cumsum(r)
    k = np.arange(200, 400)
    slope = np.polyfit(np.log(k + 1), np.log(cum[k]), 1)[0]
    assert slope < 0.8


def test_policy_act_and_planning_interop():
    emb = visited_indicator_embedding(TINY)
    agent = RAPbRL(TINY, objective="nested", alpha=0.5, embedding=emb, seed=0)
    with pytest.raises(InvalidParameterError, match="not fitted"):
        agent.policy()
    agent.learn(10, _teacher(emb))
    pi = agent.policy()
    values, probs = static_policy_distribution(TINY, pi)  # a riskrl.planning consumer
    assert probs.sum() == pytest.approx(1.0)
    rng = np.random.default_rng(0)
    for _ in range(5):  # act() follows the history policy along an episode
        s, history = int(TINY.sample_initial(rng)), []
        for h in range(3):
            a = agent.act(s, h)
            assert a == pi(h, s, history)
            history.append((s, a))
            s = int(TINY.sample_next(h, s, a, rng))
    for bad_state, bad_step in [(TINY.n_states, 0), (-1, 0), (0.5, 0), (0, 3), (0, -1)]:
        with pytest.raises(InvalidParameterError, match="state|'step'"):
            agent.act(bad_state, bad_step)


def test_bad_inputs():
    emb = visit_count_embedding(TINY)
    good = _teacher(emb)
    for kwargs, match in [({"alpha": 0.0}, "alpha"), ({"alpha": 1.2}, "alpha"),
                          ({"delta": 0.0}, "delta"), ({"delta": 1.0}, "delta"),
                          ({"objective": "statik"}, "Did you mean 'static'"),
                          ({"replan_ratio": 1.0}, "replan_ratio"),
                          ({"stationary": "yes"}, "stationary")]:
        with pytest.raises(InvalidParameterError, match=match):
            RAPbRL(TINY, embedding=emb, **kwargs).learn(2, good)
    other = visit_count_embedding(random_mdp(3, 2, 3, rng=0))
    with pytest.raises(InvalidParameterError, match="embedding"):
        RAPbRL(TINY, embedding=other).learn(2, good)
    wrong_dim = BradleyTerryTeacher(np.ones(other.dim), other, rng=0)  # dim 6, agent's 4
    with pytest.raises(InvalidParameterError, match="dimension"):
        RAPbRL(TINY, embedding=emb).learn(2, wrong_dim)
    with pytest.raises(InvalidParameterTypeError, match="teacher"):
        RAPbRL(TINY, embedding=emb).learn(2, object())
    with pytest.raises(InvalidParameterTypeError, match="model"):
        RAPbRL("not a model", embedding=emb).learn(2, good)

    class Liar(BradleyTerryTeacher):
        def prefer(self, traj1, traj2):
            return 0.5

    with pytest.raises(InvalidParameterError, match="0 or 1"):
        RAPbRL(TINY, embedding=emb).learn(2, Liar(np.ones(4), emb, rng=0))


@pytest.mark.slow
def test_reproduction_writes_plot_parquet_and_table(tmp_path):
    import pandas as pd

    from riskrl.experiments.reproductions.ra_pbrl import reproduce_nested

    table = reproduce_nested(tmp_path, seeds=[0], progress=False, alphas=[0.2], n_episodes=12,
                             workers=1)
    assert (tmp_path / "regret_nested_alpha0.2.png").stat().st_size > 0
    long = pd.read_parquet(tmp_path / "results.parquet")
    assert len(long) == 3 * 12 and set(long["algo"]) == {"RA-PbRL", "PbOP", "ICVaR-RLHF"}
    assert {"final_regret", "slope_2nd_half", "linear_runs", "stuck_runs",
            "frac_models_optima_differ", "ra_pbrl_lowest"} <= set(table.columns)
    ra = long[long["algo"] == "RA-PbRL"]
    np.testing.assert_allclose(table.loc[table["algorithm"] == "RA-PbRL", "final_regret"],
                               ra["regret"].sum())


def test_reproduction_counts_linear_and_stuck_runs():
    """The table's per-run shapes, on hand-made regret curves (K = 100): a constant positive
    regret is linear and stuck; sqrt(k) - sqrt(k - 1) (cumulative sqrt(K), slope 1/2) neither;
    cumulative k^0.94 is not linear and k^0.96 is (exact slopes on both sides of 0.95); a run
    that ends at zero regret is not stuck, nor is a constant one that wobbles by 1e-6 or one
    whose regret keeps changing (two pairs alternating, which is linear); one that last
    differs from its final value at episode 69 is stuck, at episode 70 not (the tail is
    episodes 70-99), and neither is linear: halving the regret bends the second half's slope
    to about 0.73."""
    from riskrl.experiments.reproductions.ra_pbrl import _run_shapes, _slope

    k = np.arange(1, 101, dtype=np.float64)
    const = np.full(100, 0.7)
    sqrt_decay = np.sqrt(k) - np.sqrt(k - 1.0)
    power = {p: np.diff(np.concatenate([[0.0], k ** p])) for p in (0.94, 0.96)}
    to_zero = np.where(k <= 50, 1.0, 0.0)
    wobble = const + 1e-6 * (k % 2)
    alternating = np.where(k % 2 == 0, 1.0, 0.5)
    step_69, step_70 = (np.where(np.arange(100) < c, 2.0, 1.0) for c in (70, 71))
    assert _slope(np.cumsum(const)) == pytest.approx(1.0, abs=1e-12)
    assert _slope(np.cumsum(sqrt_decay)) == pytest.approx(0.5, abs=1e-12)
    assert _slope(np.cumsum(step_69)) == pytest.approx(0.73, abs=0.01)
    assert _run_shapes(np.stack([const])) == (1, 1)
    assert _run_shapes(np.stack([sqrt_decay])) == (0, 0)
    assert _run_shapes(np.stack([power[0.94]])) == (0, 0)
    assert _run_shapes(np.stack([power[0.96]])) == (1, 0)
    assert _run_shapes(np.stack([to_zero]))[1] == 0
    assert _run_shapes(np.stack([wobble])) == (1, 0)
    assert _run_shapes(np.stack([alternating])) == (1, 0)
    assert _run_shapes(np.stack([step_69])) == (0, 1)
    assert _run_shapes(np.stack([step_70])) == (0, 0)
    assert _run_shapes(np.stack([const, sqrt_decay, to_zero, alternating, step_69])) == (2, 2)
    # too short for a second-half slope (K = 1, 2): NaN, never linear, and no fit warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.isnan(_slope(np.ones(1))) and np.isnan(_slope(np.ones(2)))
        assert _run_shapes(np.ones((2, 2))) == (0, 2)
        assert _slope(np.cumsum(np.ones(3))) == pytest.approx(1.0, abs=1e-12)


def test_act_follows_the_history_in_order():
    """act() tracks the episode's history: a skipped step raises (it used to answer from an
    arbitrary history); asking again at the same step and state gives the same action."""
    emb = visit_count_embedding(TINY)
    agent = RAPbRL(TINY, alpha=0.3, embedding=emb, seed=0)
    agent.learn(6, _teacher(emb, 1))
    policy = agent.policy()
    with pytest.raises(InvalidParameterError, match=r"steps 0, 1, 2, \.\.\. in order.*Got step 2"):
        RAPbRL.load(_saved(agent), TINY).act(1, 2)
    a0 = agent.act(0, 0)
    assert agent.act(0, 0) == a0
    a1 = agent.act(1, 1)
    assert agent.act(1, 1) == a1
    assert a1 == int(policy.actions[1][int(policy.tree.child[0][0, 0, a0]), 1])
    with pytest.raises(InvalidParameterError, match=r"Got step 1 after step 1"):
        agent.act(0, 1)  # the same step, another state: not the next step
    agent.act(0, 0)  # a new episode
    with pytest.raises(InvalidParameterError, match=r"Got step 2 after step 0"):
        agent.act(1, 2)


def _saved(agent):
    import tempfile

    path = tempfile.mkdtemp()
    agent.save(path)
    return path


def test_inspection_before_learning_raises_clearly():
    agent = RAPbRL(TINY, seed=0)
    for call in (agent.replan, lambda: agent.pair_gap(None, None),
                 lambda: agent.in_kept_set(None), agent.probe_points):
        with pytest.raises(InvalidParameterError, match=r"no training state: \w+\(\) needs"):
            call()


def test_numpy_bool_stationary_saves(tmp_path):
    emb = visit_count_embedding(TINY)
    agent = RAPbRL(TINY, alpha=0.3, embedding=emb, stationary=np.False_, seed=0)
    agent.learn(3, _teacher(emb, 1))
    agent.save(tmp_path / "a")
    assert RAPbRL.load(tmp_path / "a", TINY).get_params()["stationary"] is False


def test_second_oracle_bonus_is_measured_from_the_centre():
    """Optimistic leaf rewards <w, phi> + beta ||phi - c||_{V^-1} by hand: w = (1, -1),
    V^-1 = diag(1, 4), beta = 1/2, phi in {(1, 0), (0, 1)}.
    c = None (0): norms 1 and 2 -> (1 + 1/2, -1 + 1) = (1.5, 0).
    c = (1, 0) (the first policy's envelope features): phi - c = (0, 0) and (-1, 1), norms 0
    and sqrt(1 + 4) -> (1, -1 + sqrt(5) / 2)."""
    from riskrl.agents._pbrl_pair_search import PairSearch

    conf = {"w": np.array([1.0, -1.0]), "Vi": np.diag([1.0, 4.0]), "beta": 0.5}
    feats = np.eye(2)
    np.testing.assert_allclose(PairSearch._bonus_values(conf, feats, None), [1.5, 0.0],
                               atol=1e-15)
    np.testing.assert_allclose(RAPbRL._bonus_values(conf, feats, np.array([1.0, 0.0])),
                               [1.0, -1.0 + np.sqrt(5.0) / 2], atol=1e-15)


def test_a_teacher_with_another_embedding_is_refused():
    """The returns and the regret are <w*, phi> with the agent's phi: a teacher whose reward
    uses another phi of the same dimension was accepted and measured wrongly (returns 2.56
    against the teacher's own 1.28 in the audit's case)."""
    model = random_mdp(3, 2, 4, rng=0)
    teacher = BradleyTerryTeacher(np.ones(6), visited_indicator_embedding(model), rng=0)
    agent = RAPbRL(model, embedding=visit_count_embedding(model))
    with pytest.raises(InvalidParameterError, match="teacher's embedding .* differs from the "
                                                    "embedding of RAPbRL"):
        agent.learn(3, teacher)
    same = BradleyTerryTeacher(np.ones(6), visit_count_embedding(model), rng=0)
    np.testing.assert_array_equal(agent.learn(3, same).returns, [4.0, 4.0, 4.0])


def test_load_on_a_model_of_other_sizes_is_refused(tmp_path):
    """The default embedding follows the model given to load, so the saved arrays did not fit
    and numpy's reshape failed; the message says which sizes."""
    model = random_mdp(3, 2, 4, rng=0)
    agent = RAPbRL(model)
    agent.learn(3, BradleyTerryTeacher(np.ones(6), visit_count_embedding(model), rng=0))
    path = agent.save(tmp_path / "a")
    with pytest.raises(InvalidParameterError, match=r"does not fit this model \(S, A, H\) = "
                                                    r"\(4, 2, 4\)"):
        RAPbRL.load(path, random_mdp(4, 2, 4, rng=0))
    assert RAPbRL.load(path, model).policy() is not None
