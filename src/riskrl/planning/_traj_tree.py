"""The merged history tree of a trajectory embedding and the vectorised backups over it.

A history of h steps, xi_h = (s_0, a_0, ..., s_{h-1}, a_{h-1}, s_h), matters for the future
only through (stat_h, s_h): the embedding's sufficient statistic of the h state-action pairs
and the current state (the reward <w, phi(xi)> is a function of the final statistic, and the
dynamics of the current state). Level h of the tree holds the distinct statistics reachable
in h steps, ``stats[h]`` of shape (n_h, k); a node is a pair (statistic index, state), so
per-node arrays have shape (n_h, S). ``child[h][i, s, a]`` is the index at level h + 1 of the
statistic after taking a in s. The tree depends only on (S, A, H, embedding), not on P or w.

Backups, per node, over the S next states weighted by P[h, s, a]:

- ``risk_backup``: a risk measure of the children's values (CVaR in closed form on sorted
  atoms, any riskrl measure otherwise), optionally at the optimistic (``sense=+1``) or
  pessimistic (``sense=-1``) extreme point of the L1 ball ||q - p||_1 <= radius: move
  min(radius / 2, 1 - p_best) of mass to the best child from the worst ones. That q is
  first-order stochastically dominant over every distribution in the ball (its CDF is
  max(F_p - radius/2, 0), the pointwise minimum), so it maximises every monotone risk measure,
  CVaR and the mean included (Jaksch, Ortner, Auer 2010, Fig. 2, for the mean).
- ``expected_cost``: the same for an expectation of costs (lower is better), used by the
  static objective's shortfall E[(b - r)^+].
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from riskrl.errors import InvalidParameterError

__all__ = ["HistoryTree", "build_history_tree", "PolicyDAG", "restrict_to_policy",
           "as_alpha", "risk_backup", "expected_cost", "cvar_of_atoms", "greedy_actions"]

_MAX_KEY = 2**62


# ------------------------------------------------------------------------------- the tree
@dataclass(frozen=True, eq=False)
class HistoryTree:
    """Merged history tree of an embedding (see the module docstring)."""

    n_states: int
    n_actions: int
    horizon: int
    embedding: Any
    stats: tuple[np.ndarray, ...]       # level h: (n_h, k) int64, sorted by key
    keys: tuple[np.ndarray, ...] | None  # level h: (n_h,) sorted int64 keys (None: no encoding)
    child: tuple[np.ndarray, ...]       # level h < H: (n_h, S, A) intp into level h + 1
    leaf_features: np.ndarray            # (n_H, dim) float64

    def n_nodes(self, h: int) -> int:
        return int(self.stats[h].shape[0])

    @property
    def size(self) -> int:
        """Number of (statistic, state) nodes over all levels."""
        return int(sum(s.shape[0] for s in self.stats)) * self.n_states

    def lookup(self, h: int, stats: np.ndarray) -> np.ndarray:
        """Indices at level h of the given statistics (n, k); -1 where absent."""
        stats = np.atleast_2d(np.asarray(stats, dtype=np.int64))
        level = self.stats[h]
        if self.keys is not None:
            k = _encode(stats, self.embedding.stat_bound)
            idx = np.searchsorted(self.keys[h], k)
            idx = np.minimum(idx, len(self.keys[h]) - 1)
            return np.where(self.keys[h][idx] == k, idx, -1)
        out = np.full(stats.shape[0], -1, dtype=np.intp)
        for j, row in enumerate(stats):
            hit = np.nonzero((level == row).all(axis=1))[0]
            if hit.size:
                out[j] = hit[0]
        return out


def _encode(stats: np.ndarray, bound: int) -> np.ndarray:
    k = stats.shape[1]
    radix = np.int64(bound) ** np.arange(k, dtype=np.int64)
    return stats @ radix


def _unique_rows(rows: np.ndarray, bound: int, encodable: bool):
    if encodable:
        keys = _encode(rows, bound)
        uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        return rows[first], uniq, inverse.ravel()
    uniq, inverse = np.unique(rows, axis=0, return_inverse=True)
    return uniq, None, inverse.ravel()


@lru_cache(maxsize=16)
def build_history_tree(embedding: Any) -> HistoryTree:
    """Build (and cache) the merged history tree of ``embedding``.

    Parameters
    ----------
    embedding : trajectory embedding with the sufficient-statistic protocol
        (``n_states``, ``n_actions``, ``horizon``, ``stat_dim``, ``stat_bound``,
        ``initial_stat``, ``update``, ``features``); hashable (the built-ins are frozen).

    Returns
    -------
    HistoryTree
    """
    S, A, H = int(embedding.n_states), int(embedding.n_actions), int(embedding.horizon)
    k, bound = int(embedding.stat_dim), int(embedding.stat_bound)
    encodable = k * np.log2(max(bound, 2)) < 62
    level = _checked_stats(embedding.initial_stat(), (k,), bound, embedding,
                           "initial_stat()")[None, :]
    stats, keys, child = [level], [_encode(level, bound) if encodable else None], []
    s_grid = np.repeat(np.arange(S), A)
    a_grid = np.tile(np.arange(A), S)
    for h in range(H):
        n = level.shape[0]
        rows = np.repeat(level, S * A, axis=0)
        cand = _checked_stats(embedding.update(rows, h, np.tile(s_grid, n), np.tile(a_grid, n)),
                              rows.shape, bound, embedding, f"update(stats, {h}, ...)")
        level, key, inverse = _unique_rows(cand, bound, encodable)
        stats.append(level)
        keys.append(key)
        child.append(inverse.reshape(n, S, A).astype(np.intp))
    features = np.asarray(embedding.features(stats[-1]), dtype=np.float64)
    want = (stats[-1].shape[0], int(embedding.dim))
    if features.shape != want or not np.isfinite(features).all():
        raise InvalidParameterError(
            f"{type(embedding).__name__}.features must return a finite float array of shape "
            f"(n, dim) = {want} for {want[0]} statistics (dim = {want[1]}). Got "
            f"{'shape ' + str(features.shape) if features.shape != want else 'non-finite values'}.")
    for arr in (*stats, *child, features):
        arr.setflags(write=False)
    return HistoryTree(S, A, H, embedding, tuple(stats), tuple(keys) if encodable else None,
                       tuple(child), features)


def _checked_stats(stats: Any, shape: tuple, bound: int, embedding: Any, call: str
                   ) -> np.ndarray:
    """An embedding's statistics as int64, refused when not ints in [0, stat_bound) of the
    expected shape: the tree merges histories by a key that assumes that range, so a larger
    entry would merge distinct histories (and give wrong values) silently."""
    arr = np.asarray(stats)
    name = type(embedding).__name__
    integral = arr.dtype.kind in "biu" or (arr.dtype.kind == "f" and bool(
        np.all(np.isfinite(arr)) and np.all(np.abs(arr) < 2.0**62)
        and np.all(arr == np.round(arr))))
    if arr.shape != tuple(shape) or not integral:
        raise InvalidParameterError(
            f"{name}.{call} must return int statistics of shape {tuple(shape)}. Got "
            f"{arr.dtype} of shape {arr.shape}"
            + ("" if arr.shape != tuple(shape) else " that are not all whole numbers") + ".")
    arr = arr.astype(np.int64, copy=False)
    if arr.size and arr.min() < 0:
        raise InvalidParameterError(
            f"{name}.{call} returned a negative statistic entry ({int(arr.min())}); every "
            f"entry must be in [0, stat_bound) = [0, {bound}).")
    if arr.size and arr.max() >= bound:
        raise InvalidParameterError(
            f"{name}.{call} returned a statistic entry of {int(arr.max())}; every entry must "
            f"be in [0, stat_bound) = [0, {bound}) (the history tree merges histories by that "
            "range: raise stat_bound).")
    return arr


# -------------------------------------------------------------------------------- kernels
def as_alpha(risk: Any) -> float | None:
    """The CVaR level of ``risk`` for the closed-form path (float, CVaR, Expectation), or None."""
    if isinstance(risk, float | int) and not isinstance(risk, bool):
        return float(risk)
    name = type(risk).__name__
    if name == "CVaR" and hasattr(risk, "alpha"):
        return float(risk.alpha)
    if name == "Expectation":
        return 1.0
    return None


def cvar_of_atoms(v_sorted: np.ndarray, p_sorted: np.ndarray, alpha: float) -> np.ndarray:
    """CVaR_alpha of atoms sorted ascending along the last axis (greedy lower-tail weights)."""
    if alpha >= 1.0:
        return np.einsum("...i,...i->...", v_sorted, p_sorted) / p_sorted.sum(-1)
    c = np.cumsum(p_sorted, axis=-1)
    take = np.clip(np.minimum(c, alpha) - (c - p_sorted), 0.0, None)
    return np.einsum("...i,...i->...", v_sorted, take) / take.sum(-1)


def _cvar_weights(p_sorted: np.ndarray, alpha: float) -> np.ndarray:
    """Envelope weights q (sum 1) of CVaR on sorted atoms: the lowest atoms get p / alpha."""
    if alpha >= 1.0:
        return p_sorted / p_sorted.sum(-1, keepdims=True)
    c = np.cumsum(p_sorted, axis=-1)
    take = np.clip(np.minimum(c, alpha) - (c - p_sorted), 0.0, None)
    return take / take.sum(-1, keepdims=True)


def l1_shift(p_sorted: np.ndarray, radius: np.ndarray, to_top: bool) -> np.ndarray:
    """Extreme point of {q : ||q - p||_1 <= radius} moving mass to the last (or first) atom.

    ``p_sorted`` (..., n) is ordered so that the atom to favour is last (``to_top=True``) or
    first; ``radius`` broadcasts to ``p_sorted.shape[:-1]``. Moves delta = min(radius / 2,
    1 - p_favoured) onto the favoured atom, taken from the atoms at the other end first.
    """
    p = p_sorted if to_top else p_sorted[..., ::-1]
    delta = np.minimum(0.5 * np.asarray(radius, dtype=np.float64), 1.0 - p[..., -1])
    delta = np.maximum(delta, 0.0)
    below = np.cumsum(p, axis=-1) - p
    remove = np.clip(delta[..., None] - below, 0.0, p)
    remove[..., -1] = 0.0
    q = p - remove
    q[..., -1] += delta
    return q if to_top else q[..., ::-1]


def risk_backup(values: np.ndarray, p: np.ndarray, risk: Any, radius: Any = None,
                sense: int = 0, return_weights: bool = False, return_q: bool = False):
    """rho_{s' ~ q}(values[..., s']) with q = p or its L1-ball extreme (see module doc).

    Parameters
    ----------
    values : ndarray (..., S)
    p : ndarray broadcastable to ``values``
    risk : float alpha (CVaR, 1 = mean) or a riskrl risk measure
    radius : ndarray broadcastable to ``values.shape[:-1]`` or None
    sense : {0, 1, -1}
        0: q = p; 1: optimistic extreme; -1: pessimistic extreme (only with a radius).
    return_weights : bool
        Also return the envelope weights (in the original atom order) of the backed-up value:
        with CVaR the lower-tail weights of q, otherwise q.
    return_q : bool
        Instead, also return q itself (in the original atom order).

    Returns
    -------
    value : ndarray (...)
    weights : ndarray (..., S), if ``return_weights``
    """
    p = np.broadcast_to(p, values.shape)
    alpha = as_alpha(risk)
    shifted = radius is not None and sense != 0
    if alpha is None and not shifted and not (return_weights or return_q):
        return np.asarray(risk(values, weights=p, axis=-1), dtype=np.float64)
    order = np.argsort(values, axis=-1, kind="stable")
    v_s = np.take_along_axis(values, order, axis=-1)
    p_s = np.take_along_axis(p, order, axis=-1)
    if shifted:
        p_s = l1_shift(p_s, radius, to_top=sense > 0)
    if alpha is not None:
        value = cvar_of_atoms(v_s, p_s, alpha)
    else:
        value = np.asarray(risk(v_s, weights=p_s, axis=-1), dtype=np.float64)
    if not (return_weights or return_q):
        return value
    w_s = p_s if return_q or alpha is None else _cvar_weights(p_s, alpha)
    weights = np.empty_like(w_s)
    np.put_along_axis(weights, order, w_s, axis=-1)
    return value, weights


def expected_cost(costs: np.ndarray, p: np.ndarray, radius: Any = None,
                  sense: int = 0) -> np.ndarray:
    """E_q[costs] over the last axis, q = p or the L1 extreme (sense=1: least cost)."""
    p = np.broadcast_to(p, costs.shape)
    if radius is None or sense == 0:
        return np.einsum("...i,...i->...", costs, p)
    order = np.argsort(costs, axis=-1, kind="stable")
    c_s = np.take_along_axis(costs, order, axis=-1)
    p_s = np.take_along_axis(p, order, axis=-1)
    q = l1_shift(p_s, radius, to_top=sense < 0)
    return np.einsum("...i,...i->...", c_s, q)


def greedy_actions(Q: np.ndarray, maximize: bool = True, tol: float | None = None) -> np.ndarray:
    """Best action along the last axis (:func:`riskrl.planning.nested.greedy`: ties within
    ``tol * max(1, |best|)``, TIE_TOL by default, to the lowest index); the least one if not
    ``maximize``."""
    from riskrl.planning.nested import TIE_TOL, greedy

    return greedy(Q if maximize else -Q, tol=TIE_TOL if tol is None else tol)


# ------------------------------------------------------------------- a policy's sub-DAG
@dataclass(frozen=True, eq=False)
class PolicyDAG:
    """The part of a tree a deterministic policy can reach (every next state is possible).

    ``index[h]`` are the kept statistic indices of level h of the full tree; ``child[h]``
    (n'_h, S) the kept index at level h + 1 after the policy's action ``actions[h]`` (n'_h, S).
    """

    tree: HistoryTree
    index: tuple[np.ndarray, ...]
    child: tuple[np.ndarray, ...]
    actions: tuple[np.ndarray, ...]
    leaf_features: np.ndarray


def restrict_to_policy(tree: HistoryTree, actions: list[np.ndarray] | tuple,
                       start_states: np.ndarray | None = None) -> PolicyDAG:
    """Sub-DAG of the statistics reachable under ``actions`` (full-tree tables (n_h, S))."""
    S = tree.n_states
    keep = [np.zeros(1, dtype=np.intp)]
    child_r, act_r = [], []
    for h in range(tree.horizon):
        a = np.asarray(actions[h])[keep[h]]                       # (n'_h, S)
        nxt = tree.child[h][keep[h][:, None], np.arange(S)[None, :], a]  # (n'_h, S)
        if h == 0 and start_states is not None:
            # Start states of zero probability: point them at a kept child (never weighted).
            starts = np.asarray(start_states, dtype=np.intp)
            mask = np.zeros(S, dtype=bool)
            mask[starts] = True
            nxt = np.where(mask[None, :], nxt, nxt[:, starts[:1]])
        reach = np.unique(nxt)
        child_r.append(np.searchsorted(reach, nxt).astype(np.intp))
        act_r.append(a.astype(np.intp))
        keep.append(reach)
    return PolicyDAG(tree, tuple(keep), tuple(child_r), tuple(act_r),
                     tree.leaf_features[keep[-1]])


def full_level_backup(values_next: np.ndarray, child: np.ndarray, P_h: np.ndarray, risk: Any,
                      radius_h: np.ndarray | None = None, sense: int = 0,
                      return_q: bool = False, cost: bool = False):
    """One backward level over the whole tree, sorting each child's atoms only once.

    Parameters
    ----------
    values_next : ndarray (m, n_{h+1}, S)
        Values (or, ``cost=True``, costs) of the nodes of level h + 1.
    child : int ndarray (n_h, S, A)
    P_h : ndarray (S, A, S)
    risk : float alpha or risk measure (ignored for costs: an expectation)
    radius_h : ndarray (S, A) or None
    sense : {0, 1, -1}
        Optimism for the value (for costs, +1 favours the least cost).
    return_q : bool
        Also return the next-state distribution used at each (node, action), in the original
        state order, shape (m, n_h, S, A, S).

    Returns
    -------
    Q : ndarray (m, n_h, S, A)
    q : ndarray (m, n_h, S, A, S), if ``return_q``
    """
    m, n_next, S = values_next.shape
    A = P_h.shape[1]
    alpha = None if cost else as_alpha(risk)
    if not cost and alpha is None and not return_q:
        Vc = values_next[:, child]
        shifted = radius_h is not None and sense != 0
        if not shifted:
            return np.asarray(risk(Vc, weights=np.broadcast_to(P_h, Vc.shape), axis=-1))
    order = np.argsort(values_next, axis=-1, kind="stable")            # (m, n_next, S)
    v_sorted = np.take_along_axis(values_next, order, axis=-1)
    vs = v_sorted[:, child]                                             # (m, n_h, S, A, S)
    oc = order[:, child]
    sa = (np.arange(S)[:, None] * A + np.arange(A)[None, :]) * S       # (S, A)
    ps = np.ascontiguousarray(P_h).ravel()[sa[None, None, :, :, None] + oc]
    if radius_h is not None and sense != 0:
        to_top = (sense > 0) != cost
        ps = l1_shift(ps, np.broadcast_to(radius_h, ps.shape[:-1]), to_top=to_top)
    if cost:
        Q = np.einsum("...i,...i->...", vs, ps)
    elif alpha is not None:
        Q = cvar_of_atoms(vs, ps, alpha)
    else:
        Q = np.asarray(risk(vs, weights=ps, axis=-1), dtype=np.float64)
    if not return_q:
        return Q
    q = np.empty_like(ps)
    np.put_along_axis(q, oc, ps, axis=-1)
    return Q, q
