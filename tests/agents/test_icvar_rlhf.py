"""ICVaR-RLHF-style baseline: Markov iterated-CVaR planning on a per-step reward model."""

from __future__ import annotations

import numpy as np
import pytest

from riskrl.agents import ICVaRRLHF
from riskrl.agents.checks import check_agent
from riskrl.envs.tabular import TabularModel, random_mdp
from riskrl.planning import nested_value_iteration
from riskrl.planning.trajectory import uniform_policy_value
from riskrl.preferences import (
    BradleyTerryTeacher,
    visit_count_embedding,
    visited_indicator_embedding,
)
from riskrl.risk import CVaR

TINY = random_mdp(2, 2, 3, rng=0)


def test_check_agent():
    emb = visited_indicator_embedding(TINY)
    w = np.array([0.2, 0.9, 0.5, 0.1])
    check_agent(lambda m, seed: ICVaRRLHF(m, objective="nested", alpha=0.3, embedding=emb,
                                          seed=seed), TINY, n_episodes=6,
                make_teacher=lambda agent: BradleyTerryTeacher(w, emb, rng=0))


def test_regret_counts_the_random_reference():
    emb = visited_indicator_embedding(TINY)
    w = np.array([0.2, 0.9, 0.5, 0.1])
    agent = ICVaRRLHF(TINY, objective="static", alpha=0.3, embedding=emb, seed=0)
    h = agent.learn(15, BradleyTerryTeacher(w, emb, rng=1))
    v_ref = uniform_policy_value(TINY, w, emb, "static", 0.3)
    np.testing.assert_allclose(h.extra["regret2"], h.extra["optimal_value"] - v_ref)
    np.testing.assert_allclose(h.extra["regret_policy"], 2 * h.extra["regret1"])
    np.testing.assert_allclose(h.regret, h.extra["regret1"] + h.extra["regret2"])


def test_reference_trajectories_take_uniform_actions():
    """regret2 comes from the uniform policy's exact value: the trajectories actually shown
    to the teacher as reference must be uniform too (chi-square over every action taken)."""
    from scipy import stats

    model = random_mdp(2, 3, 4, rng=1)
    emb = visit_count_embedding(model)
    agent = ICVaRRLHF(model, objective="nested", alpha=0.3, embedding=emb, seed=0)
    h = agent.learn(150, BradleyTerryTeacher(np.ones(emb.dim), emb, rng=0))
    counts = np.bincount(h.extra["actions2"].ravel(), minlength=3)
    assert counts.sum() == 600
    assert stats.chisquare(counts).pvalue > 1e-3


def test_plan_reward_is_estimate_plus_the_ellipsoid_bonus(monkeypatch):
    """The optimistic per-step reward: theta_hat + beta_r ||e_{sa}||_{V^-1}, with V = reg I +
    sum of the (step-embedding) preference differences' outer products, rebuilt here."""
    model = random_mdp(3, 2, 3, rng=4)
    emb = visit_count_embedding(model)
    agent = ICVaRRLHF(model, objective="nested", alpha=0.3, embedding=emb, seed=0)
    seen = []
    original = ICVaRRLHF._markov_plan

    def spy(self, P, reward, radius, sense):
        if sense == +1:  # (the replan's own data: Z so far, and the fit it just made)
            seen.append((np.array(reward), self.theta_.Z.copy(), self.theta_.w_hat.copy()))
        return original(self, P, reward, radius, sense)

    monkeypatch.setattr(ICVaRRLHF, "_markov_plan", spy)
    agent.learn(12, BradleyTerryTeacher(np.linspace(0, 1, emb.dim), emb, rng=0))
    conf = agent.theta_
    assert len(seen) >= 2 and seen[-1][1].shape[0] > 0
    for reward, Z, w_hat in seen:  # Z rows: per-step visit-count differences / temperature
        V = conf.reg * np.eye(Z.shape[1]) + Z.T @ Z
        bonus = conf.beta * np.sqrt(np.diag(np.linalg.inv(V)))
        np.testing.assert_allclose(reward, (w_hat + bonus).reshape(3, 2), rtol=1e-10)
        assert np.all(bonus <= conf.beta / np.sqrt(conf.reg) + 1e-12)


def test_policy_is_markov_iterated_cvar_of_the_reward_estimate():
    model = random_mdp(3, 2, 4, rng=2)
    emb = visit_count_embedding(model)
    teacher = BradleyTerryTeacher(np.random.default_rng(0).uniform(size=6), emb, rng=0)
    agent = ICVaRRLHF(model, objective="static", alpha=0.2, embedding=emb, seed=0)
    agent.learn(40, teacher)
    pi = agent.policy()
    for h in range(4):  # the same action after every history: a Markov policy
        assert np.all(pi.actions[h] == pi.actions[h][:1])
    estimate = TabularModel(np.array(agent.trans_.p_hat()),
                            np.broadcast_to(agent.theta_hat_.reshape(3, 2), (4, 3, 2)),
                            initial_state=0)
    _, _, greedy = nested_value_iteration(estimate, CVaR(0.2))
    np.testing.assert_array_equal(np.stack([a[0] for a in pi.actions]), greedy)


@pytest.mark.slow
def test_learns_an_additive_reward():
    model = random_mdp(2, 2, 3, rng=2, stationary=True)
    emb = visit_count_embedding(model)
    w = np.random.default_rng(7).uniform(size=emb.dim)
    agent = ICVaRRLHF(model, objective="nested", alpha=0.3, embedding=emb,
                      transition_scale=0.5, reward_scale=0.5, seed=0)
    h = agent.learn(400, BradleyTerryTeacher(w, emb, rng=0))
    own = h.extra["regret1"]
    assert own[:100].mean() > 0.02 and own[-100:].mean() < 0.3 * own[:100].mean()
