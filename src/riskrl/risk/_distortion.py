"""Distortion (spectral) risk measures: Distortion(g), WangTransform and PowerDistortion.

On sorted atoms v_(1) <= ... <= v_(n) with cumulative probabilities c_i,
``rho = sum_i v_(i) [g(c_i) - g(c_{i-1})]`` (SPEC §2), a Choquet integral that puts the
distorted mass ``g(c_i) - g(c_{i-1})`` on the i-th lowest atom. The measure is coherent iff
the distortion g: [0, 1] -> [0, 1] (non-decreasing, g(0) = 0, g(1) = 1) is concave.
"""

from __future__ import annotations

from collections.abc import Callable
from numbers import Real

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr, ndtri

from riskrl._validation import Callable_, Interval
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError
from riskrl.risk._base import RiskMeasure, check_sorted_finite, float_param, sort_atoms, unsort

__all__ = ["Distortion", "WangTransform", "PowerDistortion"]

_GRID = np.linspace(0.0, 1.0, 1001)


class Distortion(RiskMeasure):
    """The distortion risk measure of a user-supplied distortion function ``g``.

    ``rho(Z) = sum_i v_(i) [g(c_i) - g(c_{i-1})]``: the expectation of Z under the
    distorted cumulative distribution ``g(F_Z)``. ``g(u) = min(u / alpha, 1)`` gives CVaR,
    ``g(u) = u`` the mean.

    Parameters
    ----------
    g : callable
        A vectorised function on [0, 1] (takes and returns an ndarray of the same shape),
        non-decreasing with g(0) = 0 and g(1) = 1. Checked on a grid of 1001 points when the
        measure is built; it is coherent (``is_coherent``) iff g is concave on that grid,
        otherwise it is still a monotone, translation-invariant, positively homogeneous
        measure but has no envelope.

    Notes
    -----
    The envelope of a concave distortion is the core ``{q : q(A) <= g(p(A)) for all A}``
    of the submodular capacity ``g o p``; its minimiser for Z is the greedy
    ``q_(i) = g(c_i) - g(c_{i-1})`` (Edmonds), returned in the original atom order.
    A Distortion with a custom ``g`` has no string form (``spec_string`` raises).

    References
    ----------
    D. Denneberg, "Non-Additive Measure and Integral", Kluwer, 1994 (Ch. 6, Choquet
    integral of a distorted probability). S. Wang, "Premium calculation by transforming the
    layer premium density", ASTIN Bulletin 26(1), 1996. C. Acerbi, "Spectral measures of
    risk: A coherent representation of subjective risk aversion", Journal of Banking &
    Finance 26(7), 2002 (Thm. 4.1: coherent iff the spectrum is non-increasing).
    """

    _parameter_constraints = {"g": [Callable_]}

    def __init__(self, g: Callable[[NDArray], NDArray]) -> None:
        self.g = g
        self._validate()
        self.is_coherent = self._check_distortion()
        if not self.is_coherent:
            self._axioms = frozenset({"monotone", "translation", "homogeneous"})

    def _g(self, u: NDArray) -> NDArray:
        return self.g(u)

    def _check_distortion(self) -> bool:
        owner = type(self).__name__
        try:
            out = np.asarray(self._g(_GRID.copy()), dtype=np.float64)
        except Exception as exc:  # a user callable may raise anything: report it clearly
            raise InvalidParameterTypeError(
                f"The 'g' parameter of {owner} must be a vectorised function of an ndarray on "
                f"[0, 1]; calling it on an array raised {type(exc).__name__}: {exc}"
            ) from exc
        if out.shape != _GRID.shape:
            raise InvalidParameterError(
                f"The 'g' parameter of {owner} must map an ndarray of shape {_GRID.shape} to "
                f"values of the same shape. Got shape {out.shape} instead."
            )
        if not np.isfinite(out).all():
            u = float(_GRID[~np.isfinite(out)][0])
            raise InvalidParameterError(
                f"The 'g' parameter of {owner} must be finite on [0, 1]. Got "
                f"g({u:g}) = {float(out[~np.isfinite(out)][0])!r}."
            )
        if abs(out[0]) > 1e-9 or abs(out[-1] - 1.0) > 1e-9:
            raise InvalidParameterError(
                f"The 'g' parameter of {owner} must satisfy g(0) = 0 and g(1) = 1. Got "
                f"g(0) = {float(out[0])!r} and g(1) = {float(out[-1])!r} instead."
            )
        if (np.diff(out) < -1e-12).any():
            raise InvalidParameterError(
                f"The 'g' parameter of {owner} must be non-decreasing on [0, 1]."
            )
        # concave on the grid up to rounding (a curvature g'' above 1e-7 is not rounding)
        return bool((np.diff(out, 2) <= 1e-13).all())

    def _weights_sorted(self, ws: NDArray) -> NDArray:
        """Distorted masses g(c_i) - g(c_{i-1}) of sorted atoms."""
        c = np.cumsum(ws, axis=-1)
        c /= c[..., -1:]  # total mass exactly one; zero-weight atoms keep c unchanged
        np.clip(c, 0.0, 1.0, out=c)
        gc = self._g(c)
        return np.diff(gc, axis=-1, prepend=0.0)

    def _uniform_masses(self, n: int) -> NDArray:
        return np.diff(self._g(np.arange(n + 1) / n))

    def _value(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        if w is None:
            vs = np.sort(v, axis=-1)
            check_sorted_finite(vs, owner)
            return vs @ self._uniform_masses(v.shape[-1])
        _, vs, ws = sort_atoms(v, w, owner)
        return np.einsum("...i,...i->...", vs, self._weights_sorted(ws))

    def _envelope(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        if w is None:
            w = np.broadcast_to(1.0 / v.shape[-1], v.shape)
        order, _, ws = sort_atoms(v, w, owner)
        return unsort(self._weights_sorted(ws), order)

    def spec_string(self) -> str:
        if type(self) is Distortion:
            raise InvalidParameterTypeError(
                f"{self!r} uses a custom distortion and has no string form; use "
                f"WangTransform, PowerDistortion or CVaR, or rebuild it in Python."
            )
        return super().spec_string()


class WangTransform(Distortion):
    """Wang's transform, the distortion ``g(u) = Phi(Phi^{-1}(u) + lam)`` (coherent).

    ``lam = 0`` is the mean; larger ``lam`` is more risk averse. For ``Z ~ N(mu, sigma^2)``
    the distorted law is ``N(mu - lam sigma, sigma^2)``, so ``rho(Z) = mu - lam sigma``.
    String form ``"wang:LAM"``.

    Parameters
    ----------
    lam : float >= 0
        The shift of the normal quantile.

    References
    ----------
    S. Wang, "A class of distortion operators for pricing financial and insurance risks",
    Journal of Risk and Insurance 67(1), 2000 (Eq. 3; here applied to the cumulative
    distribution of rewards, so the lower tail is overweighted).
    """

    is_coherent = True
    _parameter_constraints = {"lam": [Interval(Real, 0, None, closed="left")]}
    _spec_name = "wang"

    def __init__(self, lam: float) -> None:
        self.lam = float_param(lam)
        self._validate()

    def _g(self, u: NDArray) -> NDArray:
        return ndtr(ndtri(u) + self.lam)


class PowerDistortion(Distortion):
    """The power distortion ``g(u) = u**gamma``, ``gamma in (0, 1]`` (coherent).

    ``gamma = 1`` is the mean; smaller ``gamma`` overweights the lower tail more. For
    ``Z ~ U(0, 1)``, ``rho(Z) = gamma / (1 + gamma)``. This is Wang's proportional-hazard
    transform; it is not Dabney et al.'s risk-averse "Pow" (``eta < 0``), whose distortion
    ``g(u) = 1 - (1 - u)^(1 + |eta|)`` agrees with ``gamma = 1 / (1 + |eta|)`` in its value
    on U(0, 1) only. String form ``"power:GAMMA"``.

    Parameters
    ----------
    gamma : float in (0, 1]
        The exponent.

    References
    ----------
    W. Dabney, G. Ostrovski, D. Silver and R. Munos, "Implicit quantile networks for
    distributional reinforcement learning", ICML 2018, arXiv:1806.06923 (Sec. 3.1, Pow).
    S. Wang, "Insurance pricing and increased limits ratemaking by proportional hazards
    transforms", Insurance: Mathematics and Economics 17(1), 1995.
    """

    is_coherent = True
    _parameter_constraints = {"gamma": [Interval(Real, 0, 1, closed="right")]}
    _spec_name = "power"

    def __init__(self, gamma: float) -> None:
        self.gamma = float_param(gamma)
        self._validate()

    def _g(self, u: NDArray) -> NDArray:
        return np.power(u, self.gamma)
