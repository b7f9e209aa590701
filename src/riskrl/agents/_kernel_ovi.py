"""Kernel optimistic value iteration: the engine shared by RA-UCB and KOVI.

At episode t, backwards over the 0-based steps h = H-1, ..., 0 (Lam et al. 2023, Alg. 1)::

    y_tau     = rho_hat({ r_i + V_{h+1}(x'_i) }_{i <= m})      (Eq. 7; V = 0 after termination)
    mu, sigma = kernel ridge regression of y on z_tau = (x_h^tau, a_h^tau)    (Eq. 8)
    Q_h       = clip(mu + beta sigma, lo_h, hi_h),  V_h = max_a Q_h        (Eq. 9)

then it acts greedily forward. ``lo_h, hi_h`` bound the return of the H - h remaining steps:
``lo_h = (H-h) r_min``, ``hi_h = (H-h) r_max`` (SPEC §5, 0-based h) when the env declares
``can_terminate = False``; otherwise ``lo_h = min(r_min, (H-h) r_min)`` and
``hi_h = max(r_max, (H-h) r_max)`` (the same whenever ``r_min <= 0 <= r_max``; the min/max keep
the bounds valid for episodes that end early with positive rewards). See :func:`return_range`.

How it is fast and still exact (``resample="once"``): the m next states of every pair are drawn
once and kept, so the kernel between the simulated next states of step h and the regression
centers of step h + 1 never changes; it is cached, one block per action group of step h + 1
stored centers x next states (:mod:`riskrl.agents._kernel_cache`), and each episode only
appends one row (the new center) and m columns (its next states) per step. What does change
every episode are the coefficients (the targets move with V_{h+1}), so the exact method must
read the whole cache once per episode: per block one streamed product ``alpha_g @ block_g``
gives mu of the block's actions and, for the block that received the new data point, a second
row computed in the same pass (compiled loops over four block rows at a time,
:func:`riskrl.agents._row_products.block_rows_product`) gives the rank-one change of the
posterior variance at every cached next state (the variance is tracked, never recomputed: see
:mod:`riskrl.agents._kernel_ridge`). The Gram matrix of a step is block-diagonal per action for
the delta action kernel, each block a Cholesky factor (and its inverse) grown by bordering
(O(n^2) per new point). Per episode that is O(H t m n) memory traffic with t m cached next
states and n centers, plus O(H t^2 / A) for the solves. The last step is the exception: its
targets rho(r) never change, so its coefficients change only by each new center's rank-one
term, and its mu at the kept next states of step H - 2 is tracked with the same products that
update the variances; the groups without a new center are not read (about 1/12 less traffic at
H = 10 with four balanced groups). Each group's optimistic values are folded into V_{h+1}
straight after its product, while the rows are in cache (for the delta action kernel in the
same compiled call, :func:`riskrl.agents._row_products.fold_action_values`); the exploration
bonus beta sqrt(s2 / lam) is kept beside the tracked variances and recomputed only where they
changed (the new columns, and the actions of the group that received the new center: one action
in four for the delta kernel), so the other actions cost one addition and one maximum per kept
next state. Everything at a kept next state is column-wise, so with ``n_jobs = k`` every
block's columns are split in k ranges, one per thread (the calling thread takes one; the
products release the GIL): one hand-off per step.

``resample="every_episode"`` redraws all next states every episode, as the paper's pseudocode;
nothing can be cached: per action block, tiles of 2048 fresh next states x the block's centers
give mu (one product) and the variances (a triangular product with the block's inverse
factor, BLAS trmm): O(H t^2 m) kernel values and O(H t m sum_g n_g^2) flops per episode.

Randomness: ``SeedSequence(seed).spawn(3)`` gives the env's reset seed (first episode), the
weak simulator's generator and the tie-breaking generator. Ties (equal Q, e.g. several
actions at the clipping bound) are broken by a per-episode random priority of the actions
drawn as ``tie_rng.random((H, A))`` at the start of every episode, so each episode's policy is
a deterministic function of the state (its exact value can be computed); ``act`` breaks ties
by the lowest index.

References
----------
Lam, Verma, Low, Jaillet. Risk-Aware Reinforcement Learning with Coherent Risk Measures and
Non-Linear Function Approximation. ICLR 2023, Algorithm 1 and Eqs. (7)-(9).
Yang, Jin, Wang, Wang, Jordan. Provably Efficient Reinforcement Learning with Kernel and
Neural Function Approximations. NeurIPS 2020, arXiv:2011.04622 (KOVI).
"""

from __future__ import annotations

import os
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from types import SimpleNamespace
from typing import Any

import numpy as np
from gymnasium import spaces

from riskrl._validation import check_observations, check_step
from riskrl.agents import _kernel_cache
from riskrl.agents._base import BaseAgent, History, check_learn_options, greedy_with_priority
from riskrl.agents._kernel_cache import KernelCache
from riskrl.agents._kernel_layers import Layer as _Layer
from riskrl.agents._kernel_layers import RegretTracker as _RegretTracker
from riskrl.agents._kernel_layers import export_state, restore_state
from riskrl.agents._kernel_layers import grow as _grow
from riskrl.agents._kernel_ridge import ExactGroup, NystromGroup, quad_terms
from riskrl.agents._kernels import (
    StateKernel,
    action_kernel_matrix,
    blas_threads,
    stream_matmul,
    work_array,
)
from riskrl.agents._row_products import fold_action_values, use_compiled
from riskrl.envs._base import return_range
from riskrl.errors import InvalidParameterError

__all__ = ["KernelOVI"]


class KernelOVI(BaseAgent):
    """Engine of RA-UCB and KOVI; subclasses set the constructor and the sample source."""

    _state_attributes = ("centers_", "center_actions_", "center_groups_", "center_layers_",
                         "alpha_", "factors_", "factor_meta_", "clip_", "lam_", "action_kernel_",
                         "env_signature_")
    _observed_samples = False  # KOVI: the single observed transition is the sample
    _owner = "KernelOVI"

    # --- parameters read by the engine (with KOVI's fixed values as defaults) ---------------
    def _m(self) -> int:
        return 1 if self._observed_samples else int(self.n_samples)

    def _resample(self) -> str:
        return getattr(self, "resample", "once")

    def _solver(self) -> str:
        return getattr(self, "solver", "exact")

    def _rho(self, values: np.ndarray) -> np.ndarray:
        return values[:, 0]

    def _validate_params(self) -> None:
        super()._validate_params()
        if self._observed_samples:  # KOVI (RA-UCB checks its weak simulator first)
            self._check_env_declares()
            self._check_spaces()

    def _check_spaces(self) -> tuple[int, tuple[int, ...], type, int]:
        """The env's spaces against the kernels: ``(A, observation shape, dtype, d)``."""
        env = self.env
        if not isinstance(env.action_space, spaces.Discrete):
            raise InvalidParameterError(
                f"{self._owner} needs a Discrete action space. Got {env.action_space!r}. "
                "For continuous actions riskrl has the deep preference learner (DeepPbRL; "
                "deep-pbrl / deep-pbrl-neutral on the command line).")
        A = int(env.action_space.n)
        obs = env.observation_space
        if isinstance(obs, spaces.Discrete):
            raw_shape, raw_dtype, d = (), np.int64, 1
        elif isinstance(obs, spaces.Box):
            raw_shape, raw_dtype, d = tuple(obs.shape), np.float64, int(np.prod(obs.shape))
        else:
            raise InvalidParameterError(
                f"{self._owner} needs a Box or Discrete observation space. Got {obs!r}.")
        action_kernel_matrix(self.action_kernel, A, self._owner)
        kernel = StateKernel(self.kernel, self.length_scale, getattr(self, "nu", 2.5))
        kernel.scale(np.zeros((1, d)))  # checks the length_scale's dimension
        return A, raw_shape, raw_dtype, d

    def _check_env_declares(self) -> None:
        base = self._base_env()
        for attr in ("horizon", "reward_bounds"):
            if not hasattr(base, attr):
                raise InvalidParameterError(
                    f"{self._owner} needs an environment declaring {attr!r} (the horizon H and "
                    f"the per-step reward bounds); {type(base).__name__} has none.")
        H = base.horizon
        if isinstance(H, (bool, np.bool_)) or not isinstance(H, (int, np.integer)) or H < 1:
            raise InvalidParameterError(
                f"{self._owner} needs the env's horizon to be an int >= 1 (the number of "
                f"steps H of an episode); {type(base).__name__} declares horizon={H!r}.")
        try:
            r_min, r_max = (float(b) for b in base.reward_bounds)
        except (TypeError, ValueError):
            r_min, r_max = np.nan, np.nan
        if not (np.isfinite(r_min) and np.isfinite(r_max) and r_min <= r_max):
            raise InvalidParameterError(
                f"{self._owner} needs the env's reward_bounds to be finite (r_min, r_max) with "
                f"r_min <= r_max (the range of Q's clip); {type(base).__name__} declares "
                f"{base.reward_bounds!r}.")

    # --- setup --------------------------------------------------------------------------------
    def _setup(self, n_episodes: int) -> None:
        env = self.env
        base = self._base_env()
        self.horizon_ = H = int(base.horizon)
        r_min, r_max = (float(b) for b in base.reward_bounds)
        self._can_terminate = bool(getattr(base, "can_terminate", True))
        self.clip_ = return_range(H, r_min, r_max, self._can_terminate)
        A, raw_shape, raw_dtype, d = self._check_spaces()
        self.n_actions_ = A
        obs = env.observation_space
        self._raw = (raw_shape, raw_dtype, d)
        # Finite states: V_{h+1} is evaluated once per state and indexed (same numbers).
        self._finite = isinstance(obs, spaces.Discrete)
        self._n_states = int(obs.n) if self._finite else 0
        self.lam_ = float(1.0 + 1.0 / n_episodes if self.lam is None else self.lam)
        self.action_kernel_ = action_kernel_matrix(self.action_kernel, A, self._owner)
        self._delta = isinstance(self.action_kernel, str)
        self._kernel = StateKernel(self.kernel, self.length_scale, getattr(self, "nu", 2.5))
        self._n_groups = A if self._delta else 1
        self._group_of = np.arange(A) if self._delta else np.zeros(A, dtype=np.intp)
        self._group_actions = [np.flatnonzero(self._group_of == g) for g in range(self._n_groups)]
        if self._solver() == "nystrom" and int(self.n_landmarks) < self._n_groups:
            raise InvalidParameterError(
                f"The 'n_landmarks' parameter of {self._owner} must be at least the number of "
                f"action blocks, {self._n_groups} (one per action with the delta action kernel: "
                f"n_landmarks is the rank per step, split across them). Got "
                f"{self.n_landmarks!r} instead.")
        m = self._m()
        self._layers = [_Layer(d, raw_shape, raw_dtype, m, A,
                               [self._new_group(g) for g in range(self._n_groups)])
                        for _ in range(H)]
        # Caches (per group of step h + 1: its centers x the kept next states of step h) grow
        # by doubling up to these; past max_cache_gb they are dropped (streamed mode).
        if self._solver() == "exact":  # one center per step and episode
            per_group, per_layer = n_episodes, n_episodes
        else:
            per_group = max(self._group_capacities())
            per_layer = sum(self._group_capacities())
        self._cached = self._resample() == "once" and not self._finite
        self.cache_bytes_ = 0  # peak bytes held by the caches
        self.cache_bytes_read_ = 0  # bytes of the caches read by the products
        if self._cached:
            for layer in self._layers[:-1]:
                layer.cache = KernelCache(self._n_groups, per_group, m * per_layer)
            if H >= 2 and self._solver() == "exact":  # the last step's targets never change
                self._layers[H - 2].mu_fixed = np.zeros((A, 8))
        ss = np.random.SeedSequence(self.seed)
        env_ss, sim_ss, tie_ss = ss.spawn(3)
        self._env_seed = int(env_ss.generate_state(1)[0])
        self._sim_rng = np.random.default_rng(sim_ss)
        self._tie_rng = np.random.default_rng(tie_ss)

    def _base_env(self) -> Any:
        return getattr(self.env, "unwrapped", self.env)

    def _group_capacities(self) -> list[int]:
        """Landmarks per action block: ``n_landmarks`` per step split as evenly as it goes
        (the first ``n_landmarks % G`` blocks take one more)."""
        n, G = int(self.n_landmarks), self._n_groups
        return [n // G + (g < n % G) for g in range(G)]

    def _new_group(self, g: int):
        if self._solver() == "exact":
            return ExactGroup(self.lam_, self._owner, self.lam is None)
        return NystromGroup(self.lam_, self._group_capacities()[g], self.landmark_tol,
                            self._raw[2])

    # --- kernels ------------------------------------------------------------------------------
    def _scale(self, raw: np.ndarray) -> np.ndarray:
        return self._kernel.scale(np.asarray(raw, dtype=np.float64).reshape(len(raw), self._raw[2]))

    def _kz(self, X1: np.ndarray, a1: np.ndarray, X2: np.ndarray, a2: np.ndarray) -> np.ndarray:
        K = self._kernel(X1, X2)
        if not self._delta:
            K *= self.action_kernel_[np.ix_(a1, a2)]
        return K

    def _fresh_s2(self, nxt: _Layer, blocks: list[np.ndarray]) -> np.ndarray:
        """Unscaled posterior variances (A, rows) at rows whose kernel to the centers of nxt's
        group g is ``blocks[g]`` (C-contiguous; destroyed for the delta action kernel)."""
        KA = self.action_kernel_
        s2 = np.empty((self.n_actions_, blocks[0].shape[0]))
        for g, group in enumerate(nxt.groups):
            Kg = blocks[g]
            for a in self._group_actions[g]:
                Kc = Kg if self._delta else Kg * KA[a, nxt.ac[nxt.idx(g)]]
                s2[a] = KA[a, a] - group.quad(Kc, overwrite=True)
        return s2

    def _group_blocks(self, nxt: _Layer, Kx: np.ndarray) -> list[np.ndarray]:
        """The columns of Kx (rows x nxt's centers) of each group, as fresh arrays."""
        return [Kx[:, nxt.idx(g)] for g in range(self._n_groups)]

    def _optimistic(self, mu: np.ndarray, s2: np.ndarray, out: np.ndarray | None = None
                    ) -> np.ndarray:
        """mu + beta sqrt(s2 / lam), elementwise (into ``out`` if given), before clipping."""
        q = self._bonus(s2, out=out)
        q += mu
        return q

    def _bonus(self, s2: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The exploration bonus beta sqrt(s2 / lam) (s2 clipped at 0 against rounding)."""
        b = np.maximum(s2, 0.0, out=out)
        b /= self.lam_
        np.sqrt(b, out=b)
        b *= self.beta
        return b

    def _q_from(self, h: int, mu: np.ndarray, s2: np.ndarray) -> np.ndarray:
        """Eq. (9): clip(mu + beta sqrt(s2 / lam), lo_h, hi_h), elementwise (A, N)."""
        q = self._optimistic(mu, s2)
        return np.clip(q, self.clip_[0, h], self.clip_[1, h], out=q)

    def _set_W_mu(self, layer: _Layer) -> None:
        KA = self.action_kernel_
        layer.W_mu = KA[:, layer.ac[: layer.n]].T * layer.alpha[:, None]

    # --- ingestion of a finished episode ------------------------------------------------------
    def _ingest(self, episode: list[tuple]) -> None:
        """Add the pairs of a finished episode: centers, cache columns, samples, cache rows."""
        KA, layers = self.action_kernel_, self._layers
        H = self.horizon_
        new = []
        for h, (raw, a, _, _, _) in enumerate(episode):
            layer = layers[h]
            xs = self._scale(np.asarray(raw)[None])[0]
            g = int(self._group_of[a])
            idx = layer.idx(g)
            kvec = self._kernel(xs[None], layer.Xc[idx])[0] * KA[a, layer.ac[idx]]
            is_center, updates = layer.groups[g].add(kvec, float(KA[a, a]), xs, a, self._kz)
            layer.pending.extend((g, v, c) for v, c in updates)
            if is_center:
                layer.add_center(xs, raw, a, g)
                prev = layers[h - 1] if h else None
                if prev is not None and self._reserve(prev, g, prev.R):
                    prev.cache.add_center(g, self._kernel, prev.rows[: prev.R], xs)
                new.append(h)
        if self._resample() != "once":
            return  # every_episode: the backward pass draws the samples
        for h in new:
            layer = layers[h]
            i = layer.n - 1
            raw, a, r, raw_next, term = episode[h]
            if self._observed_samples:
                nxt_states = np.asarray(raw_next)[None, None]
                rew, ter = np.array([[r]], dtype=np.float64), np.array([[term]])
            else:
                nxt_states, rew, ter = self._simulate(np.asarray(raw)[None], np.array([a]), h)
            layer.rewards[i] = rew[0]
            layer.live[i] = ~ter[0]
            if h == H - 1:
                continue
            live_next = nxt_states[0][layer.live[i]]
            rows = self._finite_rows(live_next) if self._finite else self._scale(live_next)
            R0, R1 = layer.R, layer.R + len(rows)
            layer.rows = _grow(layer.rows, R1)
            if layer.s2.shape[1] < R1:
                layer.s2 = _grow(layer.s2.T, R1).T.copy()
                layer.bonus = _grow(layer.bonus.T, R1).T.copy()
                if layer.mu_fixed is not None:
                    layer.mu_fixed = _grow(layer.mu_fixed.T, R1).T.copy()
            layer.rows[R0:R1] = rows
            layer.R = R1
            if self._finite:
                continue
            nxt = layers[h + 1]
            if self._delta:  # one kernel block per group (no full matrix, no column copies)
                blocks = [self._kernel(rows, nxt.Xc[nxt.idx(g)]) for g in range(self._n_groups)]
            else:
                blocks = self._group_blocks(nxt, self._kernel(rows, nxt.Xc[: nxt.n]))
            if self._reserve(layer, None, R1):
                layer.cache.add_states(blocks)
            layer.s2[:, R0:R1] = self._fresh_s2(nxt, blocks)  # (blocks destroyed)

    def _reserve(self, layer: _Layer, g: int | None, n_states: int) -> bool:
        """Make ``layer.cache`` hold one more center of group g (or none) and ``n_states``
        kept next states; False in streamed mode (no cache, or over ``max_cache_gb``)."""
        if not self._cached:
            return False
        shapes, total = layer.cache.growth(g, n_states)
        held = sum(lay.cache.nbytes for lay in self._layers if lay.cache is not None)
        held += total - layer.cache.nbytes
        if held > self.max_cache_gb * 1e9:  # over budget: recompute kernel rows from now on
            for lay in self._layers:
                lay.cache = None
            self._cached = False
            return False
        layer.cache.reserve(shapes)
        self.cache_bytes_ = max(self.cache_bytes_, held)
        return True

    @staticmethod
    def _finite_rows(states: np.ndarray) -> np.ndarray:
        return np.asarray(states, dtype=np.float64).reshape(-1, 1)

    def _simulate(self, raw: np.ndarray, actions: np.ndarray, h: int):
        base = self._base_env()
        m = self._m()
        out = base.sample_transitions(raw, actions, m, self._sim_rng, step=h)
        if not isinstance(out, tuple | list) or len(out) != 3:
            raise InvalidParameterError(
                f"{type(base).__name__}.sample_transitions broke the weak-simulator contract: "
                "it must return a tuple (next_states, rewards, terminated). Got "
                f"{type(out).__name__}"
                f"{f' of length {len(out)}' if isinstance(out, tuple | list) else ''}.")
        ns, rw, tm = (np.asarray(x) for x in out)
        self._check_draws(ns, rw, tm, len(raw), m, "sample_transitions")
        if not self._can_terminate and tm.any():
            self._refuse_termination("sample_transitions")
        return ns, rw.astype(np.float64, copy=False), tm

    def _check_draws(self, ns: np.ndarray, rw: np.ndarray, tm: np.ndarray, n: int, m: int,
                     where: str) -> None:
        """The weak-simulator contract (riskrl.envs._base): shapes, dtypes, finite rewards
        within the declared reward_bounds (the clip range relies on them)."""
        env = type(self._base_env()).__name__
        shape = (n, m, *self._raw[0])
        if ns.shape != shape or rw.shape != (n, m) or tm.shape != (n, m) or tm.dtype != bool:
            raise InvalidParameterError(
                f"{env}.{where} broke the weak-simulator contract: for {n} pairs and m = {m} "
                f"it must return next_states of shape {shape}, rewards of shape {(n, m)} and "
                f"bool terminated of shape {(n, m)}. Got {ns.shape}, {rw.shape} and "
                f"{tm.dtype} {tm.shape}.")
        if ns.dtype.kind == "f" and not np.isfinite(ns).all():
            raise InvalidParameterError(
                f"{env}.{where} returned non-finite next_states (e.g. "
                f"{float(ns[~np.isfinite(ns)].flat[0])!r}): {self._owner} needs finite states "
                "for its kernel.")
        self._check_rewards(rw, where)

    def _check_rewards(self, rw: Any, where: str) -> None:
        r = np.asarray(rw, dtype=np.float64)
        lo, hi = float(self.clip_[0, self.horizon_ - 1]), float(self.clip_[1, self.horizon_ - 1])
        tol = 1e-9 * max(1.0, abs(lo), abs(hi))
        bad = ~np.isfinite(r) | (r < lo - tol) | (r > hi + tol)
        if bad.any():
            value = float(r[bad].flat[0])
            what = ("a non-finite reward" if not np.isfinite(value) else
                    f"a reward outside the env's reward_bounds ({lo!r}, {hi!r})")
            raise InvalidParameterError(
                f"{type(self._base_env()).__name__}.{where} returned {what}: {value!r}. "
                f"{self._owner} learns from finite rewards and clips Q with those bounds; fix "
                "the env's rewards or its reward_bounds.")

    def _refuse_termination(self, where: str) -> None:
        raise InvalidParameterError(
            f"{type(self._base_env()).__name__} declares can_terminate=False, but {where} "
            f"returned terminated=True: {self._owner}'s clipping range (H - h) [r_min, r_max] "
            "would be wrong. Declare can_terminate=True (or leave it out).")

    # --- the backward pass: Eqs. (7)-(9) --------------------------------------------------------
    def _backward(self) -> None:
        H, layers = self.horizon_, self._layers
        once = self._resample() == "once"
        for h in range(H - 1, -1, -1):
            layer = layers[h]
            n = layer.n
            if n == 0:
                layer.alpha = np.zeros(0)
                self._set_W_mu(layer)
                continue
            if not once:
                ns, rw, tm = self._simulate(layer.raw[:n], layer.ac[:n], h)
                layer.rewards[:n], layer.live[:n] = rw, ~tm
                if h < H - 1:
                    live_next = ns[~tm]
                    layer.rows = (self._finite_rows(live_next) if self._finite
                                  else self._scale(live_next))
                    layer.R = layer.R_old = len(layer.rows)
            values = layer.rewards[:n].copy()
            if h < H - 1:
                V = self._next_values(h, layer, layers[h + 1], once)
                values[layer.live[:n]] += V
            y = layer.y = self._rho(values)
            alpha = np.zeros(n)
            for g, group in enumerate(layer.groups):
                idx = layer.idx(g)
                if len(idx):
                    alpha[idx] = group.coefficients(y[idx])
            layer.alpha = alpha
            self._set_W_mu(layer)
        for layer in layers:
            layer.pending = []
            layer.R_old = layer.R

    def _next_values(self, h: int, layer: _Layer, nxt: _Layer, once: bool) -> np.ndarray:
        """V_{h+1} at the live next states of step h (updating their tracked variances)."""
        R, nn, A = layer.R, nxt.n, self.n_actions_
        if R == 0:
            return np.zeros(0)
        if self._finite:
            states = np.arange(self._n_states)
            V_states = self._q_matrix(h + 1, self._scale(states)).max(axis=0)
            return V_states[layer.rows[:R, 0].astype(np.intp)]
        Xn = nxt.Xc[:nn]
        if once and layer.cache is not None:
            return self._cached_values(h, layer, nxt)
        if once:  # streamed: the kernel rows are recomputed, the variances still tracked
            KA = self.action_kernel_
            cols, targets = [nxt.W_mu], []
            for g, v, coef in nxt.pending:
                idx = nxt.idx(g)
                for a in self._group_actions[g]:
                    col = np.zeros(nn)
                    col[idx] = v if self._delta else v * KA[a, nxt.ac[idx]]
                    cols.append(col[:, None])
                    targets.append((a, coef))
            W = np.hstack(cols) if len(cols) > 1 else nxt.W_mu
            rows = layer.rows
            out = stream_matmul(R, lambda s, e: self._kernel(rows[s:e], Xn), W)
            out = np.ascontiguousarray(out.T)  # (A + updates, R): fast reductions over actions
            _apply_variance_updates(layer, out[A:], targets)
            mu, s2 = out[:A], layer.s2[:, :R]
        elif self._delta:  # every_episode, block-diagonal: one kernel block per action
            mu, s2 = self._fresh_mu_s2(layer.rows[:R], nxt)
        else:
            mu = np.empty((A, R))
            s2 = np.empty((A, R))
            step = 2048
            for s in range(0, R, step):
                e = min(s + step, R)
                Kx = self._kernel(layer.rows[s:e], Xn)
                mu[:, s:e] = (Kx @ nxt.W_mu).T
                s2[:, s:e] = self._fresh_s2(nxt, self._group_blocks(nxt, Kx))
        q = self._optimistic(mu, s2, out=work_array(self, "_work_q", s2.shape))
        # V = max_a clip(q_a) = clip(max_a q_a): clip is monotone
        return np.clip(q.max(axis=0), self.clip_[0, h + 1], self.clip_[1, h + 1])

    def _cached_values(self, h: int, layer: _Layer, nxt: _Layer) -> np.ndarray:
        """V_{h+1} at the kept next states from the cache: per group one streamed pass gives
        mu of the group's actions and the rank-one terms of step h + 1's new center, which
        update the tracked variances; each action's optimistic value is then folded into the
        running maximum while the product's rows are still in cache (rows of R values, no
        (A, R) temporaries). Every part is column-wise, so with ``n_jobs`` threads each takes
        one range of columns of every block (the calling thread one of them): one hand-off
        per step, not per block.

        When step h + 1 is the last one (exact solver), its targets rho(r) never change, so
        its mu is tracked like the variances (:meth:`_tracked_mu`): a group without a new
        center is not read at all, except for the new columns."""
        KA, R = self.action_kernel_, layer.R
        tracked = layer.mu_fixed is not None
        updates: dict[int, list] = {}
        for g, v, coef in nxt.pending:
            updates.setdefault(g, []).append((v, coef))
        plan = []  # per group: its actions, coefficient rows W (or None), update targets, gains
        for g, acts in enumerate(self._group_actions):
            W, targets, gains = None, [], []
            if layer.cache.n[g]:
                idx = nxt.idx(g)
                rows = [nxt.alpha[idx] if self._delta else nxt.W_mu[idx].T]
                for v, coef in updates.get(g, ()):
                    gain = -coef * float(v @ nxt.y[idx]) if tracked else 0.0
                    for a in acts:
                        rows.append(v if self._delta else v * KA[a, nxt.ac[idx]])
                        targets.append((a, coef))
                        gains.append(gain)
                W = np.ascontiguousarray(np.vstack(rows))
                read = R if not tracked else (R - layer.R_old) + (layer.R_old if targets else 0)
                self.cache_bytes_read_ += 8 * layer.cache.n[g] * read
            plan.append((acts, g, W, targets, gains if tracked else None))
        V = work_array(self, "_work_V", (R,))
        n_split = len(self._workers) + 1 if self._pool is not None else 1
        if n_split == 1 or R < _kernel_cache.SPLIT_MIN_STATES:
            self._values_range(layer, plan, 0, R, V, self._scratch_main)
        else:
            cuts = [R * i // n_split // 64 * 64 for i in range(n_split)] + [R]
            futures = [self._pool.submit(self._values_range, layer, plan, cuts[i], cuts[i + 1],
                                         V[cuts[i]: cuts[i + 1]], self._workers[i - 1])
                       for i in range(1, n_split)]
            self._values_range(layer, plan, 0, cuts[1], V[: cuts[1]], self._scratch_main)
            for f in futures:
                f.result()
        # V = max_a clip(q_a) = clip(max_a q_a): clip is monotone
        return np.clip(V, self.clip_[0, h + 1], self.clip_[1, h + 1], out=V)

    def _values_range(self, layer: _Layer, plan: list, start: int, stop: int, V: np.ndarray,
                      scratch: Any) -> None:
        """The columns [start, stop) of :meth:`_cached_values` into ``V`` (its slice)."""
        n = stop - start
        q = work_array(scratch, "q", (n,))
        mid = min(max(layer.R_old, start), stop)  # columns [start, mid) were kept before
        first = True
        for acts, g, W, targets, gains in plan:
            if (gains is None and W is not None and self._delta and len(W) <= 2
                    and use_compiled(layer.cache.n[g], layer.cache.R)):
                # a large block of one action: product, variance update, bonus and maximum
                # in one compiled pass (the same operations as the general path below)
                a = int(acts[0])
                fold_action_values(
                    W, layer.cache.blocks[g], layer.cache.n[g], start, stop,
                    targets[0][1] if targets else 0.0, mid - start,
                    0 if targets else mid - start, layer.s2[a, start:stop],
                    layer.bonus[a, start:stop], self.beta, self.lam_, V, first,
                    work_array(scratch, "products", (len(W), n)))
                first = False
                continue
            mu = None
            if gains is not None:
                mu = self._tracked_mu(layer, g, acts, W, targets, gains, start, mid, stop,
                                      scratch)
            elif W is not None:
                mu = layer.cache.products(g, W, start, stop,
                                          work_array(scratch, "products", (len(W), n)))
                _apply_variance_updates(layer, mu[len(acts):], targets, start, stop)
            updated = {a for a, _ in targets}
            for j, a in enumerate(acts):
                # the bonus changes only where s2 did: the new columns, and the kept ones of
                # the actions whose variances were just updated
                lo = start if a in updated else mid
                bonus = layer.bonus[a, start:stop]
                if stop > lo:
                    self._bonus(layer.s2[a, lo:stop], out=layer.bonus[a, lo:stop])
                if mu is None:  # mu = 0 for a group without centers
                    qa = bonus
                else:
                    qa = np.add(mu[j], bonus, out=V if first else q)
                if first:
                    if qa is not V:
                        V[...] = qa
                else:
                    np.maximum(V, qa, out=V)
                first = False

    @staticmethod
    def _tracked_mu(layer: _Layer, g: int, acts: np.ndarray, W: np.ndarray | None,
                    targets: list, gains: list, start: int, mid: int, stop: int, scratch: Any
                    ) -> np.ndarray:
        """mu of group g's actions at the columns [start, stop) when step h + 1 is the last
        (the columns [start, mid) were kept before this episode).

        Its targets rho(r) are fixed (``resample="once"``), so a new center z changes its mu
        by the Gaussian-process update ``mu(x) += c(x) (y_z - mu(z)) / s`` with
        ``c(x) = k(x) . v`` the products that also update the variances and
        ``(y_z - mu(z)) / s = -coef (v . y)`` (the ``gains``); the other groups' mu do not
        change. Columns kept before this episode are updated that way (only the new center's
        group is read), the new ones get the product with the coefficients. Same numbers as
        the full product to rounding (about 1e-15 relative, checked in the tests)."""
        rows = slice(int(acts[0]), int(acts[-1]) + 1)  # a group's actions are contiguous
        mu = layer.mu_fixed
        if W is None:
            return mu[rows, start:stop]
        k = len(acts)
        if len(W) > k and mid > start:
            c = layer.cache.products(g, W[k:], start, mid,
                                     work_array(scratch, "products", (len(W) - k, mid - start)))
            term = work_array(scratch, "term", (mid - start,))  # (no fresh pages)
            for cj, (a, _), gain in zip(c, targets, gains, strict=True):
                mu[a, start:mid] += np.multiply(cj, gain, out=term)
            _apply_variance_updates(layer, c, targets, start, mid)
        if stop > mid:
            layer.cache.products(g, W[:k], mid, stop, mu[rows, mid:stop])
        return mu[rows, start:stop]

    def _fresh_mu_s2(self, rows: np.ndarray, nxt: _Layer) -> tuple[np.ndarray, np.ndarray]:
        """mu and the unscaled variances (A, R) at fresh rows, per action block (delta kernel):
        tiles of rows x the block's centers, each kernel tile used for mu and then overwritten
        by the triangular product of the variance; tiles run on the thread pool (disjoint
        outputs, same numbers for any number of threads)."""
        A, R, step = self.n_actions_, len(rows), 2048
        mu, s2 = np.zeros((A, R)), np.ones((A, R))
        blocks = []
        for g, group in enumerate(nxt.groups):
            idx = nxt.idx(g)
            if len(idx):  # (inverse factors computed here, before any thread reads them)
                blocks.append((g, nxt.Xc[idx], nxt.alpha[idx], group.inverse_terms()))
        tasks = [(blk, s, min(s + step, R)) for blk in blocks for s in range(0, R, step)]

        def tile(task: tuple) -> None:
            (g, Xg, alpha_g, inv), s, e = task
            Kg = self._kernel(rows[s:e], Xg, out=work_array(self._tls, "tile", (e - s, len(Xg))))
            np.matmul(Kg, alpha_g, out=mu[g, s:e])
            s2[g, s:e] -= quad_terms(inv, Kg, overwrite=True)

        if self._pool is None:
            for task in tasks:
                tile(task)
        else:
            list(self._pool.map(tile, tasks))
        return mu, s2

    # --- acting -------------------------------------------------------------------------------
    def q_values(self, observations: Any, step: int) -> np.ndarray:
        """Optimistic Q of the current estimate at ``step`` (0-based), Eq. (9).

        Parameters
        ----------
        observations : array-like of shape (N, *obs_shape), or (N,) ints for Discrete
        step : int in [0, H)

        Returns
        -------
        ndarray of shape (N, A)
        """
        self._check_fitted()
        h = self._check_step(step, f"{type(self).__name__}.q_values")
        return self._q_matrix(h, self._scale(self._check_observations(observations))).T

    def _check_observations(self, observations: Any, owner: str | None = None) -> np.ndarray:
        space = self.env.observation_space
        owner = owner or f"{type(self).__name__}.q_values"
        if isinstance(space, spaces.Discrete):
            return check_observations(observations, owner, n_states=int(space.n))
        return check_observations(observations, owner, shape=self._raw[0])

    def _q_matrix(self, h: int, X: np.ndarray) -> np.ndarray:
        """Q_h at scaled states X (N, d), as an (A, N) array."""
        layer = self._layers[h]
        Kx = self._kernel(X, layer.Xc[: layer.n])
        mu = (Kx @ layer.W_mu).T
        return self._q_from(h, mu, self._fresh_s2(layer, self._group_blocks(layer, Kx)))

    def act(self, observation: Any, step: int) -> int:
        """Greedy action of the current Q at ``step`` (0-based) at one observation; ties to
        the lowest index (``q_values`` takes batches)."""
        self._check_fitted()
        owner = f"{type(self).__name__}.act"
        h = self._check_step(step)
        space = self.env.observation_space
        one = np.ndim(observation) == 0 if isinstance(space, spaces.Discrete) else (
            np.shape(observation) == tuple(self._raw[0]))
        if not one:
            shape, want = np.shape(observation), tuple(self._raw[0])
            batch = len(shape) == len(want) + 1 and shape[1:] == want
            hint = ("; use q_values(observations, step) for a batch" if batch else
                    " (an observation of another env? this agent was trained on "
                    f"{type(self._base_env()).__name__} observations of shape {want!r})")
            raise InvalidParameterError(
                f"{owner} takes one observation (shape {want!r}). Got shape {shape!r}{hint}.")
        X = self._scale(self._check_observations(observation, owner))
        return int(np.argmax(self._q_matrix(h, X)[:, 0]))

    def _check_fitted(self) -> None:
        if not hasattr(self, "_layers"):
            from riskrl.errors import RiskrlError

            raise RiskrlError(f"This {type(self).__name__} is not trained: call learn() or load().")

    def _check_step(self, step: Any, owner: str | None = None) -> int:
        return check_step(step, self.horizon_, owner or f"{type(self).__name__}.act")

    _greedy = staticmethod(greedy_with_priority)

    # --- learning -----------------------------------------------------------------------------
    def learn(self, n_episodes: int, progress: bool = False, callback: Any = None) -> History:
        """Run ``n_episodes`` episodes of Algorithm 1 (from scratch) and return their history.

        Parameters
        ----------
        n_episodes : int >= 1
            T; also sets the default ``lam = 1 + 1/T``.
        progress : bool, default=False
            Show a tqdm progress bar.
        callback : callable or None, default=None
            ``callback(agent, episode)`` after each episode (its policy is then the one that
            was executed).

        Returns
        -------
        History
            ``returns`` and ``wall_time`` per episode; ``regret`` when the env exposes a
            tabular ``model`` (exact nested regret of each episode's policy, from
            riskrl.planning); ``extra["length"]`` (steps per episode), ``extra["actions"]``
            (T, H; -1 after the episode ended), ``extra["saturated"]`` (per episode, the
            fraction of its decisions where every action's Q sat at the upper clip bound, so
            that the tie-breaking chose; a run of 10 episodes or more whose last half
            averages 0.5 or more warns: beta is too large for the rewards) and, for tabular
            models, ``extra["policy"]`` (T, H, S).
        """
        self._validate_params()
        self._validate_n_episodes(n_episodes)
        check_learn_options(progress, callback, f"{type(self).__name__}.learn")
        n_jobs = self._n_threads()
        with blas_threads(1), ThreadPoolExecutor(n_jobs) if n_jobs > 1 else nullcontext() as pool:
            self._pool, self._tls = pool, threading.local()  # (tls: per-thread work arrays)
            # per-range work arrays of the cached products: the caller's and one per worker
            self._scratch_main = SimpleNamespace()
            self._workers = [SimpleNamespace() for _ in range(n_jobs - 1)]
            try:
                return self._learn(int(n_episodes), progress, callback)
            finally:
                self._pool = self._tls = self._scratch_main = None
                self._workers = []

    def _n_threads(self) -> int:
        n_jobs = getattr(self, "n_jobs", None)
        if n_jobs is None:
            return 1
        return max(1, os.cpu_count() or 1) if n_jobs == -1 else int(n_jobs)

    def _learn(self, n_episodes: int, progress: bool, callback: Any) -> History:
        self._setup(n_episodes)
        from tqdm.auto import tqdm

        env, H, A = self.env, self.horizon_, self.n_actions_
        tracker = _RegretTracker.maybe(self)
        T = int(n_episodes)
        returns, walls, lengths = np.zeros(T), np.zeros(T), np.zeros(T, dtype=np.intp)
        actions = np.full((T, H), -1, dtype=np.intp)
        saturated = np.zeros(T)  # per episode: decisions with every action's Q at the top clip
        t0 = time.perf_counter()
        episode: list[tuple] = []
        for t in tqdm(range(T), disable=not progress, desc=type(self).__name__, leave=False):
            self._ingest(episode)
            self._backward()
            prio = self._tie_rng.random((H, A))
            if tracker is not None:
                tracker.record(self, prio)
            obs, _ = env.reset(seed=self._env_seed if t == 0 else None)
            episode, total = [], 0.0
            for h in range(H):
                # (the env's own observation: no input checks in the training loop)
                q = self._q_matrix(h, self._scale(np.asarray(obs)[None]))[:, 0]
                # (a clip range of width 0 pins every Q at its bound: no bonus to blame)
                saturated[t] += q.min() >= self.clip_[1, h] > self.clip_[0, h]
                a = int(self._greedy(q, prio[h]))
                nobs, r, term, trunc, _ = env.step(a)
                self._check_rewards(r, "step")
                if term and not self._can_terminate:
                    self._refuse_termination("step")
                episode.append((np.asarray(obs), a, float(r), np.asarray(nobs), bool(term)))
                actions[t, h] = a
                total += float(r)
                obs = nobs
                if term or trunc:
                    break
            if tracker is not None:
                tracker.finish(episode[0][0])
            returns[t], lengths[t] = total, len(episode)
            saturated[t] /= len(episode)
            walls[t] = time.perf_counter() - t0
            if callback is not None:
                callback(self, t)
        self._ingest(episode)  # the final estimate uses every episode
        self._backward()
        extra: dict[str, Any] = {"length": lengths, "actions": actions, "saturated": saturated}
        self._warn_if_saturated(saturated)
        regret = None
        if tracker is not None:
            regret, extra["policy"] = tracker.result()
        self.history_ = History(returns=returns, wall_time=walls, regret=regret, extra=extra)
        return self.history_

    def _warn_if_saturated(self, saturated: np.ndarray) -> None:
        """Warn when, over the last half of a run of 10 episodes or more, most greedy decisions
        had every action's Q at its upper clip bound: the bonus then dwarfs the rewards, the
        actions tie and the tie-breaking picks them, whatever the data and the risk measure."""
        if len(saturated) < 10 or not float(getattr(self, "beta", 1.0)) > 0:
            return  # (beta = 0: no bonus, so the bound is the data's own)
        late = float(saturated[len(saturated) // 2:].mean())
        if late < 0.5:
            return
        hi = float(self.clip_[1, 0])
        beta = getattr(self, "beta", None)
        warnings.warn(
            f"{type(self).__name__}: in the last half of the episodes, {late:.0%} of the greedy "
            f"decisions had every action's Q at its upper clip bound (the return bound, "
            f"{hi:.4g} at step 0): the exploration bonus beta * sigma / sqrt(lam) (beta = "
            f"{beta!r}) dwarfs the rewards, so the actions tie and the tie-breaking, not the "
            "data or the risk measure, chooses them. Scale beta to the rewards (e.g. a small "
            "fraction of the return range), or train longer. history_.extra['saturated'] has "
            "the fraction per episode.", UserWarning, stacklevel=3)

    def _validate_n_episodes(self, n_episodes: Any) -> None:
        from numbers import Integral

        from riskrl._validation import Interval, validate_parameter

        validate_parameter("n_episodes", n_episodes, [Interval(Integral, 1, None)],
                           f"{type(self).__name__}.learn")

    # --- persistence: the greedy policy (centers, coefficients, factors) ---------------------
    def save(self, path: Any) -> Any:
        """Write the learned Q (parameters JSON + arrays npz, no pickle); see ``load``."""
        self._check_fitted()
        self._export()
        return super().save(path)

    def _export(self) -> None:
        export_state(self)

    def _after_load(self) -> None:
        restore_state(self)


def _apply_variance_updates(layer: _Layer, products: np.ndarray, targets: list,
                            start: int = 0, stop: int | None = None) -> None:
    """``s2[a] += coef * (k . v)^2`` at the next states that were cached before this episode,
    for the rows ``products[j] = k . v_j`` over the columns [start, stop) and
    ``targets[j] = (a, coef)`` (products destroyed)."""
    stop = layer.R if stop is None else stop
    n_old = min(max(layer.R_old - start, 0), stop - start)  # columns cached before
    for c, (a, coef) in zip(products, targets, strict=True):
        c = c[:n_old]
        c *= c
        c *= coef
        layer.s2[a, start: start + n_old] += c
