"""Fine-grid nested risk planner for 2-D continuous environments with angular slip.

For an environment such as ``riskrl/RobotNavigation-v0`` whose transition is a vectorised
function of the position, the action and a slip angle phi ~ U(-pi, pi), the nested (iterated)
risk Bellman equation::

    Q_h(x, a) = rho_phi( r(x, a, phi) + [not terminated] * V_{h+1}(x'(x, a, phi)) ),
    V_h(x) = max_a Q_h(x, a),    V_H = 0,

is solved on a regular grid over the room: ``V_{h+1}`` is interpolated bilinearly at the
slipped next positions, and the law of phi is replaced by ``n_angles`` equally spaced angles
(midpoint rule on (-pi, pi)), i.e. equally weighted atoms, to which any risk measure of
:mod:`riskrl.risk` is applied (RA-UCB, Lam et al., ICLR 2023, Eq. (2); the nested objective of
Du et al., ICLR 2023). Everything is vectorised over grid nodes, actions and angles; the
transitions are computed once (stationary dynamics) and reused by every backup.

The backup is applied at every node, including nodes inside terminal regions (the env's
``transition`` is the continuous extension of the dynamics there), so that interpolation just
outside the cliff uses values continued from outside rather than the value 0 of an ended
episode. Steps are 0-based: ``Q[h]`` is the h-th decision, ``V[H] = 0``.

The environment must offer ``transition(states (..., 2), actions, angles) -> (next_states,
rewards, terminated)``, ``horizon``, a ``Discrete`` action space and a 2-D ``Box``
observation space starting at the origin (``width``/``height`` are read from its upper bound).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

import numpy as np

from riskrl._validation import Interval, check_random_state, validate_parameter, validate_params
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

__all__ = [
    "GridPlanner",
    "Rollouts",
    "nested_policy_value",
    "no_slip_route",
    "route_study",
    "simulate",
]

Policy = Callable[[int, np.ndarray], np.ndarray]


def _resolve_risk(risk: Any, owner: str) -> Callable:
    if isinstance(risk, str):
        from riskrl.risk import risk_measure

        return risk_measure(risk)
    if not callable(risk):
        raise InvalidParameterTypeError(
            f"The 'risk' parameter of {owner} must be a riskrl.risk measure (a callable "
            f"rho(values, weights=None, axis=-1)) or a string such as 'cvar:0.1'. Got {risk!r} "
            "instead."
        )
    return risk


def _check_env(env: Any, owner: str) -> Any:
    base = getattr(env, "unwrapped", env)
    needed = ("transition", "horizon", "action_space", "observation_space")
    if not all(hasattr(base, n) for n in needed) or getattr(base.observation_space, "shape",
                                                              None) != (2,):
        raise InvalidParameterTypeError(
            f"{owner} needs a 2-D continuous environment with a vectorised "
            "transition(states, actions, angles) (such as riskrl/RobotNavigation-v0). Got "
            f"{type(base).__name__} instead."
        )
    return base


class GridPlanner:
    """Nested risk dynamic programming on a regular grid with bilinear interpolation.

    Parameters
    ----------
    env : RobotNavigationEnv (or another env with the same ``transition`` interface)
    risk : riskrl.risk measure or str
        Any measure ``rho(values, weights=None, axis=-1)`` (``Expectation()``,
        ``CVaR(0.1)``, ...) or its string form (``"cvar:0.1"``).
    resolution : float > 0, default=0.1
        Grid spacing; it must divide the room's width and height.
    n_angles : int >= 1, default=48
        Slip angles phi_k = -pi + (k + 1/2) 2 pi / n_angles, equally weighted.

    Attributes
    ----------
    xs_, ys_ : ndarray of shape (nx,), (ny,)
        Grid coordinates.
    Q_ : ndarray of shape (H, nx, ny, n_actions)
    V_ : ndarray of shape (H + 1, nx, ny)
    policy_ : int ndarray of shape (H, nx, ny)
        Greedy actions at the nodes (the first maximiser on ties).
    start_value_ : float
        ``V_0`` at the env's start position (bilinear).

    References
    ----------
    Lam, Verma, Low, Jaillet. Risk-Aware Reinforcement Learning with Coherent Risk Measures
    and Non-Linear Function Approximation. ICLR 2023, Eq. (2) (nested risk Bellman equation).
    """

    _parameter_constraints = {
        "env": "no_validation",
        "risk": "no_validation",
        "resolution": [Interval(Real, 0, None, closed="neither")],
        "n_angles": [Interval(Integral, 1, None, closed="left")],
    }

    def __init__(self, env: Any, risk: Any, resolution: float = 0.1, n_angles: int = 48):
        self.env = env
        self.risk = risk
        self.resolution = resolution
        self.n_angles = n_angles

    # ------------------------------------------------------------------ setup
    def _setup(self) -> None:
        # Set up again whenever a parameter changed since the last setup (set_params-style
        # edits of risk, resolution, n_angles or env between two plan() calls).
        key = (id(self.env), _env_signature(self.env), repr(self.risk), repr(self.resolution),
               repr(self.n_angles))
        if getattr(self, "_setup_key", None) == key:
            return
        owner = type(self).__name__
        validate_params(self)
        self._env = _check_env(self.env, owner)
        self._rho = _resolve_risk(self.risk, owner)
        high = np.asarray(self._env.observation_space.high, dtype=np.float64)
        counts = high / self.resolution
        if np.any(np.abs(counts - np.round(counts)) > 1e-9 * np.maximum(counts, 1.0)):
            raise InvalidParameterError(
                f"The 'resolution' parameter of {owner} must divide the room "
                f"{high.tolist()!r}, e.g. 0.25, 0.2, 0.1 or 0.05. Got {self.resolution!r} "
                "instead."
            )
        nx, ny = (np.round(counts).astype(int) + 1).tolist()
        self.xs_ = np.linspace(0.0, high[0], nx)
        self.ys_ = np.linspace(0.0, high[1], ny)
        self._high = high
        k = np.arange(self.n_angles)
        self.angles_ = -np.pi + (k + 0.5) * (2.0 * np.pi / self.n_angles)
        self.n_actions_ = int(self._env.action_space.n)
        self.nodes_ = np.stack(np.meshgrid(self.xs_, self.ys_, indexing="ij"), -1).reshape(-1, 2)
        G, A, K = len(self.nodes_), self.n_actions_, self.n_angles
        self._rewards = np.empty((G, A, K))
        self._cont = np.empty((G, A, K), dtype=bool)
        idx, fx, fy = np.empty((G, A, K), np.int32), np.empty((G, A, K)), np.empty((G, A, K))
        for a in range(A):  # one action at a time keeps the temporaries small
            nxt, self._rewards[:, a], term = self._env.transition(
                self.nodes_[:, None, :], a, self.angles_[None, :])
            self._cont[:, a] = ~term
            idx[:, a], fx[:, a], fy[:, a] = self._weights(nxt)
        self._interp = (idx, fx, fy)
        self._setup_key = key

    def _weights(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bilinear interpolation data: flat lower-left node index and the two fractions."""
        nx, ny = len(self.xs_), len(self.ys_)
        u = np.clip(positions[..., 0], 0.0, self._high[0]) / self._high[0] * (nx - 1)
        v = np.clip(positions[..., 1], 0.0, self._high[1]) / self._high[1] * (ny - 1)
        i0 = np.minimum(np.floor(u).astype(np.int32), nx - 2)
        j0 = np.minimum(np.floor(v).astype(np.int32), ny - 2)
        return i0 * ny + j0, u - i0, v - j0

    def _interpolate(self, V: np.ndarray, interp: tuple) -> np.ndarray:
        idx, fx, fy = interp
        ny = len(self.ys_)
        flat = V.reshape(-1)
        low = flat[idx] * (1.0 - fy) + flat[idx + 1] * fy
        high = flat[idx + ny] * (1.0 - fy) + flat[idx + ny + 1] * fy
        return low * (1.0 - fx) + high * fx

    def _q_nodes(self, V_next: np.ndarray) -> np.ndarray:
        """Q at all nodes, shape (G, A), from V_{h+1} on the grid."""
        atoms = self._rewards + np.where(self._cont, self._interpolate(V_next, self._interp), 0.0)
        return np.asarray(self._rho(atoms, axis=-1), dtype=np.float64)

    # ------------------------------------------------------------------ API
    def plan(self) -> GridPlanner:
        """Backward induction over h = H-1, ..., 0; sets ``Q_``, ``V_``, ``policy_``."""
        self._setup()
        H, shape = self._env.horizon, (len(self.xs_), len(self.ys_))
        self.Q_ = np.empty((H, *shape, self.n_actions_))
        self.V_ = np.zeros((H + 1, *shape))
        for h in range(H - 1, -1, -1):
            q = self._q_nodes(self.V_[h + 1])
            self.Q_[h] = q.reshape(*shape, -1)
            self.V_[h] = q.max(axis=-1).reshape(shape)
        self.policy_ = np.argmax(self.Q_, axis=-1)
        self.start_value_ = self.value_at(self.V_[0], self._start())
        return self

    def _start(self) -> np.ndarray:
        return _start_of(self._env)

    def value_at(self, V: np.ndarray, positions: np.ndarray) -> np.ndarray | float:
        """Bilinear interpolation of a grid function ``V`` (nx, ny) at ``positions`` (..., 2)."""
        self._setup()
        p = _check_positions(self._env, positions, "positions", f"{type(self).__name__}.value_at")
        out = self._interpolate(np.asarray(V, dtype=np.float64), self._weights(p))
        return float(out) if p.ndim == 1 else out

    def lookahead(self, step: int, positions: np.ndarray) -> np.ndarray:
        """Q_step at arbitrary positions (N, 2) by one exact backup of ``V_[step + 1]``."""
        self._check_fitted()
        owner = f"{type(self).__name__}.lookahead"
        validate_parameter("step", step, [Interval(Integral, 0, self._env.horizon - 1)], owner)
        p = _check_positions(self._env, positions, "positions", owner).reshape(-1, 2)
        actions = np.arange(self.n_actions_)
        nxt, rew, term = self._env.transition(p[:, None, None, :], actions[None, :, None],
                                              self.angles_[None, None, :])
        vn = self._interpolate(self.V_[step + 1], self._weights(nxt))
        return np.asarray(self._rho(rew + np.where(term, 0.0, vn), axis=-1), dtype=np.float64)

    def act(self, step: int, positions: np.ndarray) -> np.ndarray:
        """Greedy actions (N,) at ``positions`` (N, 2): argmax of :meth:`lookahead`.

        At grid nodes this is exactly ``policy_``; between nodes the one-step lookahead sees
        the true rewards and terminations (the cliff edge) instead of interpolated Q values.
        """
        self._check_fitted()
        validate_parameter("step", step, [Interval(Integral, 0, self._env.horizon - 1)],
                           f"{type(self).__name__}.act")
        return np.argmax(self.lookahead(step, positions), axis=-1)

    def evaluate(self, policy: Policy) -> np.ndarray:
        """Nested risk value (H + 1, nx, ny) of ``policy(step, positions (N, 2)) -> (N,)``."""
        self._setup()
        if not callable(policy):
            raise InvalidParameterTypeError(
                f"'policy' must be a callable policy(step, positions) -> actions. Got {policy!r}."
            )
        H, shape = self._env.horizon, (len(self.xs_), len(self.ys_))
        V = np.zeros((H + 1, *shape))
        rows = np.arange(len(self.nodes_))
        for h in range(H - 1, -1, -1):
            a = _actions(policy, h, self.nodes_, self.n_actions_)
            atoms = self._rewards[rows, a] + np.where(
                self._cont[rows, a], self._interpolate(V[h + 1], tuple(
                    x[rows, a] for x in self._interp)), 0.0)
            V[h] = np.asarray(self._rho(atoms, axis=-1)).reshape(shape)
        return V

    def _check_fitted(self) -> None:
        if not hasattr(self, "V_"):
            raise InvalidParameterError(f"{type(self).__name__} is not planned yet: call plan().")


def _env_signature(env: Any) -> str:
    """The env's constructor parameters as text: an env edited in place (``env.slip = 0.5``)
    between two ``plan()`` calls sets the planner up again instead of reusing stale
    transitions."""
    import inspect

    base = getattr(env, "unwrapped", env)
    try:
        names = [p for p in inspect.signature(type(base).__init__).parameters if p != "self"]
    except (TypeError, ValueError):
        return ""
    return repr([(name, getattr(base, name, None)) for name in names])


def _start_of(base: Any) -> np.ndarray:
    start = getattr(base, "start", None)
    return np.asarray(base.reset()[0] if start is None else start, dtype=np.float64)


def _check_positions(base: Any, positions: Any, name: str, owner: str) -> np.ndarray:
    """``positions`` (..., 2) as float64, finite and in the room (else a clear error)."""
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim == 0 or p.shape[-1] != 2:
        raise InvalidParameterError(
            f"The {name!r} of {owner} must be positions of shape (..., 2). Got shape "
            f"{p.shape!r} instead.")
    check = getattr(base, "_check_states", None)
    if check is not None:
        check(p.reshape(-1, 2), name)
    elif not np.isfinite(p).all():
        raise InvalidParameterError(f"The {name!r} of {owner} must be finite.")
    return p


def _check_start(base: Any, start: Any, owner: str) -> np.ndarray:
    """The start of a rollout: the env's, or ``start`` (2,) in the room, not terminal."""
    if start is None:
        return _start_of(base)
    p = _check_positions(base, start, "start", owner)
    if p.shape != (2,):
        raise InvalidParameterError(
            f"The 'start' of {owner} must be one position (x, y). Got shape {p.shape!r}.")
    if base.is_terminal(p[None])[0]:
        raise InvalidParameterError(
            f"The 'start' of {owner} must lie outside the goal disc and the absorbing cliff. "
            f"Got {p.tolist()!r} instead.")
    return p


def _actions(policy: Policy, step: int, positions: np.ndarray, n_actions: int) -> np.ndarray:
    a = np.asarray(policy(step, positions)).reshape(-1)
    if a.shape != (len(positions),) or not np.issubdtype(a.dtype, np.integer) or np.any(
            (a < 0) | (a >= n_actions)):
        raise InvalidParameterError(
            f"'policy' must return one int action in [0, {n_actions}) per position; at step "
            f"{step} it returned shape {a.shape!r}, dtype {a.dtype} for {len(positions)} positions."
        )
    return a


def nested_policy_value(env: Any, risk: Any, policy: Policy, resolution: float = 0.1,
                        n_angles: int = 48) -> tuple[np.ndarray, float]:
    """Nested risk value of any policy on the grid, and its value at the start position.

    Parameters
    ----------
    env, risk, resolution, n_angles
        As in :class:`GridPlanner`.
    policy : callable ``policy(step, positions (N, 2)) -> actions (N,)``
        E.g. a learned RA-UCB agent's greedy policy, or ``GridPlanner.act``.

    Returns
    -------
    V : ndarray of shape (H + 1, nx, ny)
        ``V_h(x) = rho_phi(r + V_{h+1}(x'))`` with the policy's actions at the nodes.
    start_value : float
        ``V_0`` at the env's start position.
    """
    planner = GridPlanner(env, risk, resolution=resolution, n_angles=n_angles)
    V = planner.evaluate(policy)
    return V, planner.value_at(V[0], planner._start())


@dataclass
class Rollouts:
    """Simulated episodes: ``paths`` (n, H + 1, 2) with NaN after the end, ``returns`` (n,),
    ``lengths`` (n,) steps taken, ``reached_goal`` and ``fell`` (n,) bools."""

    paths: np.ndarray
    returns: np.ndarray
    lengths: np.ndarray
    reached_goal: np.ndarray
    fell: np.ndarray


def simulate(env: Any, policy: Policy, n_episodes: int = 2000,
             seed: int | np.random.Generator | None = 0,
             start: np.ndarray | None = None) -> Rollouts:
    """Run ``n_episodes`` episodes of ``policy`` at once, vectorised over episodes.

    Each step draws one slip angle per live episode, ``rng.uniform(-pi, pi)``, and applies
    the env's ``transition``: the draws of ``sample_transitions(states, actions, 1, rng)``
    and the law of ``step``. One generator from ``seed`` draws every slip, so the same seed
    gives the same episodes (bit for bit).

    Parameters
    ----------
    env : RobotNavigationEnv or another env with ``transition(..., return_events=True)``
    policy : callable ``policy(step, positions (N, 2)) -> int actions (N,)``
    n_episodes : int >= 1, default=2000
    seed : int, Generator or None, default=0
    start : ndarray of shape (2,) or None
        Start position; None uses the env's ``start``.

    Returns
    -------
    Rollouts
        ``paths`` (n, H + 1, 2) with NaN after the end, ``returns``, ``lengths``,
        ``reached_goal`` and ``fell`` (landed in the cliff at least once).
    """
    base = _check_env(env, "simulate")
    validate_parameter("n_episodes", n_episodes, [Interval(Integral, 1, None)], "simulate")
    rng = check_random_state(seed, "seed")
    H = base.horizon
    x0 = _check_start(base, start, "simulate")
    paths = np.full((n_episodes, H + 1, 2), np.nan)
    paths[:, 0] = x0
    pos = np.repeat(x0[None], n_episodes, 0)
    returns, lengths = np.zeros(n_episodes), np.zeros(n_episodes, dtype=int)
    alive = np.ones(n_episodes, dtype=bool)
    reached = np.zeros(n_episodes, dtype=bool)
    fell = np.zeros(n_episodes, dtype=bool)
    for h in range(H):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        a = _actions(policy, h, pos[idx], base.action_space.n)
        angles = rng.uniform(-np.pi, np.pi, size=idx.size)
        nxt, rew, term, goal, fall = base.transition(pos[idx], a, angles, return_events=True)
        pos[idx] = nxt
        paths[idx, h + 1] = nxt
        returns[idx] += rew
        lengths[idx] += 1
        reached[idx] = goal
        fell[idx] |= fall
        alive[idx] = ~term
    return Rollouts(paths, returns, lengths, reached, fell)


def no_slip_route(env: Any, policy: Policy, start: np.ndarray | None = None) -> np.ndarray:
    """The deterministic path (L + 1, 2) of ``policy`` with the slip switched off.

    Stops on termination or after H steps; for pictures and the route summaries of the study.
    """
    base = _check_env(env, "no_slip_route")
    p = _check_start(base, start, "no_slip_route")
    path = [p]
    for h in range(base.horizon):
        a = _actions(policy, h, p[None], base.action_space.n)
        nxt, _, term = base.transition(p[None], a, np.zeros(1), slip=0.0)
        p = nxt[0]
        path.append(p)
        if term[0]:
            break
    return np.array(path)


def route_study(
    env: Any,
    risks: list,
    resolutions: tuple[float, ...] = (0.1, 0.05),
    n_angles: int = 48,
    n_episodes: int = 4000,
    seed: int = 2024,
) -> list[dict[str, Any]]:
    """Plan, route and simulate the nested-optimal policy of every risk at every resolution.

    The study behind ``docs/navigation_study.md``: for each (resolution, risk) it reports the
    start value ``V_0(start)``, the no-slip route of the greedy policy (its length, its least
    distance to the cliff, its mean height over the cliff span ``1 < x < 11``), and
    ``n_episodes`` simulated episodes (mean, CVaR_0.1 and CVaR_0.05 of the return, min,
    fraction that landed in the cliff at least once, fraction that reached the goal, mean
    length, mean height over the cliff span, median of each episode's least distance to the
    cliff). The same seed drives every simulation, so policies meet the same slips.

    Returns
    -------
    rows : list of dict, one per (resolution, risk), in that order
    """
    from riskrl.risk import CVaR

    base = _check_env(env, "route_study")
    rows = []
    for res in resolutions:
        for risk in risks:
            rho = _resolve_risk(risk, "route_study")
            planner = GridPlanner(base, rho, resolution=res, n_angles=n_angles).plan()
            route = no_slip_route(base, planner.act)
            ro = simulate(base, planner.act, n_episodes, seed=seed)
            inner = route[1:-1] if len(route) > 2 else route
            span = (route[:, 0] > 1) & (route[:, 0] < 11)
            pos = np.nan_to_num(ro.paths, nan=0.0)
            live = ~np.isnan(ro.paths[..., 0]) & ~base.in_cliff(pos) & ~base.in_goal(pos)
            live[:, 0] = False
            dist = np.where(live, base.distance_to_cliff(pos), np.inf).min(axis=1)
            over = live & (pos[..., 0] > 1) & (pos[..., 0] < 11)
            name = rho.spec_string() if hasattr(rho, "spec_string") else repr(rho)
            rows.append({
                "resolution": res, "risk": name, "start_value": planner.start_value_,
                "route_length": len(route) - 1,
                "route_min_distance": float(base.distance_to_cliff(inner).min()),
                "route_mean_y": float(route[span, 1].mean()) if span.any() else float("nan"),
                "route": route,
                "mean": float(ro.returns.mean()),
                "cvar_0.1": float(CVaR(0.1)(ro.returns)),
                "cvar_0.05": float(CVaR(0.05)(ro.returns)),
                "min": float(ro.returns.min()),
                "p_cliff": float(ro.fell.mean()), "p_goal": float(ro.reached_goal.mean()),
                "mean_length": float(ro.lengths.mean()),
                "sim_mean_y": float(pos[..., 1][over].mean()) if over.any() else float("nan"),
                "sim_median_min_distance": float(np.median(dist[np.isfinite(dist)]))
                if np.isfinite(dist).any() else float("nan"),
            })
    return rows
