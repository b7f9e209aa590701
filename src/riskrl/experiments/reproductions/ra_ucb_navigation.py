"""RA-UCB Fig. 2: return distributions of RA-UCB on the continuous cliff walk, per CVaR alpha.

``riskrl reproduce ra-ucb-navigation [--quick]``. For every training seed and every risk
measure, RA-UCB (Lam et al., ICLR 2023, Alg. 1) is trained on ``riskrl/RobotNavigation-v0``
and its greedy policy is evaluated on ``n_eval`` (1000) fresh episodes from the real start
(and on the first 50 of them, the paper's number); beside it:

- the fine-grid nested planner (:mod:`riskrl.planning.grid`): the optimum of the same nested
  objective, the nested value of the learned policy (its actions at every grid node), and the
  optimal policy's own return distribution (rows ``grid-optimal``);
- the distance the routes keep from the cliff: per episode, the smallest distance to the cliff
  of the positions above its middle (``2 <= x <= 10``; a fall there counts 0), averaged over
  episodes (``cliff_dist``); the start and the goal lie next to the cliff, so the whole
  path's minimum would say nothing;
- beyond the paper (full form): the same run with EVaR and Wang measures and KOVI
  (Yang et al., NeurIPS 2020), the risk-neutral kernel baseline.

Outputs in ``out_dir``: ``fig2_histograms.png`` (pooled over seeds), ``fig2_histograms_50.png``
(first seed, 50 episodes), ``planner_histograms.png``, ``routes.png``,
``beyond_histograms.png`` (full form), ``results.parquet`` (one row per evaluation episode),
``runs.parquet`` (one row per learned policy), ``table.{md,csv}`` (1000 episodes),
``table_50.{md,csv}``, ``claims.md`` and ``config.json``.

The paper's claim is that alpha = 0.1 has the best lower tail and alpha = 0.9 the best mean.
RA-UCB optimises the *nested* risk, which is not the CVaR of the total return (SPEC §5):
``claims.md`` checks the claim on the learned policies and on the planner's optimal ones,
with the numbers. Budgets, choices and measured results: ``docs/ra_ucb_experiments.md``.

References
----------
Lam, Verma, Low, Jaillet. Risk-Aware Reinforcement Learning with Coherent Risk Measures and
Non-Linear Function Approximation. ICLR 2023, §5.1 and Fig. 2.
Yang, Jin, Wang, Wang, Jordan. Provably Efficient Reinforcement Learning with Kernel and
Neural Function Approximations. NeurIPS 2020, arXiv:2011.04622 (KOVI).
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
    RandomStarts,
    aggregate_runs,
    check_config,
    check_seeds,
    new_figure,
    risk_label,
    save_figure,
    tail_stats,
    train_kernel_agent,
)

__all__ = ["NavigationConfig", "FULL", "QUICK", "reproduce", "train_navigation_agent",
           "greedy_policy", "cliff_distance", "evaluate_navigation", "plot_routes",
           "check_claims"]

CV = f"cvar_{TAIL_ALPHA:g}"
KOVI_RISK = "mean"  # KOVI's objective, and the risk its nested value is computed under


@dataclass(frozen=True)
class NavigationConfig:
    """Budget and hyper-parameters of the navigation reproduction.

    Parameters
    ----------
    n_episodes : int
        T, RA-UCB (and KOVI) training episodes.
    n_samples : int
        m, weak-simulator draws per past pair. At least 20: with m = 10 the plug-in CVaR_0.1
        and EVaR_0.1 of the m draws are both their minimum, and the two learners coincide.
    beta, length_scale, solver, n_landmarks
        RA-UCB's bonus width, RBF length scale (room units), solver and Nyström rank.
    random_start : float in [0, 1]
        Probability of an exploring start in training (:class:`RandomStarts`).
    n_eval, paper_eval : int
        Evaluation episodes per learned policy (1000), and the paper's 50 (a prefix).
    resolution, n_angles : float, int
        Fine-grid planner: grid spacing and slip angles.
    risks : tuple of str
        The Fig. 2 measures (CVaR alpha in {0.9, 0.5, 0.1}).
    extra_risks : tuple of str
        Beyond the paper: EVaR_0.5, EVaR_0.1 and Wang with lam = 0.8, 1.75, the levels at
        which Wang equals CVaR_0.5 and CVaR_0.1 on a normal return (mu - lam sigma).
    kovi : bool
        Also train KOVI (risk-neutral baseline).
    seeds : tuple of int
        Training seeds (the evaluation episodes of seed s use ``SeedSequence((s, 2023))``).
    n_route_paths : int
        Evaluation paths drawn per panel of ``routes.png``.
    env_kwargs : dict
        ``RobotNavigationEnv`` arguments (default: the env's documented defaults).
    """

    n_episodes: int = 600
    n_samples: int = 20
    beta: float = 0.3
    length_scale: float = 1.5
    solver: str = "nystrom"
    n_landmarks: int = 512
    random_start: float = 0.5
    n_eval: int = 1000
    paper_eval: int = 50
    resolution: float = 0.1
    n_angles: int = 48
    risks: tuple[str, ...] = ("cvar:0.9", "cvar:0.5", "cvar:0.1")
    extra_risks: tuple[str, ...] = ("evar:0.5", "evar:0.1", "wang:0.8", "wang:1.75")
    kovi: bool = True
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    n_route_paths: int = 25
    env_kwargs: dict = field(default_factory=dict)


#: The full form (about 25-40 minutes on 2 shared cores; see docs/ra_ucb_experiments.md).
FULL = NavigationConfig()
#: The CI form (under 45 s): CVaR only, one seed, a short run, a coarse planner grid.
QUICK = NavigationConfig(n_episodes=150, n_samples=5, n_landmarks=256, n_eval=200,
                         resolution=0.25, n_angles=16, extra_risks=(), kovi=False, seeds=(0,),
                         n_route_paths=20)


def _make_env(cfg: NavigationConfig) -> Any:
    from riskrl.envs.navigation import RobotNavigationEnv

    return RobotNavigationEnv(**cfg.env_kwargs)


def train_navigation_agent(algo: str, risk: str, seed: int, cfg: NavigationConfig,
                           progress: bool = False) -> tuple[Any, float]:
    """Train RA-UCB (``algo="ra-ucb"``) or KOVI (``"kovi"``) on a fresh navigation env.

    Returns
    -------
    agent : RAUCB or KOVI
        Trained; its env is the (wrapped) training env.
    train_s : float
        Wall time of ``learn`` in seconds.
    """
    env = _make_env(cfg)
    if cfg.random_start > 0:
        env = RandomStarts(env, cfg.random_start)
    return train_kernel_agent(env, algo, risk, seed, cfg, progress)


def greedy_policy(agent: Any) -> Callable[[int, np.ndarray], np.ndarray]:
    """``policy(step, positions (N, 2)) -> actions (N,)``: the agent's greedy actions, batched
    (the same as ``agent.act`` row by row: argmax of ``q_values``, ties to the lowest index)."""
    def policy(step: int, positions: np.ndarray) -> np.ndarray:
        return np.argmax(agent.q_values(positions, step), axis=1)
    return policy


def cliff_distance(env: Any, paths: np.ndarray, x_range: tuple[float, float] = (2.0, 10.0)
                   ) -> np.ndarray:
    """Per episode, the smallest distance to the cliff of the positions with x in ``x_range``.

    Parameters
    ----------
    env : RobotNavigationEnv (or a wrapper)
    paths : ndarray of shape (n, H + 1, 2)
        Positions, NaN after the end (:class:`riskrl.planning.grid.Rollouts`); the start
        (index 0) is left out.
    x_range : (float, float), default=(2, 10)
        The stretch above the cliff's middle.

    Returns
    -------
    ndarray of shape (n,)
        NaN for an episode that never entered the stretch.
    """
    base = env.unwrapped
    pos = np.asarray(paths, dtype=np.float64)[:, 1:]
    with np.errstate(invalid="ignore"):
        inside = (pos[..., 0] >= x_range[0]) & (pos[..., 0] <= x_range[1])
        d = np.where(inside, base.distance_to_cliff(np.nan_to_num(pos)), np.inf)
    out = d.min(axis=1)
    out[~np.isfinite(out)] = np.nan
    return out


def evaluate_navigation(env: Any, policy: Callable, n_episodes: int, seed: int) -> dict:
    """Simulate ``n_episodes`` episodes from the start; returns, events and cliff distance.

    Episodes come from :func:`riskrl.planning.grid.simulate` (the env's transition law,
    vectorised over episodes) with the generator ``SeedSequence((seed, 2023))``.

    Returns
    -------
    dict of ndarrays of shape (n_episodes,)
        ``return``, ``length``, ``reached_goal``, ``fell``, ``cliff_dist``, and ``paths``
        (n_episodes, H + 1, 2).
    """
    from riskrl.planning.grid import simulate

    rng = np.random.default_rng(np.random.SeedSequence((int(seed), 2023)))
    r = simulate(env, policy, n_episodes=n_episodes, seed=rng)
    return {"return": r.returns, "length": r.lengths, "reached_goal": r.reached_goal,
            "fell": r.fell, "cliff_dist": cliff_distance(env, r.paths), "paths": r.paths}


def _run_record(algo: str, risk: str, seed: int, ev: dict, cfg: NavigationConfig,
                nested: float, optimum: float, train_s: float) -> dict:
    rec: dict[str, Any] = {"algo": algo, "risk": risk, "seed": seed, "train_s": train_s}
    rec.update(tail_stats(ev["return"]))
    for k, v in tail_stats(ev["return"][: cfg.paper_eval]).items():
        rec[f"{k}_50"] = v
    cd = ev["cliff_dist"]
    rec["cliff_dist"] = float(np.nanmean(cd)) if np.isfinite(cd).any() else np.nan
    rec["goal"] = float(np.mean(ev["reached_goal"]))
    rec["fell"] = float(np.mean(ev["fell"]))
    rec["length"] = float(np.mean(ev["length"]))
    rec["nested"] = nested
    rec["optimum"] = optimum
    return rec


def _episodes_frame(algo: str, risk: str, seed: int, ev: dict) -> Any:
    import pandas as pd

    n = len(ev["return"])
    return pd.DataFrame({"algo": algo, "risk": risk, "seed": seed, "episode": np.arange(n),
                         "return": ev["return"], "length": ev["length"],
                         "reached_goal": ev["reached_goal"], "fell": ev["fell"],
                         "cliff_dist": ev["cliff_dist"]})


def plot_routes(env: Any, panels: list[tuple[str, np.ndarray, float]], path: Path,
                n_paths: int = 40) -> Path:
    """Room, cliff, goal and sampled evaluation paths, one panel per policy.

    Parameters
    ----------
    env : RobotNavigationEnv
    panels : list of (title, paths (n, H + 1, 2), mean cliff distance)
    path : pathlib.Path
        PNG to write.
    n_paths : int
        Paths drawn per panel (the first ones).
    """
    from matplotlib.patches import Circle, Rectangle

    base = env.unwrapped
    n = len(panels)
    fig, axes = new_figure(n, 1, figsize=(7.5, 2.3 * n + 0.3), dpi=80)  # small PNG
    x0, x1, y0, y1 = (float(v) for v in base.cliff_box)
    for ax, (title, paths, dist) in zip(axes[:, 0], panels):
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=(0.55, 0.2, 0.2), alpha=0.8))
        ax.add_patch(Circle(tuple(base.goal_center), base.goal_radius, color=(0.2, 0.65, 0.3)))
        for p in paths[:n_paths]:
            ok = np.isfinite(p[:, 0])
            ax.plot(p[ok, 0], p[ok, 1], color=(0.15, 0.3, 0.8), lw=0.8, alpha=0.35)
        ax.plot(*base.start, "o", color="k", ms=4)
        ax.set_xlim(0, base.width)
        ax.set_ylim(0, base.height)
        ax.set_aspect("equal")
        ax.set_title(f"{title}: mean min distance to the cliff over x in [2, 10] = {dist:.2f}",
                     fontsize="small")
        ax.set_ylabel("y")
    axes[-1, 0].set_xlabel("x")
    return save_figure(fig, path)


def _hist_panels(panels: list[tuple[str, dict[str, np.ndarray]]], path: Path) -> Path:
    """Several return-histogram panels with shared bins and mean lines."""
    pooled = np.concatenate([v for _, d in panels for v in d.values()])
    edges = np.linspace(pooled.min(), pooled.max() + 1e-9, 41)
    fig, axes = new_figure(len(panels), 1, figsize=(7.0, 2.6 * len(panels) + 0.3))
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    for ax, (title, data) in zip(axes[:, 0], panels):
        for i, (label, v) in enumerate(data.items()):
            c = cmap(i % 10)
            ax.hist(v, bins=edges, density=True, histtype="step", lw=1.4, color=c,
                    label=f"{label} (mean {v.mean():.2f}, CVaR0.1 {tail_stats(v)[CV]:.2f})")
            ax.axvline(v.mean(), color=c, ls="--", lw=1.0)
        ax.set_title(title, fontsize="small")
        ax.set_ylabel("density")
        ax.legend(fontsize="x-small")
    axes[-1, 0].set_xlabel("return")
    return save_figure(fig, path)


def check_claims(table: Any, risks: tuple[str, ...]) -> list[str]:
    """Check Fig. 2's claim on the CVaR rows of ``table``, per algorithm; lines of text.

    For each of ``ra-ucb`` and ``grid-optimal``: which alpha has the best mean, the best
    CVaR_0.1 and the best min of return, and whether the cliff distance grows as alpha falls.
    """
    lines = []
    alphas = {r: float(r.partition(":")[2]) for r in risks if r.startswith("cvar:")}
    if len(alphas) < 2:
        return lines
    hi_a, lo_a = max(alphas.values()), min(alphas.values())
    for algo in ("ra-ucb", "grid-optimal"):
        sub = table[(table["algo"] == algo) & table["risk"].isin(list(alphas))]
        if len(sub) < 2:
            continue
        a = sub["risk"].map(alphas).to_numpy()
        order = np.argsort(-a)  # alpha falling

        def best(col: str, sub: Any = sub, a: np.ndarray = a) -> list[float]:
            """Every alpha attaining the column's best value (ties to rounding), falling."""
            x = sub[col].to_numpy(dtype=np.float64)
            top = np.nanmax(x)
            return sorted({float(v) for v in a[x >= top - 1e-12 * max(1.0, abs(top))]},
                          reverse=True)

        def at(alphas_: list[float]) -> str:
            return " and ".join(f"{v:g}" for v in alphas_) + (" (tied)" if len(alphas_) > 1
                                                               else "")

        fmt = ", ".join(f"{alphas[r]:g}: mean {m:.3f} / {CV} {c:.3f} / min {n:.3f}"
                        for r, m, c, n in zip(sub["risk"], sub["mean"], sub[CV], sub["min"]))
        lines.append(f"{algo}: {fmt}")
        lines.append(f"  best mean at alpha = {at(best('mean'))} (claim: {hi_a:g}) -> "
                     f"{'holds' if hi_a in best('mean') else 'does not hold'}")
        lines.append(f"  best {CV} at alpha = {at(best(CV))} (claim: {lo_a:g}) -> "
                     f"{'holds' if lo_a in best(CV) else 'does not hold'}; best min at "
                     f"alpha = {at(best('min'))}")
        d = sub["cliff_dist"].to_numpy()[order]
        mono = bool(np.all(np.diff(d) > 0))
        lines.append("  cliff distance as alpha falls: " + " -> ".join(f"{x:.3f}" for x in d)
                     + f" ({'increasing' if mono else 'not monotone'})")
    return lines


def reproduce(out_dir: Path, quick: bool = False, seeds: list[int] | None = None,
              progress: bool = True, config: NavigationConfig | None = None) -> Any:
    """Run the navigation reproduction (Fig. 2) and write its files into ``out_dir``.

    Parameters
    ----------
    out_dir : pathlib.Path
        Output folder (created).
    quick : bool, default=False
        The CI form :data:`QUICK` instead of :data:`FULL`.
    seeds : list of int or None
        Training seeds (default: the config's).
    progress : bool, default=True
        A progress bar over the runs (the table is printed either way).
    config : NavigationConfig or None
        Overrides the form entirely.

    Returns
    -------
    table : pandas.DataFrame
        One row per (algo, risk): ``n_seeds``, ``mean``, ``cvar_0.1``, ``min``,
        ``cliff_dist``, ``nested`` with ``_lo``/``_hi`` 95% intervals over seeds, and
        ``optimum``, ``goal``, ``fell``, ``train_s`` (means over seeds).
    """
    import pandas as pd
    from tqdm.auto import tqdm

    from riskrl._io import atomic_write_bytes, write_json, write_parquet
    from riskrl.experiments.evaluation import format_table
    from riskrl.experiments.reproductions import save_outputs
    from riskrl.planning.grid import GridPlanner, nested_policy_value

    cfg = config if config is not None else (QUICK if quick else FULL)
    check_config(cfg, NavigationConfig, "reproduce('ra-ucb-navigation')")  # before anything is written
    seed_list = check_seeds(seeds, cfg.seeds, "reproduce('ra-ucb-navigation')")
    cfg = dataclasses.replace(cfg, seeds=tuple(seed_list))
    from riskrl.experiments.reproductions import prepare_reproduction_dir

    out = prepare_reproduction_dir(out_dir, "ra-ucb-navigation", quick=quick,
                                   seeds=seed_list, arguments=dataclasses.asdict(cfg))
    env = _make_env(cfg)
    jobs = [("ra-ucb", r) for r in (*cfg.risks, *cfg.extra_risks)]
    if cfg.kovi:
        jobs.append(("kovi", KOVI_RISK))
    planners = {}
    for risk in dict.fromkeys(r for _, r in jobs):
        planners[risk] = GridPlanner(env, risk, resolution=cfg.resolution,
                                     n_angles=cfg.n_angles).plan()
    runs, episodes, evals = [], [], {}
    bar = tqdm(total=len(jobs) * len(seed_list), disable=not progress, desc="ra-ucb-navigation",
               leave=False)
    for seed in seed_list:
        for algo, risk in jobs:
            agent, train_s = train_navigation_agent(algo, risk, seed, cfg)
            policy = greedy_policy(agent)
            ev = evaluate_navigation(env, policy, cfg.n_eval, seed)
            _, nested = nested_policy_value(env, risk, policy, resolution=cfg.resolution,
                                            n_angles=cfg.n_angles)
            opt = float(planners[risk].start_value_)
            runs.append(_run_record(algo, risk, seed, ev, cfg, float(nested), opt, train_s))
            episodes.append(_episodes_frame(algo, risk, seed, ev))
            evals[(algo, risk, seed)] = ev
            bar.update()
        for risk, planner in planners.items():
            ev = evaluate_navigation(env, lambda h, x, p=planner: p.act(h, x), cfg.n_eval, seed)
            opt = float(planner.start_value_)
            runs.append(_run_record("grid-optimal", risk, seed, ev, cfg, opt, opt, np.nan))
            episodes.append(_episodes_frame("grid-optimal", risk, seed, ev))
            evals[("grid-optimal", risk, seed)] = ev
    bar.close()
    runs_df = pd.DataFrame(runs)
    results = pd.concat(episodes, ignore_index=True)
    metrics = ["mean", CV, "min", "cliff_dist", "nested"]
    plain = ["optimum", "goal", "fell", "length", "train_s"]
    table = aggregate_runs(runs_df, ["algo", "risk"], metrics, plain)
    renamed = runs_df.drop(columns=["mean", CV, "min"]).rename(
        columns={"mean_50": "mean", f"{CV}_50": CV, "min_50": "min"})
    table_50 = aggregate_runs(renamed, ["algo", "risk"], ["mean", CV, "min"])
    title = (f"RA-UCB navigation (Fig. 2): {cfg.n_eval} evaluation episodes per policy, "
             f"{len(seed_list)} seed(s), T = {cfg.n_episodes}, m = {cfg.n_samples}")
    save_outputs(out, results, table, title=title, echo=print)
    write_parquet(out / "runs.parquet", runs_df)
    atomic_write_bytes(out / "table_50.csv", table_50.to_csv(index=False).encode())
    atomic_write_bytes(out / "table_50.md", (
        f"# The paper's {cfg.paper_eval} evaluation episodes per policy\n\n```\n"
        f"{format_table(table_50)}\n```\n").encode())
    claims = check_claims(table, cfg.risks)
    atomic_write_bytes(out / "claims.md", ("# Fig. 2 claim checks\n\n" + "\n".join(
        f"    {c}" for c in claims) + "\n").encode())
    if claims:
        print("\n".join(claims))
    write_json(out / "config.json", {**dataclasses.asdict(cfg), "quick": quick})
    _figures(out, env, cfg, seed_list, evals, runs_df)
    return table


def _figures(out: Path, env: Any, cfg: NavigationConfig, seeds: list[int], evals: dict,
             runs_df: Any) -> None:
    from riskrl.experiments.plotting import plot_return_histograms

    s0 = seeds[0]

    def pooled(algo: str, risk: str) -> np.ndarray:
        return np.concatenate([evals[(algo, risk, s)]["return"] for s in seeds])

    main = {f"RA-UCB {risk_label(r)}": pooled("ra-ucb", r) for r in cfg.risks}
    plot_return_histograms(main, out / "fig2_histograms.png",
                           title=f"RA-UCB, navigation: return over {cfg.n_eval} episodes x "
                                 f"{len(seeds)} seed(s)")
    paper = {f"RA-UCB {risk_label(r)}": evals[("ra-ucb", r, s0)]["return"][: cfg.paper_eval]
             for r in cfg.risks}
    plot_return_histograms(paper, out / "fig2_histograms_50.png", bins=20,
                           title=f"RA-UCB, navigation: the paper's {cfg.paper_eval} episodes "
                                 f"(seed {s0})")
    plan = {f"optimal {risk_label(r)}": evals[("grid-optimal", r, s0)]["return"]
            for r in cfg.risks}
    plot_return_histograms(plan, out / "planner_histograms.png",
                           title="Nested-optimal policies (fine-grid planner), navigation")
    cd = runs_df.set_index(["algo", "risk", "seed"])["cliff_dist"]
    panels = [(f"RA-UCB {risk_label(r)} (seed {s0})", evals[("ra-ucb", r, s0)]["paths"],
               float(cd[("ra-ucb", r, s0)])) for r in cfg.risks]
    if cfg.kovi:
        panels.append((f"KOVI (seed {s0})", evals[("kovi", KOVI_RISK, s0)]["paths"],
                       float(cd[("kovi", KOVI_RISK, s0)])))
    plot_routes(env, panels, out / "routes.png", cfg.n_route_paths)
    families: dict[str, dict[str, np.ndarray]] = {}
    for r in (*cfg.risks, *cfg.extra_risks):
        families.setdefault(risk_label(r).split()[0], {})[risk_label(r)] = pooled("ra-ucb", r)
    beyond = [(f"RA-UCB with {name} measures", d) for name, d in families.items()]
    if cfg.kovi:
        ref = cfg.risks[0]
        beyond.append(("KOVI (risk-neutral) beside RA-UCB",
                       {"KOVI": pooled("kovi", KOVI_RISK),
                        f"RA-UCB {risk_label(ref)}": pooled("ra-ucb", ref)}))
    if len(beyond) > 1:
        _hist_panels(beyond, out / "beyond_histograms.png")
