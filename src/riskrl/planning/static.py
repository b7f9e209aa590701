"""Static CVaR of the total return on known tabular models (Bäuerle & Ott, 2011), exactly.

The objective is the CVaR of the whole return ``G = sum_h R_h(s_h, a_h)`` from the initial
distribution, over history-dependent policies::

    max_pi CVaR_alpha(G^pi) = max_b { b - min_pi E[(b - G^pi)^+] / alpha }      (Rockafellar-Uryasev)

For a fixed budget ``b`` the inner problem is an ordinary MDP on the state augmented with the
reward accumulated so far, ``(h, s, c)``, solved by backward induction::

    W_H(s, c) = (b - c)^+,   W_h(s, c) = min_a sum_s' P_h(s' | s, a) W_{h+1}(s', c + R_h(s, a)).

Rewards are deterministic, so ``c`` only takes the finitely many *attainable partial returns*
(sums of rewards along reachable paths); they are enumerated per step and merged within
``MERGE_TOL``. The outer objective is a maximum of concave piecewise-linear functions of ``b``
with kinks at attainable total returns, so its maximum is attained at one of them. Since
``W_h(s, c; b) = w_h(s, b - c)``, one backward pass over exact piecewise-linear functions
``w_h(s, .)`` of the remaining budget (kinks only: mixtures merge kinks, the minimum over
actions adds the crossing points) gives the objective at every candidate budget at once; a
last DP at the optimal budget gives the policy, which acts on ``(step, state, accumulated
reward)``: equivalently on the remaining budget ``b - c`` of Bäuerle & Ott. At the last step
the largest reward is always optimal. Cost: about linear in the number of attainable partial
returns, which grows like ``(S A)^H`` for generic real rewards (small models; rewards on a
grid keep it small). Measured on 2 shared cores, generic rewards: random_mdp(4, 3, 6) in
0.2 s, (4, 3, 7) in 3 s, (10, 3, 6) in 26 s.

References
----------
Bäuerle, Ott. Markov decision processes with average-value-at-risk criteria. Math. Methods
Oper. Res. 74(3), 2011, Theorem 1 (the budget-augmented decomposition).
Rockafellar, Uryasev. Optimization of conditional value-at-risk. J. Risk 2, 2000 (the
variational formula CVaR_alpha(Z) = sup_b {b - E[(b - Z)^+] / alpha}).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from numbers import Integral, Real
from typing import Any

import numpy as np

from riskrl._validation import Interval, validate_parameter
from riskrl.envs.tabular import TabularModel, as_tabular_model
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError
from riskrl.planning.nested import TIE_TOL, check_markov_policy, greedy, return_scale

__all__ = ["static_cvar_plan", "static_policy_distribution", "StaticCVaRPlan", "MERGE_TOL"]

MERGE_TOL = 1e-9
"""Returns closer than ``MERGE_TOL * max(1, H * max|R|)`` are one atom."""


def _scale_tol(model: TabularModel) -> float:
    return MERGE_TOL * return_scale(model)


def _unique_tol(x: np.ndarray, tol: float) -> np.ndarray:
    """Sorted unique values of ``x``; values within ``tol`` of the previous kept one merge."""
    xs = np.sort(np.ravel(x))
    if xs.size == 0:
        return xs
    keep = np.concatenate([[True], np.diff(xs) > tol])
    return xs[keep]


def _nearest(levels: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Index of the nearest entry of the sorted ``levels`` to each ``x``."""
    i = np.clip(np.searchsorted(levels, x), 1, max(len(levels) - 1, 1))
    lo = np.clip(i - 1, 0, len(levels) - 1)
    hi = np.clip(i, 0, len(levels) - 1)
    return np.where(np.abs(levels[lo] - x) <= np.abs(levels[hi] - x), lo, hi)


def _merge_atoms(values: np.ndarray, probs: np.ndarray, tol: float,
                 keys: np.ndarray | None = None):
    """Merge atoms with equal ``keys`` and values within ``tol``; sorted by (key, value)."""
    keys = np.zeros(len(values), dtype=np.intp) if keys is None else keys
    order = np.lexsort((values, keys))
    v, p, k = values[order], probs[order], keys[order]
    new = np.concatenate([[True], (np.diff(v) > tol) | (np.diff(k) != 0)])
    group = np.cumsum(new) - 1
    merged_p = np.bincount(group, weights=p)
    return v[new], merged_p, k[new]


# ---------------------------------------------------------------------------- distributions
def static_policy_distribution(model: TabularModel, policy: Any,
                               ) -> tuple[np.ndarray, np.ndarray]:
    """The exact distribution of the total return of a policy from the initial distribution.

    Parameters
    ----------
    model : TabularModel
    policy : int array-like of shape (H, S), or callable
        A deterministic Markov policy ``policy[h, s]``, or a history-dependent one called as
        ``policy(step, state, history) -> action`` with ``history`` the list of ``(s, a, r)``
        tuples of the steps so far (empty at step 0). A :class:`StaticCVaRPlan` is such a
        callable.

    Returns
    -------
    values : ndarray of shape (n,)
        The attainable total returns, sorted, atoms within ``MERGE_TOL`` merged.
    probs : ndarray of shape (n,)
        Their probabilities (positive, summing to 1).
    """
    owner = "static_policy_distribution"
    model = as_tabular_model(model, owner)
    tol = _scale_tol(model)
    if callable(policy) and not isinstance(policy, np.ndarray):
        values, probs = _callable_distribution(model, policy, owner)
    else:
        values, probs = _markov_distribution(model, check_markov_policy(policy, model, owner),
                                             tol)
    values, probs, _ = _merge_atoms(values, probs, tol)
    return values, probs


def _markov_distribution(model: TabularModel, pi: np.ndarray, tol: float):
    """Forward propagation of the joint law of (state, accumulated reward), merged per step."""
    s = np.flatnonzero(model.initial_distribution > 0)
    p = model.initial_distribution[s]
    c = np.zeros(len(s))
    for h in range(model.horizon):
        a = pi[h, s]
        c = c + model.R[h, s, a]
        trans = model.P[h, s, a]  # (K, S)
        k, s_next = np.nonzero(trans > 0)
        p = p[k] * trans[k, s_next]
        c, p, s = _merge_atoms(c[k], p, tol, keys=s_next)
    return c, p


def _callable_distribution(model: TabularModel, policy: Callable, owner: str):
    """Enumerate every path of positive probability (exponential in H: small models only)."""
    atoms = [(int(s), 0.0, float(model.initial_distribution[s]), [])
             for s in np.flatnonzero(model.initial_distribution > 0)]
    for h in range(model.horizon):
        new = []
        for s, c, p, history in atoms:
            a = _check_action(policy(h, s, list(history)), model.n_actions, owner)
            r = float(model.R[h, s, a])
            row = model.P[h, s, a]
            for s_next in np.flatnonzero(row > 0):
                new.append((int(s_next), c + r, p * float(row[s_next]),
                            history + [(s, a, r)]))
        atoms = new
    return np.array([x[1] for x in atoms]), np.array([x[2] for x in atoms])


def _check_action(a: Any, n_actions: int, owner: str) -> int:
    if isinstance(a, np.ndarray) and a.shape == () and np.issubdtype(a.dtype, np.integer):
        a = int(a)
    if isinstance(a, bool) or not isinstance(a, Integral | np.integer) or not 0 <= a < n_actions:
        raise InvalidParameterError(
            f"The policy passed to {owner} must return an int in [0, {n_actions - 1}]. Got "
            f"{a!r} instead."
        )
    return int(a)


# ---------------------------------------------------------------------------- the planner
@dataclass(frozen=True, eq=False)
class StaticCVaRPlan:
    """The optimal static-CVaR policy of a tabular model (Bäuerle-Ott), and its value.

    Attributes
    ----------
    value : float
        ``max_pi CVaR_alpha`` of the total return from the initial distribution.
    budget : float
        The optimal ``b`` of ``sup_b {b - E[(b - G)^+] / alpha}`` (the smallest maximiser among
        the attainable total returns: the alpha-quantile VaR of the optimal return).
    alpha : float
    levels : tuple of ndarrays
        ``levels[h]``: the attainable rewards accumulated before step h (sorted).
    actions : tuple of int ndarrays
        ``actions[h][s, i]``: the action in state s at step h after accumulating
        ``levels[h][i]``.
    """

    value: float
    budget: float
    alpha: float
    levels: tuple[np.ndarray, ...] = field(repr=False)
    actions: tuple[np.ndarray, ...] = field(repr=False)
    tol: float = field(default=0.0, repr=False)

    @property
    def horizon(self) -> int:
        return len(self.actions)

    def act(self, state: int, step: int, history_or_budget: float | Sequence | None = None
            ) -> int:
        """The optimal action in ``state`` at ``step``.

        Parameters
        ----------
        state : int
        step : int in [0, H)
        history_or_budget : float, sequence of (s, a, r) or None, default=None
            What the action depends on besides the state (Bäuerle & Ott's augmented state):
            either the **remaining budget** ``b_h = budget - (reward accumulated before
            step)`` as a float (``plan.budget`` at step 0), or the history so far as a list of
            ``(s, a, r)`` tuples, whose rewards are summed. None: nothing accumulated yet
            (the remaining budget is ``plan.budget``).

        Returns
        -------
        int
        """
        if not isinstance(step, Integral | np.integer) or not 0 <= step < self.horizon:
            raise InvalidParameterError(
                f"The 'step' of StaticCVaRPlan.act must be an int in [0, {self.horizon - 1}]. "
                f"Got {step!r} instead.")
        table = self.actions[int(step)]
        if not isinstance(state, Integral | np.integer) or not 0 <= state < table.shape[0]:
            raise InvalidParameterError(
                f"The 'state' of StaticCVaRPlan.act must be an int in [0, {table.shape[0] - 1}]. "
                f"Got {state!r} instead.")
        if history_or_budget is None:
            c = 0.0
        elif isinstance(history_or_budget, bool):
            raise InvalidParameterTypeError(
                "The 'history_or_budget' of StaticCVaRPlan.act must be the remaining budget "
                f"(a float) or a list of (s, a, r) tuples. Got {history_or_budget!r} instead.")
        elif isinstance(history_or_budget, Real | np.floating | np.integer):
            remaining = float(history_or_budget)
            if not math.isfinite(remaining):
                raise InvalidParameterError(
                    "The 'history_or_budget' of StaticCVaRPlan.act must be a finite remaining "
                    f"budget. Got {remaining!r} instead.")
            c = self.budget - remaining
        elif isinstance(history_or_budget, Sequence):
            c = float(sum(float(t[2]) for t in history_or_budget))
        else:
            raise InvalidParameterTypeError(
                "The 'history_or_budget' of StaticCVaRPlan.act must be the remaining budget "
                f"(a float) or a list of (s, a, r) tuples. Got {history_or_budget!r} instead.")
        if not math.isfinite(c):
            raise InvalidParameterError(
                "The 'history_or_budget' of StaticCVaRPlan.act must give a finite accumulated "
                f"reward. Got {c!r} instead.")
        levels = self.levels[int(step)]
        i = int(_nearest(levels, np.array([c]))[0])
        if abs(levels[i] - c) > self.tol + 4 * np.finfo(float).eps * max(1.0, abs(self.budget),
                                                                             abs(c)):
            raise InvalidParameterError(
                f"The reward accumulated before step {step}, {c!r} (remaining budget "
                f"{self.budget - c!r}), is not attainable in this model (nearest attainable: "
                f"{float(levels[i])!r}, remaining budget {self.budget - float(levels[i])!r}).")
        return int(table[int(state), i])

    def __call__(self, step: int, state: int, history: Sequence) -> int:
        """Policy form ``policy(step, state, history)`` (as static_policy_distribution takes)."""
        return self.act(state, step, history)


def _reachable(model: TabularModel) -> list[np.ndarray]:
    """``reach[h][s]``: state s can be occupied at step h (under some policy)."""
    reach = [model.initial_distribution > 0]
    for h in range(model.horizon - 1):
        reach.append(np.any(model.P[h][reach[-1]] > 0, axis=(0, 1)))
    return reach


def _attainable_levels(model: TabularModel, reach: list[np.ndarray],
                       tol: float) -> list[np.ndarray]:
    """Attainable accumulated rewards before each step 0..H (over reachable states).

    At the last step the best reward ``max_a R[H-1, s, a]`` is optimal whatever the history
    (the objective is monotone and nothing follows), so only it enters the final totals.
    """
    levels = [np.zeros(1)]
    for h in range(model.horizon):
        R = model.R[h][reach[h]]
        rewards = _unique_tol(R.max(axis=-1) if h == model.horizon - 1 else R, tol)
        levels.append(_unique_tol(levels[-1][:, None] + rewards[None, :], tol))
    return levels


def _budget_policy(model: TabularModel, budget: float, levels: list[np.ndarray],
                   reach: list[np.ndarray], alpha: float = 1.0) -> tuple[float, list[np.ndarray]]:
    """min_pi E[(b - G)^+] and its policy at one budget, by backward induction over
    (h, s, accumulated level); unreachable states are skipped (their rows stay 0). Shortfalls
    within ``TIE_TOL * alpha * scale`` tie: the value b - shortfall / alpha divides their
    difference by alpha (a tolerance of TIE_TOL * scale chose a policy 525 below the optimum
    at alpha = 1e-12)."""
    H, S = model.horizon, model.n_states
    scale = return_scale(model)
    best_last = model.R[H - 1].max(axis=-1)
    # last step: take the best reward, W_{H-1}(s, c) = (b - c - max_a R[H-1, s, a])^+
    last = levels[H][_nearest(levels[H], levels[H - 1][None, :] + best_last[:, None])]
    W = np.maximum(budget - last, 0.0)  # (S, n_{H-1})
    actions = [np.empty(0, dtype=np.intp)] * H
    actions[H - 1] = np.repeat(greedy(model.R[H - 1], scale=scale)[:, None], len(levels[H - 1]),
                               axis=1)
    for h in range(H - 2, -1, -1):
        new = np.zeros((S, len(levels[h])))
        act = np.zeros((S, len(levels[h])), dtype=np.intp)
        for s in np.flatnonzero(reach[h]):
            idx = _nearest(levels[h + 1], levels[h][None, :] + model.R[h, s][:, None])  # (A, n)
            Q = np.einsum("at,tai->ai", model.P[h, s], W[:, idx])  # (A, n_h)
            act[s] = greedy(-Q.T, tol=TIE_TOL * alpha, scale=scale)  # ties: lowest index
            new[s] = Q[act[s], np.arange(Q.shape[1])]
        W, actions[h] = new, act
    return float(W[:, 0] @ model.initial_distribution), actions  # levels[0] == [0]


def _pl_eval(x: np.ndarray, y: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A shortfall function given by its kinks (x, y): 0 left of x[0], slope 1 right of x[-1],
    linear in between."""
    return np.interp(u, x, y) + np.maximum(u - x[-1], 0.0)


def _simplify(x: np.ndarray, y: np.ndarray, slope_tol: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Drop interior points where the slope changes by ``slope_tol`` at most."""
    if len(x) < 3:
        return x, y
    slope = np.diff(y) / np.diff(x)
    keep = np.concatenate([[True], np.abs(np.diff(slope)) > slope_tol, [True]])
    return x[keep], y[keep]


def _shortfall_functions(model: TabularModel, tol: float,
                         slope_tol: float = 1e-12) -> dict[int, tuple]:
    """``w_0(s, u) = min_pi E[(u - G)^+ | s_0 = s]`` for every start state, as exact
    piecewise-linear functions of the budget u (kinks only), by backward recursion::

        w_{H-1}(s, u) = (u - max_a R_{H-1}(s, a))^+
        w_h(s, u) = min_a sum_s' P_h(s' | s, a) w_{h+1}(s', u - R_h(s, a)).

    A mixture of piecewise-linear functions has the union of their kinks; the minimum over
    actions adds the crossing points, found exactly on each linear piece. One pass gives the
    objective at every budget at once (instead of one DP per budget). A kink whose slope
    changes by ``slope_tol`` at most (a probability: the static plan passes
    ``min(1e-12, 1e-10 alpha)``, since dropping it moves the value by up to slope_tol * range
    / (4 alpha)) is dropped.
    """
    H, A = model.horizon, model.n_actions
    reach = _reachable(model)
    best_last = model.R[H - 1].max(axis=-1)
    w = {s: (np.array([best_last[s]]), np.zeros(1)) for s in np.flatnonzero(reach[H - 1])}
    for h in range(H - 2, -1, -1):
        new = {}
        for s in np.flatnonzero(reach[h]):
            succ = [np.flatnonzero(model.P[h, s, a] > 0) for a in range(A)]
            X = _unique_tol(np.concatenate([w[t][0] + model.R[h, s, a]
                                            for a in range(A) for t in succ[a]]), tol)
            Q = np.zeros((A, len(X)))
            for a in range(A):
                for t in succ[a]:
                    Q[a] += model.P[h, s, a, t] * _pl_eval(*w[t], X - model.R[h, s, a])
            cross = []
            for a in range(A):
                for b in range(a + 1, A):
                    d = Q[a] - Q[b]
                    k = np.flatnonzero(d[:-1] * d[1:] < 0)
                    cross.append(X[k] + (X[k + 1] - X[k]) * d[k] / (d[k] - d[k + 1]))
            if cross and sum(len(c) for c in cross):
                X2 = _unique_tol(np.concatenate([X, *cross]), tol)
                Q = np.stack([np.interp(X2, X, q) for q in Q])
                X = X2
            new[s] = _simplify(X, Q.min(axis=0), slope_tol)
        w = new
    return w


def static_cvar_plan(model: TabularModel, alpha: float) -> StaticCVaRPlan:
    """Optimal static CVaR_alpha of the total return and its (history-dependent) policy.

    Parameters
    ----------
    model : TabularModel
    alpha : float in (0, 1]
        Lower-tail fraction (alpha = 1 is the mean).

    Returns
    -------
    StaticCVaRPlan
        ``plan.value``, ``plan.budget``, ``plan.act(state, step, history_or_budget)`` (remaining budget or history);
        the plan is also a callable ``plan(step, state, history)``.

    References
    ----------
    Bäuerle & Ott (2011), Theorem 1; Rockafellar & Uryasev (2000).
    """
    owner = "static_cvar_plan"
    model = as_tabular_model(model, owner)
    validate_parameter("alpha", alpha, [Interval(Real, 0, 1, closed="right")], owner)
    alpha = float(alpha)
    tol = _scale_tol(model)
    reach = _reachable(model)
    levels = _attainable_levels(model, reach, tol)
    # every budget at once: f(b) = b - E_{s0}[w_0(s0, b)] / alpha at each attainable total
    w0 = _shortfall_functions(model, tol, min(1e-12, 1e-10 * alpha))
    candidates = levels[-1]
    shortfall = sum(model.initial_distribution[s] * _pl_eval(*w0[s], candidates) for s in w0)
    f = candidates - shortfall / alpha
    best_value = float(f.max())
    # among (near-)maximisers keep the smallest budget: the alpha-quantile of the optimum
    best_budget = float(candidates[f >= best_value - tol].min())
    objective, actions = _budget_policy(model, best_budget, levels, reach, alpha)
    value = best_budget - objective / alpha
    return StaticCVaRPlan(value=value, budget=best_budget, alpha=alpha,
                          levels=tuple(levels[:-1]), actions=tuple(actions), tol=tol)
