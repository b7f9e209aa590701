"""Brute force for tiny models: every deterministic history-dependent policy, every path.

Independent of the merged history tree (it never merges histories): with a fixed start state
a deterministic policy is a map from the state sequence seen so far, (s_1, ..., s_h) for
h < H, to an action (its own earlier actions are determined by the same map), so there are
A^(1 + S + ... + S^(H-1)) of them (128 at S = A = 2, H = 3). Each is evaluated on all S^H
paths: the static CVaR from the exact path distribution, the nested value by backward
induction over the path tree. Used by the tests and by RA-PbRL's brute-force pair choice.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np

from riskrl.planning._traj_tree import as_alpha, cvar_of_atoms, risk_backup

__all__ = ["PathPolicies", "FullHistoryEmbedding", "path_policies_on_tree"]

MAX_POLICIES = 1 << 16


class PathPolicies:
    """All deterministic history-dependent policies of a tiny model (fixed start state).

    Parameters
    ----------
    n_states, n_actions, horizon : int
    embedding : riskrl.preferences embedding
    start : int, default=0
    tables : int ndarray (n_policies, n_positions) or None
        A subset of policies; None enumerates all of them.
    """

    def __init__(self, n_states: int, n_actions: int, horizon: int, embedding: Any,
                 start: int = 0, tables: np.ndarray | None = None):
        S, A, H = int(n_states), int(n_actions), int(horizon)
        self.S, self.A, self.H, self.start = S, A, H, int(start)
        self.embedding = embedding
        self.offsets = np.concatenate([[0], np.cumsum([S ** h for h in range(H)])])
        n_pos = int(self.offsets[-1])
        if tables is None:
            if A ** n_pos > MAX_POLICIES:
                raise ValueError(f"{A}^{n_pos} policies: too many to enumerate.")
            tables = np.array(list(itertools.product(range(A), repeat=n_pos)), dtype=np.intp)
        self.tables = np.asarray(tables, dtype=np.intp).reshape(-1, n_pos)
        # Paths: rows (s_1, ..., s_H) in lexicographic order.
        self.paths = np.array(list(itertools.product(range(S), repeat=H)),
                              dtype=np.intp).reshape(-1, H)
        n_paths = self.paths.shape[0]
        pos = np.empty((n_paths, H), dtype=np.intp)
        for h in range(H):
            prefix = np.zeros(n_paths, dtype=np.intp)
            for j in range(h):
                prefix = prefix * S + self.paths[:, j]
            pos[:, h] = self.offsets[h] + prefix
        self.actions = self.tables[:, pos]                     # (n_pol, n_paths, H)
        states = np.concatenate([np.full((n_paths, 1), self.start), self.paths], axis=1)
        self.states = states                                  # (n_paths, H + 1)
        n_pol = self.tables.shape[0]
        flat_s = np.broadcast_to(states, (n_pol,) + states.shape).reshape(-1, H + 1)
        flat_a = self.actions.reshape(-1, H)
        self.features = embedding.features(embedding.stats_of(flat_s, flat_a)).reshape(
            n_pol, n_paths, -1)

    @property
    def n_policies(self) -> int:
        return int(self.tables.shape[0])

    def path_probabilities(self, P: np.ndarray) -> np.ndarray:
        """(n_pol, n_paths) probabilities of each path under each policy."""
        prob = np.ones(self.actions.shape[:2])
        for h in range(self.H):
            s = self.states[:, h]
            s2 = self.states[:, h + 1]
            prob = prob * P[h][s[None, :], self.actions[:, :, h], s2[None, :]]
        return prob

    def static_values(self, P: np.ndarray, W: np.ndarray, alpha: float) -> np.ndarray:
        """(n_pol, n_w) static CVaR_alpha of <w, phi(xi)> for each policy and each w (n_w, d)."""
        prob = self.path_probabilities(P)                     # (n_pol, n_paths)
        r = np.einsum("pnd,wd->pwn", self.features, np.atleast_2d(W))
        order = np.argsort(r, axis=-1, kind="stable")
        r_s = np.take_along_axis(r, order, axis=-1)
        p_s = np.take_along_axis(np.broadcast_to(prob[:, None, :], r.shape), order, axis=-1)
        return cvar_of_atoms(r_s, p_s, alpha)

    def nested_values(self, P: np.ndarray, W: np.ndarray, risk: Any) -> np.ndarray:
        """(n_pol, n_w) nested values (Eq. 4) for each policy and each w."""
        S, H = self.S, self.H
        V = np.einsum("pnd,wd->pwn", self.features, np.atleast_2d(W))  # (n_pol, n_w, S^H)
        n_pol, n_w = V.shape[:2]
        for h in range(H - 1, -1, -1):
            V = V.reshape(n_pol, n_w, S ** h, S)
            prefixes = np.arange(S ** h)
            s_h = np.full(S ** h, self.start) if h == 0 else prefixes % S
            a_h = self.tables[:, self.offsets[h] + prefixes]     # (n_pol, S^h)
            p = P[h][s_h[None, :], a_h]                          # (n_pol, S^h, S')
            V = risk_backup(V, p[:, None], risk)                 # (n_pol, n_w, S^h)
        return V[..., 0]

    def values(self, P: np.ndarray, W: np.ndarray, objective: str, alpha: Any) -> np.ndarray:
        if objective == "static":
            a = as_alpha(alpha)
            return self.static_values(P, W, 1.0 if a is None else a)
        return self.nested_values(P, W, alpha)

    def _history_ids(self, h: int) -> np.ndarray:
        """(n_pol, S^h) id of the history each policy is at on each state prefix of length h:
        the prefix and the policy's own earlier actions along it."""
        S, A = self.S, self.A
        prefixes = np.arange(S ** h)
        key = np.zeros((self.n_policies, S ** h), dtype=np.intp)
        for t in range(h):
            key = key * A + self.tables[:, self.offsets[t] + prefixes // S ** (h - t)]
        return prefixes[None, :] * A ** h + key

    def _best_at_every_history(self, V: np.ndarray, h: int, sense: int,
                               tol: float) -> np.ndarray:
        """(n_pol, n_w) mask: V (n_pol, n_w, S^h) is the best (``sense`` +1: the largest, -1:
        the least) over all policies at the same history, at every prefix."""
        ids = self._history_ids(h).ravel()
        n_pol, n_w, n_pre = V.shape
        flat = sense * V.transpose(0, 2, 1).reshape(-1, n_w)
        best = np.full((int(ids.max()) + 1, n_w), -np.inf)
        np.maximum.at(best, ids, flat)
        best = best[ids].reshape(n_pol, n_pre, n_w).transpose(0, 2, 1)
        return (sense * V >= best - tol * np.maximum(1.0, np.abs(best))).all(axis=2)

    def subgame_optimal(self, P: np.ndarray, W: np.ndarray, objective: str, alpha: Any,
                        tol: float = 1e-9) -> np.ndarray:
        """(n_pol, n_w) mask of the policies optimal from every history (subgame perfect).

        The policies exact backward induction returns: nested, the largest value (Eq. 4) at
        every history; static, the least expected shortfall E[(b - r)^+ | history] at every
        history for one optimal budget b of max_b b - min_pi E[(b - r)^+] / alpha (every
        attainable reward that attains the maximum is tried). A policy optimal only from the
        start (it acts arbitrarily on histories that P makes unreachable) is not counted.
        """
        S, H = self.S, self.H
        W = np.atleast_2d(W)
        n_pol, n_w = self.n_policies, W.shape[0]
        steps = []
        for h in range(H):
            prefixes = np.arange(S ** h)
            s_h = np.full(S ** h, self.start) if h == 0 else prefixes % S
            steps.append(P[h][s_h[None, :], self.tables[:, self.offsets[h] + prefixes]])
        r = np.einsum("pnd,wd->pwn", self.features, W)                 # (n_pol, n_w, S^H)
        if objective != "static":
            ok = np.ones((n_pol, n_w), dtype=bool)
            V = r
            for h in range(H - 1, -1, -1):
                V = risk_backup(V.reshape(n_pol, n_w, S ** h, S), steps[h][:, None], alpha)
                ok &= self._best_at_every_history(V, h, +1, tol)
            return ok
        a = as_alpha(alpha)
        a = 1.0 if a is None else a
        prob = self.path_probabilities(P)                               # (n_pol, S^H)
        pairs = []  # (weight index, optimal budget)
        for j in range(n_w):
            b = np.unique(r[:, j])
            G = np.einsum("pn,pnb->pb", prob, np.maximum(b[None, None, :] - r[:, j, :, None],
                                                         0.0)).min(axis=0)
            F = b - G / a
            best = F.max()
            pairs += [(j, x) for x in b[F >= best - tol * max(1.0, abs(best))]]
        col = np.array([j for j, _ in pairs])
        C = np.maximum(np.array([x for _, x in pairs])[None, :, None] - r[:, col], 0.0)
        ok_pairs = np.ones((n_pol, len(pairs)), dtype=bool)
        for h in range(H - 1, -1, -1):
            C = np.einsum("pwks,pks->pwk", C.reshape(n_pol, len(pairs), S ** h, S), steps[h])
            ok_pairs &= self._best_at_every_history(C, h, -1, tol)
        ok = np.zeros((n_pol, n_w), dtype=bool)
        np.logical_or.at(ok.T, col, ok_pairs.T)
        return ok

    def table_of(self, policy: Any) -> np.ndarray:
        """The path-policy table (n_positions,) of a HistoryPolicy (or plan)."""
        policy = getattr(policy, "policy", policy)
        out = np.empty(int(self.offsets[-1]), dtype=np.intp)
        for h in range(self.H):
            for prefix in itertools.product(range(self.S), repeat=h):
                states = [self.start, *prefix]
                hist, acts = [], []
                for t in range(h):
                    a = policy.act(states[t], t, hist)
                    hist.append((states[t], a))
                    acts.append(a)
                idx = 0
                for x in prefix:
                    idx = idx * self.S + x
                out[self.offsets[h] + idx] = policy.act(states[h], h, hist)
        return out

    def index_of(self, policy: Any) -> int:
        """Index in :attr:`tables` of a HistoryPolicy (requires the full enumeration)."""
        t = self.table_of(policy)
        hit = np.nonzero((self.tables == t[None, :]).all(axis=1))[0]
        return int(hit[0]) if hit.size else -1


@dataclass(frozen=True)
class FullHistoryEmbedding:
    """Wrap an embedding so that its statistic also records the whole history (no merging).

    The history tree of the wrapper has one node per history (tiny models only), so every
    deterministic history-dependent policy is a :class:`HistoryPolicy` on it.
    """

    inner: Any

    @property
    def n_states(self) -> int:
        return int(self.inner.n_states)

    @property
    def n_actions(self) -> int:
        return int(self.inner.n_actions)

    @property
    def horizon(self) -> int:
        return int(self.inner.horizon)

    @property
    def dim(self) -> int:
        return int(self.inner.dim)

    @property
    def stat_dim(self) -> int:
        return int(self.inner.stat_dim) + self.horizon

    @property
    def stat_bound(self) -> int:
        return max(int(self.inner.stat_bound), self.n_states * self.n_actions + 1)

    def initial_stat(self) -> np.ndarray:
        return np.concatenate([self.inner.initial_stat(), np.zeros(self.horizon, np.int64)])

    def update(self, stats, step, states, actions):
        k = int(self.inner.stat_dim)
        out = np.array(stats, dtype=np.int64, copy=True)
        out[:, :k] = self.inner.update(out[:, :k], step, states, actions)
        out[:, k + step] = np.asarray(states) * self.n_actions + np.asarray(actions) + 1
        return out

    def features(self, stats):
        return self.inner.features(np.asarray(stats)[:, : int(self.inner.stat_dim)])

    def stats_of(self, states, actions):
        stats = np.broadcast_to(self.initial_stat(), (len(actions), self.stat_dim)).copy()
        for h in range(np.asarray(actions).shape[1]):
            stats = self.update(stats, h, np.asarray(states)[:, h], np.asarray(actions)[:, h])
        return stats


def path_policies_on_tree(pp: PathPolicies, tree: Any) -> list:
    """Every policy of ``pp`` as a HistoryPolicy on the tree of a FullHistoryEmbedding."""
    from riskrl.planning.trajectory import HistoryPolicy

    S, A, H = pp.S, pp.A, pp.H
    k = int(tree.embedding.inner.stat_dim)
    level_pos = []
    for h in range(H):
        codes = tree.stats[h][:, k:k + h]                          # (n_h, h)
        prev = (codes - 1) // A                                     # states s_0..s_{h-1}
        idx = np.zeros(codes.shape[0], dtype=np.intp)
        for t in range(1, h):
            idx = idx * S + prev[:, t]
        pos = pp.offsets[h] + (idx[:, None] * S + np.arange(S)[None, :] if h else
                               np.zeros((codes.shape[0], S), dtype=np.intp))
        valid = (prev[:, 0] == pp.start) if h else np.ones(codes.shape[0], bool)
        level_pos.append((pos, valid))
    out = []
    for t in pp.tables:
        acts = [np.where(valid[:, None], t[pos], 0) for pos, valid in level_pos]
        out.append(HistoryPolicy(tree, acts))
    return out
