"""riskrl.experiments.evaluation: closed forms, brute force and independent re-derivations."""

from __future__ import annotations

import gymnasium
import numpy as np
import pandas as pd
import pytest
from scipy import stats

from riskrl.errors import InvalidParameterError
from riskrl.experiments.evaluation import (
    evaluate_policy,
    format_table,
    summarize_returns,
    summary_table,
    t_interval,
)


def brute_cvar(x: np.ndarray, alpha: float) -> float:
    """CVaR_alpha = sup_b b - E[(b - Z)^+]/alpha; the sup is attained at an atom."""
    x = np.asarray(x, dtype=float)
    return max(b - np.mean(np.maximum(b - x, 0.0)) / alpha for b in x)


class CoinEnv(gymnasium.Env):
    """Horizon 3; reward = U(0, 1) draw from np_random + action; records the steps seen."""

    horizon = 3

    def __init__(self):
        self.observation_space = gymnasium.spaces.Discrete(4)
        self.action_space = gymnasium.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return 0, {}

    def step(self, action):
        self.t += 1
        reward = float(self.np_random.random()) + float(action)
        return self.t, reward, False, self.t >= 3, {"t": self.t, "last": reward}


def test_summarize_returns_closed_form():
    s = summarize_returns(np.arange(1.0, 11.0))
    assert s["n"] == 10
    assert s["mean"] == pytest.approx(5.5)
    assert s["std"] == pytest.approx(np.std(np.arange(1, 11), ddof=1))
    # lowest 10%, 5%: the atom 1; lowest 25% = 2.5 atoms: (1 + 2 + 0.5 * 3) / 2.5
    assert s["cvar_0.05"] == pytest.approx(1.0)
    assert s["cvar_0.1"] == pytest.approx(1.0)
    assert s["cvar_0.25"] == pytest.approx(1.8)
    assert (s["min"], s["max"]) == (1.0, 10.0)


def test_summarize_returns_matches_brute_force():
    x = np.random.default_rng(3).normal(size=37)
    s = summarize_returns(x)
    for a in (0.05, 0.1, 0.25):
        assert s[f"cvar_{a:g}"] == pytest.approx(brute_cvar(x, a), abs=1e-12)
    assert s["cvar_0.05"] <= s["cvar_0.1"] <= s["cvar_0.25"] <= s["mean"]


@pytest.mark.parametrize("bad", [[], [[1.0, 2.0]], [1.0, np.nan], [np.inf]])
def test_summarize_returns_rejects_bad_input(bad):
    with pytest.raises(InvalidParameterError, match="returns"):
        summarize_returns(bad)


def test_evaluate_policy_rederived_and_seeded():
    env = CoinEnv()
    steps = []

    def act(obs, step):
        steps.append(step)
        return step % 2

    out = evaluate_policy(env, act, 5, seed=11)
    words = np.random.SeedSequence(11).generate_state(5, dtype=np.uint32)
    # Gymnasium seeds np_random as Generator(PCG64(SeedSequence(seed))) = default_rng(seed)
    expected = [np.random.default_rng(int(w)).random(3).sum() + 1.0 for w in words]
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-12)
    assert steps == [0, 1, 2] * 5
    np.testing.assert_array_equal(out, evaluate_policy(env, lambda o, s: s % 2, 5, seed=11))
    assert not np.allclose(out, evaluate_policy(env, lambda o, s: s % 2, 5, seed=12))
    scored = evaluate_policy(env, lambda o, s: 0, 3, seed=11, score=lambda r, info: info["t"])
    np.testing.assert_array_equal(scored, [3.0, 3.0, 3.0])
    # SPEC §6: the default is larger than the papers' 50 and 100 episodes
    default = evaluate_policy(env, lambda o, s: s % 2, seed=11)
    assert default.shape == (1000,)
    np.testing.assert_array_equal(default[:5], out)


def test_evaluate_policy_max_steps_and_validation():
    env = CoinEnv()
    capped = evaluate_policy(env, lambda o, s: 1, 4, seed=0, max_steps=1)
    words = np.random.SeedSequence(0).generate_state(4, dtype=np.uint32)
    np.testing.assert_allclose(capped, [np.random.default_rng(int(w)).random() + 1 for w in words])
    with pytest.raises(InvalidParameterError, match="'n_episodes'"):
        evaluate_policy(env, lambda o, s: 0, 0)
    with pytest.raises(InvalidParameterError, match="'act'"):
        evaluate_policy(env, "not callable", 2)
    with pytest.raises(InvalidParameterError, match=r"'seed' parameter of evaluate_policy must "
                                                    r"be an int in \[0, inf\).*Got -1"):
        evaluate_policy(env, lambda o, s: 0, 2, seed=-1)


def _frame() -> pd.DataFrame:
    rng = np.random.default_rng(0)
    rows = []
    for algo, shift in (("a", 0.0), ("b", 1.0)):
        for seed in (0, 1, 2):
            for ep in range(7):
                rows.append({"algo": algo, "seed": seed, "episode": ep,
                             "return": rng.normal(shift, 1.0)})
    return pd.DataFrame(rows)


def test_summary_table_against_independent_computation():
    frame = _frame()
    table = summary_table(frame, by=["algo"])
    assert list(table["algo"]) == ["a", "b"]
    for _, row in table.iterrows():
        grp = frame[frame["algo"] == row["algo"]]
        per_seed = [g["return"].to_numpy() for _, g in grp.groupby("seed")]
        for name, f in (("mean", np.mean), ("cvar_0.1", lambda v: brute_cvar(v, 0.1)),
                        ("min", np.min)):
            vals = np.array([f(v) for v in per_seed])
            lo, hi = stats.t.interval(0.95, len(vals) - 1, loc=vals.mean(),
                                      scale=stats.sem(vals))
            assert row[name] == pytest.approx(vals.mean(), abs=1e-12)
            assert row[f"{name}_lo"] == pytest.approx(lo, abs=1e-10)
            assert row[f"{name}_hi"] == pytest.approx(hi, abs=1e-10)
        assert row["n_seeds"] == 3
    text = format_table(table)
    first = table.iloc[0]
    assert f"{first['mean']:.3f} [{first['mean_lo']:.3f}, {first['mean_hi']:.3f}]" in text


def test_summary_table_one_seed_has_nan_interval_and_errors():
    frame = _frame()
    one = summary_table(frame[frame["seed"] == 0], by=["algo"], alpha=0.25)
    assert one["n_seeds"].tolist() == [1, 1]
    assert one["cvar_0.25_lo"].isna().all()
    assert "[" not in format_table(one).splitlines()[2]
    with pytest.raises(InvalidParameterError, match="replication"):
        summary_table(frame, by=["seed"])
    with pytest.raises(InvalidParameterError, match="not in the frame"):
        summary_table(frame, by=["risk"])
    with pytest.raises(InvalidParameterError, match="'alpha'"):
        summary_table(frame, by=["algo"], alpha=1.5)


def test_t_interval_matches_scipy():
    x = np.random.default_rng(1).normal(size=(6, 4))
    mean, lo, hi = t_interval(x, 0.9)
    ref_lo, ref_hi = stats.t.interval(0.9, 5, loc=x.mean(0), scale=stats.sem(x, axis=0))
    np.testing.assert_allclose(mean, x.mean(0))
    np.testing.assert_allclose(lo, ref_lo)
    np.testing.assert_allclose(hi, ref_hi)


def test_trajectory_score_sees_every_observation_and_action():
    """trajectory_score gets the reset observation and the 3 next ones, and the 3 actions;
    its value replaces the return (the return is still summed from the same episode)."""
    seen = []

    def score(observations, actions):
        seen.append((observations.tolist(), actions.tolist()))
        return float(10 * observations.sum() + actions.sum())

    act = lambda obs, step: step % 2  # noqa: E731
    got = evaluate_policy(CoinEnv(), act, 3, seed=4, trajectory_score=score)
    assert seen == [([0, 1, 2, 3], [0, 1, 0])] * 3
    np.testing.assert_array_equal(got, [61.0] * 3)
    # the plain return of the same episodes is unchanged by the option
    plain = evaluate_policy(CoinEnv(), act, 3, seed=4)
    assert not np.allclose(plain, got) and np.all((plain > 1) & (plain < 4))


@pytest.mark.parametrize("kwargs, match", [
    ({"trajectory_score": 3}, "'trajectory_score' parameter of evaluate_policy must be a "
                              "callable or None"),
    ({"score": "wealth"}, "'score' parameter of evaluate_policy must be a callable"),
    ({"score": lambda r, i: r, "trajectory_score": lambda s, a: 0.0}, "not both"),
])
def test_score_options_are_checked(kwargs, match):
    with pytest.raises(InvalidParameterError, match=match):
        evaluate_policy(CoinEnv(), lambda o, s: 0, 2, **kwargs)


@pytest.mark.parametrize("bad", [7, -1, 2, True, 1.0, np.array([0, 1]), "1", None])
def test_evaluate_policy_refuses_an_action_outside_a_discrete_space(bad):
    """CoinEnv does not check its actions: 7 was played (reward + 7) without a word."""
    env = CoinEnv()
    with pytest.raises(InvalidParameterError, match=r"returned the action .* at step 1 of "
                                                    r"episode 0: .* must be an int in \[0, 1\]"):
        evaluate_policy(env, lambda o, s: bad if s == 1 else 0, 2, seed=0)
    for good in (1, np.int64(1), np.array(1), np.uint8(1)):
        out = evaluate_policy(env, lambda o, s, g=good: g, 2, seed=0)
        np.testing.assert_array_equal(out, evaluate_policy(env, lambda o, s: 1, 2, seed=0))
