"""RA-UCB: exactness against a direct implementation of Eqs. (7)-(9), tabular learning,
reduction to KOVI, the Nyström solver, the cache-free path and bad input."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import riskrl  # noqa: F401  (registers the environments)
from riskrl.agents import KOVI, RAUCB
from riskrl.agents.checks import check_agent
from riskrl.envs.tabular import random_mdp
from riskrl.errors import InvalidParameterError, NoWeakSimulatorError
from riskrl.planning import nested_policy_value, nested_value_iteration
from riskrl.risk import CVaR, EVaR, Expectation, MeanSemideviation, VaR, WangTransform

try:
    from ._reference import DirectRAUCB
    from ._synthetic import ReplayEnv, SyntheticMDP
except ImportError:  # tests/agents is not a package
    from _reference import DirectRAUCB
    from _synthetic import ReplayEnv, SyntheticMDP

PROBES = np.random.default_rng(123).random((40, 2))


class RandomStart(SyntheticMDP):
    """SyntheticMDP started uniformly in [0.2, 0.8]^2 (no repeated states)."""

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._x = self.np_random.uniform(0.2, 0.8, 2)
        return self._x.copy(), {}


def _compare(agent, hist, ref, H, probes=PROBES, rtol=1e-8):
    ref_actions = np.full_like(hist.extra["actions"], -1)
    for t, acts in enumerate(ref.actions):
        ref_actions[t, : len(acts)] = acts
    np.testing.assert_array_equal(hist.extra["actions"], ref_actions)
    np.testing.assert_array_equal(hist.returns, np.array(ref.returns))
    for h in range(H):
        q_fast = agent.q_values(probes, h)
        q_ref = ref.q(h, np.asarray(probes, dtype=float).reshape(len(probes), -1))
        scale = np.maximum(1.0, np.abs(q_ref))
        assert np.max(np.abs(q_fast - q_ref) / scale) < rtol, h


# ---------------------------------------------------------------------------------- exactness
@pytest.mark.parametrize(
    "resample, kernel, nu, risk",
    [
        ("once", "rbf", 2.5, CVaR(0.2)),
        ("every_episode", "rbf", 2.5, CVaR(0.2)),
        ("once", "matern", 1.5, EVaR(0.3)),
        ("once", "matern", 2.5, WangTransform(0.75)),
        ("every_episode", "matern", 0.5, MeanSemideviation(0.5)),
    ],
)
def test_exact_equals_direct_reference(resample, kernel, nu, risk):
    """Same samples, same actions in every episode, Q within 1e-8 relative (the reference
    refits sklearn's KernelRidge on the full Gram matrix at every step)."""
    kw = dict(n_samples=6, beta=0.7, length_scale=0.25, kernel=kernel, nu=nu,
              resample=resample, seed=5)
    agent = RAUCB(SyntheticMDP(horizon=4), risk=risk, **kw)
    hist = agent.learn(14)
    ref = DirectRAUCB(SyntheticMDP(horizon=4), risk, **kw)
    ref.learn(14)
    _compare(agent, hist, ref, 4)
    # The run exercised terminations (hole) and clipping: both code paths are covered.
    assert any(not layer.live[: layer.n].all() for layer in agent._layers)


def test_exact_equals_reference_with_action_kernel():
    """A dense PSD action kernel (one Gram block shared by all actions)."""
    KA = np.array([[1.0, 0.5, 0.2, 0.0], [0.5, 1.0, 0.5, 0.2],
                   [0.2, 0.5, 1.0, 0.5], [0.0, 0.2, 0.5, 1.0]])
    kw = dict(n_samples=5, beta=0.7, length_scale=0.3, action_kernel=KA, seed=2)
    agent = RAUCB(SyntheticMDP(horizon=3), risk=CVaR(0.3), **kw)
    hist = agent.learn(12)
    ref = DirectRAUCB(SyntheticMDP(horizon=3), CVaR(0.3), **kw)
    ref.learn(12)
    _compare(agent, hist, ref, 3)


def test_cache_free_path_equals_cached():
    """max_cache_gb=0 recomputes the kernel rows every episode: same actions and Q."""
    kw = dict(risk=CVaR(0.2), n_samples=6, beta=0.7, length_scale=0.25, seed=1)
    cached = RAUCB(SyntheticMDP(horizon=4), **kw)
    h1 = cached.learn(15)
    streamed = RAUCB(SyntheticMDP(horizon=4), max_cache_gb=0.0, **kw)
    h2 = streamed.learn(15)
    assert cached._cached and not streamed._cached
    np.testing.assert_array_equal(h1.extra["actions"], h2.extra["actions"])
    for h in range(4):
        np.testing.assert_allclose(cached.q_values(PROBES, h), streamed.q_values(PROBES, h),
                                   rtol=1e-12, atol=1e-12)


def test_cache_dropped_mid_run_equals_cached():
    """A budget that holds the first allocation but not its growth: the caches are dropped
    mid-run and the kernel rows recomputed; the numbers do not change."""
    kw = dict(risk=CVaR(0.2), n_samples=40, beta=0.7, length_scale=0.25, seed=1)
    cached = RAUCB(SyntheticMDP(horizon=3), **kw)
    h1 = cached.learn(40)
    budget = RAUCB(SyntheticMDP(horizon=3), max_cache_gb=0.0008, **kw)
    h2 = budget.learn(40)
    assert cached._cached and not budget._cached and budget.cache_bytes_ > 0
    np.testing.assert_array_equal(h1.extra["actions"], h2.extra["actions"])
    for h in range(3):
        np.testing.assert_allclose(cached.q_values(PROBES, h), budget.q_values(PROBES, h),
                                   rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("resample, n_jobs", [("once", 2), ("once", 3), ("every_episode", 2)])
def test_threads_give_the_same_numbers(resample, n_jobs, monkeypatch):
    """n_jobs splits the streamed products (one column range per thread) and the fresh
    tiles: the same actions, Q values equal to 1e-12 (the two-row products can round
    differently at a range's seam) and bit for bit between two runs with the same n_jobs."""
    from riskrl.agents import _kernel_cache

    monkeypatch.setattr(_kernel_cache, "SPLIT_MIN_STATES", 64)  # split even tiny caches
    kw = dict(risk=CVaR(0.2), n_samples=40, beta=0.7, length_scale=0.25, seed=3,
              resample=resample)
    one = RAUCB(SyntheticMDP(horizon=4), **kw)
    h1 = one.learn(60)
    two = RAUCB(SyntheticMDP(horizon=4), n_jobs=n_jobs, **kw)
    h2 = two.learn(60)
    assert max(lay.R for lay in two._layers) > 2048  # more than one tile per block
    np.testing.assert_array_equal(h1.extra["actions"], h2.extra["actions"])
    again = RAUCB(SyntheticMDP(horizon=4), n_jobs=n_jobs, **kw)
    again.learn(60)
    for h in range(4):
        np.testing.assert_allclose(one.q_values(PROBES, h), two.q_values(PROBES, h),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(again.q_values(PROBES, h), two.q_values(PROBES, h))


def test_compiled_cache_pass_equals_the_blas_path(monkeypatch):
    """The compiled loops of the cache pass (the products and the fused per-action pass of
    the delta kernel) against OpenBLAS's products and the numpy passes, on every block: the
    same actions and Q to 1e-12; with the compiled loops, the same numbers bit for bit
    whatever the number of threads."""
    from riskrl.agents import _kernel_cache, _row_products

    monkeypatch.setattr(_kernel_cache, "SPLIT_MIN_STATES", 64)  # split even tiny caches
    kw = dict(risk=CVaR(0.2), n_samples=30, beta=0.7, length_scale=0.25, seed=5)
    runs = {}
    for compiled, n_jobs in [(False, None), (True, None), (True, 2)]:
        monkeypatch.setattr(_row_products, "COMPILED_MIN_ENTRIES", 0 if compiled else 1 << 62)
        agent = RAUCB(SyntheticMDP(horizon=4), n_jobs=n_jobs, **kw)
        runs[compiled, n_jobs] = (agent, agent.learn(50))
    (blas, hb), (comp, hc), (comp2, hc2) = runs.values()
    np.testing.assert_array_equal(hb.extra["actions"], hc.extra["actions"])
    np.testing.assert_array_equal(hc.extra["actions"], hc2.extra["actions"])
    for h in range(4):
        np.testing.assert_allclose(comp.q_values(PROBES, h), blas.q_values(PROBES, h),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(comp2.q_values(PROBES, h), comp.q_values(PROBES, h))
    # (the compiled run did take the other path: its rounding differs somewhere)
    assert any(not np.array_equal(comp.q_values(PROBES, h), blas.q_values(PROBES, h))
               for h in range(4))


def test_short_runs_do_not_import_numba():
    """Below COMPILED_MIN_ENTRIES per block the solver keeps OpenBLAS: no numba start-up."""
    import subprocess
    import sys
    from pathlib import Path

    here = str(Path(__file__).parent)
    code = (f"import sys; sys.path.insert(0, {here!r}); from _synthetic import SyntheticMDP; "
            "from riskrl.agents import RAUCB; "
            "RAUCB(SyntheticMDP(horizon=3), n_samples=20, seed=0).learn(30); "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False"]


@pytest.mark.parametrize("action_kernel, n_jobs", [("delta", None), ("delta", 2), ("dense", None)])
def test_last_step_mu_is_tracked_exactly(action_kernel, n_jobs, monkeypatch):
    """The last step's targets never change (resample="once"), so its mu at the kept next
    states of step H - 2 is tracked by the rank-one updates of the new centers (only the
    new center's group is read): it equals the product of the final coefficients with fresh
    kernel rows, and the cache products read fewer bytes than the whole caches."""
    from riskrl.agents import _kernel_cache

    monkeypatch.setattr(_kernel_cache, "SPLIT_MIN_STATES", 64)  # split even tiny caches
    KA = np.array([[1.0, 0.5, 0.2, 0.0], [0.5, 1.0, 0.5, 0.2],
                   [0.2, 0.5, 1.0, 0.5], [0.0, 0.2, 0.5, 1.0]])
    kw = dict(risk=CVaR(0.2), n_samples=30, beta=0.7, length_scale=0.25, seed=4,
              action_kernel=KA if action_kernel == "dense" else "delta", n_jobs=n_jobs)
    agent = RAUCB(SyntheticMDP(horizon=3, start=(0.75, 0.3)), **kw)  # near the goal
    full = []  # bytes of both caches at each episode's backward pass

    def count(ag, t):
        L = ag._layers
        full.append(8 * (L[0].R * L[1].n + L[1].R * L[2].n))

    agent.learn(70, callback=count)
    layer, last = agent._layers[1], agent._layers[2]
    R = layer.R
    Kx = agent._kernel(layer.rows[:R], last.Xc[: last.n])
    mu = (Kx @ last.W_mu).T
    assert (np.abs(mu).max(axis=1) > 0.02).all()  # every action has real values
    np.testing.assert_allclose(layer.mu_fixed[:, :R], mu, rtol=1e-11, atol=1e-13)
    if action_kernel == "delta":  # the other groups of the last step are not read
        assert 0.4 * sum(full) < agent.cache_bytes_read_ < 0.8 * sum(full)


@pytest.mark.parametrize("action_kernel, n_jobs", [("delta", None), ("delta", 2), ("dense", None)])
def test_kept_bonus_and_variances_match_fresh_ones(action_kernel, n_jobs, monkeypatch):
    """The cached path keeps beta sqrt(s2 / lam) per kept next state and recomputes it only
    where s2 changed (new columns, actions whose variances were updated): after training it
    is bit for bit the bonus of the tracked variances, and those equal fresh posterior
    variances at the kept next states."""
    from riskrl.agents import _kernel_cache

    monkeypatch.setattr(_kernel_cache, "SPLIT_MIN_STATES", 64)  # split even tiny caches
    KA = np.array([[1.0, 0.5, 0.2, 0.0], [0.5, 1.0, 0.5, 0.2],
                   [0.2, 0.5, 1.0, 0.5], [0.0, 0.2, 0.5, 1.0]])
    env = SyntheticMDP(horizon=4)
    agent = RAUCB(env, risk=CVaR(0.2), n_samples=20, beta=0.8, length_scale=0.25, seed=2,
                  action_kernel=KA if action_kernel == "dense" else "delta", n_jobs=n_jobs)
    agent.learn(60)
    for h in range(3):
        layer, nxt = agent._layers[h], agent._layers[h + 1]
        R = layer.R
        s2 = layer.s2[:, :R]
        np.testing.assert_array_equal(layer.bonus[:, :R], agent._bonus(s2.copy()))
        Kx = agent._kernel(layer.rows[:R], nxt.Xc[: nxt.n])
        fresh = agent._fresh_s2(nxt, agent._group_blocks(nxt, Kx))
        assert fresh.min() < 0.5 and fresh.max() > 0.5  # visited and unvisited regions
        np.testing.assert_allclose(s2, fresh, rtol=1e-9, atol=1e-11)

def test_trained_agent_can_be_deep_copied():
    import copy

    agent = RAUCB(SyntheticMDP(horizon=3), n_samples=5, length_scale=0.3, n_jobs=2)
    agent.learn(5)
    twin = copy.deepcopy(agent)
    np.testing.assert_array_equal(twin.q_values(PROBES, 0), agent.q_values(PROBES, 0))


def test_q_is_clipped_to_the_return_range():
    agent = RAUCB(SyntheticMDP(horizon=4), beta=50.0, n_samples=4, length_scale=0.3)
    agent.learn(5)
    for h in range(4):
        q = agent.q_values(PROBES, h)
        assert q.min() >= 0.0 and q.max() <= 4 - h + 1e-12
        assert np.isclose(q.max(), 4 - h)  # beta = 50: the bonus hits the cap


@pytest.mark.parametrize("can_terminate", [False, True])
def test_clip_range_is_the_return_range(can_terminate):
    """Without early termination (TabularMDP declares can_terminate = False) the return of
    the H - h remaining steps lies in (H - h) [r_min, r_max], SPEC §5's clip. When episodes
    may end after any step (navigation: goal or cliff), it lies in [min(r_min, (H - h) r_min),
    max(r_max, (H - h) r_max)]: with rewards in [0.5, 1] the lower end is one step's 0.5, not
    (H - h) * 0.5; with rewards in [-1, -0.5], the upper end is -0.5."""
    for low, high in ((0.5, 1.0), (-1.0, -0.5)):
        model = random_mdp(3, 2, 4, 0, reward_low=low, reward_high=high)
        env = gymnasium.make("riskrl/TabularMDP-v0", model=model)
        assert env.unwrapped.can_terminate is False
        env.unwrapped.can_terminate = can_terminate
        agent = RAUCB(env, kernel="onehot", n_samples=2, beta=0.0)
        agent.learn(2)
        r_min, r_max = model.reward_bounds
        rest = 4 - np.arange(5.0)
        lower, upper = rest * r_min, rest * r_max
        if can_terminate:
            lower, upper = np.minimum(r_min, lower), np.maximum(r_max, upper)
        lower[4] = upper[4] = 0.0
        np.testing.assert_allclose(agent.clip_, np.stack([lower, upper]))
        if can_terminate and low > 0:
            np.testing.assert_allclose(agent.clip_[0, :4], r_min)
        if can_terminate and high < 0:
            np.testing.assert_allclose(agent.clip_[1, :4], r_max)


def test_positive_rewards_without_termination_equal_the_reference():
    """Rewards in [0.2, 1] on a tabular model: the lower clip (H - h) r_min binds for
    unvisited actions (beta small); RA-UCB and the direct method agree on it."""
    model = random_mdp(3, 2, 3, 0, reward_low=0.2, reward_high=1.0)
    kw = dict(kernel="onehot", n_samples=3, beta=0.05, seed=2)
    agent = RAUCB(gymnasium.make("riskrl/TabularMDP-v0", model=model), risk=CVaR(0.3), **kw)
    hist = agent.learn(8)
    ref = DirectRAUCB(gymnasium.make("riskrl/TabularMDP-v0", model=model), CVaR(0.3), **kw)
    ref.learn(8)
    _compare(agent, hist, ref, 3, probes=np.arange(3))
    assert np.isclose(agent.q_values(np.arange(3), 0).min(), 3 * model.reward_bounds[0])


def test_an_env_that_declares_no_termination_and_terminates_is_refused():
    env = SyntheticMDP(horizon=4)  # its hole ends episodes
    env.can_terminate = False
    with pytest.raises(InvalidParameterError, match="declares can_terminate=False"):
        RAUCB(env, n_samples=5, length_scale=0.3).learn(30)
    with pytest.raises(InvalidParameterError, match="declares can_terminate=False"):
        KOVI(env, length_scale=0.3, beta=0.0).learn(200)


# --------------------------------------------------------------------------- KOVI, Nyström
def test_expectation_with_one_observed_sample_is_kovi():
    """With Expectation and m = 1 sample that is the observed next state (a replaying weak
    simulator), RA-UCB is KOVI, on a stochastic env."""
    kw = dict(beta=0.7, length_scale=0.25, seed=4)
    ra = RAUCB(ReplayEnv(SyntheticMDP(horizon=4)), risk=Expectation(), n_samples=1, **kw)
    h_ra = ra.learn(15)
    kovi = KOVI(SyntheticMDP(horizon=4), **kw)
    h_kovi = kovi.learn(15)
    np.testing.assert_array_equal(h_ra.extra["actions"], h_kovi.extra["actions"])
    np.testing.assert_array_equal(h_ra.returns, h_kovi.returns)
    for h in range(4):
        np.testing.assert_allclose(ra.q_values(PROBES, h), kovi.q_values(PROBES, h),
                                   rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("resample", ["once", "every_episode"])
def test_nystrom_at_full_rank_equals_exact(resample):
    """Every data point a landmark (rank >= data, tol = 0): the subset-of-regressors model
    with the Nyström residual kept as variance is the exact model (same samples too)."""
    kw = dict(risk=CVaR(0.3), n_samples=5, beta=0.5, length_scale=0.05, resample=resample,
              seed=3)
    exact = RAUCB(RandomStart(horizon=4), **kw)
    he = exact.learn(15)
    nys = RAUCB(RandomStart(horizon=4), solver="nystrom", n_landmarks=400, landmark_tol=0.0,
                **kw)
    hn = nys.learn(15)
    assert [layer.n for layer in nys._layers] == [layer.n for layer in exact._layers]
    np.testing.assert_array_equal(he.extra["actions"], hn.extra["actions"])
    for h in range(4):
        np.testing.assert_allclose(nys.q_values(PROBES, h), exact.q_values(PROBES, h),
                                   rtol=1e-8, atol=1e-8)


def test_nystrom_low_rank_respects_its_rank():
    agent = RAUCB(SyntheticMDP(horizon=5), solver="nystrom", n_landmarks=8, n_samples=4,
                  length_scale=0.2, beta=1.0, seed=0)
    agent.learn(30)
    for layer in agent._layers:
        assert layer.n <= 8  # 2 landmarks per action block
        assert all(g.n_centers <= 2 for g in layer.groups)
    # The cache holds the next step's landmarks (2 per block) x this step's landmark samples
    # (at most 8 landmarks x 4 samples).
    blocks = [b for layer in agent._layers[:-1] for b in layer.cache.blocks]
    assert len(blocks) == 4 * 4 and all(b.shape[0] <= 2 and b.shape[1] <= 32 for b in blocks)
    assert agent.cache_bytes_ == sum(lay.cache.nbytes for lay in agent._layers[:-1]) <= 16 * 2 * 32 * 8


@pytest.mark.parametrize(("n_landmarks", "per_block"), [(5, [2, 2, 1]), (4, [2, 1, 1]),
                                                        (3, [1, 1, 1]), (256, [86, 85, 85])])
def test_nystrom_rank_is_at_most_n_landmarks_per_step(n_landmarks, per_block):
    """Each action block used to get ceil(n_landmarks / A): 2 + 2 + 2 landmarks at a step
    for n_landmarks=5 on 3 actions, 258 for the default 256."""
    env = RandomStart(horizon=3)
    env.action_space = gymnasium.spaces.Discrete(3)
    agent = RAUCB(env, solver="nystrom", n_landmarks=n_landmarks, landmark_tol=0.0,
                  n_samples=2, length_scale=0.2, seed=0)
    agent.learn(40 if n_landmarks < 10 else 3)
    assert [g.capacity for g in agent._layers[0].groups] == per_block
    for layer in agent._layers:
        assert layer.n <= n_landmarks
        assert all(g.n_centers <= c for g, c in zip(layer.groups, per_block, strict=True))
    with pytest.raises(InvalidParameterError, match=r"'n_landmarks' parameter of RAUCB must be "
                                                    r"at least the number of action blocks, 3"):
        RAUCB(env, solver="nystrom", n_landmarks=2).learn(1)
    RAUCB(env, solver="nystrom", n_landmarks=1, action_kernel=np.eye(3)).learn(2)  # one block


# ------------------------------------------------------------------------------- tabular
@pytest.mark.slow
def test_tabular_onehot_learns_with_sublinear_regret():
    """One-hot kernel on a random 3-state model (nested CVaR_0.2): the exact nested value
    of the greedy policy approaches the optimum and the regret grows sublinearly.
    Measured here: regret(400) / regret(200) = 1.30 (linear would be 2), final greedy
    policy optimal (gap 0)."""
    model = random_mdp(3, 2, 3, 0)
    env = gymnasium.make("riskrl/TabularMDP-v0", model=model)
    agent = RAUCB(env, risk=CVaR(0.2), kernel="onehot", n_samples=20, beta=3.0, seed=0)
    hist = agent.learn(400)
    cum = np.cumsum(hist.regret)
    ratio = cum[-1] / cum[199]
    assert ratio < 1.45, ratio
    assert hist.regret[-100:].mean() < 0.5 * hist.regret[:100].mean()
    _, V_star, _ = nested_value_iteration(model, CVaR(0.2))
    policy = np.stack([agent.q_values(np.arange(3), h).argmax(axis=1) for h in range(3)])
    gap = V_star[0, 0] - nested_policy_value(model, CVaR(0.2), policy)[0, 0]
    assert gap < 0.05 * abs(V_star[0, 0]), gap
    # The history's regret is the exact nested regret of the executed policies, at every
    # episode (the last one alone is 0 once the policy is optimal: a regret halved passed).
    want = [V_star[0, 0] - nested_policy_value(model, CVaR(0.2), pi)[0, 0]
            for pi in hist.extra["policy"]]
    np.testing.assert_allclose(hist.regret, want, rtol=0, atol=1e-12)
    assert hist.regret[:100].max() > 0.1  # (the early policies are suboptimal)


def test_tabular_equals_reference():
    """Finite observations take the evaluate-once-per-state path: still the reference's
    numbers."""
    model = random_mdp(4, 3, 4, 1)
    kw = dict(kernel="onehot", n_samples=5, beta=1.0, seed=1)
    agent = RAUCB(gymnasium.make("riskrl/TabularMDP-v0", model=model), risk=CVaR(0.2), **kw)
    hist = agent.learn(20)
    ref = DirectRAUCB(gymnasium.make("riskrl/TabularMDP-v0", model=model), CVaR(0.2), **kw)
    ref.learn(20)
    states = np.arange(4)
    _compare(agent, hist, ref, 4, probes=states)


# ---------------------------------------------------------------------------- conformance
@pytest.mark.parametrize("kw", [
    dict(),
    dict(solver="nystrom", n_landmarks=8),
    dict(resample="every_episode", kernel="matern", nu=1.5),
])
def test_check_agent(kw):
    check_agent(lambda env, seed: RAUCB(env, n_samples=3, length_scale=0.3, seed=seed, **kw),
                SyntheticMDP(horizon=4))


def test_check_agent_tabular():
    env = gymnasium.make("riskrl/TabularMDP-v0", model=random_mdp(3, 2, 3, 0))
    check_agent(lambda e, seed: RAUCB(e, kernel="onehot", n_samples=3, seed=seed), env)


def test_save_writes_the_risk_spec(tmp_path):
    import json

    agent = RAUCB(SyntheticMDP(horizon=3), risk=EVaR(0.05), n_samples=3)
    agent.learn(2)
    agent.save(tmp_path / "a")
    params = json.loads((tmp_path / "a" / "params.json").read_text())["params"]
    assert params["risk"] == "evar:0.05"
    loaded = RAUCB.load(tmp_path / "a", SyntheticMDP(horizon=3))
    assert loaded.risk == EVaR(0.05)
    np.testing.assert_array_equal(loaded.q_values(PROBES, 1), agent.q_values(PROBES, 1))


def test_navigation_smoke():
    """riskrl/RobotNavigation-v0 (H = 30, 2-D): a few episodes run and act."""
    env = gymnasium.make("riskrl/RobotNavigation-v0")
    agent = RAUCB(env, risk=CVaR(0.5), n_samples=5, beta=5.0, length_scale=1.0)
    hist = agent.learn(3)
    r_min, r_max = env.unwrapped.reward_bounds
    H = env.unwrapped.horizon
    assert len(hist) == 3 and ((H * r_min <= hist.returns) & (hist.returns <= H * r_max)).all()
    obs = env.reset(seed=0)[0]
    q = agent.q_values(obs[None], 0)[0]
    assert agent.act(obs, 0) == int(np.argmax(q)) and np.isfinite(q).all()
    assert (q <= agent.clip_[1, 0]).all() and (q >= agent.clip_[0, 0]).all()


# ------------------------------------------------------------------------------ bad input
class _NoSimulator(gymnasium.Env):
    observation_space = gymnasium.spaces.Box(0.0, 1.0, (2,))
    action_space = gymnasium.spaces.Discrete(2)
    horizon, reward_bounds = 3, (0.0, 1.0)


@pytest.mark.parametrize(
    "params, error, match",
    [
        (dict(kernel="rbff"), InvalidParameterError, r"'kernel'.*Did you mean 'rbf'"),
        (dict(solver="nystorm"), InvalidParameterError, r"'solver'.*Did you mean 'nystrom'"),
        (dict(resample="every"), InvalidParameterError, r"'resample'"),
        (dict(n_samples=0), InvalidParameterError, r"'n_samples'.*int in \[1, inf\)"),
        (dict(beta=-0.1), InvalidParameterError, r"'beta'.*float in \[0, inf\)"),
        (dict(lam=0.0), InvalidParameterError, r"'lam'"),
        (dict(length_scale=-1.0), InvalidParameterError, r"'length_scale'"),
        (dict(length_scale=[1.0, 2.0, 3.0]), InvalidParameterError, r"'length_scale'.*3"),
        (dict(nu=2.0), InvalidParameterError, r"'nu'"),
        (dict(action_kernel=np.ones((3, 3))), InvalidParameterError, r"'action_kernel'"),
        (dict(action_kernel=-np.eye(4)), InvalidParameterError, r"semi-definite"),
        (dict(risk="cvar:2"), InvalidParameterError, r"'risk'"),
        (dict(risk=VaR(0.1)), InvalidParameterError, r"not coherent.*allow_noncoherent"),
        (dict(risk=CVaR), InvalidParameterError, r"'risk'.*Got <class"),  # the class itself
        (dict(seed=-1), InvalidParameterError, r"'seed'"),
    ],
)
def test_bad_parameters_raise(params, error, match):
    with pytest.raises(error, match=match):  # at construction (fail fast)
        RAUCB(SyntheticMDP(horizon=3), **params)
    agent = RAUCB(SyntheticMDP(horizon=3), n_samples=2).set_params(**params)
    with pytest.raises(error, match=match):  # set after construction: learn checks again
        agent.learn(1)
    assert not hasattr(agent, "history_")


def test_noncoherent_allowed_on_request():
    RAUCB(SyntheticMDP(horizon=3), risk=VaR(0.1), n_samples=3,
          allow_noncoherent=True).learn(1)


def test_env_without_weak_simulator_is_refused():
    with pytest.raises(NoWeakSimulatorError, match="sample_transitions"):
        RAUCB(_NoSimulator())
    agent = RAUCB(SyntheticMDP(horizon=3), n_samples=2).set_params(env=_NoSimulator())
    with pytest.raises(NoWeakSimulatorError, match="sample_transitions"):
        agent.learn(1)


def test_bad_learn_and_act_arguments():
    agent = RAUCB(SyntheticMDP(horizon=3), n_samples=2)
    from riskrl.errors import RiskrlError

    with pytest.raises(RiskrlError, match=r"This RAUCB is not trained: call learn\(\) or load\(\)"):
        agent.act(np.zeros(2), 0)
    with pytest.raises(InvalidParameterError, match="'n_episodes'"):
        agent.learn(0)
    agent.learn(1)
    with pytest.raises(InvalidParameterError, match="'step' passed to RAUCB.act.*\\[0, 2\\]"):
        agent.act(np.zeros(2), 3)
    with pytest.raises(InvalidParameterError, match="'step' passed to RAUCB.q_values"):
        agent.q_values(np.zeros((1, 2)), 3)
    with pytest.raises(InvalidParameterError, match="shape \\(2,\\).*Got shape \\(7,\\)"):
        agent.act(np.zeros(7), 0)
    with pytest.raises(InvalidParameterError, match="finite"):
        agent.act(np.array([0.5, np.nan]), 0)
    with pytest.raises(InvalidParameterError, match="finite"):
        agent.q_values(np.array([[0.5, 0.5], [np.inf, 0.0]]), 0)
    assert agent.q_values([0.5, 0.5], 0).shape == (1, 4)  # one observation, as a list
    assert agent.q_values(np.full((3, 2), 0.5), 0).shape == (3, 4)


def test_tabular_act_refuses_states_outside_the_model():
    agent = RAUCB(gymnasium.make("riskrl/TabularMDP-v0", model=random_mdp(3, 2, 3, 0)),
                  kernel="onehot", n_samples=2)
    agent.learn(2)
    assert agent.act(2, 0) in (0, 1)
    for bad in (3, -1, 1.5, True):
        with pytest.raises(InvalidParameterError, match="state .*\\[0, 2\\]"):
            agent.act(bad, 0)


def test_load_checks_the_env(tmp_path):
    model = random_mdp(2, 2, 3, 0)
    agent = RAUCB(gymnasium.make("riskrl/TabularMDP-v0", model=model), kernel="onehot",
                  n_samples=2)
    agent.learn(3)
    agent.save(tmp_path / "a")
    back = RAUCB.load(tmp_path / "a", gymnasium.make("riskrl/TabularMDP-v0", model=model))
    np.testing.assert_array_equal(back.q_values([0, 1], 1), agent.q_values([0, 1], 1))
    with pytest.raises(InvalidParameterError, match=r"needs the environment.*load\(path, env\)"):
        RAUCB.load(tmp_path / "a")
    for other, needs in [(random_mdp(2, 3, 3, 0), "it has 3 actions"),
                         (random_mdp(3, 2, 3, 0), "3 states; the saved agent needs 2 actions, "
                                                  "horizon 3, 2 states"),
                         (random_mdp(2, 2, 4, 0), "horizon 4")]:
        with pytest.raises(InvalidParameterError, match=needs):
            RAUCB.load(tmp_path / "a", gymnasium.make("riskrl/TabularMDP-v0", model=other))
    with pytest.raises(InvalidParameterError, match="observations of shape \\(2,\\)"):
        RAUCB.load(tmp_path / "a", SyntheticMDP(horizon=3))


def test_act_takes_one_observation():
    """act used to answer a batch with the first row's action (q_values takes batches)."""
    agent = RAUCB(SyntheticMDP(horizon=3), n_samples=3, length_scale=0.3)
    agent.learn(20)
    X = np.random.default_rng(0).random((6, 2))
    q = agent.q_values(X, 1)
    assert [agent.act(x, 1) for x in X] == list(np.argmax(q, axis=1))
    for bad in (X[:2], X[:0], X[:1]):
        with pytest.raises(InvalidParameterError, match=r"RAUCB.act takes one observation .* use q_values"):
            agent.act(bad, 1)
    # a single observation of another shape is not a batch: the hint says so
    with pytest.raises(InvalidParameterError, match=r"Got shape \(3,\) \(an observation of "
                                                    r"another env\? .* SyntheticMDP .* \(2,\)"):
        agent.act(np.zeros(3), 1)
    tab = RAUCB(gymnasium.make("riskrl/TabularMDP-v0", model=random_mdp(3, 2, 3, 0)),
                kernel="onehot", n_samples=2)
    tab.learn(3)
    assert tab.act(1, 0) == int(np.argmax(tab.q_values([1], 0)[0]))
    with pytest.raises(InvalidParameterError, match=r"takes one observation"):
        tab.act([0, 1], 0)


@pytest.mark.parametrize(("where", "edit", "match"), [
    ("params", {"kernel": "foo"}, r"params.json' holds an invalid parameter: The 'kernel'"),
    ("params", {"length_scale": -1.0}, r"invalid parameter: The 'length_scale'"),
    ("params", {"beta": -5.0}, r"invalid parameter: The 'beta'"),
    ("state", {"beta": np.array(50.0)}, r"state.npz' does not match .*params.json' \(its "
                                         r"checksum differs\)"),
    ("older state", {"beta": np.array(50.0)},
     r"state.npz' holds arrays that a RAUCB does not save: \['beta'\]"),
])
def test_load_refuses_edited_files(tmp_path, where, edit, match):
    """load used to build whatever params.json said (Q changed by up to 1.3) and set every
    array of state.npz as an attribute (agent.beta = array(50.)). A file of an older version
    (no checksum in params.json) is still read, and checked array by array."""
    import json

    from riskrl._io import read_npz, write_npz

    env = SyntheticMDP(horizon=3)
    agent = RAUCB(env, n_samples=3, length_scale=0.3)
    agent.learn(5)
    agent.save(tmp_path / "a")
    meta = json.loads((tmp_path / "a" / "params.json").read_text())
    if where == "params":
        meta["params"].update(edit)
    else:
        arrays = read_npz(tmp_path / "a" / "state.npz")
        write_npz(tmp_path / "a" / "state.npz", {**arrays, **edit})
    if where == "older state":
        del meta["state_sha256"]
    (tmp_path / "a" / "params.json").write_text(json.dumps(meta))
    with pytest.raises(InvalidParameterError, match=match):
        RAUCB.load(tmp_path / "a", env)


def _tampered(arrays):
    """Edits of a saved RA-UCB's arrays that load used to take: they corrupted memory (a group
    index off by 7: 'malloc(): invalid size', exit 134), raised raw errors, or gave a Q off by
    0.3-0.55 without a word."""
    a = {k: v.copy() for k, v in arrays.items()}
    return {
        "center_groups_ + 7": {**a, "center_groups_": a["center_groups_"] + 7},
        "factors_ truncated": {**a, "factors_": a["factors_"][:-5]},
        "factors_ doubled": {**a, "factors_": np.concatenate([a["factors_"]] * 2)},
        "alpha_ short": {**a, "alpha_": a["alpha_"][:-1]},
        "alpha_ NaN": {**a, "alpha_": np.where(np.arange(len(a["alpha_"])) == 0, np.nan,
                                               a["alpha_"])},
        "alpha_ missing": {k: v for k, v in a.items() if k != "alpha_"},
        "centers_ 3 columns": {**a, "centers_": np.hstack([a["centers_"], a["centers_"][:, :1]])},
        "center_layers_ rolled": {**a, "center_layers_": np.roll(a["center_layers_"], 1)},
        "factor step out of range": {**a, "factor_meta_": a["factor_meta_"] + [[9, 0, 0, 0]]},
        "clip_ cut": {**a, "clip_": a["clip_"][:, :3]},
        "lam_ NaN": {**a, "lam_": np.array(np.nan)},
        "action kernel": {**a, "action_kernel_": a["action_kernel_"] * 0.5},
    }


@pytest.mark.parametrize("case", [
    "center_groups_ + 7", "factors_ truncated", "factors_ doubled", "alpha_ short", "alpha_ NaN",
    "alpha_ missing", "centers_ 3 columns", "center_layers_ rolled", "factor step out of range",
    "clip_ cut", "lam_ NaN", "action kernel"])
def test_load_checks_the_arrays_of_files_without_checksum(tmp_path, case):
    """Files of older versions carry no checksum: their arrays must still fit together before
    the BLAS calls read and write by their sizes."""
    import json

    from riskrl._io import read_npz, write_npz

    env = SyntheticMDP(horizon=3)
    agent = RAUCB(env, n_samples=2, length_scale=0.3, beta=0.7, seed=1)
    agent.learn(30)
    agent.save(tmp_path / "a")
    meta = json.loads((tmp_path / "a" / "params.json").read_text())
    del meta["state_sha256"]
    (tmp_path / "a" / "params.json").write_text(json.dumps(meta))
    RAUCB.load(tmp_path / "a", env)  # the untouched older file loads
    write_npz(tmp_path / "a" / "state.npz", _tampered(read_npz(tmp_path / "a" / "state.npz"))[case])
    with pytest.raises(InvalidParameterError, match=r"RAUCB.load: the saved state.npz is "
                                                    r"inconsistent \(.+\): the file was changed"):
        RAUCB.load(tmp_path / "a", env)


def test_load_refuses_an_action_kernel_other_than_the_trained_one(tmp_path):
    """params.json edited to action_kernel="delta" for an agent trained with a matrix used to
    load and give a Q off by 0.5 (the checksum covers state.npz only)."""
    import json

    env = SyntheticMDP(horizon=3)
    agent = RAUCB(env, n_samples=2, length_scale=0.3, action_kernel=0.5 + 0.5 * np.eye(4))
    agent.learn(10)
    agent.save(tmp_path / "a")
    meta = json.loads((tmp_path / "a" / "params.json").read_text())
    meta["params"]["action_kernel"] = "delta"
    (tmp_path / "a" / "params.json").write_text(json.dumps(meta))
    with pytest.raises(InvalidParameterError, match=r"action_kernel_ differs from the "
                                                    r"action_kernel of params.json"):
        RAUCB.load(tmp_path / "a", env)


def test_env_without_reward_bounds_is_refused():
    class NoBounds(SyntheticMDP):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            del self.reward_bounds

    with pytest.raises(InvalidParameterError, match=r"RAUCB needs an environment declaring 'reward_bounds'"):
        RAUCB(NoBounds(horizon=3), n_samples=2).learn(1)


def test_positional_order_is_the_issues():
    """RAUCB(env, risk, n_samples, beta, lam, kernel, length_scale, action_kernel, resample,
    solver, seed); the rest keyword-only (nu used to sit between length_scale and
    action_kernel, so the issue's order gave 'delta' to nu)."""
    env = SyntheticMDP(horizon=3)
    agent = RAUCB(env, CVaR(0.2), 3, 0.5, 2.0, "rbf", 0.3, "delta", "once", "exact", 7)
    params = agent.get_params()
    assert [params[k] for k in ("n_samples", "beta", "lam", "length_scale", "seed")] == [3, 0.5, 2.0, 0.3, 7]
    with pytest.raises(TypeError):
        RAUCB(env, CVaR(0.2), 3, 0.5, 2.0, "rbf", 0.3, "delta", "once", "exact", 7, 2.5)


def test_transforming_wrappers_are_refused():
    """The weak simulator is env.unwrapped's: a wrapper that transforms observations or rewards
    would mix units silently; wrappers that only record or check pass."""
    from gymnasium.wrappers import NormalizeObservation, RecordEpisodeStatistics, TransformReward

    make = lambda: gymnasium.make("riskrl/RobotNavigation-v0")  # noqa: E731
    RAUCB(RecordEpisodeStatistics(make()), n_samples=2, length_scale=1.5).learn(1)
    for env, name in ((NormalizeObservation(make()), "NormalizeObservation"),
                      (TransformReward(make(), lambda r: 2.0 * r), "TransformReward")):
        with pytest.raises(InvalidParameterError, match=rf"wrapped in {name}, which transforms"):
            RAUCB(env, n_samples=2).learn(1)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"callback": 5}, r"'callback' parameter of RAUCB.learn must be None or a callable"),
    ({"progress": "no"}, r"'progress' parameter of RAUCB.learn must be a bool"),
])
def test_learn_options_are_checked_before_the_first_episode(kwargs, match):
    agent = RAUCB(SyntheticMDP(horizon=3), n_samples=2)
    with pytest.raises(TypeError, match=match):
        agent.learn(2, **kwargs)
    assert not hasattr(agent, "history_")


def test_a_risk_without_string_form_is_saved_by_repr_and_passed_back_to_load(tmp_path):
    """Code is not data: params.json records the repr of Distortion(g), load refuses to
    guess it, takes it back by name (and nothing else), and warns when it looks different;
    the loaded agent acts as the saved one."""
    import json
    import warnings

    from riskrl.risk import Distortion

    def g(u):
        return np.sqrt(u)

    agent = RAUCB(SyntheticMDP(horizon=3), risk=Distortion(g), n_samples=2)
    agent.learn(2)
    path = agent.save(tmp_path / "a")
    params = json.loads((path / "params.json").read_text())["params"]
    assert params["risk"] == {"not_saved_repr": repr(Distortion(g))}
    # the missing env is said first (it asked for risk=..., then for the env)
    with pytest.raises(InvalidParameterError, match=r"RAUCB.load needs the environment"):
        RAUCB.load(path)
    with pytest.raises(InvalidParameterError, match=r"records risk=Distortion\(g=.*pass it back: "
                                                    r"RAUCB.load\(path, env, risk=...\)"):
        RAUCB.load(path, SyntheticMDP(horizon=3))
    with pytest.raises(InvalidParameterError, match=r"takes back only .* \(\['risk'\]\)\. Got \['beta'\]"):
        RAUCB.load(path, SyntheticMDP(horizon=3), risk=Distortion(g), beta=2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        twin = RAUCB.load(path, SyntheticMDP(horizon=3), risk=Distortion(g))
    assert twin.risk == agent.risk
    np.testing.assert_array_equal(twin.q_values(PROBES, 0), agent.q_values(PROBES, 0))
    with pytest.warns(UserWarning, match="differs from the saved agent's"):
        RAUCB.load(path, SyntheticMDP(horizon=3), risk=Distortion(lambda u: np.sqrt(u)))
    other = RAUCB(SyntheticMDP(horizon=3), n_samples=2)
    other.learn(1)
    with pytest.raises(InvalidParameterError, match=r"takes back only .* \(none here\)"):
        RAUCB.load(other.save(tmp_path / "b"), SyntheticMDP(horizon=3), risk=Distortion(g))


class _BrokenSimulator(SyntheticMDP):
    """SyntheticMDP whose simulator or step breaks one part of the contract."""

    def __init__(self, fault, **kw):
        super().__init__(**kw)
        self.fault = fault

    def sample_transitions(self, states, actions, m, rng, step=None):
        ns, rw, tm = super().sample_transitions(states, actions, m, rng, step)
        if self.fault == "short":
            return ns[:, 1:], rw[:, 1:], tm[:, 1:]
        if self.fault == "flat":
            return ns[..., 0], rw, tm
        if self.fault == "float_terminated":
            return ns, rw, tm.astype(float)
        if self.fault == "nan":
            return ns, np.where(rw > -1, np.nan, rw), tm
        if self.fault == "outside":
            return ns, 100 * rw + 5, tm
        if self.fault == "two":
            return ns, rw
        if self.fault == "nan_states":
            return np.where(ns > -1, np.nan, ns), rw, tm
        return ns, rw, tm

    def step(self, action):
        obs, r, term, trunc, info = super().step(action)
        return obs, (np.nan if self.fault == "nan_step" else r), term, trunc, info


@pytest.mark.parametrize(("fault", "match"), [
    ("short", r"_BrokenSimulator.sample_transitions broke the weak-simulator contract: for 1 "
              r"pairs and m = 5 .* Got \(1, 4, 2\), \(1, 4\)"),
    ("flat", r"next_states of shape \(1, 5, 2\)"),
    ("float_terminated", r"bool terminated of shape \(1, 5\)\. Got .* float64 \(1, 5\)"),
    ("nan", r"sample_transitions returned a non-finite reward: nan"),
    ("outside", r"sample_transitions returned a reward outside the env's reward_bounds "
                r"\(0\.0, 1\.0\): 5\.0"),
    ("nan_step", r"_BrokenSimulator\.step returned a non-finite reward: nan"),
    ("two", r"_BrokenSimulator\.sample_transitions broke the weak-simulator contract: it must "
            r"return a tuple \(next_states, rewards, terminated\)\. Got tuple of length 2"),
    ("nan_states", r"_BrokenSimulator\.sample_transitions returned non-finite next_states "
                   r"\(e\.g\. nan\): RAUCB needs finite states"),
])
def test_a_broken_weak_simulator_is_named(fault, match):
    """The contract of riskrl.envs._base, checked on what the env returns (a short batch gave
    a raw numpy broadcast error; NaN or out-of-range rewards were learned from silently)."""
    env = _BrokenSimulator(fault, horizon=3)
    with pytest.raises(InvalidParameterError, match=match):
        RAUCB(env, n_samples=5, length_scale=0.3).learn(3)


_BAD_BOUNDS = r"reward_bounds to be finite .* r_min <= r_max"


@pytest.mark.parametrize(("attr", "value", "match"), [
    *(("reward_bounds", b, _BAD_BOUNDS)
      for b in [(1.0, -1.0), (0.0, np.inf), (np.nan, 1.0), ("a", 1.0)]),
    # a float horizon was truncated for the clip while the env ran on; 0 'learned' nothing
    # and -1 gave a raw IndexError
    *(("horizon", h, rf"needs the env's horizon to be an int >= 1 .* horizon={h!r}")
      for h in [2.5, 0, -1, True, "3", None]),
])
def test_unusable_env_declarations_are_refused(attr, value, match):
    env = SyntheticMDP(horizon=3)
    setattr(env, attr, value)
    for make in (lambda: RAUCB(env, n_samples=2), lambda: KOVI(env)):
        with pytest.raises(InvalidParameterError, match=match):
            make()


def test_a_bonus_that_dwarfs_the_rewards_warns():
    """On forex (returns of order 1e-3) the default beta = 1 kept every action's Q at its clip
    bound: the risk level had no effect at all, without a word."""
    import warnings

    env = _ScaledRewards(horizon=3)
    with pytest.warns(UserWarning, match=r"RAUCB: in the last half of the episodes, 100% of "
                                         r"the greedy decisions had every action's Q at its "
                                         r"upper clip bound .* \(beta = 1\.0\)"):
        hist = RAUCB(env, n_samples=3, length_scale=0.3, seed=0).learn(12)
    assert hist.extra["saturated"].shape == (12,)
    np.testing.assert_array_equal(hist.extra["saturated"], 1.0)
    # scaled to the rewards: no warning, and the decisions are the data's
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        hist = RAUCB(env, n_samples=3, length_scale=0.3, beta=1e-4, seed=0).learn(12)
    assert hist.extra["saturated"][6:].mean() < 0.5


class _ScaledRewards(SyntheticMDP):
    """SyntheticMDP with rewards (and bounds) times 1e-3, as forex's per-step P&L."""

    def __init__(self, **kw):
        super().__init__(**kw)
        lo, hi = self.reward_bounds
        self.reward_bounds = (1e-3 * lo, 1e-3 * hi)

    def sample_transitions(self, states, actions, m, rng, step=None):
        ns, rw, tm = super().sample_transitions(states, actions, m, rng, step)
        return ns, 1e-3 * rw, tm

    def step(self, action):
        obs, r, term, trunc, info = super().step(action)
        return obs, 1e-3 * r, term, trunc, info
