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
   run at points of the probe grid (step 3), batched per model: exact at concrete points for
   the nested objective (one backward pass for all weights) and for the static one on trees
   of at most EXACT_STATIC_NODES nodes (one shortfall pass over every attainable budget of
   every weight); larger static trees get the alternating search. Each candidate is optimal
   at a point of (a relaxation of) the sets: it "can still be optimal".
2. *Elimination.* A candidate is dropped if UCB(pi) < max LCB(pi') with UCB/LCB = V^{pi,+/-} at
   w_hat over the relaxed balls (static: one-pass budget bounds) +- beta s(pi), s(pi) = max over
   the policy's leaves of ||phi||_{V^-1} (risk measures are 1-Lipschitz in the sup norm). No
   policy that is optimal for some (P, w) in the sets fails this test
   (:meth:`RAPbRL.in_kept_set` applies it to any policy, e.g. the true optimum).
   The test is loose for visit counts: every trajectory's counts sum to H, so the all-ones
   direction of w shifts every policy's value alike, yet V never grows along it and s(pi)
   keeps a floor H / sqrt(dim lambda) (UCB - LCB >= 2 beta H / sqrt(dim lambda)); the
   first oracle's bonus beta ||phi||_{V^-1} keeps the same floor in quadrature. Projecting
   that direction out of V^-1 (still a valid test) was measured and not adopted: at S = 4,
   A = 3, H = 6, alpha = 0.1, radii x 0.1, seeds 0-9, the mean cumulative regret at K = 1000
   was 386 against 386 (static) and 718 against 383 (nested): with the radii scaled down, the
   tighter test and the smaller bonuses eliminated the optimum (seed 4) or left one
   suboptimal candidate (seed 7), and the regret stayed linear.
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

Steps 1-3 are implemented in :mod:`riskrl.agents._pbrl_pair_search` (a mixin of the agent).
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

import time
from numbers import Integral, Real
from typing import Any, ClassVar

import numpy as np

from riskrl._validation import Interval, StrOptions
from riskrl.agents._pbrl_common import PbRLBase
from riskrl.agents._pbrl_pair_search import PairSearch, _unique, brute_force_pair
from riskrl.errors import InvalidParameterError
from riskrl.planning._traj_engine import (
    solve_nested,
)
from riskrl.planning.trajectory import HistoryPolicy, _static_plan

__all__ = ["RAPbRL", "brute_force_pair"]

class RAPbRL(PairSearch, PbRLBase):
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
        self._check_planned("replan", needs_plan=False)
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

    # --- inspection -----------------------------------------------------------------------
    def _check_planned(self, method: str, needs_plan: bool = True) -> None:
        """A clear error where ``method`` needs the training state (or a plan of this
        process: a loaded agent keeps its estimates, not its last plan's probe points)."""
        name = type(self).__name__
        if not hasattr(self, "_last_replan"):
            fitted = hasattr(self, "trans_")
            raise InvalidParameterError(
                f"This {name} has no training state: {method}() needs the data of learn(n_episodes, "
                f"teacher)" + (" in this process (a loaded agent keeps its estimates and best "
                               "policy, not its last plan)." if fitted else "; call it first."))
        if needs_plan and not hasattr(self, "conf_"):
            raise InvalidParameterError(
                f"This {name} has not planned yet: call learn() or replan() before {method}().")

    def pair_gap(self, pi1: HistoryPolicy, pi2: HistoryPolicy) -> float:
        """The joint gap max_z V^pi1_z - V^pi2_z over the last plan's probe points."""
        self._check_planned("pair_gap")
        c = self.conf_
        return float((self._values_at(c, pi1, c["models"], c["W"])
                      - self._values_at(c, pi2, c["models"], c["W"])).max())

    def in_kept_set(self, policy: Any) -> bool:
        """Whether ``policy`` passes the last plan's elimination test UCB >= max LCB."""
        self._check_planned("in_kept_set")
        pi = getattr(policy, "policy", policy)
        ucb = self._bounds(self.conf_, pi)["ucb"]
        return bool(ucb >= self._lcb_max - 1e-9 * max(1.0, abs(self._lcb_max)))

    def probe_points(self) -> tuple[list[np.ndarray], np.ndarray]:
        """The last plan's probe models and weights, plus its pair-specific points."""
        self._check_planned("probe_points")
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
