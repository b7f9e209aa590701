"""Shared machinery of the tabular preference-based learners (RA-PbRL, PbOP, ICVaR-RLHF).

- :class:`TransitionConfidence`: empirical kernels and the L1 confidence balls of RA-PbRL,
  ||P(.|s, a) - P_hat(.|s, a)||_1 <= c_P sqrt(2 S log(2 K H S A / delta) / n(s, a))
  (per step h when the model is not stationary; n = 0 gives the whole simplex, radius 2).
- :class:`RewardConfidence`: the reward weights by regularised least squares on the
  preference probabilities, w_hat = argmin_w sum_i (sigma(<w, z_i>/T) - o_i)^2 + lambda
  ||w||^2 with z_i = phi(xi_i^1) - phi(xi_i^2) (Gauss-Newton; for the "linear" link the
  unclipped ridge solution in closed form, which ignores the link's clip to [0, 1]), and the
  ellipsoid
  ||w - w_hat||_{V} <= beta, V = lambda I + sum_i z_i z_i^T / T^2, beta = c_r sqrt(beta_r),
  beta_r = dim log(K (1 + 2 B rho_w)) + log(1 / delta) (B = max ||phi||, rho_w = a bound on
  ||w||; the paper's radius, without its link-curvature constant).
- :class:`PbRLBase`: the episode loop shared by the three agents (two trajectories, one
  preference, exact regret of both policies from the exact planners with the TRUE model and
  the teacher's w*), persistence and ``act``.

References
----------
Zhao, Aguilar Escamilla, Lu, Wang. RA-PbRL: Provably Efficient Risk-Aware Preference-Based
Reinforcement Learning. NeurIPS 2024, arXiv:2410.23569, Algorithm 1 and Section 4.1 (the
confidence sets).
Pacchiano, Saha, Lee. Dueling RL. AISTATS 2023, arXiv:2111.04850.
"""

from __future__ import annotations

import time
from numbers import Integral, Real
from typing import Any, ClassVar

import numpy as np

from riskrl._validation import (
    InstanceOf,
    Interval,
    NoneOk,
    StrOptions,
    check_random_state,
    check_state,
    check_step,
    validate_parameter,
)
from riskrl.agents._base import _NOT_SAVED, BaseAgent, History, check_learn_options
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

__all__ = ["TransitionConfidence", "RewardConfidence", "PbRLBase", "check_preference"]


# -------------------------------------------------------------------- transition kernels
class TransitionConfidence:
    """Counts, empirical kernels and L1 radii (see the module docstring)."""

    def __init__(self, n_states: int, n_actions: int, horizon: int, stationary: bool,
                 delta: float, n_episodes: int, scale: float = 1.0):
        self.S, self.A, self.H = n_states, n_actions, horizon
        self.stationary = bool(stationary)
        self.counts = np.zeros((1 if stationary else horizon, n_states, n_actions, n_states))
        self.log_term = np.log(2.0 * max(n_episodes, 1) * horizon * n_states * n_actions / delta)
        self.scale = float(scale)

    def update(self, states: np.ndarray, actions: np.ndarray) -> None:
        """Add the transitions of trajectories states (n, H + 1), actions (n, H)."""
        n, H = actions.shape
        h = np.zeros((n, H), dtype=np.intp) if self.stationary else np.broadcast_to(
            np.arange(H), (n, H))
        np.add.at(self.counts, (h.ravel(), states[:, :-1].ravel(), actions.ravel(),
                                states[:, 1:].ravel()), 1.0)

    def n_sa(self) -> np.ndarray:
        """Visit counts n(h, s, a), shape (H or 1, S, A)."""
        return self.counts.sum(-1)

    def p_hat(self) -> np.ndarray:
        """Empirical kernel, shape (H, S, A, S); unvisited pairs are uniform."""
        n = self.n_sa()[..., None]
        P = np.where(n > 0, self.counts / np.maximum(n, 1.0), 1.0 / self.S)
        return np.broadcast_to(P, (self.H, self.S, self.A, self.S))

    def radius(self) -> np.ndarray:
        """L1 radii, shape (H, S, A), capped at 2 (the whole simplex)."""
        n = self.n_sa()
        r = self.scale * np.sqrt(2.0 * self.S * self.log_term / np.maximum(n, 1.0))
        r = np.where(n > 0, np.minimum(r, 2.0), 2.0)
        return np.broadcast_to(r, (self.H, self.S, self.A))


# ------------------------------------------------------------------------ reward weights
class RewardConfidence:
    """Least squares on preference probabilities and its ellipsoid (module docstring)."""

    def __init__(self, dim: int, link: str, temperature: float, reg: float, delta: float,
                 n_episodes: int, feature_bound: float, weight_bound: float, scale: float = 1.0):
        from riskrl.preferences import link_function

        self.dim, self.link, self.temperature, self.reg = dim, link, temperature, reg
        self.sigma = link_function(link)
        self.Z = np.zeros((0, dim))
        self.o = np.zeros(0)
        self.w_hat = np.zeros(dim)
        self.V = reg * np.eye(dim)
        beta_r = dim * np.log(max(n_episodes, 1) * (1.0 + 2.0 * feature_bound * weight_bound)) \
            + np.log(1.0 / delta)
        self.beta = float(scale * np.sqrt(max(beta_r, 1e-12)))

    def add(self, z: np.ndarray, o: np.ndarray) -> None:
        with np.errstate(over="ignore"):
            z = np.atleast_2d(z) / self.temperature
        if not np.isfinite(z).all():
            raise InvalidParameterError(
                f"The 'temperature' parameter ({self.temperature!r}) is too small: the "
                "preference features divided by it are no longer finite numbers. Use a "
                "temperature of 1e-6 or more (the default is 1.0).")
        self.Z = np.concatenate([self.Z, z])
        self.o = np.concatenate([self.o, np.atleast_1d(o).astype(np.float64)])
        with np.errstate(over="ignore"):  # (an overflow makes V non-finite: _solve says so)
            self.V = self.V + z.T @ z

    def fit(self, n_iter: int = 8) -> np.ndarray:
        """Regularised least squares of sigma(<w, z>) on o (Gauss-Newton, warm-started).

        The "linear" link is fitted as the unclipped line (1 + x) / 2: ridge regression of
        2 o - 1 on z in closed form. Its clip to [0, 1] is ignored in the fit (the clipped
        objective is flat, hence not convex, outside [-1, 1]), so w_hat minimises the
        unclipped objective, not the documented clipped one.
        """
        Z, o, lam = self.Z, self.o, self.reg
        if Z.shape[0] == 0:
            self.w_hat = np.zeros(self.dim)
            return self.w_hat
        if self.link == "linear":  # sigma(x) = (1 + x) / 2: ordinary ridge on 2 o - 1
            self.w_hat = self._solve(Z.T @ Z + 4.0 * lam * np.eye(self.dim),
                                     Z.T @ (2.0 * o - 1.0))
            return self.w_hat
        w = self.w_hat.copy()
        eps = 1e-6
        for _ in range(n_iter):
            x = Z @ w
            p = self.sigma(x)
            slope = (self.sigma(x + eps) - self.sigma(x - eps)) / (2 * eps)
            J = Z * slope[:, None]
            with np.errstate(over="ignore", invalid="ignore"):  # (_solve checks the result)
                grad = J.T @ (p - o) + lam * w
                normal = J.T @ J + lam * np.eye(self.dim)
            step = self._solve(normal, grad)
            w = w - step
            if np.max(np.abs(step)) < 1e-9:
                break
        self.w_hat = w
        return w

    def v_inv(self) -> np.ndarray:
        return self._solve(self.V, np.eye(self.dim))

    def _solve(self, A: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``A^-1 b``, or an error naming ``reg`` and ``temperature`` where A is singular in
        floating point (reg = 1e-300, or a tiny temperature: numpy's raw LinAlgError)."""
        try:
            with np.errstate(all="ignore"):
                x = np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            x = None
        if x is None or not np.isfinite(x).all():
            raise InvalidParameterError(
                f"The preference model's least-squares system is singular: the 'reg' "
                f"parameter ({self.reg!r}) is too small for the features scaled by "
                f"1 / temperature (temperature={self.temperature!r}). Use a larger reg (the "
                "default is 1.0) or temperature.")
        return x

    def norms(self, features: np.ndarray) -> np.ndarray:
        """||phi||_{V^{-1}} of each row of ``features`` (n, dim)."""
        Vi = self.v_inv()
        return np.sqrt(np.maximum(np.einsum("nd,de,ne->n", features, Vi, features), 0.0))


def check_preference(o: Any, owner: str) -> int:
    """The teacher's answer as an int in {0, 1}, or a clear error."""
    if isinstance(o, bool | np.bool_):
        return int(o)
    if isinstance(o, Integral | np.integer) and int(o) in (0, 1):
        return int(o)
    if isinstance(o, Real | np.floating) and float(o) in (0.0, 1.0):
        return int(o)
    raise InvalidParameterError(
        f"The teacher given to {owner}.learn must answer 0 or 1 (1: the first trajectory is "
        f"preferred). Got {o!r} instead.")


# ---------------------------------------------------------------------------- the loop
_OBJECTIVES = {"static", "nested"}


class PbRLBase(BaseAgent):
    """Episode loop, regret bookkeeping, ``policy``/``act`` and persistence (see module doc).

    Subclasses implement ``_replan_needed(k)``, ``_replan(k)``, ``_pair(k) -> (pi1, pi2)``
    (HistoryPolicy objects), ``_best_policy()`` and may override ``_second_trajectory``.
    """

    _parameter_constraints: ClassVar[dict[str, list]] = {
        "objective": [StrOptions(_OBJECTIVES)],
        "alpha": [Interval(Real, 0, 1, closed="right")],
        "embedding": "no_validation",  # checked by _check_embedding
        "delta": [Interval(Real, 0, 1, closed="neither")],
        "link": [StrOptions({"logistic", "probit", "linear"})],
        "temperature": [Interval(Real, 0, None, closed="neither")],
        "reg": [Interval(Real, 0, None, closed="neither")],
        "transition_scale": [Interval(Real, 0, None, closed="left")],
        "reward_scale": [Interval(Real, 0, None, closed="left")],
        "weight_bound": [Interval(Real, 0, None, closed="neither"), NoneOk],
        "stationary": [StrOptions({"auto"}), InstanceOf((bool, np.bool_))],
        "seed": [Interval(Integral, 0, None), NoneOk],
    }
    _state_attributes: ClassVar[tuple[str, ...]] = (
        "counts_", "pref_z_", "pref_o_", "w_hat_", "best_tables_")

    # --- setup ----------------------------------------------------------------------------
    def _check_embedding(self) -> Any:
        from riskrl.envs.tabular import as_tabular_model
        from riskrl.planning.trajectory import check_model_dims
        from riskrl.preferences import visit_count_embedding

        owner = type(self).__name__
        model = as_tabular_model(self.model, owner)
        emb = visit_count_embedding(model) if self.embedding is None else self.embedding
        from riskrl.preferences._embeddings import check_embedding

        check_embedding(emb, owner)
        check_model_dims(emb, model, "embedding", owner)
        return model, emb

    def _validate_params(self) -> None:
        super()._validate_params()
        self._check_embedding()

    def _setup(self, n_episodes: int, teacher: Any) -> None:
        from riskrl.planning.trajectory import build_history_tree

        owner = type(self).__name__
        self._validate_params()
        validate_parameter("n_episodes", n_episodes, [Interval(Integral, 1, None)],
                           f"{owner}.learn")
        model, emb = self._check_embedding()
        w_star = getattr(teacher, "w_star", None)
        if not callable(getattr(teacher, "prefer", None)):
            raise InvalidParameterTypeError(
                f"The 'teacher' of {owner}.learn must have prefer(traj1, traj2) -> 0 or 1 (e.g."
                f" riskrl.preferences.BradleyTerryTeacher). Got {type(teacher).__name__}.")
        if w_star is not None and np.asarray(w_star).shape != (emb.dim,):
            raise InvalidParameterError(
                f"The teacher's w_star has shape {np.asarray(w_star).shape!r} but the embedding "
                f"of {owner} has dimension {emb.dim} (len(w) must equal embedding.dim).")
        teacher_emb = getattr(teacher, "embedding", None)
        if w_star is not None and teacher_emb is not None and teacher_emb != emb:
            # the returns and the regret use <w*, phi> with the agent's phi: they would not
            # measure the teacher's reward
            raise InvalidParameterError(
                f"The teacher's embedding {teacher_emb!r} differs from the embedding of {owner} "
                f"({emb!r}): the teacher's reward r(xi) = <w*, phi(xi)> is defined by its own "
                "phi, and the returns and regret are measured with it. Give both the same "
                "embedding.")
        self.model_, self.embedding_ = model, emb
        self.tree_ = build_history_tree(emb)
        self.rng_ = check_random_state(self.seed)
        stationary = model.is_stationary if self.stationary == "auto" else bool(self.stationary)
        self.trans_ = TransitionConfidence(model.n_states, model.n_actions, model.horizon,
                                           stationary, self.delta, n_episodes,
                                           self.transition_scale)
        feats = self.tree_.leaf_features
        B = float(np.linalg.norm(feats, axis=1).max()) if feats.size else 1.0
        rho_w = np.sqrt(emb.dim) if self.weight_bound is None else float(self.weight_bound)
        self.reward_ = RewardConfidence(emb.dim, self.link, self.temperature, self.reg,
                                        self.delta, n_episodes, B, rho_w, self.reward_scale)
        self._values: dict[bytes, float] = {}
        self._w_star = None if w_star is None else np.asarray(w_star, dtype=np.float64)
        self._best = None
        self.timings_ = {"planning": 0.0, "confidence": 0.0, "pair": 0.0, "regret": 0.0,
                         "interaction": 0.0}

    # --- regret ---------------------------------------------------------------------------
    def _optimal_value(self) -> float:
        from riskrl.planning.trajectory import nested_trajectory_plan, static_trajectory_plan

        m, w, e = self.model_, self._w_star, self.embedding_
        if self.objective == "static":
            return static_trajectory_plan(m, w, e, self.alpha).value
        return nested_trajectory_plan(m, w, e, float(self.alpha)).value

    def _true_value(self, policy: Any) -> float:
        from riskrl.planning.trajectory import relaxed_policy_value

        starts = np.nonzero(self.model_.initial_distribution > 0)[0]
        key = policy.key(starts)
        if key not in self._values:
            self._values[key] = relaxed_policy_value(
                self.tree_, self.model_.P, self.model_.initial_distribution, self._w_star,
                policy, self.objective, float(self.alpha), None, 0)
        return self._values[key]

    # --- the loop -------------------------------------------------------------------------
    def _second_trajectory(self, pi2: Any) -> tuple[np.ndarray, np.ndarray]:
        from riskrl.planning.trajectory import sample_trajectories

        return sample_trajectories(self.model_, pi2, 1, self.rng_)

    def _regret_pair(self, pi1: Any, pi2: Any, v_star: float) -> tuple[float, float]:
        return v_star - self._true_value(pi1), v_star - self._true_value(pi2)

    def learn(self, n_episodes: int, teacher: Any, progress: bool = False) -> History:
        """Run ``n_episodes`` episodes of two trajectories and one preference each, from
        scratch (an earlier ``learn`` or ``load`` is replaced: the confidence radii depend on
        K, so a run cannot be continued; ``save``/``load`` keep the estimates for acting).

        Parameters
        ----------
        n_episodes : int >= 1
            K (it also enters the confidence radii, as in the paper).
        teacher : object with ``prefer(traj1, traj2) -> 0 or 1``
            E.g. :class:`riskrl.preferences.BradleyTerryTeacher`; its ``w_star`` (if any) is
            used only to compute the exact regret, never for learning.
        progress : bool, default=False
            Show a tqdm progress bar.

        Returns
        -------
        History
            ``regret[k] = (V* - V^{pi1_k}) + (V* - V^{pi2_k})`` under (objective, alpha),
            exact; ``cumulative_regret``; ``returns[k]`` the mean true trajectory reward of
            the two trajectories; ``extra``: ``states1, actions1, states2, actions2``
            (K, H + 1) / (K, H), ``preference`` (K,), ``regret1, regret2``, ``replanned``
            (bool, K), ``n_kept`` (K,), ``optimal_value`` (V*: under the nested objective
            the CVaR_alpha over the initial distribution of V*_0, see
            :mod:`riskrl.planning.trajectory`), ``timings`` (seconds per part) and, for
            ICVaR-RLHF, ``regret_policy`` (its own policy's regret, counted twice).
        """
        from riskrl.planning.trajectory import sample_trajectories
        from riskrl.preferences import Trajectory

        self._setup(n_episodes, teacher)
        owner = type(self).__name__
        check_learn_options(progress, None, f"{owner}.learn")
        K, H, emb = int(n_episodes), self.model_.horizon, self.embedding_
        has_w = self._w_star is not None
        v_star = self._optimal_value() if has_w else np.nan
        rec = {k: np.zeros((K, H + 1), np.int64) for k in ("states1", "states2")}
        rec.update({k: np.zeros((K, H), np.int64) for k in ("actions1", "actions2")})
        pref = np.zeros(K, np.int64)
        reg1, reg2, rets = np.full(K, np.nan), np.full(K, np.nan), np.full(K, np.nan)
        replanned, n_kept, wall = np.zeros(K, bool), np.zeros(K, np.int64), np.zeros(K)
        start = time.perf_counter()
        bar = range(K)
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(bar, desc=owner, leave=False)
        for k in bar:
            if k == 0 or self._replan_needed(k):
                self._replan(k)
                replanned[k] = True
            pi1, pi2 = self._pair(k)
            t0 = time.perf_counter()
            s1, a1 = sample_trajectories(self.model_, pi1, 1, self.rng_)
            s2, a2 = self._second_trajectory(pi2)
            o = check_preference(teacher.prefer(Trajectory(s1[0], a1[0]),
                                                Trajectory(s2[0], a2[0])), owner)
            self.timings_["interaction"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            self.trans_.update(np.concatenate([s1, s2]), np.concatenate([a1, a2]))
            phi = emb.batch(np.concatenate([s1, s2]), np.concatenate([a1, a2]))
            self._observe_preference(phi[0], phi[1], s1, a1, s2, a2, o)
            self.timings_["confidence"] += time.perf_counter() - t0
            rec["states1"][k], rec["actions1"][k] = s1[0], a1[0]
            rec["states2"][k], rec["actions2"][k] = s2[0], a2[0]
            pref[k] = o
            n_kept[k] = self._n_kept()
            if has_w:
                t0 = time.perf_counter()
                reg1[k], reg2[k] = self._regret_pair(pi1, pi2, v_star)
                rets[k] = 0.5 * float(phi[0] @ self._w_star + phi[1] @ self._w_star)
                self.timings_["regret"] += time.perf_counter() - t0
            wall[k] = time.perf_counter() - start
        self._best = None
        self.counts_ = self.trans_.counts.copy()
        self.pref_z_, self.pref_o_ = self.reward_.Z.copy(), self.reward_.o.copy()
        self.w_hat_ = self.reward_.fit()
        self.best_tables_ = self._tables(self.policy())
        regret = reg1 + reg2 if has_w else None
        extra: dict[str, Any] = dict(rec)
        extra.update(preference=pref, regret1=reg1, regret2=reg2, replanned=replanned,
                     n_kept=n_kept, optimal_value=v_star, timings=dict(self.timings_))
        self.history_ = History(returns=rets, wall_time=wall, regret=regret, extra=extra)
        return self.history_

    def _observe_preference(self, phi1, phi2, s1, a1, s2, a2, o) -> None:
        self.reward_.add(phi1 - phi2, np.array([o]))

    def _n_kept(self) -> int:
        return 0

    # --- the learned policy ---------------------------------------------------------------
    def policy(self) -> Any:
        """The current best guess: a :class:`riskrl.planning.trajectory.HistoryPolicy`.

        Usable by :mod:`riskrl.planning` (``policy(step, state, history)``) and by
        :func:`riskrl.planning.trajectory.trajectory_policy_value`.
        """
        if getattr(self, "_best", None) is None:
            if not hasattr(self, "trans_"):
                raise InvalidParameterError(
                    f"This {type(self).__name__} is not fitted yet: call learn(n_episodes, "
                    "teacher) (or load a saved agent) before policy() or act().")
            self._best = self._best_policy()
        return self._best

    def act(self, observation: Any, step: int) -> int:
        """Action of :meth:`policy` at ``step`` (0-based) of an episode.

        The policy depends on the episode's history, which ``act`` tracks: call it at steps
        0, 1, 2, ... in order (step 0 starts a new episode; asking again at the same step and
        state returns the same action). Any other order raises, since the history of the
        skipped steps is unknown.
        """
        tree = self.policy().tree
        owner = f"{type(self).__name__}.act"
        step = check_step(step, self.trans_.H, owner)
        s = check_state(observation, self.trans_.S, owner)
        last = getattr(self, "_act_step", None)
        if step > 0 and last == step and self._act_prev[0] == s:
            return self._act_prev[1]  # the same query again
        if step > 0 and last != step - 1:
            raise InvalidParameterError(
                f"{owner} follows a history-dependent policy: call it at steps 0, 1, 2, ... in "
                f"order within an episode. Got step {step} after "
                f"{'no call' if last is None else f'step {last}'}; start the episode at step 0.")
        if step == 0:
            self._act_node = 0
        else:
            ps, pa = self._act_prev
            self._act_node = int(tree.child[step - 1][self._act_node, ps, pa])
        a = int(self.policy().actions[step][self._act_node, s])
        self._act_step, self._act_prev = step, (s, a)
        return a

    # --- persistence ----------------------------------------------------------------------
    def _param_to_json(self, name: str, value: Any) -> Any:
        if name == "embedding" and value is not None:
            from riskrl.preferences._embeddings import SAVED_EMBEDDINGS

            if type(value) in SAVED_EMBEDDINGS.values():
                return value.spec()
            return {_NOT_SAVED: repr(value)}  # one's own: code, passed back to load by name
        return super()._param_to_json(name, value)

    @classmethod
    def _param_from_json(cls, name: str, value: Any) -> Any:
        if name == "embedding" and value is not None:
            from riskrl.preferences import embedding_from_spec

            return embedding_from_spec(value)
        return value

    @staticmethod
    def _tables(policy: Any) -> np.ndarray:
        return np.concatenate([a.ravel() for a in policy.actions]).astype(np.int64)

    def _restore_for_policy(self) -> None:
        """Rebuild the estimates from the saved arrays (after ``load``) or from scratch."""
        from riskrl.planning.trajectory import build_history_tree

        model, emb = self._check_embedding()
        self.model_, self.embedding_ = model, emb
        self.tree_ = build_history_tree(emb)
        stationary = model.is_stationary if self.stationary == "auto" else bool(self.stationary)
        self.trans_ = TransitionConfidence(model.n_states, model.n_actions, model.horizon,
                                           stationary, self.delta, 1, self.transition_scale)
        if getattr(self, "counts_", None) is not None:
            self.trans_.counts = np.array(self.counts_, dtype=np.float64)
        self.reward_ = RewardConfidence(emb.dim, self.link, self.temperature, self.reg,
                                        self.delta, 1, 1.0, 1.0, self.reward_scale)
        if getattr(self, "w_hat_", None) is not None:
            self.reward_.w_hat = np.asarray(self.w_hat_, dtype=np.float64)

    def _after_load(self) -> None:
        from riskrl.planning.trajectory import HistoryPolicy

        if getattr(self, "best_tables_", None) is None:
            return
        self._restore_for_policy()
        tree, flat, out, i = self.tree_, np.asarray(self.best_tables_), [], 0
        model, owner = self.model_, type(self).__name__
        sizes = (model.n_states, model.n_actions, model.horizon)
        expected = sum(tree.n_nodes(h) * tree.n_states for h in range(tree.horizon))
        w_hat = getattr(self, "w_hat_", None)
        counts = getattr(self, "counts_", None)
        if (flat.size != expected or (w_hat is not None and np.shape(w_hat) != (self.embedding_.dim,))
                or (counts is not None and np.shape(counts)[-3:] != (sizes[0], sizes[1], sizes[0]))):
            raise InvalidParameterError(
                f"{owner}.load: the saved agent does not fit this model (S, A, H) = {sizes}: "
                f"its policy tables hold {flat.size} entries where this model's history tree "
                f"needs {expected}. Load it with the model it was trained on.")
        for h in range(tree.horizon):
            n = tree.n_nodes(h) * tree.n_states
            out.append(flat[i:i + n].reshape(tree.n_nodes(h), tree.n_states))
            i += n
        self._best = HistoryPolicy(tree, out)
