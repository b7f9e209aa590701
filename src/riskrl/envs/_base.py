"""The weak-simulator contract shared by riskrl environments (RA-UCB's assumption).

An environment with a weak simulator implements::

    sample_transitions(states, actions, m, rng, step=None)
        -> (next_states (N, m, *obs_shape), rewards (N, m), terminated (N, m))

drawing ``m`` independent outcomes of the true transition from each of the ``N`` given
(state, action) pairs, from the same law as ``step``, without touching the running episode.
It also declares ``horizon`` (int H) and ``reward_bounds = (r_min, r_max)`` per step.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from riskrl.errors import InvalidParameterError

__all__ = ["WeakSimulator", "has_weak_simulator", "require_weak_simulator",
           "check_reset_options"]


def check_reset_options(options: Any, valid: tuple[str, ...], owner: str) -> dict[str, Any]:
    """``reset``'s options as a dict, or a clear error for a non-dict or an unknown key
    (Gymnasium leaves them to the env; a typo would otherwise be ignored silently)."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        from riskrl.errors import InvalidParameterTypeError

        raise InvalidParameterTypeError(
            f"The 'options' of {owner}.reset must be a dict or None. Got {options!r} instead.")
    unknown = sorted(set(options) - set(valid), key=str)
    if unknown:
        keys = ("there are none" if not valid else f"the valid key is {valid[0]!r}"
                if len(valid) == 1 else "the valid keys are "
                + " and ".join(repr(k) for k in valid))
        raise InvalidParameterError(f"{owner}.reset got unknown options {unknown!r}; {keys}.")
    return dict(options)


@runtime_checkable
class WeakSimulator(Protocol):
    """Structural type of an environment that offers a weak simulator."""

    horizon: int
    reward_bounds: tuple[float, float]

    def sample_transitions(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        m: int,
        rng: np.random.Generator,
        step: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def has_weak_simulator(env: Any) -> bool:
    """True if ``env`` (or the env it wraps) implements ``sample_transitions``."""
    base = getattr(env, "unwrapped", env)
    return callable(getattr(base, "sample_transitions", None))


def require_weak_simulator(env: Any, owner: str) -> Any:
    """Return ``env.unwrapped`` or raise a clear error naming ``sample_transitions``."""
    from riskrl.errors import NoWeakSimulatorError

    base = getattr(env, "unwrapped", env)
    if not has_weak_simulator(base):
        raise NoWeakSimulatorError(
            f"{owner} needs an environment with a weak simulator: {type(base).__name__} does "
            "not implement sample_transitions(states, actions, m, rng, step=None). Use a riskrl "
            "environment (riskrl/RobotNavigation-v0, riskrl/ForexTrading-v0, "
            "riskrl/TabularMDP-v0) or implement that method."
        )
    _refuse_transforming_wrappers(env, base, owner)
    return base


def _refuse_transforming_wrappers(env: Any, base: Any, owner: str) -> None:
    """The weak simulator is ``env.unwrapped``'s, in its own observation, action and reward
    units, while episodes step through the wrappers: a wrapper that changes any of them
    (an observation/action/reward wrapper, or other spaces) would mix the two silently."""
    import gymnasium

    kinds = (gymnasium.ObservationWrapper, gymnasium.ActionWrapper, gymnasium.RewardWrapper)
    layer = env
    while isinstance(layer, gymnasium.Wrapper):
        changed = isinstance(layer, kinds) or (
            layer.observation_space != base.observation_space
            or layer.action_space != base.action_space)
        if changed:
            raise InvalidParameterError(
                f"{owner} draws its weak-simulator samples from env.unwrapped "
                f"({type(base).__name__}), but the env is wrapped in {type(layer).__name__}, "
                "which transforms observations, actions or rewards: the samples and the "
                "episodes would be in different units. Pass the env without that wrapper (a "
                "transformed simulator needs its own sample_transitions).")
        layer = layer.env
