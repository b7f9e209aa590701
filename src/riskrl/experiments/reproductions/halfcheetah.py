"""``riskrl reproduce halfcheetah``: risk-aware vs risk-neutral deep PbRL on RiskyHalfCheetah.

The RA-PbRL authors' MuJoCo reply (review discussion of arXiv:2410.23569), rebuilt with
:class:`riskrl.agents.DeepPbRL` on ``riskrl/RiskyHalfCheetah-v0`` (O-RAAC's risk: above
x-velocity 4 the forward reward becomes -70 with probability 0.05).

Design, per seed: a shared risk-neutral pre-training phase (``objective="mean"``, preference
budget ``pretrain_budget``) teaches the cheetah to run from a standing start; from that
checkpoint two learners fine-tune with the same sampling and extra preference budget
(``finetune_budget``) and the same random streams: ``objective="cvar"`` (CVaR_0.1 of the
learned trajectory reward) and ``objective="mean"`` (risk-neutral). Pre-training is shared
because a CVaR_0.1 policy gradient from a standing start learns far more slowly (only a
tenth of the trajectories carry its gradient: Greenberg et al. 2022 call it blindness to
success), so a from-scratch comparison at this budget only says "the CVaR learner has not
learned to run", not whether risk-awareness pays once the risky regime is reachable. Each
fine-tuned mean policy is evaluated on the same episodes (common evaluation seeds); the
table reports the TRUE return's mean, its CVaR_0.1 over evaluation episodes, and the
fraction of episodes with at least one penalty event, each as the mean over seeds with a
95% t-interval.

Outputs in ``out_dir``: ``results.parquet`` (one row per evaluation episode),
``curves.parquet`` (one row per training iteration), ``table.md``/``table.csv``,
``learning_curves.png`` (true return), ``penalty_curves.png``, ``return_histogram.png`` and
``meta.json`` (configuration, wall time, versions).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["reproduce", "QUICK", "FULL", "LEARNERS"]

#: The two learners: label -> DeepPbRL objective.
LEARNERS: dict[str, str] = {"risk-aware (CVaR_0.1)": "cvar", "risk-neutral (mean)": "mean"}

#: CI-sized form (well under a minute on 2 cores): far too short to run fast, so it checks
#: the pipeline, not the claim.
QUICK: dict[str, Any] = {
    "seeds": [0, 1], "pretrain_iterations": 2, "finetune_iterations": 2, "eval_episodes": 10,
    "pretrain_budget": 20, "finetune_budget": 20, "finetune_learning_rate": 0.003,
    "agent": {"horizon": 100, "n_trajectories": 20, "queries_per_iteration": 10},
}
#: The full form (its wall time is recorded in benchmarks/RESULTS_halfcheetah.md):
#: 150 shared iterations (2,000 preferences), then 40 per learner (640 more each) at a
#: smaller step size (with 0.01 the CVaR learner's few-sample gradient walks its gait off).
FULL: dict[str, Any] = {
    "seeds": [0, 1, 2], "pretrain_iterations": 150, "finetune_iterations": 40,
    "eval_episodes": 50, "pretrain_budget": 2000, "finetune_budget": 640,
    "finetune_learning_rate": 0.003,
    "agent": {"horizon": 200, "n_trajectories": 32, "queries_per_iteration": 16,
              "learning_rate": 0.01},
}


def _run_seed(seed: int, cfg: dict[str, Any], progress: bool
              ) -> dict[str, tuple[dict[str, np.ndarray], Any, Any]]:
    """Shared risk-neutral pre-training, then one fine-tuning run per learner."""
    import copy

    from riskrl.agents.deep_pbrl import DeepPbRL

    base = DeepPbRL(objective="mean", alpha=0.1, seed=seed,
                    preference_budget=int(cfg["pretrain_budget"]), **cfg["agent"])
    pre = base.learn(int(cfg["pretrain_iterations"]), progress=progress)
    out = {}
    for label, objective in LEARNERS.items():
        agent = copy.deepcopy(base)  # same policy, reward model, preferences and streams
        agent.set_params(objective=objective, preference_budget=int(cfg["pretrain_budget"])
                         + int(cfg["finetune_budget"]),
                         learning_rate=float(cfg["finetune_learning_rate"]))
        fine = agent.learn(int(cfg["finetune_iterations"]), progress=progress)
        out[label] = (agent.evaluate(int(cfg["eval_episodes"]), seed=10_000 + seed), pre, fine)
    return out


def _table(results: Any) -> Any:
    import pandas as pd

    from riskrl.experiments.evaluation import summary_table, t_interval

    table = summary_table(results, by=["learner"], value="return", alpha=0.1)
    rows = []
    for label in table["learner"]:
        per_seed = results[results["learner"] == label].groupby("seed")
        stats = np.array([[g["penalty"].mean(), g["mean_velocity"].mean()] for _, g in per_seed])
        mean, lo, hi = t_interval(stats, 0.95, axis=0)
        rows.append({"learner": label,  # (a fraction: its interval clipped to [0, 1])
                     "penalty_fraction": mean[0], "penalty_fraction_lo": max(lo[0], 0.0),
                     "penalty_fraction_hi": min(hi[0], 1.0),
                     "velocity": mean[1], "velocity_lo": lo[1], "velocity_hi": hi[1]})
    return table.merge(pd.DataFrame(rows), on="learner")


def reproduce(out_dir: Path, quick: bool = False, seeds: list[int] | None = None,
              progress: bool = True) -> Any:
    """Train both learners on a few seeds, evaluate, tabulate and plot.

    Parameters
    ----------
    out_dir : path-like
        Output folder (created).
    quick : bool, default=False
        The CI-sized form (:data:`QUICK`: horizon 100, 2 + 2 iterations) instead of
        :data:`FULL` (horizon 200, 150 shared + 40 fine-tuning iterations of 32
        trajectories; 2,000 + 640 preferences per learner).
    seeds : list of int or None
        Training seeds (default: the form's, ``[0, 1]`` quick, ``[0, 1, 2]`` full).
    progress : bool, default=True
        Progress bars.

    Returns
    -------
    table : pandas.DataFrame
        One row per learner: ``n_seeds``, ``mean``, ``cvar_0.1``, ``min`` of the true
        evaluation return, ``penalty_fraction`` (episodes with >= 1 penalty) and
        ``velocity``, each with ``_lo``/``_hi`` 95% t-interval bounds over seeds.

    References
    ----------
    Zhao et al., RA-PbRL, NeurIPS 2024, arXiv:2410.23569 (review discussion: HalfCheetah).
    Urpí, Curi, Krause, ICLR 2021, arXiv:2102.05371 (the risky HalfCheetah).
    """
    import copy

    import pandas as pd

    import riskrl
    from riskrl._io import write_json, write_parquet
    from riskrl.experiments.plotting import plot_learning_curves, plot_return_histograms
    from riskrl.experiments.reproductions import prepare_reproduction_dir, save_outputs
    from riskrl.experiments.reproductions._ra_ucb_common import check_seeds

    cfg = copy.deepcopy(QUICK if quick else FULL)
    cfg["seeds"] = check_seeds(seeds, cfg["seeds"], "reproduce('halfcheetah')")
    out = prepare_reproduction_dir(out_dir, "halfcheetah", quick=quick, seeds=cfg["seeds"],
                                   arguments=cfg)
    start, cpu_start = time.perf_counter(), time.process_time()
    episodes, curves = [], []
    for seed in cfg["seeds"]:
        for label, (ev, pre, fine) in _run_seed(int(seed), cfg, progress).items():
            n = len(ev["return"])
            episodes.append(pd.DataFrame({
                "learner": label, "objective": LEARNERS[label], "seed": int(seed),
                "episode": np.arange(n), "return": ev["return"], "events": ev["events"],
                "penalty": ev["events"] > 0, "mean_velocity": ev["mean_velocity"]}))
            for phase, hist in (("pretrain", pre), ("finetune", fine)):
                curves.append(pd.DataFrame({
                    "learner": label, "objective": LEARNERS[label], "seed": int(seed),
                    "phase": phase, "return": hist.returns, "wall_time": hist.wall_time,
                    **dict(hist.extra)}))
    results = pd.concat(episodes, ignore_index=True)
    curve_frame = pd.concat(curves, ignore_index=True)
    curve_frame["iteration"] = curve_frame.groupby(["learner", "seed"]).cumcount() + 1
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start

    table = _table(results)
    form = "quick" if quick else "full"
    save_outputs(out, results, table, echo=print,
                 title=f"RiskyHalfCheetah-v0, DeepPbRL ({form} form, {wall:.0f} s)")
    write_parquet(out / "curves.parquet", curve_frame)

    def per_seed(column: str) -> dict[str, np.ndarray]:
        return {label: np.stack([g[column].to_numpy() for _, g in
                                 curve_frame[curve_frame["learner"] == label].groupby("seed")])
                for label in LEARNERS}

    plot_learning_curves(per_seed("return"), out / "learning_curves.png",
                         title="RiskyHalfCheetah: true return of the sampled trajectories",
                         ylabel="mean true return", xlabel="iteration")
    plot_learning_curves(per_seed("penalty_fraction"), out / "penalty_curves.png",
                         title="RiskyHalfCheetah: trajectories with a penalty event",
                         ylabel="fraction of trajectories", xlabel="iteration")
    plot_return_histograms({label: results.loc[results["learner"] == label, "return"]
                            .to_numpy() for label in LEARNERS}, out / "return_histogram.png",
                           title="RiskyHalfCheetah: evaluation returns (all seeds)",
                           xlabel="true return")
    write_json(out / "meta.json", {"form": form, "config": cfg, "wall_time_s": wall,
                                   "cpu_time_s": cpu,
                                   "riskrl": riskrl.__version__,
                                   "torch": _version("torch"), "mujoco": _version("mujoco"),
                                   "gymnasium": _version("gymnasium")})
    return table


def _version(module: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(module)
    except PackageNotFoundError:
        return "not installed"
