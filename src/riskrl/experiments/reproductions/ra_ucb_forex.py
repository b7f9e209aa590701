"""RA-UCB Fig. 3: normalised terminal wealth of RA-UCB trading EUR/USD, per CVaR alpha.

``riskrl reproduce ra-ucb-forex [--quick]``. For every training seed and alpha in
{0.9, 0.5, 0.1}, RA-UCB (Lam et al., ICLR 2023, Alg. 1) is trained on the **train split**
(Jan-Sep 2017) of ``riskrl/ForexTrading-v0``: its episodes replay training history and its
weak simulator is the env's k-nearest-neighbour bootstrap of that split (``docs/forex.md``).
Its greedy policy is then evaluated **out of sample** on ``n_eval`` (1000) episodes of the
**test split** (Oct-Dec 2017), and on their first 100 (the paper's number); the score of an
episode is its normalised terminal wealth ``info["wealth"]`` (1 + the sum of the hourly
rewards; 1.0 = break-even). The paper did not separate train and test: this reproduction
reports out-of-sample wealth, and the in-sample (train split) wealth beside it.

Beside RA-UCB the table has fixed reference policies (always long, always short: they
pay the fee once) and, in the full form, KOVI, the risk-neutral kernel baseline. Every
policy holds the full 10,000 EUR long or short every hour (the env has no flat action), so
the spread of wealth is nearly the same for every policy: a risk-averse policy can shape the
tail only through *which* side it holds, and pays a fee for every change of side (``flips``
counts them per episode).

Outputs in ``out_dir``: ``fig3_histograms.png`` (test wealth pooled over seeds, mean lines),
``fig3_histograms_100.png`` (first seed, 100 episodes), ``beyond_histograms.png``,
``results.parquet`` (one row per evaluation episode), ``runs.parquet`` (one row per policy),
``table.{md,csv}`` (test, 1000 episodes), ``table_100.{md,csv}``, ``table_train.{md,csv}``
(in sample), ``config.json``.

References
----------
Lam, Verma, Low, Jaillet. Risk-Aware Reinforcement Learning with Coherent Risk Measures and
Non-Linear Function Approximation. ICLR 2023, §5.2 and Fig. 3.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from riskrl.experiments.reproductions._ra_ucb_common import (
    TAIL_ALPHA,
    aggregate_runs,
    check_config,
    check_seeds,
    new_figure,
    risk_label,
    save_figure,
    tail_stats,
    train_kernel_agent,
)

__all__ = ["ForexConfig", "FULL", "QUICK", "reproduce", "train_forex_agent",
           "evaluate_wealth"]

CV = f"cvar_{TAIL_ALPHA:g}"


@dataclass(frozen=True)
class ForexConfig:
    """Budget and hyper-parameters of the forex reproduction.

    Parameters
    ----------
    n_episodes : int
        T, training episodes (48 hours each, random start bars of the train split).
    n_samples : int
        m, bootstrap draws per past pair (the simulator has 20 neighbours per state).
    beta : float
        Bonus width, in units of the normalised hourly reward (about 1e-3 per hour).
    length_scale : float
        RBF length scale on the z-scored features and the position (one for all 25).
    solver, n_landmarks
        RA-UCB's regression solver and Nyström rank.
    n_eval, paper_eval : int
        Test-split evaluation episodes per policy (1000) and the paper's 100 (a prefix).
    n_eval_train : int
        In-sample evaluation episodes (train split).
    risks : tuple of str
    kovi : bool
        Also train KOVI.
    seeds : tuple of int
        Training seeds; evaluation episodes of seed s use ``SeedSequence((s, 2023))``.
    env_kwargs : dict
        ``ForexTradingEnv`` arguments other than ``split``.
    """

    n_episodes: int = 300
    n_samples: int = 20
    beta: float = 1e-4
    length_scale: float = 10.0
    solver: str = "nystrom"
    n_landmarks: int = 256
    n_eval: int = 1000
    paper_eval: int = 100
    n_eval_train: int = 200
    risks: tuple[str, ...] = ("cvar:0.9", "cvar:0.5", "cvar:0.1")
    kovi: bool = True
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    env_kwargs: dict = field(default_factory=dict)


#: The full form (about 20-30 minutes on 2 shared cores; see docs/ra_ucb_experiments.md).
FULL = ForexConfig()
#: The CI form (under 45 s): one seed, a short run, 100 test episodes.
QUICK = ForexConfig(n_episodes=40, n_samples=10, n_eval=100, n_eval_train=50, kovi=False,
                    seeds=(0,))


def _make_env(cfg: ForexConfig, split: str) -> Any:
    from riskrl.envs.forex import ForexTradingEnv

    return ForexTradingEnv(split=split, **cfg.env_kwargs)


def train_forex_agent(algo: str, risk: str, seed: int, cfg: ForexConfig,
                      progress: bool = False) -> tuple[Any, float]:
    """Train RA-UCB (``algo="ra-ucb"``) or KOVI (``"kovi"``) on the train split.

    Returns
    -------
    agent : RAUCB or KOVI
    train_s : float
        Wall time of ``learn`` in seconds.
    """
    env = _make_env(cfg, "train")
    return train_kernel_agent(env, algo, risk, seed, cfg, progress)


def evaluate_wealth(env: Any, act: Callable[[Any, int], int], n_episodes: int,
                    seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised terminal wealth of ``n_episodes`` episodes, and the flips in each.

    Uses :func:`riskrl.experiments.evaluation.evaluate_policy` (the Gymnasium loop; the
    episodes' reset seeds come from ``SeedSequence((seed, 2023))``). A flip is a change of
    side (short <-> long) after the first hour; each costs ``2 * fee``.

    Returns
    -------
    wealth : ndarray of shape (n_episodes,)
    flips : int ndarray of shape (n_episodes,)
    """
    from riskrl.experiments.evaluation import evaluate_policy

    flips: list[int] = []

    def counted(obs: Any, step: int) -> int:
        a = int(act(obs, step))
        if step == 0:
            flips.append(0)
        elif 2 * a - 1 != int(np.asarray(obs)[0]):
            flips[-1] += 1
        return a

    wealth = evaluate_policy(env, counted, n_episodes, seed=np.random.SeedSequence(
        (int(seed), 2023)), score=lambda ret, info: info["wealth"])
    return wealth, np.asarray(flips, dtype=np.int64)


def _record(algo: str, risk: str, seed: int, wealth: np.ndarray, flips: np.ndarray,
            wealth_train: np.ndarray, cfg: ForexConfig, train_s: float) -> dict:
    rec: dict[str, Any] = {"algo": algo, "risk": risk, "seed": seed, "train_s": train_s}
    rec.update(tail_stats(wealth))
    rec["std"] = float(wealth.std(ddof=1)) if wealth.size > 1 else 0.0
    for k, v in tail_stats(wealth[: cfg.paper_eval]).items():
        rec[f"{k}_100"] = v
    for k, v in tail_stats(wealth_train).items():
        rec[f"{k}_train"] = v
    rec["flips"] = float(flips.mean())
    return rec


def reproduce(out_dir: Path, quick: bool = False, seeds: list[int] | None = None,
              progress: bool = True, config: ForexConfig | None = None) -> Any:
    """Run the forex reproduction (Fig. 3) and write its files into ``out_dir``.

    Parameters
    ----------
    out_dir : pathlib.Path
    quick : bool, default=False
        The CI form :data:`QUICK` instead of :data:`FULL`.
    seeds : list of int or None
        Training seeds (default: the config's).
    progress : bool, default=True
        A progress bar over the runs (the table is printed either way).
    config : ForexConfig or None
        Overrides the form entirely.

    Returns
    -------
    table : pandas.DataFrame
        Test split, one row per (algo, risk): ``n_seeds``, ``mean``, ``cvar_0.1``, ``min``
        of the normalised terminal wealth with 95% intervals over seeds, then ``std``,
        ``flips`` and ``train_s`` (means over seeds).
    """
    import pandas as pd
    from tqdm.auto import tqdm

    from riskrl._io import atomic_write_bytes, write_json, write_parquet
    from riskrl.experiments.evaluation import format_table
    from riskrl.experiments.reproductions import save_outputs

    cfg = config if config is not None else (QUICK if quick else FULL)
    check_config(cfg, ForexConfig, "reproduce('ra-ucb-forex')")  # before anything is written
    seed_list = check_seeds(seeds, cfg.seeds, "reproduce('ra-ucb-forex')")
    cfg = dataclasses.replace(cfg, seeds=tuple(seed_list))
    from riskrl.experiments.reproductions import prepare_reproduction_dir

    out = prepare_reproduction_dir(out_dir, "ra-ucb-forex", quick=quick, seeds=seed_list,
                                   arguments=dataclasses.asdict(cfg))
    test_env, train_env = _make_env(cfg, "test"), _make_env(cfg, "train")
    jobs = [("ra-ucb", r) for r in cfg.risks] + ([("kovi", "mean")] if cfg.kovi else [])
    fixed: dict[str, Callable[[Any, int], int]] = {
        "always-long": lambda obs, step: 1, "always-short": lambda obs, step: 0}
    runs, frames, wealth_of = [], [], {}
    bar = tqdm(total=len(jobs) * len(seed_list), disable=not progress, desc="ra-ucb-forex",
               leave=False)
    for seed in seed_list:
        policies = []
        for algo, risk in jobs:
            agent, train_s = train_forex_agent(algo, risk, seed, cfg)
            policies.append((algo, risk, agent.act, train_s))
            bar.update()
        policies += [(name, "-", act, np.nan) for name, act in fixed.items()]
        for algo, risk, act, train_s in policies:
            wealth, flips = evaluate_wealth(test_env, act, cfg.n_eval, seed)
            wealth_train, _ = evaluate_wealth(train_env, act, cfg.n_eval_train, seed)
            runs.append(_record(algo, risk, seed, wealth, flips, wealth_train, cfg, train_s))
            frames.append(pd.DataFrame({"algo": algo, "risk": risk, "seed": seed,
                                        "split": "test", "episode": np.arange(wealth.size),
                                        "wealth": wealth, "flips": flips}))
            wealth_of[(algo, risk, seed)] = wealth
    bar.close()
    runs_df = pd.DataFrame(runs)
    results = pd.concat(frames, ignore_index=True)
    table = aggregate_runs(runs_df, ["algo", "risk"], ["mean", CV, "min"],
                           ["std", "flips", "train_s"])
    title = (f"RA-UCB forex (Fig. 3): normalised terminal wealth, test split (Oct-Dec 2017), "
             f"{cfg.n_eval} episodes per policy, {len(seed_list)} seed(s), T = "
             f"{cfg.n_episodes}, m = {cfg.n_samples}")
    save_outputs(out, results, table, title=title, echo=None)
    text = format_table(table, floatfmt=".5f")  # wealth differences are ~1e-4: 5 decimals
    atomic_write_bytes(out / "table.md", f"# {title}\n\n```\n{text}\n```\n".encode())
    print(f"{title}\n{text}")
    write_parquet(out / "runs.parquet", runs_df)
    for suffix, heading in (("100", f"the paper's {cfg.paper_eval} test episodes"),
                            ("train", f"in sample: {cfg.n_eval_train} train-split episodes")):
        sub = runs_df.drop(columns=["mean", CV, "min"]).rename(
            columns={f"mean_{suffix}": "mean", f"{CV}_{suffix}": CV, f"min_{suffix}": "min"})
        t = aggregate_runs(sub, ["algo", "risk"], ["mean", CV, "min"])
        atomic_write_bytes(out / f"table_{suffix}.csv", t.to_csv(index=False).encode())
        atomic_write_bytes(out / f"table_{suffix}.md", (
            f"# Normalised terminal wealth, {heading}\n\n```\n{format_table(t, floatfmt='.5f')}"
            "\n```\n").encode())
    write_json(out / "config.json", {**dataclasses.asdict(cfg), "quick": quick})
    _figures(out, cfg, seed_list, wealth_of)
    return table


def _figures(out: Path, cfg: ForexConfig, seeds: list[int], wealth_of: dict) -> None:
    from riskrl.experiments.plotting import plot_return_histograms

    def pooled(algo: str, risk: str) -> np.ndarray:
        return np.concatenate([wealth_of[(algo, risk, s)] for s in seeds])

    main = {f"RA-UCB {risk_label(r)}": pooled("ra-ucb", r) for r in cfg.risks}
    plot_return_histograms(main, out / "fig3_histograms.png", xlabel="normalised terminal wealth",
                           title=f"RA-UCB, EUR/USD test split: {cfg.n_eval} episodes x "
                                 f"{len(seeds)} seed(s)")
    s0 = seeds[0]
    paper = {f"RA-UCB {risk_label(r)}": wealth_of[("ra-ucb", r, s0)][: cfg.paper_eval]
             for r in cfg.risks}
    plot_return_histograms(paper, out / "fig3_histograms_100.png", bins=20,
                           xlabel="normalised terminal wealth",
                           title=f"RA-UCB, EUR/USD test split: the paper's {cfg.paper_eval} "
                                 f"episodes (seed {s0})")
    refs = {"always long": pooled("always-long", "-"), "always short": pooled("always-short", "-")}
    if cfg.kovi:
        refs = {"KOVI": pooled("kovi", "mean"), **refs}
    refs[f"RA-UCB {risk_label(cfg.risks[-1])}"] = pooled("ra-ucb", cfg.risks[-1])
    fig, axes = new_figure(1, 1)
    ax = axes[0, 0]
    allv = np.concatenate(list(refs.values()))
    edges = np.linspace(allv.min(), allv.max() + 1e-12, 41)
    for i, (label, v) in enumerate(refs.items()):
        color = f"C{i}"
        ax.hist(v, bins=edges, density=True, histtype="step", lw=1.4, color=color,
                label=f"{label} (mean {v.mean():.5f}, CVaR0.1 {tail_stats(v)[CV]:.5f})")
        ax.axvline(v.mean(), color=color, ls="--", lw=1.0)
    ax.set_xlabel("normalised terminal wealth")
    ax.set_ylabel("density")
    ax.set_title("Reference policies beside RA-UCB, EUR/USD test split", fontsize="small")
    ax.legend(fontsize="x-small")
    save_figure(fig, out / "beyond_histograms.png")
