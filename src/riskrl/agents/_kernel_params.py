"""Parameter constraints shared by the kernel learners (RA-UCB, KOVI).

Constraint objects follow :mod:`riskrl._validation`: ``is_satisfied_by(value)`` and a
``__str__`` that completes "must be ...".
"""

from __future__ import annotations

from numbers import Integral, Real
from typing import Any

import numpy as np

from riskrl._validation import InstanceOf, Interval, NoneOk, Options, StrOptions

__all__ = ["RiskConstraint", "PositiveFloats", "SquareMatrix", "KERNEL_CONSTRAINTS"]


class RiskConstraint:
    """A riskrl.risk measure (callable with ``is_coherent``) or its string form."""

    def is_satisfied_by(self, value: Any) -> bool:
        if isinstance(value, str):
            from riskrl.risk import risk_measure

            try:
                risk_measure(value)
            except ValueError:
                return False
            return True
        # an instance, not the class itself (CVaR has is_coherent and is callable too)
        return not isinstance(value, type) and callable(value) and hasattr(value, "is_coherent")

    def hint(self, value: Any) -> str:
        """Why a string does not parse (the parser's own message), else nothing."""
        if isinstance(value, str):
            from riskrl.risk import risk_measure

            try:
                risk_measure(value)
            except ValueError as exc:
                return f" {exc}"
        return ""

    def __str__(self) -> str:
        return "a riskrl.risk measure (e.g. CVaR(0.1)) or its string form (e.g. 'cvar:0.1')"


def _float_array(value: Any) -> np.ndarray | None:
    """``value`` as a float64 array if it is an array-like of numbers (not a scalar)."""
    if isinstance(value, str | bytes | dict) or np.isscalar(value):
        return None
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None


class PositiveFloats:
    """A non-empty 1-D sequence of positive finite floats (one per state dimension)."""

    def is_satisfied_by(self, value: Any) -> bool:
        arr = _float_array(value)
        return (arr is not None and arr.ndim == 1 and arr.size > 0
                and bool(np.all(np.isfinite(arr) & (arr > 0))))

    def __str__(self) -> str:
        return "a sequence of positive floats (one per observation dimension)"


class SquareMatrix:
    """A square 2-D array-like of finite floats (checked for PSD against the env later)."""

    def is_satisfied_by(self, value: Any) -> bool:
        arr = _float_array(value)
        return (arr is not None and arr.ndim == 2 and arr.shape[0] == arr.shape[1]
                and bool(np.isfinite(arr).all()))

    def __str__(self) -> str:
        return "an (A, A) positive semi-definite matrix"


KERNEL_CONSTRAINTS: dict[str, list] = {
    "env": "no_validation",  # checked at learn (spaces, weak simulator)
    "beta": [Interval(Real, 0, None, closed="left")],
    "lam": [Interval(Real, 0, None, closed="neither"), NoneOk],
    "kernel": [StrOptions({"rbf", "matern", "onehot"})],
    "length_scale": [Interval(Real, 0, None, closed="neither"), PositiveFloats()],
    "nu": [Options((0.5, 1.5, 2.5))],
    "action_kernel": [StrOptions({"delta"}), SquareMatrix()],
    "max_cache_gb": [Interval(Real, 0, None, closed="left")],
    "n_jobs": [Interval(Integral, 1, None, closed="left"), Options((-1,)), NoneOk],
    "seed": [Interval(Integral, 0, None, closed="left"), NoneOk],
}
"""Constraints of the parameters RA-UCB and KOVI share."""

BOOL = [InstanceOf((bool, np.bool_))]
