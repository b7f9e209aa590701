"""Moment-based measures: MeanSemideviation (coherent), EntropicRisk and MeanVariance (not).

Reward convention: deviations below the mean are the risk.
"""

from __future__ import annotations

from numbers import Real

import numpy as np
from numpy.typing import NDArray

from riskrl._validation import Interval
from riskrl.risk._base import RiskMeasure, check_finite, float_param
from riskrl.risk._base import mean_atoms as _mean

__all__ = ["MeanSemideviation", "EntropicRisk", "MeanVariance"]


def _support_min(v: NDArray, w: NDArray | None) -> NDArray:
    """min over atoms of positive weight."""
    return v.min(axis=-1) if w is None else np.where(w > 0, v, np.inf).min(axis=-1)


class MeanSemideviation(RiskMeasure):
    """Mean minus ``kappa`` times the lower semideviation of order ``order`` (coherent).

    ``rho(Z) = E Z - kappa (E[((E Z - Z)^+)^s])^(1/s)``, ``s = order``. Coherent for
    ``kappa in [0, 1]`` and ``s >= 1``. String form ``"semidev:KAPPA[:ORDER]"``.

    Parameters
    ----------
    kappa : float in [0, 1]
        Weight of the semideviation (0 gives the mean).
    order : float >= 1, default=1.0
        Order s of the semideviation (1: mean absolute lower deviation; 2: semi-standard
        deviation).

    Notes
    -----
    Envelope (closed form of the subgradient): with ``d = (E Z - Z)^+`` and
    ``h = (d / ||d||_s)^(s-1)`` (``h = 1{d > 0}`` for s = 1),
    ``xi = 1 + kappa (h - E h)`` and ``q = p xi``; ``q >= 0`` because ``E h <= 1``
    (Hoelder), and ``E[xi Z] = rho(Z)``. When Z is constant, ``q = p``. It is computed as
    ``h = r^(s-1) A^(-(s-1)/s)``, ``r = d / max d``, ``A = E r^s`` (``||d||_s = max d
    A^(1/s)``): raising ``d / ||d||_s``, a ratio rounded near 1, to a large power s - 1
    would amplify its rounding error.

    References
    ----------
    W. Ogryczak and A. Ruszczynski, "From stochastic dominance to mean-risk models:
    Semideviations as risk measures", European Journal of Operational Research 116(1), 1999.
    A. Shapiro, D. Dentcheva and A. Ruszczynski, "Lectures on Stochastic Programming",
    SIAM, 2009 (Sec. 6.3, mean-upper-semideviation and its dual set; here in reward form).
    """

    _parameter_constraints = {
        "kappa": [Interval(Real, 0, 1, closed="both")],
        "order": [Interval(Real, 1, None, closed="left")],
    }
    _spec_name = "semidev"

    def __init__(self, kappa: float, order: float = 1.0) -> None:
        self.kappa = float_param(kappa)
        self.order = float_param(order)
        self._validate()

    def _parts(self, v: NDArray, w: NDArray | None, owner: str):
        """``E Z`` and ``d = (E Z - Z)^+`` (0 on zero-weight atoms)."""
        check_finite(v, owner)
        m = _mean(v, w)
        d = np.maximum(m[..., None] - v, 0.0)
        if w is not None:
            d = np.where(w > 0, d, 0.0)
        return m, d

    def _scaled(self, d: NDArray, w: NDArray | None):
        """``top = max d``, ``r = d / top`` and ``A = E r^s`` (r = A = 0 where d = 0): the
        semideviation is ``top A^(1/s)``, scaled before the power (no overflow for large
        s)."""
        top = d.max(axis=-1)
        r = d / np.where(top > 0, top, 1.0)[..., None]
        return top, r, _mean(r**self.order, w)

    def _value(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        m, d = self._parts(v, w, owner)
        if self.order == 1.0:
            return m - self.kappa * _mean(d, w)
        top, _, A = self._scaled(d, w)
        return m - self.kappa * top * A ** (1.0 / self.order)

    def _envelope(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        _, d = self._parts(v, w, owner)
        s = self.order
        if s == 1.0:
            h = (d > 0).astype(np.float64)
        else:  # (d / ||d||_s)^(s-1), with ||d||_s = top A^(1/s)
            _, r, A = self._scaled(d, w)
            h = r ** (s - 1.0) * (np.where(A > 0, A, 1.0) ** ((1.0 - s) / s))[..., None]
        xi = 1.0 + self.kappa * (h - _mean(h, w)[..., None])
        np.maximum(xi, 0.0, out=xi)  # (rounding only: E h <= 1)
        p = 1.0 / v.shape[-1] if w is None else w
        return p * xi


class EntropicRisk(RiskMeasure):
    """The entropic risk ``rho(Z) = -(1/theta) log E[exp(-theta Z)]`` (convex, not coherent).

    Monotone, translation invariant and concave (``rho <= E Z``) but not positively
    homogeneous, so ``is_coherent = False``. ``theta -> 0`` gives the mean; for
    ``Z ~ N(mu, sigma^2)``, ``rho = mu - theta sigma^2 / 2``. Computed as a log-sum-exp
    shifted by the minimum (no overflow), with ``log1p`` and ``expm1`` where ``E exp(-theta u)``
    is near 1 (small ``theta``: no cancellation, so ``rho <= E Z`` holds to rounding). String
    form ``"entropic:THETA"``.

    Parameters
    ----------
    theta : float > 0
        Risk-aversion coefficient.

    References
    ----------
    H. Foellmer and A. Schied, "Stochastic Finance: An Introduction in Discrete Time",
    de Gruyter, 2004 (Ch. 4, the entropic risk measure). R. A. Howard and J. E. Matheson,
    "Risk-sensitive Markov decision processes", Management Science 18(7), 1972.
    """

    is_coherent = False
    _axioms = frozenset({"monotone", "translation", "concave", "averse"})
    _parameter_constraints = {"theta": [Interval(Real, 0, None, closed="neither")]}
    _spec_name = "entropic"

    def __init__(self, theta: float) -> None:
        self.theta = float_param(theta)
        self._validate()

    def _value(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        check_finite(v, owner)
        m = _support_min(v, w)
        u = v - m[..., None]
        if w is not None:
            u = np.where(w > 0, u, 0.0)
        t = -self.theta * u
        mean_exp = _mean(np.exp(t), w)
        # Near the mean (small theta u) log(E e^t) cancels: log1p(E[e^t - 1]) keeps every digit.
        # Where E e^t is small, log1p(-(1 - E e^t)) would lose P(Z = min Z) instead: log.
        near = mean_exp > 0.5
        log_mean = np.log(np.where(near, 1.0, mean_exp))
        if np.any(near):
            log_mean = np.where(near, np.log1p(_mean(np.expm1(t), w)), log_mean)
        return m - log_mean / self.theta


class MeanVariance(RiskMeasure):
    """Mean minus ``lam`` times the variance, ``rho(Z) = E Z - lam Var Z`` (not coherent).

    Translation invariant and concave but neither monotone nor positively homogeneous,
    so ``is_coherent = False``. String form ``"meanvar:LAM"``.

    Parameters
    ----------
    lam : float >= 0
        Variance penalty.

    References
    ----------
    H. Markowitz, "Portfolio selection", The Journal of Finance 7(1), 1952.
    """

    is_coherent = False
    _axioms = frozenset({"translation", "concave", "averse"})
    _parameter_constraints = {"lam": [Interval(Real, 0, None, closed="left")]}
    _spec_name = "meanvar"

    def __init__(self, lam: float) -> None:
        self.lam = float_param(lam)
        self._validate()

    def _value(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        check_finite(v, owner)
        m = _mean(v, w)
        if self.lam == 0.0:
            return m
        with np.errstate(over="ignore", invalid="ignore"):  # a variance beyond float64's
            d = v - m[..., None]  # range is inf: the value is then -inf (its limit), not NaN
            d *= d
            var = _mean(d, w)
            if w is not None and not np.isfinite(var).all():  # 0 * inf at a zero weight
                var = np.where(np.isfinite(var), var, _mean(np.where(w > 0, d, 0.0), w))
        return m - self.lam * var
