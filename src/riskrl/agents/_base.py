"""Shared machinery of riskrl learners: parameters, validation, histories, save/load.

Estimator-style, after scikit-learn: ``__init__`` stores its arguments and computes nothing;
``learn`` validates them (from ``_parameter_constraints`` and each agent's own checks) before
any numerics and sets learned state in attributes ending with ``_``. Unlike scikit-learn, the
same checks also run when an agent is constructed (fail fast: ``RAUCB(env, kernel="foo")``
raises at once, as ``RAUCB(env, kernel="foo").learn(1)`` does), so a bad value never waits
for a long run; ``learn`` repeats them for values changed by ``set_params``.
``get_params()`` comes from the signature, so the experiment runner can clone and sweep any
agent. ``save`` writes the parameters as JSON and the learned
arrays as ``.npz`` (no pickle); ``load`` rebuilds the agent from both.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import os
import warnings
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from riskrl._io import arrays_digest, read_json, read_npz, write_json, write_npz
from riskrl._validation import _init_parameter_names, get_params, validate_params
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

__all__ = ["BaseAgent", "History", "greedy_with_priority"]


def _read_saved(path: Path, owner: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """``params.json`` (a dict with "class" and "params") and the arrays of ``state.npz`` of a
    saved agent, or one clear error naming the folder (missing, unreadable or corrupt)."""
    if not path.is_dir():
        raise FileNotFoundError(f"{owner}.load: no saved agent at {str(path)!r} (no such folder).")
    try:
        meta = read_json(path / "params.json")
    except FileNotFoundError:
        raise FileNotFoundError(f"{owner}.load: {str(path)!r} is not a saved riskrl agent: "
                                "params.json is missing.") from None
    except (OSError, ValueError) as exc:  # JSONDecodeError is a ValueError
        raise InvalidParameterError(f"{owner}.load: {str(path / 'params.json')!r} is not "
                                    f"valid JSON ({exc}).") from None
    try:
        state = read_npz(path / "state.npz")
    except FileNotFoundError:
        raise FileNotFoundError(f"{owner}.load: {str(path)!r} is not a saved riskrl agent: "
                                "state.npz is missing.") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):  # numpy reads junk as pickle
        raise InvalidParameterError(
            f"{owner}.load: {str(path / 'state.npz')!r} is corrupt: not a NumPy .npz archive of "
            "plain arrays (riskrl never saves pickled data).") from None
    if not (isinstance(meta, dict) and isinstance(meta.get("class"), str)
            and isinstance(meta.get("params"), dict)):
        raise InvalidParameterError(
            f"{owner}.load: {str(path / 'params.json')!r} is not a saved riskrl agent's "
            "parameters (a JSON object with 'class' and 'params').")
    return meta, state


def check_learn_options(progress: Any, callback: Any, owner: str) -> None:
    """``progress`` must be a bool and ``callback`` None or callable (checked before the first
    episode: a bad callback used to fail only after it)."""
    if not isinstance(progress, bool | np.bool_):
        raise InvalidParameterTypeError(
            f"The 'progress' parameter of {owner} must be a bool. Got {progress!r} instead.")
    if callback is not None and not callable(callback):
        raise InvalidParameterTypeError(
            f"The 'callback' parameter of {owner} must be None or a callable "
            f"callback(agent, episode). Got {callback!r} instead.")


def greedy_with_priority(q: np.ndarray, prio: np.ndarray) -> np.ndarray:
    """Greedy actions over the last axis of ``q``, ties broken by the highest ``prio``.

    Parameters
    ----------
    q : ndarray of shape (..., A)
        Action values.
    prio : ndarray broadcastable to ``q``, values in [0, 1)
        Priorities of the actions (a random draw per episode makes the tie-breaking random
        while each episode's policy stays a deterministic function of the state).

    Returns
    -------
    actions : ndarray of shape ``q.shape[:-1]``
    """
    best = q.max(axis=-1, keepdims=True)
    return np.argmax(np.where(q == best, prio, -1.0), axis=-1)


@dataclass
class History:
    """What ``learn`` returns: one entry per episode.

    Attributes
    ----------
    returns : ndarray of shape (n_episodes,)
        Undiscounted return of each training episode (for two-policy learners: the mean of
        the two trajectories' returns).
    wall_time : ndarray of shape (n_episodes,)
        Seconds since ``learn`` started, at the end of each episode.
    regret : ndarray of shape (n_episodes,) or None
        Exact per-episode regret where the optimum is known.
    cumulative_regret : ndarray of shape (n_episodes,) or None
        ``np.cumsum(regret)`` (a property).
    extra : dict
        Algorithm-specific per-episode records (arrays or lists).
    """

    returns: np.ndarray
    wall_time: np.ndarray
    regret: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def cumulative_regret(self) -> np.ndarray | None:
        return None if self.regret is None else np.cumsum(self.regret)

    def __len__(self) -> int:
        return len(self.returns)


# set while agents are built without their construction checks (see unchecked_construction)
_UNCHECKED: contextvars.ContextVar[bool] = contextvars.ContextVar("riskrl_unchecked_agents",
                                                                  default=False)


@contextlib.contextmanager
def unchecked_construction() -> Iterator[None]:
    """Build agents inside this block without their construction checks: for ``load``,
    which checks the env its own way, and for config checks that have no env yet (they call
    ``validate_params`` on the agent themselves)."""
    token = _UNCHECKED.set(True)
    try:
        yield
    finally:
        _UNCHECKED.reset(token)


_NOT_SAVED = "not_saved_repr"
"""Key of the marker ``{_NOT_SAVED: repr(value)}`` that ``save`` writes for a parameter that
is code (no plain-format form) and that ``load`` takes back by name."""


class BaseAgent:
    """Base class: parameters from the signature, validation, and plain-format persistence.

    Subclasses declare ``_parameter_constraints`` and implement ``learn`` and ``act``; to be
    saved they list in ``_state_attributes`` the learned array attributes (names ending with
    ``_``) that ``load`` must restore. Parameters that cannot be written as JSON (the env, a
    risk-measure object) are written through ``_param_to_json``/``_param_from_json``.
    """

    _parameter_constraints: ClassVar[dict[str, list]] = {}
    _state_attributes: ClassVar[tuple[str, ...]] = ()
    _not_saved_params: ClassVar[tuple[str, ...]] = ("env", "model")

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Run ``_validate_params`` once the most derived ``__init__`` has stored every
        argument (so a subclass's own parameters exist when it runs)."""
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is None:
            return

        @functools.wraps(init)
        def __init__(self: BaseAgent, *args: Any, **kw: Any) -> None:
            init(self, *args, **kw)
            if type(self).__init__ is __init__ and not _UNCHECKED.get():
                self._validate_params()

        cls.__init__ = __init__  # type: ignore[method-assign]

    def get_params(self) -> dict[str, Any]:
        """The constructor parameters, read from the signature (sklearn's contract)."""
        return get_params(self)

    def set_params(self, **params: Any) -> BaseAgent:
        valid = self.get_params()
        for key, value in params.items():
            if key not in valid:
                from riskrl.errors import unknown_name

                raise unknown_name(f"parameter of {type(self).__name__}", key, valid)
            setattr(self, key, value)
        return self

    def _validate_params(self) -> None:
        validate_params(self)

    def __repr__(self) -> str:
        args = ", ".join(
            f"{k}={v!r}" for k, v in self.get_params().items() if k not in self._not_saved_params
        )
        return f"{type(self).__name__}({args})"

    # --- persistence -------------------------------------------------------------------------
    def _param_to_json(self, name: str, value: Any) -> Any:
        if hasattr(value, "spec_string"):
            try:
                return value.spec_string()
            except InvalidParameterTypeError:  # e.g. Distortion(g) or a user's own measure
                # code, not data: riskrl never pickles, so load takes it back by name
                return {_NOT_SAVED: repr(value)}
        return value

    @classmethod
    def _param_from_json(cls, name: str, value: Any) -> Any:
        return value

    def _saved_arrays(self) -> dict[str, np.ndarray]:
        """The arrays ``save`` writes to ``state.npz`` (those of ``_state_attributes``)."""
        return {name: getattr(self, name) for name in self._state_attributes
                if getattr(self, name, None) is not None}

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path/state.npz`` and ``path/params.json`` (atomic, no pickle).

        ``params.json`` records a SHA-256 of the arrays (``"state_sha256"``): ``load`` refuses
        a ``state.npz`` that was changed after saving or comes from another save.
        """
        path = Path(path)
        params = {
            k: self._param_to_json(k, v)
            for k, v in self.get_params().items()
            if k not in self._not_saved_params
        }
        arrays = {name: np.asarray(value) for name, value in self._saved_arrays().items()}
        write_npz(path / "state.npz", arrays)
        write_json(path / "params.json", {"class": type(self).__name__, "params": params,
                                          "state_sha256": arrays_digest(arrays)})
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, env: Any = None, **unsaved: Any) -> BaseAgent:
        """Rebuild an agent saved by ``save``; ``env`` (or model) is passed back in.

        Parameters that are code rather than data (a risk measure without a string form: a
        ``Distortion(g)`` or a measure of your own) cannot be saved in plain formats;
        ``params.json`` records their ``repr`` and they are passed back by name, e.g.
        ``RAUCB.load(path, env, risk=MixedCVaR(0.1, 0.5))`` (a warning says when its repr
        differs from the recorded one). A measure of your own with a ``_spec_name`` is saved
        in its string form; where that does not parse (its class, defined in a script, is
        not defined in this process), define or import the class first or pass it back the
        same way.
        """
        path = Path(path)
        meta, state = _read_saved(path, cls.__name__)
        if meta["class"] != cls.__name__:
            raise InvalidParameterError(
                f"{path} holds a {meta['class']!r} agent, not a {cls.__name__!r}."
            )
        digest = meta.get("state_sha256")  # (absent from files of older versions)
        if digest is not None and digest != arrays_digest(state):
            raise InvalidParameterError(
                f"{cls.__name__}.load: {str(path / 'state.npz')!r} does not match "
                f"{str(path / 'params.json')!r} (its checksum differs): the arrays were changed "
                "after saving, or the two files come from different saves. Save the agent "
                "again.")
        first = next(iter(_init_parameter_names(cls)), None)
        if env is None and first in cls._not_saved_params:  # (before anything else is said)
            raise InvalidParameterError(
                f"{cls.__name__}.load needs the {'model' if first == 'model' else 'environment'}"
                f" the agent was trained on: {cls.__name__}.load(path, {first}).")
        recorded = {k: v[_NOT_SAVED] for k, v in meta["params"].items()
                    if isinstance(v, dict) and set(v) == {_NOT_SAVED}}
        parsed, unparsed = {}, {}
        for k, v in meta["params"].items():
            if k in recorded:
                continue
            try:
                parsed[k] = cls._param_from_json(k, v)
            except ValueError as exc:  # e.g. a measure of a script's own ('__main__')
                unparsed[k] = (v, exc)
        for k, (v, exc) in unparsed.items():
            if k not in unsaved:
                raise InvalidParameterError(
                    f"{cls.__name__}.load: {str(path / 'params.json')!r} records {k}={v!r}, "
                    f"which does not parse here ({exc}). Define or import its class first, or "
                    f"pass it back: {cls.__name__}.load(path, {first or 'env'}, {k}=...)."
                ) from None
            value = unsaved[k]
            spec = value.spec_string() if hasattr(value, "spec_string") else None
            if spec != v:
                warnings.warn(
                    f"{cls.__name__}.load: the {k!r} passed back, {value!r}, differs from "
                    f"the saved agent's {v!r}.", UserWarning, stacklevel=2)
            parsed[k] = value
        extra = sorted(set(unsaved) - set(recorded) - set(unparsed))
        if extra:
            raise InvalidParameterError(
                f"{cls.__name__}.load takes back only the parameters that could not be saved "
                f"({sorted(recorded) or 'none here'}). Got {extra!r}; the others come from "
                f"{str(path / 'params.json')!r}.")
        missing = sorted(set(recorded) - set(unsaved))
        if missing:
            raise InvalidParameterError(
                f"{cls.__name__}.load: {str(path / 'params.json')!r} records "
                + ", ".join(f"{k}={recorded[k]}" for k in missing)
                + ", which has no plain-format form; pass it back: "
                f"{cls.__name__}.load(path, {first or 'env'}, "
                + ", ".join(f"{k}=..." for k in missing) + ").")
        for name, value in unsaved.items():
            if name in recorded and repr(value) != recorded[name]:
                warnings.warn(
                    f"{cls.__name__}.load: the {name!r} passed back, {value!r}, differs from "
                    f"the saved agent's {recorded[name]}.", UserWarning, stacklevel=2)
        params = {k: unsaved[k] if k in recorded else parsed[k] for k in meta["params"]}
        if first in cls._not_saved_params:
            params[first] = env
        with unchecked_construction():  # the env is checked by the agent's own load code
            agent = cls(**params)
        try:  # the constraint table (as learn checks it): a hand-edited params.json
            validate_params(agent)
        except (InvalidParameterError, InvalidParameterTypeError) as exc:
            raise InvalidParameterError(
                f"{cls.__name__}.load: {str(path / 'params.json')!r} holds an invalid "
                f"parameter: {exc}") from None
        unknown = sorted(name for name in state if not cls._saved_array(name))
        if unknown:
            raise InvalidParameterError(
                f"{cls.__name__}.load: {str(path / 'state.npz')!r} holds arrays that a "
                f"{cls.__name__} does not save: {unknown!r} (expected names among "
                f"{sorted(cls._state_attributes)!r}).")
        for name, value in state.items():
            setattr(agent, name, value)
        agent._after_load()
        return agent

    @classmethod
    def _saved_array(cls, name: str) -> bool:
        """Whether ``state.npz`` may hold an array called ``name`` (see ``save``)."""
        return name in cls._state_attributes

    def _after_load(self) -> None:
        """Hook for subclasses to rebuild derived state after ``load``."""
