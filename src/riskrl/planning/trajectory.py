"""Exact planners for trajectory-level rewards r(xi) = <w, phi(xi)> (RA-PbRL, tabular).

With a reward of the whole trajectory the optimal policy is history-dependent. Both of
RA-PbRL's objectives are solved exactly over the *history tree*, level by level with NumPy:

- nested (iterated) risk, Eq. 4: V_H(xi) = r(xi), V_h(xi_h) = max_a rho_{s'}(V_{h+1}(xi_h, a,
  s')), rho any coherent measure of :mod:`riskrl.risk` (CVaR_alpha by default); the value of
  a random start state is rho over the initial distribution (for a fixed start, V_0(s_0));
- static (accumulated) CVaR, Eq. 6: max_pi CVaR_alpha(r(xi)) = max_b {b - min_pi E[(b -
  r(xi))^+] / alpha}, exactly (branch and bound over the attainable rewards b, see
  :mod:`riskrl.planning._traj_engine`).

Sufficient statistics. Histories with the same current state and the same embedding
statistic have the same future (see :mod:`riskrl.preferences`): for visit counts the count
vector so far, for capped counts the capped vector. Merging them turns the (SA)^H = 3e6
histories of S = 4, A = 3, H = 6 into 12,376 leaves (visit counts) or 2,509 (indicators of
(s, a): the non-empty sets of at most 6 of the 12 cells). Policies (:class:`HistoryPolicy`)
act on (step, statistic, state), which loses nothing: an optimal policy exists among them.

With per-step rewards (``visit_count_embedding(model, per_step=True)`` and ``w = R``) both
objectives agree with the per-step planners of :mod:`riskrl.planning` (RA-PbRL Lemmas 3.6 and
3.7: translation invariance carries the rewards collected so far through every rho).

References
----------
Zhao, Aguilar Escamilla, Lu, Wang. RA-PbRL: Provably Efficient Risk-Aware Preference-Based
Reinforcement Learning. NeurIPS 2024, arXiv:2410.23569, Eq. 4 (nested), Eq. 6 (static),
Lemmas 3.6-3.7, App. F (the augmented state).
Bäuerle, Ott. Markov decision processes with average-value-at-risk criteria. Math. Methods
Oper. Res. 74, 2011.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from numbers import Integral, Real
from typing import Any

import numpy as np

from riskrl._validation import (
    Interval,
    StrOptions,
    check_random_state,
    check_state,
    check_step,
    validate_parameter,
)
from riskrl.envs.tabular import TabularModel, as_tabular_model
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError
from riskrl.planning._traj_engine import (
    eval_nested,
    eval_shortfall,
    leaf_distribution,
    maximize_budget,
    solve_nested,
    solve_shortfall,
)
from riskrl.planning._traj_tree import (
    HistoryTree,
    PolicyDAG,
    build_history_tree,
    cvar_of_atoms,
    restrict_to_policy,
)

__all__ = [
    "HistoryPolicy",
    "TrajectoryPlan",
    "HistoryTree",
    "build_history_tree",
    "nested_trajectory_plan",
    "static_trajectory_plan",
    "nested_trajectory_value",
    "static_trajectory_value",
    "trajectory_policy_value",
    "trajectory_policies_differ",
    "trajectory_return_distribution",
    "sample_trajectories",
    "uniform_policy_value",
]


# ------------------------------------------------------------------------------ policies
class HistoryPolicy:
    """A deterministic history-dependent policy acting on (step, statistic, state).

    Parameters
    ----------
    tree : HistoryTree
    actions : sequence of H int arrays of shape (n_h, S)
        ``actions[h][i, s]``: the action at step h in state s after histories of statistic i.

    Notes
    -----
    Called as ``policy(step, state, history)`` (the form :func:`riskrl.planning.
    static_policy_distribution` takes) with ``history`` the list of the ``step`` earlier
    ``(s, a)`` or ``(s, a, r)`` tuples, or a :class:`riskrl.preferences.Trajectory` (its first
    ``step`` pairs are used). ``act(state, step, history)`` is the same.
    """

    def __init__(self, tree: HistoryTree, actions: Any):
        acts = tuple(np.asarray(a, dtype=np.intp) for a in actions)
        if len(acts) != tree.horizon or any(
                a.shape != (tree.n_nodes(h), tree.n_states) for h, a in enumerate(acts)):
            raise InvalidParameterError(
                "HistoryPolicy needs one (n_h, S) action table per step of the tree.")
        n_act = tree.n_actions
        if any(a.size and (a.min() < 0 or a.max() >= n_act) for a in acts):
            raise InvalidParameterError(  # (-1 would index the last action silently)
                f"HistoryPolicy's action tables must hold actions in [0, {n_act - 1}].")
        for a in acts:
            a.setflags(write=False)
        self.tree = tree
        self.actions = acts
        self._dags: dict[tuple, PolicyDAG] = {}

    @classmethod
    def from_markov(cls, tree: HistoryTree, policy: Any) -> HistoryPolicy:
        """The history policy that plays the Markov table ``policy[h, s]`` (H, S)."""
        pi = np.asarray(policy)
        return cls(tree, [np.broadcast_to(pi[h], (tree.n_nodes(h), tree.n_states))
                          for h in range(tree.horizon)])

    @property
    def horizon(self) -> int:
        return self.tree.horizon

    def dag(self, start_states: np.ndarray | None = None) -> PolicyDAG:
        key = None if start_states is None else tuple(np.asarray(start_states).tolist())
        if key not in self._dags:
            self._dags[key] = restrict_to_policy(self.tree, self.actions, start_states)
        return self._dags[key]

    def key(self, start_states: np.ndarray | None = None) -> bytes:
        """Identity of the policy on the histories it can reach (for de-duplication)."""
        dag = self.dag(start_states)
        starts = np.arange(self.tree.n_states) if start_states is None else start_states
        parts = [dag.actions[0][:, starts].tobytes()]
        parts += [a.tobytes() for a in dag.actions[1:]]
        return b"|".join(parts)

    def _stat_index(self, step: int, history: Any) -> int:
        emb = self.tree.embedding
        if step == 0:
            return 0
        pairs = _history_pairs(history, step)
        states = np.array([[p[0] for p in pairs]], dtype=np.int64)
        actions = np.array([[p[1] for p in pairs]], dtype=np.int64)
        stat = emb.stats_of(states, actions)
        idx = int(self.tree.lookup(step, stat)[0])
        if idx < 0:
            raise InvalidParameterError(
                f"The history given to HistoryPolicy at step {step} is not in the tree.")
        return idx

    def act(self, state: int, step: int, history: Any = ()) -> int:
        step = check_step(step, self.horizon, "HistoryPolicy.act")  # (1.7 or True: refused)
        state = check_state(state, self.tree.n_states, "HistoryPolicy.act")
        return int(self.actions[step][self._stat_index(step, history), state])

    def __call__(self, step: int, state: int, history: Any = ()) -> int:
        return self.act(state, step, history)

    def __repr__(self) -> str:
        return f"HistoryPolicy(horizon={self.horizon}, nodes={self.tree.size})"


def _history_pairs(history: Any, step: int) -> list[tuple[int, int]]:
    if hasattr(history, "states") and hasattr(history, "actions"):
        pairs = list(zip(np.asarray(history.states)[:step].tolist(),
                         np.asarray(history.actions)[:step].tolist()))
    else:
        pairs = [(int(t[0]), int(t[1])) for t in history]
    if len(pairs) != step:
        raise InvalidParameterError(
            f"HistoryPolicy at step {step} needs the {step} earlier (state, action) pairs. Got "
            f"{len(pairs)}.")
    return pairs


@dataclass
class TrajectoryPlan:
    """Result of a trajectory-level planner.

    Attributes
    ----------
    value : float
        Optimal objective value from the initial distribution.
    policy : HistoryPolicy
        An optimal deterministic history-dependent policy.
    objective : {"nested", "static"}
    risk : Any
        The risk measure (nested) or alpha (static).
    budget : float or None
        Static only: the optimal b of max_b {b - E[(b - r)^+]/alpha} (a VaR_alpha of the
        optimal policy's reward).
    n_evaluated : int
        Static only: the number of budgets b evaluated by the branch and bound.
    """

    value: float
    policy: HistoryPolicy
    objective: str
    risk: Any
    budget: float | None = None
    n_evaluated: int = 0
    info: dict = field(default_factory=dict)

    def __call__(self, step: int, state: int, history: Any = ()) -> int:
        return self.policy(step, state, history)

    def act(self, state: int, step: int, history: Any = ()) -> int:
        return self.policy.act(state, step, history)


# ---------------------------------------------------------------------------- validation
def _check_risk(risk: Any, owner: str) -> Any:
    if isinstance(risk, str):
        from riskrl.risk import risk_measure

        return risk_measure(risk)
    if isinstance(risk, Real) and not isinstance(risk, bool):
        validate_parameter("risk", risk, [Interval(Real, 0, 1, closed="right")], owner)
        return float(risk)
    if not callable(risk):
        raise InvalidParameterTypeError(
            f"The 'risk' parameter of {owner} must be a CVaR level alpha in (0, 1], a riskrl.risk"
            f" measure or its string form ('cvar:0.1'). Got {risk!r} instead.")
    return risk


def _check_alpha(alpha: Any, owner: str) -> float:
    validate_parameter("alpha", alpha, [Interval(Real, 0, 1, closed="right")], owner)
    return float(alpha)


def check_model_dims(obj: Any, model: TabularModel, name: str, owner: str) -> None:
    """``obj`` (an embedding or a history tree) has the model's (S, A, H), else an error
    naming ``name``."""
    dims = (obj.n_states, obj.n_actions, obj.horizon)
    if dims != (model.n_states, model.n_actions, model.horizon):
        raise InvalidParameterError(
            f"The {name!r} of {owner} was built for (S, A, H) = {dims}; the model has "
            f"({model.n_states}, {model.n_actions}, {model.horizon}).")


def _setup(model: Any, w: Any, embedding: Any, owner: str):
    model = as_tabular_model(model, owner)
    from riskrl.preferences._embeddings import check_embedding

    check_embedding(embedding, owner)
    check_model_dims(embedding, model, "embedding", owner)
    w = np.asarray(w, dtype=np.float64)
    if w.ndim != 1 or w.shape[0] != embedding.dim or not np.all(np.isfinite(w)):
        got = (f"shape {w.shape!r}" if w.ndim != 1 or w.shape[0] != embedding.dim else
               f"{int((~np.isfinite(w)).sum())} non-finite entries")
        raise InvalidParameterError(
            f"The 'w' parameter of {owner} must be a finite array of the embedding's dimension "
            f"{embedding.dim}. Got {got}.")
    tree = build_history_tree(embedding)
    return model, w, tree


def _as_history_policy(policy: Any, tree: HistoryTree, owner: str) -> HistoryPolicy:
    if isinstance(policy, TrajectoryPlan):
        policy = policy.policy
    if isinstance(policy, HistoryPolicy):
        if policy.tree is not tree:
            raise InvalidParameterError(
                f"The 'policy' given to {owner} was built for another embedding's tree.")
        return policy
    arr = np.asarray(policy) if not callable(policy) else None
    if arr is not None and arr.shape == (tree.horizon, tree.n_states) and np.issubdtype(
            arr.dtype, np.integer):
        if arr.min() < 0 or arr.max() >= tree.n_actions:
            raise InvalidParameterError(
                f"The 'policy' of {owner} must take actions in [0, {tree.n_actions - 1}].")
        return HistoryPolicy.from_markov(tree, arr)
    raise InvalidParameterTypeError(
        f"The 'policy' parameter of {owner} must be a HistoryPolicy (or TrajectoryPlan) of the "
        f"same embedding, or a Markov int array of shape ({tree.horizon}, {tree.n_states}). "
        f"Got {type(policy).__name__}.")


def _starts(model: TabularModel) -> np.ndarray:
    return np.nonzero(model.initial_distribution > 0)[0]


# ------------------------------------------------------------------------------ planners
def nested_trajectory_plan(model: TabularModel, w: Any, embedding: Any,
                           risk: Any = 0.1) -> TrajectoryPlan:
    """Optimal nested-risk value and policy of the trajectory reward <w, phi(xi)> (Eq. 4).

    Parameters
    ----------
    model : TabularModel
    w : array-like of shape (embedding.dim,)
    embedding : riskrl.preferences embedding
    risk : float in (0, 1], riskrl.risk measure or str, default=0.1
        A float is CVaR_alpha (1 = the mean).

    Returns
    -------
    TrajectoryPlan

    References
    ----------
    RA-PbRL (arXiv:2410.23569), Eq. 4; Lemma 3.6 (per-step rewards: the usual nested value).
    """
    owner = "nested_trajectory_plan"
    model, w, tree = _setup(model, w, embedding, owner)
    rho = _check_risk(risk, owner)
    leaf = (tree.leaf_features @ w)[None, :]
    value, actions = solve_nested(tree, model.P, model.initial_distribution, leaf, rho)
    policy = HistoryPolicy(tree, [a[0] for a in actions])
    return TrajectoryPlan(float(value[0]), policy, "nested", rho)


def static_trajectory_plan(model: TabularModel, w: Any, embedding: Any,
                           alpha: float = 0.1) -> TrajectoryPlan:
    """Optimal static CVaR_alpha of the trajectory reward and its policy (Eq. 6), exactly.

    Parameters
    ----------
    model : TabularModel
    w : array-like of shape (embedding.dim,)
    embedding : riskrl.preferences embedding
    alpha : float in (0, 1], default=0.1

    Returns
    -------
    TrajectoryPlan
        ``value`` = max_pi CVaR_alpha(<w, phi(xi)>), ``budget`` the optimal b.

    References
    ----------
    RA-PbRL (arXiv:2410.23569), Eq. 6 and Lemma 3.7; Bäuerle & Ott (2011), Theorem 1.
    """
    owner = "static_trajectory_plan"
    model, w, tree = _setup(model, w, embedding, owner)
    alpha = _check_alpha(alpha, owner)
    return _static_plan(tree, model.P, model.initial_distribution, w, alpha)


def _static_plan(tree: HistoryTree, P: np.ndarray, mu: np.ndarray, w: np.ndarray, alpha: float,
                 radius: np.ndarray | None = None, sense: int = 0,
                 max_rounds: int | None = None, start_budget: float | None = None,
                 ) -> TrajectoryPlan:
    rewards = tree.leaf_features @ w
    if alpha >= 1.0:
        value, actions = solve_nested(tree, P, mu, rewards[None, :], 1.0, radius, sense)
        return TrajectoryPlan(float(value[0]), HistoryPolicy(tree, [a[0] for a in actions]),
                              "static", 1.0, None, 0)
    cands = np.unique(rewards)

    def F(b: np.ndarray) -> np.ndarray:
        return b - solve_shortfall(tree, P, mu, rewards, b, radius, sense,
                                   alpha=alpha) / alpha

    if start_budget is None and (radius is None or sense == 0):
        # Warm start: a local search alternating budget and policy from the mean optimum
        # finds a near-optimal b, so that the branch and bound mostly certifies.
        from riskrl.planning._traj_engine import alternating_budget

        _, acts = solve_nested(tree, P, mu, rewards[None, :], 1.0)
        kernels = [np.broadcast_to(P[h], (tree.n_nodes(h),) + P[h].shape)
                   for h in range(tree.horizon)]
        start_budget = alternating_budget(tree, mu, rewards, alpha, kernels,
                                          [a[0] for a in acts], max_iter=4)[2]
    start = None
    if start_budget is not None:
        i = int(np.clip(np.searchsorted(cands, start_budget), 0, cands.size - 1))
        start = np.arange(max(0, i - 2), min(cands.size, i + 3))
    value, b, n_eval = maximize_budget(F, cands, alpha, max_rounds=max_rounds, start=start)
    _, actions = solve_shortfall(tree, P, mu, rewards, np.array([b]), radius, sense,
                                 return_actions=True, alpha=alpha)
    return TrajectoryPlan(value, HistoryPolicy(tree, [a[0] for a in actions]), "static", alpha,
                          b, n_eval)


# ---------------------------------------------------------------------------- evaluation
def nested_trajectory_value(model: TabularModel, w: Any, embedding: Any, policy: Any,
                            risk: Any = 0.1) -> float:
    """Nested-risk value (Eq. 4 with the policy's actions) of a history policy."""
    owner = "nested_trajectory_value"
    model, w, tree = _setup(model, w, embedding, owner)
    rho = _check_risk(risk, owner)
    pol = _as_history_policy(policy, tree, owner)
    dag = pol.dag(_starts(model))
    leaf = (dag.leaf_features @ w)[None, :]
    return float(eval_nested(dag, model.P, model.initial_distribution, leaf, rho)[0])


def trajectory_return_distribution(model: TabularModel, w: Any, embedding: Any,
                                   policy: Any) -> tuple[np.ndarray, np.ndarray]:
    """Exact distribution of r(xi) = <w, phi(xi)> under a history policy.

    Returns
    -------
    values : ndarray (n,)
        Sorted distinct rewards of positive probability.
    probs : ndarray (n,)
    """
    owner = "trajectory_return_distribution"
    model, w, tree = _setup(model, w, embedding, owner)
    pol = _as_history_policy(policy, tree, owner)
    dag = pol.dag(_starts(model))
    probs = leaf_distribution(dag, model.P, model.initial_distribution)
    values = dag.leaf_features @ w
    keep = probs > 0
    uniq, inv = np.unique(values[keep], return_inverse=True)
    return uniq, np.bincount(inv.ravel(), weights=probs[keep], minlength=uniq.size)


def static_trajectory_value(model: TabularModel, w: Any, embedding: Any, policy: Any,
                            alpha: float = 0.1) -> float:
    """Static CVaR_alpha of r(xi) under a history policy (from its exact distribution)."""
    owner = "static_trajectory_value"
    alpha = _check_alpha(alpha, owner)
    values, probs = trajectory_return_distribution(model, w, embedding, policy)
    return float(cvar_of_atoms(values, probs, alpha))


def trajectory_policy_value(model: TabularModel, w: Any, embedding: Any, policy: Any,
                            objective: str = "static", alpha: float = 0.1) -> float:
    """``static_trajectory_value`` or ``nested_trajectory_value`` (CVaR_alpha) by name."""
    validate_parameter("objective", objective, [StrOptions({"static", "nested"})],
                       "trajectory_policy_value")
    if objective == "static":
        return static_trajectory_value(model, w, embedding, policy, alpha)
    return nested_trajectory_value(model, w, embedding, policy, _check_alpha(
        alpha, "trajectory_policy_value"))


def trajectory_policies_differ(model: TabularModel, w: Any, embedding: Any, alpha: float,
                               objective: str = "static", tol: float = 1e-9) -> bool:
    """Whether the mean-optimal policy of the trajectory reward <w, phi(xi)> is strictly
    CVaR_alpha-suboptimal (static or nested): the trajectory-reward form of
    :func:`riskrl.planning.nested.policies_differ`'s ``"value"`` criterion (the mean-optimal
    policy from :func:`nested_trajectory_plan` with alpha = 1; below the optimum by more than
    ``tol * max(1, |optimum|)``)."""
    validate_parameter("objective", objective, [StrOptions({"static", "nested"})],
                       "trajectory_policies_differ")
    mean_policy = nested_trajectory_plan(model, w, embedding, 1.0).policy
    plan = (static_trajectory_plan if objective == "static" else nested_trajectory_plan)(
        model, w, embedding, alpha)
    v = trajectory_policy_value(model, w, embedding, mean_policy, objective, alpha)
    return bool(plan.value - v > tol * max(1.0, abs(plan.value)))


def relaxed_policy_bound(tree: HistoryTree, P: np.ndarray, mu: np.ndarray, w: np.ndarray,
                         policy: HistoryPolicy, objective: str, alpha: float,
                         radius: np.ndarray, sense: int, n_points: int = 8) -> float:
    """A valid one-pass bound of the relaxed value (upper for ``sense=+1``, lower for -1).

    Nested: the exact relaxed value. Static: ``budget_bounds`` on the policy's rewards (the
    upper bound covers every budget by the Lipschitz argument; the lower bound is attained
    at one of the evaluated budgets, and min_P max_b >= max_b min_P).
    """
    from riskrl.planning._traj_engine import budget_bounds, var_of_atoms

    dag = policy.dag(np.nonzero(mu > 0)[0])
    rewards = dag.leaf_features @ w
    if objective == "nested" or alpha >= 1.0:
        return float(eval_nested(dag, P, mu, rewards[None, :], alpha, radius, sense)[0])
    cands = np.unique(rewards)
    b0 = var_of_atoms(rewards, leaf_distribution(dag, P, mu), alpha)
    extra = np.array([np.searchsorted(cands, b0)])

    def F(b: np.ndarray) -> np.ndarray:
        return b - eval_shortfall(dag, P, mu, rewards, b, radius, sense) / alpha

    lo, ub = budget_bounds(F, cands, alpha, n_points, extra)
    return ub if sense > 0 else lo


def relaxed_policy_value(tree: HistoryTree, P: np.ndarray, mu: np.ndarray, w: np.ndarray,
                         policy: HistoryPolicy, objective: str, alpha: float,
                         radius: np.ndarray | None, sense: int) -> float:
    """Value of a policy at the optimistic/pessimistic per-node extreme of L1 balls (exact)."""
    dag = policy.dag(np.nonzero(mu > 0)[0])
    rewards = dag.leaf_features @ w
    if objective == "nested" or alpha >= 1.0:
        return float(eval_nested(dag, P, mu, rewards[None, :], alpha, radius, sense)[0])
    if radius is None or sense == 0:
        probs = leaf_distribution(dag, P, mu)
        order = np.argsort(rewards, kind="stable")
        return float(cvar_of_atoms(rewards[order], probs[order], alpha))
    cands = np.unique(rewards)

    def F(b: np.ndarray) -> np.ndarray:
        return b - eval_shortfall(dag, P, mu, rewards, b, radius, sense) / alpha

    return maximize_budget(F, cands, alpha)[0]


# ------------------------------------------------------------------------------ sampling
def sample_trajectories(model: TabularModel, policy: HistoryPolicy, n: int,
                        rng: np.random.Generator | int | None) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``n`` independent episodes of a history policy (vectorised over episodes);
    ``policy`` may be a TrajectoryPlan, ``rng`` a Generator or a seed.

    Returns
    -------
    states : int64 ndarray (n, H + 1)
    actions : int64 ndarray (n, H)
    """
    owner = "sample_trajectories"
    model = as_tabular_model(model, owner)
    if isinstance(policy, TrajectoryPlan):
        policy = policy.policy
    if not isinstance(policy, HistoryPolicy):
        raise InvalidParameterTypeError(
            f"The 'policy' parameter of {owner} must be a HistoryPolicy or TrajectoryPlan. "
            f"Got {type(policy).__name__}.")
    tree = policy.tree
    check_model_dims(tree, model, "policy", owner)
    validate_parameter("n", n, [Interval(Integral, 1, None)], owner)
    rng = check_random_state(rng, "rng")
    H = tree.horizon
    states = np.empty((n, H + 1), dtype=np.int64)
    actions = np.empty((n, H), dtype=np.int64)
    s = model.sample_initial(rng, size=n)
    node = np.zeros(n, dtype=np.intp)
    for h in range(H):
        a = policy.actions[h][node, s]
        states[:, h], actions[:, h] = s, a
        node = tree.child[h][node, s, a]
        s = model.sample_next(h, s, a, rng)
    states[:, H] = s
    return states, actions


def uniform_policy_value(model: TabularModel, w: Any, embedding: Any,
                         objective: str = "static", alpha: float = 0.1) -> float:
    """Value of the uniformly random policy (every action with probability 1/A).

    Static: CVaR_alpha of r(xi) under the mixture of all action sequences. Nested: the
    risk measure is applied at every node to the joint law of (action, next state),
    V_h(xi_h) = CVaR_{(a, s') ~ U(A) x P_h(.|s_h, a)} V_{h+1}(xi_h, a, s').
    """
    from riskrl._validation import StrOptions

    owner = "uniform_policy_value"
    validate_parameter("objective", objective, [StrOptions({"static", "nested"})], owner)
    alpha = _check_alpha(alpha, owner)
    model, w, tree = _setup(model, w, embedding, owner)
    S, A, P, mu = tree.n_states, tree.n_actions, model.P, model.initial_distribution
    rewards = tree.leaf_features @ w
    if objective == "nested":
        V = np.broadcast_to(rewards[:, None], (rewards.size, S))
        for h in range(tree.horizon - 1, -1, -1):
            Vc = V[tree.child[h]].reshape(tree.n_nodes(h), S, A * S)
            p = np.broadcast_to((P[h] / A).reshape(S, A * S), Vc.shape)
            order = np.argsort(Vc, axis=-1, kind="stable")
            V = cvar_of_atoms(np.take_along_axis(Vc, order, -1),
                              np.take_along_axis(p, order, -1), alpha)
        order = np.argsort(V[0], kind="stable")
        return float(cvar_of_atoms(V[0][order], mu[order], alpha))
    mass = np.asarray(mu, dtype=np.float64)[None, :]
    for h in range(tree.horizon):
        contrib = (mass[:, :, None, None] * P[h][None] / A).reshape(-1, S)  # (n_h*S*A, S')
        flat = tree.child[h].ravel()
        mass = np.stack([np.bincount(flat, weights=contrib[:, s2],
                                     minlength=tree.n_nodes(h + 1)) for s2 in range(S)], 1)
    probs = mass.sum(1)
    order = np.argsort(rewards, kind="stable")
    return float(cvar_of_atoms(rewards[order], probs[order], alpha))
