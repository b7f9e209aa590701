"""A tiny tabular learner used as a stand-in agent by the experiment-runner tests.

Epsilon-greedy Monte-Carlo control on ``riskrl/TabularMDP-v0``; its per-episode regret is
the exact nested-risk regret of its greedy policy, computed by a small backward induction
here (independent of ``riskrl.planning``). It is deterministic given ``seed``, saves and
loads through ``BaseAgent``, and is referenced by the configs as
``"standin_agent:TabularStandIn"`` (importable in spawned and Ray workers via sys.path).
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np

from riskrl.agents._base import BaseAgent, History
from riskrl.risk import risk_measure


def nested_values(model: Any, rho: Any, policy: np.ndarray | None = None) -> np.ndarray:
    """V[h, s] of the nested risk ``rho`` (optimal, or of a Markov ``policy`` (H, S))."""
    H, S = model.horizon, model.n_states
    V = np.zeros((H + 1, S))
    for h in range(H - 1, -1, -1):
        nxt = np.broadcast_to(V[h + 1], model.P[h].shape)
        Q = model.R[h] + rho(nxt, weights=model.P[h], axis=-1)
        V[h] = Q.max(axis=1) if policy is None else Q[np.arange(S), policy[h]]
    return V


class TabularStandIn(BaseAgent):
    _state_attributes: ClassVar[tuple[str, ...]] = ("Q_",)

    def __init__(self, env: Any, risk: Any = "cvar:0.1", epsilon: float = 0.3, seed: int = 0):
        self.env = env
        self.risk = risk
        self.epsilon = epsilon
        self.seed = seed

    @classmethod
    def _param_from_json(cls, name: str, value: Any) -> Any:
        return risk_measure(value) if name == "risk" else value

    def learn(self, n_episodes: int, progress: bool = False) -> History:
        if n_episodes < 1:
            raise ValueError(f"n_episodes must be >= 1. Got {n_episodes!r}.")
        rng = np.random.default_rng(self.seed)
        model = self.env.unwrapped.model
        rho = risk_measure(self.risk)
        H, S, A = model.horizon, model.n_states, model.n_actions
        self.Q_ = np.zeros((H, S, A))
        counts = np.zeros((H, S, A))
        v_star = nested_values(model, rho)[0] @ model.initial_distribution
        returns, regret, wall = [], [], []
        start = time.perf_counter()
        for _ in range(n_episodes):
            obs, _ = self.env.reset(seed=int(rng.integers(2**31)))
            visits, rewards = [], []
            for h in range(H):
                greedy = int(np.argmax(self.Q_[h, obs]))
                a = int(rng.integers(A)) if rng.random() < self.epsilon else greedy
                nxt, r, term, trunc, _ = self.env.step(a)
                visits.append((h, obs, a))
                rewards.append(float(r))
                obs = nxt
                if term or trunc:
                    break
            togo = np.cumsum(rewards[::-1])[::-1]
            for (h, s, a), g in zip(visits, togo):
                counts[h, s, a] += 1
                self.Q_[h, s, a] += (g - self.Q_[h, s, a]) / counts[h, s, a]
            policy = self.Q_.argmax(axis=2)
            v_pi = nested_values(model, rho, policy)[0] @ model.initial_distribution
            returns.append(sum(rewards))
            regret.append(v_star - v_pi)
            wall.append(time.perf_counter() - start)
        return History(np.array(returns), np.array(wall), np.array(regret))

    def act(self, observation: Any, step: int) -> int:
        return int(np.argmax(self.Q_[step, int(observation)]))


class CrashOnceStandIn(TabularStandIn):
    """Kills its worker process (as a segfault or the OOM killer would) the first time it
    learns, i.e. while ``marker`` does not exist yet; learns like TabularStandIn after that."""

    def __init__(self, env: Any, risk: Any = "cvar:0.1", epsilon: float = 0.3, seed: int = 0,
                 marker: str = ""):
        super().__init__(env, risk=risk, epsilon=epsilon, seed=seed)
        self.marker = marker

    def learn(self, n_episodes: int, progress: bool = False) -> History:
        import os

        if self.marker and not os.path.exists(self.marker):
            open(self.marker, "w").close()
            os._exit(1)
        return super().learn(n_episodes, progress)


class CrashSeedZeroStandIn(TabularStandIn):
    """Kills its worker process every time it learns with seed 0 (a cell that always
    crashes); learns like TabularStandIn otherwise."""

    def learn(self, n_episodes: int, progress: bool = False) -> History:
        import os

        if self.seed == 0:
            os._exit(1)
        return super().learn(n_episodes, progress)


class FailingStandIn(TabularStandIn):
    """Raises in learn, every time (a failure that a retry repeats)."""

    def learn(self, n_episodes: int, progress: bool = False) -> History:
        raise RuntimeError("this stand-in always fails")
