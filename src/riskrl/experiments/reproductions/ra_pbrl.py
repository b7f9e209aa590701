"""RA-PbRL Figs. 1-2: cumulative regret of RA-PbRL, PbOP and ICVaR-RLHF on random tabular MDPs.

Setting (the paper's): random tabular models with S = 4, A = 3, H = 6 (``random_mdp``,
Dirichlet transitions, stationary), a trajectory reward r(xi) = <w*, phi(xi)> with w* ~
U[0, 1]^dim and phi the (s, a) visit counts (``embedding="indicator"``: the non-additive
indicator of each (s, a) being visited), a Bradley-Terry teacher (temperature 1), alpha in
{0.05, 0.1, 0.2, 0.4}; static (Fig. 1) or nested (Fig. 2) CVaR; regret of both policies of
every episode, exact, from :mod:`riskrl.planning.trajectory`; mean and 95% band over seeds
(the paper: 50 seeds; ``quick``: 2 seeds and 150 episodes).

What each learner optimises: RA-PbRL the cell's objective (static or nested CVaR of the
trajectory reward); PbOP the mean (risk-neutral); ICVaR-RLHF the iterated (nested) CVaR with a
Markov policy of a per-step reward model, in the static runs too. All three are scored in the
cell's objective, against the true model's optimum. ``ra_pbrl_lowest`` compares headline
regrets, and ICVaR-RLHF's headline includes its random reference trajectory; compare with its
"own policy x2" row too (``benchmarks/RESULTS_ra_pbrl.md`` discusses the 10-seed results,
including the stuck runs and how the comparison changes with ``scale``).

Choices the paper leaves open, documented here: the confidence radii are the paper's times
``scale`` (default 0.1, the same for all three learners: the theoretical constants explore for
far longer than K = 1000 episodes; at 0.1 some runs get stuck, the confidence sets appearing
to miss the truth, at 0.3 almost none in the counts rows, and the results file compares 0.1,
0.3 and 1); seeds give the model, w* and the teacher's noise through independent
``SeedSequence`` children (the same for every algorithm and alpha); ICVaR-RLHF's
regret counts its own policy and the random reference trajectory it is compared with (both are
run in the environment), and the table also reports its own policy counted twice.

Each run writes ``regret_<objective>_alpha<a>.png`` (one per alpha), ``results.parquet`` (one
row per algorithm, alpha, seed and episode), ``table.md`` / ``table.csv``, prints the table and
returns it. The table states, per alpha and algorithm, the final cumulative regret (mean and
95% half-width), the fitted log-log slope of the mean curve over the second half of the
episodes (< 1: sublinear), how many runs are linear on their own (``linear_runs``: per-seed
slope >= 0.95) and how many are stuck (``stuck_runs``: the same positive regret every episode
over the last 30%, a fixed pair, suboptimal for the cell's objective; for the baselines this
can be their own objective's optimum), whether RA-PbRL ends lowest, and the fraction of
models where the mean-optimal and CVaR-optimal policies differ (``plant_risky_action=True``
plants a risky action so that they do; then w* is the model's own per-(s, a) reward,
R[s, a], which pays the risky action most and the trap least).

References
----------
Zhao, Aguilar Escamilla, Lu, Wang. RA-PbRL: Provably Efficient Risk-Aware Preference-Based
Reinforcement Learning. NeurIPS 2024, arXiv:2410.23569, Section 5, Figs. 1-2.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

__all__ = ["reproduce_static", "reproduce_nested", "run_one", "ALPHAS", "ALGORITHMS"]

ALPHAS = (0.05, 0.1, 0.2, 0.4)
ALGORITHMS = ("RA-PbRL", "PbOP", "ICVaR-RLHF")
EMBEDDINGS = ("counts", "indicator")


def _streams(seed: int) -> list[np.random.Generator]:
    children = np.random.SeedSequence(int(seed)).spawn(3)
    return [np.random.default_rng(c) for c in children]  # model, w*, teacher


def _check_embedding(embedding: str, owner: str) -> None:
    from riskrl._validation import StrOptions, validate_parameter

    validate_parameter("embedding", embedding, [StrOptions(set(EMBEDDINGS))], owner)


def _check_alphas(alphas: Any, owner: str) -> tuple[float, ...]:
    """``alphas`` as a tuple of distinct floats in (0, 1] (:data:`ALPHAS` for None)."""
    from numbers import Real

    from riskrl._validation import Interval, validate_parameter
    from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

    if alphas is None:
        return ALPHAS
    if isinstance(alphas, str | bytes) or not hasattr(alphas, "__iter__"):
        raise InvalidParameterTypeError(
            f"The 'alphas' parameter of {owner} must be a non-empty sequence of floats in "
            f"(0, 1] or None. Got {alphas!r} instead.")
    values = list(alphas)
    if not values:
        raise InvalidParameterError(
            f"The 'alphas' parameter of {owner} must be a non-empty sequence of floats in "
            f"(0, 1] or None. Got {alphas!r} instead.")
    for a in values:
        validate_parameter("alphas", a, [Interval(Real, 0, 1, closed="right")], owner)
    if len(set(map(float, values))) != len(values):
        raise InvalidParameterError(
            f"The 'alphas' parameter of {owner} must not repeat a level. Got {alphas!r} instead.")
    return tuple(float(a) for a in values)


def _check_arguments(owner: str, n_episodes: Any, scale: Any, plant_risky_action: Any,
                     workers: Any) -> None:
    from numbers import Integral, Real

    from riskrl._validation import InstanceOf, Interval, NoneOk, validate_parameter

    validate_parameter("n_episodes", n_episodes, [Interval(Integral, 1, None), NoneOk], owner)
    validate_parameter("scale", scale, [Interval(Real, 0, None, closed="left")], owner)
    validate_parameter("plant_risky_action", plant_risky_action,
                       [InstanceOf((bool, np.bool_))], owner)
    validate_parameter("workers", workers, [Interval(Integral, 1, None), NoneOk], owner)


def _setting(seed: int, plant_risky_action: bool, embedding: str):
    from riskrl.envs.tabular import random_mdp
    from riskrl.preferences import visit_count_embedding, visited_indicator_embedding

    _check_embedding(embedding, "ra_pbrl.run_one")
    g_model, g_w, g_teacher = _streams(seed)
    model = random_mdp(4, 3, 6, rng=g_model, stationary=True,
                       plant_risky_action=plant_risky_action)
    emb = (visit_count_embedding if embedding == "counts" else visited_indicator_embedding)(model)
    w = g_w.uniform(0.0, 1.0, size=emb.dim)
    if plant_risky_action:  # the model's own rewards: the risky action pays, the trap does not
        w = np.asarray(model.R[0], dtype=np.float64).ravel()
    return model, emb, w, g_teacher


def run_one(objective: str, alpha: float, algo: str, seed: int, n_episodes: int,
            scale: float = 0.1, plant_risky_action: bool = False,
            embedding: str = "counts") -> dict[str, Any]:
    """One learning run; returns its per-episode regret (and the policy-only form)."""
    from riskrl.agents import ICVaRRLHF, PbOP, RAPbRL
    from riskrl.preferences import BradleyTerryTeacher

    model, emb, w, g_teacher = _setting(seed, plant_risky_action, embedding)
    teacher = BradleyTerryTeacher(w, emb, rng=g_teacher)
    cls = {"RA-PbRL": RAPbRL, "PbOP": PbOP, "ICVaR-RLHF": ICVaRRLHF}[algo]
    agent = cls(model, objective=objective, alpha=alpha, embedding=emb,
                transition_scale=scale, reward_scale=scale, seed=seed)
    start = time.perf_counter()
    h = agent.learn(n_episodes, teacher)
    own = h.extra.get("regret_policy", h.regret)
    return {"objective": objective, "alpha": alpha, "algo": algo, "seed": seed,
            "regret": np.asarray(h.regret), "regret_policy": np.asarray(own),
            "seconds": time.perf_counter() - start}


def _differs(objective: str, alpha: float, seed: int, plant: bool, embedding: str) -> bool:
    """Whether the mean-optimal policy is strictly suboptimal for the CVaR objective."""
    from riskrl.planning.trajectory import trajectory_policies_differ

    model, emb, w, _ = _setting(seed, plant, embedding)
    return trajectory_policies_differ(model, w, emb, alpha, objective)


def _slope(curve: np.ndarray) -> float:
    """Least-squares slope of log(cumulative regret) on log(episode), second half; NaN where
    the second half has fewer than two episodes or a cumulative regret of 0."""
    K = curve.size
    k = np.arange(K // 2, K)
    y = curve[k]
    if k.size < 2 or np.any(y <= 0):
        return float("nan")
    return float(np.polyfit(np.log(k + 1.0), np.log(y), 1)[0])


STUCK_TAIL = 0.3
"""Fraction of the last episodes over which a run counts as stuck (see :func:`_run_shapes`)."""


def _run_shapes(regret: np.ndarray) -> tuple[int, int]:
    """(linear, stuck) counts over runs (rows of per-episode regret).

    Linear: the run's own log-log slope of cumulative regret over the second half (as
    :func:`_slope`) is at least 0.95. Stuck: its per-episode regret is one positive constant
    over the last ``STUCK_TAIL`` of the episodes, i.e. the same suboptimal pair (or pairs of
    equal value) at every plan there: a run that has stopped learning.
    """
    slopes = np.array([_slope(np.cumsum(r)) for r in regret])
    tail = regret[:, int(np.floor((1.0 - STUCK_TAIL) * regret.shape[1])):]
    level = np.abs(tail).max(axis=1)
    stuck = (np.ptp(tail, axis=1) <= 1e-9 * np.maximum(1.0, level)) & (tail.min(axis=1) > 1e-9)
    return int(np.sum(slopes >= 0.95)), int(np.sum(stuck))


def _table(records: list[dict], differ: dict, objective: str) -> Any:
    import pandas as pd
    from scipy import stats

    rows = []
    for alpha in sorted({r["alpha"] for r in records}):
        finals = {}
        for algo in ALGORITHMS:
            runs = [r for r in records if r["alpha"] == alpha and r["algo"] == algo]
            if not runs:
                continue
            for label, key in ((algo, "regret"), (f"{algo} (own policy x2)", "regret_policy")):
                if key == "regret_policy" and algo != "ICVaR-RLHF":
                    continue
                regret = np.stack([r[key] for r in runs])
                cum = np.cumsum(regret, axis=1)
                final = cum[:, -1]
                n = final.size
                half = (stats.t.ppf(0.975, n - 1) * final.std(ddof=1) / np.sqrt(n)
                        if n > 1 else float("nan"))
                finals[label] = final.mean()
                linear, stuck = _run_shapes(regret)
                rows.append({"objective": objective, "alpha": alpha, "algorithm": label,
                             "seeds": n, "episodes": cum.shape[1],
                             "final_regret": float(final.mean()), "ci95": float(half),
                             "slope_2nd_half": _slope(cum.mean(axis=0)),
                             "linear_runs": linear, "stuck_runs": stuck,
                             "seconds_per_run": float(np.mean([r["seconds"] for r in runs])),
                             "frac_models_optima_differ": differ[alpha]})
        baselines = [finals[k] for k in ("PbOP", "ICVaR-RLHF") if k in finals]
        for row in rows:
            if row["alpha"] == alpha:
                row["ra_pbrl_lowest"] = bool("RA-PbRL" in finals and baselines and
                                             finals["RA-PbRL"] < min(baselines))
    return pd.DataFrame(rows)


def _reproduce(objective: str, out_dir: Any, quick: bool, seeds: Any, progress: bool,
               alphas: Any, n_episodes: int | None, scale: float, plant_risky_action: bool,
               embedding: str, workers: int | None) -> Any:
    import pandas as pd

    from riskrl._io import atomic_write_bytes, write_parquet
    from riskrl.experiments.plotting import plot_regret_curves
    from riskrl.experiments.reproductions._ra_ucb_common import check_seeds

    owner = f"reproduce('ra-pbrl-{objective}')"
    # every argument is checked before the output folder is created
    seeds = check_seeds(seeds, range(2 if quick else 50), owner)
    _check_embedding(embedding, owner)
    alphas = _check_alphas(alphas, owner)
    _check_arguments(owner, n_episodes, scale, plant_risky_action, workers)
    from riskrl.experiments.reproductions import prepare_reproduction_dir

    out = prepare_reproduction_dir(
        out_dir, f"ra-pbrl-{objective}", quick=quick, seeds=seeds,
        arguments={"alphas": list(alphas), "n_episodes": n_episodes, "scale": scale,
                   "plant_risky_action": plant_risky_action, "embedding": embedding,
                   "workers": workers})
    K = int(n_episodes) if n_episodes is not None else (150 if quick else 1000)
    jobs = [(objective, a, algo, s, K, scale, plant_risky_action, embedding)
            for a in alphas for s in seeds for algo in ALGORITHMS]
    workers = int(workers) if workers is not None else min(2, os.cpu_count() or 1)
    records: list[dict] = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc=f"ra-pbrl-{objective}", leave=False)
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers) as pool:
            for rec in pool.map(run_one, *zip(*jobs)):
                records.append(rec)
                if bar is not None:
                    bar.update()
    else:
        for job in jobs:
            records.append(run_one(*job))
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    differ = {a: float(np.mean([_differs(objective, a, s, plant_risky_action, embedding)
                                for s in seeds])) for a in alphas}
    long = pd.concat([pd.DataFrame({
        "objective": r["objective"], "alpha": r["alpha"], "algo": r["algo"], "seed": r["seed"],
        "episode": np.arange(r["regret"].size), "regret": r["regret"],
        "cumulative_regret": np.cumsum(r["regret"]),
        "regret_policy": r["regret_policy"]}) for r in records], ignore_index=True)
    write_parquet(out / "results.parquet", long)
    for a in alphas:
        curves = {algo: np.stack([np.cumsum(r["regret"]) for r in records
                                  if r["alpha"] == a and r["algo"] == algo])
                  for algo in ALGORITHMS}
        plot_regret_curves(curves, out / f"regret_{objective}_alpha{a}.png",
                           title=f"{objective} CVaR, alpha = {a} (S=4, A=3, H=6, "
                                 f"{len(seeds)} seeds)")
    table = _table(records, differ, objective)
    atomic_write_bytes(out / "table.csv", table.to_csv(index=False).encode())
    atomic_write_bytes(out / "table.md", (table.to_markdown(index=False, floatfmt=".3g")
                                          if _has_tabulate() else table.to_string()).encode())
    print(table.to_string(index=False, float_format=lambda x: f"{x:.3g}"))
    return table


def _has_tabulate() -> bool:
    try:
        import tabulate  # noqa: F401
    except ImportError:
        return False
    return True


_DOC_ARGS = """
    Parameters
    ----------
    out_dir : path-like
        Folder for the PNGs, ``results.parquet`` and ``table.md`` / ``table.csv``.
    quick : bool, default=False
        2 seeds and 150 episodes (CI size: about 30 s here with two workers); otherwise 50
        seeds, K = 1000.
    seeds : list of int or None, default=None
        Overrides the seeds.
    progress : bool, default=True
        A progress bar over runs.
    alphas : non-empty sequence of distinct floats in (0, 1] or None, default=None
        Overrides (0.05, 0.1, 0.2, 0.4).
    n_episodes : int >= 1 or None, default=None
        Overrides K.
    scale : float >= 0, default=0.1
        Multiplier of both confidence radii, the same for the three learners.
    plant_risky_action : bool, default=False
        ``random_mdp(..., plant_risky_action=True)``: models where the optima differ.
    embedding : {"counts", "indicator"}, default="counts"
    workers : int >= 1 or None, default=None
        Worker processes (default min(2, CPUs); 1 runs in-process).

    Every argument is checked before ``out_dir`` is created.

    Returns
    -------
    pandas.DataFrame
        The table (also printed and written).
"""


def reproduce_static(out_dir: Any, quick: bool = False, seeds: Any = None,
                     progress: bool = True, *, alphas: Any = None, n_episodes: int | None = None,
                     scale: float = 0.1, plant_risky_action: bool = False,
                     embedding: str = "counts", workers: int | None = None) -> Any:
    return _reproduce("static", out_dir, quick, seeds, progress, alphas, n_episodes, scale,
                      plant_risky_action, embedding, workers)


def reproduce_nested(out_dir: Any, quick: bool = False, seeds: Any = None,
                     progress: bool = True, *, alphas: Any = None, n_episodes: int | None = None,
                     scale: float = 0.1, plant_risky_action: bool = False,
                     embedding: str = "counts", workers: int | None = None) -> Any:
    return _reproduce("nested", out_dir, quick, seeds, progress, alphas, n_episodes, scale,
                      plant_risky_action, embedding, workers)


reproduce_static.__doc__ = ("RA-PbRL Fig. 1: static-CVaR regret of RA-PbRL vs PbOP and "
                            "ICVaR-RLHF (module docstring).\n" + _DOC_ARGS)
reproduce_nested.__doc__ = ("RA-PbRL Fig. 2: nested-CVaR regret of RA-PbRL vs PbOP and "
                            "ICVaR-RLHF (module docstring).\n" + _DOC_ARGS)
