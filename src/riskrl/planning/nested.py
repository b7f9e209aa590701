"""Exact nested (iterated) risk planning on known tabular models.

For a risk measure rho (coherent for the theory; any riskrl measure computes), the nested
value of a finite-horizon MDP is defined backwards, with 0-based steps::

    Q_h(s, a) = R_h(s, a) + rho_{s' ~ P_h(. | s, a)}( V_{h+1}(s') ),   V_H = 0,
    V_h(s)    = max_a Q_h(s, a)                        (optimal)
    V_h(s)    = Q_h(s, pi_h(s))                        (a Markov policy pi)

Each step is one vectorised call ``rho(V_{h+1} broadcast to (S, A, S), weights=P[h])``: the
next-state distribution is weighted by P, and atoms of zero probability are outside the
support. For coherent rho the optimum over all history-dependent policies is attained by a
deterministic Markov policy (Chu & Zhang 2014; Bäuerle & Glauner 2022), the greedy one.

References
----------
Du, Wang, Huang. Provably Efficient Risk-Sensitive Reinforcement Learning: Iterated CVaR and
Worst Path. ICLR 2023, arXiv:2206.02678, Eq. (ii) (the Bellman optimality equation).
Ruszczyński. Risk-averse dynamic programming for Markov decision processes. Math. Program.
125, 2010.
Lam, Verma, Low, Jaillet. Risk-Aware RL with Coherent Risk Measures and Non-Linear Function
Approximation. ICLR 2023 (the nested objective of RA-UCB).
"""

from __future__ import annotations

from numbers import Real
from typing import Any

import numpy as np

from riskrl._validation import Interval, StrOptions, validate_parameter
from riskrl.envs.tabular import TabularModel, as_tabular_model
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

__all__ = ["nested_value_iteration", "nested_policy_value", "policies_differ", "greedy"]

TIE_TOL = 1e-10
"""Actions whose Q is within ``TIE_TOL * max(scale, |max Q|)`` of the best count as ties, with
``scale`` the model's return scale ``H max |R|`` (1 by default); ties go to the lowest action
index."""


def return_scale(model: TabularModel) -> float:
    """``H * max |R|``: the magnitude of every return, which the planners' tolerances are
    relative to (so that a model's rewards in units of 1e-11 or 1e6 plan alike)."""
    return float(model.horizon * np.abs(model.R).max())


def _as_risk(risk: Any, owner: str):
    from riskrl.risk import risk_measure

    if isinstance(risk, str):
        return risk_measure(risk)
    if not callable(risk):
        raise InvalidParameterTypeError(
            f"The 'risk' parameter of {owner} must be a riskrl.risk measure (e.g. CVaR(0.1)) or "
            f"its string form (e.g. 'cvar:0.1'). Got {risk!r} instead."
        )
    return risk


def greedy(Q: np.ndarray, tol: float = TIE_TOL, scale: float = 1.0) -> np.ndarray:
    """Greedy actions along the last axis of ``Q``, ties (within ``tol * max(scale, |max Q|)``)
    broken by the lowest action index.

    Parameters
    ----------
    Q : ndarray of shape (..., A)
    tol : float, default=1e-10
    scale : float >= 0, default=1.0
        The magnitude of the values (the planners pass :func:`return_scale`): below it the
        tolerance is absolute, so that rounding noise around Q = 0 is a tie.

    Returns
    -------
    int ndarray of shape (...)
    """
    best = Q.max(axis=-1, keepdims=True)
    near = Q >= best - tol * np.maximum(scale, np.abs(best))
    return np.argmax(near, axis=-1)


def check_markov_policy(policy: Any, model: TabularModel, owner: str) -> np.ndarray:
    """Validate a deterministic Markov policy: an int array of shape (H, S) in [0, A)."""
    H, S, A = model.horizon, model.n_states, model.n_actions
    if callable(policy):  # a HistoryPolicy (agent.policy() of the preference learners)
        raise InvalidParameterTypeError(
            f"The 'policy' parameter of {owner} must be a Markov policy, an int array of shape "
            f"({H}, {S}). Got {type(policy).__name__}, a history-dependent policy: evaluate "
            "it with riskrl.planning.static_policy_distribution (static risk) or "
            "riskrl.planning.trajectory.trajectory_policy_value(model, w, embedding, policy, "
            "objective='nested', alpha=...) (nested CVaR).")
    pi = np.asarray(policy)
    if pi.shape != (H, S) or not np.issubdtype(pi.dtype, np.integer):
        raise InvalidParameterTypeError(
            f"The 'policy' parameter of {owner} must be an int array of shape ({H}, {S}) (one "
            f"action per step and state). Got dtype {pi.dtype} and shape {pi.shape!r} instead."
        )
    if np.any((pi < 0) | (pi >= A)):
        raise InvalidParameterError(
            f"The 'policy' parameter of {owner} must take values in [0, {A - 1}]. Got "
            f"{pi[(pi < 0) | (pi >= A)][0]!r} instead."
        )
    return pi.astype(np.intp)


def nested_value_iteration(model: TabularModel, risk: Any,
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Optimal nested-risk values and the greedy Markov policy, by backward induction.

    Parameters
    ----------
    model : TabularModel
    risk : riskrl.risk measure or str
        E.g. ``CVaR(0.1)``, ``Expectation()``, ``"evar:0.05"``; called as
        ``risk(values, weights=P[h])`` on arrays of shape (S, A, S).

    Returns
    -------
    Q : ndarray of shape (H, S, A)
        ``Q[h, s, a] = R[h, s, a] + risk_{s' ~ P[h, s, a]}(V[h + 1, s'])``.
    V : ndarray of shape (H + 1, S)
        ``V[h, s] = Q[h, s, policy[h, s]]`` (``max_a Q[h, s]`` up to ``TIE_TOL`` times
        :func:`return_scale`), ``V[H] = 0``.
    policy : int ndarray of shape (H, S)
        Greedy in Q, ties broken by the lowest action index (see ``TIE_TOL``).

    References
    ----------
    Du, Wang, Huang, ICLR 2023, Eq. (ii); RA-UCB (Lam et al., ICLR 2023), the nested Bellman
    equation Q_h = r_h + rho(V_{h+1}).
    """
    owner = "nested_value_iteration"
    model = as_tabular_model(model, owner)
    rho = _as_risk(risk, owner)
    H, S, A = model.horizon, model.n_states, model.n_actions
    Q = np.empty((H, S, A))
    V = np.zeros((H + 1, S))
    policy = np.empty((H, S), dtype=np.intp)
    scale = return_scale(model)
    for h in range(H - 1, -1, -1):
        values = np.broadcast_to(V[h + 1], (S, A, S))
        Q[h] = model.R[h] + np.asarray(rho(values, weights=model.P[h]), dtype=np.float64)
        policy[h] = greedy(Q[h], scale=scale)
        V[h] = Q[h, np.arange(S), policy[h]]
    return Q, V, policy


def nested_policy_value(model: TabularModel, risk: Any, policy: Any) -> np.ndarray:
    """Nested-risk value of a deterministic Markov policy.

    Parameters
    ----------
    model : TabularModel
    risk : riskrl.risk measure or str
    policy : int array-like of shape (H, S)
        ``policy[h, s]`` is the action in state ``s`` at step ``h``.

    Returns
    -------
    V : ndarray of shape (H + 1, S)
        ``V[h, s] = R[h, s, pi] + risk_{s' ~ P[h, s, pi]}(V[h + 1, s'])`` with
        ``pi = policy[h, s]``, ``V[H] = 0``.
    """
    owner = "nested_policy_value"
    model = as_tabular_model(model, owner)
    rho = _as_risk(risk, owner)
    pi = check_markov_policy(policy, model, owner)
    H, S = model.horizon, model.n_states
    states = np.arange(S)
    V = np.zeros((H + 1, S))
    for h in range(H - 1, -1, -1):
        a = pi[h]
        values = np.broadcast_to(V[h + 1], (S, S))
        V[h] = model.R[h, states, a] + np.asarray(rho(values, weights=model.P[h, states, a]))
    return V


def policies_differ(model: TabularModel, alpha: float, objective: str = "nested",
                    criterion: str = "value", tol: float = 1e-9) -> bool:
    """Whether the mean-optimal and the CVaR_alpha-optimal policies differ.

    Experiments on random models report the fraction of models where this is True: a
    comparison of risk-aware and risk-neutral learners only says something there. The
    mean-optimal policy ``pi_mean`` is the greedy one of :func:`nested_value_iteration` with
    ``Expectation`` (ties to the lowest action); "start states" are those of positive initial
    probability.

    Criteria:

    - ``"value"`` (default): ``pi_mean`` is strictly CVaR-suboptimal, i.e. a risk-neutral
      learner that finds it suffers regret under the CVaR objective. Nested: its nested
      CVaR_alpha value is below ``V*_0(s)`` by more than ``tol * max(1, |V*_0(s)|)`` in some
      start state. Static: the CVaR_alpha of its total return is below
      ``static_cvar_plan(model, alpha).value`` by more than the same tolerance. Greedy tables
      that differ only where it cannot matter (unreachable states, states outside every
      alpha-tail, tied actions) do not count.
    - ``"start_action"``: the optimal first action differs in some start state (nested: the
      greedy CVaR action at step 0; static: ``plan.act(s, 0)``). Coarser: it ignores
      later steps.

    Measured on ``random_mdp(4, 3, 6, seed)``, seeds 0-199, nested CVaR_0.1: plain models
    differ in 67% of seeds by ``"value"`` (median relative gap 0.6%) and in 15% by
    ``"start_action"``; with ``plant_risky_action=True`` in 100% and 66%.

    Parameters
    ----------
    model : TabularModel
    alpha : float in (0, 1]
    objective : {"nested", "static"}, default="nested"
        ``"static"`` is exact but exponential in H (small models only).
    criterion : {"value", "start_action"}, default="value"
    tol : float >= 0, default=1e-9

    Returns
    -------
    bool
    """
    from riskrl.risk import CVaR, Expectation

    owner = "policies_differ"
    model = as_tabular_model(model, owner)
    validate_parameter("objective", objective, [StrOptions({"nested", "static"})], owner)
    validate_parameter("criterion", criterion, [StrOptions({"value", "start_action"})], owner)
    validate_parameter("tol", tol, [Interval(Real, 0, None, closed="left")], owner)
    rho = CVaR(alpha)
    _, _, pi_mean = nested_value_iteration(model, Expectation())
    starts = np.flatnonzero(model.initial_distribution > 0)
    if objective == "nested":
        _, V_star, pi_risk = nested_value_iteration(model, rho)
        if criterion == "start_action":
            return bool(np.any(pi_mean[0, starts] != pi_risk[0, starts]))
        V_mean = nested_policy_value(model, rho, pi_mean)
        gap = V_star[0, starts] - V_mean[0, starts]
        return bool(np.any(gap > tol * np.maximum(1.0, np.abs(V_star[0, starts]))))
    from riskrl.planning.static import static_cvar_plan, static_policy_distribution

    plan = static_cvar_plan(model, alpha)
    if criterion == "start_action":
        return any(plan.act(int(s), 0) != pi_mean[0, s] for s in starts)
    values, probs = static_policy_distribution(model, pi_mean)
    return bool(plan.value - float(rho(values, weights=probs)) > tol * max(1.0, abs(plan.value)))
