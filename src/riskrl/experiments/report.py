"""Reports from a run directory: figures (``riskrl plot``) and policy evaluation
(``riskrl evaluate``).

Curves and histograms are labelled by algorithm and risk (plus any other grid axis that
varies, e.g. ``episodes``); a label's band is over its seeds.
"""

from __future__ import annotations

import json
import os
import re
from numbers import Integral
from pathlib import Path
from typing import Any

import numpy as np

from riskrl._validation import Interval, validate_parameter
from riskrl.errors import InvalidParameterError

__all__ = ["plot_run", "evaluate_run", "run_labels", "cell_columns"]


def run_labels(frame: Any) -> Any:
    """A label per row: ``"<algo> <risk>"`` (+ ``key=value`` of other varying axes)."""
    label = frame["algo"].astype(str) + " " + frame["risk"].astype(str)
    if frame["env"].nunique() > 1:
        label = label + " " + frame["env"].astype(str)
    if "episodes" in frame.columns:
        label = label + " episodes=" + frame["episodes"].astype(str)
    if "reward" in frame.columns and frame["reward"].nunique() > 1:  # two kinds of return
        label = label + frame["reward"].map({"teacher": " (teacher r(xi))",
                                             "env": " (env return)"}).fillna("")
    return label


def cell_columns(frame: Any) -> list[str]:
    """The columns that tell one cell's rows from another's: algo, env, risk, seed and any
    other grid axis the table carries (e.g. ``episodes``)."""
    from riskrl.experiments.runner import RESULT_COLUMNS

    return ["algo", "env", "risk", "seed", *(c for c in frame.columns
                                             if c not in RESULT_COLUMNS)]


def _per_seed(frame: Any, column: str) -> dict[str, np.ndarray]:
    """label -> array (n_seeds, n_episodes) of ``column``, aligned on ``episode``: the first
    episodes for which every seed of the label has a known value (a warning says what is left
    out: seeds of unequal length, or a value unknown from some episode on)."""
    import warnings

    out = {}
    frame = frame.assign(_label=run_labels(frame))
    for label, grp in frame.groupby("_label", sort=False):
        table = grp.pivot_table(index="seed", columns="episode", values=column,
                                aggfunc="first", dropna=False).sort_index(axis=1)
        values = table.to_numpy(np.float64)
        gaps = np.isnan(values).any(axis=0)
        n = int(np.argmax(gaps)) if gaps.any() else values.shape[1]
        if n < values.shape[1]:
            warnings.warn(f"{label}: {column!r} is shown for the first {n} of "
                          f"{values.shape[1]} episodes, those known for every seed.",
                          RuntimeWarning, stacklevel=3)
        if n:
            out[str(label)] = values[:, :n]
    return out


def _read(run_dir: Path, name: str) -> Any:
    import pandas as pd

    path = run_dir / name
    if not path.is_file():
        raise FileNotFoundError(
            f"{str(run_dir)!r} has no {name}: is it a riskrl run directory "
            "(made by riskrl run / riskrl sweep)?"
        )
    return pd.read_parquet(path)


def _check_run_dir(run_dir: Path) -> None:
    """A reproduction's folder (its marker, no config.toml) is named as such."""
    from riskrl._io import read_json
    from riskrl.experiments.reproductions import MARKER

    if (run_dir / MARKER).is_file() and not (run_dir / "config.toml").is_file():
        name = read_json(run_dir / MARKER).get("reproduction")
        raise InvalidParameterError(
            f"{str(run_dir)!r} is the output of `riskrl reproduce {name}`, whose figures are "
            "already in it (*.png); riskrl plot takes a run directory (riskrl run / sweep).")


RUN_COLUMNS = ("algo", "env", "risk", "seed", "episode", "return", "regret")
"""Columns of a run's results.parquet that plot_run reads."""


def plot_run(run_dir: str | os.PathLike, out: str | os.PathLike | None = None) -> list[Path]:
    """Write the PNG figures of a run directory and return their paths.

    - ``regret_curves.png``: cumulative regret per label, mean and 95% band over seeds
      (only where the regret is known); with several risks, one figure per risk,
      ``regret_curves_<risk>.png`` (each regret is against its own objective);
    - ``learning_curves.png``: training return per episode (moving average over
      ``max(1, n_episodes // 50)`` episodes), mean and 95% band over seeds;
    - ``return_histograms.png``: returns of the learned policies from ``evaluation.parquet``
      (cells with ``eval_episodes`` > 0) or, if none, of ``riskrl evaluate``'s
      ``evaluate.parquet`` (deleted when ``--force`` replaces the run's config), else the
      training returns of the last half of each cell's episodes.

    Parameters
    ----------
    run_dir : path-like
        A directory written by ``run_sweep``.
    out : path-like or None
        Folder of the figures (default: ``run_dir``).
    """
    from riskrl.experiments.plotting import (
        plot_learning_curves,
        plot_regret_curves,
        plot_return_histograms,
    )

    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir
    _check_run_dir(run_dir)
    frame = _read(run_dir, "results.parquet")
    missing = [c for c in RUN_COLUMNS if c not in frame.columns]
    if missing:
        raise InvalidParameterError(
            f"{str(run_dir / 'results.parquet')!r} is not the table of a riskrl run (riskrl "
            f"run / sweep): it has no column {', '.join(map(repr, missing))}.")
    if frame.empty:
        raise InvalidParameterError(f"{str(run_dir)!r} has no finished cell to plot yet.")
    paths = []
    env_name = ", ".join(sorted(frame["env"].unique()))
    if frame["regret"].notna().any():
        known = frame[frame.groupby(cell_columns(frame))["regret"].transform(
            lambda r: r.notna().any())]  # the cells with a known regret (all their episodes)
        # one figure per risk: regrets against different objectives do not share an axis
        risks = list(dict.fromkeys(known["risk"].astype(str)))
        for risk in risks:
            part = known[known["risk"].astype(str) == risk]
            curves = {k: np.cumsum(v, axis=1) for k, v in _per_seed(part, "regret").items()}
            name = ("regret_curves.png" if len(risks) == 1 else
                    "regret_curves_" + re.sub(r"[^\w.-]+", "_", risk) + ".png")
            paths.append(plot_regret_curves(
                curves, out / name, title=f"Cumulative regret on {env_name}"
                + (f" (objective {risk})" if len(risks) > 1 else "")))
        written = {p.name for p in paths}
        for stale in out.glob("regret_curves*.png"):  # of an earlier grid of other risks
            if stale.name not in written:
                stale.unlink()
    curves = _per_seed(frame, "return")
    n_ep = min(v.shape[1] for v in curves.values())
    paths.append(plot_learning_curves(curves, out / "learning_curves.png",
                                      title=f"Training return on {env_name}",
                                      smooth=max(1, n_ep // 50)))
    title = "learned policies"
    for name in ("evaluation.parquet", "evaluate.parquet"):
        if (run_dir / name).is_file():
            ev = _read(run_dir, name)
            break
    else:
        last = frame.groupby(cell_columns(frame))["episode"].transform("max")
        ev = frame[frame["episode"] >= (last + 1) // 2]  # (0-based episodes)
        title = "training returns, second half"
    label = run_labels(ev)
    if "eval_env_kwargs" in ev.columns:  # riskrl evaluate's: which env each evaluation used
        kwargs = ev["eval_env_kwargs"].astype(str)
        shown = kwargs.map(lambda k: "" if k == "{}" else " " + ",".join(
            f"{a}={b}" for a, b in json.loads(k).items()))
        if kwargs.nunique() > 1:
            label = label + shown
        elif kwargs.iloc[0] != "{}":
            title += f", env{shown.iloc[0]}"
    ev = ev.assign(_label=label)
    hist = {str(k): g["return"].to_numpy() for k, g in ev.groupby("_label", sort=False)}
    paths.append(plot_return_histograms(hist, out / "return_histograms.png",
                                        title=f"Return distribution on {env_name} ({title})"))
    return paths


def evaluate_run(run_dir: str | os.PathLike, n_episodes: int = 1000, seed: int = 0,
                 write: bool = True, env_kwargs: dict[str, Any] | None = None) -> Any:
    """Evaluate every saved agent of a run directory over ``n_episodes`` episodes.

    Each agent is loaded with ``Cls.load(run_dir/agents/<cell>, env_or_model)`` on a freshly
    built env of its cell (same env_kwargs and seed, hence the same tabular model; the
    agent's own ``horizon`` where it sets its env's, as in training), and run for
    ``n_episodes`` episodes seeded from ``SeedSequence(seed)``: the same episode seeds for
    every agent (common random numbers), so differences between agents are not noise of
    the evaluation seeds. These are not the episodes of a run's own evaluation
    (``eval_episodes``, seeded per cell from the cell's seed), so the two tables differ by
    sampling noise.

    An episode is scored in the reward its agent was trained and measured in (column
    ``reward``): an agent that learned from a teacher's preferences by the cell's teacher's
    trajectory reward r(xi) = <w*, phi(xi)> (``"teacher"``; rebuilt from the cell's seed
    and ``teacher_kwargs``, so the same w*), any other by the env's return (``"env"``).

    Parameters
    ----------
    run_dir : path-like
        A run directory whose cells saved their agents (``save_agent = true``, the default).
    n_episodes : int >= 1, default=1000
        Evaluation episodes per agent.
    seed : int >= 0, default=0
        Root of the evaluation episodes' seeds.
    write : bool, default=True
        Write ``evaluate.parquet`` (all returns) and ``evaluate_summary.csv``; the rows of
        earlier evaluations with other ``env_kwargs`` are kept (e.g. ``split=test`` beside
        the training env's), those with the same are replaced.
    env_kwargs : dict or None, default=None
        Env arguments that replace the cells' own for the evaluation, e.g.
        ``{"split": "test"}`` for the out-of-sample split of riskrl/ForexTrading-v0 (an agent
        needs the same observation and action spaces; ``load`` checks them). The tables'
        ``eval_env_kwargs`` column records them (``{}`` for the training env's).

    Returns
    -------
    summary : pandas.DataFrame
        One row per agent: algo, env, risk, seed (and any other grid axis, e.g. episodes),
        reward, then ``summarize_returns``'s n, mean, std, cvar_0.05, cvar_0.1, cvar_0.25,
        min, max.
    """
    import pandas as pd

    from riskrl._io import atomic_write_bytes, write_parquet
    from riskrl.experiments._rundir import read_cells
    from riskrl.experiments.algorithms import (
        agent_horizon,
        build_env,
        load_agent_class,
        reward_source,
        teacher_score,
    )
    from riskrl.experiments.evaluation import evaluate_policy, summarize_returns

    validate_parameter("n_episodes", n_episodes, [Interval(Integral, 1, None)], "evaluate_run")
    validate_parameter("seed", seed, [Interval(Integral, 0, None)], "evaluate_run")
    if env_kwargs is not None and not isinstance(env_kwargs, dict):
        raise InvalidParameterError(
            f"The 'env_kwargs' parameter of evaluate_run must be a dict or None. Got "
            f"{env_kwargs!r} instead.")
    override = dict(env_kwargs or {})
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"Run directory {str(run_dir)!r} does not exist.")
    cells = [c for c in read_cells(run_dir) if (run_dir / "agents" / c["cell_id"]).is_dir()]
    if not cells:
        raise InvalidParameterError(
            f"{str(run_dir)!r} holds no saved agent (finished cells with save_agent = true)."
        )
    rows, frames = [], []
    for cell in cells:
        cls = load_agent_class(cell["algo"])
        env, model = build_env(cell["env"], {**(cell.get("env_kwargs") or {}), **override},
                               int(cell["seed"]),
                               horizon=agent_horizon(cls, cell.get("algo_kwargs")))
        try:
            first = next(iter(p for p in _init_params(cls)), None)
            agent = cls.load(run_dir / "agents" / cell["cell_id"],
                             model if first == "model" else env)
            reward = reward_source(cell["algo"])
            score = (teacher_score(_saved_teacher(run_dir, cell, agent, model))
                     if reward == "teacher" else None)
            returns = evaluate_policy(env, agent.act, n_episodes, seed=seed,
                                      trajectory_score=score,
                                      max_steps=agent_horizon(cls, cell.get("algo_kwargs")))
        finally:
            env.close()
        keys = {k: cell[k] for k in ("algo", "env", "risk", "seed", *cell.get("grid_axes", ()))}
        keys["eval_env_kwargs"] = json.dumps(override, sort_keys=True, default=str)
        rows.append({**keys, "reward": reward, **summarize_returns(returns)})
        frames.append(pd.DataFrame({**{k: [v] * n_episodes for k, v in keys.items()},
                                    "eval_episode": np.arange(n_episodes), "return": returns,
                                    "reward": [reward] * n_episodes}))
    summary = pd.DataFrame(rows)
    if write:  # other env kwargs' evaluations are kept (e.g. split=test beside split=train)
        tag = json.dumps(override, sort_keys=True, default=str)
        returns_all = _keep_others(run_dir / "evaluate.parquet", tag,
                                   pd.concat(frames, ignore_index=True))
        write_parquet(run_dir / "evaluate.parquet", returns_all)
        atomic_write_bytes(run_dir / "evaluate_summary.csv",
                           _keep_others(run_dir / "evaluate_summary.csv", tag, summary)
                           .to_csv(index=False).encode())
    return summary


def _keep_others(path: Path, tag: str, new: Any) -> Any:
    """``new`` after the rows of an earlier ``riskrl evaluate`` file whose
    ``eval_env_kwargs`` differ from ``tag`` (a file from before that column: ``{}``)."""
    import pandas as pd

    if not path.is_file():
        return new
    old = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
    if "eval_env_kwargs" not in old.columns:
        old = old.assign(eval_env_kwargs="{}")
    old = old[old["eval_env_kwargs"].astype(str) != tag]
    return pd.concat([old, new], ignore_index=True) if len(old) else new


def _saved_teacher(run_dir: Path, cell: dict[str, Any], agent: Any, model: Any) -> Any:
    """The cell's teacher with the w* it was trained with (``agents/<cell>/teacher.json``);
    for a run saved before that file existed, rebuilt from the config, with a warning (the
    rule of ``w_star = "auto"`` may have changed since)."""
    import warnings

    from riskrl._io import read_json
    from riskrl.experiments.algorithms import cell_teacher
    from riskrl.experiments.runner import TEACHER_FILE

    path = run_dir / "agents" / cell["cell_id"] / TEACHER_FILE
    if path.is_file():
        kwargs = {**(cell.get("teacher_kwargs") or {}), "w_star": read_json(path)["w_star"]}
        return cell_teacher({**cell, "teacher_kwargs": kwargs}, agent, model)
    warnings.warn(
        f"{str(path.parent)!r} has no {TEACHER_FILE} (saved by an older riskrl): its teacher's "
        "w* is rebuilt from the cell's config, which may differ from the one it trained with "
        "if w_star's default rule changed. Rerun the cell to be sure.", RuntimeWarning,
        stacklevel=3)
    return cell_teacher(cell, agent, model)


def _init_params(cls: type) -> list[str]:
    import inspect

    return [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
