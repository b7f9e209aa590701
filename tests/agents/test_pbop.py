"""PbOP: RA-PbRL's loop with the mean; regret under the chosen risk objective."""

from __future__ import annotations

import numpy as np
import pytest

from riskrl.agents import PbOP, RAPbRL
from riskrl.agents.checks import check_agent
from riskrl.envs.tabular import TabularModel, random_mdp
from riskrl.planning._traj_brute import PathPolicies
from riskrl.planning.trajectory import nested_trajectory_plan, nested_trajectory_value
from riskrl.preferences import (
    BradleyTerryTeacher,
    capped_visit_embedding,
    visit_count_embedding,
)

TINY = random_mdp(2, 2, 3, rng=0)


def test_check_agent():
    emb = visit_count_embedding(TINY)
    w = np.array([0.2, 0.9, 0.5, 0.1])
    check_agent(lambda m, seed: PbOP(m, objective="static", alpha=0.3, embedding=emb,
                                     seed=seed), TINY, n_episodes=6,
                make_teacher=lambda agent: BradleyTerryTeacher(w, emb, rng=0))


def test_best_guess_is_the_mean_optimum_of_the_estimates():
    emb = visit_count_embedding(TINY)
    teacher = BradleyTerryTeacher(np.array([0.2, 0.9, 0.5, 0.1]), emb, rng=1)
    agent = PbOP(TINY, objective="static", alpha=0.1, embedding=emb, seed=0)
    agent.learn(30, teacher)
    P_hat = np.array(agent.trans_.p_hat())
    estimate = TabularModel(P_hat, np.zeros((3, 2, 2)), initial_state=0)
    best = nested_trajectory_plan(estimate, agent.w_hat_, emb, 1.0).value
    assert nested_trajectory_value(estimate, agent.w_hat_, emb, agent.policy(), 1.0) == \
        pytest.approx(best)


def test_regret_measured_under_the_chosen_objective():
    emb = visit_count_embedding(TINY)
    teacher = BradleyTerryTeacher(np.array([0.2, 0.9, 0.5, 0.1]), emb, rng=1)
    agent = PbOP(TINY, objective="static", alpha=0.2, embedding=emb, seed=0)
    h = agent.learn(10, teacher)
    brute = PathPolicies(2, 2, 3, emb)
    values = brute.values(TINY.P, teacher.w_star[None], "static", 0.2)[:, 0]
    assert h.extra["optimal_value"] == pytest.approx(values.max())
    assert h.extra["regret1"][-1] == pytest.approx(
        values.max() - values[brute.index_of(agent.pair_[0])])


def _safe_or_gamble():
    """Start, then a safe middle state (reward 0.5) or a coin between 0 and 1.1 (mean 0.55)."""
    S, A, H = 4, 2, 2
    P = np.zeros((H, S, A, S))
    P[0, 0, 0, 1] = 1.0
    P[0, 0, 1, 2] = P[0, 0, 1, 3] = 0.5
    P[:, 1:, :, :] = np.eye(S)[1:, None, :]
    P[1, 0, :, 0] = 1.0
    model = TabularModel(P, np.zeros((S, A)), initial_state=0)
    return model, capped_visit_embedding(model, cap=1, over="state"), np.array([0, .5, 0, 1.1])


@pytest.mark.slow
def test_mean_and_cvar_learners_part_ways():
    """PbOP keeps running the higher-mean gamble (in at least one of its two policies in every
    late episode: the mean cannot rule it out), RA-PbRL (CVaR_0.25) settles on the safe road,
    whose CVaR is higher: PbOP's regret under CVaR keeps growing, RA-PbRL's stops."""
    model, emb, w = _safe_or_gamble()
    out = {}
    for cls in (PbOP, RAPbRL):
        teacher = BradleyTerryTeacher(w, emb, temperature=0.2, rng=0)
        agent = cls(model, objective="static", alpha=0.25, embedding=emb,
                    transition_scale=0.3, reward_scale=0.3, seed=0)
        h = agent.learn(200, teacher)
        first = np.stack([h.extra["actions1"][-50:, 0], h.extra["actions2"][-50:, 0]])
        out[cls.__name__] = (first, h.regret[-50:].mean(), agent.policy()(0, 0))
    (pbop_first, pbop_regret, _), (ra_first, ra_regret, ra_guess) = out["PbOP"], out["RAPbRL"]
    assert np.all(pbop_first.max(axis=0) == 1) and pbop_regret >= 0.45
    assert np.all(ra_first == 0) and ra_regret < 0.1 and ra_guess == 0
