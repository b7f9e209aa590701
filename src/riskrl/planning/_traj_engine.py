"""Backward and forward passes over a history tree: nested values, static shortfalls, budgets.

Shapes: ``P`` (H, S, A, S); ``mu`` (S,) the initial distribution; ``radius`` None or (H, S, A)
L1 radii (``sense`` +1 optimistic / -1 pessimistic extreme point per node, see
:mod:`riskrl.planning._traj_tree`); leaf values (m, n_H) for a batch of m reward vectors.

Nested objective (RA-PbRL Eq. 4): V_H(xi_H) = <w, phi(xi_H)>, V_h(xi_h) = max_a rho_{s' ~
P_h(.|s_h, a)} V_{h+1}(xi_h, a, s'), value = rho_{s_0 ~ mu} V_0(s_0).

Static objective (RA-PbRL Eq. 6): CVaR_alpha(<w, phi(xi)>) = max_b F(b), F(b) = b - G(b) /
alpha, G(b) = min_pi E[(b - r(xi))^+] (Rockafellar-Uryasev; Bäuerle-Ott). For a fixed b the
inner problem is an expectation over the tree (backward induction with costs (b - r)^+ at the
leaves). F is maximised exactly over the finite set of attainable leaf rewards (each policy's
F_pi is concave and piecewise linear with kinks there, so the maximum over b of max_pi F_pi
is at one of them) by branch and bound: G is nondecreasing and 1-Lipschitz in b, hence for
b' > b, F(b') <= F(b) + (b' - b), and for b' < b, F(b') <= F(b) + (1/alpha - 1)(b - b');
intervals whose bound cannot beat the best value found are discarded.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from riskrl.planning._traj_tree import (
    HistoryTree,
    PolicyDAG,
    expected_cost,
    full_level_backup,
    greedy_actions,
    risk_backup,
)
from riskrl.planning.nested import TIE_TOL

__all__ = ["solve_nested", "eval_nested", "eval_nested_models", "solve_shortfall",
           "eval_shortfall", "maximize_budget", "leaf_distribution", "leaf_distribution_models",
           "nested_leaf_weights", "nested_leaf_weights_models"]

_CHUNK = 3_000_000  # elements of the largest per-level array in one budget chunk


def _radius_at(radius: np.ndarray | None, h: int, a: np.ndarray | None = None):
    if radius is None:
        return None
    if a is None:
        return radius[h]
    S = radius.shape[1]
    return radius[h][np.arange(S)[None, :], a]


def _p_at(P: np.ndarray, h: int, a: np.ndarray) -> np.ndarray:
    S = P.shape[1]
    return P[h][np.arange(S)[None, :], a]  # (n, S, S')


# ------------------------------------------------------------------------------- nested
def solve_nested(tree: HistoryTree, P: np.ndarray, mu: np.ndarray, leaf_values: np.ndarray,
                 risk: Any, radius: np.ndarray | None = None, sense: int = 0,
                 maximize: bool = True, return_kernels: bool = False):
    """Optimal (or, ``maximize=False``, worst) nested values over all history policies.

    Returns
    -------
    value : ndarray (m,)
    actions : list of H int arrays (m, n_h, S)
    kernels : list of H arrays (n_h, S, A, S'), if ``return_kernels`` (m = 1 only)
        The next-state distribution used at every node (P or its L1 extreme).
    """
    m = leaf_values.shape[0]
    S = tree.n_states
    V = np.broadcast_to(leaf_values[:, :, None], (m, leaf_values.shape[1], S))
    actions: list[np.ndarray] = [None] * tree.horizon  # type: ignore[list-item]
    kernels: list[np.ndarray] = [None] * tree.horizon  # type: ignore[list-item]
    for h in range(tree.horizon - 1, -1, -1):
        out = full_level_backup(V, tree.child[h], P[h], risk, _radius_at(radius, h), sense,
                                return_q=return_kernels)
        Q = out[0] if return_kernels else out
        if return_kernels:
            kernels[h] = out[1][0]
        a = greedy_actions(Q, maximize)
        V = np.take_along_axis(Q, a[..., None], axis=-1)[..., 0]  # (m, n_h, S)
        actions[h] = a
    value = risk_backup(V[:, 0, :], mu, risk)
    if return_kernels:
        return value, actions, kernels
    return value, actions


def eval_nested(dag: PolicyDAG, P: np.ndarray, mu: np.ndarray, leaf_values: np.ndarray,
                risk: Any, radius: np.ndarray | None = None, sense: int = 0,
                return_weights: bool = False):
    """Nested value of a fixed policy (its sub-DAG), for m leaf-value vectors (m, n'_H).

    With ``return_weights`` also the envelope mass of each leaf (m, n'_H): the derivative of
    the value in the leaf values, so that ``mass @ leaf_features`` is a supergradient in w.
    """
    m = leaf_values.shape[0]
    S = dag.tree.n_states
    V = np.broadcast_to(leaf_values[:, :, None], (m, leaf_values.shape[1], S))
    kept = []
    for h in range(dag.tree.horizon - 1, -1, -1):
        a = dag.actions[h]
        Vc = V[:, dag.child[h]]                                   # (m, n'_h, S, S')
        out = risk_backup(Vc, _p_at(P, h, a), risk, _radius_at(radius, h, a), sense,
                          return_weights=return_weights)
        if return_weights:
            V, q = out
            kept.append(q)
        else:
            V = out
    root = risk_backup(V[:, 0, :], mu, risk, return_weights=return_weights)
    if not return_weights:
        return root
    value, q0 = root
    kept.reverse()
    mass = q0[:, None, :]                                         # (m, 1, S)
    for h in range(dag.tree.horizon):
        contrib = mass[..., None] * kept[h]                       # (m, n'_h, S, S')
        n_next = dag.index[h + 1].shape[0]
        nxt = np.zeros((m, n_next, S))
        flat = dag.child[h].ravel()
        for j in range(m):
            c = contrib[j].reshape(-1, S)
            for s2 in range(S):
                nxt[j, :, s2] = np.bincount(flat, weights=c[:, s2], minlength=n_next)
        mass = nxt
    return value, mass.sum(-1)


def eval_nested_models(dag: PolicyDAG, Ps: np.ndarray, mu: np.ndarray, leaf_values: np.ndarray,
                       risk: Any) -> np.ndarray:
    """Nested values of a fixed policy under several concrete models Ps (n_P, H, S, A, S)
    for m leaf-value vectors (m, n'_H), or (n_P, m, n'_H) per model, at once: (n_P, m)."""
    S = dag.tree.n_states
    n_P, m, n_leaves = Ps.shape[0], leaf_values.shape[-2], leaf_values.shape[-1]
    lv = leaf_values if leaf_values.ndim == 3 else leaf_values[None]
    V = np.broadcast_to(lv[..., None], (n_P, m, n_leaves, S))
    s_idx = np.arange(S)[None, :]
    for h in range(dag.tree.horizon - 1, -1, -1):
        p = Ps[:, h][:, s_idx, dag.actions[h]]                     # (n_P, n'_h, S, S')
        V = risk_backup(V[:, :, dag.child[h]], p[:, None], risk)   # (n_P, m, n'_h, S)
    return risk_backup(V[:, :, 0, :], mu, risk)


def nested_leaf_weights_models(dag: PolicyDAG, Ps: np.ndarray, mu: np.ndarray,
                               leaf_values: np.ndarray, risk: Any) -> np.ndarray:
    """Envelope mass of each leaf (n_P, n'_H) under each concrete model of Ps (n_P, H, S, A,
    S) at one leaf-value vector (n'_H,) (:func:`eval_nested` with ``return_weights``)."""
    S = dag.tree.n_states
    n_P = Ps.shape[0]
    V = np.broadcast_to(leaf_values[None, :, None], (n_P, leaf_values.shape[0], S))
    s_idx = np.arange(S)[None, :]
    kept = []
    for h in range(dag.tree.horizon - 1, -1, -1):
        p = Ps[:, h][:, s_idx, dag.actions[h]]                     # (n_P, n'_h, S, S')
        V, q = risk_backup(V[:, dag.child[h]], p, risk, return_weights=True)
        kept.append(q)
    _, q0 = risk_backup(V[:, 0, :], mu, risk, return_weights=True)
    kept.reverse()
    mass = q0[:, None, :]                                         # (n_P, 1, S)
    for h in range(dag.tree.horizon):
        contrib = (mass[..., None] * kept[h]).reshape(-1, S)       # (n_P * n'_h * S, S')
        n_next = dag.index[h + 1].shape[0]
        flat = (dag.child[h].ravel()[None, :] + n_next * np.arange(n_P)[:, None]).ravel()
        mass = np.stack([np.bincount(flat, weights=contrib[:, s2], minlength=n_P * n_next)
                         for s2 in range(S)], axis=1).reshape(n_P, n_next, S)
    return mass.sum(-1)


def nested_leaf_weights(dag: PolicyDAG, P: np.ndarray, mu: np.ndarray, leaf_values: np.ndarray,
                        risk: Any) -> np.ndarray:
    """Envelope mass of each leaf (m, n'_H) at the given leaf values (no confidence set)."""
    return eval_nested(dag, P, mu, leaf_values, risk, return_weights=True)[1]


# ------------------------------------------------------------------------------- static
def _chunks(n_b: int, per_budget: int) -> int:
    return max(1, min(n_b, _CHUNK // max(per_budget, 1)))


def solve_shortfall(tree: HistoryTree, P: np.ndarray, mu: np.ndarray, leaf_rewards: np.ndarray,
                    budgets: np.ndarray, radius: np.ndarray | None = None, sense: int = 0,
                    return_actions: bool = False, kernels: list | None = None,
                    alpha: float = 1.0):
    """G(b) = min over history policies (and the L1 extreme) of E[(b - r)^+], for each b.

    Shortfalls within ``TIE_TOL * alpha`` (relative, absolute below 1) tie: callers divide G
    by ``alpha`` (F(b) = b - G(b) / alpha), so a tie tolerance of TIE_TOL would move F by up
    to TIE_TOL / alpha (10.5 below the optimum at alpha = 1e-12).

    ``sense=+1`` is optimism for the value: the least expected shortfall over the ball.
    ``kernels`` (per-node next-state distributions, as :func:`solve_nested` returns them)
    replace ``P`` and ``radius`` when given. ``leaf_rewards`` is (n_H,), or (n_b, n_H): one
    reward vector per budget (many weights in one pass).

    Returns
    -------
    G : ndarray (n_b,)
    actions : list of H int arrays (n_b, n_h, S), if ``return_actions``
    """
    budgets = np.atleast_1d(np.asarray(budgets, dtype=np.float64))
    S = tree.n_states
    width = max(tree.n_nodes(h) for h in range(tree.horizon)) * S * tree.n_actions * S
    step = _chunks(budgets.size, width)
    Gs, acts = [], []
    for start in range(0, budgets.size, step):
        b = budgets[start:start + step]
        rows = leaf_rewards[None, :] if leaf_rewards.ndim == 1 else \
            leaf_rewards[start:start + step]
        C = np.maximum(b[:, None] - rows, 0.0)
        C = np.broadcast_to(C[:, :, None], C.shape + (S,))
        actions: list[np.ndarray] = [None] * tree.horizon  # type: ignore[list-item]
        for h in range(tree.horizon - 1, -1, -1):
            if kernels is not None:
                E = np.einsum("bnsak,nsak->bnsa", C[:, tree.child[h]], kernels[h])
            elif radius is None or sense == 0:
                E = np.einsum("bnsak,sak->bnsa", C[:, tree.child[h]], P[h])
            else:
                E = full_level_backup(C, tree.child[h], P[h], None, radius[h], sense, cost=True)
            a = greedy_actions(E, maximize=False, tol=TIE_TOL * alpha)
            C = np.take_along_axis(E, a[..., None], axis=-1)[..., 0]
            actions[h] = a
        Gs.append(C[:, 0, :] @ mu)
        acts.append(actions)
    G = np.concatenate(Gs)
    if not return_actions:
        return G
    return G, [np.concatenate([ac[h] for ac in acts]) for h in range(tree.horizon)]


def eval_shortfall(dag: PolicyDAG, P: np.ndarray, mu: np.ndarray, leaf_rewards: np.ndarray,
                   budgets: np.ndarray, radius: np.ndarray | None = None,
                   sense: int = 0) -> np.ndarray:
    """E[(b - r)^+] of a fixed policy for each b (with the L1 extreme if ``sense``)."""
    budgets = np.atleast_1d(np.asarray(budgets, dtype=np.float64))
    S = dag.tree.n_states
    C = np.maximum(budgets[:, None] - leaf_rewards[None, :], 0.0)
    C = np.broadcast_to(C[:, :, None], C.shape + (S,))
    for h in range(dag.tree.horizon - 1, -1, -1):
        a = dag.actions[h]
        C = expected_cost(C[:, dag.child[h]], _p_at(P, h, a), _radius_at(radius, h, a), sense)
    return C[:, 0, :] @ mu


def maximize_budget(F: Callable[[np.ndarray], np.ndarray], candidates: np.ndarray,
                    alpha: float, batch: int = 16, max_rounds: int | None = None,
                    start: np.ndarray | None = None) -> tuple[float, float, int]:
    """max over b in ``candidates`` (sorted ascending) of F(b) = b - G(b)/alpha, by B&B.

    ``F`` maps an array of budgets to their F values. Exact unless ``max_rounds`` stops it
    early. ``start`` are candidate indices to evaluate first (warm start).

    Returns
    -------
    value : float
    budget : float
    n_evaluated : int
    """
    c = np.asarray(candidates, dtype=np.float64)
    n = c.size
    kappa = 1.0 / alpha - 1.0
    if n <= batch:
        f = F(c)
        i = int(np.argmax(f))
        return float(f[i]), float(c[i]), n
    seen: dict[int, float] = {}
    first = np.unique(np.linspace(0, n - 1, batch).round().astype(np.intp))
    if start is not None:
        first = np.unique(np.concatenate([np.asarray(start, dtype=np.intp), first]))
    todo = first
    rounds = 0
    while todo.size:
        for i, f in zip(todo.tolist(), F(c[todo]).tolist()):
            seen[i] = f
        rounds += 1
        if max_rounds is not None and rounds >= max_rounds:
            break
        idx = np.array(sorted(seen))
        fv = np.array([seen[i] for i in idx])
        best = fv.max()
        tol = 1e-12 * max(1.0, abs(best))
        cand_ub, cand_idx = [], []
        if idx[0] > 0:  # below the first evaluated point: F(b') <= min(b', F_0 + kappa (b_0 - b'))
            ub = min(c[idx[0] - 1], fv[0] + kappa * (c[idx[0]] - c[0]))
            cand_ub.append(ub)
            cand_idx.append(idx[0] // 2)
        if idx[-1] < n - 1:  # above the last: F(b') <= F_last + (b' - b_last)
            cand_ub.append(fv[-1] + (c[-1] - c[idx[-1]]))
            cand_idx.append((idx[-1] + n) // 2)
        gaps = np.nonzero(np.diff(idx) > 1)[0]
        if gaps.size:
            i0, i1 = idx[gaps], idx[gaps + 1]
            b0, b1, f0, f1 = c[i0], c[i1], fv[gaps], fv[gaps + 1]
            x = np.clip((f1 - f0 + b0 + kappa * b1) / (1.0 + kappa), b0, b1)
            ub = np.minimum(f0 + (x - b0), f1 + kappa * (b1 - x))
            ub = np.minimum(ub, c[i1 - 1])  # F(b') <= b' <= the largest candidate inside
            cand_ub.extend(ub.tolist())
            cand_idx.extend(((i0 + i1) // 2).tolist())
        cand_ub_a = np.asarray(cand_ub)
        cand_idx_a = np.asarray(cand_idx, dtype=np.intp)
        good = cand_ub_a > best + tol
        if not good.any():
            break
        order = np.argsort(-cand_ub_a[good], kind="stable")[:batch]
        todo = np.unique(cand_idx_a[good][order])
        todo = todo[[i not in seen for i in todo.tolist()]]
    idx = max(seen, key=lambda i: (seen[i], -i))
    return float(seen[idx]), float(c[idx]), len(seen)


def budget_bounds(F: Callable[[np.ndarray], np.ndarray], candidates: np.ndarray,
                  alpha: float, n_points: int = 8,
                  extra: np.ndarray | None = None) -> tuple[float, float]:
    """One pass: a lower and an upper bound of max_b F(b) over sorted ``candidates``.

    F is evaluated at ``n_points`` spread candidates (and the indices ``extra``); the lower
    bound is the best value seen, the upper bound the Lipschitz bound of
    :func:`maximize_budget` over the unevaluated gaps (valid whatever the points).
    """
    c = np.asarray(candidates, dtype=np.float64)
    n = c.size
    kappa = 1.0 / alpha - 1.0
    idx = np.unique(np.linspace(0, n - 1, min(n, n_points)).round().astype(np.intp))
    if extra is not None:
        idx = np.unique(np.concatenate([idx, np.asarray(extra, dtype=np.intp)]))
    f = F(c[idx])
    lo = float(f.max())
    ub = lo
    gaps = np.nonzero(np.diff(idx) > 1)[0]
    if gaps.size:
        i0, i1 = idx[gaps], idx[gaps + 1]
        b0, b1, f0, f1 = c[i0], c[i1], f[gaps], f[gaps + 1]
        x = np.clip((f1 - f0 + b0 + kappa * b1) / (1.0 + kappa), b0, b1)
        u = np.minimum(np.minimum(f0 + (x - b0), f1 + kappa * (b1 - x)), c[i1 - 1])
        ub = max(ub, float(u.max()))
    return lo, ub


# ------------------------------------------------------------------------------ forward
def leaf_distribution(dag: PolicyDAG, P: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Probability of each leaf statistic of a policy's sub-DAG under the concrete model P."""
    S = dag.tree.n_states
    mass = np.asarray(mu, dtype=np.float64)[None, :]              # (1, S)
    for h in range(dag.tree.horizon):
        contrib = mass[..., None] * _p_at(P, h, dag.actions[h])  # (n'_h, S, S')
        n_next = dag.index[h + 1].shape[0]
        flat = dag.child[h].ravel()
        c = contrib.reshape(-1, S)
        mass = np.stack([np.bincount(flat, weights=c[:, s2], minlength=n_next)
                         for s2 in range(S)], axis=1)
    return mass.sum(axis=1)


def leaf_distribution_models(dag: PolicyDAG, Ps: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Leaf probabilities (n_P, n'_H) of a policy's sub-DAG under several concrete models."""
    S = dag.tree.n_states
    n_P = Ps.shape[0]
    mass = np.broadcast_to(np.asarray(mu, dtype=np.float64), (n_P, 1, S))
    s_idx = np.arange(S)[None, :]
    for h in range(dag.tree.horizon):
        contrib = mass[..., None] * Ps[:, h][:, s_idx, dag.actions[h]]  # (n_P, n'_h, S, S')
        n_next = dag.index[h + 1].shape[0]
        flat = (dag.child[h].ravel()[None, :] + n_next * np.arange(n_P)[:, None]).ravel()
        c = contrib.reshape(-1, S)
        mass = np.stack([np.bincount(flat, weights=c[:, s2], minlength=n_P * n_next)
                         for s2 in range(S)], axis=1).reshape(n_P, n_next, S)
    return mass.sum(axis=-1)


def leaf_distribution_full(tree: HistoryTree, kernels: list, mu: np.ndarray,
                           actions: list) -> np.ndarray:
    """Leaf probabilities (n_H,) of a full-tree policy under per-node kernels (n_h, S, A, S)."""
    S = tree.n_states
    mass = np.asarray(mu, dtype=np.float64)[None, :]
    s_idx = np.arange(S)[None, :]
    for h in range(tree.horizon):
        n = tree.n_nodes(h)
        a = actions[h]
        q = kernels[h][np.arange(n)[:, None], s_idx, a]           # (n_h, S, S')
        nxt = tree.child[h][np.arange(n)[:, None], s_idx, a].ravel()
        c = (mass[..., None] * q).reshape(-1, S)
        n_next = tree.n_nodes(h + 1)
        mass = np.stack([np.bincount(nxt, weights=c[:, s2], minlength=n_next)
                         for s2 in range(S)], axis=1)
    return mass.sum(axis=1)


def var_of_atoms(values: np.ndarray, probs: np.ndarray, alpha: float) -> float:
    """VaR_alpha = min{v : P(r <= v) >= alpha} of a finite distribution."""
    order = np.argsort(values, kind="stable")
    c = np.cumsum(probs[order])
    i = int(np.searchsorted(c, alpha * c[-1] - 1e-12))
    return float(values[order][min(i, values.size - 1)])


def alternating_budget(tree: HistoryTree, mu: np.ndarray, rewards: np.ndarray, alpha: float,
                       kernels: list, start_actions: list, max_iter: int = 4,
                       start_budget: float | None = None):
    """Local search max over (b, pi) of b - E_pi[(b - r)^+]/alpha under per-node kernels.

    Alternates pi <- argmin_pi E[(b - r)^+] (one backward pass) and b <- VaR_alpha(r^pi) (the
    maximiser of the policy's own concave F_pi); each step does not decrease CVaR(pi), so it
    stops at a fixed point within ``max_iter`` passes. Warm-started from ``start_budget`` or
    the VaR of ``start_actions``' reward.

    Returns
    -------
    value : float
        CVaR_alpha of the returned policy under the kernels.
    actions : list of (n_h, S) int arrays
    budget : float
    """
    from riskrl.planning._traj_tree import cvar_of_atoms

    def cvar(acts):
        p = leaf_distribution_full(tree, kernels, mu, acts)
        o = np.argsort(rewards, kind="stable")
        return float(cvar_of_atoms(rewards[o], p[o], alpha)), var_of_atoms(rewards, p, alpha)

    best_v, b = cvar(start_actions)
    best_a = start_actions
    if start_budget is not None:
        b = float(start_budget)
    for _ in range(max_iter):
        _, acts = solve_shortfall(tree, None, mu, rewards, np.array([b]), return_actions=True,
                                  kernels=kernels, alpha=alpha)
        acts = [a[0] for a in acts]
        v, b_new = cvar(acts)
        if v > best_v + 1e-12:
            best_v, best_a = v, acts
        if b_new == b:
            break
        b = b_new
    return best_v, best_a, b


def node_reach(tree: HistoryTree, kernels: list, mu: np.ndarray, actions: list) -> list:
    """Probability of reaching each node (n_h, S), h < H, under per-node kernels."""
    S = tree.n_states
    mass = np.asarray(mu, dtype=np.float64)[None, :]
    s_idx = np.arange(S)[None, :]
    out = []
    for h in range(tree.horizon):
        out.append(mass)
        n = tree.n_nodes(h)
        a = actions[h]
        q = kernels[h][np.arange(n)[:, None], s_idx, a]
        nxt = tree.child[h][np.arange(n)[:, None], s_idx, a].ravel()
        c = (mass[..., None] * q).reshape(-1, S)
        mass = np.stack([np.bincount(nxt, weights=c[:, s2], minlength=tree.n_nodes(h + 1))
                         for s2 in range(S)], axis=1)
    return out


def average_kernel(tree: HistoryTree, kernels: list, reach: list, P_default: np.ndarray,
                   stationary: bool) -> np.ndarray:
    """A concrete kernel (H, S, A, S): per-node kernels averaged with reach weights.

    Each per-node kernel lies in the L1 ball of its (h, s, a) (or (s, a)), a convex set, so
    the average does too. Unreached (h, s) keep ``P_default``.
    """
    H = tree.horizon
    num = np.stack([np.einsum("ns,nsak->sak", reach[h], kernels[h]) for h in range(H)])
    den = np.stack([reach[h].sum(0) for h in range(H)])[:, :, None, None]  # (H, S, 1, 1)
    if stationary:
        num = np.broadcast_to(num.sum(0, keepdims=True), num.shape)
        den = np.broadcast_to(den.sum(0, keepdims=True), den.shape)
    return np.where(den > 1e-300, num / np.maximum(den, 1e-300), P_default)


def dag_kernel_average(dag: PolicyDAG, P: np.ndarray, mu: np.ndarray, leaf_values: np.ndarray,
                       risk: Any, radius: np.ndarray, sense: int,
                       stationary: bool) -> tuple[np.ndarray, np.ndarray]:
    """The per-node L1 extremes of a policy's relaxed nested evaluation, as one kernel.

    Returns
    -------
    kernel : ndarray (H, S, A, S)
        Reach-weighted average of the per-node extremes at each (h, s, a) the policy takes
        (in the ball, by convexity); P elsewhere.
    reach : ndarray (H, S, A)
        Expected number of visits of (h, s, a) under that kernel.
    """
    tree = dag.tree
    H, S, A = tree.horizon, tree.n_states, tree.n_actions
    V = np.broadcast_to(leaf_values[None, :, None], (1, leaf_values.shape[0], S))
    qs = []
    for h in range(H - 1, -1, -1):
        a = dag.actions[h]
        V, q = risk_backup(V[:, dag.child[h]], _p_at(P, h, a), risk, _radius_at(radius, h, a),
                           sense, return_q=True)
        qs.append(q[0])
    qs.reverse()
    num = np.zeros((H, S, A, S))
    den = np.zeros((H, S, A))
    mass = np.asarray(mu, dtype=np.float64)[None, :]
    for h in range(H):
        a = dag.actions[h]
        sa = (np.arange(S)[None, :] * A + a).ravel()                # (s, a) cell of each node
        contrib = (mass[..., None] * qs[h]).reshape(-1, S)
        den[h] = np.bincount(sa, weights=mass.ravel(), minlength=S * A).reshape(S, A)
        for s2 in range(S):
            num[h, :, :, s2] = np.bincount(sa, weights=contrib[:, s2],
                                           minlength=S * A).reshape(S, A)
        flat = dag.child[h].ravel()
        n_next = dag.index[h + 1].shape[0]
        mass = np.stack([np.bincount(flat, weights=contrib[:, s2], minlength=n_next)
                         for s2 in range(S)], axis=1)
    if stationary:
        num = np.broadcast_to(num.sum(0, keepdims=True), num.shape)
        den_k = np.broadcast_to(den.sum(0, keepdims=True), den.shape)
    else:
        den_k = den
    kernel = np.where(den_k[..., None] > 1e-300, num / np.maximum(den_k[..., None], 1e-300), P)
    return kernel, den
