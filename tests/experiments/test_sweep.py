"""Sweeps: local pool and Ray give the same table; kill -9 and resume; refuse a changed
config; evaluate round trip. The grid runs the real RA-PbRL (once its module exists) beside
the tiny stand-in of ``standin_agent.py``; the kill test uses the stand-in alone, whose cells
take a predictable time."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import riskrl
from riskrl.experiments import _rundir
from riskrl.experiments.algorithms import build_agent, build_env, teacher_score
from riskrl.experiments.config import expand_grid, resolve_config
from riskrl.experiments.evaluation import evaluate_policy, summarize_returns
from riskrl.experiments.report import evaluate_run, plot_run
from riskrl.experiments.runner import RESULT_COLUMNS, run_cell
from riskrl.experiments.sweep import run_sweep

HERE = Path(__file__).resolve().parent
STANDIN = "standin_agent:TabularStandIn"
# the real RA-PbRL joins the grid once its module exists (the stand-in is always there)
ALGOS = [STANDIN] + (["ra-pbrl"] if importlib.util.find_spec("riskrl.agents.ra_pbrl") else [])
TABULAR = {"model": "random", "S": 3, "A": 2, "H": 4}
CONFIG = {"algo": ALGOS, "env": "riskrl/TabularMDP-v0", "risk": ["cvar:0.1", "cvar:0.5"],
          "seed": [0, 1], "episodes": 40, "eval_episodes": 10, "env_kwargs": TABULAR}
N_CELLS = len(ALGOS) * 2 * 2


def strip(frame: pd.DataFrame) -> pd.DataFrame:
    """Everything but wall_time, the one column that differs between reruns."""
    return frame.drop(columns=["wall_time"]).reset_index(drop=True)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    frame = run_sweep(CONFIG, out, backend="local", workers=2, quiet=True)
    return out, frame


def test_local_sweep_table(local_run):
    out, frame = local_run
    assert list(frame.columns) == list(RESULT_COLUMNS)
    assert len(frame) == N_CELLS * 40
    keys = ["algo", "risk", "seed"]
    assert not frame.duplicated([*keys, "episode"]).any()
    cells = [(a, r, s) for a in ALGOS for r in ("cvar:0.1", "cvar:0.5") for s in (0, 1)]
    assert list(frame.drop_duplicates(keys)[keys].itertuples(index=False, name=None)) == cells
    assert (frame["regret"] >= -1e-9).all() and np.isfinite(frame["regret"]).all()
    assert frame.groupby(keys)["wall_time"].is_monotonic_increasing.all()
    for algo in ALGOS:
        # a sweep is nothing but its cells: one cell run alone gives the same rows
        alone = run_cell({**CONFIG, "algo": algo, "risk": "cvar:0.5", "seed": 1})
        one = frame[(frame.algo == algo) & (frame.risk == "cvar:0.5") & (frame.seed == 1)]
        np.testing.assert_array_equal(strip(one).to_numpy(), strip(alone).to_numpy())
        # the risk is used: same seed, same model, different regret under cvar 0.1 and 0.5
        r = frame[frame.algo == algo].set_index(["risk", "seed", "episode"])["regret"]
        assert not np.allclose(r["cvar:0.1"].to_numpy(), r["cvar:0.5"].to_numpy())
    p0 = build_env("riskrl/TabularMDP-v0", TABULAR, 0)[1].P
    np.testing.assert_array_equal(p0, build_env("riskrl/TabularMDP-v0", TABULAR, 0)[1].P)
    assert not np.array_equal(p0, build_env("riskrl/TabularMDP-v0", TABULAR, 1)[1].P)
    ev = pd.read_parquet(out / "evaluation.parquet")
    assert len(ev) == N_CELLS * 10 and set(ev.columns) >= {"algo", "risk", "seed", "return"}
    meta = _rundir.read_json(out / "meta.json")
    assert meta["riskrl_version"] and meta["versions"]["numpy"] == np.__version__
    assert "git_revision" in meta and meta["config"]["risk"] == ["cvar:0.1", "cvar:0.5"]


def test_rerun_skips_finished_cells(local_run):
    out, frame = local_run
    cells = sorted((out / "cells").glob("*[0-9a-f].parquet"))
    assert len(cells) == N_CELLS
    before = [p.stat().st_mtime_ns for p in cells]
    again = run_sweep(CONFIG, out, workers=2, quiet=True)
    assert [p.stat().st_mtime_ns for p in cells] == before
    pd.testing.assert_frame_equal(again, frame)


def test_changed_config_refused_unless_force(local_run, tmp_path):
    out, frame = local_run
    with pytest.raises(_rundir.RunDirConflict, match=r"differs in: episodes.*--force"):
        run_sweep({**CONFIG, "episodes": 41}, out, quiet=True)
    # --force: finished cells of the new grid are reused, the table holds the new grid only
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(out), str(copy)], check=True)
    finished = {p: p.stat().st_mtime_ns for p in (copy / "cells").glob("*[0-9a-f].parquet")}
    new = run_sweep({**CONFIG, "algo": STANDIN, "seed": [1, 2]}, copy, workers=1, quiet=True,
                    force=True)
    assert sorted(new["seed"].unique()) == [1, 2] and set(new["algo"]) == {STANDIN}
    pd.testing.assert_frame_equal(strip(new[new.seed == 1]),
                                  strip(frame[(frame.seed == 1) & (frame.algo == STANDIN)]))
    # none rewritten, and the cells of seed 1 were reused, not recomputed
    assert all(p.stat().st_mtime_ns == t for p, t in finished.items())
    assert len(finished) == N_CELLS
    with pytest.raises(_rundir.RunDirConflict, match="not a riskrl run directory"):
        (tmp_path / "junk").mkdir()
        (tmp_path / "junk" / "file.txt").write_text("x")
        run_sweep(CONFIG, tmp_path / "junk", quiet=True)


def test_ray_backend_gives_the_same_table(local_run, tmp_path, monkeypatch):
    ray = pytest.importorskip("ray", reason="Ray is not installed (optional extra riskrl[ray])")
    _, frame = local_run
    # Ray workers inherit the driver's environment: make the stand-in importable there
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH",
                                                                               "")]))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = run_sweep(CONFIG, tmp_path / "ray", backend="ray", quiet=True)
    finally:
        ray.shutdown()
    pd.testing.assert_frame_equal(strip(on_ray), strip(frame))


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_kill_and_resume(tmp_path):
    toml = tmp_path / "sweep.toml"
    toml.write_text(
        f'algo = "{STANDIN}"\nenv = "riskrl/TabularMDP-v0"\n'
        'risk = ["cvar:0.1", "cvar:0.3", "cvar:0.5", "mean"]\nseed = [0, 1]\n'
        'episodes = 200\n[env_kwargs]\nmodel = "random"\nS = 4\nA = 3\nH = 6\n')
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE),
                                                        os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "riskrl.cli", "sweep", str(toml), "--out", str(out),
           "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    workers: set[int] = set()
    while time.monotonic() < deadline and not _rundir.finished_cells(out):
        workers.update(_children(proc.pid))
        time.sleep(0.02)
    workers.update(_children(proc.pid))
    proc.send_signal(signal.SIGKILL)  # kill -9 of the driver, mid-sweep
    proc.wait(timeout=30)
    done = _rundir.finished_cells(out)
    assert 1 <= len(done) < 8, "the sweep must be killed mid-way"
    # the orphaned pool workers notice and exit
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.1)
    assert not any(_alive(p) for p in workers), "pool workers outlived the killed driver"
    # the same command again (in-process cells: no pool start-up to pay twice)
    cmd[cmd.index("--workers") + 1] = "1"
    resumed = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    table = pd.read_parquet(out / "results.parquet")
    assert not table.duplicated(["risk", "seed", "episode"]).any()
    assert len(table) == 8 * 200
    reference = run_sweep(toml, tmp_path / "uninterrupted", workers=1, quiet=True)
    pd.testing.assert_frame_equal(strip(table), strip(reference))


def test_evaluate_round_trip(local_run):
    out, _ = local_run
    summary = evaluate_run(out, n_episodes=30, seed=5, write=False)
    assert len(summary) == N_CELLS
    cells = expand_grid(resolve_config(CONFIG))
    for cell, (_, row) in zip(cells, summary.iterrows()):
        # retrain the same cell in-process: the loaded agent must act exactly like it
        env, agent, kwargs = build_agent(cell)
        agent.learn(cell["episodes"], **kwargs)
        # a preference-based agent is scored by its teacher's reward, as in training
        teacher = kwargs.get("teacher")
        score = None if teacher is None else teacher_score(teacher)
        returns = evaluate_policy(env, agent.act, 30, seed=5, trajectory_score=score)
        expected = summarize_returns(returns)
        assert (row["algo"], row["risk"], row["seed"]) == (cell["algo"], cell["risk"],
                                                           cell["seed"])
        assert row["reward"] == ("env" if teacher is None else "teacher")
        for key in ("mean", "std", "cvar_0.05", "cvar_0.1", "cvar_0.25", "min"):
            assert row[key] == pytest.approx(expected[key], abs=1e-12)
    paths = plot_run(out)
    # one regret figure per risk of the grid (each against its own objective)
    assert [p.name for p in paths] == ["regret_curves_cvar_0.1.png", "regret_curves_cvar_0.5.png",
                                       "learning_curves.png", "return_histograms.png"]
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in paths)


@pytest.mark.slow
def test_crashed_worker_is_retried(tmp_path):
    marker = tmp_path / "crashed"
    config = {**CONFIG, "algo": "standin_agent:CrashOnceStandIn", "eval_episodes": 0,
              "algo_kwargs": {"marker": str(marker)}}
    frame = run_sweep(config, tmp_path / "run", workers=2, max_retries=1, quiet=True)
    assert marker.exists()  # a worker did die
    reference = run_sweep({**CONFIG, "algo": STANDIN, "eval_episodes": 0}, tmp_path / "ref",
                          workers=1, quiet=True)
    cols = ["risk", "seed", "episode", "return", "regret"]
    pd.testing.assert_frame_equal(frame[cols], reference[cols])


# a one-cell config of the stand-in (fast) for the run-directory checks below
ONE = {"algo": STANDIN, "env": "riskrl/TabularMDP-v0", "risk": "cvar:0.2", "seed": 0,
       "episodes": 6, "env_kwargs": TABULAR}


def test_config_that_cannot_be_written_leaves_no_run_dir(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(TypeError, match="TOML"):
        _rundir.prepare_run_dir(out, {"algo_kwargs": {"x": None}}, force=False)
    assert not out.exists()  # no empty cells/ that would make the next command refuse --out


def test_unreachable_ray_address_is_one_error_and_no_run_dir(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray", reason="Ray is not installed (optional extra riskrl[ray])")
    from riskrl.errors import RiskrlError

    def no_cluster(**kwargs):
        raise ConnectionError("Could not find any running Ray instance. Please specify the "
                              "one to connect to by setting `--address` flag.")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", no_cluster)
    out = tmp_path / "run"
    with pytest.raises(RiskrlError, match=r"join the Ray cluster at --address 'auto': Could "
                                          r"not find any running Ray instance"):
        run_sweep(ONE, out, backend="ray", address="auto", quiet=True)
    assert not out.exists()


def test_save_agent_turned_on_saves_the_finished_cells_agents(tmp_path):
    out = tmp_path / "run"
    first = run_sweep({**ONE, "save_agent": False}, out, quiet=True)
    assert not (out / "agents").exists()
    again = run_sweep({**ONE, "save_agent": True}, out, quiet=True, force=True)
    (cell,) = expand_grid(resolve_config({**ONE, "save_agent": True}))
    assert (out / "agents" / cell["cell_id"]).is_dir()
    pd.testing.assert_frame_equal(strip(again), strip(first))
    summary = evaluate_run(out, n_episodes=5, seed=1, write=False)
    assert summary["seed"].tolist() == [0] and summary["n"].tolist() == [5]
    # now saved: the next run has nothing to do
    cells = {p: p.stat().st_mtime_ns for p in (out / "cells").glob("*[0-9a-f].parquet")}
    run_sweep({**ONE, "save_agent": True}, out, quiet=True)
    assert all(p.stat().st_mtime_ns == t for p, t in cells.items())


def _histograms(monkeypatch) -> dict:
    import riskrl.experiments.plotting as plotting

    seen: dict = {}
    real = plotting.plot_return_histograms

    def spy(hist, path, title=""):
        seen.update(hist=hist, title=title)
        return real(hist, path, title=title)

    monkeypatch.setattr(plotting, "plot_return_histograms", spy)
    return seen


def test_plot_histogram_keeps_every_cell_of_an_episodes_axis(tmp_path, monkeypatch):
    out = tmp_path / "run"
    frame = run_sweep({**ONE, "episodes": [2, 10]}, out, quiet=True)
    seen = _histograms(monkeypatch)
    plot_run(out)
    label = f"{STANDIN} cvar:0.2 episodes="
    # the second half of each cell (0-based): episode 1 of the 2-episode cell, 5-9 of the other
    assert {k: len(v) for k, v in seen["hist"].items()} == {label + "2": 1, label + "10": 5}
    tail = frame[(frame.episodes == 10) & (frame.episode >= 5)]["return"].to_numpy()
    np.testing.assert_array_equal(seen["hist"][label + "10"], tail)


def test_force_rerun_drops_stale_evaluate_files(tmp_path, monkeypatch):
    out = tmp_path / "run"
    run_sweep(ONE, out, quiet=True)
    evaluate_run(out, n_episodes=4)
    run_sweep(ONE, out, quiet=True)  # the same config: riskrl evaluate's files still hold
    assert (out / "evaluate.parquet").is_file() and (out / "evaluate_summary.csv").is_file()
    frame = run_sweep({**ONE, "seed": 1}, out, quiet=True, force=True)
    assert not (out / "evaluate.parquet").exists()
    assert not (out / "evaluate_summary.csv").exists()
    seen = _histograms(monkeypatch)
    plot_run(out)
    assert "training returns, second half" in seen["title"]
    (returns,) = seen["hist"].values()
    np.testing.assert_array_equal(returns, frame[frame.episode >= 3]["return"].to_numpy())


def test_force_onto_a_grid_with_a_new_axis_refills_the_axis_columns(tmp_path):
    """--force from episodes = 3 to episodes = [3, 4]: the reused cell (stored without an
    episodes column) must carry episodes = 3 in the merged table, not NaN; and back to one
    value the column goes away again."""
    from riskrl.experiments.report import cell_columns

    out = tmp_path / "run"
    first = run_sweep({**ONE, "episodes": 3}, out, quiet=True)
    assert "episodes" not in first.columns
    stored = {p: p.stat().st_mtime_ns for p in (out / "cells").glob("*[0-9a-f].parquet")}
    both = run_sweep({**ONE, "episodes": [3, 4]}, out, quiet=True, force=True)
    assert all(p.stat().st_mtime_ns == t for p, t in stored.items())  # reused, not rerun
    assert both["episodes"].notna().all()
    assert both.groupby("episodes").size().to_dict() == {3: 3, 4: 4}
    pd.testing.assert_frame_equal(strip(both[both.episodes == 3]).drop(columns="episodes"),
                                  strip(first))
    assert pd.read_parquet(out / "results.parquet")["episodes"].tolist() == [3] * 3 + [4] * 4
    # the per-cell summary (riskrl sweep's printout) keeps both cells
    assert both.groupby(cell_columns(both)).ngroups == 2
    # and the evaluation table too
    ev = run_sweep({**ONE, "episodes": [3, 4], "eval_episodes": 2}, out, quiet=True,
                   force=True)
    evaluation = pd.read_parquet(out / "evaluation.parquet")
    assert evaluation["episodes"].tolist() == [3, 3, 4, 4] and len(ev) == 7
    back = run_sweep({**ONE, "episodes": 4, "eval_episodes": 2}, out, quiet=True, force=True)
    assert "episodes" not in back.columns and len(back) == 4
    assert "episodes" not in pd.read_parquet(out / "evaluation.parquet").columns


def test_results_say_which_reward_the_returns_measure(local_run):
    out, frame = local_run
    expected = {STANDIN: "env", "ra-pbrl": "teacher"}
    for algo, grp in frame.groupby("algo"):
        assert set(grp["reward"]) == {expected[algo]}
    ev = pd.read_parquet(out / "evaluation.parquet")
    for algo, grp in ev.groupby("algo"):
        assert set(grp["reward"]) == {expected[algo]}


@pytest.mark.skipif("ra-pbrl" not in ALGOS, reason="RA-PbRL is not written yet")
def test_stale_pbrl_evaluation_is_redone(tmp_path):
    """A PbRL cell evaluated before evaluations were scored by the teacher's reward (its
    stored evaluation has no reward column) is redone; an env-reward cell is kept."""
    out = tmp_path / "run"
    config = {**CONFIG, "seed": 0, "risk": "cvar:0.5", "episodes": 6, "eval_episodes": 4}
    frame = run_sweep(config, out, workers=1, quiet=True)
    ev = pd.read_parquet(out / "evaluation.parquet")
    cells = {c["algo"]: c for c in expand_grid(resolve_config(config))}
    for cell in cells.values():  # as the old runner wrote them: env returns, no column
        path = out / "cells" / f"{cell['cell_id']}.eval.parquet"
        old = pd.read_parquet(path).drop(columns="reward").assign(**{"return": -1.0})
        _rundir.write_parquet(path, old)
    assert _rundir.stale_evaluation(out, cells["ra-pbrl"])
    assert not _rundir.stale_evaluation(out, cells[STANDIN])
    again = run_sweep(config, out, workers=1, quiet=True)
    pd.testing.assert_frame_equal(strip(again), strip(frame))
    merged = pd.read_parquet(out / "evaluation.parquet")
    redone = merged[merged.algo == "ra-pbrl"]
    pd.testing.assert_frame_equal(redone.reset_index(drop=True),
                                  ev[ev.algo == "ra-pbrl"].reset_index(drop=True))
    kept = merged[merged.algo == STANDIN]  # not redone: labelled with what it measured
    assert (kept["return"] == -1.0).all() and (kept["reward"] == "env").all()


def test_resume_with_other_code_warns_and_keeps_the_history(tmp_path):
    """Cells are keyed by their config, not by the code: resuming after an upgrade reuses
    them, which used to be silent (and meta.json forgot the code that computed them)."""
    cfg = {**CONFIG, "algo": STANDIN, "risk": "cvar:0.1", "seed": 0, "eval_episodes": 0}
    out = tmp_path / "run"
    frame = run_sweep(cfg, out, workers=1, quiet=True)
    meta = json.loads((out / "meta.json").read_text())
    assert [set(h) for h in meta["code_history"]] == [{"riskrl_version", "code_tree", "since"}]
    meta["code_history"][0]["riskrl_version"] = "0.0.1"  # as if an older riskrl ran it
    (out / "meta.json").write_text(json.dumps(meta))
    with pytest.warns(RuntimeWarning, match=r"computed by riskrl 0\.0\.1 .* Finished cells are reused"):
        again = run_sweep(cfg, out, workers=1, quiet=True)
    pd.testing.assert_frame_equal(strip(again), strip(frame))
    history = json.loads((out / "meta.json").read_text())["code_history"]
    assert [h["riskrl_version"] for h in history] == ["0.0.1", riskrl.__version__]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same code again: silent
        run_sweep(cfg, out, workers=1, quiet=True)


def test_evaluate_uses_the_saved_teacher_weights(tmp_path):
    """riskrl evaluate scores a preference learner with the w* it trained with (saved as
    agents/<cell>/teacher.json), not with w* rebuilt from the config by today's rule."""
    if "ra-pbrl" not in ALGOS:
        pytest.skip("ra-pbrl missing")
    out = tmp_path / "run"
    config = {**CONFIG, "algo": "ra-pbrl", "seed": 0, "risk": "cvar:0.5", "episodes": 4,
              "eval_episodes": 0}
    run_sweep(config, out, workers=1, quiet=True)
    (cell,) = expand_grid(resolve_config(config))
    path = out / "agents" / cell["cell_id"] / "teacher.json"
    w = json.loads(path.read_text())["w_star"]
    env, agent, kw = build_agent(cell)
    env.close()
    assert w == kw["teacher"].w_star.tolist()
    base = evaluate_run(out, n_episodes=5, write=False)
    assert abs(base["mean"].iloc[0]) > 1e-3  # (else doubling w* could not show)
    path.write_text(json.dumps({"w_star": [2.0 * x for x in w]}))  # as if trained with 2 w*
    doubled = evaluate_run(out, n_episodes=5, write=False)
    assert doubled["mean"].iloc[0] == pytest.approx(2.0 * base["mean"].iloc[0], rel=1e-12)
    path.unlink()  # a run saved before the file existed: rebuilt from the config, with a warning
    with pytest.warns(RuntimeWarning, match=r"no teacher.json .* rebuilt from the cell's config"):
        again = evaluate_run(out, n_episodes=5, write=False)
    assert again["mean"].iloc[0] == pytest.approx(base["mean"].iloc[0], rel=1e-12)


def test_stale_evaluation_of_an_agent_that_sets_the_horizon(tmp_path):
    """DeepPbRL's evaluations from before it was evaluated on its own horizon ran the env's
    (longer) episodes: without a reward column they are stale, as PbRL ones are."""
    out = tmp_path / "run"
    (out / "cells").mkdir(parents=True)
    cell = {"algo": "deep-pbrl", "cell_id": "abc", "algo_kwargs": {"horizon": 7}}
    old = pd.DataFrame({"algo": ["deep-pbrl"], "eval_episode": [0], "return": [1.0]})
    _rundir.write_parquet(out / "cells" / "abc.eval.parquet", old)
    assert _rundir.stale_evaluation(out, cell)
    assert not _rundir.stale_evaluation(out, {**cell, "algo": STANDIN})
    _rundir.write_parquet(out / "cells" / "abc.eval.parquet", old.assign(reward="env"))
    assert not _rundir.stale_evaluation(out, cell)


def test_a_cell_that_always_crashes_fails_alone(tmp_path):
    """A dead worker breaks every pending future of its pool: the local backend used to
    retry them together, so one crashing cell failed every unfinished cell, on every rerun.
    Now the cells a crash took down run again one per process, as Ray runs them."""
    from riskrl.experiments.sweep import SweepError

    config = {**CONFIG, "algo": "standin_agent:CrashSeedZeroStandIn", "risk": "cvar:0.1",
              "seed": [0, 1, 2, 3], "eval_episodes": 0}
    out = tmp_path / "run"
    with pytest.raises(SweepError, match=r"1 of 4 cells failed.*seed=0.*crashed 1 times"):
        run_sweep(config, out, workers=2, max_retries=1, quiet=True)
    assert len(list((out / "cells").glob("*[0-9a-f].parquet"))) == 3


def test_a_sweep_where_every_cell_failed_says_none_finished(tmp_path):
    """'the finished ones are saved ... re-run the same command to retry' was printed when no
    cell had finished, for a failure that a retry repeats."""
    from riskrl.experiments.sweep import SweepError

    config = {**CONFIG, "algo": "standin_agent:FailingStandIn", "risk": "cvar:0.1",
              "seed": [0, 1], "eval_episodes": 0}
    with pytest.raises(SweepError, match=r"2 of 2 cells failed; none finished \(the folder "
                                          r".* keeps the config; fix the cause below.*"
                                          r"RuntimeError: this stand-in always fails"):
        run_sweep(config, tmp_path / "run", workers=1, max_retries=0, quiet=True)
    # a cell's table from an earlier run is still in the folder (here planted; the cell is
    # rerun since its agent is missing): "none finished" would be wrong
    from riskrl.experiments import _rundir

    run_sweep({**config, "algo": "standin_agent:TabularStandIn"}, tmp_path / "other",
              workers=1, quiet=True)
    cell_id = expand_grid(resolve_config(config))[0]["cell_id"]
    table = next((tmp_path / "other" / "cells").glob("*[0-9a-f].parquet"))
    (tmp_path / "run" / "cells" / f"{cell_id}.parquet").write_bytes(table.read_bytes())
    assert cell_id in _rundir.finished_cells(tmp_path / "run")
    with pytest.raises(SweepError, match=r"2 of 2 cells failed; the finished ones are saved"):
        run_sweep(config, tmp_path / "run", workers=1, max_retries=0, quiet=True)


def _tiny_result(with_eval: bool = True):
    from types import SimpleNamespace

    frame = pd.DataFrame({"episode": [0, 1], "return": [1.0, 2.0]})
    ev = pd.DataFrame({"episode": [0], "return": [3.0]}) if with_eval else None
    return SimpleNamespace(frame=frame, eval_frame=ev, agent_files={"agent.json": b"{}"})


def test_an_interrupted_write_cell_leaves_no_finished_cell(tmp_path, monkeypatch):
    """The training table is written last: a cell whose config (or agent, or evaluation)
    could not be written is not listed as finished, so the next run redoes it."""
    cell = {"cell_id": "abc", "algo": STANDIN, "save_agent": True}

    def boom(*args, **kwargs):
        raise OSError("disk full")

    out = tmp_path / "run"
    with monkeypatch.context() as m:
        m.setattr(_rundir, "write_json", boom)
        with pytest.raises(OSError, match="disk full"):
            _rundir.write_cell(out, cell, _tiny_result())
    assert _rundir.finished_cells(out) == set()
    assert not (out / "cells" / "abc.parquet").exists()
    with monkeypatch.context() as m:
        m.setattr(_rundir, "atomic_write_bytes", boom)
        with pytest.raises(OSError, match="disk full"):
            _rundir.write_cell(out, cell, _tiny_result())
    assert _rundir.finished_cells(out) == set()
    _rundir.write_cell(out, cell, _tiny_result())  # uninterrupted: finished
    assert _rundir.finished_cells(out) == {"abc"}
    assert (out / "agents" / "abc" / "agent.json").read_bytes() == b"{}"
    assert pd.read_parquet(out / "cells" / "abc.eval.parquet")["return"].tolist() == [3.0]


def test_merge_removes_a_stale_evaluation_table(tmp_path):
    """No cell left with an evaluation: the merged evaluation.parquet of before goes."""
    out = tmp_path / "run"
    out.mkdir()
    pd.DataFrame({"return": [1.0]}).to_parquet(out / "evaluation.parquet")
    frame = _rundir.merge(out, [])
    assert not (out / "evaluation.parquet").exists()
    assert len(frame) == 0 and list(frame.columns) == list(RESULT_COLUMNS)
    assert len(pd.read_parquet(out / "results.parquet")) == 0
    _rundir.merge(out, [])  # and nothing to remove is no error
    assert not (out / "evaluation.parquet").exists()


def test_optima_differ_is_recorded_per_model(local_run):
    """SPEC §6: every experiment on random models reports where the mean- and CVaR-optimal
    policies differ. The column equals the planners' own answer for each cell's model, in
    the reward the cell is measured in (the stand-in: the env's; RA-PbRL: the teacher's)."""
    from riskrl.planning.nested import policies_differ
    from riskrl.planning.trajectory import trajectory_policies_differ

    out, frame = local_run
    assert frame.groupby(["algo", "risk", "seed"])["optima_differ"].nunique().eq(1).all()
    seen = set()
    for cell in expand_grid(resolve_config(CONFIG)):
        rows = frame[(frame.algo == cell["algo"]) & (frame.risk == cell["risk"])
                     & (frame.seed == cell["seed"])]
        env, agent, learn_kwargs = build_agent(cell)
        model = env.unwrapped.model
        alpha = float(cell["risk"].split(":")[1])
        teacher = learn_kwargs.get("teacher")
        # the documented objectives: RA-PbRL's default static one, the stand-in's nested
        objective = {STANDIN: "nested", "ra-pbrl": "static"}[cell["algo"]]
        want = (policies_differ(model, alpha, objective) if teacher is None else
                trajectory_policies_differ(model, teacher.w_star, teacher.embedding, alpha,
                                           objective))
        assert rows["optima_differ"].iloc[0] == float(want), cell["cell_id"]
        seen.add(want)
    assert seen == {True, False}  # (the grid has both kinds)


def test_optima_differ_is_nan_off_tabular_models_and_for_the_mean():
    frame = run_cell({"algo": "kovi", "env": "riskrl/TabularMDP-v0", "risk": "mean",
                      "seed": 0, "episodes": 2, "env_kwargs": TABULAR})
    assert frame["optima_differ"].isna().all()
    frame = run_cell({"algo": "ra-ucb", "env": "riskrl/RobotNavigation-v0", "risk": "cvar:0.1",
                      "seed": 0, "episodes": 1, "algo_kwargs": {"n_samples": 2}})
    assert frame["optima_differ"].isna().all()
