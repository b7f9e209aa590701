"""Per-step state of the kernel learners, their persistence and the tabular regret tracker.

Private helpers of :mod:`riskrl.agents._kernel_ovi` (RA-UCB, KOVI).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from riskrl.agents._kernel_ridge import quad_terms
from riskrl.agents._kernels import StateKernel, action_kernel_matrix
from riskrl.errors import InvalidParameterError

__all__ = ["Layer", "grow", "export_state", "restore_state", "LoadedGroup", "RegretTracker"]


def grow(buf: np.ndarray, n: int) -> np.ndarray:
    """``buf`` with room for ``n`` rows (doubling; the old rows are kept)."""
    if n <= buf.shape[0]:
        return buf
    new = np.zeros((max(n, 2 * buf.shape[0]),) + buf.shape[1:], dtype=buf.dtype)
    new[: buf.shape[0]] = buf
    return new


class Layer:
    """Everything of one step h: regression centers, their samples, cache and variances."""

    def __init__(self, d: int, raw_shape: tuple, raw_dtype: Any, m: int, A: int, groups: list):
        self.Xc = np.zeros((8, d))  # scaled states of the centers
        self.raw = np.zeros((8,) + raw_shape, dtype=raw_dtype)  # the env's own form
        self.ac = np.zeros(8, dtype=np.intp)
        self.gc = np.zeros(8, dtype=np.intp)
        self.n = 0
        self.groups = groups
        self.rewards = np.zeros((8, m))
        self.live = np.zeros((8, m), dtype=bool)
        self.rows = np.zeros((8, d))  # scaled live next states
        self.R = 0
        self.R_old = 0
        self.cache: Any = None  # KernelCache of (centers of step h + 1) x (kept next states)
        self.s2 = np.zeros((A, 8))  # tracked unscaled variances, one row per action
        self.bonus = np.zeros((A, 8))  # beta sqrt(s2 / lam) of the cached path, kept with s2
        # tracked mu of step h + 1 at the kept next states, when h + 1 is the last step
        self.mu_fixed: np.ndarray | None = None
        self.y = np.zeros(0)  # the regression targets of the last backward pass
        self.pending: list[tuple[int, np.ndarray, float]] = []  # updates for layer h - 1
        self.alpha = np.zeros(0)
        self.W_mu = np.zeros((0, A))

    def idx(self, g: int) -> np.ndarray:
        """Indices of group g's centers (rebuilt once after each change of ``n``)."""
        if getattr(self, "_idx_n", -1) != self.n:
            gc = self.gc[: self.n]
            self._idx = [np.flatnonzero(gc == k) for k in range(len(self.groups))]
            self._idx_n = self.n
        return self._idx[g]

    def add_center(self, xs: np.ndarray, raw: Any, a: int, g: int) -> None:
        n = self.n
        for name in ("Xc", "raw", "ac", "gc", "rewards", "live"):
            setattr(self, name, grow(getattr(self, name), n + 1))
        self.Xc[n], self.raw[n], self.ac[n], self.gc[n] = xs, raw, a, g
        self.n = n + 1


def env_signature(env: Any) -> np.ndarray:
    """What a saved Q needs of its env: ``[A, H, S, *obs_shape]`` (S = 0 for a Box space)."""
    base = getattr(env, "unwrapped", env)
    obs = env.observation_space
    n_states = int(obs.n) if isinstance(obs, spaces.Discrete) else 0
    shape = () if n_states else tuple(obs.shape)
    return np.array([int(env.action_space.n), int(base.horizon), n_states, *shape],
                    dtype=np.int64)


def _describe(sig: np.ndarray) -> str:
    A, H, S, *shape = (int(x) for x in sig)
    space = f"{S} states" if S else f"observations of shape {tuple(shape)}"
    return f"{A} actions, horizon {H}, {space}"


def export_state(agent: Any) -> None:
    """Flatten the learned Q (centers, coefficients, factors) into agent attributes."""
    agent.env_signature_ = env_signature(agent.env)
    c, ca, cg, cl, al, fac, meta = [], [], [], [], [], [], []
    for h, layer in enumerate(agent._layers):
        n = layer.n
        c.append(layer.Xc[:n])
        ca.append(layer.ac[:n])
        cg.append(layer.gc[:n])
        cl.append(np.full(n, h))
        al.append(layer.alpha)
        for g, group in enumerate(layer.groups):  # the inverse factors F_i^-1 of quad_terms
            for Finv, coef in group.inverse_terms():
                fac.append(np.asfortranarray(Finv).ravel(order="F"))
                meta.append([h, g, Finv.shape[0], coef])
    d = agent._raw[2]
    agent.centers_ = np.concatenate(c) if c else np.zeros((0, d))
    agent.center_actions_ = np.concatenate(ca)
    agent.center_groups_ = np.concatenate(cg)
    agent.center_layers_ = np.concatenate(cl)
    agent.alpha_ = np.concatenate(al)
    agent.factors_ = np.concatenate(fac) if fac else np.zeros(0)
    agent.factor_meta_ = np.array(meta, dtype=np.float64).reshape(-1, 4)


def restore_state(agent: Any) -> None:
    """Rebuild the layers of a loaded agent from the flat arrays (prediction only)."""
    env, owner = agent.env, type(agent).__name__
    if env is None:
        raise InvalidParameterError(
            f"{owner}.load needs the environment the agent was trained on: "
            f"{owner}.load(path, env).")
    try:
        sig = env_signature(env)
    except (AttributeError, TypeError):
        raise InvalidParameterError(
            f"The env passed to {owner}.load must have a Discrete action space, a Box or "
            f"Discrete observation space and a horizon. Got {env!r}.") from None
    saved = getattr(agent, "env_signature_", None)  # (absent from files of older versions)
    if saved is not None and not np.array_equal(np.asarray(saved), sig):
        raise InvalidParameterError(
            f"The env passed to {owner}.load does not match the one the agent was trained "
            f"on: it has {_describe(sig)}; the saved agent needs {_describe(np.asarray(saved))}.")
    A = int(env.action_space.n)
    agent.n_actions_ = A
    obs = env.observation_space
    if isinstance(obs, spaces.Discrete):
        agent._raw = ((), np.int64, 1)
    else:
        agent._raw = (tuple(obs.shape), np.float64, int(np.prod(obs.shape)))
    _check_saved_arrays(agent, A)
    agent.horizon_ = int(agent.clip_.shape[1] - 1)
    agent.lam_ = float(agent.lam_)
    agent._delta = isinstance(agent.action_kernel, str)
    agent._kernel = StateKernel(agent.kernel, agent.length_scale, getattr(agent, "nu", 2.5))
    agent._n_groups = A if agent._delta else 1
    agent._group_of = np.arange(A) if agent._delta else np.zeros(A, dtype=np.intp)
    agent._group_actions = [np.flatnonzero(agent._group_of == g) for g in range(agent._n_groups)]
    terms: dict[tuple[int, int], list] = {}  # inverse factors F_i^-1 per (step, group)
    offset = 0
    for h, g, size, coef in agent.factor_meta_:
        k = int(size) ** 2
        F = np.asfortranarray(agent.factors_[offset: offset + k].reshape(int(size), int(size),
                                                                       order="F"))
        terms.setdefault((int(h), int(g)), []).append((F, float(coef)))
        offset += k
    agent._layers = []
    for h in range(agent.horizon_):
        sel = agent.center_layers_ == h
        groups = [LoadedGroup(terms.get((h, g), [])) for g in range(agent._n_groups)]
        layer = Layer(agent._raw[2], agent._raw[0], agent._raw[1], 1, A, groups)
        layer.Xc = agent.centers_[sel].reshape(-1, agent._raw[2])
        layer.ac = agent.center_actions_[sel].astype(np.intp)
        layer.gc = agent.center_groups_[sel].astype(np.intp)
        layer.n = int(sel.sum())
        layer.alpha = agent.alpha_[sel]
        agent._set_W_mu(layer)
        agent._layers.append(layer)


def _check_saved_arrays(agent: Any, A: int) -> None:
    """The arrays of a loaded ``state.npz`` must fit together and with ``params.json``: the
    factors are used through BLAS calls that read and write by their sizes, so a mismatch
    would corrupt memory or give a wrong Q silently (files of older versions carry no
    checksum; see ``BaseAgent.load``)."""
    owner = type(agent).__name__

    def bad(what: str) -> InvalidParameterError:
        return InvalidParameterError(
            f"{owner}.load: the saved state.npz is inconsistent ({what}): the file was "
            "changed after saving, or its arrays come from different saves. Save the agent "
            "again.")

    def arr(name: str, ndim: int, kind: str) -> np.ndarray:
        if getattr(agent, name, None) is None:
            raise bad(f"{name} is missing")
        x = np.asarray(getattr(agent, name))
        if x.ndim != ndim or x.dtype.kind not in kind:
            raise bad(f"{name} has shape {x.shape} and dtype {x.dtype}")
        if x.dtype.kind == "f" and not np.isfinite(x).all():
            raise bad(f"{name} holds NaN or infinite values")
        return x

    clip, lam = arr("clip_", 2, "f"), arr("lam_", 0, "f")
    H = int(getattr(agent.env, "unwrapped", agent.env).horizon)
    if clip.shape != (2, H + 1) or not (clip[0] <= clip[1]).all():
        raise bad(f"clip_ has shape {clip.shape}, not (2, horizon + 1) = (2, {H + 1}) with "
                  "lower <= upper bounds")
    if not lam > 0:
        raise bad(f"lam_ = {float(lam)!r} is not positive")
    if not np.array_equal(arr("action_kernel_", 2, "f"),
                          action_kernel_matrix(agent.action_kernel, A, owner)):
        raise bad("action_kernel_ differs from the action_kernel of params.json")
    delta = isinstance(agent.action_kernel, str)
    n_groups = A if delta else 1
    d = agent._raw[2]
    centers = arr("centers_", 2, "f")
    N = centers.shape[0]
    if centers.shape[1] != d:
        raise bad(f"centers_ has shape {centers.shape}, not (n, {d})")
    ints = {name: arr(name, 1, "iu") for name in
            ("center_actions_", "center_groups_", "center_layers_")}
    alpha = arr("alpha_", 1, "f")
    if any(len(x) != N for x in (*ints.values(), alpha)):
        raise bad(f"center arrays of lengths {[len(x) for x in (*ints.values(), alpha)]} "
                  f"for {N} centers")
    a, g, h = ints["center_actions_"], ints["center_groups_"], ints["center_layers_"]
    if N and not (a.min() >= 0 and a.max() < A and h.min() >= 0 and h.max() < H
                  and np.array_equal(g, a if delta else np.zeros_like(a))):
        raise bad("center actions, groups or steps out of range")
    meta, factors = arr("factor_meta_", 2, "f"), arr("factors_", 1, "f")
    if meta.shape[1:] != (4,):
        raise bad(f"factor_meta_ has shape {meta.shape}, not (k, 4)")
    fh, fg, size = meta[:, 0], meta[:, 1], meta[:, 2]
    if len(meta) and not ((meta[:, :3] == np.round(meta[:, :3])).all() and fh.min() >= 0
                          and fh.max() < H and fg.min() >= 0 and fg.max() < n_groups
                          and size.min() >= 1):
        raise bad("factor steps, groups or sizes out of range")
    if int((size ** 2).sum()) != factors.size:
        raise bad(f"factor_meta_ describes {int((size ** 2).sum())} factor entries, "
                  f"factors_ holds {factors.size}")
    counts = np.zeros((H, n_groups), dtype=np.int64)
    np.add.at(counts, (h, g), 1)
    terms = np.zeros((H, n_groups), dtype=np.int64)
    np.add.at(terms, (fh.astype(np.intp), fg.astype(np.intp)), 1)
    sized = counts[fh.astype(np.intp), fg.astype(np.intp)]
    if not (np.array_equal(size, sized) and np.array_equal(terms > 0, counts > 0)):
        raise bad("the factors' sizes do not match the numbers of centers per step and group")


class LoadedGroup:
    """The prediction part of a group, rebuilt from its saved inverse factors."""

    def __init__(self, inverse_terms: list):
        self._inverse = inverse_terms

    def quad(self, Kc: np.ndarray, overwrite: bool = False) -> np.ndarray:
        return quad_terms(self._inverse, Kc, overwrite)

    def inverse_terms(self) -> list:
        return self._inverse


class RegretTracker:
    """Exact per-episode nested regret on tabular models (riskrl.planning)."""

    def __init__(self, agent: Any, model: Any, risk: Any):
        from riskrl.planning import nested_policy_value, nested_value_iteration

        self.model, self.risk = model, risk
        self._eval = nested_policy_value
        _, self.V_star, _ = nested_value_iteration(model, risk)
        self.regret: list[float] = []
        self.policies: list[np.ndarray] = []

    @classmethod
    def maybe(cls, agent: Any) -> RegretTracker | None:
        model = getattr(agent._base_env(), "model", None)
        if model is None or not hasattr(model, "P") or not isinstance(
                agent.env.observation_space, spaces.Discrete):
            return None
        return cls(agent, model, agent._objective())

    def record(self, agent: Any, prio: np.ndarray) -> None:
        S = self.model.n_states
        states = np.arange(S)
        pi = np.stack([agent._greedy(agent.q_values(states, h), prio[h])
                       for h in range(agent.horizon_)])
        self.policies.append(pi)
        self._V_pi = self._eval(self.model, self.risk, pi)

    def finish(self, s0: Any) -> None:
        s0 = int(s0)
        self.regret.append(float(self.V_star[0, s0] - self._V_pi[0, s0]))

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.regret), np.stack(self.policies)
