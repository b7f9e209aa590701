"""``risk_measure``: the string form of risk measures used by configs, the CLI and saved agents."""

from __future__ import annotations

import importlib
import inspect
import re

from riskrl._validation import Interval, _init_parameter_names
from riskrl.errors import (
    InvalidParameterError,
    InvalidParameterTypeError,
    UnknownNameError,
    did_you_mean,
)
from riskrl.risk._base import RiskMeasure, registered_measures

__all__ = ["risk_measure", "RISK_FORMS", "RISK_FORM_DESCRIPTIONS"]


def _table() -> dict[str, tuple[type[RiskMeasure], tuple[str, ...], int]]:
    """name -> (class, parameter names in order, number of required parameters)."""
    from riskrl.risk import _distortion, _evar, _moments, _tail

    return {
        "mean": (_tail.Expectation, (), 0),
        "cvar": (_tail.CVaR, ("alpha",), 1),
        "var": (_tail.VaR, ("alpha",), 1),
        "worst": (_tail.WorstCase, (), 0),
        "evar": (_evar.EVaR, ("alpha",), 1),
        "wang": (_distortion.WangTransform, ("lam",), 1),
        "power": (_distortion.PowerDistortion, ("gamma",), 1),
        "semidev": (_moments.MeanSemideviation, ("kappa", "order"), 1),
        "entropic": (_moments.EntropicRisk, ("theta",), 1),
        "meanvar": (_moments.MeanVariance, ("lam",), 1),
    }


_ALIASES = {
    "expectation": "mean",
    "neutral": "mean",
    "min": "worst",
    "worstcase": "worst",
    "worst-case": "worst",
    "es": "cvar",
    "semideviation": "semidev",
    "mean-semideviation": "semidev",
    "mean-variance": "meanvar",
}


def builtin_names() -> frozenset[str]:
    """The names and aliases of riskrl's own measures (other measures may not take them)."""
    return frozenset(_table()) | frozenset(_ALIASES)


RISK_FORMS = (
    "mean", "cvar:ALPHA", "var:ALPHA", "worst", "evar:ALPHA", "wang:LAM", "power:GAMMA",
    "semidev:KAPPA[:ORDER]", "entropic:THETA", "meanvar:LAM",
)
"""The string forms ``risk_measure`` accepts (names are case-insensitive)."""

RISK_FORM_DESCRIPTIONS = {
    "mean": "Expectation: the risk-neutral mean (coherent)",
    "cvar:ALPHA": "CVaR: mean of the lower ALPHA tail, ALPHA in (0, 1]; 1 = mean (coherent)",
    "var:ALPHA": "VaR: the lower ALPHA-quantile, ALPHA in (0, 1] (not coherent)",
    "worst": "WorstCase: the smallest atom of positive weight (coherent)",
    "evar:ALPHA": "EVaR: entropic value at risk, ALPHA in (0, 1]; below CVaR (coherent)",
    "wang:LAM": "WangTransform: Phi(Phi^-1(u) + LAM) distortion, LAM >= 0 (coherent)",
    "power:GAMMA": "PowerDistortion: u^GAMMA distortion, GAMMA in (0, 1] (coherent)",
    "semidev:KAPPA[:ORDER]": "MeanSemideviation: mean - KAPPA * lower semideviation of "
                             "ORDER (default 1), KAPPA in [0, 1] (coherent)",
    "entropic:THETA": "EntropicRisk: -log E[exp(-THETA Z)] / THETA, THETA > 0 (not coherent)",
    "meanvar:LAM": "MeanVariance: mean - LAM * variance, LAM >= 0 (not coherent)",
}
"""One line per string form: the measure, its parameter's range, whether it is coherent."""


def risk_measure(spec: str | RiskMeasure) -> RiskMeasure:
    """Build a risk measure from its string form, e.g. ``"cvar:0.1"``.

    Parameters
    ----------
    spec : str or RiskMeasure
        ``"mean"``, ``"cvar:ALPHA"``, ``"var:ALPHA"``, ``"worst"``, ``"evar:ALPHA"``,
        ``"wang:LAM"``, ``"power:GAMMA"``, ``"semidev:KAPPA[:ORDER]"``, ``"entropic:THETA"``,
        ``"meanvar:LAM"`` (case-insensitive; aliases ``expectation``, ``min``, ``es``). A
        RiskMeasure is returned as is. ``risk_measure(rho.spec_string()) == rho``.
        Measures of your own: ``"name:P1:P2"`` once their class (a RiskMeasure that sets its
        own ``_spec_name``) is defined, or ``"module:name:P1"``, which imports ``module``
        first (see :func:`riskrl.risk.registered_measures`).

    Returns
    -------
    RiskMeasure
    """
    if isinstance(spec, RiskMeasure):
        return spec
    if not isinstance(spec, str):
        raise InvalidParameterTypeError(
            f"A risk measure must be given as a string such as 'cvar:0.1' or a RiskMeasure. "
            f"Got {spec!r} of type {type(spec).__name__} instead."
        )
    name, *args = [part.strip() for part in spec.strip().split(":")]
    key = _ALIASES.get(name.lower(), name.lower())
    if key in _table():
        cls, params, required = _table()[key]
        form = next(f for f in RISK_FORMS if f.split(":")[0] == key)
    else:
        cls, key, args = _registered(spec, name, args)
        params = _init_parameter_names(cls)
        sig = inspect.signature(cls.__init__).parameters
        required = sum(sig[p].default is inspect.Parameter.empty for p in params)
        form = ":".join([key, *(p.upper() for p in params)])
    if not required <= len(args) <= len(params):
        count = (f"{required} to {len(params)} parameters" if required < len(params) else
                 f"{required} parameter{'s' if required != 1 else ''}")
        raise InvalidParameterError(
            f"The risk measure {spec!r} must have the form {form!r} ({count}). Got "
            f"{len(args)} instead."
        )
    values = []
    for pname, text in zip(params, args):
        try:
            if "_" in text:  # (float() reads '0_1' as 1.0: a typo would give another measure)
                raise ValueError(text)
            value = float(text)
        except ValueError:
            raise InvalidParameterError(
                f"The {pname!r} of the risk measure {spec!r} must be a number (form {form!r}). "
                f"Got {text!r} instead."
            ) from None
        if integer_parameter(cls, pname) and value.is_integer():
            value = int(value)  # a parameter constrained to ints comes back an int
        values.append(value)
    return cls(*values)


def integer_parameter(cls: type, name: str) -> bool:
    """Whether ``cls``'s constraint on ``name`` allows ints and no other numbers."""
    from numbers import Integral

    rules = getattr(cls, "_parameter_constraints", {}).get(name, [])
    types = [getattr(r, "type", None) for r in rules if isinstance(r, Interval)]
    return bool(types) and all(t is not None and issubclass(t, Integral) for t in types)


_GLUED = re.compile(r"([A-Za-z-]+?)[_=\s/,;]+([-+]?[\d.]+(?:e[-+]?\d+)?)", re.IGNORECASE)


def _unknown(spec: str, name: str, extra: str = "", own_only: bool = False
             ) -> UnknownNameError:
    own = sorted(registered_measures())
    hint = did_you_mean(name.lower(), own if own_only else [*_table(), *_ALIASES, *own])
    glued = _GLUED.fullmatch(name.strip())
    head = _ALIASES.get(glued.group(1).lower(), glued.group(1).lower()) if glued else ""
    if glued and not own_only and (len(_table()[head][1]) if head in _table()
                                   else head in own):
        # 'cvar_0.1', 'cvar=0.1': the parameter follows a ':'
        hint = f" Did you mean '{head}:{glued.group(2)}'?"
    more = f" Also registered: {', '.join(own)}." if own else ""
    return UnknownNameError(
        f"Unknown risk measure {spec!r}.{extra}{hint} Valid forms are: {', '.join(RISK_FORMS)} "
        f"(e.g. 'cvar:0.1').{more} Your own measure (a RiskMeasure with its own _spec_name) "
        "parses once its class is defined, or as 'module:name:...' (module imported first).")


def _registered(spec: str, name: str, args: list[str]) -> tuple[type[RiskMeasure], str, list]:
    """The class of a registered measure: ``name`` itself, or ``module:name`` (imported)."""
    own = registered_measures()
    if name.lower() in own:
        return own[name.lower()], name.lower(), args
    # 'module:name:...' only where a measure's name follows ('cvr:0.1' is a misspelt
    # measure, not a module to import)
    if (not args or not name or not all(p.isidentifier() for p in name.split("."))
            or not args[0].isidentifier()):
        raise _unknown(spec, name)
    try:
        importlib.import_module(name)
    except ModuleNotFoundError as exc:
        parts = name.split(".")
        if exc.name in {".".join(parts[:i]) for i in range(1, len(parts) + 1)}:
            raise _unknown(spec, name, f" No module {exc.name!r} to import for its measure "
                                       f"{args[0]!r} (is it on PYTHONPATH?).",
                           own_only=True) from None
        raise
    own = registered_measures()
    sub = args[0].lower()
    if sub not in own:
        raise _unknown(spec, args[0], f" Module {name!r} was imported but registers no "
                                      f"measure {args[0]!r}.", own_only=True)
    return own[sub], sub, args[1:]
