"""Declarative parameter validation, after scikit-learn's ``_param_validation``.

An estimator-style class declares ``_parameter_constraints = {"alpha": [Interval(Real, 0, 1,
closed="right")], ...}`` and calls ``validate_params(self)`` (or
``validate_parameter(name, value, constraints, owner)``) once, before any numerics. A meta-test
checks every constructor parameter has a constraint.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

import numpy as np

from riskrl.errors import InvalidParameterError, InvalidParameterTypeError, did_you_mean

__all__ = [
    "Interval",
    "StrOptions",
    "Options",
    "Callable_",
    "InstanceOf",
    "NoneOk",
    "validate_parameter",
    "validate_params",
    "get_params",
    "check_random_state",
    "check_observations",
    "check_step",
    "check_state",
]


@dataclass(frozen=True)
class Interval:
    """A real or integer interval; ``closed`` in {"left", "right", "both", "neither"}.

    NaN never satisfies it, and neither do -inf and inf (an open end is unbounded, not a
    place for an infinite value: an infinite reward, bound or width only turns into an
    overflow or a NaN later), nor an int too large for a float (``10**400``).
    """

    type: type
    left: float | None
    right: float | None
    closed: str = "both"

    def is_satisfied_by(self, value: Any) -> bool:
        if isinstance(value, bool) or not isinstance(value, self.type):
            if not (self.type is Real and isinstance(value, np.floating | np.integer)):
                if not (self.type is Integral and isinstance(value, np.integer)):
                    return False
        try:
            v = float(value)
        except OverflowError:  # an int beyond the range of a float
            return False
        if not math.isfinite(v):
            return False
        lo_ok = self.left is None or (
            v >= self.left if self.closed in ("left", "both") else v > self.left
        )
        hi_ok = self.right is None or (
            v <= self.right if self.closed in ("right", "both") else v < self.right
        )
        return lo_ok and hi_ok

    def __str__(self) -> str:
        kind = "an int" if self.type is Integral else "a float"
        lb = "[" if self.closed in ("left", "both") and self.left is not None else "("
        rb = "]" if self.closed in ("right", "both") and self.right is not None else ")"
        lo = "-inf" if self.left is None else f"{self.left:g}"
        hi = "inf" if self.right is None else f"{self.right:g}"
        return f"{kind} in {lb}{lo}, {hi}{rb}"


@dataclass(frozen=True)
class StrOptions:
    """A string among a fixed set of options."""

    options: frozenset[str]

    def __init__(self, options: Iterable[str]):
        object.__setattr__(self, "options", frozenset(options))

    def is_satisfied_by(self, value: Any) -> bool:
        return isinstance(value, str) and value in self.options

    def __str__(self) -> str:
        return "a str among {" + ", ".join(repr(o) for o in sorted(self.options)) + "}"


@dataclass(frozen=True)
class Options:
    """A value among a fixed set (any hashable type); an unhashable value (a list, an
    array) is never among them."""

    options: tuple

    def is_satisfied_by(self, value: Any) -> bool:
        try:
            hash(value)
        except TypeError:  # (``in`` would compare an array elementwise)
            return False
        return value in self.options

    def __str__(self) -> str:
        return "one of " + ", ".join(repr(o) for o in self.options)


@dataclass(frozen=True)
class InstanceOf:
    """An instance of the given type(s)."""

    types: type | tuple[type, ...]

    def is_satisfied_by(self, value: Any) -> bool:
        return isinstance(value, self.types)

    def __str__(self) -> str:
        types = self.types if isinstance(self.types, tuple) else (self.types,)
        names = dict.fromkeys(t.__name__ for t in types)  # (numpy.bool_ is also 'bool')
        return "an instance of " + " or ".join(names)


class _CallableConstraint:
    def is_satisfied_by(self, value: Any) -> bool:
        return callable(value)

    def __str__(self) -> str:
        return "a callable"


class _NoneConstraint:
    def is_satisfied_by(self, value: Any) -> bool:
        return value is None

    def __str__(self) -> str:
        return "None"


Callable_ = _CallableConstraint()
NoneOk = _NoneConstraint()


def validate_parameter(name: str, value: Any, constraints: list, owner: str) -> None:
    """Raise a clear error unless ``value`` satisfies one of ``constraints``.

    The message names the parameter and its owner, lists what is allowed and echoes the
    value, e.g. ``The 'alpha' parameter of CVaR must be a float in (0, 1]. Got 1.5 instead.``
    """
    if any(c.is_satisfied_by(value) for c in constraints):
        return
    allowed = " or ".join(str(c) for c in constraints)
    hint = ""
    for c in constraints:
        if isinstance(c, StrOptions) and isinstance(value, str):
            hint = did_you_mean(value, c.options)
        elif hasattr(c, "hint"):  # a constraint that can say why (e.g. a risk string's parse)
            hint = c.hint(value) or hint
    msg = f"The {name!r} parameter of {owner} must be {allowed}. Got {value!r} instead.{hint}"
    # a TypeError where only numbers are allowed and the value is none (a str included)
    numeric = any(isinstance(c, Interval) for c in constraints)
    other = any(isinstance(c, StrOptions | InstanceOf) for c in constraints)
    number = isinstance(value, Real | np.generic) and not isinstance(value, str)
    if numeric and not other and not number:
        raise InvalidParameterTypeError(msg)
    raise InvalidParameterError(msg)


def validate_params(obj: Any) -> None:
    """Validate every constructor parameter of ``obj`` against ``obj._parameter_constraints``."""
    constraints: dict[str, list] = getattr(type(obj), "_parameter_constraints", {})
    owner = type(obj).__name__
    for name, value in get_params(obj).items():
        rule = constraints.get(name)
        if rule is None or rule == "no_validation" or "no_validation" in rule:
            continue
        validate_parameter(name, value, rule, owner)


def _init_parameter_names(cls: type) -> list[str]:
    sig = inspect.signature(cls.__init__)
    return [
        p.name
        for p in sig.parameters.values()
        if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    ]


def get_params(obj: Any) -> dict[str, Any]:
    """The constructor parameters of an estimator-style object, read from its signature."""
    return {name: getattr(obj, name) for name in _init_parameter_names(type(obj))}


def check_random_state(seed: int | np.random.Generator | np.random.SeedSequence | None,
                       name: str = "seed") -> np.random.Generator:
    """Turn an int, a SeedSequence, a Generator or None into a ``numpy.random.Generator``.

    A Generator is returned as is (shared state); anything else makes a new one. Never touches
    NumPy's global generator.
    """
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or isinstance(seed, np.random.SeedSequence):
        return np.random.default_rng(seed)
    if isinstance(seed, Integral | np.integer) and not isinstance(seed, bool) and seed >= 0:
        return np.random.default_rng(int(seed))
    raise InvalidParameterError(
        f"The {name!r} parameter must be a non-negative int, a numpy.random.Generator, a "
        f"SeedSequence or None. Got {seed!r} instead."
    )


CallableT = Callable[..., Any]


def check_observations(observations: Any, owner: str, *, shape: tuple[int, ...] | None = None,
                       n_states: int | None = None, batch: bool = True) -> np.ndarray:
    """A batch of observations checked against the env's observation space.

    Parameters
    ----------
    observations : array-like
        One observation or a batch: shape ``shape`` or ``(N, *shape)`` for a Box space; an
        int or ints for a Discrete space.
    owner : str
        Who asks, for the message (e.g. ``"RAUCB.act"``).
    shape : tuple of int, optional
        The Box observation shape (then values must be finite numbers).
    n_states : int, optional
        The number of states of a Discrete space (then values must be integers in
        ``[0, n_states)``).
    batch : bool, default=True
        Whether a batch is accepted (False: one observation only; for a Discrete space the
        caller checks that, and the message asks for one state).

    Returns
    -------
    ndarray
        float64 of shape (N, *shape) for a Box space, intp of shape (N,) for a Discrete one.

    Raises
    ------
    InvalidParameterError
        Naming the observation, the allowed shape or range and what was passed.
    """
    try:
        arr = np.asarray(observations)
    except Exception as exc:  # ragged lists and the like
        raise InvalidParameterError(
            f"The observation passed to {owner} must be array-like. Got {observations!r}.") from exc
    if n_states is not None:
        flat = arr.reshape(-1)
        integral = (np.issubdtype(arr.dtype, np.integer) or (
            np.issubdtype(arr.dtype, np.floating) and bool(np.all(np.isfinite(flat)))
            and bool(np.all(flat == np.round(flat)))))
        if arr.dtype == bool or arr.ndim > 1 or not integral or (
                flat.size and (flat.min() < 0 or flat.max() >= n_states)):
            raise InvalidParameterError(
                f"The observation passed to {owner} must be a state (an int) in "
                f"[0, {n_states - 1}]" + (", or a 1-d array of them" if batch else "")
                + f". Got {observations!r}.")
        return flat.astype(np.intp)
    shape = tuple(shape or ())
    if arr.shape == shape:
        arr = arr[None]
    if arr.shape[1:] != shape or arr.ndim != len(shape) + 1 or (not batch and len(arr) != 1):
        batches = "(" + ", ".join(["N", *map(str, shape)]) + ")"
        also = f" (or {batches} for a batch)" if batch else " (one observation, not a batch)"
        raise InvalidParameterError(
            f"The observation passed to {owner} must have shape {shape}{also}. Got shape "
            f"{arr.shape}.")
    if not (np.issubdtype(arr.dtype, np.number) and arr.dtype != bool) or np.iscomplexobj(arr):
        raise InvalidParameterTypeError(
            f"The observation passed to {owner} must be real numbers. Got dtype {arr.dtype}.")
    arr = arr.astype(np.float64, copy=False)
    if not np.all(np.isfinite(arr)):
        raise InvalidParameterError(
            f"The observation passed to {owner} must be finite (no NaN or inf). Got "
            f"{observations!r}.")
    return arr


def check_step(step: Any, horizon: int, owner: str) -> int:
    """``step`` as an int in ``[0, horizon)``, or an error naming it (bools refused)."""
    if isinstance(step, bool) or not isinstance(step, Integral | np.integer) or not (
            0 <= int(step) < horizon):
        raise InvalidParameterError(
            f"The 'step' passed to {owner} must be an int in [0, {horizon - 1}]. Got {step!r} "
            "instead.")
    return int(step)


def check_state(observation: Any, n_states: int, owner: str) -> int:
    """One state of a Discrete space (an int in ``[0, n_states)``), or an error naming it."""
    if np.ndim(observation) != 0:
        raise InvalidParameterError(
            f"The observation passed to {owner} must be one state (an int) in "
            f"[0, {n_states - 1}]. Got {observation!r}.")
    return int(check_observations(observation, owner, n_states=n_states, batch=False)[0])
