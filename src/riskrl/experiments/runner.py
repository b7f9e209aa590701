"""One grid cell of an experiment: build the env and agent, learn, evaluate, tabulate.

:func:`run_cell` is the unit of work of every sweep backend: a pure function of the cell's
config (same config, same numbers, on any machine), returning a long table with one row per
training episode. :func:`execute_cell` also returns the evaluation returns and the saved
agent's files as bytes, so a worker on another machine (Ray) needs no shared filesystem:
the driver writes everything.
"""

from __future__ import annotations

import inspect
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["RESULT_COLUMNS", "EVAL_COLUMNS", "CellResult", "run_cell", "execute_cell",
           "optima_differ"]

#: Columns of ``results.parquet`` (extra grid axes such as ``episodes`` are appended).
#: ``reward`` says what ``return`` measures (``riskrl.experiments.algorithms.REWARD_SOURCES``):
#: ``"teacher"``, the simulated teacher's r(xi) = <w*, phi(xi)> (the preference-based agents,
#: whose regret is in that reward too), or ``"env"``, the sum of the env's rewards.
#: ``optima_differ`` (1.0 / 0.0) says, on a tabular model with a CVaR_alpha risk (alpha < 1),
#: whether the cell's mean-optimal policy is strictly suboptimal for its CVaR objective (the
#: agent's static or nested one, in the reward it is measured in): a risk-aware learner can
#: only beat a risk-neutral one where it is 1 (SPEC §6). NaN elsewhere.
RESULT_COLUMNS = ("algo", "env", "risk", "seed", "episode", "return", "reward", "regret",
                  "optima_differ", "wall_time")
#: Columns of ``evaluation.parquet`` (and ``riskrl evaluate``'s ``evaluate.parquet``): the
#: learned policy's ``return`` per evaluation episode, in the same reward as the training
#: ``return`` of its cell (column ``reward``).
EVAL_COLUMNS = ("algo", "env", "risk", "seed", "eval_episode", "return", "reward")


#: Beside a saved preference learner (``agents/<cell>/``): the teacher's true weights w*, so
#: that ``riskrl evaluate`` scores in the reward the agent was trained and measured in.
TEACHER_FILE = "teacher.json"


@dataclass
class CellResult:
    """What a worker sends back for one cell.

    Attributes
    ----------
    frame : pandas.DataFrame
        Training table, columns :data:`RESULT_COLUMNS` (+ extra grid axes).
    eval_frame : pandas.DataFrame or None
        Evaluation returns of the learned policy (``eval_episodes`` > 0): columns
        :data:`EVAL_COLUMNS` (+ extra grid axes).
    agent_files : dict of str to bytes or None
        The files ``agent.save`` wrote, by relative path.
    seconds : float
        Wall time of the whole cell.
    """

    frame: Any
    eval_frame: Any = None
    agent_files: dict[str, bytes] | None = None
    seconds: float = 0.0


def _labels(cell: dict[str, Any], n: int) -> dict[str, Any]:
    out: dict[str, Any] = {
        "algo": np.full(n, cell["algo"], dtype=object),
        "env": np.full(n, cell["env"], dtype=object),
        "risk": np.full(n, cell["risk"], dtype=object),
        "seed": np.full(n, int(cell["seed"]), dtype=np.int64),
    }
    return out


def _axes(cell: dict[str, Any], data: dict[str, Any], n: int) -> dict[str, Any]:
    for axis in cell.get("grid_axes", ()):
        if axis not in data:
            data[axis] = np.full(n, cell[axis])
    return data


def optima_differ(env: Any, agent: Any, cell: dict[str, Any], teacher: Any = None) -> float:
    """1.0 if the mean-optimal policy of the cell's tabular model is strictly suboptimal for
    the cell's CVaR_alpha objective (alpha < 1), 0.0 if not, NaN where that does not apply
    (no tabular model, another risk measure).

    The objective is the agent's own ``objective`` where it has one ("static" or "nested";
    RA-PbRL and ICVaR-RLHF default to static), else nested (RA-UCB, ICVaR-RM); with a
    preference teacher, in its trajectory reward
    <w*, phi(xi)> (:func:`riskrl.planning.trajectory.trajectory_policies_differ`), else in the
    model's rewards (:func:`riskrl.planning.nested.policies_differ`, ``"value"`` criterion).
    """
    from riskrl.risk import CVaR, risk_measure

    model = getattr(getattr(env, "unwrapped", env), "model", None)
    if model is None or not hasattr(model, "P"):
        return float("nan")
    try:
        rho = risk_measure(cell["risk"])
    except ValueError:
        return float("nan")
    if type(rho) is not CVaR or rho.alpha >= 1.0:
        return float("nan")
    objective = getattr(agent, "objective", "nested")
    objective = objective if objective in ("static", "nested") else "nested"
    if teacher is not None:
        from riskrl.planning.trajectory import trajectory_policies_differ

        return float(trajectory_policies_differ(model, teacher.w_star, teacher.embedding,
                                                rho.alpha, objective))
    from riskrl.planning.nested import policies_differ

    return float(policies_differ(model, rho.alpha, objective))


def _training_frame(cell: dict[str, Any], history: Any, reward: str,
                    differ: float = float("nan")) -> Any:
    import pandas as pd

    returns = np.asarray(history.returns, dtype=np.float64).ravel()
    n = returns.size
    regret = getattr(history, "regret", None)
    regret = np.full(n, np.nan) if regret is None else np.asarray(regret, np.float64).ravel()
    wall = getattr(history, "wall_time", None)
    wall = np.full(n, np.nan) if wall is None else np.asarray(wall, np.float64).ravel()
    data = _labels(cell, n)
    data.update({"episode": np.arange(n, dtype=np.int64), "return": returns,
                 "reward": np.full(n, reward, dtype=object), "regret": regret,
                 "optima_differ": np.full(n, differ), "wall_time": wall})
    return pd.DataFrame(_axes(cell, data, n))


def _learn(agent: Any, cell: dict[str, Any], learn_kwargs: dict[str, Any],
           progress: bool) -> Any:
    params = inspect.signature(agent.learn).parameters
    kwargs = dict(learn_kwargs)
    if "progress" in params:
        kwargs["progress"] = progress
    return agent.learn(int(cell["episodes"]), **kwargs)


def _agent_files(agent: Any) -> dict[str, bytes] | None:
    if not callable(getattr(agent, "save", None)):
        return None
    with tempfile.TemporaryDirectory(prefix="riskrl-agent-") as tmp:
        agent.save(tmp)
        root = Path(tmp)
        return {str(p.relative_to(root)): p.read_bytes()
                for p in sorted(root.rglob("*")) if p.is_file()}


def execute_cell(cell: dict[str, Any], progress: bool = False) -> CellResult:
    """Run one resolved grid cell: learn, then evaluate and save the agent if asked.

    Parameters
    ----------
    cell : dict
        A cell of :func:`riskrl.experiments.config.expand_grid`.
    progress : bool, default=False
        Passed to the agent's ``learn`` where it takes one (a per-run progress bar).

    Returns
    -------
    CellResult

    Notes
    -----
    An agent that learns from a teacher's preferences (``learn(..., teacher)``) is trained,
    and its regret measured, in the teacher's trajectory reward r(xi) = <w*, phi(xi)>, which
    is not the env's reward unless ``w_star = "rewards"``: its evaluation episodes are scored
    by that same teacher reward (``reward = "teacher"``), the others by the env's return
    (``reward = "env"``). The evaluation env is the training env (an agent's own ``horizon``
    included, see :func:`riskrl.experiments.algorithms.build_agent`).
    """
    import pandas as pd

    from riskrl.experiments.algorithms import (
        STREAMS,
        agent_horizon,
        build_agent,
        teacher_score,
    )
    from riskrl.experiments.evaluation import evaluate_policy

    start = time.perf_counter()
    env, agent, learn_kwargs = build_agent(cell)
    try:
        teacher = learn_kwargs.get("teacher")
        reward = "env" if teacher is None else "teacher"
        history = _learn(agent, cell, learn_kwargs, progress)
        frame = _training_frame(cell, history, reward, optima_differ(env, agent, cell, teacher))
        eval_frame = None
        n_eval = int(cell.get("eval_episodes", 0))
        if n_eval > 0:
            seed = np.random.SeedSequence(int(cell["seed"]), spawn_key=(STREAMS["evaluation"],))
            score = None if teacher is None else teacher_score(teacher)
            returns = evaluate_policy(env, agent.act, n_eval, seed=seed, trajectory_score=score,
                                      max_steps=agent_horizon(type(agent),
                                                              cell.get("algo_kwargs")))
            data = _labels(cell, n_eval)
            data.update({"eval_episode": np.arange(n_eval, dtype=np.int64), "return": returns,
                         "reward": np.full(n_eval, reward, dtype=object)})
            eval_frame = pd.DataFrame(_axes(cell, data, n_eval))
        files = _agent_files(agent) if cell.get("save_agent", True) else None
        if files is not None and teacher is not None:  # riskrl evaluate scores with this w*
            files[TEACHER_FILE] = json.dumps(
                {"w_star": np.asarray(teacher.w_star, dtype=np.float64).tolist()}).encode()
    finally:
        env.close()
    return CellResult(frame, eval_frame, files, time.perf_counter() - start)


def run_cell(config: dict[str, Any], *, progress: bool = False,
             agent_dir: str | os.PathLike | None = None) -> Any:
    """Run one experiment cell and return its training table.

    Parameters
    ----------
    config : dict
        Scalar ``algo``, ``env``, ``risk``, ``seed``, ``episodes`` and optional
        ``env_kwargs``, ``algo_kwargs``, ``teacher_kwargs``, ``eval_episodes`` (keys as in
        :mod:`riskrl.experiments.config`; a grid of one cell). Defaults are filled and the
        config is validated first.
    progress : bool, default=False
        Show the agent's per-run progress bar.
    agent_dir : path-like or None
        Where to save the learned agent (``agent.save``); None: not saved.

    Returns
    -------
    frame : pandas.DataFrame
        One row per training episode, columns ``algo, env, risk, seed, episode, return,
        reward, regret, optima_differ, wall_time`` (:data:`RESULT_COLUMNS`); ``reward`` says
        what ``return`` measures (``"teacher"``: the teacher's r(xi) = <w*, phi(xi)>, for the
        preference-based agents; ``"env"``: the env's return); ``regret`` is NaN where the optimum is unknown, ``wall_time`` is
        seconds since ``learn`` started (the only column that differs between reruns).
    """
    from riskrl.experiments.config import ConfigError, expand_grid, resolve_config

    resolved = resolve_config({**config, "save_agent": agent_dir is not None}, "run_cell")
    cells = expand_grid(resolved)
    if len(cells) != 1:
        raise ConfigError(f"run_cell runs one cell; this config has a grid of {len(cells)}. "
                          "Use run_sweep.")
    result = execute_cell(cells[0], progress=progress)
    if agent_dir is not None and result.agent_files:
        from riskrl._io import atomic_write_bytes

        for rel, data in result.agent_files.items():
            atomic_write_bytes(Path(agent_dir) / rel, data)
    return result.frame
