"""Risk measures on batches of weighted atoms (SPEC §1-2).

Reward convention (higher is better); ``alpha`` in (0, 1] is the lower-tail fraction.
Every measure is called as ``rho(values, weights=None, axis=-1)``; coherent measures also
give ``rho.envelope(values, weights=None, axis=-1)``, the worst-case reweighting of the dual
representation. ``risk_measure("cvar:0.1")`` parses the string form that
``rho.spec_string()`` writes.

Example
-------
>>> import numpy as np
>>> from riskrl.risk import CVaR, EVaR, risk_measure
>>> v = np.array([[3.0, 1.0, 2.0, 1.0]])
>>> w = np.array([[0.1, 0.2, 0.3, 0.4]])
>>> round(float(CVaR(0.7)(v, w)[0]), 12)  # (0.6 * 1 + 0.1 * 2) / 0.7
1.142857142857
>>> CVaR(0.7).envelope(v, w).round(4)
array([[0.    , 0.2857, 0.1429, 0.5714]])
>>> risk_measure("evar:0.05") == EVaR(0.05)
True

Measures: Expectation, CVaR, EVaR, WorstCase, Distortion(g), WangTransform,
PowerDistortion, MeanSemideviation (coherent); VaR, EntropicRisk, MeanVariance (not).
``check_risk_measure(rho, rng)`` checks any measure against the contract; the docstring
of :class:`RiskMeasure` shows how to write one (``Interval`` and ``StrOptions`` state the
allowed parameter values); one that sets its own ``_spec_name`` also gets a string form
(``registered_measures``), for configs, the CLI and saved agents.
"""

from __future__ import annotations

from riskrl._validation import Interval, StrOptions
from riskrl.risk._base import RiskMeasure, registered_measures
from riskrl.risk._checks import RISK_MEASURE_CHECKS, check_risk_measure
from riskrl.risk._distortion import Distortion, PowerDistortion, WangTransform
from riskrl.risk._evar import EVaR
from riskrl.risk._moments import EntropicRisk, MeanSemideviation, MeanVariance
from riskrl.risk._parse import RISK_FORMS, risk_measure
from riskrl.risk._tail import CVaR, Expectation, VaR, WorstCase

__all__ = [
    "RiskMeasure",
    "Interval",
    "StrOptions",
    "Expectation",
    "CVaR",
    "VaR",
    "WorstCase",
    "EVaR",
    "Distortion",
    "WangTransform",
    "PowerDistortion",
    "MeanSemideviation",
    "EntropicRisk",
    "MeanVariance",
    "risk_measure",
    "registered_measures",
    "RISK_FORMS",
    "check_risk_measure",
    "RISK_MEASURE_CHECKS",
]
