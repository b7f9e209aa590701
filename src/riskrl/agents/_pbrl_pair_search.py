"""The pair search of RA-PbRL: its oracles, elimination test and pair choice (steps 1-3 of
:mod:`riskrl.agents.ra_pbrl`, where every choice is documented), and the brute-force
version of the pair choice that the tests hold it to.

:class:`PairSearch` is a mixin of :class:`riskrl.agents.ra_pbrl.RAPbRL`: it reads the agent's
parameters (``n_oracle_points``, ``n_random``, ``n_refine``, ``n_search``, ``n_directions``),
its history tree, confidence sets and generator, and fills the candidate pool and the
pair of a plan.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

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
from riskrl.planning.trajectory import HistoryPolicy, relaxed_policy_bound

__all__ = ["PairSearch", "brute_force_pair"]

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
        return b - solve_shortfall(tree, P, mu, rewards, b, radius, sense,
                                   alpha=alpha) / alpha

    _, b, _ = maximize_budget(F, cands, alpha)
    _, acts = solve_shortfall(tree, P, mu, rewards, np.array([b]), radius, sense,
                              return_actions=True, alpha=alpha)
    return HistoryPolicy(tree, [a[0] for a in acts])


class PairSearch:
    """Oracles, elimination and pair choice of RA-PbRL (a mixin of :class:`RAPbRL`)."""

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
            G = solve_shortfall(tree, P_m, mu, np.repeat(R, n_H, axis=0), b, alpha=alpha)
            F = (b - G / alpha).reshape(n_w, n_H)
            top = F.max(axis=1, keepdims=True)
            near = F >= top - 1e-12 * np.maximum(1.0, np.abs(top))
            b_star = np.where(near, R, np.inf).min(axis=1)
            _, acts = solve_shortfall(tree, P_m, mu, R, b_star, return_actions=True,
                                      alpha=alpha)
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
def brute_force_pair(agent: Any, n_models: int = 32, n_weights: int = 32,
                     rng: Any = 0) -> dict[str, Any]:
    """Brute-force version of the pair choice at the agent's last plan (tiny models only).

    Every deterministic history-dependent policy is enumerated
    (:class:`riskrl.planning._traj_brute.PathPolicies`) on a dense finite sample Z of
    B^P x B^r: P_hat and ``n_models`` random boundary kernels of the L1 balls, times w_hat,
    w_hat +- every axis of the ellipsoid and ``n_weights`` random boundary weights; Z also
    holds every point the agent (a fitted :class:`~riskrl.agents.RAPbRL`) evaluated at that
    plan (:meth:`RAPbRL.probe_points`), so both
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
