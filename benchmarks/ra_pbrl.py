"""Benchmark: one RA-PbRL run of K = 1000 episodes at S = 4, A = 3, H = 6, each objective.

Target (issue 5): <= 10 s per run, so that the 50-seed sweep of Figs. 1-2 finishes in hours
on 2 cores. Prints the wall time and its parts (the agent's ``timings_``): planning (the
optimistic oracles over the history tree), confidence (estimates and radii), pair (elimination,
joint gaps, refinement), regret (exact evaluation of the executed policies with the true model)
and interaction (sampling both trajectories and the teacher), plus the one-off exact optimum
(V*, computed inside ``learn``) and the exact planners alone.

First, the reference comparison: on the largest model brute force can enumerate (S = A = 2,
H = 4: all 2^15 = 32,768 deterministic history-dependent policies, every path's probability
exact), the exact static and nested planners against the brute-force maximum over every
policy, same input, same process: equal values, and ``speedup_vs_bruteforce_<objective>: <x>``
(best of 3 timings each).

Usage::

    python benchmarks/ra_pbrl.py [--episodes 1000] [--seed 0] [--embedding counts|indicator]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from riskrl.agents import RAPbRL
from riskrl.envs.tabular import random_mdp
from riskrl.planning.trajectory import (
    build_history_tree,
    nested_trajectory_plan,
    static_trajectory_plan,
)
from riskrl.preferences import (
    BradleyTerryTeacher,
    visit_count_embedding,
    visited_indicator_embedding,
)


def _best_of(fn, n: int = 3) -> tuple[float, object]:
    times, out = [], None
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def _versus_brute_force(seed: int, alpha: float) -> None:
    """The exact trajectory planners against brute force over every history policy."""
    from riskrl.planning._traj_brute import PathPolicies

    S, A, H = 2, 2, 4
    model = random_mdp(S, A, H, rng=seed)
    emb = visit_count_embedding(model)
    w = np.random.default_rng(seed + 1).uniform(size=emb.dim)
    brute = PathPolicies(S, A, H, emb)
    planners = {"static": static_trajectory_plan, "nested": nested_trajectory_plan}
    for objective, planner in planners.items():
        t_brute, values = _best_of(lambda o=objective: brute.values(model.P, w[None], o, alpha))
        t_exact, plan = _best_of(lambda p=planner: p(model, w, emb, alpha))
        best = float(values[:, 0].max())
        print(f"{objective} CVaR_{alpha}, S = A = 2, H = 4 ({brute.n_policies} history "
              f"policies): exact planner {plan.value:.12f} in {t_exact * 1e3:.2f} ms, brute "
              f"force {best:.12f} in {t_brute * 1e3:.1f} ms (equal: "
              f"{abs(plan.value - best) <= 1e-12})")
        print(f"speedup_vs_bruteforce_{objective}: {t_brute / t_exact:.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--scale", type=float, default=0.1)
    parser.add_argument("--embedding", choices=["counts", "indicator"], default="counts")
    args = parser.parse_args()
    _versus_brute_force(args.seed, args.alpha)
    model = random_mdp(4, 3, 6, rng=args.seed, stationary=True)
    make = visit_count_embedding if args.embedding == "counts" else visited_indicator_embedding
    emb = make(model)
    w = np.random.default_rng(args.seed + 1).uniform(size=emb.dim)
    t0 = time.perf_counter()
    tree = build_history_tree(emb)
    print(f"history tree: {tree.size} nodes, {tree.n_nodes(tree.horizon)} leaves, "
          f"{time.perf_counter() - t0:.3f} s")
    for name, plan in (("nested", lambda: nested_trajectory_plan(model, w, emb, args.alpha)),
                       ("static", lambda: static_trajectory_plan(model, w, emb, args.alpha))):
        t0 = time.perf_counter()
        value = plan().value
        print(f"exact {name} CVaR_{args.alpha} planner: value {value:.4f}, "
              f"{time.perf_counter() - t0:.3f} s")
    for objective in ("static", "nested"):
        teacher = BradleyTerryTeacher(w, emb, rng=args.seed + 2)
        agent = RAPbRL(model, objective=objective, alpha=args.alpha, embedding=emb,
                       transition_scale=args.scale, reward_scale=args.scale, seed=args.seed)
        t0 = time.perf_counter()
        history = agent.learn(args.episodes, teacher)
        total = time.perf_counter() - t0
        parts = ", ".join(f"{k} {v:.2f} s" for k, v in agent.timings_.items())
        print(f"RA-PbRL {objective}: K = {args.episodes} in {total:.2f} s "
              f"({int(history.extra['replanned'].sum())} plans; {parts}; the rest is the exact "
              f"V* and the final best guess); cumulative regret "
              f"{history.cumulative_regret[-1]:.1f}, last-100 mean "
              f"{history.regret[-100:].mean():.3f}")


if __name__ == "__main__":
    main()
