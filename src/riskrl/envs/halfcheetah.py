"""HalfCheetah with the O-RAAC velocity risk (Urpí, Curi, Krause, ICLR 2021).

Gymnasium's MuJoCo ``HalfCheetah-v5``, unchanged, except that above a forward velocity of 4
the forward reward is, with probability 0.05 per step, replaced by a penalty of -70: running
fast pays on average but carries a rare, large loss, so the mean-optimal and the
CVaR-optimal gaits differ. The risk is one vectorised function,
:func:`risky_forward_reward`, of the nominal forward reward, the velocity and a uniform draw
(tests stub the velocity through it).

References
----------
Urpí, Curi, Krause. Risk-Averse Offline Reinforcement Learning. ICLR 2021, arXiv:2102.05371
(Sec. 5, "Half-Cheetah": the velocity-dependent stochastic penalty).
Wawrzyński. A Cat-Like Robot Real-Time Learning to Run. ICANNGA 2009 (the HalfCheetah model).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from numbers import Integral, Real
from typing import Any

import gymnasium
import numpy as np

from riskrl._validation import Interval, validate_parameter
from riskrl.envs._base import check_reset_options
from riskrl.errors import (
    EpisodeEndedError,
    InvalidParameterError,
    InvalidParameterTypeError,
    MissingDependencyError,
)

__all__ = ["RiskyHalfCheetahEnv", "risky_forward_reward", "load_halfcheetah"]

_INSTALL_HINT = 'pip install "riskrl[mujoco]"'

#: Approximate bound on the forward velocity of HalfCheetah (the fastest learned gaits run at
#: about 15 m/s): used only for the documented, approximate ``reward_bounds``.
_MAX_SPEED = 20.0


def load_halfcheetah() -> type:
    """Import Gymnasium's ``HalfCheetahEnv`` (v5), or explain how to install MuJoCo.

    Returns
    -------
    cls : type
        ``gymnasium.envs.mujoco.half_cheetah_v5.HalfCheetahEnv``.

    Raises
    ------
    MissingDependencyError
        If ``mujoco`` (the ``riskrl[mujoco]`` extra) is not installed.
    """
    try:
        import mujoco  # noqa: F401
        from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
    except (ImportError, gymnasium.error.DependencyNotInstalled) as exc:
        raise MissingDependencyError(
            "riskrl/RiskyHalfCheetah-v0 needs MuJoCo (the 'mujoco' package and Gymnasium's "
            f"MuJoCo environments), which is not installed: {exc}. Install it with "
            f"{_INSTALL_HINT}."
        ) from exc
    return HalfCheetahEnv


class _mujoco_warnings_to_python:
    """Route MuJoCo's warnings (model compilation) to Python's ``warnings`` for a while.

    MuJoCo's default handler prints them and appends them to ``MUJOCO_LOG.TXT`` in the working
    directory (Gymnasium's HalfCheetah XML triggers a deprecation warning about
    ``settotalmass`` on every load, which is dropped); the previous handler is restored on
    exit.
    """

    def __enter__(self) -> None:
        import mujoco

        self._previous: Callable[[str], None] | None = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(self._warn)

    @staticmethod
    def _warn(message: str) -> None:
        if "settotalmass" in message:  # Gymnasium's own XML; nothing a user can act on
            return
        category = DeprecationWarning if "deprecated" in message else RuntimeWarning
        warnings.warn(f"MuJoCo: {message}", category, stacklevel=2)

    def __exit__(self, *exc: object) -> None:
        import mujoco

        mujoco.set_mju_user_warning(self._previous)


def risky_forward_reward(
    forward_reward: Any,
    x_velocity: Any,
    uniform: Any,
    risk_velocity: float = 4.0,
    risk_prob: float = 0.05,
    risk_penalty: float = -70.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The O-RAAC forward reward: replaced by ``risk_penalty`` w.p. ``risk_prob`` when fast.

    ``event = (x_velocity > risk_velocity) & (uniform < risk_prob)``;
    ``reward = where(event, risk_penalty, forward_reward)``. Vectorised over any shape.

    Parameters
    ----------
    forward_reward : array-like
        The nominal forward reward (``forward_reward_weight * x_velocity`` in HalfCheetah).
    x_velocity : array-like
        The forward velocity ``dx/dt`` of the step.
    uniform : array-like
        Independent ``U(0, 1)`` draws, one per step.
    risk_velocity : float, default=4.0
        Velocity above which the penalty may occur (strictly above).
    risk_prob : float in [0, 1], default=0.05
        Probability of the penalty on a step above ``risk_velocity``.
    risk_penalty : float, default=-70.0
        The forward reward on a penalty step.

    Returns
    -------
    reward : ndarray of float64
        The forward reward actually paid.
    event : ndarray of bool
        Whether the penalty occurred.

    References
    ----------
    Urpí et al., ICLR 2021, arXiv:2102.05371, Sec. 5 (Half-Cheetah).
    """
    forward_reward = np.asarray(forward_reward, dtype=np.float64)
    event = (np.asarray(x_velocity, dtype=np.float64) > risk_velocity) & (
        np.asarray(uniform, dtype=np.float64) < risk_prob
    )
    return np.where(event, np.float64(risk_penalty), forward_reward), event


class RiskyHalfCheetahEnv(gymnasium.Env):
    r"""HalfCheetah-v5 whose fast running carries a rare -70 penalty (O-RAAC's risk).

    Description
    -----------
    The MuJoCo HalfCheetah of Gymnasium (``HalfCheetah-v5``, a 2-D cat-like robot with 6
    actuated joints) with the stochastic velocity penalty of Urpí et al. (ICLR 2021): on a
    step whose forward velocity exceeds ``risk_velocity`` (4), with probability ``risk_prob``
    (0.05) the forward reward is replaced by ``risk_penalty`` (-70). The wrapped env is
    ``self.mujoco_env``; it draws from this env's ``np_random``, so one seed drives the
    initial state and the penalty draws. This environment has no weak simulator: MuJoCo's
    state cannot be sampled from without re-simulating (RA-UCB is not run on it).

    Action Space
    ------------
    ``Box(-1, 1, (6,), float32)``: torques of the back/front thigh, shin and foot.

    Observation Space
    -----------------
    ``Box(-inf, inf, (17,), float64)`` as HalfCheetah-v5 (joint positions without the
    x-coordinate, then velocities; ``obs[8]`` is the x-velocity of the front tip).

    Rewards
    -------
    ``r = f - ctrl_cost_weight * ||a||^2`` where ``f = forward_reward_weight * v``
    (``v = dx/dt`` over the step; the weight is 1 by default) unless ``v > risk_velocity``
    and ``U < risk_prob`` (``U ~ U(0, 1)`` drawn on every step), in which case
    ``f = risk_penalty``. ``info`` holds ``x_velocity``, ``reward_forward`` (the ``f`` paid),
    ``reward_forward_nominal`` (``forward_reward_weight * v``, ``v`` at the default weight),
    ``reward_ctrl``, ``risk_event`` (bool) and ``risky``
    (``v > risk_velocity``). ``reward_bounds`` are approximate (HalfCheetah's velocity is
    unbounded in principle): with ``w = |forward_reward_weight|``,
    ``(min(risk_penalty, -20 w) - 6 * ctrl_cost_weight, max(risk_penalty, 20 w))``, i.e.
    ``(-70.6, 20.0)`` by default, for speeds within +-20 m/s.

    Starting State
    --------------
    As HalfCheetah-v5: joint positions ``U(-0.1, 0.1)`` around the rest pose, velocities
    ``N(0, 0.1^2)``.

    Episode End
    -----------
    Never terminates; truncated after ``horizon`` steps (the horizon is part of the env, no
    ``TimeLimit`` wrapper is needed).

    Arguments
    ---------
    ``gymnasium.make("riskrl/RiskyHalfCheetah-v0", horizon=1000, risk_velocity=4.0,
    risk_prob=0.05, risk_penalty=-70.0, render_mode=None, **halfcheetah_kwargs)``; the extra
    keyword arguments (``ctrl_cost_weight``, ``reset_noise_scale``, ``frame_skip``, ``width``,
    ...) go to HalfCheetah-v5. Needs the ``riskrl[mujoco]`` extra.

    Rendering (as HalfCheetah-v5's): ``render_mode="rgb_array"`` (and the depth modes) need
    an OpenGL backend; on a machine without a display set ``MUJOCO_GL=egl`` before importing
    mujoco. ``"human"`` needs a display: on a headless machine GLFW aborts the process (not
    an exception), and so does ``gymnasium.utils.env_checker.check_env``, which builds the env
    in every declared render mode: call ``check_env(env, skip_render_check=True)`` there.

    Version History
    ---------------
    * v0: initial version (HalfCheetah-v5, Gymnasium 1.x).

    References
    ----------
    Urpí, Curi, Krause. Risk-Averse Offline Reinforcement Learning. ICLR 2021,
    arXiv:2102.05371.
    """

    # HalfCheetah-v5's (frame_skip 5: 20 frames a second), on the class so that
    # gymnasium.make(..., render_mode=...) finds them; each instance copies its MuJoCo env's
    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"],
                "render_fps": 20}
    _parameter_constraints = {
        "horizon": [Interval(Integral, 1, None)],
        "risk_velocity": [Interval(Real, None, None)],
        "risk_prob": [Interval(Real, 0, 1)],
        "risk_penalty": [Interval(Real, None, None)],
    }

    def __init__(
        self,
        horizon: int = 1000,
        risk_velocity: float = 4.0,
        risk_prob: float = 0.05,
        risk_penalty: float = -70.0,
        render_mode: str | None = None,
        **halfcheetah_kwargs: Any,
    ) -> None:
        for name, value in (("horizon", horizon), ("risk_velocity", risk_velocity),
                            ("risk_prob", risk_prob), ("risk_penalty", risk_penalty)):
            validate_parameter(name, value, self._parameter_constraints[name],
                               type(self).__name__)
        cls = load_halfcheetah()
        self.horizon = int(horizon)
        self.risk_velocity = float(risk_velocity)
        self.risk_prob = float(risk_prob)
        self.risk_penalty = float(risk_penalty)
        with _mujoco_warnings_to_python():
            self.mujoco_env = cls(render_mode=render_mode, **halfcheetah_kwargs)
        self.render_mode = render_mode
        self.metadata = dict(self.mujoco_env.metadata)
        self.action_space = self.mujoco_env.action_space
        self.observation_space = self.mujoco_env.observation_space
        ctrl_max = float(self.mujoco_env._ctrl_cost_weight) * self.action_space.shape[0]
        forward_max = abs(float(self.mujoco_env._forward_reward_weight)) * _MAX_SPEED
        self.reward_bounds = (min(self.risk_penalty, -forward_max) - ctrl_max,
                              max(self.risk_penalty, forward_max))
        self._t = 0
        self._started = False  # step refuses to run before the first reset

    # --- Gymnasium API -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        check_reset_options(options, (), "RiskyHalfCheetahEnv")
        self.mujoco_env._np_random = self.np_random  # one generator for everything
        obs, info = self.mujoco_env.reset()
        self._t = 0
        self._started = True
        info = {**info, "risk_event": False, "risky": False}
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._started or self._t >= self.horizon:
            raise EpisodeEndedError("RiskyHalfCheetahEnv.step called before reset() or after "
                                    "the episode ended; call reset() first.")
        action = np.asarray(action)
        if action.dtype.kind not in "biuf":
            got = action.item() if action.ndim == 0 else action
            raise InvalidParameterTypeError(
                f"RiskyHalfCheetahEnv.step: the action must be an array of floats of shape "
                f"{self.action_space.shape}. Got {type(got).__name__} ({action!r}).")
        if action.shape != self.action_space.shape:
            raise InvalidParameterError(
                f"RiskyHalfCheetahEnv.step: the action must have shape "
                f"{self.action_space.shape}. Got shape {action.shape} ({action!r})."
            )
        box = self.action_space
        if not np.isfinite(action).all():
            raise InvalidParameterError(
                f"RiskyHalfCheetahEnv.step: the action must be finite. Got {action!r} (a "
                "policy that outputs NaN or inf: clipping does not help).")
        if not (np.all(action >= box.low) and np.all(action <= box.high)):
            # (MuJoCo would clamp the control but charge the control cost of the raw action,
            # outside reward_bounds; NaN makes the simulation unstable)
            raise InvalidParameterError(
                f"RiskyHalfCheetahEnv.step: the action must be finite and in the action box "
                f"[{float(box.low.min())}, {float(box.high.max())}]^{box.shape[0]}. Got "
                f"{action!r}; clip it (e.g. gymnasium.wrappers.ClipAction).")
        obs, _, terminated, _, info = self.mujoco_env.step(action)
        nominal = float(info["reward_forward"])
        uniform = self.np_random.random()  # drawn on every step: the stream is velocity-free
        forward, event = risky_forward_reward(nominal, info["x_velocity"], uniform,
                                              self.risk_velocity, self.risk_prob,
                                              self.risk_penalty)
        reward = float(forward) + float(info["reward_ctrl"])
        self._t += 1
        info.update(
            reward_forward=float(forward),
            reward_forward_nominal=nominal,
            risk_event=bool(event),
            risky=bool(info["x_velocity"] > self.risk_velocity),
        )
        return obs, reward, bool(terminated), self._t >= self.horizon, info

    def render(self) -> Any:
        return self.mujoco_env.render()

    # --- copies (pickle, deepcopy, vector envs) ----------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        """Gymnasium's MuJoCo env pickles as its constructor arguments only (a fresh
        simulation); the physics mid-episode is saved here beside the step counter and the
        generator, so that a copy continues the episode exactly (MuJoCo's integration state:
        time, qpos, qvel, act, warm start, controls)."""
        import mujoco

        state = self.__dict__.copy()
        env = self.mujoco_env
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(env.model, spec))
        mujoco.mj_getState(env.model, env.data, physics, spec)
        state["_physics"] = physics
        # The MuJoCo env travels as its constructor arguments (what its EzPickle would write),
        # rebuilt in __setstate__ inside the warning capture (else its model's warnings reach
        # stderr and MUJOCO_LOG.TXT in the working directory).
        state["mujoco_env"] = (env._ezpickle_args, env._ezpickle_kwargs)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        import mujoco

        physics = state.pop("_physics")
        args, kwargs = state.pop("mujoco_env")
        with _mujoco_warnings_to_python():
            state["mujoco_env"] = load_halfcheetah()(*args, **kwargs)
        self.__dict__.update(state)
        env = self.mujoco_env
        mujoco.mj_setState(env.model, env.data, physics, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(env.model, env.data)
        if self._np_random is not None:
            env._np_random = self._np_random

    def close(self) -> None:
        self.mujoco_env.close()

    # --- access to the simulator -------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Seconds per step (``frame_skip * timestep``, 0.05 by default)."""
        return float(self.mujoco_env.dt)

    def set_state(self, qpos: Any, qvel: Any) -> None:
        """Set MuJoCo's generalised positions and velocities (``qvel[0]`` is the x-velocity)."""
        self.mujoco_env.set_state(np.asarray(qpos, dtype=np.float64),
                                  np.asarray(qvel, dtype=np.float64))

    @property
    def data(self) -> Any:
        """The ``mujoco.MjData`` of the simulation."""
        return self.mujoco_env.data
