"""Return-distribution evaluation of a policy, and summary tables over seeds.

A learned policy is judged by the distribution of its undiscounted return over many
independent episodes (RA-UCB evaluates on 50 episodes, RA-PbRL on 100; riskrl's default is
larger): mean, standard deviation, the lower-tail CVaR at 5%, 10% and 25%, and the minimum.
Across training seeds, :func:`summary_table` reports each statistic's mean with a 95%
Student-t interval.

References
----------
Lam, Verma, Low, Jaillet. Risk-Aware Reinforcement Learning with Coherent Risk Measures and
Non-Linear Function Approximation. ICLR 2023 (Fig. 2-3: return histograms, mean and CVaR).
Zhao, Aguilar Escamilla, Lu, Wang. RA-PbRL. NeurIPS 2024, arXiv:2410.23569.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from numbers import Integral, Real
from typing import Any

import numpy as np
from gymnasium import spaces

from riskrl._validation import InstanceOf, Interval, validate_parameter
from riskrl.errors import InvalidParameterError

__all__ = [
    "evaluate_policy",
    "summarize_returns",
    "summary_table",
    "format_table",
    "t_interval",
    "SUMMARY_ALPHAS",
]

#: The lower-tail fractions reported by :func:`summarize_returns`.
SUMMARY_ALPHAS: tuple[float, ...] = (0.05, 0.1, 0.25)


def _cvar(values: np.ndarray, alpha: float, axis: int = -1) -> np.ndarray:
    from riskrl.risk import CVaR

    return np.asarray(CVaR(alpha)(values, axis=axis), dtype=np.float64)


def evaluate_policy(
    env: Any,
    act: Callable[[Any, int], Any],
    n_episodes: int = 1000,
    seed: int | np.random.SeedSequence = 0,
    *,
    max_steps: int | None = None,
    score: Callable[[float, dict], float] | None = None,
    trajectory_score: Callable[[np.ndarray, np.ndarray], float] | None = None,
) -> np.ndarray:
    """Run ``act`` for ``n_episodes`` independent episodes and return their returns.

    Episode ``i`` is reset with the ``i``-th 32-bit word drawn from one
    ``SeedSequence(seed)``, so the same ``seed`` gives bit-identical returns and the episodes
    are independent. The loop is the Gymnasium API itself (one ``step`` per decision); the
    policy is called as ``act(observation, step)`` with ``step`` 0-based, so a
    history-dependent policy can reset its memory at ``step == 0``.

    Parameters
    ----------
    env : gymnasium.Env
        The environment (a riskrl env or any Gymnasium env).
    act : callable ``act(observation, step) -> action``
        The policy, e.g. ``agent.act``.
    n_episodes : int >= 1, default=1000
        Number of episodes (the papers evaluate 50 or 100, too few for a lower tail:
        CVaR_0.05 of 100 returns is the mean of 5).
    seed : int >= 0 or numpy.random.SeedSequence, default=0
        Root of the episodes' reset seeds.
    max_steps : int >= 1 or None, default=None
        Safety cap on the episode length; ``None`` uses the env's ``horizon`` if it declares
        one, otherwise no cap (the env must terminate or truncate).
    score : callable ``score(total_return, last_info) -> float`` or None, default=None
        What to report per episode instead of the return (e.g. the forex env's normalised
        terminal wealth ``lambda ret, info: info["wealth"]``).
    trajectory_score : callable ``trajectory_score(observations, actions) -> float`` or None
        What to report per episode instead of the return, from the whole trajectory:
        ``observations`` is the array of the reset observation and every next one (shape
        ``(n_steps + 1, ...)``), ``actions`` the array of the actions taken (shape
        ``(n_steps, ...)``). E.g. a preference teacher's trajectory reward r(xi) =
        <w*, phi(xi)> on a tabular env: ``lambda s, a: teacher.reward((s, a))``. Exclusive
        with ``score``.

    Returns
    -------
    returns : ndarray of shape (n_episodes,), float64
        The undiscounted return (or ``score``, or ``trajectory_score``) of each episode.
    """
    validate_parameter("n_episodes", n_episodes, [Interval(Integral, 1, None)], "evaluate_policy")
    validate_parameter("seed", seed, [Interval(Integral, 0, None),
                                      InstanceOf(np.random.SeedSequence)], "evaluate_policy")
    if max_steps is not None:
        validate_parameter("max_steps", max_steps, [Interval(Integral, 1, None)],
                           "evaluate_policy")
    if not callable(act):
        raise InvalidParameterError(
            f"The 'act' parameter of evaluate_policy must be a callable act(observation, step)."
            f" Got {act!r} instead."
        )
    for name, fn in (("score", score), ("trajectory_score", trajectory_score)):
        if fn is not None and not callable(fn):
            raise InvalidParameterError(
                f"The {name!r} parameter of evaluate_policy must be a callable or None. Got "
                f"{fn!r} instead.")
    if score is not None and trajectory_score is not None:
        raise InvalidParameterError(
            "evaluate_policy takes either 'score' or 'trajectory_score', not both.")
    root = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    seeds = root.generate_state(int(n_episodes), dtype=np.uint32)
    if max_steps is None:
        max_steps = getattr(getattr(env, "unwrapped", env), "horizon", None)
    out = np.empty(int(n_episodes), dtype=np.float64)
    record = trajectory_score is not None
    space = getattr(env, "action_space", None)
    discrete = space if isinstance(space, spaces.Discrete) else None
    for i, s in enumerate(seeds):
        obs, info = env.reset(seed=int(s))
        total, step, done = 0.0, 0, False
        observations, actions = [obs], []
        while not done:
            action = act(obs, step)
            if discrete is not None:  # (an env of one's own may not check its actions)
                _check_discrete_action(action, discrete, step, i)
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            step += 1
            if record:
                observations.append(obs)
                actions.append(action)
            done = bool(terminated or truncated) or (max_steps is not None and step >= max_steps)
        if record:
            out[i] = float(trajectory_score(np.asarray(observations), np.asarray(actions)))
        else:
            out[i] = total if score is None else float(score(total, info))
    return out


def _check_discrete_action(action: Any, space: Any, step: int, episode: int) -> None:
    a = np.asarray(action)
    lo = int(space.start)
    if a.size != 1 or a.dtype.kind not in "iu" or not lo <= int(a.reshape(())) < lo + int(space.n):
        raise InvalidParameterError(
            f"The policy passed to evaluate_policy returned the action {action!r} at step "
            f"{step} of episode {episode}: the env's action space is {space}, so it must be "
            f"an int in [{lo}, {lo + int(space.n) - 1}].")


def _as_returns(returns: Any, name: str = "returns") -> np.ndarray:
    arr = np.asarray(returns, dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0:
        raise InvalidParameterError(
            f"The {name!r} parameter must be a non-empty 1-D array. Got shape {arr.shape}."
        )
    if not np.all(np.isfinite(arr)):
        raise InvalidParameterError(f"The {name!r} parameter must hold finite values only.")
    return arr


def summarize_returns(returns: Any) -> dict[str, float]:
    """Summary of a sample of returns: n, mean, std, CVaR_0.05/0.1/0.25, min, max.

    ``std`` is the sample standard deviation (``ddof=1``; 0 for a single return). CVaR is
    the lower-tail plug-in estimate of :class:`riskrl.risk.CVaR` on equally weighted samples.

    Parameters
    ----------
    returns : array-like of shape (n,)
        Finite returns.

    Returns
    -------
    summary : dict
        Keys ``n``, ``mean``, ``std``, ``cvar_0.05``, ``cvar_0.1``, ``cvar_0.25``, ``min``,
        ``max``.

    References
    ----------
    Rockafellar & Uryasev (2000): CVaR_alpha(Z) = sup_b { b - E[(b - Z)^+] / alpha }.
    """
    arr = _as_returns(returns)
    out: dict[str, float] = {"n": int(arr.size), "mean": float(arr.mean()),
                             "std": float(arr.std(ddof=1)) if arr.size > 1 else 0.0}
    for a in SUMMARY_ALPHAS:
        out[f"cvar_{a:g}"] = float(_cvar(arr, a))
    out["min"] = float(arr.min())
    out["max"] = float(arr.max())
    return out


def t_interval(samples: np.ndarray, confidence: float = 0.95,
               axis: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and Student-t confidence interval along ``axis`` (NaN bounds for one sample).

    ``mean +- t_{(1+c)/2, n-1} * s / sqrt(n)`` with ``s`` the sample standard deviation.
    """
    from scipy import stats

    x = np.asarray(samples, dtype=np.float64)
    n = x.shape[axis]
    mean = x.mean(axis=axis)
    if n < 2:
        nan = np.full_like(mean, np.nan)
        return mean, nan, nan
    half = stats.t.ppf(0.5 + confidence / 2, n - 1) * x.std(axis=axis, ddof=1) / np.sqrt(n)
    return mean, mean - half, mean + half


def summary_table(
    frame: Any,
    by: Sequence[str],
    value: str = "return",
    *,
    seed_col: str = "seed",
    alpha: float = 0.1,
    confidence: float = 0.95,
) -> Any:
    """Per-group mean, CVaR_alpha and min of ``value``, with intervals over seeds.

    Within each (group, seed) the statistics are computed on that seed's rows (e.g. its
    evaluation episodes); across the seeds of a group the table gives their mean and a
    Student-t ``confidence`` interval (``mean +- t * s / sqrt(n_seeds)``; NaN with one seed).
    The t-interval is used rather than a bootstrap because the papers report few seeds
    (5-50) of roughly symmetric per-seed statistics, where the bootstrap under-covers.

    Parameters
    ----------
    frame : pandas.DataFrame
        Long table with the ``by`` columns, ``seed_col`` and ``value``.
    by : sequence of str
        Grouping columns (e.g. ``["algo", "risk"]``); ``seed_col`` must not be among them.
    value : str, default="return"
        The column summarised.
    seed_col : str, default="seed"
        The column whose levels are independent replications. If absent, each group is one
        replication.
    alpha : float in (0, 1], default=0.1
        Tail fraction of the CVaR column.
    confidence : float in (0, 1), default=0.95
        Coverage of the intervals.

    Returns
    -------
    table : pandas.DataFrame
        Columns ``*by, n_seeds, mean, mean_lo, mean_hi, cvar_<alpha>, cvar_<alpha>_lo,
        cvar_<alpha>_hi, min, min_lo, min_hi``, one row per group in order of appearance.
    """
    import pandas as pd

    validate_parameter("alpha", alpha, [Interval(Real, 0, 1, closed="right")], "summary_table")
    validate_parameter("confidence", confidence, [Interval(Real, 0, 1, closed="neither")],
                       "summary_table")
    by = list(by)
    missing = [c for c in [*by, value] if c not in frame.columns]
    if missing:
        raise InvalidParameterError(
            f"summary_table: column(s) {missing} not in the frame (columns: {list(frame.columns)})."
        )
    if seed_col in by:
        raise InvalidParameterError(
            f"summary_table: {seed_col!r} is the replication column and cannot be in 'by'."
        )
    cv = f"cvar_{alpha:g}"
    keys = by + ([seed_col] if seed_col in frame.columns else [])
    rows = []
    groups = frame.groupby(by, sort=False, dropna=False) if by else [((), frame)]
    for key, grp in groups:
        key = key if isinstance(key, tuple) else (key,)
        per_seed = (grp.groupby(seed_col, sort=True) if seed_col in keys else [(0, grp)])
        stats = np.array([
            [v.mean(), float(_cvar(v, alpha)), v.min()]
            for v in (np.asarray(g[value], dtype=np.float64) for _, g in per_seed)
        ])
        mean, lo, hi = t_interval(stats, confidence, axis=0)
        row: dict[str, Any] = dict(zip(by, key))
        row["n_seeds"] = len(stats)
        for j, name in enumerate(("mean", cv, "min")):
            row[name], row[f"{name}_lo"], row[f"{name}_hi"] = mean[j], lo[j], hi[j]
        rows.append(row)
    return pd.DataFrame(rows)


def format_table(table: Any, columns: Mapping[str, str] | None = None,
                 floatfmt: str = ".3f") -> str:
    """Plain-text table; a statistic with ``_lo``/``_hi`` columns prints as ``m [lo, hi]``.

    Parameters
    ----------
    table : pandas.DataFrame
        E.g. the output of :func:`summary_table`.
    columns : mapping or None
        Optional renaming of the printed headers.
    floatfmt : str, default=".3f"
        Format of floats.
    """
    cols = [c for c in table.columns if not (c.endswith("_lo") or c.endswith("_hi"))]
    columns = dict(columns or {})

    def cell(row: Any, c: str) -> str:
        v = row[c]
        if isinstance(v, float | np.floating):
            s = format(v, floatfmt)
            if f"{c}_lo" in table.columns and np.isfinite(row[f"{c}_lo"]):
                s += f" [{row[f'{c}_lo']:{floatfmt}}, {row[f'{c}_hi']:{floatfmt}}]"
            return s
        return str(v)

    body = [[cell(row, c) for c in cols] for _, row in table.iterrows()]
    head = [columns.get(c, c) for c in cols]
    widths = [max(len(h), *(len(r[j]) for r in body)) if body else len(h)
              for j, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(s.ljust(w) for s, w in zip(r, widths)) for r in body]
    return "\n".join(lines)
