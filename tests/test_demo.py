"""``riskrl demo`` (riskrl.experiments.demo.run_demo) on a small budget."""

from __future__ import annotations

import numpy as np
import pytest

from riskrl.errors import InvalidParameterError
from riskrl.experiments.demo import ROUTES_FILE, run_demo


def _run(tmp_path, name):
    lines: list[str] = []
    out = run_demo(echo=lines.append, out_dir=tmp_path / name, n_episodes=12, n_eval=60)
    return lines, out


def test_demo_prints_both_alphas_and_saves_routes(tmp_path):
    lines, out = _run(tmp_path, "a")
    text = "\n".join(lines)
    header = next(i for i, s in enumerate(lines) if s.split()[:2] == ["alpha", "mean"])
    rows = [lines[header + 1].split(), lines[header + 2].split()]
    assert [r[0] for r in rows] == ["0.9", "0.1"]
    table = out["table"]
    assert table["alpha"].tolist() == [0.9, 0.1]
    for r, (_, t) in zip(rows, table.iterrows()):
        assert float(r[1]) == pytest.approx(t["mean"], abs=0.006)
        assert float(r[2]) == pytest.approx(t["cvar_0.1"], abs=0.006)
        # strictly: the slip noise spreads the returns, so the lower 10% tail lies below the
        # mean (a CVaR column that was the mean passed with <=)
        assert t["min"] <= t["cvar_0.1"] < t["mean"] - 0.01
    routes = tmp_path / "a" / ROUTES_FILE
    assert out["routes"] == routes and routes.stat().st_size > 0
    assert str(routes.resolve()) in text
    # the risk-measure table: sample values within 0.1 of the N(1, 4) closed forms
    for name, exact in [("mean", 1.0), ("CVaR 0.1", -2.5100), ("EVaR 0.1", -3.2919),
                        ("Wang 0.75", -0.5)]:
        line = next(s for s in lines if s.startswith(name + " "))
        sample, closed = (float(x) for x in line.split()[-2:])
        assert closed == pytest.approx(exact, abs=1e-4) and abs(sample - closed) < 0.1


def test_demo_deterministic(tmp_path):
    (la, a), (lb, b) = _run(tmp_path, "a"), _run(tmp_path, "b")
    cols = ["alpha", "mean", "cvar_0.1", "min", "goal", "fell", "cliff_dist"]
    np.testing.assert_array_equal(a["table"][cols].to_numpy(), b["table"][cols].to_numpy())
    strip = [s for s in la if "trained" not in s and "saved" not in s]
    assert strip == [s for s in lb if "trained" not in s and "saved" not in s]


@pytest.mark.parametrize("kwargs, match", [
    ({"n_episodes": 0}, "n_episodes"),
    ({"alphas": (0.9, 1.5)}, "alphas"),
    ({"n_eval": -3}, "n_eval"),
])
def test_demo_bad_parameters(tmp_path, kwargs, match):
    with pytest.raises(InvalidParameterError, match=match):
        run_demo(echo=lambda s: None, out_dir=tmp_path, **kwargs)


def test_demo_out_dir_that_is_a_file_refused_before_training(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    lines: list[str] = []
    with pytest.raises(InvalidParameterError, match=r"'out_dir' parameter of run_demo must be "
                                                    r"a folder.*existing file"):
        run_demo(echo=lines.append, out_dir=afile, n_episodes=12, n_eval=60)
    assert lines == []  # nothing trained or printed
