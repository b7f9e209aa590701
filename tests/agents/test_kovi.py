"""KOVI: equals a direct implementation (targets from the observed next state), needs no
weak simulator, passes the agent checks."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from riskrl.agents import KOVI, RAUCB
from riskrl.agents.checks import check_agent
from riskrl.errors import InvalidParameterError
from riskrl.risk import Expectation

try:
    from ._reference import DirectRAUCB
    from ._synthetic import SyntheticMDP
except ImportError:  # tests/agents is not a package
    from _reference import DirectRAUCB
    from _synthetic import SyntheticMDP

PROBES = np.random.default_rng(7).random((30, 2))


class _Plain(SyntheticMDP):
    """The synthetic MDP without its weak simulator."""

    sample_transitions = None


@pytest.mark.parametrize("kernel", ["rbf", "matern"])
def test_kovi_equals_direct_reference(kernel):
    kw = dict(beta=0.6, length_scale=0.25, kernel=kernel, seed=9)
    agent = KOVI(SyntheticMDP(horizon=5), **kw)
    hist = agent.learn(18)
    ref = DirectRAUCB(SyntheticMDP(horizon=5), Expectation(), observed=True, **kw)
    ref.learn(18)
    np.testing.assert_array_equal(hist.returns, np.array(ref.returns))
    for t, acts in enumerate(ref.actions):
        np.testing.assert_array_equal(hist.extra["actions"][t, : len(acts)], acts)
    for h in range(5):
        q_ref = ref.q(h, PROBES)
        assert np.max(np.abs(agent.q_values(PROBES, h) - q_ref) / np.maximum(1, abs(q_ref))) < 1e-8


def test_kovi_needs_no_weak_simulator():
    agent = KOVI(_Plain(horizon=4), length_scale=0.3)
    hist = agent.learn(5)
    assert len(hist) == 5


def test_kovi_needs_horizon_and_bounds():
    env = gymnasium.make("CartPole-v1")
    with pytest.raises(InvalidParameterError, match="'horizon'"):
        KOVI(env).learn(1)


def test_kovi_check_agent():
    check_agent(lambda env, seed: KOVI(env, length_scale=0.3, seed=seed), SyntheticMDP(horizon=4))


@pytest.mark.parametrize("lam", [1e-12, 1e-15, 1e-17])
def test_a_lam_too_small_for_repeated_states_is_refused(lam):
    """One state visited 50 times: with lam = 1e-15 Q came out NaN (the answer is 0.3), with
    1e-17 a ZeroDivisionError, with 1e-12 Q off by up to 1e-2 on random_mdp, silently."""
    import warnings

    from riskrl.envs.tabular import TabularModel

    model = TabularModel(np.ones((1, 1, 1)), np.full((1, 1), 0.3), horizon=1)
    env = gymnasium.make("riskrl/TabularMDP-v0", model=model)
    with pytest.raises(InvalidParameterError, match=r"'lam' parameter of KOVI is too small "
                                                    rf"for this data: lam = {lam!r}, and at "
                                                    r"center 2 .* Use lam >= 1e-8 \* k\(z, z\)"):
        KOVI(env, kernel="onehot", lam=lam, beta=0.0).learn(50)
    agent = KOVI(env, kernel="onehot", lam=1e-8, beta=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # (nor a saturation warning: the range has width 0)
        agent.learn(50)
    assert agent.q_values([0], 0)[0, 0] == pytest.approx(0.3, abs=1e-12)


def test_a_kernel_that_dwarfs_the_default_lam_says_so():
    """A kernel of scale 1e10 leaves the default lam ~ 1 at 1e-10 of k(z, z): the message must
    not tell a user on the default to use the default."""
    from riskrl.envs.tabular import TabularModel

    model = TabularModel(np.ones((1, 1, 2, 1)), np.full((1, 1, 2), 0.3), horizon=1)
    env = gymnasium.make("riskrl/TabularMDP-v0", model=model)
    with pytest.raises(InvalidParameterError, match=r"RAUCB: the kernel's scale dwarfs the ridge "
                                                    r"lam = 1.02 \(the default 1 \+ 1/T\).*"
                                                    r"k\(z, z\) = 1e\+10"):
        RAUCB(env, kernel="onehot", action_kernel=1e10 * np.ones((2, 2)), beta=0.0,
              n_samples=1).learn(50)


def test_kovi_regret_is_the_exact_nested_regret_of_each_episode():
    """KOVI's history regret was never checked (zero or halved regrets passed): it is
    V*(s0) - V^pi_k(s0) of the risk-neutral objective (KOVI's own) for each episode's greedy
    policy, re-derived here with the planner."""
    from riskrl.envs.tabular import random_mdp
    from riskrl.planning import nested_policy_value, nested_value_iteration
    from riskrl.risk import Expectation

    model = random_mdp(3, 2, 3, 0)
    agent = KOVI(gymnasium.make("riskrl/TabularMDP-v0", model=model), kernel="onehot",
                 beta=0.5, seed=0)
    hist = agent.learn(60)
    _, V_star, _ = nested_value_iteration(model, Expectation())
    want = [V_star[0, 0] - nested_policy_value(model, Expectation(), pi)[0, 0]
            for pi in hist.extra["policy"]]
    np.testing.assert_allclose(hist.regret, want, rtol=0, atol=1e-12)
    assert hist.regret.max() > 0.01 and hist.regret.min() >= -1e-12
