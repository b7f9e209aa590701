"""Sampling for the deep preference-based learner: Gymnasium vector envs and embeddings.

Trajectories run in rounds of ``n_envs`` parallel sub-environments of a Gymnasium vector env
(``SyncVectorEnv``, or ``AsyncVectorEnv`` with one worker process per sub-env); each sub-env
runs its own policy parameters. A trajectory is summarised on the fly by per-step sums, from
which the learner's embedding ``phi(xi)`` is built (:data:`FEATURE_NAMES`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from riskrl.agents._deep_policy import ObsNormalizer, policy_forward

__all__ = ["FEATURE_NAMES", "FEATURE_SCALE", "RolloutBatch", "make_vector_env", "rollout",
           "embed"]

#: The trajectory embedding, per-step means over the horizon H: forward velocity ``v``,
#: squared action norm, penalty rate, penalty rate times velocity, ``v^2``. The true return
#: ``H (v - c ||a||^2)`` minus ``H (rate (70 + v))`` is linear in the first four (RA-PbRL's
#: ``r(xi) = <w*, phi(xi)>``); ``v^2`` lets the model express a non-linear taste for speed.
FEATURE_NAMES: tuple[str, ...] = ("velocity", "action_sq", "risk_event", "risk_event_velocity",
                                  "velocity_sq")
#: Fixed typical magnitudes dividing each feature before the reward model (inputs O(1)).
FEATURE_SCALE = np.array([1.0, 1.0, 0.01, 0.05, 10.0])
#: Which features each ``features=`` option of DeepPbRL keeps.
FEATURE_SETS: dict[str, tuple[int, ...]] = {"events": (0, 1, 2, 3, 4), "kinematic": (0, 1, 4)}


@dataclass
class RolloutBatch:
    """Per-trajectory sums of one batch of rollouts (arrays of shape (N,) or (N, k))."""

    sums: np.ndarray          # (N, 5): sums over steps of v, ||a||^2, e, e*v, v^2
    true_return: np.ndarray   # (N,) undiscounted return of the env's reward
    n_events: np.ndarray      # (N,) number of penalty steps
    n_steps: np.ndarray       # (N,) steps taken
    obs_sum: np.ndarray       # (obs_dim,) moments of all observations met
    obs_sumsq: np.ndarray
    obs_count: float


def _make_env(env_id: str, env_kwargs: dict[str, Any]) -> Any:
    import gymnasium

    import riskrl  # noqa: F401  (registers riskrl/ ids in a fresh worker process)

    return gymnasium.make(env_id, disable_env_checker=True, **env_kwargs)


def make_vector_env(env_id: str, n_envs: int, vectorization: str,
                    env_kwargs: dict[str, Any]) -> Any:
    """``n_envs`` copies of ``env_id`` in a Gymnasium ``SyncVectorEnv`` or ``AsyncVectorEnv``."""
    from gymnasium.vector import AsyncVectorEnv, SyncVectorEnv

    fns = [functools.partial(_make_env, env_id, dict(env_kwargs)) for _ in range(n_envs)]
    if vectorization == "async":
        return AsyncVectorEnv(fns)
    return SyncVectorEnv(fns)


def _info(infos: dict[str, Any], key: str, n: int) -> np.ndarray:
    if key not in infos:
        return np.zeros(n)
    return np.where(infos.get(f"_{key}", True), np.asarray(infos[key], dtype=np.float64), 0.0)


def rollout(venv: Any, params: np.ndarray, seeds: Sequence[int], horizon: int,
            normalizer: ObsNormalizer, hidden: Sequence[int],
            action_dtype: Any = None) -> RolloutBatch:
    """Run one trajectory per row of ``params`` (reset with the matching seed), ``horizon``
    steps at most; rounds of ``venv.num_envs`` (the last round padded, padding discarded).
    ``action_dtype``: the actions are cast to it before each step (float32: what
    ``DeepPbRL.act`` returns); None keeps the policy's float64."""
    n_envs = venv.num_envs
    obs_dim = venv.single_observation_space.shape[0]
    act_dim = venv.single_action_space.shape[0]
    n = params.shape[0]
    sums = np.zeros((n, 5))
    ret, events, steps = np.zeros(n), np.zeros(n), np.zeros(n)
    o_sum, o_sq, o_cnt = np.zeros(obs_dim), np.zeros(obs_dim), 0.0
    for start in range(0, n, n_envs):
        idx = np.minimum(np.arange(start, start + n_envs), n - 1)
        real = np.arange(start, start + n_envs) < n
        obs, _ = venv.reset(seed=[int(seeds[i]) for i in idx])
        alive = np.ones(n_envs, dtype=bool)
        acc = np.zeros((n_envs, 5))
        r_acc, e_acc, s_acc = np.zeros(n_envs), np.zeros(n_envs), np.zeros(n_envs)
        for _ in range(int(horizon)):
            live = alive & real
            o_sum += obs[live].sum(axis=0)
            o_sq += (obs[live] ** 2).sum(axis=0)
            o_cnt += float(live.sum())
            actions = policy_forward(params[idx], normalizer.normalize(obs), obs_dim, act_dim,
                                     hidden)
            if action_dtype is not None:
                actions = actions.astype(action_dtype)
            obs, reward, terminated, truncated, infos = venv.step(actions)
            v = _info(infos, "x_velocity", n_envs)
            e = _info(infos, "risk_event", n_envs)
            a2 = (np.asarray(actions, dtype=np.float64) ** 2).sum(axis=1)
            acc += alive[:, None] * np.stack([v, a2, e, e * v, v * v], axis=1)
            r_acc += alive * np.asarray(reward, dtype=np.float64)
            e_acc += alive * e
            s_acc += alive
            alive &= ~(np.asarray(terminated) | np.asarray(truncated))
            if not alive.any():
                break
        rows = idx[real]
        sums[rows], ret[rows], events[rows], steps[rows] = (acc[real], r_acc[real], e_acc[real],
                                                            s_acc[real])
    return RolloutBatch(sums, ret, events, steps, o_sum, o_sq, o_cnt)


def embed(sums: np.ndarray, horizon: int, feature_set: str) -> np.ndarray:
    """The scaled embedding ``phi(xi) / FEATURE_SCALE`` (per-step means over ``horizon``)."""
    cols = list(FEATURE_SETS[feature_set])
    return (np.asarray(sums, dtype=np.float64) / float(horizon) / FEATURE_SCALE)[:, cols]
