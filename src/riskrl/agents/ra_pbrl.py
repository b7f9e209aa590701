"""RA-PbRL: risk-aware preference-based RL for nested and static CVaR (tabular).

Each episode k runs two history-dependent policies, observes both trajectories and one
preference o ~ Bernoulli(sigma(r(xi^1) - r(xi^2))), r(xi) = <w*, phi(xi)>. With the
confidence sets of :mod:`riskrl.agents._pbrl_common` (L1 balls B^P around the empirical
kernels, the ellipsoid B^r around the least-squares w_hat), Algorithm 1 keeps the policies that
can still be optimal, Pi_k = {pi : exists (P, w) in B^P x B^r with pi optimal}, and runs

    (pi^1, pi^2) = argmax_{pi, pi' in Pi_k} max_{(P, w) in B^P x B^r} V^pi_{P,w} - V^pi'_{P,w}.

Neither maximisation has a closed form. riskrl's method (each choice documented here):

1. *Candidates.* The first is optimistic in both sets: leaf rewards <w_hat, phi> + beta
   ||phi||_{V^-1} (each trajectory's largest reward over the ellipsoid). The second seeks the
   largest optimistic gap to it: leaf rewards <w_hat, phi> + beta ||phi - g^1||_{V^-1}, g^1
   the first policy's envelope-weighted features (the largest reward relative to it). With
   ``n_directions`` > 0, more oracles run at probe weights w_hat +- beta V^-1 d /
   ||d||_{V^-1} (d = g^1 - g^2 of the last pair, its gap direction) and w_hat +- beta
   sqrt(lambda_j) u_j along the most uncertain axes of V^-1. Every oracle is the exact optimum
   over history policies and over the per-node L1 extremes (the extreme that moves mass to
   the best next state is first-order dominant, hence optimal for every monotone risk
   measure: the nested oracle is exact over the history-rectangular relaxation of B^P); for
   the static objective the CVaR of the reward is optimised under the optimistic per-node
   kernel of the nested mean pass, alternating the budget b and the policy (warm-started,
   :func:`riskrl.planning._traj_engine.alternating_budget`). ``n_oracle_points`` more oracles
   run at points of the probe grid (step 3), exact at concrete points, batched per model (one
   backward pass for all weights; static: one shortfall pass over every attainable budget of
   every weight). Each candidate is optimal at a point of (a relaxation of) the sets: it "can
   still be optimal".
2. *Elimination.* A candidate is dropped if UCB(pi) < max LCB(pi') with UCB/LCB = V^{pi,+/-} at
   w_hat over the relaxed balls (static: one-pass budget bounds) +- beta s(pi), s(pi) = max over
   the policy's leaves of ||phi||_{V^-1} (risk measures are 1-Lipschitz in the sup norm). No
   policy that is optimal for some (P, w) in the sets fails this test
   (:meth:`RAPbRL.in_kept_set` applies it to any policy, e.g. the true optimum).
3. *Pair.* The joint gap max_z V^pi_z - V^pi'_z of two kept candidates is maximised over
   concrete points z: the probe grid, models (P_hat, the reach-averaged per-node extremes of
   the first oracle, S "drift" kernels, ``n_random`` random boundary kernels) times weights
   (the probe weights, w_hat +- every axis, 2 ``n_random`` random boundary weights), and
   pair-specific points. A *screen* runs the first refinement round for every pair at once:
   the kernel step M_ij (the optimistic extremes of pi where it visits more, the pessimistic
   ones of pi' elsewhere) and weight steps w_ij (the exact maximiser over the ellipsoid of the
   gap linearised at (P_hat, w_hat) and at (M_ij, w_hat)). Then, best first, the two best
   pairs not yet refined are *refined* from their screen point (alternating kernel steps,
   on small trees a search over kernel rows (each (h, s, a) row set to P_hat's or to a drift
   kernel's), and weight steps) and their points join the grid, where every pair is
   evaluated; this stops when the best pair has been refined or after ``n_refine``
   refinements. ``n_search`` rounds re-run the oracles (at the whole grid, now with the
   refined points, when ``n_oracle_points`` covers it, else at the chosen pair's point): the
   policies optimal there join the candidates and the pair is chosen again (pairs refined
   before are not refined twice).

   *Search amount.* ``"auto"`` (the default of ``n_oracle_points``, ``n_random``,
   ``n_refine`` and ``n_search``) scales with the history tree, r = SEARCH_NODES // tree size
   (SEARCH_NODES = 20000): min(grid, r) oracles at random grid points, min(4, 2 + r) random
   kernels, 2 + r refinements, min(8, r) row-search moves per refinement, and one search
   round when the oracles cover the grid. Tiny models get a near-exhaustive search (S = A =
   2, H = 3: 70 nodes, r = 285: an oracle at every grid point, 4 random kernels, refinement
   until the chosen pair is refined, one search round); at S = 4, A = 3, H = 6 (74256 nodes,
   r = 0) it is 0 extra oracles, 2 random kernels, 2 refinements without row search and no
   search round.
4. *Lazy re-planning.* Plans are recomputed when the number of episodes has grown by the
   factor ``replan_ratio`` since the last plan (the doubling trick): about log K / log ratio
   plans in K episodes.

:func:`brute_force_pair` is the brute-force version for tiny models (every deterministic
history-dependent policy, a dense finite sample of B^P x B^r); the tests check that the pair
above reaches at least 95% of its gap.

References
----------
Zhao, Aguilar Escamilla, Lu, Wang. RA-PbRL: Provably Efficient Risk-Aware Preference-Based
Reinforcement Learning. NeurIPS 2024, arXiv:2410.23569, Algorithm 1, Eqs. 4 and 6.
Jaksch, Ortner, Auer. Near-optimal regret bounds for reinforcement learning. JMLR 2010 (the
L1-ball extreme point, Fig. 2). Abbasi-Yadkori, Pal, Szepesvari. Improved algorithms for
linear stochastic bandits. NeurIPS 2011 (the ellipsoid, lazy updates).
"""

from __future__ import annotations

import itertools
import time
from numbers import Integral, Real
from typing import Any, ClassVar

import numpy as np

from riskrl._validation import Interval, StrOptions
from riskrl.agents._pbrl_common import PbRLBase
from riskrl.planning._traj_engine import (
    alternating_budget,
    average_kernel,
    dag_kernel_average,
    eval_nested,
    eval_nested_models,
    leaf_distribution,
    leaf_distribution_models,
    nested_leaf_weights_models,
    node_reach,
    solve_nested,
    solve_shortfall,
)
from riskrl.planning._traj_sets import (
    ball_samples,
    drift_models,
    ellipsoid_axes,
    ellipsoid_samples,
)
from riskrl.planning._traj_tree import cvar_of_atoms
from riskrl.planning.trajectory import HistoryPolicy, _static_plan, relaxed_policy_bound

__all__ = ["RAPbRL", "brute_force_pair"]

EXACT_STATIC_NODES = 4096
"""History trees with at most this many nodes get the exact static oracle (branch and bound
over the budget); larger ones the alternating local search."""

VALUE_CHUNK = 2_000_000
"""Elements of the largest array when a policy is evaluated at many models at once."""

MAX_SWEEPS = 8
"""Most moves of the kernel-row search of a refinement (small trees only)."""

SEARCH_NODES = 20_000
"""Budget of the ``"auto"`` search in history-tree nodes, r = SEARCH_NODES // tree size:
``n_oracle_points`` min(grid, r), ``n_random`` min(4, 2 + r), ``n_refine`` 2 + r,
min(MAX_SWEEPS, r) row-search moves per refinement, and ``n_search`` 1 if the oracles cover
the grid, else 0 (module docstring, step 3)."""


def _static_leaf_plan(tree: Any, P: np.ndarray, mu: np.ndarray, rewards: np.ndarray,
                      alpha: float, radius: np.ndarray | None, sense: int) -> HistoryPolicy:
    """Exact static plan for arbitrary leaf rewards (the rewards given per leaf)."""
    from riskrl.planning._traj_engine import maximize_budget

    cands = np.unique(rewards)

    def F(b: np.ndarray) -> np.ndarray:
        return b - solve_shortfall(tree, P, mu, rewards, b, radius, sense) / alpha

    _, b, _ = maximize_budget(F, cands, alpha)
    _, acts = solve_shortfall(tree, P, mu, rewards, np.array([b]), radius, sense,
                              return_actions=True)
    return HistoryPolicy(tree, [a[0] for a in acts])


class RAPbRL(PbRLBase):
    """RA-PbRL (Zhao et al., NeurIPS 2024) on a tabular model.

    Parameters
    ----------
    model : riskrl.envs.tabular.TabularModel
        The environment: trajectories are drawn from it; its P and the teacher's w* are read
        only to compute the exact regret.
    objective : {"static", "nested"}, default="static"
        Static CVaR of the trajectory reward (Eq. 6) or nested CVaR over the history tree
        (Eq. 4). Regret is measured under this objective.
    alpha : float in (0, 1], default=0.1
        CVaR level (1 is the mean).
    embedding : riskrl.preferences embedding or None, default=None
        phi; None is ``visit_count_embedding(model)`` (dimension S·A).
    delta : float in (0, 1), default=0.1
        Confidence level of both sets.
    link : {"logistic", "probit", "linear"}, default="logistic"
        The preference link the agent assumes (the teacher's).
    temperature : float > 0, default=1.0
        The teacher's temperature the agent assumes.
    reg : float > 0, default=1.0
        Ridge regularisation lambda of the reward least squares.
    transition_scale, reward_scale : float >= 0, default=1.0
        Multipliers of the paper's radii (1 = theory; smaller values explore less).
    weight_bound : float > 0 or None, default=None
        rho_w, a bound on ||w*|| in beta_r; None is sqrt(dim).
    n_directions : int >= 0, default=0
        Extra oracle probes: if > 0, w_hat +- beta V^-1 d / ||d||_{V^-1} along the last pair's
        gap direction d and w_hat +- each of the ``n_directions`` most uncertain axes of the
        reward ellipsoid.
    n_random : int >= 0 or "auto", default="auto"
        Random boundary kernels (and twice as many weights) among the probe points; "auto"
        is min(4, 2 + r), r = SEARCH_NODES // history-tree size (4 on trees of at most
        10000 nodes, 2 beyond 20000).
    n_oracle_points : int >= -1 or "auto", default="auto"
        Extra oracles at random points of the probe grid; -1 runs one at every point;
        "auto" runs min(grid size, r) (every point at S = A = 2, H = 3; none at S = 4,
        A = 3, H = 6).
    n_refine : int >= 0 or "auto", default="auto"
        Most pair refinements per choice (best first, see the module docstring); "auto" is
        2 + r, which on small trees refines until the chosen pair has been refined.
    n_search : int >= 0 or "auto", default="auto"
        Rounds of re-running the oracles (at the whole grid, grown by the refined points, if
        ``n_oracle_points`` covers it, else at the chosen pair's point) and choosing again;
        "auto" is 1 when the oracles cover the grid (small trees), else 0.
    replan_ratio : float > 1, default=1.25
        Lazy re-planning factor.
    stationary : "auto" or bool, default="auto"
        Estimate one kernel for all steps; "auto" follows ``model.is_stationary``.
    seed : int >= 0 or None, default=0
        Seed of the agent's own generator (trajectories, random probe points).

    Attributes
    ----------
    history_ : History
        What ``learn`` returned.
    pool_ : list of HistoryPolicy
        The kept candidates of the last plan; ``pair_`` the executed pair.
    w_hat_ : ndarray (dim,)
    timings_ : dict
        Seconds per part: planning (oracles), confidence (estimates), pair (elimination and
        gaps), regret (exact evaluation), interaction (sampling and the teacher).

    References
    ----------
    Zhao, Aguilar Escamilla, Lu, Wang. NeurIPS 2024, arXiv:2410.23569, Algorithm 1.
    """

    _parameter_constraints: ClassVar[dict[str, list]] = {
        **PbRLBase._parameter_constraints,
        "n_directions": [Interval(Integral, 0, None)],
        "n_random": [Interval(Integral, 0, None), StrOptions({"auto"})],
        "n_oracle_points": [Interval(Integral, -1, None), StrOptions({"auto"})],
        "n_refine": [Interval(Integral, 0, None), StrOptions({"auto"})],
        "n_search": [Interval(Integral, 0, None), StrOptions({"auto"})],
        "replan_ratio": [Interval(Real, 1, None, closed="neither")],
    }

    def __init__(self, model: Any, objective: str = "static", alpha: float = 0.1,
                 embedding: Any = None, delta: float = 0.1, link: str = "logistic",
                 temperature: float = 1.0, reg: float = 1.0, transition_scale: float = 1.0,
                 reward_scale: float = 1.0, weight_bound: float | None = None,
                 n_directions: int = 0, n_random: int | str = "auto",
                 n_oracle_points: int | str = "auto",
                 n_refine: int | str = "auto", n_search: int | str = "auto",
                 replan_ratio: float = 1.25,
                 stationary: Any = "auto", seed: int | None = 0):
        self.model = model
        self.objective = objective
        self.alpha = alpha
        self.embedding = embedding
        self.delta = delta
        self.link = link
        self.temperature = temperature
        self.reg = reg
        self.transition_scale = transition_scale
        self.reward_scale = reward_scale
        self.weight_bound = weight_bound
        self.n_directions = n_directions
        self.n_random = n_random
        self.n_oracle_points = n_oracle_points
        self.n_refine = n_refine
        self.n_search = n_search
        self.replan_ratio = replan_ratio
        self.stationary = stationary
        self.seed = seed

    # --- what the planner optimises (PbOP overrides) --------------------------------------
    def _plan_objective(self) -> tuple[str, float]:
        return self.objective, float(self.alpha)

    def _nested_planning(self) -> bool:
        objective, alpha = self._plan_objective()
        return objective == "nested" or alpha >= 1.0

    # --- loop hooks -----------------------------------------------------------------------
    def _setup(self, n_episodes: int, teacher: Any) -> None:
        super()._setup(n_episodes, teacher)
        self.pool_: list[HistoryPolicy] = []
        self._last_replan = 0
        self._direction: np.ndarray | None = None
        self._budgets: dict[int, float] = {}
        self._starts = np.nonzero(self.model_.initial_distribution > 0)[0]

    def _replan_needed(self, k: int) -> bool:
        return k - self._last_replan >= max(1.0, (self.replan_ratio - 1.0) * self._last_replan)

    def _n_kept(self) -> int:
        return len(self.pool_)

    def _pair(self, k: int) -> tuple[HistoryPolicy, HistoryPolicy]:
        return self.pair_

    def replan(self) -> tuple[HistoryPolicy, HistoryPolicy]:
        """Plan again at the current data and parameters; return the new pair.

        For inspection: ``agent.set_params(n_oracle_points=64).replan()`` searches wider.
        """
        self._validate_params()
        self._replan(self._last_replan)
        return self.pair_

    def _replan(self, k: int) -> None:
        self._last_replan = k
        t0 = time.perf_counter()
        conf = {"P": np.array(self.trans_.p_hat()), "radius": np.array(self.trans_.radius()),
                "w": self.reward_.fit().copy(), "Vi": self.reward_.v_inv(),
                "beta": self.reward_.beta, "mu": self.model_.initial_distribution}
        self.conf_ = conf
        self.timings_["confidence"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        feats = self.tree_.leaf_features
        fresh = [self._oracle(conf, self._bonus_values(conf, feats, None), 0)]
        g1 = self._envelope_features(conf, fresh[0], conf["P"], conf["w"])
        fresh.append(self._oracle(conf, self._bonus_values(conf, feats, g1), 1))
        probes = self._probe_weights(conf)
        fresh += [self._oracle(conf, feats @ w, 2 + slot) for slot, w in enumerate(probes)]
        self._probe_points(conf, probes)
        n_m, n_w = len(conf["models"]), len(conf["W"])
        n_points = self._search_amount(self.n_oracle_points, 0, n_m * n_w)
        every = n_points < 0 or n_points >= n_m * n_w
        points = np.arange(n_m * n_w) if every else np.sort(
            self.rng_.choice(n_m * n_w, size=n_points, replace=False))
        fresh += self._grid_oracles(conf, points // n_w, points % n_w)
        self.timings_["planning"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        self._set_pool(conf, _unique(fresh, self._starts))
        i, j, point = self._choose_pair(conf)
        n_search = int(every) if self.n_search == "auto" else int(self.n_search)
        for _ in range(n_search):
            if point is None:
                break
            t1 = time.perf_counter()
            if every:  # the grid has grown (refined points): the oracle at every new point
                m, k = np.divmod(np.arange(len(conf["models"]) * len(conf["W"])),
                                 len(conf["W"]))
                new = (m >= n_m) | (k >= n_w)
                n_m, n_w = len(conf["models"]), len(conf["W"])
                extra = self._grid_oracles(conf, m[new], k[new])
            else:
                extra = [self._oracle(conf, feats @ point[1], 2 + len(probes)),
                         *self._concrete_oracles(conf, point[0], point[1][None])]
            self.timings_["planning"] += time.perf_counter() - t1
            known = {p.key(self._starts) for p in self.pool_}
            extra = [p for p in _unique(extra, self._starts) if p.key(self._starts) not in known]
            if not extra:
                break
            self._set_pool(conf, self.pool_ + extra)
            i, j, point = self._choose_pair(conf)
        self.pair_ = (self.pool_[i], self.pool_[j])
        self._direction = self._stats[i]["g"] - self._stats[j]["g"] if i != j else None
        self.timings_["pair"] += time.perf_counter() - t0

    # --- probes and oracles ---------------------------------------------------------------
    @staticmethod
    def _bonus_values(conf: dict[str, Any], feats: np.ndarray,
                      center: np.ndarray | None) -> np.ndarray:
        """Optimistic leaf rewards <w_hat, phi> + beta ||phi - center||_{V^-1}.

        With ``center=None`` (0) each is the largest reward of that trajectory over the
        ellipsoid; with the first policy's envelope features as ``center``, the largest
        reward relative to that policy: the second oracle seeks the largest optimistic gap.
        """
        d = feats if center is None else feats - center[None, :]
        norms = np.sqrt(np.maximum(np.einsum("nd,de,ne->n", d, conf["Vi"], d), 0.0))
        return feats @ conf["w"] + conf["beta"] * norms

    def _probe_weights(self, conf: dict[str, Any]) -> list[np.ndarray]:
        """Probe weights: +- the last pair's gap direction and the top uncertainty axes."""
        w, Vi, beta = conf["w"], conf["Vi"], conf["beta"]
        d = self._direction
        probes = []
        if self.n_directions and d is not None and float(d @ Vi @ d) > 1e-18:
            step = beta * (Vi @ d) / np.sqrt(d @ Vi @ d)
            probes += [w + step, w - step]
        for step in ellipsoid_axes(Vi, beta)[: self.n_directions]:
            probes += [w + step, w - step]
        return probes

    def _probe_points(self, conf: dict[str, Any], probes: list) -> None:
        """Concrete models and weights of the joint gaps (see the module docstring)."""
        axes = ellipsoid_axes(conf["Vi"], conf["beta"])
        n_random = self._search_amount(self.n_random, 2, 4)
        probes = np.array(probes).reshape(-1, conf["w"].shape[0])
        conf["W"] = np.vstack([conf["w"][None], probes, conf["w"] + axes, conf["w"] - axes,
                               ellipsoid_samples(conf["w"], conf["Vi"], conf["beta"],
                                                 2 * n_random, self.rng_)])
        conf["models"] = [conf["P"], *conf.pop("first_models"),
                          *drift_models(conf["P"], conf["radius"]),
                          *ball_samples(conf["P"], conf["radius"], n_random, self.rng_,
                                        self.trans_.stationary)]

    def _oracle(self, conf: dict[str, Any], leaf_values: np.ndarray,
                slot: int) -> HistoryPolicy:
        """The optimistic optimal policy for the given leaf rewards over the relaxed balls."""
        objective, alpha = self._plan_objective()
        tree, P, mu, rad = self.tree_, conf["P"], conf["mu"], conf["radius"]
        rewards = np.asarray(leaf_values, dtype=np.float64)[None]
        risk = alpha if self._nested_planning() else 1.0
        _, acts, kernels = solve_nested(tree, P, mu, rewards, risk, rad, +1, return_kernels=True)
        acts = [a[0] for a in acts]
        if not self._nested_planning() and tree.size <= EXACT_STATIC_NODES:
            acts = list(_static_leaf_plan(tree, P, mu, rewards[0], alpha, rad, +1).actions)
        elif not self._nested_planning():
            _, acts, b = alternating_budget(tree, mu, rewards[0], alpha, kernels, acts,
                                            max_iter=2, start_budget=self._budgets.get(slot))
            self._budgets[slot] = b
        if "first_models" not in conf and "models" not in conf:
            st = self.trans_.stationary
            pi = HistoryPolicy(tree, acts)
            k_lo, _ = dag_kernel_average(pi.dag(self._starts), P, mu,
                                         pi.dag(self._starts).leaf_features @ conf["w"], risk,
                                         rad, -1, st)
            conf["first_models"] = [
                average_kernel(tree, kernels, node_reach(tree, kernels, mu, acts), P, st), k_lo]
        return HistoryPolicy(tree, acts)

    def _grid_oracles(self, conf: dict[str, Any], models: np.ndarray,
                      weights: np.ndarray) -> list[HistoryPolicy]:
        """Concrete oracles at the grid points (models[k], weights[k]) (indices), batched per
        model."""
        out = []
        for m in np.unique(models):
            out += self._concrete_oracles(conf, conf["models"][m], conf["W"][weights[models == m]])
        return out

    def _search_amount(self, value: int | str, base: int, cap: int) -> int:
        """A search parameter's value, ``"auto"`` resolved by the node budget SEARCH_NODES."""
        if value != "auto":
            return int(value)
        return min(cap, base + SEARCH_NODES // max(self.tree_.size, 1))

    def _concrete_oracles(self, conf: dict[str, Any], P_m: np.ndarray,
                          W: np.ndarray) -> list[HistoryPolicy]:
        """The optimal policy at one concrete model of the balls for each weight (rows of W).

        Nested: one backward pass for all weights. Static, trees of at most
        EXACT_STATIC_NODES nodes: exact, F(b) = b - G(b) / alpha at every attainable reward of
        each weight in one shortfall pass (the least maximising budget), then the shortfall
        policy at that budget; larger trees: the alternating local search per weight.
        """
        objective, alpha = self._plan_objective()
        tree, mu = self.tree_, conf["mu"]
        R = np.atleast_2d(W) @ tree.leaf_features.T                   # (n_w, n_H)
        n_w, n_H = R.shape
        if self._nested_planning():
            _, acts = solve_nested(tree, P_m, mu, R, alpha)
        elif tree.size <= EXACT_STATIC_NODES:
            b = R.ravel()
            G = solve_shortfall(tree, P_m, mu, np.repeat(R, n_H, axis=0), b)
            F = (b - G / alpha).reshape(n_w, n_H)
            top = F.max(axis=1, keepdims=True)
            near = F >= top - 1e-12 * np.maximum(1.0, np.abs(top))
            b_star = np.where(near, R, np.inf).min(axis=1)
            _, acts = solve_shortfall(tree, P_m, mu, R, b_star, return_actions=True)
        else:
            _, mean_acts = solve_nested(tree, P_m, mu, R, 1.0)
            kernels = [np.broadcast_to(P_m[h], (tree.n_nodes(h),) + P_m[h].shape)
                       for h in range(tree.horizon)]
            out = []
            for k in range(n_w):
                _, a_k, _ = alternating_budget(tree, mu, R[k], alpha, kernels,
                                               [a[k] for a in mean_acts], max_iter=2)
                out.append(HistoryPolicy(tree, a_k))
            return out
        return [HistoryPolicy(tree, [a[k] for a in acts]) for k in range(n_w)]

    # --- elimination and pairs ------------------------------------------------------------
    def _set_pool(self, conf: dict[str, Any], candidates: list[HistoryPolicy]) -> None:
        """Keep the candidates with UCB >= max LCB; give the kept ones their probe-grid values."""
        cache = conf.setdefault("bounds", {})
        stats = []
        for pi in candidates:
            key = pi.key(self._starts)
            if key not in cache:
                cache[key] = self._bounds(conf, pi)
            stats.append(cache[key])
        lcb = max(s["lcb"] for s in stats)
        self._lcb_max = float(lcb)
        keep = [i for i, s in enumerate(stats) if s["ucb"] >= lcb - 1e-9 * max(1.0, abs(lcb))]
        self.pool_ = [candidates[i] for i in keep]
        self._stats = [stats[i] for i in keep]
        shape = (len(conf["models"]), len(conf["W"]))
        for st in self._stats:
            if st.get("grid") is None or st["grid"].shape != shape:
                st["grid"] = self._values_at(conf, st["policy"], conf["models"],
                                             conf["W"]).reshape(shape)

    def _bounds(self, conf: dict[str, Any], pi: HistoryPolicy) -> dict[str, Any]:
        objective, alpha = self._plan_objective()
        dag = pi.dag(self._starts)
        feats = dag.leaf_features
        Vi, beta = conf["Vi"], conf["beta"]
        slack = float(np.sqrt(np.max(np.einsum("nd,de,ne->n", feats, Vi, feats), initial=0.0)))
        up = relaxed_policy_bound(self.tree_, conf["P"], conf["mu"], conf["w"], pi, objective,
                                  alpha, conf["radius"], +1)
        lo = relaxed_policy_bound(self.tree_, conf["P"], conf["mu"], conf["w"], pi, objective,
                                  alpha, conf["radius"], -1)
        return {"policy": pi, "ucb": up + beta * slack, "lcb": lo - beta * slack,
                "g": self._envelope_features(conf, pi, conf["P"], conf["w"])}

    def _values_at(self, conf: dict[str, Any], pi: HistoryPolicy, models: list,
                   W: np.ndarray, paired: bool = False) -> np.ndarray:
        """Values of pi at every (model, weight) of the grid: shape (n_models * n_w,); with
        ``paired``, at each (models[k], W[k]) only: shape (n_models,)."""
        objective, alpha = self._plan_objective()
        dag = pi.dag(self._starts)
        R = np.atleast_2d(W) @ dag.leaf_features.T                 # (n_w, n'_H)
        # Models in chunks: about VALUE_CHUNK elements in the widest level's arrays.
        n_r = 1 if paired else R.shape[0]
        width = (n_r + 1) * max(len(a) for a in dag.actions) * self.tree_.n_states ** 2
        step = max(1, VALUE_CHUNK // width)
        out = []
        for start in range(0, len(models), step):
            Ps = np.stack(models[start:start + step])
            Rs = R[start:start + len(Ps), None] if paired else R[None]  # (n_P or 1, n_r, n')
            if self._nested_planning():
                out.append(eval_nested_models(dag, Ps, conf["mu"], Rs, alpha).ravel())
            else:
                p = leaf_distribution_models(dag, Ps, conf["mu"])  # (n_P, n'_H)
                order = np.argsort(Rs, axis=-1, kind="stable")
                p_s = np.take_along_axis(np.broadcast_to(p[:, None], (len(Ps), n_r, p.shape[1])),
                                         np.broadcast_to(order, (len(Ps),) + order.shape[1:]),
                                         -1)
                out.append(cvar_of_atoms(np.take_along_axis(Rs, order, -1), p_s, alpha).ravel())
        return np.concatenate(out)

    def _envelope_features(self, conf: dict[str, Any], pi: HistoryPolicy, P: np.ndarray,
                           w: np.ndarray) -> np.ndarray:
        """g = sum over leaves of the envelope mass times phi: a supergradient of V(w) at w."""
        objective, alpha = self._plan_objective()
        dag = pi.dag(self._starts)
        feats = dag.leaf_features
        rewards = feats @ w
        if self._nested_planning():
            q = eval_nested(dag, P, conf["mu"], rewards[None], alpha, return_weights=True)[1][0]
        else:
            p = leaf_distribution(dag, P, conf["mu"])
            order = np.argsort(rewards, kind="stable")
            c = np.cumsum(p[order])
            take = np.clip(np.minimum(c, alpha) - (c - p[order]), 0.0, None)
            q = np.empty_like(p)
            q[order] = take / max(take.sum(), 1e-300)
        return q @ feats

    def _envelope_features_models(self, conf: dict[str, Any], pi: HistoryPolicy,
                                  models: list, w: np.ndarray) -> np.ndarray:
        """:meth:`_envelope_features` at several models at once: shape (n_models, dim)."""
        alpha = self._plan_objective()[1]
        dag = pi.dag(self._starts)
        feats = dag.leaf_features
        rewards = feats @ w
        Ps = np.stack(models)
        if self._nested_planning():
            q = nested_leaf_weights_models(dag, Ps, conf["mu"], rewards, alpha)
        else:
            p = leaf_distribution_models(dag, Ps, conf["mu"])[:, np.argsort(rewards,
                                                                             kind="stable")]
            c = np.cumsum(p, axis=1)
            take = np.clip(np.minimum(c, alpha) - (c - p), 0.0, None)
            q = np.empty_like(p)
            q[:, np.argsort(rewards, kind="stable")] = take / np.maximum(
                take.sum(1, keepdims=True), 1e-300)
        return q @ feats

    def _refine(self, conf: dict[str, Any], si: dict, sj: dict, start: tuple | None = None,
                n_iter: int = 3) -> tuple[float, np.ndarray, np.ndarray]:
        """Largest gap of (i, j) found by alternating kernel and weight steps from w_hat.

        Kernel step (at the current w): at each (h, s, a) the optimistic extreme for pi_i
        where pi_i visits it more than pi_j does, else the pessimistic extreme for pi_j (or the
        previous round's kernel if better); then, on small trees, the row search of
        :meth:`_row_search`. Weight step: w <- w_hat + beta V^-1 d / ||d||_{V^-1}, d = g_i -
        g_j at the current point (the exact maximiser over the ellipsoid of the gap
        linearised there). Stops after ``n_iter`` weight steps or a round without gain.
        ``start`` (model, w) is a point to start from if it is better (the pair's screen).

        Returns
        -------
        gap, model (H, S, A, S), w (dim,)
        """
        risk = self._plan_objective()[1] if self._nested_planning() else 1.0
        st = self.trans_.stationary
        pi, pj = si["policy"], sj["policy"]
        di, dj = pi.dag(self._starts), pj.dag(self._starts)
        sweeps = min(MAX_SWEEPS, SEARCH_NODES // max(self.tree_.size, 1))
        w, best = conf["w"], None
        for _ in range(n_iter + 1):
            k_up, r_up = dag_kernel_average(di, conf["P"], conf["mu"], di.leaf_features @ w,
                                            risk, conf["radius"], +1, st)
            k_lo, r_lo = dag_kernel_average(dj, conf["P"], conf["mu"], dj.leaf_features @ w,
                                            risk, conf["radius"], -1, st)
            models = [np.where((r_up >= r_lo)[..., None], k_up, k_lo)]
            if best is not None:
                models.append(best[1])
            gaps = self._values_at(conf, pi, models, w) - self._values_at(conf, pj, models, w)
            k = int(np.argmax(gaps))
            model, gap = models[k], float(gaps[k])
            if start is not None:
                g0 = float((self._values_at(conf, pi, [start[0]], start[1])
                            - self._values_at(conf, pj, [start[0]], start[1]))[0])
                if g0 > gap:
                    model, w, gap = start[0], start[1], g0
                start = None
            if sweeps:
                model, gap = self._row_search(conf, pi, pj, model, w, gap, sweeps)
            if best is not None and gap <= best[0] + 1e-12 * max(1.0, abs(best[0])):
                break
            best = (gap, model, w)
            d = (self._envelope_features(conf, pi, model, w)
                 - self._envelope_features(conf, pj, model, w))
            nd = float(np.sqrt(max(d @ conf["Vi"] @ d, 0.0)))
            if nd <= 1e-12:
                break
            w = conf["w"] + conf["beta"] * conf["Vi"] @ d / nd
        return best

    def _row_search(self, conf: dict[str, Any], pi: HistoryPolicy, pj: HistoryPolicy,
                    model: np.ndarray, w: np.ndarray, gap: float,
                    sweeps: int) -> tuple[np.ndarray, float]:
        """Best-improvement search over the kernel rows for the gap of (pi, pj) at w.

        A move sets one (h, s, a) row (one (s, a) row for all h with a stationary estimate)
        to P_hat's row or to that of one of the S drift kernels of :func:`drift_models`
        (every one in the ball); all moves are evaluated at once and the best is taken, up
        to ``sweeps`` times, while the gap grows.
        """
        if "rows" not in conf:
            conf["rows"] = [conf["P"], *drift_models(conf["P"], conf["radius"])]
        H, S, A, _ = model.shape
        # (rows to set, row to read): every step at once with a stationary estimate.
        steps = [(slice(None), 0)] if self.trans_.stationary else [(h, h) for h in range(H)]
        for _ in range(sweeps):
            cands = []
            for (h, h_src), s, a, src in itertools.product(steps, range(S), range(A),
                                                            conf["rows"]):
                if not np.array_equal(model[h_src, s, a], src[h_src, s, a]):
                    m = model.copy()
                    m[h, s, a] = src[h_src, s, a]
                    cands.append(m)
            if not cands:
                break
            gaps = self._values_at(conf, pi, cands, w) - self._values_at(conf, pj, cands, w)
            k = int(np.argmax(gaps))
            if gaps[k] <= gap + 1e-12 * max(1.0, abs(gap)):
                break
            model, gap = cands[k], float(gaps[k])
        return model, gap

    def _extend_grid(self, conf: dict[str, Any], models_new: list, W_new: np.ndarray) -> None:
        """Add models and weights to the probe grid: every candidate's values at the new
        models times all weights and at the old models times the new weights."""
        W_new = np.asarray(W_new).reshape(-1, conf["w"].shape[0])
        W_all = np.vstack([conf["W"], W_new])
        n_m = len(conf["models"])
        for st in self._stats:
            pi, parts = st["policy"], [st["grid"]]
            if len(W_new):
                col = self._values_at(conf, pi, conf["models"], W_new).reshape(n_m, -1)
                parts = [np.hstack([st["grid"], col])]
            if models_new:
                parts.append(self._values_at(conf, pi, models_new, W_all).reshape(
                    len(models_new), -1))
            st["grid"] = np.vstack(parts)
        conf["models"] = [*conf["models"], *models_new]
        conf["W"] = W_all

    def _pair_screen(self, conf: dict[str, Any]) -> np.ndarray:
        """(n, n) screening gaps of every ordered pair (i, j) of kept candidates: the first
        round of :meth:`_refine` for all pairs at once.

        Two weights per pair: w_ij = w_hat + beta V^-1 d / ||d||_{V^-1} with d = g_i - g_j
        at (P_hat, w_hat), and w'_ij, the same with d at (M_ij, w_hat), M_ij the kernel step
        at w_hat (pi_i's optimistic extremes where it visits more, pi_j's pessimistic ones
        elsewhere); each is the maximiser over the ellipsoid of the gap linearised there
        (the mirrored weights are those of (j, i)). The screen is the larger gap at
        (M_ij, w_ij) and (M_ij, w'_ij); ``self._screen_points`` keeps that point as the
        pair's start for :meth:`_refine`.
        """
        n = len(self._stats)
        risk = self._plan_objective()[1] if self._nested_planning() else 1.0
        Vi, beta, w = conf["Vi"], conf["beta"], conf["w"]

        def steps(D: np.ndarray) -> np.ndarray:  # (n, n, dim) directions -> weights
            nd = np.sqrt(np.maximum(np.einsum("ijd,de,ije->ij", D, Vi, D), 1e-300))
            return w + beta * (D @ Vi) / nd[..., None]

        G = np.array([st["g"] for st in self._stats])
        W1 = steps(G[:, None, :] - G[None, :, :])                    # W1[i, j] = w_ij
        for st in self._stats:
            if "k_up" not in st:
                dag = st["policy"].dag(self._starts)
                r = dag.leaf_features @ w
                st["k_up"], st["r_up"] = dag_kernel_average(
                    dag, conf["P"], conf["mu"], r, risk, conf["radius"], +1,
                    self.trans_.stationary)
                st["k_lo"], st["r_lo"] = dag_kernel_average(
                    dag, conf["P"], conf["mu"], r, risk, conf["radius"], -1,
                    self.trans_.stationary)
        M = [[np.where((si["r_up"] >= sj["r_lo"])[..., None], si["k_up"], sj["k_lo"])
              for sj in self._stats] for si in self._stats]               # M[i][j] = M_ij
        # pi_i's envelope features at M_ij (slot 0) and at M_ji (slot 1), at w_hat.
        E = np.empty((n, n, 2, w.shape[0]))
        for i, st in enumerate(self._stats):
            own = [*M[i], *[M[j][i] for j in range(n)]]
            E[i, :, 0], E[i, :, 1] = np.split(
                self._envelope_features_models(conf, st["policy"], own, w), 2)
        W2 = steps(E[:, :, 0] - E.transpose(1, 0, 2, 3)[:, :, 1])     # W2[i, j] = w'_ij
        U = np.empty((n, n, 4))  # pi_i at (M_ij, w_ij), (M_ij, w'_ij), (M_ji, w_ji), (M_ji, w'_ji)
        for i, st in enumerate(self._stats):
            mine, theirs = M[i], [M[j][i] for j in range(n)]
            U[i] = self._values_at(conf, st["policy"], [*mine, *mine, *theirs, *theirs],
                                   np.concatenate([W1[i], W2[i], W1[:, i], W2[:, i]]),
                                   paired=True).reshape(4, n).T
        # Gap of (i, j): pi_i's value minus pi_j's at the same point (pi_j's "ji" slots).
        at_1 = U[:, :, 0] - U[:, :, 2].T
        at_2 = U[:, :, 1] - U[:, :, 3].T
        screen = np.maximum(at_1, at_2)
        np.fill_diagonal(screen, -np.inf)
        self._screen_points = (M, np.where((at_2 > at_1)[..., None], W2, W1))
        return screen

    def _choose_pair(self, conf: dict[str, Any]):
        """argmax over kept pairs (i != j) of the joint gap, best first.

        The gap of (i, j) is the larger of its largest over the probe grid and its screen
        (:meth:`_pair_screen`). Rounds: the two best pairs not yet refined are refined from
        their screen points and the points found join the grid (so every pair is evaluated
        there); this stops when the best pair has been refined or after ``n_refine``
        refinements (an unrefined best pair's screen point then joins the grid, so that the
        pair's gap is attained at a probe point). Returns i, j and the grid point (model, w)
        where the gap of (i, j) is largest.
        """
        n = len(self.pool_)
        if n == 1:
            return 0, 0, None
        budget = self._search_amount(self.n_refine, 2, n * (n - 1))
        screen = self._pair_screen(conf)
        keys = [st["policy"].key(self._starts) for st in self._stats]
        refined = conf.setdefault("refined", set())  # pairs refined in this plan (by key)
        done = {(a, b) for a in range(n) for b in range(n) if (keys[a], keys[b]) in refined}
        while True:
            J = np.array([st["grid"].ravel() for st in self._stats])   # (n, n_m * n_w)
            gap = np.maximum((J[:, None, :] - J[None, :, :]).max(-1), screen)
            np.fill_diagonal(gap, -np.inf)
            order = [tuple(int(x) for x in np.unravel_index(int(f), gap.shape))
                     for f in np.argsort(-gap, axis=None, kind="stable")[: n * (n - 1)]]
            i, j = order[0]
            if (i, j) in done or budget <= 0:
                break
            todo = [p for p in order if p not in done][: min(2, budget)]
            points = []
            M, Wp = self._screen_points
            for a, b in todo:
                _, model, w = self._refine(conf, self._stats[a], self._stats[b],
                                           (M[a][b], Wp[a, b]))
                points.append((model, w))
                done.add((a, b))
                refined.add((keys[a], keys[b]))
            budget -= len(todo)
            self._extend_grid(conf, [m for m, _ in points], np.array([w for _, w in points]))
        if (i, j) not in done and screen[i, j] > (J[i] - J[j]).max():
            M, Wp = self._screen_points
            self._extend_grid(conf, [M[i][j]], Wp[i, j][None])
            J = np.array([st["grid"].ravel() for st in self._stats])
        z = int(np.argmax(J[i] - J[j]))
        n_w = len(conf["W"])
        return i, j, (conf["models"][z // n_w], conf["W"][z % n_w])

    # --- inspection -----------------------------------------------------------------------
    def pair_gap(self, pi1: HistoryPolicy, pi2: HistoryPolicy) -> float:
        """The joint gap max_z V^pi1_z - V^pi2_z over the last plan's probe points."""
        c = self.conf_
        return float((self._values_at(c, pi1, c["models"], c["W"])
                      - self._values_at(c, pi2, c["models"], c["W"])).max())

    def in_kept_set(self, policy: Any) -> bool:
        """Whether ``policy`` passes the last plan's elimination test UCB >= max LCB."""
        pi = getattr(policy, "policy", policy)
        ucb = self._bounds(self.conf_, pi)["ucb"]
        return bool(ucb >= self._lcb_max - 1e-9 * max(1.0, abs(self._lcb_max)))

    def probe_points(self) -> tuple[list[np.ndarray], np.ndarray]:
        """The last plan's probe models and weights, plus its pair-specific points."""
        c = self.conf_
        return list(c["models"]), np.array(c["W"])

    # --- best guess -----------------------------------------------------------------------
    def _best_policy(self) -> HistoryPolicy:
        """Exact optimum of the planning objective at (P_hat, w_hat), no optimism."""
        objective, alpha = self._plan_objective()
        P = np.array(self.trans_.p_hat())
        mu = self.model_.initial_distribution
        w = self.reward_.w_hat
        if self._nested_planning():
            rewards = self.tree_.leaf_features @ w
            _, acts = solve_nested(self.tree_, P, mu, rewards[None], alpha)
            return HistoryPolicy(self.tree_, [a[0] for a in acts])
        return _static_plan(self.tree_, P, mu, w, alpha).policy


def _unique(policies: list[HistoryPolicy], starts: np.ndarray) -> list[HistoryPolicy]:
    tables, first = set(), []  # identical full tables first (cheap), then reachable parts
    for pi in policies:
        t = b"|".join(a.tobytes() for a in pi.actions)
        if t not in tables:
            tables.add(t)
            first.append(pi)
    seen, out = set(), []
    for pi in first:
        key = pi.key(starts)
        if key not in seen:
            seen.add(key)
            out.append(pi)
    return out


# ------------------------------------------------------------------------- brute force
def brute_force_pair(agent: RAPbRL, n_models: int = 32, n_weights: int = 32,
                     rng: Any = 0) -> dict[str, Any]:
    """Brute-force version of the pair choice at the agent's last plan (tiny models only).

    Every deterministic history-dependent policy is enumerated
    (:class:`riskrl.planning._traj_brute.PathPolicies`) on a dense finite sample Z of
    B^P x B^r: P_hat and ``n_models`` random boundary kernels of the L1 balls, times w_hat,
    w_hat +- every axis of the ellipsoid and ``n_weights`` random boundary weights; Z also
    holds every point the agent evaluated at that plan (:meth:`RAPbRL.probe_points`), so both
    gaps are maxima over the same finite subset of the sets. Kept: the policies that are the
    unique optimum at some z in Z and pass the agent's elimination test (the paper's "can
    still be optimal", on Z). Optimal at z means optimal from every history, reachable or
    not (subgame perfect, :meth:`PathPolicies.subgame_optimal`: the policies the exact
    planners and the agent's oracles return; a policy optimal only from the start, acting
    arbitrarily where z makes histories unreachable, is not counted), and policies equal at
    every z count as one. Gap of a pair: max_z V^pi_z - V^pi'_z.

    Returns
    -------
    dict with ``gap_brute`` (best pair of the brute-force kept set; 0 if it is empty),
    ``gap_agent`` (the agent's current pair on Z), ``pair_brute`` (indices into the
    enumeration, or None), ``kept`` (bool mask over all policies), ``values`` (n_policies,
    |Z|), ``policies``.
    """
    from riskrl._validation import check_random_state
    from riskrl.planning._traj_brute import (
        FullHistoryEmbedding,
        PathPolicies,
        path_policies_on_tree,
    )
    from riskrl.planning._traj_tree import build_history_tree

    rng = check_random_state(rng, "rng")
    conf = agent.conf_
    model, emb = agent.model_, agent.embedding_
    starts = agent._starts
    if starts.size != 1:
        raise ValueError("brute_force_pair needs a deterministic start state.")
    objective, alpha = agent._plan_objective()
    w, Vi, beta = conf["w"], conf["Vi"], conf["beta"]
    axes = ellipsoid_axes(Vi, beta)
    agent_models, agent_W = agent.probe_points()
    W = np.vstack([w, w + axes, w - axes, ellipsoid_samples(w, Vi, beta, n_weights, rng),
                   agent_W])
    models = [conf["P"], *ball_samples(conf["P"], conf["radius"], n_models, rng,
                                       agent.trans_.stationary), *agent_models]
    pp = PathPolicies(model.n_states, model.n_actions, model.horizon, emb, int(starts[0]))
    vals = np.concatenate([pp.values(P, W, objective, alpha) for P in models], axis=1)
    # Optimal at z: optimal from every history (subgame perfect), the policies the exact
    # planners and the agent's oracles return; the optimum at z must be unique, policies with
    # the same value at every z counting as one (equivalent on Z), one of each kept.
    sgp = np.concatenate([pp.subgame_optimal(P, W, objective, alpha) for P in models], axis=1)
    _, cls = np.unique(np.round(vals, 10), axis=0, return_inverse=True)
    cls = np.asarray(cls).ravel()
    lo = np.where(sgp, cls[:, None], cls.size).min(axis=0)
    hi = np.where(sgp, cls[:, None], -1).max(axis=0)
    kept = (sgp & (lo == hi)[None, :]).any(axis=1)
    first = np.zeros_like(kept)
    first[np.nonzero(kept)[0][np.unique(cls[kept], return_index=True)[1]]] = True
    kept &= first
    bounds = [agent._bounds({k: v for k, v in conf.items() if k != "W"}, pi)
              for pi in path_policies_on_tree(pp, build_history_tree(FullHistoryEmbedding(emb)))]
    lcb = max(b["lcb"] for b in bounds)
    kept &= np.array([b["ucb"] >= lcb - 1e-9 * max(1.0, abs(lcb)) for b in bounds])
    idx = np.nonzero(kept)[0]
    pair, gap = None, 0.0
    if idx.size:
        kv = vals[kept]
        gaps = (kv[:, None, :] - kv[None, :, :]).max(-1)
        i, j = np.unravel_index(int(np.argmax(gaps)), gaps.shape)
        pair, gap = (int(idx[i]), int(idx[j])), float(gaps[i, j])
    pa = PathPolicies(model.n_states, model.n_actions, model.horizon, emb, int(starts[0]),
                      tables=np.stack([pp.table_of(p) for p in agent.pair_]))
    va = np.concatenate([pa.values(P, W, objective, alpha) for P in models], axis=1)
    return {"gap_brute": gap, "gap_agent": float((va[0] - va[1]).max()), "pair_brute": pair,
            "kept": kept, "values": vals, "policies": pp}
