"""Exceptions raised by riskrl.

Every exception subclasses a built-in (`ValueError` or `TypeError`) so callers can catch
the usual types. Messages name the parameter, state the rule, echo the value with ``!r``
and, where it helps, suggest a fix ("did you mean ...?"), as Gymnasium's ``error.py`` does.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

from gymnasium.error import ResetNeeded

__all__ = [
    "RiskrlError",
    "InvalidParameterError",
    "InvalidParameterTypeError",
    "UnknownNameError",
    "MissingDependencyError",
    "NoWeakSimulatorError",
    "EpisodeEndedError",
    "did_you_mean",
]


class RiskrlError(Exception):
    """Base class of every riskrl exception."""


class InvalidParameterError(RiskrlError, ValueError):
    """A parameter or an input array has a value outside its allowed range."""


class InvalidParameterTypeError(RiskrlError, TypeError):
    """A parameter has the wrong type."""


class UnknownNameError(InvalidParameterError):
    """An unknown identifier: environment, algorithm, risk string, kernel, solver, ..."""


class MissingDependencyError(RiskrlError, ImportError):
    """An optional dependency (an extra such as ``riskrl[mujoco]``) is not installed."""


class NoWeakSimulatorError(InvalidParameterError):
    """The environment does not implement ``sample_transitions`` (the weak simulator)."""


class EpisodeEndedError(InvalidParameterError, ResetNeeded):
    """``step()`` after the episode ended (or before ``reset()``): a ``ValueError`` and
    Gymnasium's ``ResetNeeded`` alike, in every riskrl environment."""


def did_you_mean(name: str, options: Iterable[str]) -> str:
    """Return ``" Did you mean 'x'?"`` for the closest option, or an empty string."""
    close = difflib.get_close_matches(str(name), [str(o) for o in options], n=1, cutoff=0.5)
    return f" Did you mean {close[0]!r}?" if close else ""


def unknown_name(kind: str, name: object, options: Iterable[str]) -> UnknownNameError:
    """Build the standard error for an unknown identifier, listing the valid ones."""
    options = sorted(str(o) for o in options)
    hint = did_you_mean(str(name), options)
    return UnknownNameError(
        f"Unknown {kind} {name!r}.{hint} Valid values are: {', '.join(options)}."
    )
