"""riskrl.experiments.plotting: PNGs written atomically, readable, labelled; bad input raises."""

from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np
import pytest

from riskrl.errors import InvalidParameterError
from riskrl.experiments.plotting import (
    plot_learning_curves,
    plot_regret_curves,
    plot_return_histograms,
)


def _check_png(path, tmp_path):
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
    # more than a blank canvas: some pixels differ from white
    assert (img[..., :3] < 0.9).any()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_return_histograms(tmp_path):
    rng = np.random.default_rng(0)
    path = plot_return_histograms({"cvar 0.1": rng.normal(0, 1, 300),
                                   "cvar 0.9": rng.normal(1, 2, 300)},
                                  tmp_path / "sub" / "hist.png", title="t", bins=20)
    assert path == tmp_path / "sub" / "hist.png"
    _check_png(path, tmp_path / "sub")
    # a single repeated value still gets bins
    _check_png(plot_return_histograms({"x": np.ones(5)}, tmp_path / "one.png"), tmp_path)


def test_regret_and_learning_curves(tmp_path):
    rng = np.random.default_rng(0)
    curves = {"ra-pbrl": np.cumsum(rng.random((5, 40)), axis=1),
              "pbop": np.cumsum(rng.random((5, 40)) + 0.5, axis=1)}
    _check_png(plot_regret_curves(curves, tmp_path / "regret.png"), tmp_path)
    _check_png(plot_learning_curves({"a": rng.random((3, 50)), "b": rng.random(50)},
                                    tmp_path / "learn.png", smooth=5), tmp_path)


@pytest.mark.parametrize("call, match", [
    (lambda p: plot_return_histograms({}, p), "non-empty"),
    (lambda p: plot_return_histograms({"a": [np.nan, 1.0]}, p), "finite"),
    (lambda p: plot_return_histograms({"a": [1.0]}, p, bins=0), "'bins'"),
    (lambda p: plot_regret_curves({"a": np.zeros((2, 3, 4))}, p), "n_seeds, n_episodes"),
    (lambda p: plot_learning_curves({"a": np.zeros((2, 3))}, p, smooth=0), "'smooth'"),
])
def test_bad_input(tmp_path, call, match):
    with pytest.raises(InvalidParameterError, match=match):
        call(tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_one_episode_curve_is_drawn(tmp_path):
    """A line through one point draws nothing: one episode gets a marker and a 95% bar."""
    from riskrl.experiments.plotting import plot_learning_curves

    captured = {}
    import riskrl.experiments.plotting as plotting

    real = plotting._save

    def spy(fig, path):
        ax = fig.axes[0]
        captured["markers"] = [line.get_marker() for line in ax.lines]
        captured["bars"] = len(ax.containers)
        return real(fig, path)

    plotting._save = spy
    try:
        plot_learning_curves({"a": [[1.0], [2.0], [3.0]]}, tmp_path / "c.png")
    finally:
        plotting._save = real
    assert "o" in captured["markers"] and captured["bars"] == 1


def test_regret_of_unequal_or_partly_unknown_seeds_stays_aligned():
    """_per_seed took values by position and cut seeds to the shortest: a NaN regret in
    episode 1 of seed 0 dropped that row and shifted its later episodes left."""
    import pandas as pd

    from riskrl.experiments.report import _per_seed

    frame = pd.DataFrame({"algo": "a", "env": "e", "risk": "cvar:0.1", "seed": [0] * 4 + [1] * 4,
                          "episode": [0, 1, 2, 3] * 2,
                          "regret": [1.0, np.nan, 3.0, 4.0, 10.0, 20.0, 30.0, 40.0]})
    with pytest.warns(RuntimeWarning, match=r"first 1 of 4 episodes"):
        got = _per_seed(frame, "regret")
    np.testing.assert_array_equal(got["a cvar:0.1"], [[1.0], [10.0]])
    full = frame.assign(regret=frame["regret"].fillna(2.0))
    np.testing.assert_array_equal(_per_seed(full, "regret")["a cvar:0.1"],
                                  [[1.0, 2.0, 3.0, 4.0], [10.0, 20.0, 30.0, 40.0]])


def test_plot_run_regret_curves_are_cumulative_per_seed(tmp_path, monkeypatch):
    """plot_run draws the regret summed over each seed's episodes (one row per seed)."""
    import pandas as pd

    import riskrl.experiments.plotting as plotting
    from riskrl.experiments.report import plot_run

    frame = pd.DataFrame({"algo": "a", "env": "e", "risk": "cvar:0.1",
                          "seed": [0] * 3 + [1] * 3, "episode": [0, 1, 2] * 2,
                          "return": [0.5] * 6, "reward": "env",
                          "regret": [1.0] * 3 + [2.0] * 3, "wall_time": 0.0})
    frame.to_parquet(tmp_path / "results.parquet")
    seen = {}

    def spy(name):
        def fake(data, path, **kwargs):
            seen[name] = {k: np.asarray(v) for k, v in data.items()}
            return path
        return fake

    for name in ("plot_regret_curves", "plot_learning_curves", "plot_return_histograms"):
        monkeypatch.setattr(plotting, name, spy(name))
    paths = plot_run(tmp_path)
    assert [p.name for p in paths] == ["regret_curves.png", "learning_curves.png",
                                       "return_histograms.png"]
    (curve,) = seen["plot_regret_curves"].values()
    np.testing.assert_array_equal(curve, [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]])
    (returns,) = seen["plot_learning_curves"].values()
    np.testing.assert_array_equal(returns, np.full((2, 3), 0.5))


def test_plot_run_draws_one_regret_figure_per_risk(tmp_path, monkeypatch):
    """Regrets against CVaR_0.1 and against the mean shared one axis."""
    import pandas as pd

    import riskrl.experiments.plotting as plotting
    from riskrl.experiments.report import plot_run

    frame = pd.DataFrame({"algo": ["a"] * 4 + ["kovi"] * 4, "env": "e",
                          "risk": ["cvar:0.1"] * 4 + ["mean"] * 4,
                          "seed": [0, 0, 1, 1] * 2, "episode": [0, 1] * 4, "return": 0.5,
                          "reward": "env", "regret": [1.0] * 4 + [3.0] * 4, "wall_time": 0.0})
    frame.to_parquet(tmp_path / "results.parquet")
    seen = {}

    def fake(data, path, **kwargs):
        seen[path.name] = ({k: np.asarray(v) for k, v in data.items()}, kwargs["title"])
        return path

    monkeypatch.setattr(plotting, "plot_regret_curves", fake)
    names = [p.name for p in plot_run(tmp_path)]
    assert names[:2] == ["regret_curves_cvar_0.1.png", "regret_curves_mean.png"]
    cvar, title = seen["regret_curves_cvar_0.1.png"]
    assert title.endswith("(objective cvar:0.1)")
    np.testing.assert_array_equal(cvar["a cvar:0.1"], [[1.0, 2.0], [1.0, 2.0]])
    mean, _ = seen["regret_curves_mean.png"]
    np.testing.assert_array_equal(mean["kovi mean"], [[3.0, 6.0], [3.0, 6.0]])
