"""``riskrl demo``: RA-UCB on the continuous cliff walk for two alphas, in about a minute.

:func:`run_demo` trains RA-UCB (Lam et al., ICLR 2023) with CVaR_0.9 (risk-tolerant) and
CVaR_0.1 (risk-averse) on ``riskrl/RobotNavigation-v0``, evaluates each greedy policy on
1000 simulated episodes from the start, prints one row per alpha (mean, CVaR_0.1 and min of
the return, goal and fall rates, the distance the route keeps from the cliff) and saves a
picture of the learned routes. It then prints the risk measures of a built-in return sample
beside their closed forms. Settings are the navigation reproduction's
(:mod:`riskrl.experiments.reproductions.ra_ucb_navigation`) with a shorter run.

References
----------
Lam, Verma, Low, Jaillet. Risk-Aware Reinforcement Learning with Coherent Risk Measures and
Non-Linear Function Approximation. ICLR 2023, §5.1 and Fig. 2.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from numbers import Integral, Real
from pathlib import Path
from typing import Any

import numpy as np

from riskrl._validation import Interval, validate_parameter
from riskrl.errors import InvalidParameterError

__all__ = ["run_demo", "DEMO_EPISODES", "ROUTES_FILE"]

#: Training episodes per alpha (the navigation reproduction's T; 15-25 s each on a free core).
DEMO_EPISODES = 600
#: File name of the route picture.
ROUTES_FILE = "riskrl_demo_routes.png"


def _risk_table(echo: Callable[[str], None]) -> None:
    """Risk measures of a N(1, 2^2) sample of 10,000 returns beside the normal closed forms."""
    from scipy import stats

    from riskrl.risk import CVaR, EVaR, Expectation, VaR, WangTransform

    mu, sigma, n = 1.0, 2.0, 10_000
    sample = np.random.default_rng(0).normal(mu, sigma, size=n)
    z = stats.norm.ppf(0.1)
    rows = [
        ("mean", Expectation(), mu),
        ("CVaR 0.1", CVaR(0.1), mu - sigma * stats.norm.pdf(z) / 0.1),
        ("EVaR 0.1", EVaR(0.1), mu - sigma * np.sqrt(-2.0 * np.log(0.1))),
        ("Wang 0.75", WangTransform(0.75), mu - 0.75 * sigma),
        ("VaR 0.1 (not coherent)", VaR(0.1), mu + sigma * z),
    ]
    echo(f"\nRisk measures of a built-in sample of {n:,} returns ~ N({mu:g}, {sigma:g}^2) "
         "(reward convention: lower = more risk-averse)")
    echo(f"{'measure':<24}{'sample':>10}{'closed form':>14}")
    for name, rho, exact in rows:
        echo(f"{name:<24}{float(rho(sample)):>10.4f}{exact:>14.4f}")


def run_demo(echo: Callable[[str], None] = print, out_dir: str | os.PathLike | None = None,
             n_episodes: int = DEMO_EPISODES, alphas: Sequence[float] = (0.9, 0.1),
             n_eval: int = 1000, seed: int = 0) -> dict[str, Any]:
    """Train RA-UCB for two alphas on the cliff walk, print their table, save the routes.

    Parameters
    ----------
    echo : callable, default=print
        Where each line goes (the CLI passes ``typer.echo``).
    out_dir : path-like or None, default=None
        Folder of the route picture ``riskrl_demo_routes.png`` (None: the current folder).
    n_episodes : int >= 1, default=600
        RA-UCB training episodes per alpha.
    alphas : sequence of float in (0, 1], default=(0.9, 0.1)
        The CVaR levels compared.
    n_eval : int >= 1, default=1000
        Evaluation episodes per learned policy.
    seed : int >= 0, default=0
        Training seed (the evaluation episodes derive from it); same seed, same output.

    Returns
    -------
    dict
        ``table`` (pandas.DataFrame, one row per alpha) and ``routes`` (pathlib.Path).
    """
    import pandas as pd

    from riskrl.experiments.reproductions import ra_ucb_navigation as nav
    from riskrl.experiments.reproductions._ra_ucb_common import tail_stats

    validate_parameter("n_episodes", n_episodes, [Interval(Integral, 1, None)], "run_demo")
    validate_parameter("n_eval", n_eval, [Interval(Integral, 1, None)], "run_demo")
    validate_parameter("seed", seed, [Interval(Integral, 0, None)], "run_demo")
    for a in alphas:
        validate_parameter("alphas", a, [Interval(Real, 0, 1, closed="right")], "run_demo")
    folder = Path(out_dir) if out_dir is not None else Path.cwd()
    if folder.exists() and not folder.is_dir():  # found now, not after a minute of training
        raise InvalidParameterError(
            f"The 'out_dir' parameter of run_demo must be a folder. Got {str(folder)!r}, which "
            "is an existing file."
        )
    cfg = dataclasses.replace(nav.FULL, n_episodes=int(n_episodes), n_eval=int(n_eval))
    env = nav._make_env(cfg)
    echo(f"RA-UCB on riskrl/RobotNavigation-v0: {n_episodes} training episodes per alpha "
         f"(m = {cfg.n_samples}, beta = {cfg.beta:g}, RBF length scale {cfg.length_scale:g}, "
         f"Nystrom rank {cfg.n_landmarks}), then {n_eval} evaluation episodes from the start.")
    rows, panels = [], []
    for a in alphas:
        agent, train_s = nav.train_navigation_agent("ra-ucb", f"cvar:{a:g}", seed, cfg)
        ev = nav.evaluate_navigation(env, nav.greedy_policy(agent), cfg.n_eval, seed)
        cd = ev["cliff_dist"]
        dist = float(np.nanmean(cd)) if np.isfinite(cd).any() else float("nan")
        rows.append({"alpha": float(a), **tail_stats(ev["return"]),
                     "goal": float(ev["reached_goal"].mean()), "fell": float(ev["fell"].mean()),
                     "cliff_dist": dist, "train_s": train_s})
        panels.append((f"RA-UCB CVaR {a:g}", ev["paths"], dist))
        echo(f"  trained alpha = {a:g} in {train_s:.1f} s")
    table = pd.DataFrame(rows)
    echo("")
    echo(f"{'alpha':>6}{'mean':>9}{'CVaR_0.1':>10}{'min':>9}{'goal':>7}{'fell':>7}"
         f"{'cliff dist':>12}")
    for r in rows:
        echo(f"{r['alpha']:>6g}{r['mean']:>9.2f}{r['cvar_0.1']:>10.2f}{r['min']:>9.2f}"
             f"{r['goal']:>7.0%}{r['fell']:>7.0%}{r['cliff_dist']:>12.2f}")
    echo("(return over the evaluation episodes; cliff dist = mean, over the episodes that pass "
         "x in [2, 10], of the smallest distance to the cliff there)")
    routes = nav.plot_routes(env, panels, folder / ROUTES_FILE, n_paths=25)
    echo(f"Route picture saved to {routes.resolve()}")
    _risk_table(echo)
    return {"table": table, "routes": routes}
