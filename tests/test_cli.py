"""The riskrl CLI: commands work, and user errors give one short line and exit code 2."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

import riskrl
from riskrl.cli import app

STANDIN_DIR = Path(__file__).resolve().parent / "experiments"
STANDIN = "standin_agent:TabularStandIn"
runner = CliRunner()


@pytest.fixture(autouse=True)
def _standin_importable(monkeypatch):
    monkeypatch.syspath_prepend(str(STANDIN_DIR))


def invoke(*args: str):
    return runner.invoke(app, list(args))


def test_version_and_help():
    result = invoke("--version")
    assert result.exit_code == 0 and result.output.strip() == f"riskrl {riskrl.__version__}"
    result = invoke("--help")
    for command in ("run", "sweep", "plot", "evaluate", "reproduce", "list", "demo"):
        assert command in result.output


@pytest.mark.parametrize("what, expected", [
    ("envs", ["riskrl/RobotNavigation-v0", "riskrl/TabularMDP-v0"]),
    ("algos", ["ra-ucb", "kovi", "icvar-rm", "ra-pbrl", "pbop", "icvar-rlhf"]),
    ("risks", ["mean", "cvar:ALPHA"]),
    ("reproductions", ["ra-ucb-navigation", "ra-pbrl-static", "halfcheetah"]),
])
def test_list(what, expected):
    result = invoke("list", what)
    assert result.exit_code == 0, result.output
    for name in expected:
        assert name in result.output


RUN = ["run", "--env", "riskrl/TabularMDP-v0", "--episodes", "3", "--out"]


def _user_error(tmp_path, args):
    """The output of a command that must fail as a user error: exit 2, no traceback."""
    (tmp_path / "typo.toml").write_text('algo = "kovi"\nenv = "riskrl/TabularMDP-v0"\n'
                                        'episode = 3\n')
    (tmp_path / "c.toml").write_text('algo = "kovi"\nenv = "riskrl/TabularMDP-v0"\n')
    (tmp_path / "afile").write_text("not a folder")
    result = invoke(*[a.replace("{tmp}", str(tmp_path)) for a in args])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    return result


@pytest.mark.parametrize("args, match", [
    (["run", "--algo", "ra-ubc", "--env", "riskrl/TabularMDP-v0", "--out", "{tmp}/r"],
     "Did you mean 'ra-ucb'?"),
    (["run", "--algo", "kovi", "--env", "riskrl/RobotNav-v0", "--out", "{tmp}/r"],
     "Did you mean 'riskrl/RobotNavigation-v0'?"),
    (["run", "--algo", "kovi", "--env", "riskrl/TabularMDP-v0", "--risk", "cvr:0.1",
      "--out", "{tmp}/r"], "--risk: Unknown risk measure 'cvr:0.1'"),
    (["run", "--algo", "kovi", "--env", "riskrl/TabularMDP-v0", "--episodes", "-5",
      "--out", "{tmp}/r"], "--episodes must be an int >= 1"),
    (["run", "--algo", "kovi", "--env", "riskrl/TabularMDP-v0", "--env-kwargs", "{bad",
      "--out", "{tmp}/r"], "--env-kwargs: not a valid JSON object"),
    (["sweep", "{tmp}/missing.toml"], "does not exist"),
    (["sweep", "{tmp}/typo.toml"], "unknown key 'episode'. Did you mean 'episodes'?"),
    (["plot", "{tmp}/nowhere"], "no results.parquet"),
    (["evaluate", "{tmp}/nowhere"], "does not exist"),
    (["reproduce", "ra-pbrl-statc"], "Did you mean 'ra-pbrl-static'?"),
    (["list", "algo"], "Did you mean 'algos'?"),
    (["run", "--algo", "kovi", "--env", "riskrl/TabularMDP-v0", "--algo-kwargs",
      '{"delta": null}', "--out", "{tmp}/r"], "--algo-kwargs: key 'delta' is null"),
    (["run", "--algo", "kovi", "--env", "riskrl/TabularMDP-v0", "--root-seed", "3",
      "--out", "{tmp}/r"], "--root-seed is the root of --n-seeds"),
    (["run", "--algo", "kovi", "--env", "riskrl/TabularMDP-v0", "--env-kwargs",
      "model=random,stationary=None", "--out", "{tmp}/r"],
     "--env-kwargs: stationary=None is not a value"),
    (["run", "--algo", "kovi", "--env", "riskrl/TabularMDP-v0", "--env-kwargs",
      "model=random,S=4.0.1", "--out", "{tmp}/r"],
     "--env-kwargs: the value of 'S' is not valid TOML: '4.0.1'"),
    (["run", "--algo", "kovi", "--env", "riskrl/TabularMDP-v0", "--algo-kwargs",
      "beta=1,beta=2", "--out", "{tmp}/r"], "--algo-kwargs: key 'beta' is given twice"),
    (["evaluate", "{tmp}/nowhere", "--seed", "-1"],
     "--seed must be an int >= 0. Got -1."),
    (["reproduce", "ra-pbrl-static", "--quick", "--seeds", "-1", "--out", "{tmp}/rp"],
     "'seeds' parameter of reproduce('ra-pbrl-static') must be a non-empty list"),
    (["reproduce", "ra-pbrl-static", "--quick", "--seeds", ",", "--out", "{tmp}/rp"],
     "--seeds must name at least one seed, e.g. 0,1,2. Got ','."),
    (["reproduce", "ra-pbrl-static", "--quick", "--seeds", "", "--out", "{tmp}/rp"],
     "--seeds must name at least one seed, e.g. 0,1,2. Got ''."),  # (ran the default seeds)
    (["run", "--algo", "icvar-rm", "--env", "riskrl/TabularMDP-v0", "--seed",
      "9223372036854775808", "--out", "{tmp}/r"],  # (failed in the cell, results int64)
     "--seed must be an int in [0, 2**63) or a list of them. Got 9223372036854775808"),
    (["run", "--algo", "pbop", "--env", "riskrl/TabularMDP-v0", "--risk", "mean", "--risk",
      "cvar:1", "--out", "{tmp}/r"],  # (two cells of the same runs)
     "--risk lists the same measure twice: 'mean' and 'cvar:1' (Expectation() and "
     "CVaR(alpha=1.0)) cannot be told apart (they agree to 1e-13"),
    (["reproduce", "ra-pbrl-nested", "--quick", "--seeds", "0,0", "--out", "{tmp}/rp"],
     "must not repeat a seed"),
    (["plot", "{tmp}/nowhere", "--out", "{tmp}/afile"],
     "--out '{tmp}/afile' exists and is not a directory."),
    (["reproduce", "ra-pbrl-static", "--quick", "--out", "{tmp}/afile"],
     "--out '{tmp}/afile' exists and is not a directory."),
    (["demo", "--out", "{tmp}/afile"], "--out '{tmp}/afile' exists and is not a directory."),
    (["run", "--algo", "deep-pbrl", "--env", "riskrl/RobotNavigation-v0", "--env-kwargs",
      "horizon=5", "--out", "{tmp}/r"],  # (failed in the cell, after a misleading refusal)
     "DeepPbRL needs a Box action space and flat Box observations"),
    (["run", "--algo", "deep-pbrl-neutral", "--env", "riskrl/TabularMDP-v0", "--out",
      "{tmp}/r"],  # (a raw TypeError from the env, in the cell)
     "'riskrl/TabularMDP-v0' has a Discrete action space. For discrete actions use RAUCB"),
    pytest.param(["run", "--algo", "ra-ucb", "--env", "riskrl/RiskyHalfCheetah-v0", "--risk",
                  "var:0.1", "--out", "{tmp}/r"],  # (the non-coherence hint came first)
                 "RAUCB needs an environment with a weak simulator",
                 marks=pytest.mark.skipif(importlib.util.find_spec("mujoco") is None,
                                          reason="mujoco (an optional extra) is not installed")),
    (["run", "--algo", "icvar-rm", "--env", "riskrl/TabularMDP-v0", "--teacher-kwargs",
      "temperature=2", "--out", "{tmp}/r"],
     "teacher_kwargs are given but no algorithm of the grid (icvar-rm) learns from a"),
])
def test_user_errors_exit_2_one_line_no_traceback(tmp_path, args, match):
    result = _user_error(tmp_path, args)
    assert match.replace("{tmp}", str(tmp_path)) in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert len(result.output) < 600
    assert not (tmp_path / "r").exists() and not (tmp_path / "rp").exists()


def test_real_process_exit_code_and_stderr(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "riskrl.cli", "run", "--algo", "ra-ubc", "--env",
         "riskrl/TabularMDP-v0", "--out", str(tmp_path / "r")],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.startswith("Error: ") and "Traceback" not in proc.stderr
    assert "Did you mean 'ra-ucb'?" in proc.stderr and proc.stdout == ""


def test_run_plot_evaluate(tmp_path):
    out = tmp_path / "run"
    args = ["run", "--algo", "standin_agent:TabularStandIn", "--env", "riskrl/TabularMDP-v0",
            "--risk", "cvar:0.2", "--seed", "0", "--seed", "3", "--episodes", "12",
            "--env-kwargs", "model=random,S=3,A=2,H=4", "--algo-kwargs", '{"epsilon": 0.5}',
            "--out", str(out), "--quiet"]
    result = invoke(*args)
    assert result.exit_code == 0, result.output
    frame = pd.read_parquet(out / "results.parquet")
    assert sorted(frame["seed"].unique()) == [0, 3] and len(frame) == 24
    assert (out / "config.toml").read_text().count("epsilon = 0.5") == 1
    result = invoke("plot", str(out))
    assert result.exit_code == 0 and "regret_curves.png" in result.output
    (tmp_path / "afile").write_text("x")  # a folder inside a file: one line, no traceback
    result = invoke("plot", str(out), "--out", str(tmp_path / "afile" / "figs"))
    assert result.exit_code == 2 and result.output.startswith("Error: ")
    assert len(result.output.strip().splitlines()) == 1
    assert (out / "return_histograms.png").is_file()
    result = invoke("evaluate", str(out), "--episodes", "20")
    assert result.exit_code == 0, result.output
    for col in ("mean", "std", "cvar_0.05", "cvar_0.1", "cvar_0.25", "min"):
        assert col in result.output
    summary = pd.read_csv(out / "evaluate_summary.csv")
    assert summary["n"].tolist() == [20, 20]
    assert (summary["cvar_0.1"] <= summary["mean"] + 1e-12).all()
    # the same command again resumes (nothing to do); a changed one is refused
    assert invoke(*args).exit_code == 0
    changed = invoke(*[a if a != "12" else "13" for a in args])
    assert changed.exit_code == 2 and "--force" in changed.output


def test_null_kwarg_then_corrected_command(tmp_path):
    out = str(tmp_path / "r")
    args = ["run", "--algo", STANDIN, "--env", "riskrl/TabularMDP-v0", "--episodes", "2",
            "--env-kwargs", "model=random,S=3,A=2,H=3", "--out", out, "--quiet"]
    bad = invoke(*args, "--algo-kwargs", '{"epsilon": null}')
    assert bad.exit_code == 2 and "--algo-kwargs: key 'epsilon' is null" in bad.output
    assert not Path(out).exists()
    good = invoke(*args, "--algo-kwargs", '{"epsilon": 0.5}')
    assert good.exit_code == 0, good.output
    assert len(pd.read_parquet(Path(out) / "results.parquet")) == 2


def test_sweep_ray_address_unreachable(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray", reason="Ray is not installed (optional extra riskrl[ray])")

    def no_cluster(**kwargs):
        raise ConnectionError("Could not find any running Ray instance.")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", no_cluster)
    toml = tmp_path / "small.toml"
    toml.write_text(f'algo = "{STANDIN}"\nenv = "riskrl/TabularMDP-v0"\nepisodes = 2\n')
    result = invoke("sweep", str(toml), "--backend", "ray", "--address", "auto", "--out",
                    str(tmp_path / "r"))
    assert result.exit_code == 2, result.output
    assert result.output.startswith("Error: --backend ray could not join the Ray cluster at "
                                    "--address 'auto': Could not find any running Ray")
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_sweep_summary_one_row_per_episodes_value(tmp_path):
    toml = tmp_path / "ep.toml"
    toml.write_text(f'algo = "{STANDIN}"\nenv = "riskrl/TabularMDP-v0"\nseed = [0, 1]\n'
                    'episodes = [2, 10]\n[env_kwargs]\nmodel = "random"\nS = 3\nA = 2\n'
                    'H = 3\n')
    out = tmp_path / "r"
    result = invoke("sweep", str(toml), "--out", str(out), "--workers", "1")
    assert result.exit_code == 0, result.output
    frame = pd.read_parquet(out / "results.parquet")
    rows = [line.split() for line in result.output.splitlines() if line.startswith(STANDIN)]
    assert [r[3] for r in rows] == ["2", "10"]  # the episodes column, one row each
    for r in rows:
        cell = frame[frame.episodes == int(r[3])]
        last = cell[cell.episode >= cell.episode.max() * 0.9]
        assert r[4] == "2"  # seeds
        assert float(r[5]) == pytest.approx(last["return"].mean(), abs=6e-4)
        regret = cell.groupby("seed")["regret"].sum().mean()
        assert float(r[6]) == pytest.approx(regret, abs=6e-4)


@pytest.mark.parametrize("text, expected", [
    ("stationary=False", {"stationary": False}),
    ("stationary=FALSE,plant_risky_action=True", {"stationary": False,
                                                  "plant_risky_action": True}),
    ("stationary=false", {"stationary": False}),
    ("model=random,S=4,A=3,H=6", {"model": "random", "S": 4, "A": 3, "H": 6}),
    ("risk_prob=0.02,reward_high=2.5", {"risk_prob": 0.02, "reward_high": 2.5}),
    ('w_star=[0.1, 0.2],name="a b"', {"w_star": [0.1, 0.2], "name": "a b"}),
    ("w_star=[1,2,3],cap=2", {"w_star": [1, 2, 3], "cap": 2}),
    ("kind=capped_visit,over=state", {"kind": "capped_visit", "over": "state"}),
    ("x=Inf", {"x": float("inf")}),
    # commas inside strings and tables do not split pairs; unquoted paths are strings
    ('s="a,b=c",x=1', {"s": "a,b=c", "x": 1}),
    ('embedding={kind="capped_visit", cap=2},seed2=3',
     {"embedding": {"kind": "capped_visit", "cap": 2}, "seed2": 3}),
    ("xml_file=/home/me/c.xml,a=./a,b=~/a,c=.venv", {"xml_file": "/home/me/c.xml", "a": "./a",
                                                    "b": "~/a", "c": ".venv"}),
    ("p=runs/x=1/y,d=a b,v=-3,e=1e-3", {"p": "runs/x=1/y", "d": "a b", "v": -3, "e": 0.001}),
])
def test_parse_kwargs_values(text, expected):
    from riskrl.cli import _parse_kwargs

    got = _parse_kwargs(text, "--env-kwargs")
    assert got == expected
    assert all(type(got[k]) is type(v) for k, v in expected.items())  # False, not "False"


def test_run_env_kwargs_false_is_a_boolean(tmp_path):
    """--env-kwargs stationary=False must reach random_mdp as False (the string "False" is
    truthy: the model would silently be stationary)."""
    import tomllib

    from riskrl.experiments.algorithms import build_env

    out = tmp_path / "r"
    result = invoke("run", "--algo", STANDIN, "--env", "riskrl/TabularMDP-v0", "--episodes",
                    "2", "--env-kwargs", "model=random,S=3,A=2,H=3,stationary=False",
                    "--out", str(out), "--quiet")
    assert result.exit_code == 0, result.output
    with open(out / "config.toml", "rb") as fh:
        saved = tomllib.load(fh)["env_kwargs"]
    assert saved["stationary"] is False
    _, model = build_env("riskrl/TabularMDP-v0", saved, 0)
    assert not model.is_stationary


def test_kwargs_help_states_the_rule():
    import re

    result = invoke("run", "--help")
    assert result.exit_code == 0
    text = re.sub(r"[\s│]+", " ", result.output)  # rich's box and line wrapping
    assert "true/false in any case are booleans" in text
    assert "none/null or a broken number, list, table or string is an error" in text


USER_ENV = '''
import gymnasium
import numpy as np
from gymnasium import spaces


class RandomWalk(gymnasium.Env):
    """A user's own env with a weak simulator (1-D walk, reward tanh(x))."""

    def __init__(self, horizon=4):
        self.horizon, self.reward_bounds = horizon, (-1.0, 1.0)
        self.observation_space = spaces.Box(-10.0, 10.0, (1,), np.float64)
        self.action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = np.zeros(1), 0
        return self.x.copy(), {}

    def step(self, a):
        self.x = np.clip(self.x + a - 0.5 + 0.1 * self.np_random.normal(size=1), -10, 10)
        self.t += 1
        return self.x.copy(), float(np.tanh(self.x[0])), False, self.t >= self.horizon, {}

    def sample_transitions(self, states, actions, m, rng, step=None):
        rng = np.random.default_rng(rng)
        x = np.asarray(states, dtype=float).reshape(-1, 1)
        move = (np.asarray(actions) - 0.5)[:, None, None]
        nxt = np.clip(x[:, None] + move + 0.1 * rng.normal(size=(len(x), m, 1)), -10, 10)
        return nxt, np.tanh(nxt[..., 0]), np.zeros((len(x), m), dtype=bool)


gymnasium.register("UserWalk-v0", entry_point=RandomWalk)
'''


def test_a_users_own_env_through_gymnasiums_module_form(tmp_path):
    """riskrl run/evaluate take Gymnasium's 'module:EnvName-v0' id: the module (on
    PYTHONPATH, also for the sweep's worker processes) registers the env. An unimportable
    module is one clear line."""
    import os

    (tmp_path / "user_walk.py").write_text(USER_ENV)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    out = tmp_path / "run"

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "riskrl.cli", *args], capture_output=True,
                              text=True, timeout=300, env=env, cwd=tmp_path)

    done = cli("run", "--algo", "ra-ucb", "--env", "user_walk:UserWalk-v0", "--episodes", "3",
               "--algo-kwargs", "n_samples=3", "--out", str(out), "--quiet")
    assert done.returncode == 0, done.stderr
    frame = pd.read_parquet(out / "results.parquet")
    assert len(frame) == 3 and set(frame["env"]) == {"user_walk:UserWalk-v0"}
    evaluated = cli("evaluate", str(out), "--episodes", "5")
    assert evaluated.returncode == 0, evaluated.stderr
    assert pd.read_csv(out / "evaluate_summary.csv")["n"].tolist() == [5]
    typo = cli("run", "--algo", "ra-ucb", "--env", "user_walk:UserWlak-v0", "--out",
               str(tmp_path / "typo"))
    assert typo.returncode == 2 and ("module 'user_walk' was imported but registers no "
                                     "environment 'UserWlak-v0'. Did you mean 'UserWalk-v0'? "
                                     "It registers: UserWalk-v0.") in typo.stderr, typo.stderr
    missing = cli("run", "--algo", "ra-ucb", "--env", "no_such_module:UserWalk-v0",
                  "--out", str(tmp_path / "other"))
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    assert "its module 'no_such_module' could not be imported" in missing.stderr


def test_risk_neutral_algorithms_in_a_risk_grid_are_noted(tmp_path):
    """KOVI ignores the risk: a grid of two risks runs it once per seed, and says so."""
    result = invoke("run", "--algo", "kovi", "--env", "riskrl/TabularMDP-v0", "--risk",
                    "cvar:0.1", "--risk", "cvar:0.5", "--episodes", "2", "--algo-kwargs",
                    "kernel=onehot", "--out", str(tmp_path / "k"))
    assert result.exit_code == 0, result.output
    assert "note: kovi ignores the risk measure: one run per seed with risk 'mean'" in (
        result.output)
    assert pd.read_parquet(tmp_path / "k" / "results.parquet")["risk"].unique().tolist() == [
        "mean"]


def test_unknown_algo_kwargs_list_only_what_the_user_may_set(tmp_path):
    result = invoke("run", "--algo", "ra-ucb", "--env", "riskrl/RobotNavigation-v0",
                    "--algo-kwargs", "n_sample=5", "--out", str(tmp_path / "r"))
    assert result.exit_code == 2 and "Did you mean 'n_samples'?" in result.output
    listed = result.output.split("Valid values are: ")[1].split(".")[0]
    assert "n_samples" in listed and "risk" not in listed.split(", ")
    assert "seed" not in listed.split(", ")


def test_list_risks_says_what_each_form_is():
    """One line per string form with its measure, parameter range and coherence, matching
    the measures' own classes and constraint tables."""
    from riskrl.risk import RISK_FORMS, risk_measure

    *lines, own = invoke("list", "risks").output.strip().splitlines()
    assert len(lines) == len(RISK_FORMS)
    assert own.startswith("(your own measure: 'module:name:P1:...'")
    for form, line in zip(RISK_FORMS, lines):
        assert line.split()[0] == form
        example = form.split(":")[0] + (":0.5" if ":" in form else "")
        rho = risk_measure(example)
        assert type(rho).__name__ in line
        assert line.endswith("(not coherent)") != rho.is_coherent


def test_summary_says_n_a_where_there_is_no_regret(tmp_path):
    """Outside tabular models there is no exact optimum: the summary prints n/a, not nan; a
    tabular run prints its number."""
    def summary_row(algo, env, episodes, out):
        result = invoke("run", "--algo", algo, "--env", env, "--episodes", episodes, "--out",
                        str(tmp_path / out))
        assert result.exit_code == 0, result.output
        return next(line for line in result.output.splitlines() if line.startswith(algo + " "))

    row = summary_row("kovi", "riskrl/RobotNavigation-v0", "2", "nav")
    assert row.split()[-2] == "n/a" and "nan" not in row
    row = summary_row("icvar-rm", "riskrl/TabularMDP-v0", "3", "tab")
    # the cumulative regret, a number, then whether the model's optima differ (SPEC §6)
    assert float(row.split()[-3]) >= 0 and row.split()[-2] in ("0/1", "1/1")


def test_evaluate_out_of_sample_with_env_kwargs(tmp_path):
    """riskrl evaluate --env-kwargs split=test scores the forex agents on the test split (the
    run trained on train), recorded in eval_env_kwargs; the numbers are those of
    evaluate_policy on a test-split env."""
    import json

    import gymnasium

    from riskrl.agents import RAUCB
    from riskrl.experiments.evaluation import evaluate_policy

    out = tmp_path / "fx"
    assert invoke("run", "--algo", "ra-ucb", "--env", "riskrl/ForexTrading-v0", "--env-kwargs",
                  "split=train,horizon=12", "--episodes", "2", "--algo-kwargs", "n_samples=2",
                  "--out", str(out), "--quiet").exit_code == 0
    result = invoke("evaluate", str(out), "--episodes", "6", "--env-kwargs", "split=test")
    assert result.exit_code == 0, result.output
    summary = pd.read_csv(out / "evaluate_summary.csv")
    assert json.loads(summary["eval_env_kwargs"][0]) == {"split": "test"}
    test_env = gymnasium.make("riskrl/ForexTrading-v0", split="test", horizon=12)
    agent_dir = next((out / "agents").iterdir())
    agent = RAUCB.load(agent_dir, test_env)
    expected = evaluate_policy(test_env, agent.act, 6, seed=0, max_steps=12)
    frame = pd.read_parquet(out / "evaluate.parquet")
    np.testing.assert_allclose(frame["return"].to_numpy(), expected, rtol=0, atol=1e-15)
    train = invoke("evaluate", str(out), "--episodes", "6")
    assert train.exit_code == 0
    # the test-split evaluation is kept beside the training env's (it was overwritten)
    summary = pd.read_csv(out / "evaluate_summary.csv")
    assert summary["eval_env_kwargs"].tolist() == ['{"split": "test"}', "{}"]
    frame = pd.read_parquet(out / "evaluate.parquet")
    test_rows = frame[frame["eval_env_kwargs"] == '{"split": "test"}']
    np.testing.assert_allclose(test_rows["return"].to_numpy(), expected, rtol=0, atol=1e-15)
    assert not np.allclose(frame[frame["eval_env_kwargs"] == "{}"]["return"], expected)
    # the same evaluation again replaces its own rows only
    assert invoke("evaluate", str(out), "--episodes", "4", "--env-kwargs",
                  "split=test").exit_code == 0
    summary = pd.read_csv(out / "evaluate_summary.csv")
    assert summary["eval_env_kwargs"].tolist() == ["{}", '{"split": "test"}']
    assert summary["n"].tolist() == [6, 4]
    assert len(pd.read_parquet(out / "evaluate.parquet")) == 10
    # the histograms name the env of each evaluation
    import riskrl.experiments.plotting as plotting
    from riskrl.experiments.report import plot_run

    seen = {}
    original = plotting.plot_return_histograms
    try:
        plotting.plot_return_histograms = lambda data, path, **kw: seen.update(data) or path
        plot_run(out)
    finally:
        plotting.plot_return_histograms = original
    assert sorted(seen) == ["ra-ucb cvar:0.1", "ra-ucb cvar:0.1 split=test"]


def test_a_misspelled_env_kwarg_is_named_with_a_suggestion(tmp_path):
    result = invoke("run", "--algo", "ra-ucb", "--env", "riskrl/ForexTrading-v0", "--env-kwargs",
                    "windw=6", "--episodes", "2", "--out", str(tmp_path / "r"))
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
    assert ("Unknown argument of environment 'riskrl/ForexTrading-v0' (env_kwargs) 'windw'. "
            "Did you mean 'window'?") in result.output


def test_unknown_teacher_kwargs_list_w_star_too(tmp_path):
    result = invoke("run", "--algo", "ra-pbrl", "--env", "riskrl/TabularMDP-v0", "--env-kwargs",
                    "model=random,S=2,A=2,H=3", "--teacher-kwargs", "tempreature=1",
                    "--episodes", "2", "--out", str(tmp_path / "r"))
    assert result.exit_code == 2 and "Did you mean 'temperature'?" in result.output
    assert "Valid values are: link, mistake_prob, temperature, w_star." in result.output


@pytest.mark.parametrize("workers, group", [(1, False), (2, False), (2, True)])
def test_sigterm_is_handled_as_ctrl_c(tmp_path, workers, group):
    """kill (a scheduler's time limit) ended a sweep by the default handler (exit -15) with no
    merged table; now it merges the finished cells and says how to resume, as Ctrl-C does,
    whether the signal goes to the parent alone or to the whole group (workers too)."""
    import os
    import signal
    import time

    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "riskrl.cli", "run", "--algo", "kovi", "--env",
         "riskrl/TabularMDP-v0", "--env-kwargs", "model=random,S=3,A=2,H=3", "--episodes",
         "300", "--n-seeds", "200", "--out", str(out), "--quiet", "--no-save-agent",
         "--workers", str(workers)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list((out / "cells").glob("*.parquet"))) < 2:
        time.sleep(0.05)
    start = time.monotonic()
    if group:
        os.killpg(proc.pid, signal.SIGTERM)
    else:
        proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert time.monotonic() - start < 20  # (running cells are dropped, not waited for)
    assert proc.returncode == 143, err
    assert "Interrupted: finished cells are saved" in err and "Traceback" not in err
    frame = pd.read_parquet(out / "results.parquet")
    finished = len(list((out / "cells").glob("*.parquet")))
    assert 2 <= finished < 200 and frame["seed"].nunique() == finished


def test_warnings_print_as_one_plain_line(tmp_path):
    """A warning printed its file, line number and source line; and on forex (per-step
    rewards of order 1e-3) RA-UCB's default beta = 1 saturated every Q, silently."""
    proc = subprocess.run(
        [sys.executable, "-m", "riskrl.cli", "run", "--algo", "ra-ucb", "--env",
         "riskrl/ForexTrading-v0", "--episodes", "10", "--algo-kwargs", "n_samples=2",
         "--quiet", "--no-save-agent", "--out", str(tmp_path / "fx")],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.startswith("warning: RAUCB: in the last half of the episodes, 100% of "
                                  "the greedy decisions had every action's Q at its upper "
                                  "clip bound"), proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and ".py:" not in proc.stderr


@pytest.mark.parametrize(("args", "match"), [
    (["evaluate", "{tmp}", "--episodes", "0"], "--episodes must be an int >= 1. Got 0."),
    (["evaluate", "{tmp}", "--seed", "-1"], "--seed must be an int >= 0. Got -1."),
    (["sweep", "{tmp}/c.toml", "--workers", "0"], "--workers must be an int >= 1. Got 0."),
    (["sweep", "{tmp}/c.toml", "--max-retries", "-1"], "--max-retries must be an int >= 0"),
    (["sweep", "{tmp}/c.toml", "--backend", "lcoal"],
     "--backend must be one of local, ray. Got 'lcoal'. Did you mean 'local'?"),
    (["run", "--algo", "kovi", "--env", "riskrl/TabularMDP-v0", "--out", "{tmp}/r",
      "--workers", "0"], "--workers must be an int >= 1. Got 0."),
    (["run", "--algo", "ra-ucb", "--env", "riskrl/TabularMDP-v0", "--out", "{tmp}/r",
      "--risk", "cvar_1.5"], "Did you mean 'cvar:1.5'?"),
    (["run", "--algo", "ra-ucb", "--env", "riskrl/TabularMDP-v0", "--out", "{tmp}/r",
      "--risk", "cvar"], r"must have the form 'cvar:ALPHA' (1 parameter). Got 0"),
    (["run", "--algo", "ra-ucb", "--env", "riskrl/TabularMDP-v0", "--out", "{tmp}/r",
      "--risk", "var:0.1", "--episodes", "1"],
     "(on the command line: --algo-kwargs allow_noncoherent=true)"),
])
def test_messages_name_the_flags_the_user_typed(tmp_path, args, match):
    """The messages named the functions behind the flags (evaluate_run's 'n_episodes',
    run_sweep's 'workers'), said '1 to 1 parameters', and suggested 'cvar' for 'cvar_1.5'."""
    result = _user_error(tmp_path, args)
    assert match in result.output.replace("\n", " "), result.output
