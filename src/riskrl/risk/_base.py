"""The risk-measure base class and the input checks every measure shares.

A distribution is a batch of weighted atoms: ``values`` of shape (..., n) and optional
``weights`` of the same shape (non-negative, summing to one along ``axis``; ``None`` means
equally weighted samples). Every measure maps it to an array of shape (...) (SPEC §1).
"""

from __future__ import annotations

import inspect
from numbers import Integral, Real
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riskrl._validation import Interval, _init_parameter_names, get_params, validate_params
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

__all__ = ["RiskMeasure", "WEIGHT_TOL"]

WEIGHT_TOL = 1e-9
"""Weights must sum to one within this tolerance (or, for float32 weights, within
``4 eps32 (1 + log2 n)``, their own rounding); they are then renormalised."""

_NEG_TOL = 1e-12
"""Negative weights of magnitude below this (rounding noise) are read as zero."""

# The axioms a measure satisfies, read by ``check_risk_measure``.
COHERENT_AXIOMS = frozenset(
    {"monotone", "translation", "homogeneous", "superadditive", "concave", "averse"}
)


def _as_float_array(x: ArrayLike, name: str, owner: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(x)
    except (ValueError, OverflowError) as exc:  # ragged nesting, ints beyond float range
        raise InvalidParameterError(
            f"The {name!r} passed to {owner} must be a rectangular array of real numbers. "
            f"Got {type(x).__name__} that numpy cannot convert: {exc}"
        ) from None
    if arr.dtype.kind not in "iuf":
        try:
            if arr.dtype.kind in "bcmMUSV":
                raise TypeError
            arr = arr.astype(np.float64)
        except (TypeError, ValueError, OverflowError):
            raise InvalidParameterTypeError(
                f"The {name!r} passed to {owner} must be an array of real numbers. "
                f"Got an array of dtype {arr.dtype} instead."
            ) from None
    return np.asarray(arr, dtype=np.float64)


def _finite_error(v: NDArray, name: str, owner: str) -> InvalidParameterError:
    n_nan = int(np.isnan(v).sum())
    n_inf = int(np.isinf(v).sum())
    return InvalidParameterError(
        f"The {name!r} passed to {owner} must be finite. Got {n_nan} NaN and {n_inf} "
        f"infinite entries instead; drop or impute them first."
    )


def check_finite(v: NDArray, owner: str, name: str = "values") -> None:
    """Raise a clear error if ``v`` holds a NaN or an infinity."""
    if not np.isfinite(v).all():
        raise _finite_error(v, name, owner)


def mean_atoms(x: NDArray, w: NDArray | None) -> NDArray:
    """The mean over the last axis (weights ``w``, or equal ones if None), also where the sum of
    finite atoms would overflow."""
    if w is not None:
        return np.einsum("...i,...i->...", x, w)
    with np.errstate(over="ignore", invalid="ignore"):  # (inf - inf in the pairwise sum)
        m = x.mean(axis=-1)
        if not np.isfinite(m).all():  # a sum beyond float64's range (finite atoms near 1e308)
            m = np.where(np.isfinite(m), m, (x / x.shape[-1]).sum(axis=-1))
    return m


def check_sorted_finite(vs: NDArray, owner: str) -> None:
    """Finiteness check on values sorted along the last axis (NaN and +inf sort last,
    -inf first), in O(batch) instead of O(batch * n)."""
    if not (np.isfinite(vs[..., 0]).all() and np.isfinite(vs[..., -1]).all()):
        raise _finite_error(vs, "values", owner)


def as_batch(
    values: ArrayLike, weights: ArrayLike | None, axis: int, owner: str
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """Check a batch of weighted atoms and move the atom axis last.

    ``values`` and ``weights`` broadcast against each other (e.g. one vector of next-state
    values against a batch of transition kernels); ``axis`` indexes the broadcast shape.
    Weights are checked (finite, non-negative, summing to one within ``WEIGHT_TOL``) and
    renormalised. Finiteness of ``values`` is left to the caller (``check_finite`` or, after
    a sort, ``check_sorted_finite``).

    Returns
    -------
    values : ndarray of shape (..., n), float64
    weights : ndarray of shape (..., n), float64, or None
    """
    v = _as_float_array(values, "values", owner)
    if isinstance(axis, bool) or not isinstance(axis, int | np.integer):
        raise InvalidParameterTypeError(
            f"The 'axis' parameter of {owner} must be an int. Got {axis!r} instead."
        )
    w = None
    weight_eps = float(np.finfo(np.float64).eps)
    if weights is not None:
        dtype = getattr(weights, "dtype", None)  # (lists of Python floats: float64)
        if dtype is not None and np.dtype(dtype).kind == "f":
            weight_eps = float(np.finfo(dtype).eps)  # float32 weights sum to 1 to float32's
        w = _as_float_array(weights, "weights", owner)
        try:
            v, w = np.broadcast_arrays(v, w)
        except ValueError:
            raise InvalidParameterError(
                f"The 'weights' passed to {owner} must have the shape of 'values' "
                f"{v.shape} (or broadcast to it). Got shape {w.shape} instead."
            ) from None
    if v.ndim == 0:
        raise InvalidParameterError(
            f"The 'values' passed to {owner} must have at least one dimension (the atoms "
            f"along 'axis'). Got a scalar {values!r} instead."
        )
    if not -v.ndim <= int(axis) < v.ndim:
        raise InvalidParameterError(
            f"The 'axis' parameter of {owner} must be in [{-v.ndim}, {v.ndim - 1}] for values "
            f"of shape {v.shape}. Got {axis!r} instead."
        )
    axis = int(axis)
    if v.shape[axis] == 0:
        raise InvalidParameterError(
            f"The 'values' passed to {owner} must hold at least one atom along axis {axis}. "
            f"Got shape {v.shape} instead."
        )
    v = np.moveaxis(v, axis, -1)
    if w is None:
        return v, None
    w = np.moveaxis(w, axis, -1)
    if not np.isfinite(w).all():
        raise _finite_error(w, "weights", owner)
    if (w < 0).any():
        worst = float(w.min())
        if worst < -_NEG_TOL:
            raise InvalidParameterError(
                f"The 'weights' passed to {owner} must be non-negative. Got a weight of "
                f"{worst!r} instead."
            )
        w = np.maximum(w, 0.0)
    total = w.sum(axis=-1)
    # (weights normalised in their own precision sum to 1 within about eps log2(n))
    tol = max(WEIGHT_TOL, 4.0 * weight_eps * (1.0 + np.log2(w.shape[-1])))
    bad = np.abs(total - 1.0) > tol
    if bad.any():
        worst = float(total[bad].flat[0])
        raise InvalidParameterError(
            f"The 'weights' passed to {owner} must sum to 1 along axis {axis} (within "
            f"{tol:g}). Got a sum of {worst!r} instead; divide by the sum to normalise."
        )
    return v, w / total[..., None]


def _checked(x: Any, vshape: tuple, owner: str, method: str) -> NDArray[np.float64]:
    """The result of a measure's ``_value`` / ``_envelope`` on values of shape ``vshape``
    (atoms last) as float64, refused when its shape is wrong or it holds a NaN (a measure of a
    user's own, typically)."""
    out = np.asarray(x, dtype=np.float64)
    want, what = ((vshape[:-1], "one value per row") if method == "_value"
                  else (vshape, "one weight per atom"))
    if out.shape != want:
        raise InvalidParameterError(
            f"{owner}.{method} returned shape {out.shape} for values of shape {vshape} (atoms "
            f"last); it must return shape {want} ({what}).")
    if np.isnan(out).any():
        raise InvalidParameterError(f"{owner}.{method} returned NaN for finite values.")
    return out


def _unwrap(x: NDArray[np.float64]) -> NDArray[np.float64] | np.float64:
    return x[()] if x.ndim == 0 else x


class RiskMeasure:
    """Base class of riskrl's risk measures (reward convention: higher is better).

    A measure is an immutable value object: ``__init__`` stores and validates its parameters
    (against ``_parameter_constraints``), equal parameters make equal measures, and
    ``spec_string()`` gives the string that :func:`riskrl.risk.risk_measure` parses back.

    Writing your own measure (the recipe ``check_risk_measure`` holds it to):

    - ``_parameter_constraints``: for each ``__init__`` parameter, a list of allowed forms
      (:class:`riskrl.risk.Interval`, :class:`riskrl.risk.StrOptions`, a type);
    - ``__init__`` stores its arguments under their own names, then calls ``self._validate()``
      (which checks them and freezes the measure);
    - ``_value(v, w, owner)`` returns the risk of each row: ``v`` float64 of shape (..., n),
      the atoms last, finite; ``w`` the weights of the same shape, or None for equally
      weighted atoms; ``owner`` names the measure in error messages;
    - for a coherent measure, ``_envelope(v, w, owner)``: weights q >= 0 summing to 1 with
      ``(q * v).sum(-1) == _value(v, w, owner)``, the minimiser of its dual representation;
    - ``is_coherent = False`` for a non-coherent one, and ``_axioms`` (a frozenset among
      ``"monotone"``, ``"translation"``, ``"homogeneous"``, ``"superadditive"``,
      ``"concave"``, ``"averse"``; checked when the class is defined) when it satisfies only
      some (without it a measure claims them all); ``_spec_name`` (e.g. ``"mix"``, lower case, not one of
      riskrl's names) registers it for :func:`riskrl.risk.risk_measure` and gives it a
      string form made of its float parameters, ``"mix:0.1:0.5"``, or
      ``"mymodule:mix:0.1:0.5"`` when the class lives in an importable module (a fresh
      process, the CLI or a sweep worker, imports it): learners ``save`` it in that form.
      Without one, ``params.json`` records its ``repr`` and ``load`` takes it back by name.

    >>> import numpy as np
    >>> from numbers import Real
    >>> from riskrl.risk import CVaR, Interval, RiskMeasure, check_risk_measure
    >>> class MixedCVaR(RiskMeasure):
    ...     # lam CVaR_a1 + (1 - lam) CVaR_a2: coherent (a convex combination of coherent
    ...     # measures); its envelope is the same combination of theirs
    ...     _parameter_constraints = {"a1": [Interval(Real, 0, 1, closed="right")],
    ...                               "a2": [Interval(Real, 0, 1, closed="right")],
    ...                               "lam": [Interval(Real, 0, 1, closed="both")]}
    ...     def __init__(self, a1=0.1, a2=0.5, lam=0.5):
    ...         self.a1, self.a2, self.lam = a1, a2, lam
    ...         self._validate()
    ...     def _value(self, v, w, owner):
    ...         return self.lam * CVaR(self.a1)(v, w) + (1 - self.lam) * CVaR(self.a2)(v, w)
    ...     def _envelope(self, v, w, owner):
    ...         return (self.lam * CVaR(self.a1).envelope(v, w)
    ...                 + (1 - self.lam) * CVaR(self.a2).envelope(v, w))
    >>> check_risk_measure(MixedCVaR(), np.random.default_rng(0))
    >>> float(MixedCVaR(0.5, 1.0, 0.5)(np.array([1.0, 2.0, 3.0, 4.0])))  # (1.5 + 2.5) / 2
    2.0

    Attributes
    ----------
    is_coherent : bool
        Monotone, super-additive, positively homogeneous and translation invariant; only
        coherent measures have an ``envelope``.
    """

    is_coherent: ClassVar[bool] = True
    _parameter_constraints: ClassVar[dict[str, list]] = {}
    _spec_name: ClassVar[str | None] = None
    _axioms: ClassVar[frozenset[str]] = COHERENT_AXIOMS

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """A class that sets its own ``_spec_name`` is registered under it, so that
        :func:`riskrl.risk.risk_measure` parses its string form (see
        :func:`registered_measures`)."""
        super().__init_subclass__(**kwargs)
        axioms = cls.__dict__.get("_axioms")
        if axioms is not None:
            if not isinstance(axioms, set | frozenset | tuple | list):
                raise InvalidParameterTypeError(
                    f"{cls.__name__}._axioms must be a frozenset of axiom names, e.g. "
                    f"frozenset({{'monotone', 'translation'}}). Got {axioms!r}.")
            unknown = sorted(set(axioms) - COHERENT_AXIOMS)
            if unknown:
                raise InvalidParameterError(
                    f"{cls.__name__}._axioms holds {unknown!r}, which check_risk_measure "
                    f"does not know (a misspelt axiom would go unchecked); the axioms are "
                    f"{', '.join(sorted(COHERENT_AXIOMS))}.")
        name = cls.__dict__.get("_spec_name")
        if name is not None:
            _register(cls, name)

    def _validate(self) -> None:
        validate_params(self)
        object.__setattr__(self, "_frozen", True)  # parameters are fixed from here on

    def _owner(self) -> str:
        """``repr(self)`` for error messages, cached: it is needed on every call (hot path)."""
        owner = self.__dict__.get("_owner_repr")
        if owner is None:
            owner = repr(self)
            object.__setattr__(self, "_owner_repr", owner)
        return owner

    def __setattr__(self, name: str, value: Any) -> None:
        if self.__dict__.get("_frozen") and name in _init_parameter_names(type(self)):
            # a value object (equal parameters, equal hash): a changed alpha would also skip
            # the validation of __init__
            raise AttributeError(
                f"{type(self).__name__} is immutable: its {name!r} cannot be set after "
                f"construction. Build a new measure instead, e.g. "
                f"{type(self).__name__}({name}={value!r}).")
        self.__dict__.pop("_owner_repr", None)
        object.__setattr__(self, name, value)

    # --- public API --------------------------------------------------------------------------
    def __call__(
        self, values: ArrayLike, weights: ArrayLike | None = None, axis: int = -1
    ) -> NDArray[np.float64] | np.float64:
        """The risk of each distribution of the batch.

        Parameters
        ----------
        values : array-like of shape (..., n, ...)
            Atoms of each distribution along ``axis``.
        weights : array-like of the shape of ``values`` (or broadcasting to it), default=None
            Probabilities of the atoms: non-negative, summing to one along ``axis``. None
            means equally weighted samples (the plug-in estimate).
        axis : int, default=-1
            The atom axis.

        Returns
        -------
        ndarray of the batch shape (``values`` without ``axis``), or a float64 scalar.
        """
        owner = self._owner()
        v, w = as_batch(values, weights, axis, owner)
        if type(self).__module__ not in _OWN:  # riskrl's own measures check as they sort
            check_finite(v, owner)  # (the recipe promises a measure finite values)
        return _unwrap(_checked(self._value(v, w, owner), v.shape, owner, "_value"))

    def envelope(
        self, values: ArrayLike, weights: ArrayLike | None = None, axis: int = -1
    ) -> NDArray[np.float64]:
        """The worst-case reweighting ``q = xi * p`` of the dual representation.

        ``rho(Z) = min_{xi in U} E_p[xi Z]``; the returned ``q`` attains the minimum:
        ``q >= 0``, ``q.sum(axis) == 1`` and ``(q * values).sum(axis) == rho(values)``, and
        ``q`` is zero wherever the weight is zero.

        Parameters
        ----------
        values, weights, axis
            As in ``__call__``.

        Returns
        -------
        ndarray of the (broadcast) shape of ``values``.
        """
        owner = self._owner()
        if not self.is_coherent:
            raise InvalidParameterTypeError(
                f"{owner} is not coherent, so it has no risk envelope (dual representation). "
                f"Use a coherent measure such as CVaR(alpha) or EVaR(alpha)."
            )
        v, w = as_batch(values, weights, axis, owner)
        if type(self).__module__ not in _OWN:
            check_finite(v, owner)
        q = _checked(self._envelope(v, w, owner), v.shape, owner, "_envelope")
        return np.moveaxis(q, -1, axis)

    def spec_string(self) -> str:
        """The string form parsed back by :func:`riskrl.risk.risk_measure`, e.g. ``"cvar:0.1"``.

        Trailing parameters equal to their default are left out.
        """
        if self._spec_name is None:
            raise InvalidParameterTypeError(
                f"{self!r} has no string form; build it in Python instead."
            )
        sig = inspect.signature(type(self).__init__).parameters
        try:
            args = [float(getattr(self, name)) for name in _init_parameter_names(type(self))]
        except (TypeError, ValueError):
            raise InvalidParameterTypeError(
                f"{self!r} has a string form only for float parameters; build it in Python "
                "instead.") from None
        defaults = [sig[name].default for name in _init_parameter_names(type(self))]
        while args and defaults[len(args) - 1] is not inspect.Parameter.empty and float(
            defaults[len(args) - 1]
        ) == args[-1]:
            args.pop()
        head = [self._spec_name]
        module = type(self).__module__
        if not (module == "riskrl" or module.startswith("riskrl.") or module in _SCRIPT):
            head.insert(0, module)  # 'module:name:...', importable in a fresh process
        from riskrl.risk._parse import integer_parameter, risk_measure

        names = _init_parameter_names(type(self))
        text = ":".join([*head, *(repr(int(a)) if integer_parameter(type(self), n)
                                  and a.is_integer() else repr(a)
                                  for n, a in zip(names, args))])

        try:  # only a form that rebuilds this very measure (not a subclass's parent, not an
            back = risk_measure(text)  # int parameter turned float) is a string form
        except ValueError:
            back = None
        if back is not None and not all(  # an int of a parameter not constrained to ints
                isinstance(getattr(back, n), Integral) or not isinstance(getattr(self, n), Integral)
                or isinstance(getattr(self, n), bool) or _allows_real(type(self), n)
                for n in _init_parameter_names(type(self))):
            back = None
        if back is None or type(back) is not type(self) or back != self:
            raise InvalidParameterTypeError(
                f"{self!r} has no string form ({text!r} does not build it back: a subclass "
                "needs its own _spec_name, and string forms hold float parameters, so give "
                "floats, e.g. 1.0 for 1, or constrain an int parameter with "
                "Interval(Integral, ...)); build it in Python instead.")
        return text

    def get_params(self) -> dict[str, Any]:
        """The constructor parameters, read from the signature."""
        return get_params(self)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self.get_params() == other.get_params()  # type: ignore[attr-defined]

    def __hash__(self) -> int:
        return hash((type(self).__name__, *self.get_params().items()))

    # --- to implement -----------------------------------------------------------------------
    def _value(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        raise NotImplementedError(
            f"{type(self).__name__} defines no _value(v, w, owner), the risk of each row of "
            "v (see the recipe in RiskMeasure's docstring).")

    def _envelope(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        raise NotImplementedError(
            f"{type(self).__name__} is coherent (the default) but defines no "
            "_envelope(v, w, owner), the minimiser of its dual representation: implement it, "
            "or set is_coherent = False (and _axioms) if the measure is not coherent.")


def sort_atoms(
    v: NDArray, w: NDArray, owner: str
) -> tuple[NDArray[np.intp], NDArray, NDArray]:
    """One argsort along the last axis: ``(order, sorted values, sorted weights)``.

    NumPy's default (SIMD) argsort is deterministic but not stable; tied atoms may come in
    any fixed order, which changes no value and only how an envelope splits mass among ties.
    """
    order = np.argsort(v, axis=-1)
    vs = np.take_along_axis(v, order, axis=-1)
    check_sorted_finite(vs, owner)
    ws = np.take_along_axis(w, order, axis=-1)
    return order, vs, ws


def unsort(q_sorted: NDArray, order: NDArray[np.intp]) -> NDArray:
    """Scatter values computed on sorted atoms back to the original atom order."""
    q = np.empty_like(q_sorted)
    np.put_along_axis(q, order, q_sorted, axis=-1)
    return q


def float_param(x: Any) -> Any:
    """Store a real parameter as a Python float (so repr/equality do not depend on the
    caller's numeric type); leave anything else for validation to reject."""
    if isinstance(x, bool):
        return x
    if isinstance(x, int | float | np.integer | np.floating):
        try:
            return float(x)
        except OverflowError:  # an int beyond the range of a float: validation rejects it
            return x
    return x


_REGISTRY: dict[str, type[RiskMeasure]] = {}
"""Measures of other packages and users, by ``_spec_name`` (lower case): see ``_register``."""



def _allows_real(cls: type, name: str) -> bool:
    """Whether ``cls``'s constraint on ``name`` takes real numbers (an int given for it may
    come back a float)."""
    rules = getattr(cls, "_parameter_constraints", {}).get(name, [])
    return any(isinstance(r, Interval) and r.type is Real for r in rules)


_OWN = frozenset({"riskrl.risk._tail", "riskrl.risk._evar", "riskrl.risk._distortion",
                  "riskrl.risk._moments"})
"""The modules of riskrl's own measures, which check their values' finiteness themselves."""

_SCRIPT = ("__main__", "__mp_main__")
"""Module names of a script run as such (a spawned worker sees ``__mp_main__``): not
importable by name, so their measures' string forms are the bare ``name:...``."""


def _register(cls: type[RiskMeasure], name: Any) -> None:
    """Record a subclass under its ``_spec_name`` (riskrl's own measures are in the parser's
    table). A redefinition (a re-run notebook cell, or the same module imported under two
    names) replaces the earlier class, with a warning when it is another class."""
    if cls.__module__.startswith("riskrl."):
        return
    if not isinstance(name, str):
        raise InvalidParameterTypeError(
            f"{cls.__name__}._spec_name must be a str (the name of its string form "
            f"'name:param:...'). Got {name!r}.")
    if not name or any(c in name for c in ": \t\n") or name.strip().lower() != name:
        raise InvalidParameterError(
            f"{cls.__name__}._spec_name must be a non-empty lower-case string without ':' or "
            f"spaces (the name of its string form 'name:param:...'). Got {name!r}.")
    from riskrl.risk._parse import builtin_names

    if name in builtin_names():
        raise InvalidParameterError(
            f"{cls.__name__}._spec_name {name!r} is the name of one of riskrl's own measures; "
            "choose another.")
    old = _REGISTRY.get(name)
    if old is not None and (old.__module__, old.__qualname__) != (cls.__module__,
                                                                   cls.__qualname__):
        import warnings

        warnings.warn(
            f"The risk measure name {name!r} of {old.__module__}.{old.__qualname__} now "
            f"builds {cls.__module__}.{cls.__qualname__} (the last class defined with that "
            "_spec_name; give them different names if both are meant).", UserWarning,
            stacklevel=3)
    _REGISTRY[name] = cls


def registered_measures() -> dict[str, type[RiskMeasure]]:
    """The measures of other packages and users that ``risk_measure`` parses, by name.

    A subclass of :class:`RiskMeasure` that sets its own ``_spec_name`` is registered when
    its class is defined; ``risk_measure("name:p1:p2")`` then builds it from its float
    parameters in ``__init__`` order, and ``risk_measure("module:name:p1")`` first imports
    ``module`` (for a fresh process: the CLI, sweep workers, ``load``), as Gymnasium does
    with ``module:EnvName-v0`` ids. ``spec_string()`` writes that form for classes defined
    in an importable module (the bare form for ``__main__``).
    """
    return dict(_REGISTRY)
