"""riskrl/ForexTrading-v0: data, reward arithmetic, determinism, errors and the k-NN simulator."""

from __future__ import annotations

import csv
import warnings
from datetime import datetime

import gymnasium
import numpy as np
import pandas as pd
import pytest
from gymnasium.utils.env_checker import check_env
from scipy import stats

import riskrl  # noqa: F401  (registers the environments)
from riskrl.envs._forex_data import csv_path
from riskrl.envs.forex import ForexTradingEnv
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

W = 12  # default window
FEE = 1e-4  # default fee


@pytest.fixture(scope="module")
def raw():
    """The CSV read independently of riskrl (csv module + strptime, day-first)."""
    with open(csv_path(), newline="") as fh:
        rows = list(csv.DictReader(fh))
    times = [datetime.strptime(r["Time"], "%d.%m.%Y %H:%M:%S.%f") for r in rows]
    close = np.array([float(r["Close"]) for r in rows])
    volume = np.array([float(r["Volume"]) for r in rows])
    return rows, pd.DatetimeIndex(times), close, volume


@pytest.fixture(scope="module")
def train_env():
    return ForexTradingEnv(split="train")


def _train_features(raw):
    """Independent re-derivation of the normalised features of the training split."""
    _, times, close, volume = raw
    n = int(np.sum(times < pd.Timestamp("2017-10-01")))
    c, v = close[:n], volume[:n]
    r = np.log(c[1:] / c[:-1])
    u = np.log(v[1:])
    z_r = np.r_[np.nan, (r - r.mean()) / r.std()]
    z_v = np.r_[np.nan, (u - u.mean()) / u.std()]
    return c, z_r, z_v, (r.mean(), r.std(), u.mean(), u.std())


# --------------------------------------------------------------------------- API and data
@pytest.mark.parametrize("split", ["train", "test"])
def test_check_env_passes(split):
    env = gymnasium.make("riskrl/ForexTrading-v0", split=split)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        check_env(env.unwrapped)
    assert env.unwrapped.horizon == 48
    assert env.unwrapped.observation_space.shape == (1 + 2 * W,)


def test_data_rows_and_day_first_dates(raw):
    rows, times, close, _ = raw
    env_train, env_test = ForexTradingEnv(split="train"), ForexTradingEnv(split="test")
    data = pd.concat([env_train.data, env_test.data])
    assert len(rows) == len(data) == 6225
    assert isinstance(env_train.data.index, pd.DatetimeIndex)
    assert list(data.columns) == ["Open", "High", "Low", "Close", "Volume"]
    # "02.01.2017 00:00" is 2 January (day-first), "13.01.2017 10:00" cannot be month-first.
    assert data.index[0] == pd.Timestamp("2017-01-01 22:00")
    assert data.index[2] == pd.Timestamp("2017-01-02 00:00")
    assert data.loc[pd.Timestamp("2017-01-13 10:00"), "Close"] == 1.06443
    assert data.index[-1] == pd.Timestamp("2017-12-29 21:00")
    months = pd.Series([int(r["Time"].split(".")[1]) for r in rows]).value_counts().sort_index()
    assert (data.index.month.value_counts().sort_index() == months).all()
    assert (data.index == times).all() and np.array_equal(data["Close"].to_numpy(), close)


def test_train_test_split_by_date():
    train, test = ForexTradingEnv(split="train").data, ForexTradingEnv(split="test").data
    assert (len(train), len(test)) == (4680, 1545)
    assert train.index.max() < pd.Timestamp("2017-10-01") <= test.index.min()
    assert set(train.index.month) == set(range(1, 10)) and set(test.index.month) == {10, 11, 12}
    assert train.index.intersection(test.index).empty


def test_observation_uses_training_statistics(raw):
    c, z_r, z_v, (r_mean, r_std, u_mean, u_std) = _train_features(raw)
    env = ForexTradingEnv(split="train")
    obs, _ = env.reset(options={"start": 100, "position": -1})
    assert obs[0] == -1.0
    np.testing.assert_allclose(obs[1 : W + 1], z_r[89:101], rtol=0, atol=1e-9)
    np.testing.assert_allclose(obs[W + 1 :], z_v[89:101], rtol=0, atol=1e-9)
    # The test split is normalised with the TRAINING statistics (no leakage).
    test = ForexTradingEnv(split="test")
    obs, info = test.reset(options={"start": 50})
    tc, tv = test.data["Close"].to_numpy(), test.data["Volume"].to_numpy()
    assert info["price"] == tc[50]
    np.testing.assert_allclose(obs[W], (np.log(tc[50] / tc[49]) - r_mean) / r_std, atol=1e-9)
    np.testing.assert_allclose(obs[2 * W], (np.log(tv[50]) - u_mean) / u_std, atol=1e-9)


# --------------------------------------------------------------------------- reward, episode
def test_reward_long_then_short_with_fee():
    env = ForexTradingEnv(split="train")
    _, info = env.reset(options={"start": 12})  # 2017-01-02 10:00, close 1.04815, flat
    assert info["time"] == pd.Timestamp("2017-01-02 10:00") and info["price"] == 1.04815
    _, r1, term, trunc, info1 = env.step(1)  # open long: fee on 1 unit
    _, r2, _, _, info2 = env.step(0)  # flip to short: fee on 2 units
    _, r3, _, _, info3 = env.step(0)  # stay short: no fee
    assert r1 == pytest.approx((1 - 1.04815 / 1.04790) - 1e-4, abs=1e-15)
    assert r2 == pytest.approx(-(1 - 1.04790 / 1.04663) - 2e-4, abs=1e-15)
    assert r3 == pytest.approx(-(1 - 1.04663 / 1.04666), abs=1e-15)
    assert r2 == pytest.approx(0.0010134, abs=1e-7)  # the short gained 12.7 pips
    assert (term, trunc) == (False, False)
    assert (info1["position"], info2["position"], info3["position"]) == (1, -1, -1)
    assert info3["wealth"] == pytest.approx(1 + r1 + r2 + r3, abs=1e-15)


def test_horizon_truncation_and_wealth():
    env = ForexTradingEnv(split="test", horizon=5)
    env.reset(seed=3)
    rewards = []
    for k in range(5):
        _, r, term, trunc, info = env.step(k % 2)
        rewards.append(r)
        assert not term and trunc == (k == 4)
    assert info["wealth"] == pytest.approx(1 + sum(rewards), abs=1e-15)
    with pytest.raises(gymnasium.error.ResetNeeded, match="reset"):
        env.step(0)


def test_reward_bounds_hold_and_are_tight():
    for split in ("train", "test"):
        env = ForexTradingEnv(split=split, fee=FEE)
        g = 1 - env.data["Close"].to_numpy()[:-1] / env.data["Close"].to_numpy()[1:]
        lo, hi = env.reward_bounds
        assert np.all(np.abs(g) <= hi) and lo == pytest.approx(-hi - 2 * FEE)
    all_g = [
        1 - d[:-1] / d[1:]
        for d in (ForexTradingEnv(split=s).data["Close"].to_numpy() for s in ("train", "test"))
    ]
    assert hi == pytest.approx(max(np.abs(x).max() for x in all_g), rel=1e-12)


def test_seed_reproduces_episode_bit_for_bit():
    def rollout(seed):
        env = gymnasium.make("riskrl/ForexTrading-v0")
        obs, _ = env.reset(seed=seed)
        acts = np.random.default_rng(seed).integers(0, 2, size=48)
        out = [obs]
        rewards = []
        for a in acts:
            obs, r, *_ = env.step(int(a))
            out.append(obs)
            rewards.append(r)
        return np.array(out), np.array(rewards)

    o1, r1 = rollout(7)
    o2, r2 = rollout(7)
    o3, _ = rollout(8)
    assert np.array_equal(o1, o2) and np.array_equal(r1, r2)
    assert not np.array_equal(o1, o3)


def test_render_rgb_array():
    env = ForexTradingEnv(render_mode="rgb_array", horizon=6)
    env.reset(seed=0)
    for a in (1, 1, 0):
        env.step(a)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.std() > 0
    assert ForexTradingEnv().render() is None


# --------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("kwargs", "err", "match"),
    [
        ({"split": "tset"}, InvalidParameterError, "'split'.*Did you mean 'test'"),
        ({"horizon": 0}, InvalidParameterError, "'horizon'.*int in \\[1, inf\\)"),
        ({"horizon": 1540}, InvalidParameterError, "window \\+ horizon <= 1544"),
        ({"window": 2.5}, InvalidParameterError, "'window'.*Got 2.5"),
        ({"window": [12]}, InvalidParameterTypeError, "'window'"),
        ({"fee": -0.1}, InvalidParameterError, "'fee'.*Got -0.1"),
        ({"n_neighbors": 0}, InvalidParameterError, "'n_neighbors'"),
        ({"n_neighbors": 10**6}, InvalidParameterError, "at most the 4667 training windows"),
        ({"render_mode": "human"}, InvalidParameterError, "'render_mode'"),
        ({"lag_decay": 0.0}, InvalidParameterError, "'lag_decay'.*\\(0, 1\\]"),
        ({"lag_decay": 1.5}, InvalidParameterError, "'lag_decay'.*Got 1.5"),
    ],
)
def test_bad_parameters_raise(kwargs, err, match):
    with pytest.raises(err, match=match):
        ForexTradingEnv(**{"split": "test", **kwargs})


@pytest.mark.parametrize(
    ("action", "err"),
    [
        (2, InvalidParameterError),
        (-1, InvalidParameterError),
        (0.5, InvalidParameterTypeError),
        ("buy", InvalidParameterTypeError),
        (np.array([1, 0]), InvalidParameterTypeError),  # (np.array([1]) is one action)
        (True, InvalidParameterTypeError),
    ],
)
def test_bad_actions_raise(train_env, action, err):
    train_env.reset(seed=0)
    with pytest.raises(err, match="action of ForexTradingEnv"):
        train_env.step(action)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"start": 5}, "options\\['start'\\].*\\[12, 4631\\]"),
        ({"start": 4632}, "\\[12, 4631\\]"),
        ({"start": 20.0}, "must be an int"),
        ({"position": 2}, "-1, 0 or 1"),
        ({"stat": 20}, "unknown options \\['stat'\\]"),
    ],
)
def test_bad_reset_options_raise(train_env, options, match):
    with pytest.raises(InvalidParameterError, match=match):
        train_env.reset(options=options)


def test_bad_simulator_inputs_raise(train_env):
    obs, _ = train_env.reset(seed=0)
    good = obs[None]
    rng = np.random.default_rng(0)
    bad_pos = good.copy()
    bad_pos[0, 0] = 0.5
    nan = good.copy()
    nan[0, 3] = np.nan
    raw_vol = good.copy()
    raw_vol[0, -1] = 22.7  # an unnormalised log volume
    cases = [
        ((obs, [1], 2), "shape \\(N, 25\\)"),
        ((good[:, :-1], [1], 2), "shape \\(N, 25\\)"),
        ((nan, [1], 2), "finite"),
        ((raw_vol, [1], 2), "z-scores inside the observation space.*Got 22.7 in row 0, column 24"),
        ((bad_pos, [1], 2), "position \\(column 0\\).*Got 0.5"),
        ((good, [1, 0], 2), "actions.*shape \\(1,\\)"),
        ((good, [1.0], 2), "actions.*int array"),
        ((good, [2], 2), "0 \\(sell\\) or 1 \\(buy\\)"),
        ((good, [1], 0), r"'m'.*int in \[1, inf\)"),
    ]
    with pytest.raises(InvalidParameterTypeError, match="actions.*int array"):
        train_env.sample_transitions(good, np.array([1.0]), 2, rng)
    with pytest.raises(InvalidParameterTypeError, match="'m'"):
        train_env.sample_transitions(good, np.array([1]), "3", rng)
    with pytest.raises(InvalidParameterError, match=r"options\['position'\].*Got array"):
        train_env.reset(options={"position": np.array([1])})
    for args, match in cases:
        with pytest.raises((InvalidParameterError, InvalidParameterTypeError), match=match):
            train_env.sample_transitions(*args, rng)
    with pytest.raises(InvalidParameterError, match="'step'.*\\[0, 48\\)"):
        train_env.sample_transitions(good, [1], 2, rng, step=48)


# --------------------------------------------------------------------------- weak simulator
def _historical_states(env, starts, positions):
    out = []
    for t, p in zip(starts, positions):
        obs, _ = env.reset(options={"start": int(t), "position": int(p)})
        out.append(obs)
    return np.array(out)


def _window_states(z_r, z_v, ts, positions):
    """Observations built from the independently derived features at training bars ``ts``."""
    idx = np.asarray(ts)[:, None] + np.arange(-W + 1, 1)[None]
    return np.concatenate([np.asarray(positions, float)[:, None], z_r[idx], z_v[idx]], axis=1)


def test_simulator_k1_reproduces_history_exactly():
    env = ForexTradingEnv(split="train", n_neighbors=1)
    rng = np.random.default_rng(11)
    starts = rng.integers(env._first_start, env._last_start + 1, size=40)
    positions = rng.integers(-1, 2, size=40)
    actions = rng.integers(0, 2, size=40)
    states = _historical_states(env, starts, positions)
    nxt, rew, term = env.sample_transitions(states, actions, 3, rng, step=0)
    assert nxt.shape == (40, 3, 25) and rew.shape == (40, 3) and not term.any()
    for i, (t, p, a) in enumerate(zip(starts, positions, actions)):
        env.reset(options={"start": int(t), "position": int(p)})
        obs, r, *_ = env.step(int(a))
        assert np.array_equal(nxt[i], np.broadcast_to(obs, (3, 25)))
        assert np.all(rew[i] == r)


def test_simulator_draws_successors_of_the_k_nearest_windows(raw, train_env):
    c, z_r, z_v, _ = _train_features(raw)
    n = len(c)
    t_lib = np.arange(W, n - 1)
    idx = t_lib[:, None] + np.arange(-W + 1, 1)[None]
    keys = np.concatenate([z_r[idx], z_v[idx]], axis=1)
    rng = np.random.default_rng(5)
    # Off-history queries: historical windows of both splits, perturbed.
    states = np.concatenate(
        [
            _historical_states(ForexTradingEnv(split="test"), [30, 700], [1, 0]),
            _historical_states(train_env, [500], [-1]),
        ]
    )
    states[:, 1:] += rng.normal(scale=0.3, size=states[:, 1:].shape)
    actions = np.array([0, 1, 1])
    nxt, rew, _ = train_env.sample_transitions(states, actions, 400, rng)
    for i in range(len(states)):
        lag = np.r_[np.arange(W - 1, -1, -1), np.arange(W - 1, -1, -1)]  # 0 = newest bar
        d = np.sum(0.8**lag * (keys - states[i, 1:]) ** 2, axis=1)  # lag_decay=0.8
        nearest = t_lib[np.argsort(d)[:20]]
        succ = {(z_r[t + 1], z_v[t + 1]): t for t in nearest}
        drawn = {(a, b) for a, b in zip(nxt[i, :, W], nxt[i, :, 2 * W])}
        assert drawn == set(succ)  # every draw is a successor; all 20 neighbours get used
        q, p = 2.0 * actions[i] - 1, states[i, 0]
        for j in range(0, 400, 37):
            t = succ[(nxt[i, j, W], nxt[i, j, 2 * W])]
            assert rew[i, j] == pytest.approx(
                q * (1 - c[t] / c[t + 1]) - FEE * abs(q - p), abs=1e-15
            )
        assert np.all(nxt[i, :, 0] == q)
        assert np.array_equal(nxt[i, :, 1:W], np.broadcast_to(states[i, 2 : W + 1], (400, W - 1)))
        assert np.array_equal(
            nxt[i, :, W + 1 : 2 * W], np.broadcast_to(states[i, W + 2 :], (400, W - 1))
        )
        lo, hi = train_env.reward_bounds
        assert np.all((rew[i] >= lo) & (rew[i] <= hi))


def test_simulator_is_seeded_and_leaves_episode_untouched():
    a, b = ForexTradingEnv(), ForexTradingEnv()
    oa, _ = a.reset(seed=2)
    ob, _ = b.reset(seed=2)
    s = np.repeat(oa[None], 4, axis=0)
    out1 = a.sample_transitions(s, np.array([0, 1, 0, 1]), 6, np.random.default_rng(9))
    out2 = a.sample_transitions(s, np.array([0, 1, 0, 1]), 6, np.random.default_rng(9))
    out3 = a.sample_transitions(s, np.array([0, 1, 0, 1]), 6, np.random.default_rng(10))
    assert all(np.array_equal(x, y) for x, y in zip(out1, out2))  # memoised neighbours
    out4 = b.sample_transitions(s, np.array([0, 1, 0, 1]), 6, np.random.default_rng(9))
    assert all(np.array_equal(x, y) for x, y in zip(out1, out4))  # fresh env, empty memo
    assert not np.array_equal(out1[1], out3[1])
    ra, rb = a.step(1), b.step(1)
    assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4]
    assert ra[4]["wealth"] == rb[4]["wealth"]


def test_neighbour_memo_refills_when_full(monkeypatch):
    """When the memo is full it is cleared, and then every window of the batch is searched
    again (windows memoised earlier used to be missing: KeyError); results are the same as
    with an empty memo."""
    from riskrl.envs import forex

    monkeypatch.setattr(forex, "_CACHE_SIZE", 10)
    env, fresh = ForexTradingEnv(), ForexTradingEnv()
    states = np.array([env.reset(options={"start": t})[0] for t in range(12, 24)])
    env.sample_transitions(states[:8], np.ones(8, int), 2, np.random.default_rng(0))
    batch = np.concatenate([states[:4], states[8:], states[:2]])  # 4 seen, 4 new, repeats
    got = env.sample_transitions(batch, np.ones(10, int), 3, np.random.default_rng(1))
    assert len(env._nbr_cache) == 8  # cleared, then the batch's distinct windows
    want = fresh.sample_transitions(batch, np.ones(10, int), 3, np.random.default_rng(1))
    assert all(np.array_equal(x, y) for x, y in zip(got, want, strict=True))


def test_simulator_marginal_matches_training_returns(raw, train_env):
    _, z_r, z_v, _ = _train_features(raw)
    rng = np.random.default_rng(2024)
    starts = rng.integers(W, len(z_r) - 1, size=1500)
    states = _window_states(z_r, z_v, starts, rng.integers(-1, 2, size=1500))
    nxt, _, _ = train_env.sample_transitions(states, rng.integers(0, 2, size=1500), 1, rng)
    sim_r, sim_v = nxt[:, 0, W], nxt[:, 0, 2 * W]
    assert stats.ks_2samp(sim_r, z_r[1:]).pvalue > 0.01
    assert stats.ks_2samp(sim_v, z_v[1:]).pvalue > 0.01
    # The test has power: a 1.5x wider law or a shifted volume law is rejected.
    assert stats.ks_2samp(1.5 * sim_r, z_r[1:]).pvalue < 1e-3
    assert stats.ks_2samp(sim_v + 0.2, z_v[1:]).pvalue < 1e-3


def test_simulator_conditional_law_tracks_volatility_and_volume(raw, train_env):
    """From calm/turbulent and quiet/busy windows the draws follow the true successors.

    Groups: the bottom and top 20% of training windows by realised volatility (for the next
    |return|) and by the current log volume (for the next log volume). The k-NN bootstrap
    shrinks extreme states toward the mean (documented in docs/forex.md): group means agree
    within 0.1 (|return|) and 0.25 (log volume) z-units, and the simulated gap between the
    groups keeps at least 40% (|return|) and 70% (log volume) of the true one (measured over
    10 seeds: 0.50-0.64 and 0.87-0.88). An unconditional bootstrap fails (gaps near 0).
    """
    _, z_r, z_v, _ = _train_features(raw)
    t = np.arange(W, len(z_r) - 1)
    realised_vol = np.sqrt(np.mean(z_r[t[:, None] + np.arange(-W + 1, 1)] ** 2, axis=1))
    rng = np.random.default_rng(0)
    for feature, col, tol, keep in ((realised_vol, W, 0.1, 0.4), (z_v[t], 2 * W, 0.25, 0.7)):
        means = []
        for sel in (feature < np.quantile(feature, 0.2), feature > np.quantile(feature, 0.8)):
            ts = t[sel]
            states = _window_states(z_r, z_v, ts, np.zeros(len(ts)))
            nxt, _, _ = train_env.sample_transitions(states, np.ones(len(ts), dtype=int), 20, rng)
            sim, true = nxt[:, :, col], (z_r if col == W else z_v)[ts + 1]
            if col == W:
                sim, true = np.abs(sim), np.abs(true)
            assert abs(sim.mean() - true.mean()) < tol
            means.append((sim.mean(), true.mean()))
        (sim_lo, true_lo), (sim_hi, true_hi) = means
        assert sim_hi - sim_lo > keep * (true_hi - true_lo) > 0


def test_the_declared_bounds_are_set_by_training_bars():
    """reward_bounds and the observation box are taken over both splits (so that every test
    step lies within them); docs/forex.md says that on the 2017 data the training split alone
    gives the same numbers, so the test split changes no result. Checked here."""
    from riskrl.envs._forex_data import forex_features

    f = forex_features()
    train = f.splits["train"]
    z_train = np.r_[train.z_ret[1:], train.z_vol[1:]]
    assert f.max_abs_pnl == float(np.max(np.abs(train.pnl[1:])))
    assert (f.z_low, f.z_high) == (float(z_train.min()), float(z_train.max()))
    test = f.splits["test"]
    z_test = np.r_[test.z_ret[1:], test.z_vol[1:]]
    assert -5.5 < z_test.min() and z_test.max() < 4.5 and np.max(np.abs(test.pnl[1:])) < 0.005
