"""Pieces shared by the RA-UCB reproductions (navigation Fig. 2, forex Fig. 3) and the demo.

- :class:`RandomStarts`: exploring starts for training on ``riskrl/RobotNavigation-v0``.
- :func:`tail_stats`: mean, CVaR_0.1 and min of one sample of returns.
- :func:`aggregate_runs`: per-group mean and 95% Student-t interval over seeds of any
  per-run statistic (the cells print as ``m [lo, hi]`` with
  :func:`riskrl.experiments.evaluation.format_table`).
- :func:`train_kernel_agent`: RA-UCB or KOVI built from a reproduction's config and trained.
- :func:`check_seeds`, :func:`check_config`, :func:`risk_label`, :func:`new_figure`,
  :func:`save_figure`.

References
----------
Lam, Verma, Low, Jaillet. Risk-Aware Reinforcement Learning with Coherent Risk Measures and
Non-Linear Function Approximation. ICLR 2023, §5 (Figs. 2-3).
Sutton & Barto. Reinforcement Learning: An Introduction, 2nd ed., §5.3 (exploring starts).
"""

from __future__ import annotations

import io
import os
import time
from collections.abc import Sequence
from numbers import Integral, Real
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from riskrl._io import atomic_write_bytes
from riskrl._validation import Interval, validate_parameter
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

__all__ = ["RandomStarts", "tail_stats", "aggregate_runs", "train_kernel_agent",
           "check_seeds", "check_config", "risk_label", "new_figure", "save_figure",
           "TAIL_ALPHA"]

#: Tail fraction of the CVaR column of every table (the papers' "lower tail").
TAIL_ALPHA = 0.1


class RandomStarts(gymnasium.Wrapper):
    """Exploring starts: begin a training episode at a uniformly random free position.

    With probability ``p_random`` a reset moves the robot to a position drawn uniformly from
    the room outside the terminal regions (goal disc, absorbing cliff), by rejection; otherwise
    the episode starts at the env's own start. Transitions, rewards, the horizon and the weak
    simulator are the wrapped env's (``unwrapped`` is unchanged), so the nested Bellman
    equation RA-UCB estimates, and hence its target Q_h(x, a) at every state, is unchanged:
    only the distribution of the states the agent visits is. Evaluation always uses the plain
    env from its own start.

    Why: in the cliff walk the +10 of the goal lies 11 moves away along a cliff, and an
    optimistic kernel learner whose prior mean is 0 explores only locally. From the fixed
    start alone RA-UCB with beta >= 3 found the goal in none of 400 training episodes, and
    with beta = 0.3 it found it but its greedy routes still took about 27 of the 30 steps after
    600 episodes (16 with exploring starts); see ``docs/ra_ucb_experiments.md``.

    Parameters
    ----------
    env : gymnasium.Env
        A ``RobotNavigationEnv`` (or wrapper of one): it must offer ``width``, ``height``,
        ``is_terminal`` and ``reset(options={"state": xy})``.
    p_random : float in [0, 1], default=0.5
        Probability of a random start.

    Notes
    -----
    The wrapper's own generator is re-seeded from ``reset(seed=...)``
    (``SeedSequence((seed, 1))``), so a seeded first reset makes every later start
    reproducible; before any seeded reset it is seeded from fresh entropy.
    """

    def __init__(self, env: gymnasium.Env, p_random: float = 0.5):
        super().__init__(env)
        validate_parameter("p_random", p_random, [Interval(Real, 0, 1, closed="both")],
                           "RandomStarts")
        base = env.unwrapped
        if not all(hasattr(base, a) for a in ("width", "height", "is_terminal")):
            raise InvalidParameterTypeError(
                "RandomStarts needs a RobotNavigationEnv (width, height, is_terminal). Got "
                f"{type(base).__name__} instead."
            )
        self.p_random = float(p_random)
        self._start_rng = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._start_rng = np.random.default_rng(np.random.SeedSequence((int(seed), 1)))
        if options is not None or self._start_rng.random() >= self.p_random:
            return obs, info
        base = self.env.unwrapped
        high = np.array([base.width, base.height], dtype=np.float64)
        while True:  # the free area is most of the room: a few draws at most
            xy = self._start_rng.uniform(0.0, 1.0, size=2) * high
            if not base.is_terminal(xy[None])[0]:
                return self.env.reset(options={"state": xy})


def tail_stats(values: Any, alpha: float = TAIL_ALPHA) -> dict[str, float]:
    """Mean, lower-tail CVaR_alpha and min of a 1-D sample (equally weighted).

    Parameters
    ----------
    values : array-like of shape (n,)
    alpha : float in (0, 1], default=0.1

    Returns
    -------
    dict with keys ``mean``, ``cvar_<alpha>``, ``min``
    """
    from riskrl.risk import CVaR

    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise InvalidParameterError("tail_stats needs a non-empty sample.")
    return {"mean": float(v.mean()), f"cvar_{alpha:g}": float(CVaR(alpha)(v)),
            "min": float(v.min())}


def aggregate_runs(runs: Any, by: Sequence[str], metrics: Sequence[str],
                   plain: Sequence[str] = (), confidence: float = 0.95) -> Any:
    """One row per group of ``by``: mean over seeds and a Student-t interval per metric.

    Parameters
    ----------
    runs : pandas.DataFrame
        One row per (group, seed), e.g. one learned policy's evaluation statistics.
    by : sequence of str
        Grouping columns; groups keep their order of appearance.
    metrics : sequence of str
        Columns summarised as ``<m>``, ``<m>_lo``, ``<m>_hi`` (``mean +- t s / sqrt(n)``;
        NaN bounds for a single seed; NaN values are left out of a metric's mean).
    plain : sequence of str
        Columns reported as their mean over seeds only (e.g. a deterministic optimum).
    confidence : float in (0, 1), default=0.95

    Returns
    -------
    pandas.DataFrame
        Columns ``*by, n_seeds``, then the metrics (with bounds) and the plain columns.
    """
    import pandas as pd

    from riskrl.experiments.evaluation import t_interval

    rows = []
    for key, grp in runs.groupby(list(by), sort=False, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        row: dict[str, Any] = dict(zip(by, key))
        row["n_seeds"] = int(len(grp))
        for m in metrics:
            x = np.asarray(grp[m], dtype=np.float64)
            x = x[np.isfinite(x)]
            if x.size == 0:
                row[m] = row[f"{m}_lo"] = row[f"{m}_hi"] = np.nan
                continue
            mean, lo, hi = t_interval(x[:, None], confidence, axis=0)
            row[m], row[f"{m}_lo"], row[f"{m}_hi"] = float(mean[0]), float(lo[0]), float(hi[0])
        for p in plain:
            x = np.asarray(grp[p], dtype=np.float64)
            row[p] = float(np.mean(x[np.isfinite(x)])) if np.isfinite(x).any() else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def train_kernel_agent(env: Any, algo: str, risk: str, seed: int, cfg: Any,
                       progress: bool = False) -> tuple[Any, float]:
    """Build RA-UCB (``algo="ra-ucb"``) or KOVI (``"kovi"``) on ``env`` from a reproduction's
    config (its ``beta``, ``length_scale``, ``n_samples``, ``solver``, ``n_landmarks`` and
    ``n_episodes``) and train it.

    Returns
    -------
    agent : RAUCB or KOVI
    train_s : float
        Wall time of ``learn`` in seconds.
    """
    from riskrl.agents import KOVI, RAUCB

    if algo == "kovi":
        agent = KOVI(env, beta=cfg.beta, length_scale=cfg.length_scale, seed=seed)
    else:
        agent = RAUCB(env, risk=risk, n_samples=cfg.n_samples, beta=cfg.beta,
                      length_scale=cfg.length_scale, solver=cfg.solver,
                      n_landmarks=cfg.n_landmarks, seed=seed)
    t0 = time.perf_counter()
    agent.learn(cfg.n_episodes, progress=progress)
    return agent, time.perf_counter() - t0


def check_seeds(seeds: Any, default: Sequence[int], owner: str) -> list[int]:
    """``seeds`` as a non-empty list of distinct ints >= 0 (``default`` for None)."""
    if seeds is None:
        return [int(s) for s in default]
    if isinstance(seeds, str | bytes) or not hasattr(seeds, "__iter__"):
        raise InvalidParameterTypeError(
            f"The 'seeds' parameter of {owner} must be a list of ints >= 0 or None. Got "
            f"{seeds!r} instead."
        )
    out = list(seeds)
    if not out or any(isinstance(s, bool) or not isinstance(s, Integral) or s < 0 for s in out):
        raise InvalidParameterError(
            f"The 'seeds' parameter of {owner} must be a non-empty list of ints >= 0. Got "
            f"{seeds!r} instead."
        )
    if len(set(out)) != len(out):
        raise InvalidParameterError(
            f"The 'seeds' parameter of {owner} must not repeat a seed. Got {seeds!r} instead.")
    return [int(s) for s in out]


#: Integer budget fields of the reproductions' configs that must be >= 1 (those present).
_POSITIVE_FIELDS = ("n_episodes", "n_samples", "n_landmarks", "n_eval", "paper_eval",
                    "n_eval_train", "n_angles", "n_route_paths")


def check_config(cfg: Any, config_cls: type, owner: str) -> None:
    """Check a reproduction's ``config`` before anything is written: its type, its integer
    budgets (>= 1, ``paper_eval <= n_eval``) and its risk strings."""
    import dataclasses

    from riskrl.risk import risk_measure

    if not isinstance(cfg, config_cls):
        raise InvalidParameterTypeError(
            f"The 'config' parameter of {owner} must be a {config_cls.__name__} or None. Got "
            f"{type(cfg).__name__} instead.")
    names = {f.name for f in dataclasses.fields(cfg)}
    for name in _POSITIVE_FIELDS:
        if name in names:
            validate_parameter(f"config.{name}", getattr(cfg, name),
                               [Interval(Integral, 1, None)], owner)
    if cfg.paper_eval > cfg.n_eval:
        raise InvalidParameterError(
            f"The 'config.paper_eval' parameter of {owner} is a prefix of the n_eval = "
            f"{cfg.n_eval} evaluation episodes: it must be <= n_eval. Got {cfg.paper_eval}.")
    for field in ("risks", "extra_risks"):
        if field not in names:
            continue
        listed = getattr(cfg, field)
        if isinstance(listed, str) or not isinstance(listed, tuple | list):
            raise InvalidParameterTypeError(
                f"The 'config.{field}' parameter of {owner} must be a tuple of risk strings "
                f"such as ('cvar:0.1',). Got {listed!r}.")
        if field == "risks" and not listed:
            raise InvalidParameterError(
                f"The 'config.risks' parameter of {owner} must list at least one risk string.")
        for risk in listed:
            try:
                rho = risk_measure(risk)
            except (ValueError, TypeError) as exc:
                raise InvalidParameterError(
                    f"The 'config.{field}' parameter of {owner}: {exc}") from None
            if not rho.is_coherent:  # (RAUCB refuses them: fail before any work)
                raise InvalidParameterError(
                    f"The 'config.{field}' parameter of {owner} must list coherent risk "
                    f"measures (RA-UCB's theory). Got {risk!r}.")
    if "kovi" in names and not isinstance(cfg.kovi, bool):
        raise InvalidParameterTypeError(
            f"The 'config.kovi' parameter of {owner} must be a bool. Got {cfg.kovi!r}.")
    # RA-UCB's own hyper-parameters, against its constraint table (no env needed)
    from riskrl._validation import validate_params
    from riskrl.agents import RAUCB
    from riskrl.agents._base import unchecked_construction

    with unchecked_construction():
        agent = RAUCB(None, n_samples=cfg.n_samples, beta=cfg.beta,
                      length_scale=cfg.length_scale, solver=cfg.solver,
                      n_landmarks=cfg.n_landmarks)
    try:
        validate_params(agent)
    except (ValueError, TypeError) as exc:
        raise InvalidParameterError(f"The 'config' of {owner}: {exc}") from None
    checks = {"random_start": [Interval(Real, 0, 1, closed="both")],
              "resolution": [Interval(Real, 0, None, closed="neither")],
              "n_angles": [Interval(Integral, 1, None)]}
    for name, rule in checks.items():
        if name in names:
            validate_parameter(f"config.{name}", getattr(cfg, name), rule, owner)


def risk_label(spec: str) -> str:
    """A short legend label: ``"cvar:0.1"`` -> ``"CVaR 0.1"``, ``"mean"`` -> ``"mean"``."""
    name, _, arg = spec.partition(":")
    pretty = {"cvar": "CVaR", "evar": "EVaR", "wang": "Wang", "mean": "mean"}.get(name, name)
    return f"{pretty} {arg}".strip()


def new_figure(n_rows: int = 1, n_cols: int = 1, figsize: tuple[float, float] = (7.0, 4.5),
               dpi: int = 100) -> tuple[Any, Any]:
    """A matplotlib Figure on the Agg canvas (no pyplot state) and its axes array."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    return fig, axes


def save_figure(fig: Any, path: str | os.PathLike) -> Path:
    """Render ``fig`` to PNG in memory and write it atomically."""
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(path, buf.getvalue())
