"""``check_risk_measure``: one conformance checker run over every risk measure.

Like scikit-learn's ``check_estimator``/``parametrize_with_checks`` and Gymnasium's
``check_env``: a measure passes if it satisfies the axioms it claims (``_axioms``: monotone,
translation, homogeneous, superadditive, concave, averse), law invariance, normalisation,
batching and the envelope contract (coherent measures), and rejects bad input and bad
parameters with clear errors. Random test distributions have ties, zero-weight atoms and a
random scale.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from numbers import Real

import numpy as np
from numpy.typing import NDArray

from riskrl._validation import Interval, check_random_state
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError
from riskrl.risk._base import COHERENT_AXIOMS, RiskMeasure
from riskrl.risk._parse import risk_measure

__all__ = ["check_risk_measure", "RISK_MEASURE_CHECKS"]

_RTOL = 1e-9


_AXIOM_CHECKS = frozenset({"concavity", "monotonicity", "positive homogeneity", "risk aversion",
                           "super-additivity", "translation invariance"})


def _fail(rho: RiskMeasure, check: str, msg: str) -> AssertionError:
    declared = "_axioms" in vars(rho) or any(
        "_axioms" in vars(c) for c in type(rho).__mro__ if c is not RiskMeasure)
    hint = ""
    if check in _AXIOM_CHECKS and not declared:  # (a user's measure, typically)
        hint = (" (a measure claims every coherence axiom unless its class sets _axioms to "
                "those it satisfies)")
    return AssertionError(f"{rho!r} failed {check}: {msg}{hint}")


def _close(a: NDArray, b: NDArray, scale: float) -> bool:
    return bool(np.all(np.abs(np.asarray(a) - np.asarray(b)) <= _RTOL * (1.0 + scale)))


def _atoms(rng: np.random.Generator, batch: tuple[int, ...], n: int, zeros: bool = True
           ) -> tuple[NDArray, NDArray, float]:
    """Random weighted atoms with ties and (optionally) zero-weight atoms."""
    scale = float(10.0 ** rng.uniform(-2, 3))
    v = rng.normal(size=(*batch, n)) * scale
    v = np.round(v / scale, int(rng.integers(0, 3))) * scale  # coarse grid: ties
    v += rng.normal() * scale
    w = rng.dirichlet(np.full(n, 0.7), size=batch)
    if zeros and n > 2:
        drop = rng.random(w.shape) < 0.2
        drop[..., 0] = False
        w = np.where(drop, 0.0, w)
        w /= w.sum(axis=-1, keepdims=True)
    return v, w, scale * 3.0


def _axioms(rho: RiskMeasure) -> frozenset[str]:
    return getattr(rho, "_axioms", COHERENT_AXIOMS if rho.is_coherent else frozenset())


# --- the checks ------------------------------------------------------------------------------
def check_batching(rho: RiskMeasure, rng: np.random.Generator) -> None:
    """Batch = row by row; ``axis`` moves the atoms; None = uniform; 1-D gives a scalar."""
    v, w, s = _atoms(rng, (3, 4), 6)
    out = rho(v, w)
    if np.shape(out) != (3, 4):
        raise _fail(rho, "batching", f"output shape {np.shape(out)} != (3, 4)")
    rows = np.array([[rho(v[i, j], w[i, j]) for j in range(4)] for i in range(3)])
    if not _close(out, rows, s):
        raise _fail(rho, "batching", f"batch {out.ravel()} != row by row {rows.ravel()}")
    moved = rho(np.moveaxis(v, -1, 0), np.moveaxis(w, -1, 0), axis=0)
    if not _close(out, moved, s):
        raise _fail(rho, "batching", "axis=0 on the moved arrays differs from axis=-1")
    scalar = rho(v[0, 0], w[0, 0])
    if not isinstance(scalar, float | np.floating) or np.ndim(scalar) != 0:
        raise _fail(rho, "batching", f"1-D input gave {type(scalar).__name__}, not a scalar")
    uniform = np.full(v.shape, 1.0 / v.shape[-1])
    if not _close(rho(v), rho(v, uniform), s):
        raise _fail(rho, "batching", "weights=None differs from explicit uniform weights")
    if not np.array_equal(rho(v, w), out):
        raise _fail(rho, "batching", "two identical calls gave different bits")


def check_law_invariance(rho: RiskMeasure, rng: np.random.Generator) -> None:
    """Permuting atoms, splitting an atom in two, adding zero-weight atoms: same value."""
    v, w, s = _atoms(rng, (5,), 7)
    ref = rho(v, w)
    perm = rng.permutation(v.shape[-1])
    if not _close(rho(v[:, perm], w[:, perm]), ref, s):
        raise _fail(rho, "law invariance", "permuting the atoms changed the value")
    split_v = np.concatenate([v, v[:, :1]], axis=-1)
    split_w = np.concatenate([w, w[:, :1] / 2], axis=-1)
    split_w[:, 0] /= 2
    if not _close(rho(split_v, split_w), ref, s):
        raise _fail(rho, "law invariance", "splitting an atom in two changed the value")
    extra_v = np.concatenate([v, np.full((5, 2), -1e3 * s), np.full((5, 1), 1e3 * s)], axis=-1)
    extra_w = np.concatenate([w, np.zeros((5, 3))], axis=-1)
    if not _close(rho(extra_v, extra_w), ref, s):
        raise _fail(rho, "law invariance", "zero-weight atoms changed the value")


def check_normalised(rho: RiskMeasure, rng: np.random.Generator) -> None:
    """rho(c) = c for a constant, however its mass is split."""
    c = rng.normal(size=4) * 100
    v = np.repeat(c[:, None], 5, axis=1)
    w = rng.dirichlet(np.ones(5), size=4)
    if not _close(rho(v, w), c, 100) or not _close(rho(v), c, 100):
        raise _fail(rho, "normalisation", f"rho(constant) = {rho(v, w)} != {c}")


def check_axioms(rho: RiskMeasure, rng: np.random.Generator) -> None:
    """The axioms the measure claims, on random joint distributions (X, Y share atoms)."""
    axioms = _axioms(rho)
    x, w, s = _atoms(rng, (20,), 6)
    y = rng.normal(size=x.shape) * s
    rx, ry = rho(x, w), rho(y, w)
    mean = np.einsum("...i,...i->...", x, w)
    if "translation" in axioms:
        c = rng.normal(size=20) * s
        if not _close(rho(x + c[:, None], w), rx + c, 2 * s):
            raise _fail(rho, "translation invariance", "rho(Z + c) != rho(Z) + c")
    if "homogeneous" in axioms:
        for lam in (0.37, 3.0, 1e6 / s):
            if not _close(rho(lam * x, w), lam * rx, lam * s):
                raise _fail(rho, "positive homogeneity", f"rho({lam:g} Z) != {lam:g} rho(Z)")
    if "monotone" in axioms:
        bigger = x + rng.exponential(size=x.shape) * s * (rng.random(x.shape) < 0.5)
        if np.any(rho(bigger, w) < rx - _RTOL * (1 + 3 * s)):
            raise _fail(rho, "monotonicity", "Z <= Z' but rho(Z) > rho(Z')")
        lowest = np.where(w > 0, x, np.inf).min(axis=-1)
        if np.any(rx < lowest - _RTOL * (1 + s)):
            raise _fail(rho, "monotonicity", "rho(Z) < min Z")
    if "superadditive" in axioms:
        if np.any(rho(x + y, w) < rx + ry - _RTOL * (1 + 2 * s)):
            raise _fail(rho, "super-additivity", "rho(X + Y) < rho(X) + rho(Y)")
    if "concave" in axioms:
        lam = rng.random(20)[:, None]
        mix = rho(lam * x + (1 - lam) * y, w)
        if np.any(mix < lam[:, 0] * rx + (1 - lam[:, 0]) * ry - _RTOL * (1 + 2 * s)):
            raise _fail(rho, "concavity", "rho(l X + (1-l) Y) < l rho(X) + (1-l) rho(Y)")
    if "averse" in axioms and np.any(rx > mean + _RTOL * (1 + s)):
        raise _fail(rho, "risk aversion", "rho(Z) > E[Z]")
    big = rho(x / s * 1e6, w)
    if not np.all(np.isfinite(big)):
        raise _fail(rho, "magnitude", "values of magnitude 1e6 gave a non-finite result")


def check_envelope(rho: RiskMeasure, rng: np.random.Generator) -> None:
    """q >= 0, sums to 1, sum(q v) = rho, q = 0 where p = 0, and q lies in the envelope:
    rho(Z') <= E_q[Z'] for every Z' on the same atoms (dual representation)."""
    v, w, s = _atoms(rng, (10,), 6)
    if not rho.is_coherent:
        try:
            rho.envelope(v, w)
        except InvalidParameterTypeError:
            return
        raise _fail(rho, "envelope", "a non-coherent measure returned an envelope")
    for weights in (w, None):
        q = rho.envelope(v, weights)
        p = np.full(v.shape, 1 / v.shape[-1]) if weights is None else weights
        if q.shape != v.shape:
            raise _fail(rho, "envelope", f"shape {q.shape} != {v.shape}")
        if np.any(q < -1e-12) or not np.allclose(q.sum(axis=-1), 1.0, rtol=0, atol=1e-9):
            raise _fail(rho, "envelope", "q is not a probability vector")
        if np.any(q[p == 0] != 0):
            raise _fail(rho, "envelope", "q puts mass on a zero-weight atom")
        if not _close((q * v).sum(axis=-1), rho(v, weights), s):
            raise _fail(rho, "envelope", "sum(q * v) != rho(v)")
        others = rng.normal(size=(7, *v.shape)) * s
        if np.any(rho(others, np.broadcast_to(p, others.shape))
                  > (q * others).sum(axis=-1) + _RTOL * (1 + 3 * s)):
            raise _fail(rho, "envelope", "rho(Z') > E_q[Z']: q is outside the envelope")
    q = rho.envelope(np.moveaxis(v, -1, 0), np.moveaxis(w, -1, 0), axis=0)
    if not np.allclose(np.moveaxis(q, 0, -1), rho.envelope(v, w), rtol=0, atol=1e-9):
        raise _fail(rho, "envelope", "axis=0 differs from axis=-1")


def check_bad_input(rho: RiskMeasure, rng: np.random.Generator) -> None:
    """NaN/inf values, negative, non-normalised or mis-shaped weights raise ValueError
    naming the argument; inputs are not modified."""
    v, w, _ = _atoms(rng, (3,), 5, zeros=False)
    v0, w0 = v.copy(), w.copy()
    rho(v, w)
    if rho.is_coherent:
        rho.envelope(v, w)
    if not (np.array_equal(v, v0) and np.array_equal(w, w0)):
        raise _fail(rho, "bad input", "the input arrays were modified")
    bad_w = w.copy()
    bad_w[0, :2] = [-0.5, bad_w[0, 0] + bad_w[0, 1] + 0.5]
    cases = [
        ("values", np.where(np.arange(5) == 2, np.nan, v), w),
        ("values", np.where(np.arange(5) == 4, np.inf, v), None),
        ("values", np.where(np.arange(5) == 0, -np.inf, v), w),
        ("weights", v, bad_w),
        ("weights", v, w * 1.01),
        ("weights", v, w[:, :4]),
        ("values", np.zeros((3, 0)), None),
    ]
    for name, values, weights in cases:
        try:
            rho(values, weights)
        except InvalidParameterError as exc:
            if repr(name) not in str(exc):
                raise _fail(rho, "bad input", f"the error {exc} does not name {name!r}") from exc
        else:
            raise _fail(rho, "bad input", f"no error for a bad {name!r}")


def check_params(rho: RiskMeasure, rng: np.random.Generator) -> None:
    """Every parameter has a constraint and values outside it raise; repr, equality and the
    string form round-trip."""
    cls = type(rho)
    params = rho.get_params()
    constraints = cls._parameter_constraints
    missing = set(params) - set(constraints)
    if missing:
        raise _fail(rho, "params", f"parameters without a constraint: {sorted(missing)}")
    for name, options in constraints.items():
        for bad in _invalid_values(options):
            try:
                cls(**{**params, name: bad})
            except (InvalidParameterError, InvalidParameterTypeError) as exc:
                if repr(name) not in str(exc):
                    raise _fail(rho, "params", f"{exc} does not name {name!r}") from exc
            else:
                raise _fail(rho, "params", f"{name}={bad!r} was accepted")
    if cls(**params) != rho or hash(cls(**params)) != hash(rho):
        raise _fail(rho, "params", "equal parameters do not give equal measures")
    if not repr(rho).startswith(cls.__name__ + "("):
        raise _fail(rho, "params", f"unreadable repr {rho!r}")
    if rho._spec_name is not None and risk_measure(rho.spec_string()) != rho:
        raise _fail(rho, "params", f"risk_measure({rho.spec_string()!r}) != {rho!r}")


def _invalid_values(options: list) -> list:
    out: list = ["0.5", None, math.nan]
    for c in options:
        if isinstance(c, Interval) and c.type is Real:
            if c.left is not None:
                out.append(c.left - 1.0)
                if c.closed in ("right", "neither"):
                    out.append(float(c.left))
            if c.right is not None:
                out.append(c.right + 1.0)
                if c.closed in ("left", "neither"):
                    out.append(float(c.right))
    return [x for x in out if not any(_ok(c, x) for c in options)]


def _ok(c: object, x: object) -> bool:
    return bool(getattr(c, "is_satisfied_by", lambda _: False)(x))


_CHECKS: dict[str, Callable[[RiskMeasure, np.random.Generator], None]] = {
    "batching": check_batching,
    "law_invariance": check_law_invariance,
    "normalised": check_normalised,
    "axioms": check_axioms,
    "envelope": check_envelope,
    "bad_input": check_bad_input,
    "params": check_params,
}
RISK_MEASURE_CHECKS = tuple(_CHECKS)
"""Names of the checks ``check_risk_measure`` runs, for ``pytest.mark.parametrize``."""


def check_risk_measure(
    rho: RiskMeasure,
    rng: int | np.random.Generator | None = None,
    checks: str | tuple[str, ...] | None = None,
    n_trials: int = 3,
) -> None:
    """Check that ``rho`` honours the risk-measure contract; raise AssertionError otherwise.

    Parameters
    ----------
    rho : RiskMeasure
        The measure to check.
    rng : int, numpy.random.Generator or None, default=None
        Source of the random test distributions.
    checks : str or tuple of str, default=None
        A subset of ``RISK_MEASURE_CHECKS`` (None: all).
    n_trials : int, default=3
        Independent random draws per check.
    """
    rng = check_random_state(rng, "rng")
    names = RISK_MEASURE_CHECKS if checks is None else (
        (checks,) if isinstance(checks, str) else tuple(checks))
    for name in names:
        if name not in _CHECKS:
            from riskrl.errors import unknown_name

            raise unknown_name("risk-measure check", name, _CHECKS)
        for _ in range(n_trials):
            _CHECKS[name](rho, rng)
