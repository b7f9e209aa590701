"""Quantile-type measures: Expectation, CVaR, VaR and WorstCase (the ess-inf).

All follow SPEC §2 on sorted atoms v_(1) <= ... <= v_(n) with probabilities p_(i) and
cumulative sums c_i = sum_{j <= i} p_(j): one argsort, then cumulative sums. With
``weights=None`` (equally weighted samples) CVaR and VaR sort the values and read the answer
from the first columns, which costs one ``np.sort``.
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np
from numpy.typing import NDArray

from riskrl._validation import Interval
from riskrl.risk._base import (
    RiskMeasure,
    check_finite,
    check_sorted_finite,
    float_param,
    mean_atoms,
    sort_atoms,
    unsort,
)

__all__ = ["Expectation", "CVaR", "VaR", "WorstCase"]

_VAR_RTOL = 1e-10
"""VaR reads ``c_i >= alpha`` as ``c_i >= alpha * (1 - _VAR_RTOL)`` so that rounding in the
cumulative sums (e.g. five weights of 0.02 against alpha = 0.1) does not skip an atom."""


class Expectation(RiskMeasure):
    """The mean, ``rho(Z) = E[Z]`` (risk neutral; coherent). String form ``"mean"``.

    Its envelope is ``q = p``.
    """

    _spec_name = "mean"

    def __init__(self) -> None:
        pass

    def _value(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        check_finite(v, owner)
        return mean_atoms(v, w)

    def _envelope(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        check_finite(v, owner)
        if w is None:
            return np.full(v.shape, 1.0 / v.shape[-1])
        return w.copy()


class CVaR(RiskMeasure):
    """Conditional value-at-risk of the lower tail of mass ``alpha`` (coherent).

    ``CVaR_alpha(Z) = sup_b { b - E[(b - Z)^+] / alpha }``, the mean of the worst
    ``alpha``-fraction of outcomes: the lowest atoms get weight ``p / alpha`` until mass
    ``alpha`` is used, the boundary atom a fraction of it. ``CVaR(1)`` is the mean and
    ``CVaR_alpha -> min Z`` as ``alpha -> 0``. String form ``"cvar:ALPHA"``.

    Parameters
    ----------
    alpha : float in (0, 1]
        Lower-tail fraction: 0.1 is risk averse, 0.9 risk tolerant.

    Notes
    -----
    On sorted atoms, ``rho = (1/alpha) sum_i v_(i) min(p_(i), max(0, alpha - c_{i-1}))``.
    The envelope is ``{xi : 0 <= xi <= 1/alpha, E_p[xi] = 1}``; the returned
    ``q_(i) = min(p_(i), max(0, alpha - c_{i-1})) / alpha`` attains the minimum.

    References
    ----------
    R. T. Rockafellar and S. Uryasev, "Conditional value-at-risk for general loss
    distributions", Journal of Banking & Finance 26(7), 2002 (Eq. 2.2 and Prop. 8).
    C. Acerbi and D. Tasche, "On the coherence of expected shortfall", Journal of Banking &
    Finance 26(7), 2002 (Eq. 3.3).
    """

    _parameter_constraints = {"alpha": [Interval(Real, 0, 1, closed="right")]}
    _spec_name = "cvar"

    def __init__(self, alpha: float) -> None:
        self.alpha = float_param(alpha)
        self._validate()

    def _value(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        alpha = self.alpha
        if w is None:
            n = v.shape[-1]
            vs = np.sort(v, axis=-1)
            check_sorted_finite(vs, owner)
            k = alpha * n  # mass alpha in units of one atom (1/n)
            kf = min(int(math.floor(k)), n)
            if kf == 0:  # the tail lies within the lowest atom: its value, exactly (k * v / k
                return vs[..., 0].copy()  # loses digits where k is subnormal)
            with np.errstate(over="ignore", invalid="ignore"):
                total = np.einsum("...i->...", vs[..., :kf])
                if kf < n:
                    total = total + (k - kf) * vs[..., kf]
                value = total / k
                if not np.isfinite(value).all():  # a sum beyond float64's range (near 1e308)
                    scaled = np.einsum("...i->...", vs[..., :kf] / k)
                    if kf < n:
                        scaled = scaled + ((k - kf) / k) * vs[..., kf]
                    value = np.where(np.isfinite(value), value, scaled)
            return value
        _, vs, ws = sort_atoms(v, w, owner)
        mass = self._tail_mass(ws)
        # (divided by the mass actually used, alpha up to rounding: exact translation
        # equivariance even where alpha is far below one ulp of the cumulative weights)
        total = mass.sum(axis=-1)
        value = np.einsum("...i,...i->...", vs, mass) / total
        # a tail within the lowest atom is that atom, exactly (alpha v / alpha rounds)
        value = np.where(mass[..., 0] == total, vs[..., 0], value)
        tiny = total < 1e-290  # subnormal masses lose digits in the products: normalise first
        if np.any(tiny):
            with np.errstate(invalid="ignore", divide="ignore"):
                q = mass / total[..., None]
            value = np.where(tiny, np.einsum("...i,...i->...", vs, q), value)
        return value

    def _tail_mass(self, ws: NDArray) -> NDArray:
        """min(p_(i), max(0, alpha - c_{i-1})) on sorted weights; c_{i-1} is the exclusive
        cumulative sum (not cumsum - p, which loses ulps of c_i: far more than a small
        alpha when a large weight sits next to a tiny one)."""
        c_prev = np.zeros_like(ws)
        np.cumsum(ws[..., :-1], axis=-1, out=c_prev[..., 1:])
        return np.clip(self.alpha - c_prev, 0.0, ws)

    def _envelope(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        if w is None:  # equal weights: mass clip(k - i, 0, 1) / n on the i-th lowest atom
            n = v.shape[-1]
            order, _, _ = sort_atoms(v, np.broadcast_to(1.0 / n, v.shape), owner)
            k = self.alpha * n
            q = np.clip(k - np.arange(n, dtype=np.float64), 0.0, 1.0) / k
            return unsort(np.broadcast_to(q, v.shape), order)
        order, _, ws = sort_atoms(v, w, owner)
        mass = self._tail_mass(ws)
        return unsort(mass / mass.sum(axis=-1, keepdims=True), order)


class VaR(RiskMeasure):
    """Value-at-risk: the lower ``alpha``-quantile ``v_(i*)``, ``i* = min{i : c_i >= alpha}``.

    Monotone, translation invariant and positively homogeneous but **not** super-additive,
    hence not coherent (``is_coherent = False``, no envelope). String form ``"var:ALPHA"``.

    Parameters
    ----------
    alpha : float in (0, 1]
        Lower-tail fraction.

    Notes
    -----
    The test ``c_i >= alpha`` is made with a relative tolerance of 1e-10 so that rounding in
    the cumulative sums does not move the quantile to the next atom.

    References
    ----------
    P. Artzner, F. Delbaen, J.-M. Eber and D. Heath, "Coherent measures of risk",
    Mathematical Finance 9(3), 1999 (Def. 2.3 and Sec. 3.3: VaR is not sub-additive).
    """

    is_coherent = False
    _axioms = frozenset({"monotone", "translation", "homogeneous"})
    _parameter_constraints = {"alpha": [Interval(Real, 0, 1, closed="right")]}
    _spec_name = "var"

    def __init__(self, alpha: float) -> None:
        self.alpha = float_param(alpha)
        self._validate()

    def _value(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        target = self.alpha * (1.0 - _VAR_RTOL)
        if w is None:
            n = v.shape[-1]
            vs = np.sort(v, axis=-1)
            check_sorted_finite(vs, owner)
            i = min(max(math.ceil(target * n) - 1, 0), n - 1)
            return vs[..., i].copy()
        _, vs, ws = sort_atoms(v, w, owner)
        c = np.cumsum(ws, axis=-1)
        c /= c[..., -1:]  # total mass exactly one; zero-weight atoms keep c unchanged
        i = np.argmax(c >= target, axis=-1)
        return np.take_along_axis(vs, i[..., None], axis=-1)[..., 0]


class WorstCase(RiskMeasure):
    """The essential infimum ``min {v_i : p_i > 0}`` (coherent; CVaR's limit alpha -> 0).

    Zero-weight atoms are ignored. The envelope is a point mass on one minimal atom.
    String form ``"worst"``.
    """

    _spec_name = "worst"

    def __init__(self) -> None:
        pass

    def _masked(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        check_finite(v, owner)
        return v if w is None else np.where(w > 0, v, np.inf)

    def _value(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        return self._masked(v, w, owner).min(axis=-1)

    def _envelope(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        i = np.argmin(self._masked(v, w, owner), axis=-1)
        q = np.zeros(v.shape)
        np.put_along_axis(q, i[..., None], 1.0, axis=-1)
        return q
