"""DeepPbRL: reward-model recovery, CVaR gradient vs finite differences, determinism, I/O."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from scipy.stats import norm, spearmanr

from riskrl.agents._deep_policy import (
    ObsNormalizer,
    cvar_gradient_weights,
    empirical_var_cvar,
    init_policy_params,
    mean_gradient_weights,
    n_policy_params,
    pathwise_cvar_weights,
    policy_forward,
    score_function_gradient,
)
from riskrl.errors import InvalidParameterError, MissingDependencyError

torch = pytest.importorskip("torch")
pytest.importorskip("mujoco")

from riskrl.agents._deep_torch import (  # noqa: E402
    build_reward_model,
    fit_preferences,
    local_norm_sq,
    predict,
    reward_state,
)
from riskrl.agents.deep_pbrl import DeepPbRL  # noqa: E402

TINY = dict(alpha=0.5, horizon=20, n_trajectories=4, preference_budget=12, queries_per_iteration=4,
            reward_epochs=20)


class _Identity:
    """Embedding for a teacher over given feature vectors: phi(x) = x."""

    def __init__(self, dim: int) -> None:
        self.dim = dim

    def __call__(self, x):
        return np.asarray(x, dtype=np.float64)


# --- the reward model ---------------------------------------------------------------------
@pytest.mark.parametrize(("hidden", "temperature", "mistake"), [((), 1.0, 0.0), ((), 0.5, 0.1),
                                                                 ((16,), 1.0, 0.05)])
def test_reward_model_recovers_linear_reward(hidden, temperature, mistake):
    from riskrl.preferences import BradleyTerryTeacher

    rng = np.random.default_rng(0)
    d, n_pairs = 5, 1500
    w_star = np.array([2.0, -1.0, -3.0, 0.5, 0.0])
    x = rng.normal(size=(2 * n_pairs, d))
    teacher = BradleyTerryTeacher(w_star, _Identity(d), temperature=temperature,
                                  mistake_prob=mistake, rng=1)
    y = teacher.prefer_features(x[:n_pairs], x[n_pairs:]).astype(float)
    model = build_reward_model(d, hidden, np.random.default_rng(2))
    loss = fit_preferences(model, x[:n_pairs], x[n_pairs:], y, epochs=300, lr=0.05, l2=1e-4)
    assert loss < 0.69  # better than chance
    held_out = rng.normal(size=(500, d))
    rho = spearmanr(predict(model, held_out), held_out @ w_star).statistic
    assert rho > 0.9
    if not hidden:  # the linear model's direction is w*'s
        w = reward_state(model)["0.weight"].ravel()
        cos = w @ w_star / np.linalg.norm(w) / np.linalg.norm(w_star)
        assert cos > 0.97


def test_reward_model_on_real_cheetah_trajectories():
    """Preferences of the agent's own teacher over true returns of HalfCheetah rollouts:
    the learned reward ranks held-out trajectories like their true return."""
    from riskrl.agents._deep_rollout import embed, make_vector_env, rollout
    from riskrl.agents._deep_teacher import labels, make_teacher

    rng = np.random.default_rng(0)
    venv = make_vector_env("riskrl/RiskyHalfCheetah-v0", 2, "sync", {"horizon": 40})
    n = 64
    params = rng.normal(0.0, 0.5, (n, n_policy_params(17, 6)))
    batch = rollout(venv, params, np.arange(n), 40, ObsNormalizer(17), ())
    venv.close()
    phi = embed(batch.sums, 40, "events")
    train, test = np.arange(0, 48), np.arange(48, 64)
    i, j = np.triu_indices(48, k=1)
    y = labels(make_teacher(1.0, 0.0, np.random.default_rng(1)), batch.true_return[train][i],
               batch.true_return[train][j])
    model = build_reward_model(phi.shape[1], (), np.random.default_rng(2))
    fit_preferences(model, phi[train][i], phi[train][j], y, epochs=300, lr=0.05, l2=1e-4)
    rho = spearmanr(predict(model, phi[test]), batch.true_return[test]).statistic
    assert rho > 0.9


def test_local_norm_is_the_fisher_norm_for_a_linear_model():
    """||dw||_H^2 with H = lam I + sum_k s'(<w_old, z_k> + b) z_k z_k^T (logistic slope at the
    old model's logits; the bias cancels in z = x1 - x2)."""
    rng = np.random.default_rng(0)
    model = build_reward_model(3, (), rng)
    old = reward_state(model)
    w_old = old["0.weight"].ravel()
    x1, x2 = 3 * rng.normal(size=(10, 3)), 3 * rng.normal(size=(10, 3))
    with torch.no_grad():
        model[0].weight.add_(torch.tensor([[0.3, -0.2, 0.1]], dtype=torch.float64))
    dw = np.array([0.3, -0.2, 0.1])
    diff = x1 - x2
    s = 1.0 / (1.0 + np.exp(-(diff @ w_old)))
    h = 0.7 * np.eye(3) + (diff * (s * (1 - s))[:, None]).T @ diff
    assert local_norm_sq(model, old, x1, x2, 0.7) == pytest.approx(dw @ h @ dw, rel=1e-12)
    assert not np.allclose(s * (1 - s), 0.25)  # (the weights matter in this example)


# --- the CVaR gradient estimator -----------------------------------------------------------
def test_empirical_cvar_matches_riskrl_risk():
    from riskrl.risk import CVaR, VaR

    rng = np.random.default_rng(0)
    for n, alpha in [(10, 0.1), (7, 0.25), (33, 0.05), (100, 1.0), (5, 0.3)]:
        x = rng.normal(size=n)
        var, cvar = empirical_var_cvar(x, alpha)
        assert cvar == pytest.approx(float(CVaR(alpha)(x)), abs=1e-12)
        assert var == pytest.approx(float(VaR(alpha)(x)), abs=1e-12)


def _toy_returns(theta: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Toy 'trajectory return' of parameters theta (n, 2) with exogenous noise (n,)."""
    return theta[:, 0] + 2.0 * theta[:, 1] - theta[:, 0] ** 2 - 0.5 * theta[:, 1] ** 2 + noise


@pytest.mark.parametrize("alpha", [0.1, 0.3, 1.0])
def test_cvar_gradient_matches_finite_differences(alpha):
    rng = np.random.default_rng(0)
    mu, sigma, n = np.array([0.2, -0.3]), 0.5, 400_000
    eps = rng.standard_normal((n, 2))
    noise = rng.gumbel(0.0, 0.5, n) * -1.0  # a heavy lower tail
    # Likelihood-ratio estimate (Tamar et al. 2015) in 20 batches, for a standard error.
    grads = []
    for b in np.array_split(np.arange(n), 20):
        r = _toy_returns(mu + sigma * eps[b], noise[b])
        grads.append(score_function_gradient(cvar_gradient_weights(r, alpha), eps[b], sigma))
    grads = np.array(grads)
    g_lr, se = grads.mean(axis=0), grads.std(axis=0, ddof=1) / np.sqrt(len(grads))

    # Independent check: central finite differences of the plug-in CVaR with common random
    # numbers (the same eps and noise on both sides).
    def objective(m):
        return empirical_var_cvar(_toy_returns(m + sigma * eps, noise), alpha)[1]

    h = 1e-3
    g_fd = np.array([(objective(mu + h * e) - objective(mu - h * e)) / (2 * h)
                     for e in np.eye(2)])
    np.testing.assert_array_less(np.abs(g_lr - g_fd), 5 * se + 0.02)


def _scenario_returns(theta: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Toy return of parameters theta (n, 2) in env scenario s (n,): the risk grows with
    theta[0] ('speed'), which also pays on average."""
    return 2.0 * theta[:, 0] - 0.5 * theta[:, 0] ** 2 - theta[:, 1] ** 2 + (
        0.5 + 0.3 * theta[:, 0] ** 2) * s


@pytest.mark.parametrize("alpha", [0.1, 0.5, 1.0])
def test_pathwise_cvar_gradient_matches_finite_differences(alpha):
    rng = np.random.default_rng(0)
    mu, sigma, n = np.array([0.8, 0.3]), 0.05, 200_000
    s = -rng.exponential(1.0, n)  # rare large losses
    eps = rng.standard_normal((n, 2))
    grads = []
    for b in np.array_split(np.arange(n), 20):
        r = np.concatenate([_scenario_returns(mu + sigma * eps[b], s[b]),
                            _scenario_returns(mu - sigma * eps[b], s[b])])
        grads.append(score_function_gradient(pathwise_cvar_weights(r, alpha),
                                              np.concatenate([eps[b], -eps[b]]), sigma))
    grads = np.array(grads)
    g_pw, se = grads.mean(axis=0), grads.std(axis=0, ddof=1) / np.sqrt(len(grads))

    def objective(m):  # CVaR over the scenarios of the deployed (unperturbed) policy
        return empirical_var_cvar(_scenario_returns(np.broadcast_to(m, (n, 2)), s), alpha)[1]

    h = 1e-4
    g_fd = np.array([(objective(mu + h * e) - objective(mu - h * e)) / (2 * h)
                     for e in np.eye(2)])
    np.testing.assert_array_less(np.abs(g_pw - g_fd), 5 * se + 0.02)
    if alpha == 0.1:  # here CVaR_0.1 asks to slow down where the mean asks to speed up
        mean_grad0 = 2.0 - mu[0] + 0.6 * mu[0] * s.mean()  # d/dtheta0 of E[R]
        assert g_fd[0] < 0 < mean_grad0


def test_pathwise_weights_reduce_to_the_mean_at_alpha_one():
    """With mirrored eps (eps_{n+j} = -eps_j) the gradient is sum_j (w_j - w_{n+j}) eps_j."""
    r = np.random.default_rng(3).normal(size=12)

    def effective(w):
        return w[:6] - w[6:]

    np.testing.assert_allclose(effective(pathwise_cvar_weights(r, 1.0)),
                               effective(mean_gradient_weights(r)), atol=1e-15)
    w = pathwise_cvar_weights(r, 1 / 6)  # one pair in the tail: the worst pair mean
    worst = np.argmin(r[:6] + r[6:])
    assert np.count_nonzero(effective(w)) == 1
    assert effective(w)[worst] == pytest.approx((r[worst] - r[6 + worst]) / 2)


def test_cvar_gradient_closed_form_gaussian():
    """R = theta ~ N(mu, sigma^2): CVaR_a = mu - sigma phi(Phi^-1(a)) / a, so d/dmu = 1 and
    d/dsigma = -phi(Phi^-1(a)) / a; check the mu-gradient and the weights' sign and support."""
    rng = np.random.default_rng(1)
    mu, sigma, alpha, n = 0.7, 2.0, 0.2, 1_000_000
    eps = rng.standard_normal((n, 1))
    r = mu + sigma * eps[:, 0]
    raw = cvar_gradient_weights(r, alpha, baseline=False)
    assert (raw <= 0).all() and np.count_nonzero(raw) == int(np.ceil(alpha * n)) - 1
    assert score_function_gradient(raw, eps, sigma)[0] == pytest.approx(1.0, abs=0.03)
    w = cvar_gradient_weights(r, alpha)  # with the batch-mean baseline: same mean, less noise
    np.testing.assert_allclose(w, raw - raw.mean())
    assert score_function_gradient(w, eps, sigma)[0] == pytest.approx(1.0, abs=0.02)
    # The estimator is also the pathwise derivative in sigma: sum_i w_i (eps_i^2 - 1) / sigma.
    g_sigma = w @ (eps[:, 0] ** 2 - 1.0) / sigma
    assert g_sigma == pytest.approx(-norm.pdf(norm.ppf(alpha)) / alpha, abs=0.03)
    m = mean_gradient_weights(r)
    assert score_function_gradient(m, eps, sigma)[0] == pytest.approx(1.0, abs=0.01)
    np.testing.assert_allclose(cvar_gradient_weights(r, 1.0), m, atol=1e-15)  # CVaR_1 = mean


def test_policy_forward_batched_equals_per_row():
    rng = np.random.default_rng(0)
    hidden = (5, 4)
    p = n_policy_params(3, 2, hidden)
    params = rng.normal(size=(6, p))
    obs = rng.normal(size=(6, 3)) * 3
    batched = policy_forward(params, obs, 3, 2, hidden)
    for i in range(6):
        W1 = params[i, :20].reshape(5, 4)
        W2 = params[i, 20:44].reshape(4, 6)
        W3 = params[i, 44:].reshape(2, 5)
        h = np.tanh(W1[:, :3] @ obs[i] + W1[:, 3])
        h = np.tanh(W2[:, :5] @ h + W2[:, 5])
        np.testing.assert_allclose(batched[i], np.clip(W3[:, :4] @ h + W3[:, 4], -1, 1))
    assert p == 54 and np.all(init_policy_params(3, 2, hidden, rng)[44:] == 0)


def test_obs_normalizer_merges_moments():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(1000, 4))
    nz = ObsNormalizer(4)
    for chunk in np.array_split(x, 7):
        nz.update(chunk.sum(0), (chunk**2).sum(0), len(chunk))
    np.testing.assert_allclose(nz.mean, x.mean(0), rtol=1e-10)
    np.testing.assert_allclose(nz.var, x.var(0), rtol=1e-8)


# --- the learner ---------------------------------------------------------------------------
def test_learn_is_deterministic_and_records_history():
    a = DeepPbRL(seed=3, **TINY)
    ha = a.learn(3)
    b = DeepPbRL(seed=3, **TINY)
    hb = b.learn(3)
    np.testing.assert_array_equal(a.policy_mean_, b.policy_mean_)
    np.testing.assert_array_equal(ha.returns, hb.returns)
    assert len(ha) == 3 and ha.extra["queries"].tolist() == [4.0, 8.0, 12.0]
    assert set(ha.extra) >= {"true_cvar", "penalty_fraction", "reward_spearman", "rolled_back"}
    assert np.all(ha.extra["true_cvar"] <= ha.returns + 1e-9)
    c, d = DeepPbRL(seed=4, **TINY), DeepPbRL(seed=3, **TINY)
    c.learn(1)
    d.learn(1)
    assert not np.array_equal(c.policy_mean_, d.policy_mean_)


def test_mean_and_cvar_objectives_differ_from_the_same_data():
    a = DeepPbRL(seed=0, objective="cvar", **TINY)
    b = DeepPbRL(seed=0, objective="mean", **TINY)
    a.learn(1)
    b.learn(1)
    # Same sampled trajectories and preferences (same seed), different gradient weights.
    np.testing.assert_array_equal(a.pref_labels_, b.pref_labels_)
    assert not np.array_equal(a.policy_mean_, b.policy_mean_)


def test_save_load_round_trip_and_continuation(tmp_path):
    agent = DeepPbRL(seed=1, reward_hidden=(4,), **TINY)
    agent.learn(2)
    agent.save(tmp_path / "agent")
    with np.load(tmp_path / "agent" / "state.npz", allow_pickle=False) as data:
        keys = set(data.files)
    assert {"policy_mean_", "reward_model.0.weight", "reward_model.2.weight"} <= keys
    loaded = DeepPbRL.load(tmp_path / "agent")
    assert loaded.get_params() == agent.get_params()
    obs = np.random.default_rng(0).normal(size=17)
    np.testing.assert_array_equal(loaded.act(obs, 0), agent.act(obs, 0))
    for bad, match in [(np.full(17, np.nan), "finite"),
                       (np.zeros(16), r"shape \(17,\) \(one observation, not a batch\)"),
                       (np.zeros((2, 17)), "one observation")]:
        with pytest.raises(InvalidParameterError, match=match):
            agent.act(bad, 0)
    np.testing.assert_array_equal(loaded.reward(np.ones((2, 5))), agent.reward(np.ones((2, 5))))
    h1, h2 = agent.learn(1), loaded.learn(1)  # continues exactly where it stopped
    np.testing.assert_array_equal(h1.returns, h2.returns)
    np.testing.assert_array_equal(agent.policy_mean_, loaded.policy_mean_)


def test_rollback_undoes_updates_outside_the_radius():
    agent = DeepPbRL(seed=0, rollback=True, confidence_radius=1e-12, **TINY)
    history = agent.learn(3)
    assert history.extra["rolled_back"].tolist() == [0.0, 1.0, 1.0]
    first = DeepPbRL(seed=0, **TINY)
    first.learn(1)  # the model after the first fit is the one kept
    np.testing.assert_array_equal(reward_state(agent.reward_model_)["0.weight"],
                                  reward_state(first.reward_model_)["0.weight"])
    loose = DeepPbRL(seed=0, rollback=True, **TINY).learn(3)
    assert loose.extra["rolled_back"].sum() == 0  # the default radius lets ordinary fits pass


@pytest.mark.slow
def test_rollback_does_not_freeze_the_reward_model_on_separable_preferences():
    """The deep audit's case: H = 50, 20 trajectories, 10 queries per iteration, teacher
    temperature 1 against returns spread over tens (nearly separable labels). With the plain
    design-matrix norm every fit after the first was undone (rolled_back 0, 1, 1, 1, 1) and
    the reward's rank correlation stayed at 0.5-0.8; with the Fisher-weighted norm the fits
    pass and it reaches that of rollback=False."""
    kw = dict(horizon=50, n_trajectories=20, queries_per_iteration=10, objective="mean",
              seed=0)
    guarded = DeepPbRL(rollback=True, **kw).learn(5)
    free = DeepPbRL(rollback=False, **kw).learn(5)
    assert guarded.extra["rolled_back"].sum() == 0
    np.testing.assert_array_equal(guarded.extra["reward_spearman"],
                                  free.extra["reward_spearman"])
    assert guarded.extra["reward_spearman"][-1] > 0.9


def test_uncertainty_selection_first_pick_is_widest():
    agent = DeepPbRL(seed=0, **TINY)
    agent.pref_x1_ = np.zeros((0, 3))
    agent.pref_x2_ = np.zeros((0, 3))
    phi = np.random.default_rng(0).normal(size=(6, 3))
    pairs = agent._select_pairs(phi, 4, np.random.default_rng(0))
    i, j = np.triu_indices(6, k=1)
    widths = ((phi[i] - phi[j]) ** 2).sum(1)
    assert tuple(pairs[0]) == (i[np.argmax(widths)], j[np.argmax(widths)])
    assert len({tuple(p) for p in pairs}) == 4


def test_async_vector_env_gives_the_same_numbers():
    sync = DeepPbRL(seed=2, **TINY)
    asyn = DeepPbRL(seed=2, vectorization="async", **TINY)
    np.testing.assert_array_equal(sync.learn(1).returns, asyn.learn(1).returns)


def test_accepts_an_env_instance_from_the_experiment_runner():
    import gymnasium

    env = gymnasium.make("riskrl/RiskyHalfCheetah-v0", horizon=5)
    agent = DeepPbRL(env, **TINY)
    agent.learn(1)
    assert agent._env_spec() == ("riskrl/RiskyHalfCheetah-v0", {"horizon": 20})
    env.close()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"objective": "median"}, r"'objective' parameter of DeepPbRL must be a str among"),
        ({"alpha": 0.0}, r"'alpha' .* a float in \(0, 1\]. Got 0.0"),
        ({"n_trajectories": 3}, r"'n_trajectories' .* must be even"),
        ({"alpha": 0.1, "cvar_estimator": "likelihood_ratio"},
         r"at least 2 trajectories in the alpha-tail .* n_trajectories >= 12 "),
        ({"env_kwargs": {"horizon": 7}}, r"'env_kwargs' .* sets horizon=7, but the agent's own "
                                         r"'horizon' is 20"),
        ({"policy_hidden": (0,)}, r"'policy_hidden' .* tuple of positive ints"),
        ({"reward_hidden": [8]}, r"'reward_hidden' .* an instance of tuple"),
        ({"vectorization": "threads"}, r"'vectorization'"),
        ({"teacher_mistake_prob": 0.7}, r"'teacher_mistake_prob' .* \[0, 0.5\]"),
        ({"confidence_radius": -1.0}, r"'confidence_radius'"),
        ({"seed": -1}, r"'seed'"),
    ],
)
def test_bad_parameters_raise_before_numerics(kwargs, match):
    with pytest.raises((InvalidParameterError, TypeError), match=match):
        DeepPbRL(**{**TINY, **kwargs}).learn(1)


def test_act_before_learn_raises():
    with pytest.raises(InvalidParameterError, match="has not learned yet"):
        DeepPbRL().act(np.zeros(17), 0)


def test_missing_torch_gives_install_hint(monkeypatch):
    import riskrl.agents

    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` now raises ImportError
    assert riskrl.agents.DeepPbRL is DeepPbRL  # importing the module does not need torch
    with pytest.raises(MissingDependencyError, match=r'pip install "riskrl\[torch\]"'):
        DeepPbRL(**TINY).learn(1)


def test_reproduction_pipeline_writes_its_outputs(tmp_path, monkeypatch, capsys):
    from riskrl.experiments.reproductions import halfcheetah

    tiny = {"seeds": [0], "pretrain_iterations": 1, "finetune_iterations": 1,
            "eval_episodes": 3, "pretrain_budget": 4, "finetune_budget": 4,
            "finetune_learning_rate": 0.003,
            "agent": {"horizon": 10, "n_trajectories": 20, "queries_per_iteration": 4,
                      "reward_epochs": 5}}
    monkeypatch.setattr(halfcheetah, "QUICK", tiny)
    table = halfcheetah.reproduce(tmp_path, quick=True, seeds=[5], progress=False)
    assert list(table["learner"]) == list(halfcheetah.LEARNERS)
    assert {"mean", "cvar_0.1", "penalty_fraction"} <= set(table.columns)
    for name in ("results.parquet", "curves.parquet", "table.md", "learning_curves.png",
                 "penalty_curves.png", "return_histogram.png", "meta.json"):
        assert (tmp_path / name).stat().st_size > 0
    import pandas as pd

    results = pd.read_parquet(tmp_path / "results.parquet")
    assert len(results) == 2 * 3 and set(results["seed"]) == {5}
    curves = pd.read_parquet(tmp_path / "curves.parquet")
    assert len(curves) == 2 * 2 and curves["queries"].max() == 8  # equal budgets, both used
    pre = curves[curves["phase"] == "pretrain"]
    assert pre.groupby("learner")["return"].first().nunique() == 1  # shared pre-training
    # CVaR_0.1 of 3 episodes is the worst one, and the table's mean is the episodes' mean.
    for label, grp in results.groupby("learner"):
        row = table[table["learner"] == label].iloc[0]
        assert row["cvar_0.1"] == pytest.approx(grp["return"].min())
        assert row["mean"] == pytest.approx(grp["return"].mean())
    assert "risk-aware" in capsys.readouterr().out


def test_soft_risk_schedule_goes_from_the_mean_to_alpha():
    agent = DeepPbRL(alpha=0.1, soft_risk_iterations=4)
    np.testing.assert_allclose([agent._alpha_at(k) for k in range(6)],
                               [1.0, 0.775, 0.55, 0.325, 0.1, 0.1])
    assert DeepPbRL(alpha=0.1)._alpha_at(0) == 0.1
    history = DeepPbRL(seed=0, soft_risk_iterations=2, **TINY).learn(3)
    np.testing.assert_allclose(history.extra["alpha"], [1.0, 0.75, 0.5])


def test_check_agent_parameter_contract():
    """The shared conformance checks that do not assume discrete actions."""
    import gymnasium

    from riskrl.agents.checks import check_agent

    env = gymnasium.make("riskrl/RiskyHalfCheetah-v0", horizon=10)
    check_agent(lambda e, seed: DeepPbRL(e, seed=seed, **TINY), env, n_episodes=1,
                checks=["parameters", "invalid_parameters", "not_fitted"])
    env.close()


def test_env_instance_kwargs_survive_save_and_load(tmp_path):
    """An env passed as an instance is saved by id *and* its own kwargs: the loaded agent
    evaluates on the same env (here one whose risk event pays +50 at every step)."""
    import gymnasium

    from riskrl.envs.halfcheetah import RiskyHalfCheetahEnv

    env = gymnasium.make("riskrl/RiskyHalfCheetah-v0", risk_penalty=50.0, risk_prob=1.0,
                         risk_velocity=-100.0)
    agent = DeepPbRL(env_id=env, seed=1, **TINY)
    agent.learn(1)
    agent.save(tmp_path / "agent")
    loaded = DeepPbRL.load(tmp_path / "agent")
    assert loaded.env_id == "riskrl/RiskyHalfCheetah-v0"
    assert loaded._env_spec()[1] == agent._env_spec()[1]
    assert loaded._env_spec()[1]["risk_penalty"] == 50.0
    np.testing.assert_array_equal(loaded.evaluate(2)["return"], agent.evaluate(2)["return"])
    with pytest.raises(InvalidParameterError, match="has no spec"):
        DeepPbRL(env_id=RiskyHalfCheetahEnv(horizon=20), **TINY).learn(1)


def test_action_box_other_than_unit_is_refused():
    """The policy acts in [-1, 1]^d (clipped): an env with another box (Pendulum's [-2, 2])
    used to get actions that used half its range, or left it (Humanoid's [-0.4, 0.4])."""
    with pytest.raises(InvalidParameterError, match=r"acts in the box \[-1, 1\]\^d; 'Pendulum-v1' has"):
        DeepPbRL(env_id="Pendulum-v1", seed=0, **TINY).learn(1)


@pytest.mark.parametrize("seed", [1.5, True, -1, "3"])
def test_evaluate_seed_is_validated(seed):
    agent = DeepPbRL(seed=0, **TINY)
    agent.learn(1)
    with pytest.raises((InvalidParameterError, TypeError), match=r"'seed' parameter of DeepPbRL.evaluate"):
        agent.evaluate(2, seed=seed)


@pytest.mark.parametrize("sums", [np.ones((2, 4)), np.ones(5), np.full((1, 5), np.nan)])
def test_reward_checks_its_sums(sums):
    agent = DeepPbRL(seed=0, **TINY)
    agent.learn(1)
    with pytest.raises(InvalidParameterError, match=r"'sums' of DeepPbRL.reward .* shape \(n, 5\)"):
        agent.reward(sums)


def _iteration_rng(seed: int, stream: int, k: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(stream, k)))


def test_teacher_draws_from_its_own_stream(monkeypatch):
    """Iteration k's teacher gets a fresh generator of stream (2, k), not the perturbation /
    query stream (1, k) that drew eps and the rollout seeds."""
    import riskrl.agents.deep_pbrl as module

    real = module.make_teacher
    seen = []

    def spy(temperature, mistake_prob, rng):
        seen.append(rng.bit_generator.state)
        return real(temperature, mistake_prob, rng)

    monkeypatch.setattr(module, "make_teacher", spy)
    agent = DeepPbRL(seed=5, **TINY)
    agent.learn(2)
    assert seen == [_iteration_rng(5, 2, k).bit_generator.state for k in range(2)]
    assert seen[0] != _iteration_rng(5, 1, 0).bit_generator.state


def test_mirrored_perturbations_share_their_env_seeds(monkeypatch):
    """Antithetic pairs (+eps, -eps) are rolled out with the same env seeds (common random
    numbers): seeds [s1, s2, s1, s2], drawn from stream (1, k) after eps."""
    import riskrl.agents.deep_pbrl as module

    real = module.rollout
    seen = []

    def spy(venv, params, seeds, *args):
        seen.append((np.array(params), np.array(seeds)))
        return real(venv, params, seeds, *args)

    monkeypatch.setattr(module, "rollout", spy)
    agent = DeepPbRL(seed=7, **TINY)
    agent.learn(1)
    ((params, seeds),) = seen
    rng = _iteration_rng(7, 1, 0)
    half = rng.standard_normal((2, params.shape[1]))
    expected = rng.integers(0, 2**31 - 1, size=2)
    assert seeds.tolist() == [*expected.tolist(), *expected.tolist()]
    assert len(set(seeds.tolist())) == 2
    centre = params.mean(axis=0)  # +eps and -eps average to the policy mean
    np.testing.assert_allclose(params[:2] - centre, -(params[2:] - centre), atol=1e-12)
    np.testing.assert_allclose((params[:2] - centre) / agent.noise_std, half, atol=1e-9)


def test_d_optimal_selection_never_repeats_a_pair():
    """One dominant direction: the widest pair stays widest after its rank-one update, so
    only the mask of chosen pairs stops it from being picked again."""
    agent = DeepPbRL(seed=0, **TINY)
    agent.pref_x1_ = np.zeros((0, 1))
    agent.pref_x2_ = np.zeros((0, 1))
    phi = np.array([[0.0], [10.0], [0.5]])
    pairs = agent._select_pairs(phi, 3, np.random.default_rng(0))
    assert pairs.tolist() == [[0, 1], [1, 2], [0, 2]]
    phi = np.random.default_rng(1).normal(size=(5, 2)) * [[10.0, 0.1]]
    pairs = agent._select_pairs(phi, 10, np.random.default_rng(0))
    every = [tuple(p) for p in np.transpose(np.triu_indices(5, k=1)).tolist()]
    assert sorted(map(tuple, pairs.tolist())) == every


def test_the_pathwise_estimator_takes_a_single_tail_pair():
    """ceil(alpha n) >= 2 is Tamar's requirement (with one tail trajectory its weights R - VaR
    vanish); the pathwise estimator uses the tail of the pair means, and one pair suffices:
    alpha = 0.1 with 4 trajectories learns and moves the policy."""
    agent = DeepPbRL(**{**TINY, "alpha": 0.1})
    start = None
    agent.learn(1)
    start = agent.policy_mean_.copy()
    agent.learn(1)
    assert np.isfinite(agent.policy_mean_).all() and not np.array_equal(start, agent.policy_mean_)
    DeepPbRL(**{**TINY, "env_kwargs": {"horizon": 20}})._validate_params()  # (the same: fine)


@pytest.mark.parametrize(("change", "match"), [
    ({"policy_hidden": (4,)}, r"'policy_hidden' is \(4,\), but the trained policy's"),
    # 108 parameters also divide as a (5,)-network with 3 actions: the layout alone missed it
    ({"policy_hidden": (5,)}, r"'policy_hidden' is \(5,\), but the trained policy's"),
    ({"reward_hidden": (8,)}, r"'reward_hidden' is \(8,\), but the trained reward model's"),
    ({"features": "kinematic"}, r"'features' is 'kinematic' .* trained on 5"),
])
def test_shape_parameters_cannot_change_after_learn(change, match):
    """set_params after learn: a new network shape or feature set does not fit the trained
    arrays (policy_hidden=(4,) read 108 parameters as a 4-unit network with 7 actions on a
    6-dim env; reward_hidden and features failed later with raw torch/numpy errors). learn,
    act and save refuse it, naming the parameter."""
    agent = DeepPbRL(seed=0, **TINY)
    agent.learn(1)
    obs = np.zeros(len(agent.obs_mean_))
    agent.set_params(**change)
    for call in (lambda: agent.learn(1), lambda: agent.act(obs), lambda: agent.evaluate(1),
                 lambda: agent.save("/nonexistent/never-written")):
        with pytest.raises(InvalidParameterError, match=match):
            call()


def test_a_different_env_after_learn_is_refused():
    agent = DeepPbRL(seed=0, **TINY)
    agent.learn(1)
    agent.set_params(env_kwargs={"exclude_current_positions_from_observation": False})
    for call in (lambda: agent.learn(1), lambda: agent.evaluate(1)):
        with pytest.raises(InvalidParameterError, match=r"dimensions \(18, 6\), but the agent "
                                                        r"was trained on \(17, 6\)"):
            call()


class _Line(__import__("gymnasium").Env):
    """A 1-D continuous env of a user's own: x += a, reward a - 0.1 a^2, ``horizon`` steps."""

    def __init__(self, horizon=10, velocity=True):
        from gymnasium import spaces

        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.horizon, self.velocity = horizon, velocity

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.x = 0, float(self.np_random.normal())
        return np.array([self.x, 0.0]), {}

    def step(self, action):
        v = float(np.asarray(action).ravel()[0])
        self.x += v
        self.t += 1
        info = {"x_velocity": v} if self.velocity else {}
        return (np.array([self.x, self.t / self.horizon]), v - 0.1 * v * v, False,
                self.t >= self.horizon, info)


def test_a_users_own_env_horizon_and_velocity_are_checked(tmp_path):
    """An env of one's own made with horizon 7 under horizon=10 learned, saved env_kwargs
    horizon=7, and the loaded agent could not learn ('env_kwargs sets horizon=7 ...'); the
    advice 'set the horizon parameter instead' was wrong for such envs; an env without
    info['x_velocity'] trained on zero features silently."""
    import warnings

    import gymnasium

    gymnasium.register("riskrl_test/Line-v0", entry_point=_Line)
    gymnasium.register("riskrl_test/NoVel-v0", entry_point=_Line, kwargs={"velocity": False})
    try:
        tiny = {**TINY, "horizon": 10}
        env = gymnasium.make("riskrl_test/Line-v0", horizon=7)
        with pytest.raises(InvalidParameterError, match=r"was made with horizon=7, but the "
                                                        r"agent's own 'horizon' is 10: .* pass "
                                                        r"horizon=7"):
            DeepPbRL(env, **tiny)
        agent = DeepPbRL(env, **{**tiny, "horizon": 7})
        agent.learn(1)
        agent.save(tmp_path / "a")
        DeepPbRL.load(tmp_path / "a").learn(1)  # (it refused before)
        with pytest.raises(InvalidParameterError, match=r"does not set the horizon of an env "
                                                        r"that is not riskrl's: make them agree"):
            DeepPbRL("riskrl_test/Line-v0", env_kwargs={"horizon": 5}, **tiny)
        with pytest.warns(UserWarning, match=r"reports no info\['x_velocity'\]"):
            DeepPbRL("riskrl_test/NoVel-v0", **tiny).learn(1)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            DeepPbRL("riskrl_test/Line-v0", **tiny).learn(1)
    finally:
        for name in ("riskrl_test/Line-v0", "riskrl_test/NoVel-v0"):
            gymnasium.registry.pop(name, None)


def test_reward_loss_after_a_rollback_is_the_kept_models():
    """After a rollback reward_loss described the discarded fit (0.0022 against the kept
    model's 0.029 in the audit's case)."""
    from riskrl.agents._deep_torch import preference_loss

    agent = DeepPbRL(seed=0, rollback=True, confidence_radius=1e-12, **TINY)
    history = agent.learn(3)
    assert history.extra["rolled_back"][-1] == 1.0
    kept = preference_loss(agent.reward_model_, agent.pref_x1_, agent.pref_x2_,
                           agent.pref_labels_)
    z = agent.reward(np.zeros((1, 5)))  # (a finite reward model)
    assert np.isfinite(z).all()
    # an independent re-derivation of the Bradley-Terry loss in numpy
    d = predict(agent.reward_model_, agent.pref_x1_) - predict(agent.reward_model_, agent.pref_x2_)
    want = np.logaddexp(0.0, -(2.0 * agent.pref_labels_ - 1.0) * d).mean()
    assert history.extra["reward_loss"][-1] == pytest.approx(want, rel=1e-12) == kept


def test_evaluate_runs_the_policy_act_returns():
    """evaluate stepped the policy's float64 actions, act returns float32: their returns
    differed by up to 1.2e-2 after a few steps."""
    import gymnasium

    agent = DeepPbRL(seed=0, **TINY)
    agent.learn(2)
    got = agent.evaluate(3, seed=7)["return"]
    seeds = np.random.SeedSequence(7).generate_state(3)
    env = gymnasium.make("riskrl/RiskyHalfCheetah-v0", horizon=TINY["horizon"])
    for i, s in enumerate(seeds):
        obs, _ = env.reset(seed=int(s))
        total = 0.0
        for step in range(TINY["horizon"]):
            obs, r, term, trunc, _ = env.step(agent.act(obs, step))
            total += r
            if term or trunc:
                break
        assert got[i] == total
    with pytest.raises(InvalidParameterError, match=r"'step' parameter of DeepPbRL.act"):
        agent.act(obs, -1)
    # a stationary policy: any step, also past the training horizon, gives the same action
    np.testing.assert_array_equal(agent.act(obs, 10 * TINY["horizon"]), agent.act(obs, 0))


def test_unknown_env_id_and_the_likelihood_ratio_hint():
    with pytest.raises(InvalidParameterError, match=r"'env_id' parameter of DeepPbRL must be a "
                                                    r"registered Gymnasium id .* Got "
                                                    r"'riskrl/Nope-v0'"):
        DeepPbRL(env_id="riskrl/Nope-v0", **TINY).learn(1)
    # ceil(0.3 n) >= 2 first holds for n = 4 (the hint said ceil(2 / 0.3) = 7, which is odd
    # and refused)
    with pytest.raises(InvalidParameterError, match=r"use n_trajectories >= 4 "):
        DeepPbRL(**{**TINY, "alpha": 0.3, "n_trajectories": 2,
                    "cvar_estimator": "likelihood_ratio"}).learn(1)
    DeepPbRL(**{**TINY, "alpha": 0.3, "n_trajectories": 4,
                "cvar_estimator": "likelihood_ratio"})._validate_params()
    from riskrl.agents.deep_pbrl import _fewest_for_two_tail

    for alpha in (1.0, 0.5, 0.3, 0.25, 0.1, 0.07, 1e-3):  # against a direct search
        want = next(n for n in range(2, 10**6, 2) if np.ceil(alpha * n - 1e-12) >= 2)
        assert _fewest_for_two_tail(alpha) == want
    # closed form: the loop it replaced hung at alpha = 1e-300
    n = _fewest_for_two_tail(1e-300)
    assert np.ceil(1e-300 * n - 1e-12) >= 2 and n % 2 == 0


def test_check_env_id_sees_through_module_prefixes_and_names_the_space():
    """'module:id' got past the check by id (and failed later with the old message)."""
    import gymnasium

    with pytest.raises(InvalidParameterError, match=r"has a Discrete action space"):
        DeepPbRL.check_env_id("riskrl.envs:riskrl/RobotNavigation-v0")
    DeepPbRL.check_env_id("riskrl.envs:riskrl/RiskyHalfCheetah-v0")  # accepted
    env = gymnasium.make("riskrl/TabularMDP-v0")
    with pytest.raises(InvalidParameterError, match=r"has a Discrete action space"):
        DeepPbRL(env_id=env, **TINY)._validate_params()
