"""ICVaR-RM: optimistic value iteration for the iterated (nested) CVaR objective, tabular.

Du, Wang and Huang's regret-minimisation algorithm for Iterated CVaR RL. Each episode k it
plans on the empirical model with a count bonus, backwards over the 0-based steps h::

    Qbar_h(s, a) = min{ R_h(s, a) + CVaR_alpha_{s' ~ P_hat(.|s, a)}(Vbar_{h+1}(s'))
                        + c (H span / alpha) sqrt(L / n(s, a)),   hi_h }
    Vbar_h(s)    = max_a Qbar_h(s, a),   Vbar_H = 0,
    L            = log(K H S A / delta'),   delta' = delta / 5

(``Qbar = hi_h`` while n(s, a) = 0), then plays the greedy policy and updates the counts.
The paper has rewards in [0, 1], the bonus (H / alpha) sqrt(L / n) and the cap H; here
``span = r_max - r_min`` of the model's rewards and the cap is ``hi_h = (H - h) r_max``, the
largest return of the remaining steps (tabular models never end early; H - h for rewards in
[0, 1]: tighter than H and still an upper bound of V*). ``c = bonus_scale`` (1 = the paper's
bonus).
Rewards are known (as in the paper); transitions are learned, per step, or pooled over the
steps when the model is stationary.

References
----------
Du, Wang, Huang. Provably Efficient Risk-Sensitive Reinforcement Learning: Iterated CVaR and
Worst Path. ICLR 2023, arXiv:2206.02678, Algorithm 1 (ICVaR-RM).
"""

from __future__ import annotations

import time
from numbers import Integral, Real
from typing import Any

import numpy as np

from riskrl._validation import (
    InstanceOf,
    Interval,
    NoneOk,
    check_state,
    check_step,
    validate_parameter,
)
from riskrl.agents._base import BaseAgent, History, check_learn_options, greedy_with_priority
from riskrl.errors import InvalidParameterError, RiskrlError

__all__ = ["ICVaRRM"]


class ICVaRRM(BaseAgent):
    """ICVaR-RM (Du, Wang, Huang, ICLR 2023): tabular nested-CVaR UCB value iteration.

    Parameters
    ----------
    model : TabularModel or gymnasium.Env
        A :class:`riskrl.envs.tabular.TabularModel` (episodes are then simulated from it with
        the agent's generator), or an env wrapping one (``riskrl/TabularMDP-v0``: episodes are
        played through ``reset``/``step``; ``env.unwrapped.model`` gives the rewards, the sizes
        and, for the regret, the true transitions).
    alpha : float in (0, 1], default=0.1
        CVaR level (lower-tail fraction) of the nested objective.
    delta : float in (0, 1), default=0.01
        Confidence of the bonus' log term L = log(K H S A / delta') with delta' = delta / 5
        (the paper's Algorithm 1: delta / 5 per each of its five concentration events).
    bonus_scale : float >= 0, default=1.0
        Multiplies the bonus; 1 is the paper's (H / alpha) sqrt(L / n), which keeps
        Qbar at its cap for a long time; smaller values learn faster without the guarantee.
    stationary : bool or None, default=None
        Pool the transition counts over the steps; None: when the model is stationary.
    seed : int >= 0 or None, default=0

    Attributes
    ----------
    q_ : ndarray of shape (H, S, A)
        Qbar of the last planning (all episodes' data).
    counts_ : ndarray of shape (H, S, A, S) or (1, S, A, S)
        Transition counts (pooled over the steps when stationary); updated during ``learn``
        (a callback sees the counts of the episodes so far).
    history_ : History
        Returns, wall time and the exact nested-CVaR regret of each episode's policy.

    References
    ----------
    Du, Wang, Huang, ICLR 2023, arXiv:2206.02678, Algorithm 1.
    """

    _parameter_constraints = {
        "model": "no_validation",  # checked by as_tabular_model
        "alpha": [Interval(Real, 0, 1, closed="right")],
        "delta": [Interval(Real, 0, 1, closed="neither")],
        "bonus_scale": [Interval(Real, 0, None, closed="left")],
        "stationary": [InstanceOf((bool, np.bool_)), NoneOk],
        "seed": [Interval(Integral, 0, None, closed="left"), NoneOk],
    }
    _state_attributes = ("q_", "counts_")

    def __init__(self, model: Any, alpha: float = 0.1, delta: float = 0.01,
                 bonus_scale: float = 1.0, stationary: bool | None = None,
                 seed: int | None = 0):
        self.model = model
        self.alpha = alpha
        self.delta = delta
        self.bonus_scale = bonus_scale
        self.stationary = stationary
        self.seed = seed

    # --- helpers --------------------------------------------------------------------------------
    def _validate_params(self) -> None:
        super()._validate_params()
        self._resolve()

    def _resolve(self) -> tuple[Any, Any]:
        """(TabularModel, env or None)."""
        from riskrl.envs.tabular import TabularModel, as_tabular_model

        if isinstance(self.model, TabularModel):
            return self.model, None
        base = getattr(self.model, "unwrapped", None)
        inner = getattr(base, "model", None)
        if inner is None:
            raise InvalidParameterError(
                f"The 'model' parameter of ICVaRRM must be a TabularModel or an env wrapping "
                f"one (riskrl/TabularMDP-v0). Got {self.model!r} instead.")
        if getattr(base, "trajectory_reward", None) is not None:
            raise InvalidParameterError(
                "The 'model' parameter of ICVaRRM is an env with a trajectory reward; ICVaR-RM "
                "plans with the per-step rewards R of its model and would ignore it. Use the "
                "preference learners (RAPbRL, PbOP, ICVaRRLHF) for trajectory rewards.")
        return as_tabular_model(inner, "ICVaRRM"), self.model

    def _plan(self, counts: np.ndarray, n_episodes: int) -> np.ndarray:
        from riskrl.risk import CVaR

        M = self._model
        H, S, A = M.horizon, M.n_states, M.n_actions
        r_min, r_max = (float(b) for b in M.reward_bounds)
        span = max(r_max - r_min, 1e-12)
        L = np.log(max(n_episodes, 1) * H * S * A / (self.delta / 5.0))  # delta' = delta / 5
        rho = CVaR(self.alpha)
        Q = np.empty((H, S, A))
        V = np.zeros(S)
        for h in range(H - 1, -1, -1):
            c = counts[0 if self._pooled else h]
            n = c.sum(axis=-1)
            p_hat = np.where(n[..., None] > 0, c / np.maximum(n, 1)[..., None], 1.0 / S)
            cap = (H - h) * r_max  # (tabular models never end early)
            risk = np.asarray(rho(np.broadcast_to(V, (S, A, S)), weights=p_hat))
            bonus = self.bonus_scale * (H * span / self.alpha) * np.sqrt(L / np.maximum(n, 1))
            Q[h] = np.where(n > 0, np.minimum(M.R[h] + risk + bonus, cap), cap)
            V = Q[h].max(axis=1)
        return Q

    _greedy = staticmethod(greedy_with_priority)

    # --- API ------------------------------------------------------------------------------------
    def learn(self, n_episodes: int, progress: bool = False, callback: Any = None) -> History:
        """Run ``n_episodes`` episodes (from scratch) and return their history.

        Parameters
        ----------
        n_episodes : int >= 1
            K (also in the bonus' log term).
        progress : bool, default=False
            Show a tqdm progress bar.
        callback : callable or None, default=None
            ``callback(agent, episode)`` after each episode.

        Returns
        -------
        History
            ``returns``, ``wall_time``, ``regret`` (exact: nested CVaR_alpha value of the
            optimal policy minus that of the episode's policy, from the episode's start state),
            ``extra["policy"]`` of shape (K, H, S) and ``extra["start_state"]`` (K,): each
            episode's start state, from which its regret is measured.
        """
        from tqdm.auto import tqdm

        from riskrl.planning import nested_policy_value, nested_value_iteration
        from riskrl.risk import CVaR

        self._validate_params()
        validate_parameter("n_episodes", n_episodes, [Interval(Integral, 1, None)],
                           "ICVaRRM.learn")
        check_learn_options(progress, callback, "ICVaRRM.learn")
        M, env = self._resolve()
        self._model = M
        H, S, A = M.horizon, M.n_states, M.n_actions
        self._pooled = bool(M.is_stationary if self.stationary is None else self.stationary)
        K = int(n_episodes)
        rho = CVaR(self.alpha)
        _, V_star, _ = nested_value_iteration(M, rho)
        env_ss, sim_ss, tie_ss = np.random.SeedSequence(self.seed).spawn(3)
        sim, tie = np.random.default_rng(sim_ss), np.random.default_rng(tie_ss)
        env_seed = int(env_ss.generate_state(1)[0])
        counts = self.counts_ = np.zeros((1 if self._pooled else H, S, A, S))  # live
        returns, walls, regret = np.zeros(K), np.zeros(K), np.zeros(K)
        policies = np.zeros((K, H, S), dtype=np.intp)
        starts = np.zeros(K, dtype=np.intp)
        t0 = time.perf_counter()
        Q = self._plan(counts, K)
        for k in tqdm(range(K), disable=not progress, desc="ICVaRRM", leave=False):
            pi = self._greedy(Q, tie.random((H, 1, A)))
            policies[k] = pi
            if env is None:
                s = int(M.sample_initial(sim))
            else:
                s, _ = env.reset(seed=env_seed if k == 0 else None)
                s = int(s)
            s0, total = s, 0.0
            starts[k] = s0
            for h in range(H):
                a = int(pi[h, s])
                if env is None:
                    r, s_next = float(M.R[h, s, a]), int(M.sample_next(h, s, a, sim))
                else:
                    s_next, r, term, trunc, _ = env.step(a)
                    s_next, r = int(s_next), float(r)
                counts[0 if self._pooled else h, s, a, s_next] += 1
                total += r
                s = s_next
            returns[k] = total
            regret[k] = V_star[0, s0] - nested_policy_value(M, rho, pi)[0, s0]
            # (planned here, not at the next episode's start: q_ always goes with counts_,
            # so a callback that saves the agent saves the plan of the counts so far)
            Q = self.q_ = self._plan(counts, K)
            walls[k] = time.perf_counter() - t0
            if callback is not None:
                callback(self, k)
        self.history_ = History(returns=returns, wall_time=walls, regret=regret,
                                extra={"policy": policies, "start_state": starts})
        return self.history_

    def _after_load(self) -> None:
        """The saved Qbar and counts must be of the model passed to ``load`` (a model of
        another size used to load, and act on it or fail later with a message about states)."""
        M, _ = self._resolve()
        H, S, A = M.horizon, M.n_states, M.n_actions
        q = getattr(self, "q_", None)
        counts = getattr(self, "counts_", None)
        if q is None or counts is None:
            raise InvalidParameterError("ICVaRRM.load: the saved state.npz lacks q_ or counts_.")
        if q.shape != (H, S, A):
            raise InvalidParameterError(
                f"ICVaRRM.load: the model passed has (H, S, A) = {(H, S, A)}, but the saved "
                f"agent was trained on one with (H, S, A) = {q.shape}; pass the model it was "
                "trained on.")
        if counts.shape[1:] != (S, A, S) or counts.shape[0] not in (1, H):
            raise InvalidParameterError(
                f"ICVaRRM.load: the saved counts_ have shape {counts.shape}, not (H or 1, S, A, "
                f"S) = ({H} or 1, {S}, {A}, {S}) as q_ and the model: the file was changed after "
                "saving, or mixes two saves.")
        if not (np.isfinite(q).all() and np.isfinite(counts).all() and (counts >= 0).all()):
            raise InvalidParameterError(
                "ICVaRRM.load: the saved q_ or counts_ hold NaN, infinite or negative values.")
        self._model = M

    def act(self, observation: Any, step: int) -> int:
        """Greedy action of Qbar at ``step`` (0-based) in state ``observation``; ties to the
        lowest index."""
        if not hasattr(self, "q_"):
            raise RiskrlError("This ICVaRRM is not trained: call learn() or load().")
        H, S = self.q_.shape[:2]
        step = check_step(step, H, "ICVaRRM.act")
        return int(np.argmax(self.q_[step, check_state(observation, S, "ICVaRRM.act")]))
