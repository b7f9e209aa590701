"""A simulated preference teacher: Bradley-Terry (or probit / linear) comparisons of trajectories.

Given two trajectories with rewards r_i = <w*, phi(xi_i)>, the teacher answers o = 1 (the first
is preferred) with probability

    P(o = 1) = (1 - m) sigma((r_1 - r_2) / T) + m (1 - sigma((r_1 - r_2) / T)),

sigma the link (logistic by default: the Bradley-Terry model), T the temperature and m the
probability of a mistake (the drawn answer is flipped). The draws come from the teacher's own
``numpy.random.Generator``: the same seed gives the same answers.

References
----------
Zhao, Aguilar Escamilla, Lu, Wang. RA-PbRL. NeurIPS 2024, arXiv:2410.23569, Section 3.1: o ~
Bernoulli(sigma(r(xi_1) - r(xi_2))).
Bradley, Terry. Rank analysis of incomplete block designs. Biometrika 39, 1952.
Pacchiano, Saha, Lee. Dueling RL: Reinforcement Learning with Trajectory Preferences.
AISTATS 2023, arXiv:2111.04850 (generalised linear preference model).
"""

from __future__ import annotations

from collections.abc import Callable
from numbers import Real
from typing import Any

import numpy as np
from scipy.special import expit, ndtr

from riskrl._validation import Interval, StrOptions, check_random_state, validate_parameter
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

__all__ = ["BradleyTerryTeacher", "LINKS", "link_function"]


def _linear(x: np.ndarray) -> np.ndarray:
    return np.clip(0.5 * (1.0 + x), 0.0, 1.0)


#: Link functions sigma: R -> [0, 1] with sigma(-x) = 1 - sigma(x).
LINKS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "logistic": expit,
    "probit": ndtr,
    "linear": _linear,
}


def link_function(name: str) -> Callable[[np.ndarray], np.ndarray]:
    """The link sigma called ``name`` (one of :data:`LINKS`)."""
    validate_parameter("link", name, [StrOptions(LINKS)], "link_function")
    return LINKS[name]


class BradleyTerryTeacher:
    """Noisy preferences between trajectories from a linear trajectory reward.

    Parameters
    ----------
    w_star : array-like of shape (dim,)
        True reward weights: r(xi) = <w_star, embedding(xi)>.
    embedding : trajectory embedding
        An object with ``dim`` and ``__call__(trajectory) -> (dim,)`` (e.g.
        :func:`riskrl.preferences.visit_count_embedding`).
    temperature : float > 0, default=1.0
        T in sigma((r1 - r2) / T); small T is a nearly noiseless teacher.
    mistake_prob : float in [0, 1], default=0.0
        Probability that the drawn answer is flipped.
    link : {"logistic", "probit", "linear"}, default="logistic"
        sigma: logistic (Bradley-Terry), standard normal CDF, or clip((1 + x) / 2, 0, 1).
    rng : numpy.random.Generator, int seed or None, default=None

    Attributes
    ----------
    w_star : ndarray of shape (dim,)
    rng_ : numpy.random.Generator
    n_queries_ : int
        Number of answers drawn so far.

    References
    ----------
    RA-PbRL (arXiv:2410.23569), Section 3.1, the preference model o ~ Bernoulli(sigma(r(xi_1)
    - r(xi_2))).
    """

    _parameter_constraints = {
        "temperature": [Interval(Real, 0, None, closed="neither")],
        "mistake_prob": [Interval(Real, 0, 1, closed="both")],
        "link": [StrOptions(LINKS)],
    }

    def __init__(self, w_star: Any, embedding: Any, temperature: float = 1.0,
                 mistake_prob: float = 0.0, link: str = "logistic", rng: Any = None):
        owner = type(self).__name__
        for name in ("temperature", "mistake_prob", "link"):
            validate_parameter(name, locals()[name], self._parameter_constraints[name], owner)
        if not callable(embedding) or not hasattr(embedding, "dim"):
            raise InvalidParameterTypeError(
                f"The 'embedding' parameter of {owner} must be a trajectory embedding with a "
                f"'dim' and __call__(trajectory). Got {type(embedding).__name__} instead.")
        try:
            arr = np.asarray(w_star)
            if arr.dtype.kind not in "iuf":  # (strings such as "1" are not weights)
                raise TypeError
            # a copy: later changes to the caller's array (or the model's R) do not leak in
            w = np.array(arr, dtype=np.float64, copy=True)
        except (TypeError, ValueError):
            raise InvalidParameterTypeError(
                f"The 'w_star' parameter of {owner} must be an array of floats. Got "
                f"{type(w_star).__name__} instead.") from None
        if w.ndim != 1 or not np.all(np.isfinite(w)):
            raise InvalidParameterError(
                f"The 'w_star' parameter of {owner} must be a finite 1-D array. Got "
                + (f"shape {w.shape!r}." if w.ndim != 1 else
                   f"{int((~np.isfinite(w)).sum())} non-finite entries (e.g. "
                   f"{float(w[~np.isfinite(w)][0])!r})."))
        if w.shape[0] != int(embedding.dim):
            raise InvalidParameterError(
                f"The 'w_star' parameter of {owner} must have the embedding's dimension "
                f"{int(embedding.dim)} (len(w_star) == embedding.dim). Got length {w.shape[0]}.")
        w.flags.writeable = False
        self.w_star = w
        self.embedding = embedding
        self.temperature = float(temperature)
        self.mistake_prob = float(mistake_prob)
        self.link = link
        self.rng = rng
        self.rng_ = check_random_state(rng, "rng")
        self.n_queries_ = 0
        self._sigma = LINKS[link]

    def __repr__(self) -> str:
        return (f"BradleyTerryTeacher(dim={self.w_star.shape[0]}, temperature="
                f"{self.temperature!r}, mistake_prob={self.mistake_prob!r}, link={self.link!r})")

    # --- rewards and probabilities ----------------------------------------------------------
    def reward(self, trajectory: Any) -> float:
        """r(xi) = <w_star, phi(xi)>."""
        return float(np.dot(self.w_star, self.embedding(trajectory)))

    def _check_features(self, phi: Any, name: str) -> np.ndarray:
        arr = np.asarray(phi, dtype=np.float64)
        if arr.ndim == 0 or arr.shape[-1] != self.w_star.shape[0]:
            raise InvalidParameterError(
                f"The {name!r} argument of {type(self).__name__} must have a last axis of the "
                f"embedding's dimension {self.w_star.shape[0]}. Got shape {arr.shape!r}.")
        if not np.all(np.isfinite(arr)):
            raise InvalidParameterError(
                f"The {name!r} argument of {type(self).__name__} must be finite (no NaN or "
                "inf): a NaN reward difference would be answered 0 silently.")
        return arr

    def probability_features(self, phi1: Any, phi2: Any) -> np.ndarray:
        """P(o = 1) for embeddings phi1, phi2 of shape (..., dim) (mistakes included)."""
        p1 = self._check_features(phi1, "phi1")
        p2 = self._check_features(phi2, "phi2")
        try:
            np.broadcast_shapes(p1.shape, p2.shape)
        except ValueError:
            raise InvalidParameterError(
                f"The 'phi1' {p1.shape} and 'phi2' {p2.shape} of "
                f"{type(self).__name__}.probability_features must broadcast together (one "
                "comparison per row).") from None
        diff = (p1 - p2) @ self.w_star / self.temperature
        p = np.asarray(self._sigma(diff), dtype=np.float64)
        m = self.mistake_prob
        return (1.0 - m) * p + m * (1.0 - p)

    def preference_probability(self, traj1: Any, traj2: Any) -> float:
        """P(traj1 preferred to traj2)."""
        return float(self.probability_features(self.embedding(traj1), self.embedding(traj2)))

    # --- answers ----------------------------------------------------------------------------
    def prefer_features(self, phi1: Any, phi2: Any) -> np.ndarray:
        """Vectorised answers: int array of shape (...) with 1 where phi1's trajectory wins.

        Parameters
        ----------
        phi1, phi2 : array-like of shape (..., dim)
            Embeddings of the two trajectories of each comparison (broadcast together).

        Returns
        -------
        ndarray of int64, shape (...)
        """
        p = self.probability_features(phi1, phi2)
        u = self.rng_.random(p.shape)
        self.n_queries_ += int(p.size)
        return (u < p).astype(np.int64)

    def prefer(self, traj1: Any, traj2: Any) -> int:
        """One answer: 1 if ``traj1`` is preferred, 0 otherwise."""
        return int(self.prefer_features(self.embedding(traj1), self.embedding(traj2)))
