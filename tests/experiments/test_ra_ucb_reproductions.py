"""RA-UCB reproductions (navigation Fig. 2, forex Fig. 3): files, tables, re-derived numbers.

The quick forms run once per module (fixtures); every check re-derives a number from the
per-episode results or from the raw data rather than trusting the table.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from riskrl.errors import InvalidParameterError, InvalidParameterTypeError
from riskrl.experiments.reproductions import _ra_ucb_common as common
from riskrl.experiments.reproductions import ra_ucb_forex as fx
from riskrl.experiments.reproductions import ra_ucb_navigation as nav
from riskrl.risk import CVaR

NAV_FILES = ["fig2_histograms.png", "fig2_histograms_50.png", "planner_histograms.png",
             "routes.png", "results.parquet", "runs.parquet", "table.md", "table.csv",
             "table_50.md", "table_50.csv", "claims.md", "config.json"]
FX_FILES = ["fig3_histograms.png", "fig3_histograms_100.png", "beyond_histograms.png",
            "results.parquet", "runs.parquet", "table.md", "table.csv", "table_100.md",
            "table_train.md", "config.json"]
STAT_COLS = ["mean", "mean_lo", "mean_hi", "cvar_0.1", "cvar_0.1_lo", "cvar_0.1_hi", "min",
             "min_lo", "min_hi"]


@pytest.fixture(scope="module")
def nav_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("nav")
    return out, nav.reproduce(out, quick=True, progress=False)


@pytest.fixture(scope="module")
def fx_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fx")
    return out, fx.reproduce(out, quick=True, progress=False)


@pytest.mark.slow
def test_navigation_quick_outputs(nav_run):
    out, table = nav_run
    for name in NAV_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert list(table.columns[:3]) == ["algo", "risk", "n_seeds"]
    for col in [*STAT_COLS, "cliff_dist", "nested", "optimum", "goal", "fell"]:
        assert col in table.columns, col
    risks = list(nav.QUICK.risks)
    assert table[["algo", "risk"]].values.tolist() == (
        [["ra-ucb", r] for r in risks] + [["grid-optimal", r] for r in risks])
    assert pd.read_csv(out / "table.csv").shape == table.shape
    assert "cvar_0.1" in (out / "table.md").read_text()


@pytest.mark.slow
def test_navigation_quick_numbers(nav_run):
    out, table = nav_run
    res = pd.read_parquet(out / "results.parquet")
    assert len(res) == 6 * nav.QUICK.n_eval
    horizon = nav._make_env(nav.QUICK).horizon
    for _, row in table.iterrows():
        r = res[(res.algo == row.algo) & (res.risk == row.risk)]
        ret = r["return"].to_numpy()
        assert row["mean"] == pytest.approx(ret.mean(), rel=1e-12)
        assert row["cvar_0.1"] == pytest.approx(float(CVaR(0.1)(ret)), rel=1e-12)
        assert row["min"] == ret.min() <= row["cvar_0.1"] <= row["mean"]
        assert row["goal"] == pytest.approx(r.reached_goal.mean())
        assert row["cliff_dist"] == pytest.approx(np.nanmean(r.cliff_dist))
        # every episode ends at the goal, in the cliff, or at the horizon
        assert np.all(r.reached_goal | r.fell | (r.length == horizon))
        # the nested value of any policy is at most the planner's optimum on the same grid
        assert row["nested"] <= row["optimum"] + 1e-9
        if row.algo == "grid-optimal":
            assert row["nested"] == row["optimum"]
    # the nested optimum falls with alpha (rho_alpha is monotone in alpha for CVaR)
    opt = table[table.algo == "grid-optimal"].set_index("risk")["optimum"]
    assert opt["cvar:0.9"] > opt["cvar:0.5"] > opt["cvar:0.1"]
    # a distance of 0 means the episode fell into the cliff
    assert res[res.cliff_dist == 0.0].fell.all()


@pytest.mark.slow
def test_forex_quick_outputs_and_wealth(fx_run):
    out, table = fx_run
    for name in FX_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for col in [*STAT_COLS, "std", "flips"]:
        assert col in table.columns, col
    assert table[["algo", "risk"]].values.tolist() == (
        [["ra-ucb", r] for r in fx.QUICK.risks] + [["always-long", "-"], ["always-short", "-"]])
    res = pd.read_parquet(out / "results.parquet")
    for _, row in table.iterrows():
        w = res[(res.algo == row.algo) & (res.risk == row.risk)]["wealth"].to_numpy()
        assert len(w) == fx.QUICK.n_eval
        assert row["mean"] == pytest.approx(w.mean(), rel=1e-12)
        assert row["min"] == w.min() <= row["cvar_0.1"] <= row["mean"]
    long_ = res[res.algo == "always-long"]
    assert (long_.flips == 0).all()
    # re-derive always-long's wealth from the raw close prices (EUR accounting, docs/forex.md)
    from riskrl.envs.forex import ForexTradingEnv

    env = ForexTradingEnv(split="test")
    seeds = np.random.SeedSequence((0, 2023)).generate_state(5, dtype=np.uint32)
    close = env.data["Close"].to_numpy()
    for i, s in enumerate(seeds):
        _, info = env.reset(seed=int(s))
        t = env.data.index.get_loc(info["time"])
        c = close[t: t + env.horizon + 1]
        expected = 1.0 + np.sum(1.0 - c[:-1] / c[1:]) - env.fee
        assert long_.wealth.iloc[i] == pytest.approx(expected, abs=1e-12)


def _tiny_nav(seed_list=(0,)):
    return dataclasses.replace(nav.QUICK, n_episodes=8, n_eval=30, paper_eval=10,
                               resolution=0.5, n_angles=8, risks=("cvar:0.5",),
                               seeds=tuple(seed_list), n_route_paths=3)


def test_navigation_deterministic(tmp_path):
    cfg = _tiny_nav()
    a = nav.reproduce(tmp_path / "a", config=cfg, progress=False)
    b = nav.reproduce(tmp_path / "b", config=cfg, progress=False)
    drop = ["train_s"]
    pd.testing.assert_frame_equal(a.drop(columns=drop), b.drop(columns=drop))
    ra, rb = (pd.read_parquet(tmp_path / x / "results.parquet") for x in "ab")
    pd.testing.assert_frame_equal(ra, rb)
    nav.reproduce(tmp_path / "c", config=cfg, seeds=[1], progress=False)
    rc = pd.read_parquet(tmp_path / "c" / "results.parquet")
    assert not np.array_equal(ra["return"].to_numpy(), rc["return"].to_numpy())


def test_forex_deterministic(tmp_path):
    cfg = dataclasses.replace(fx.QUICK, n_episodes=4, n_samples=3, n_eval=20, paper_eval=10,
                              n_eval_train=5, risks=("cvar:0.5",))
    a = fx.reproduce(tmp_path / "a", config=cfg, progress=False)
    b = fx.reproduce(tmp_path / "b", config=cfg, progress=False)
    pd.testing.assert_frame_equal(a.drop(columns=["train_s"]), b.drop(columns=["train_s"]))


@pytest.mark.parametrize("seeds, exc, match", [
    ([-1], InvalidParameterError, "ints >= 0"),
    ([], InvalidParameterError, "non-empty"),
    ([0, 0], InvalidParameterError, "must not repeat"),
    ([1.5], InvalidParameterError, "ints >= 0"),
    ("0", InvalidParameterTypeError, "list of ints"),
])
def test_bad_seeds(tmp_path, seeds, exc, match):
    with pytest.raises(exc, match=match):
        nav.reproduce(tmp_path, seeds=seeds, progress=False)
    with pytest.raises(exc, match=match):
        fx.reproduce(tmp_path, seeds=seeds, progress=False)


def test_random_starts():
    from riskrl.envs.navigation import RobotNavigationEnv

    base = RobotNavigationEnv()
    never = common.RandomStarts(RobotNavigationEnv(), 0.0)
    always = common.RandomStarts(RobotNavigationEnv(), 1.0)
    s0 = never.reset(seed=3)[0]
    assert np.array_equal(s0, base.reset()[0])
    starts = np.array([always.reset(seed=3)[0]] + [always.reset()[0] for _ in range(200)])
    assert not base.is_terminal(starts).any()
    assert starts[:, 0].min() < 1.5 and starts[:, 0].max() > 10.5  # spread over the room
    again = np.array([always.reset(seed=3)[0]] + [always.reset()[0] for _ in range(200)])
    np.testing.assert_array_equal(starts, again)
    # the weak simulator and the dynamics are the wrapped env's
    assert always.unwrapped.sample_transitions == always.env.unwrapped.sample_transitions
    half = common.RandomStarts(RobotNavigationEnv(), 0.5)
    half.reset(seed=0)
    at_start = np.mean([np.array_equal(half.reset()[0], s0) for _ in range(400)])
    assert 0.4 < at_start < 0.6
    with pytest.raises(InvalidParameterError, match="p_random"):
        common.RandomStarts(RobotNavigationEnv(), 1.5)


def test_cliff_distance_by_hand():
    from riskrl.envs.navigation import RobotNavigationEnv

    env = RobotNavigationEnv()
    nan = np.nan
    paths = np.array([
        [[0.5, 0.5], [3.0, 2.5], [5.0, 1.7], [9.0, 3.0]],   # min over x in [2, 10]: 0.7
        [[0.5, 0.5], [0.5, 1.5], [1.0, 3.0], [nan, nan]],   # never above the middle: NaN
        [[0.5, 0.5], [4.0, 2.0], [4.0, 0.8], [nan, nan]],   # fell: 0
        [[3.0, 0.5], [11.5, 2.0], [12.0, 1.0], [nan, nan]],  # start left out, x > 10 left out
    ])
    d = nav.cliff_distance(env, paths)
    np.testing.assert_allclose(d[[0, 2]], [0.7, 0.0], atol=1e-12)
    assert np.isnan(d[1]) and np.isnan(d[3])


def test_aggregate_runs_t_interval():
    from scipy import stats

    runs = pd.DataFrame({"algo": ["a"] * 4 + ["b"], "seed": [0, 1, 2, 3, 0],
                         "x": [1.0, 2.0, 4.0, np.nan, 3.0], "c": [5.0] * 5})
    t = common.aggregate_runs(runs, ["algo"], ["x"], ["c"])
    v = np.array([1.0, 2.0, 4.0])
    half = stats.t.ppf(0.975, 2) * v.std(ddof=1) / np.sqrt(3)
    row = t.iloc[0]
    assert row.n_seeds == 4 and row.x == pytest.approx(7 / 3)
    assert (row.x_lo, row.x_hi) == pytest.approx((7 / 3 - half, 7 / 3 + half))
    assert t.iloc[1].x == 3.0 and np.isnan(t.iloc[1].x_lo) and t.iloc[1].c == 5.0


def test_check_claims_lines():
    table = pd.DataFrame({
        "algo": ["ra-ucb"] * 3, "risk": ["cvar:0.9", "cvar:0.5", "cvar:0.1"],
        "mean": [3.0, 2.0, 1.0], "cvar_0.1": [-5.0, -1.0, 0.5], "min": [-9.0, -3.0, 0.0],
        "cliff_dist": [0.5, 1.0, 0.8]})
    lines = nav.check_claims(table, ("cvar:0.9", "cvar:0.5", "cvar:0.1"))
    text = "\n".join(lines)
    assert "best mean at alpha = 0.9 (claim: 0.9) -> holds" in text
    assert "best cvar_0.1 at alpha = 0.1 (claim: 0.1) -> holds" in text
    assert "0.500 -> 1.000 -> 0.800 (not monotone)" in text
    table["mean"] = [1.0, 2.0, 3.0]
    assert "best mean at alpha = 0.1 (claim: 0.9) -> does not hold" in "\n".join(
        nav.check_claims(table, ("cvar:0.9", "cvar:0.5", "cvar:0.1")))
    # ties (e.g. every policy reaches the goal without a fall) do not depend on the row order
    table["mean"] = [2.0, 3.0, 3.0]
    table["min"] = [0.0, 0.0, 0.0]
    for rows in (table, table.iloc[::-1]):
        text = "\n".join(nav.check_claims(rows, ("cvar:0.9", "cvar:0.5", "cvar:0.1")))
        assert "best mean at alpha = 0.5 and 0.1 (tied) (claim: 0.9) -> does not hold" in text
        assert "best min at alpha = 0.9 and 0.5 and 0.1 (tied)" in text


def test_risk_label():
    assert common.risk_label("cvar:0.1") == "CVaR 0.1"
    assert common.risk_label("wang:0.8") == "Wang 0.8"
    assert common.risk_label("mean") == "mean"


@pytest.mark.parametrize("change, exc, match", [
    ({"n_episodes": 0}, InvalidParameterError, r"'config.n_episodes' parameter of "
                                               r"reproduce\('ra-ucb-{n}'\) must be an int in "
                                               r"\[1, inf\)\. Got 0"),
    ({"n_eval": 10, "paper_eval": 20}, InvalidParameterError, r"'config.paper_eval' .* <= "
                                                              r"n_eval\. Got 20"),
    ({"risks": ("cvar:1.5",)}, InvalidParameterError, r"'config.risks' parameter"),
    ({"risks": ()}, InvalidParameterError, r"'config.risks' .* at least one"),
    # RA-UCB's own hyper-parameters (they used to fail after the folder was made)
    ({"risks": ("var:0.1",)}, InvalidParameterError, r"'config.risks' .* coherent .* 'var:0.1'"),
    ({"beta": -1.0}, InvalidParameterError, r"'config' of .*'beta' parameter of RAUCB"),
    ({"solver": "nystorm"}, InvalidParameterError, r"'config' of .*'solver' parameter of RAUCB"),
    ({"length_scale": 0.0}, InvalidParameterError, r"'length_scale'"),
    ({"length_scale": float("nan")}, InvalidParameterError, r"'length_scale'"),
    ({"risks": "cvar:0.1"}, InvalidParameterTypeError, r"'config.risks' .* tuple of risk strings"),
    ({"kovi": "no"}, InvalidParameterTypeError, r"'config.kovi' .* must be a bool"),
])
def test_bad_config_refused_before_any_work(tmp_path, change, exc, match):
    for module, name in ((nav, "navigation"), (fx, "forex")):
        cfg = dataclasses.replace(module.QUICK, **change)
        with pytest.raises(exc, match=match.replace("{n}", name)):
            module.reproduce(tmp_path / "out", config=cfg, progress=False)
    with pytest.raises(InvalidParameterTypeError, match=r"'config' parameter of "
                                                        r"reproduce\('ra-ucb-forex'\) must be a "
                                                        r"ForexConfig or None\. Got dict"):
        fx.reproduce(tmp_path / "out", config={"n_episodes": 3}, progress=False)
    assert not (tmp_path / "out").exists()
    for change, match in (({"random_start": 2.0}, r"'config.random_start'"),
                          ({"extra_risks": ("var:0.1",)}, r"'config.extra_risks' .* coherent")):
        with pytest.raises(InvalidParameterError, match=match):
            nav.reproduce(tmp_path / "out", config=dataclasses.replace(nav.QUICK, **change),
                          progress=False)
    assert not (tmp_path / "out").exists()
