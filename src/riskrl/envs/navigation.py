"""Continuous cliff walking with a slippery floor (RA-UCB, Lam et al., ICLR 2023, §5.1).

The transition is one vectorised function, :meth:`RobotNavigationEnv.transition`, of the
states, the actions and the slip angles; ``step`` (with the env's ``np_random``) and the weak
simulator ``sample_transitions`` (with the caller's generator) both call it, so they share
one law by construction. The planner :mod:`riskrl.planning.grid` calls it with quadrature
angles.
"""

from __future__ import annotations

from numbers import Integral, Real
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from riskrl._validation import (
    InstanceOf,
    Interval,
    NoneOk,
    StrOptions,
    check_random_state,
    validate_parameter,
    validate_params,
)
from riskrl.envs._base import check_discrete_action, check_reset_options
from riskrl.errors import EpisodeEndedError, InvalidParameterError, InvalidParameterTypeError

__all__ = ["RobotNavigationEnv", "ACTION_MOVES"]

#: Unit moves of the four actions: 0 up, 1 down, 2 left, 3 right.
ACTION_MOVES = np.array([[0.0, 1.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 0.0]])


class RobotNavigationEnv(gymnasium.Env):
    r"""Continuous cliff walking: reach the goal across a slippery room beside a cliff.

    Description
    -----------
    The robot lives in the room ``[0, width] x [0, height]`` (default 12 x 4). It starts at
    ``start`` (0.5, 0.5); the goal is the disc of radius 0.5 at (11.5, 0.5); the cliff is the
    closed rectangle ``[1, 11] x [0, 1]`` between them, along the bottom wall. The floor is
    slippery: every move of length ``step_size`` is perturbed by an additive displacement
    ``slip * (cos phi, sin phi)`` with ``phi ~ U(-pi, pi)`` (RA-UCB's "perturbed by r*phi",
    read as a displacement of magnitude r = 0.3 in a uniform direction), and the result is
    clipped to the room::

        x' = clip(x + step_size * move(a) + slip * (cos phi, sin phi), room)

    Action Space
    ------------
    ``Discrete(4)``: 0 up, 1 down, 2 left, 3 right.

    Observation Space
    -----------------
    ``Box([0, 0], [width, height], float64)``: the position.

    Rewards
    -------
    If the move's segment ``[x, x']`` crosses the goal disc: ``+goal_reward`` (10), nothing
    else, and the episode terminates (the goal test is on the segment, not the landing point:
    with a landing test and slip 0.3 a pessimistic backup never credits the goal). Otherwise,
    with ``d`` the distance from ``x'`` to the cliff rectangle (0 inside)::

        r = -step_cost - penalty_scale * exp(-d / penalty_length) - cliff_penalty * [x' in cliff]

    The cliff design is ``cliff``: with ``"penalty"`` (default) the robot pays
    ``cliff_penalty`` for every landing in the cliff and walks on (it must climb out); with
    ``"absorbing"`` (Sutton & Barto's cliff as an end) landing there terminates the episode;
    with ``"restart"`` (Sutton & Barto's Example 6.6) it pays and is sent back to ``start``.
    ``reward_bounds = (-(step_cost + penalty_scale + cliff_penalty), goal_reward)``, both
    attained.

    The defaults ``penalty_scale = 0.1``, ``penalty_length = 0.1``, ``cliff_penalty = 1``,
    ``step_cost = 0.5``, ``cliff = "penalty"`` come from the fine-grid planner study in
    ``docs/navigation_study.md``: the risk-neutral optimal route hugs the cliff and falls in
    about 10% of episodes, the nested CVaR_0.5 route keeps further away (about 2.5%), the
    nested CVaR_0.1 route furthest (under 1%), all reach the goal, and the grid resolutions
    0.1 and 0.05 agree. With the absorbing or restart cliff, bounded slip (0.3) makes falls
    avoidable at almost no cost: every optimal policy falls in under 0.2% (absorbing) or
    1% (restart) of episodes, and when the step cost is raised until falling pays, the
    absorbing cliff becomes an exit that the risk-averse policies jump into at once.

    Starting State
    --------------
    ``start`` (0.5, 0.5), or ``reset(options={"state": xy})`` for any position in the room
    outside the goal disc (and outside an ``"absorbing"`` cliff; the inside of a
    ``"penalty"`` or ``"restart"`` cliff is a legal state).

    Episode End
    -----------
    Terminated on reaching the goal, or on landing in the cliff when ``cliff="absorbing"``;
    truncated after ``horizon`` (30) steps.

    Info
    ----
    ``reset``: ``{"step": 0}``. ``step``: ``step`` (steps taken), ``reached_goal``,
    ``in_cliff`` (the landing point is inside the cliff), ``fell`` (the move landed in the
    cliff; with ``cliff="restart"`` the robot is then back at ``start``, outside it).

    Weak simulator
    --------------
    ``sample_transitions(states, actions, m, rng)`` draws ``m`` slips per (state, action) from
    the same law. A state that is already terminal (inside the goal disc, or inside an
    absorbing cliff) is absorbing there: it stays put with reward 0 and ``terminated=True``.
    Any other position of the room, the inside of a "penalty" or "restart" cliff included,
    moves as usual. The dynamics are stationary, so ``step`` is only validated.

    Arguments
    ---------
    width, height : float, default=12.0, 4.0
        The room.
    start : tuple of 2 floats, default=(0.5, 0.5)
    goal_center : tuple of 2 floats, default=(11.5, 0.5)
    goal_radius : float > 0, default=0.5
    cliff_box : tuple (x_min, x_max, y_min, y_max), default=(1.0, 11.0, 0.0, 1.0)
    step_size : float > 0, default=1.0
        Length of a move.
    slip : float >= 0, default=0.3
        Magnitude r of the slip displacement.
    horizon : int >= 1, default=30
    goal_reward : float >= 0, default=10.0
    penalty_scale : float >= 0, default=0.1
        P of the near-cliff penalty ``P * exp(-d / l)``.
    penalty_length : float > 0, default=0.1
        Its length scale l.
    cliff_penalty : float >= 0, default=1.0
        B, paid on landing in the cliff.
    step_cost : float >= 0, default=0.5
        c, paid on every step that does not reach the goal.
    cliff : {"penalty", "absorbing", "restart"}, default="penalty"
    render_mode : {"rgb_array"} or None, default=None
        The picture shows the room, the near-cliff penalty as shading, the cliff, the goal,
        the path so far and the robot.

    Version History
    ---------------
    v0: first version.

    References
    ----------
    Lam, Verma, Low, Jaillet. Risk-Aware Reinforcement Learning with Coherent Risk Measures
    and Non-Linear Function Approximation. ICLR 2023, §5.1 (robot navigation).
    Sutton & Barto. Reinforcement Learning: An Introduction, 2nd ed., Example 6.6.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    _parameter_constraints = {
        "width": [Interval(Real, 0, None, closed="neither")],
        "height": [Interval(Real, 0, None, closed="neither")],
        "start": [InstanceOf((tuple, list, np.ndarray))],
        "goal_center": [InstanceOf((tuple, list, np.ndarray))],
        "goal_radius": [Interval(Real, 0, None, closed="neither")],
        "cliff_box": [InstanceOf((tuple, list, np.ndarray))],
        "step_size": [Interval(Real, 0, None, closed="neither")],
        "slip": [Interval(Real, 0, None, closed="left")],
        "horizon": [Interval(Integral, 1, None, closed="left")],
        "goal_reward": [Interval(Real, 0, None, closed="left")],
        "penalty_scale": [Interval(Real, 0, None, closed="left")],
        "penalty_length": [Interval(Real, 0, None, closed="neither")],
        "cliff_penalty": [Interval(Real, 0, None, closed="left")],
        "step_cost": [Interval(Real, 0, None, closed="left")],
        "cliff": [StrOptions({"absorbing", "penalty", "restart"})],
        "render_mode": [StrOptions({"rgb_array"}), NoneOk],
    }

    def __init__(
        self,
        width: float = 12.0,
        height: float = 4.0,
        start: tuple[float, float] = (0.5, 0.5),
        goal_center: tuple[float, float] = (11.5, 0.5),
        goal_radius: float = 0.5,
        cliff_box: tuple[float, float, float, float] = (1.0, 11.0, 0.0, 1.0),
        step_size: float = 1.0,
        slip: float = 0.3,
        horizon: int = 30,
        goal_reward: float = 10.0,
        penalty_scale: float = 0.1,
        penalty_length: float = 0.1,
        cliff_penalty: float = 1.0,
        step_cost: float = 0.5,
        cliff: str = "penalty",
        render_mode: str | None = None,
    ):
        self.width = width
        self.height = height
        self.start = start
        self.goal_center = goal_center
        self.goal_radius = goal_radius
        self.cliff_box = cliff_box
        self.step_size = step_size
        self.slip = slip
        self.horizon = horizon
        self.goal_reward = goal_reward
        self.penalty_scale = penalty_scale
        self.penalty_length = penalty_length
        self.cliff_penalty = cliff_penalty
        self.step_cost = step_cost
        self.cliff = cliff
        self.render_mode = render_mode
        validate_params(self)
        self._check_geometry()
        self.horizon = int(horizon)
        self.observation_space = spaces.Box(
            low=np.zeros(2), high=np.array([width, height], dtype=np.float64), dtype=np.float64
        )
        self.action_space = spaces.Discrete(4)
        self.reward_bounds = (-float(step_cost + penalty_scale + cliff_penalty),
                              float(goal_reward))
        self.can_terminate = True  # (the goal, and an absorbing cliff, end the episode)
        self._position = np.array(self._start, dtype=np.float64)
        self._t = 0
        self._done = True  # until the first reset
        self._path: list[np.ndarray] = [self._position.copy()]

    # ------------------------------------------------------------------ geometry
    def _check_geometry(self) -> None:
        owner = type(self).__name__
        self._start = self._as_point(self.start, "start", owner)
        self._goal = self._as_point(self.goal_center, "goal_center", owner)
        box = np.asarray(self.cliff_box, dtype=np.float64)
        if box.shape != (4,) or not np.all(np.isfinite(box)) or box[0] > box[1] or box[2] > box[3]:
            raise InvalidParameterError(
                f"The 'cliff_box' parameter of {owner} must be (x_min, x_max, y_min, y_max) with "
                f"x_min <= x_max and y_min <= y_max. Got {self.cliff_box!r} instead."
            )
        self._box = box
        if self.is_terminal(self._start[None])[0]:
            raise InvalidParameterError(
                f"The 'start' parameter of {owner} must lie outside the goal disc (and outside "
                f"the cliff when cliff='absorbing'). Got {self.start!r} instead."
            )

    def _as_point(self, value: Any, name: str, owner: str) -> np.ndarray:
        p = np.asarray(value, dtype=np.float64)
        if (p.shape != (2,) or not np.all(np.isfinite(p)) or p[0] < 0 or p[1] < 0
                or p[0] > self.width or p[1] > self.height):
            raise InvalidParameterError(
                f"The {name!r} parameter of {owner} must be a point (x, y) in the room "
                f"[0, {self.width:g}] x [0, {self.height:g}]. Got {value!r} instead."
            )
        return p

    def _cliff_distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x0, x1, y0, y1 = self._box
        dx = np.maximum(np.maximum(x0 - x, x - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - y, y - y1), 0.0)
        return np.sqrt(dx * dx + dy * dy)

    def _segment_hits_goal(self, sx, sy, ex, ey) -> np.ndarray:
        gx, gy = self._goal
        segx, segy = ex - sx, ey - sy
        length2 = segx * segx + segy * segy
        t = ((gx - sx) * segx + (gy - sy) * segy) / np.where(length2 > 0.0, length2, 1.0)
        t = np.clip(t, 0.0, 1.0)
        cx, cy = sx + t * segx - gx, sy + t * segy - gy
        return cx * cx + cy * cy <= self.goal_radius**2

    def distance_to_cliff(self, positions: np.ndarray) -> np.ndarray:
        """Euclidean distance from ``positions`` (..., 2) to the cliff rectangle (0 inside)."""
        p = np.asarray(positions, dtype=np.float64)
        return self._cliff_distance(p[..., 0], p[..., 1])

    def in_cliff(self, positions: np.ndarray) -> np.ndarray:
        """True where ``positions`` (..., 2) lie in the closed cliff rectangle."""
        return self.distance_to_cliff(positions) == 0.0

    def in_goal(self, positions: np.ndarray) -> np.ndarray:
        """True where ``positions`` (..., 2) lie in the closed goal disc."""
        p = np.asarray(positions, dtype=np.float64)
        return (p[..., 0] - self._goal[0]) ** 2 + (p[..., 1] - self._goal[1]) ** 2 <= (
            self.goal_radius**2)

    def is_terminal(self, positions: np.ndarray) -> np.ndarray:
        """True where a position ends the episode: the goal disc, or the absorbing cliff."""
        terminal = self.in_goal(positions)
        if self.cliff == "absorbing":
            terminal = terminal | self.in_cliff(positions)
        return terminal

    def crosses_goal(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """True where the segment ``[start, end]`` (..., 2) meets the closed goal disc."""
        s, e = np.asarray(starts, dtype=np.float64), np.asarray(ends, dtype=np.float64)
        return self._segment_hits_goal(s[..., 0], s[..., 1], e[..., 0], e[..., 1])

    # ------------------------------------------------------------------ dynamics
    def transition(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        angles: np.ndarray,
        slip: float | None = None,
        return_events: bool = False,
    ) -> tuple[np.ndarray, ...]:
        """The deterministic transition given the slip angles, vectorised (no validation).

        Applies the move from every given position, terminal or not (the planner uses this
        continuous extension at grid nodes inside the cliff); ``step`` and
        ``sample_transitions`` add the absorbing rule for terminal states on top.

        Parameters
        ----------
        states : ndarray of shape (..., 2)
        actions : int ndarray broadcastable with ``states[..., 0]``
        angles : ndarray broadcastable with ``states[..., 0]``
            Slip directions phi.
        slip : float or None, default=None
            Slip magnitude; None uses ``self.slip`` (0 gives the no-slip path).
        return_events : bool, default=False
            Also return the bool arrays ``reached_goal`` and ``fell`` (landed in the cliff).

        Returns
        -------
        next_states : ndarray of shape (broadcast shape, 2)
        rewards : ndarray of the broadcast shape
        terminated : bool ndarray of the broadcast shape
        reached_goal, fell : bool ndarrays of the broadcast shape, if ``return_events``
        """
        r = self.slip if slip is None else slip
        states = np.asarray(states, dtype=np.float64)
        angles = np.asarray(angles, dtype=np.float64)
        moves = self.step_size * ACTION_MOVES[np.asarray(actions)]
        sx, sy = states[..., 0], states[..., 1]
        ex = np.clip(sx + (moves[..., 0] + r * np.cos(angles)), 0.0, self.width)
        ey = np.clip(sy + (moves[..., 1] + r * np.sin(angles)), 0.0, self.height)
        sx, sy, ex, ey = np.broadcast_arrays(sx, sy, ex, ey)
        goal = self._segment_hits_goal(sx, sy, ex, ey)
        d = self._cliff_distance(ex, ey)
        fell = (d == 0.0) & ~goal
        rewards = (-self.step_cost - self.penalty_scale * np.exp(-d / self.penalty_length)
                   - self.cliff_penalty * fell)
        rewards = np.where(goal, float(self.goal_reward), rewards)
        terminated = goal | fell if self.cliff == "absorbing" else goal
        if self.cliff == "restart":
            ex, ey = np.where(fell, self._start[0], ex), np.where(fell, self._start[1], ey)
        ends = np.stack([ex, ey], axis=-1)
        if return_events:
            return ends, rewards, np.asarray(terminated, dtype=bool), goal, fell
        return ends, rewards, np.asarray(terminated, dtype=bool)

    def _absorbing_transition(self, states, actions, angles, return_fell=False):
        ends, rewards, terminated, _, fell = self.transition(
            states[..., None, :], actions[..., None], angles, return_events=True)
        done = self.is_terminal(states)[..., None]
        ends = np.where(done[..., None], states[..., None, :], ends)
        rewards = np.where(done, 0.0, rewards)
        if return_fell:
            return ends, rewards, terminated | done, fell & ~done
        return ends, rewards, terminated | done

    def sample_transitions(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        m: int,
        rng: np.random.Generator | int | None,
        step: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Weak simulator: ``m`` independent transitions from each (state, action).

        Parameters
        ----------
        states : ndarray of shape (N, 2)
            Positions in the room; a terminal one (goal disc, absorbing cliff) is absorbing.
        actions : int ndarray of shape (N,)
        m : int >= 1
        rng : numpy.random.Generator or int seed
        step : int in [0, horizon) or None
            Ignored (stationary dynamics), validated.

        Returns
        -------
        next_states : ndarray of shape (N, m, 2)
        rewards : ndarray of shape (N, m)
        terminated : bool ndarray of shape (N, m)
        """
        states = self._check_states(states)
        actions = self._check_actions(actions, len(states))
        owner = f"{type(self).__name__}.sample_transitions"
        validate_parameter("m", m, [Interval(Integral, 1, None, closed="left")], owner)
        validate_parameter("step", step, [Interval(Integral, 0, self.horizon - 1), NoneOk], owner)
        rng = check_random_state(rng, "rng")
        angles = rng.uniform(-np.pi, np.pi, size=(len(states), int(m)))
        return self._absorbing_transition(states, actions, angles)

    def _check_states(self, states: Any, name: str = "states") -> np.ndarray:
        try:
            s = np.asarray(states, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidParameterTypeError(
                f"{name!r} must be an array of real positions, shape (N, 2). Got "
                f"{states!r} instead.") from None
        if s.ndim != 2 or s.shape[1] != 2:
            raise InvalidParameterError(
                f"{name!r} must be an array of shape (N, 2). Got shape {s.shape!r} instead."
            )
        ok = np.all(np.isfinite(s) & (s >= 0.0) & (s <= [self.width, self.height]), axis=1)
        if not np.all(ok):
            raise InvalidParameterError(
                f"{name!r} must lie in the room [0, {self.width:g}] x [0, {self.height:g}]. "
                f"Got {s[~ok][0].tolist()!r} instead."
            )
        return s

    def _check_actions(self, actions: Any, n: int) -> np.ndarray:
        a = np.asarray(actions)
        if a.shape != (n,) or not np.issubdtype(a.dtype, np.integer):
            raise InvalidParameterTypeError(
                f"'actions' must be an int array of shape ({n},) with values in {{0, 1, 2, 3}}. "
                f"Got dtype {a.dtype} and shape {a.shape!r} instead."
            )
        if np.any((a < 0) | (a > 3)):
            raise InvalidParameterError(
                "'actions' must take values in {0, 1, 2, 3} (up, down, left, right). Got "
                f"{int(a[(a < 0) | (a > 3)][0])!r} instead."
            )
        return a.astype(np.intp)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        state = check_reset_options(options, ("state",), "RobotNavigationEnv").get("state")
        if state is None:
            self._position = self._start.copy()
        else:
            try:
                p = np.asarray(state, dtype=np.float64)
            except (TypeError, ValueError):
                p = np.zeros(0)
            if p.shape != (2,):
                raise InvalidParameterError(
                    f"options['state'] must be a position (x, y). Got {state!r} instead."
                )
            p = self._check_states(p[None], "options['state']")[0]
            if self.is_terminal(p[None])[0]:
                raise InvalidParameterError(
                    "options['state'] must lie outside the goal disc and the absorbing cliff. "
                    f"Got {p.tolist()!r} instead."
                )
            self._position = p.copy()
        self._t = 0
        self._done = False
        self._path = [self._position.copy()]
        return self._position.copy(), {"step": 0}

    def step(self, action):
        action = check_discrete_action(action, 4, "action", " (up, down, left, right)")
        if self._done:
            raise EpisodeEndedError("RobotNavigationEnv.step called before reset() or after the "
                                    "episode ended; call reset() first.")
        angle = self.np_random.uniform(-np.pi, np.pi, size=(1, 1))
        ends, rewards, terms, fell = self._absorbing_transition(
            self._position[None], np.array([int(action)]), angle, return_fell=True)
        self._position = ends[0, 0].copy()
        reward, terminated = float(rewards[0, 0]), bool(terms[0, 0])
        self._t += 1
        truncated = self._t >= self.horizon and not terminated
        self._done = terminated or truncated
        self._path.append(self._position.copy())
        info = {"step": self._t, "reached_goal": terminated and reward == self.goal_reward,
                "in_cliff": bool(self.in_cliff(self._position[None])[0]),
                "fell": bool(fell[0, 0])}  # (with cliff="restart" the robot is back at the start)
        return self._position.copy(), reward, terminated, truncated, info

    # ------------------------------------------------------------------ render
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return _draw(self, np.array(self._path))


def _draw(env: RobotNavigationEnv, path: np.ndarray, scale: int = 40) -> np.ndarray:
    """RGB picture (uint8, rows top to bottom) of the room, cliff, goal, path and robot."""
    w, h = int(round(env.width * scale)), int(round(env.height * scale))
    xs = (np.arange(w) + 0.5) / scale
    ys = env.height - (np.arange(h) + 0.5) / scale
    pts = np.stack(np.meshgrid(xs, ys), axis=-1)  # (h, w, 2)
    shade = np.exp(-env.distance_to_cliff(pts) / env.penalty_length)[..., None]
    img = 255.0 - shade * np.array([0.0, 90.0, 90.0])
    img[env.in_cliff(pts)] = (90, 30, 30)
    img[env.in_goal(pts)] = (40, 170, 60)
    if len(path) > 1:
        t = np.linspace(0.0, 1.0, 2 * scale)[:, None, None]
        dots = (path[:-1] + t * (path[1:] - path[:-1])).reshape(-1, 2)
        _stamp(img, dots, env.height, scale, 1, (30, 60, 200))
    _stamp(img, path[-1:], env.height, scale, max(2, scale // 8), (230, 120, 0))
    return np.rint(img).astype(np.uint8)


def _stamp(img: np.ndarray, points: np.ndarray, height: float, scale: int, radius: int,
           color: tuple[int, int, int]) -> None:
    cols = np.floor(points[:, 0] * scale).astype(int)
    rows = np.floor((height - points[:, 1]) * scale).astype(int)
    off = np.arange(-radius, radius + 1)
    dr, dc = np.meshgrid(off, off, indexing="ij")
    keep = dr**2 + dc**2 <= radius**2
    r = (rows[:, None] + dr[keep][None]).ravel()
    c = (cols[:, None] + dc[keep][None]).ravel()
    inside = (r >= 0) & (r < img.shape[0]) & (c >= 0) & (c < img.shape[1])
    img[r[inside], c[inside]] = color
