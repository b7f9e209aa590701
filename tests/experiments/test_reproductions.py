"""``riskrl reproduce <name> --quick`` for the registered reproductions whose module exists
(the RA-UCB ones run in-process in test_ra_ucb_reproductions.py).

Each run must write at least one PNG, ``results.parquet`` and a table file. A reproduction
whose module is not written yet is skipped with that reason.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest

from riskrl.errors import UnknownNameError
from riskrl.experiments.reproductions import (
    REPRODUCTIONS,
    get_reproduction,
    reproduction_available,
)

EXPECTED = {
    "ra-ucb-navigation": "riskrl.experiments.reproductions.ra_ucb_navigation:reproduce",
    "ra-ucb-forex": "riskrl.experiments.reproductions.ra_ucb_forex:reproduce",
    "ra-pbrl-static": "riskrl.experiments.reproductions.ra_pbrl:reproduce_static",
    "ra-pbrl-nested": "riskrl.experiments.reproductions.ra_pbrl:reproduce_nested",
    "halfcheetah": "riskrl.experiments.reproductions.halfcheetah:reproduce",
}


def test_registry_contract():
    assert REPRODUCTIONS == EXPECTED
    for name, target in REPRODUCTIONS.items():
        module = target.partition(":")[0]
        assert reproduction_available(name) == (importlib.util.find_spec(module) is not None)
    with pytest.raises(UnknownNameError, match="Did you mean 'ra-ucb-navigation'"):
        get_reproduction("ra-ucb-navigatoin")


# The RA-UCB reproductions run their quick forms in-process in test_ra_ucb_reproductions.py
# (which checks every file and re-derives the table's numbers); the CLI path is the same
# registry lookup for every name, so it is exercised here on the others only.
IN_PROCESS = {"ra-ucb-navigation", "ra-ucb-forex"}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(set(REPRODUCTIONS) - IN_PROCESS))
def test_reproduce_quick(name, tmp_path):
    if not reproduction_available(name):
        pytest.skip(f"reproduction {name!r}: module {REPRODUCTIONS[name]} is not written yet")
    fn = get_reproduction(name)
    assert callable(fn)
    out = tmp_path / name
    proc = subprocess.run(
        [sys.executable, "-m", "riskrl.cli", "reproduce", name, "--quick", "--out", str(out),
         "--quiet"],
        capture_output=True, text=True, timeout=900, env={**os.environ, "MPLBACKEND": "Agg"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    files = [p for p in out.rglob("*") if p.is_file()]
    assert any(p.suffix == ".png" and p.stat().st_size > 0 for p in files), files
    assert any(p.name == "results.parquet" for p in files), files
    tables = [p for p in files if "table" in p.name and p.suffix in (".md", ".csv", ".txt")]
    assert tables, f"no table file (table*.md/.csv/.txt) among {files}"


def test_save_outputs(tmp_path):
    import pandas as pd

    from riskrl.experiments.evaluation import summary_table
    from riskrl.experiments.reproductions import save_outputs

    results = pd.DataFrame({"algo": ["a"] * 4, "seed": [0, 0, 1, 1],
                            "return": [1.0, 2.0, 3.0, 5.0]})
    table = summary_table(results, by=["algo"])
    printed = []
    paths = save_outputs(tmp_path, results, table, title="T", echo=printed.append)
    assert [p.name for p in paths] == ["results.parquet", "table.csv", "table.md"]
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "results.parquet"), results)
    assert pd.read_csv(tmp_path / "table.csv")["mean"].tolist() == [2.75]
    assert "2.750 [" in (tmp_path / "table.md").read_text() and printed[0].startswith("T\n")


@pytest.mark.parametrize("seeds, match", [
    ([-1], "be a non-empty list of ints >= 0"),
    ([], "be a non-empty list of ints >= 0"),
    ([0, 0], "not repeat a seed"),
])
def test_ra_pbrl_bad_seeds(tmp_path, seeds, match):
    from riskrl.errors import InvalidParameterError
    from riskrl.experiments.reproductions import ra_pbrl

    for fn, objective in ((ra_pbrl.reproduce_static, "static"),
                          (ra_pbrl.reproduce_nested, "nested")):
        with pytest.raises(InvalidParameterError,
                           match=rf"'seeds' parameter of reproduce\('ra-pbrl-{objective}'\) "
                                 f"must {match}"):
            fn(tmp_path / "out", quick=True, seeds=seeds, progress=False)
    assert not (tmp_path / "out").exists()  # refused before any work


def test_ra_pbrl_embedding_typo(tmp_path):
    from riskrl.errors import InvalidParameterError
    from riskrl.experiments.reproductions import ra_pbrl

    with pytest.raises(InvalidParameterError, match=r"'embedding'.*Did you mean 'counts'"):
        ra_pbrl.reproduce_static(tmp_path / "out", quick=True, embedding="count",
                                 progress=False)
    with pytest.raises(InvalidParameterError, match=r"'embedding'.*'indicator'"):
        ra_pbrl.run_one("static", 0.1, "PbOP", 0, 2, embedding="indicators")
    assert not (tmp_path / "out").exists()


def test_halfcheetah_bad_seeds(tmp_path):
    from riskrl.errors import InvalidParameterError

    if not reproduction_available("halfcheetah"):
        pytest.skip("the halfcheetah reproduction is not available")
    fn = get_reproduction("halfcheetah")
    with pytest.raises(InvalidParameterError, match=r"'seeds' parameter of "
                                                    r"reproduce\('halfcheetah'\)"):
        fn(tmp_path / "out", quick=True, seeds=[-1], progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"alphas": []}, "InvalidParameterError",
     r"'alphas' parameter of reproduce\('ra-pbrl-{o}'\) must be a non-empty sequence"),
    ({"alphas": [1.5]}, "InvalidParameterError",
     r"'alphas' parameter of reproduce\('ra-pbrl-{o}'\) must be a float in \(0, 1\]\. Got 1.5"),
    ({"alphas": [0.1, 0.0]}, "InvalidParameterError", r"'alphas' .* Got 0.0"),
    ({"alphas": [0.1, 0.1]}, "InvalidParameterError", r"'alphas' .* must not repeat"),
    ({"alphas": 0.1}, "InvalidParameterTypeError",
     r"'alphas' parameter of reproduce\('ra-pbrl-{o}'\) must be a non-empty sequence of "
     r"floats in \(0, 1\] or None\. Got 0.1"),
    ({"alphas": "0.1"}, "InvalidParameterTypeError", r"'alphas' parameter"),
    ({"n_episodes": 0}, "InvalidParameterError",
     r"'n_episodes' parameter of reproduce\('ra-pbrl-{o}'\) must be an int in \[1, inf\) or "
     r"None\. Got 0"),
    ({"n_episodes": 2.5}, "InvalidParameterError", r"'n_episodes' parameter"),
    ({"scale": -1}, "InvalidParameterError",
     r"'scale' parameter of reproduce\('ra-pbrl-{o}'\) must be a float in \[0, inf\)\. Got -1"),
    ({"workers": 0}, "InvalidParameterError",
     r"'workers' parameter of reproduce\('ra-pbrl-{o}'\) must be an int in \[1, inf\) or "
     r"None\. Got 0"),
    ({"plant_risky_action": "yes"}, "InvalidParameterError",
     r"'plant_risky_action' parameter of reproduce\('ra-pbrl-{o}'\)"),
])
def test_ra_pbrl_bad_arguments_refused_before_any_work(tmp_path, kwargs, exc, match):
    """Every argument is checked (naming it as the caller wrote it) before out_dir exists."""
    from riskrl import errors
    from riskrl.experiments.reproductions import ra_pbrl

    for fn, objective in ((ra_pbrl.reproduce_static, "static"),
                          (ra_pbrl.reproduce_nested, "nested")):
        with pytest.raises(getattr(errors, exc), match=match.replace("{o}", objective)):
            fn(tmp_path / "out", quick=True, progress=False, **kwargs)
    assert not (tmp_path / "out").exists()


def test_ra_pbrl_model_w_star_and_teacher_streams_are_independent():
    """The model, w* and the teacher's noise each get their own SeedSequence child: the
    teacher does not replay the draws that made w*."""
    import numpy as np

    from riskrl.experiments.reproductions.ra_pbrl import _setting, _streams

    first = [g.random() for g in _streams(0)]
    assert first == pytest.approx([0.9429375528828794, 0.6771968569751019,
                                   0.8382711479571602], abs=1e-15)
    assert len(set(first)) == 3
    children = np.random.SeedSequence(0).spawn(3)
    assert first == [np.random.default_rng(c).random() for c in children]
    _, _, w, g_teacher = _setting(0, False, "counts")
    assert w[0] == pytest.approx(0.6771968569751019, abs=1e-15)  # w* from the 2nd child
    assert g_teacher.random() == pytest.approx(0.8382711479571602, abs=1e-15)  # 3rd child


def test_halfcheetah_table_clips_the_penalty_fraction_interval():
    """Three seeds with penalty fractions 0, 0 and 0.5: the t-interval (2 degrees of freedom)
    of the mean 1/6 reaches below 0, and a fraction cannot; the table keeps it in [0, 1]."""
    import pandas as pd
    from scipy import stats

    from riskrl.experiments.reproductions.halfcheetah import _table

    rows = []
    for seed, events in enumerate(([0, 0], [0, 0], [1, 0])):
        for k, e in enumerate(events):
            rows.append({"learner": "x", "seed": seed, "episode": k, "return": float(k + seed),
                         "penalty": float(e), "mean_velocity": 1.0 + seed})
    row = _table(pd.DataFrame(rows)).iloc[0]
    half = stats.t.ppf(0.975, 2) * np.std([0.0, 0.0, 0.5], ddof=1) / np.sqrt(3)
    assert row["penalty_fraction"] == pytest.approx(1 / 6)
    assert 1 / 6 - half < 0 and row["penalty_fraction_lo"] == 0.0
    assert row["penalty_fraction_hi"] == pytest.approx(1 / 6 + half)


def test_a_reproduction_refuses_a_folder_of_other_content(tmp_path):
    """reproduce wrote its results.parquet over a sweep's without a word, and riskrl plot
    then crashed on it with KeyError: 'env'."""
    from riskrl._io import read_json
    from riskrl.errors import InvalidParameterError
    from riskrl.experiments.report import plot_run
    from riskrl.experiments.reproductions import MARKER, prepare_reproduction_dir

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.toml").write_text("algo = 'kovi'\n")
    (run / "results.parquet").write_bytes(b"the sweep's")
    fn = get_reproduction("ra-pbrl-static")
    with pytest.raises(InvalidParameterError, match=r"holds a run directory \(config.toml\); "
                                                    r"reproduction 'ra-pbrl-static' would "
                                                    r"overwrite"):
        fn(run, quick=True, progress=False)
    assert (run / "results.parquet").read_bytes() == b"the sweep's"
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(InvalidParameterError, match=r"holds other files \(notes.txt\)"):
        fn(other, quick=True, progress=False)
    # its own earlier output is overwritten; another reproduction's is refused
    out = prepare_reproduction_dir(tmp_path / "fig", "ra-pbrl-static", quick=True, seeds=[0])
    meta = read_json(out / MARKER)
    assert (meta["reproduction"], meta["quick"], meta["seeds"]) == ("ra-pbrl-static", True, [0])
    assert {"riskrl_version", "git_revision", "python", "versions"} <= set(meta)
    assert prepare_reproduction_dir(out, "ra-pbrl-static", quick=False, seeds=None) == out
    assert read_json(out / MARKER)["quick"] is False
    with pytest.raises(InvalidParameterError, match="holds the output of reproduction "
                                                    "'ra-pbrl-static'; reproduction "
                                                    "'ra-ucb-forex'"):
        get_reproduction("ra-ucb-forex")(out, quick=True, progress=False)
    with pytest.raises(InvalidParameterError, match=r"is the output of `riskrl reproduce "
                                                    r"ra-pbrl-static`"):
        plot_run(out)
    import pandas as pd

    pd.DataFrame({"algo": ["a"], "seed": [0]}).to_parquet(other / "results.parquet")
    with pytest.raises(InvalidParameterError, match=r"not the table of a riskrl run .* no "
                                                    r"column 'env', 'risk'"):
        plot_run(other)
    # a folder a reproduction wrote before the marker existed is still its own
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    for name in ("fig2_histograms.png", "results.parquet", "table.md", "table_50.csv",
                 "config.json", "runs.parquet", "claims.md"):
        (legacy / name).write_bytes(b"x")
    assert prepare_reproduction_dir(legacy, "ra-ucb-navigation", quick=True, seeds=None,
                                    arguments={"n_episodes": 3}) == legacy
    assert read_json(legacy / MARKER)["arguments"] == {"n_episodes": 3}
