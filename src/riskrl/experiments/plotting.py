"""Figures of riskrl experiments: return histograms, regret and learning curves (PNG).

Every function draws with matplotlib's non-interactive ``Agg`` backend (no display needed),
labels both axes, adds a legend per label (algorithm / alpha), and writes the PNG atomically
(rendered in memory, then renamed over the target), so a killed run never leaves half a
picture. Bands are 95% Student-t intervals of the mean over seeds (rows of the curve arrays).

References
----------
Lam et al., ICLR 2023, Fig. 2-3 (return histograms per alpha with mean lines).
Zhao et al., NeurIPS 2024, Figs. 1-2 (cumulative regret, mean and band over seeds).
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping
from numbers import Integral
from pathlib import Path
from typing import Any

import numpy as np

from riskrl._io import atomic_write_bytes
from riskrl._validation import Interval, validate_parameter
from riskrl.errors import InvalidParameterError
from riskrl.experiments.evaluation import t_interval

__all__ = ["plot_return_histograms", "plot_regret_curves", "plot_learning_curves"]


def _figure(figsize: tuple[float, float] = (7.0, 4.5)) -> tuple[Any, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=110)  # no pyplot: no global figure state, no display
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(1, 1, 1)


def _save(fig: Any, path: str | os.PathLike) -> Path:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(path, buf.getvalue())


def _check_labels(data: Mapping[str, Any], name: str) -> None:
    if not isinstance(data, Mapping) or len(data) == 0:
        raise InvalidParameterError(
            f"The {name!r} parameter must be a non-empty dict label -> array. Got {data!r}."
        )


def plot_return_histograms(
    returns_by_label: Mapping[str, Any],
    path: str | os.PathLike,
    title: str = "Return distribution",
    xlabel: str = "return",
    mean_lines: bool = True,
    bins: int = 40,
) -> Path:
    """Overlaid histograms of returns, one per label, on shared bins, with mean lines.

    Parameters
    ----------
    returns_by_label : dict of str to array-like of shape (n,)
        E.g. ``{"CVaR 0.1": returns_a, "CVaR 0.9": returns_b}``.
    path : path-like
        PNG file to write.
    title, xlabel : str
        Figure title and x-axis label; the y axis is "density".
    mean_lines : bool, default=True
        Draw a dashed vertical line at each label's mean (as the RA-UCB paper's Fig. 3).
    bins : int >= 1, default=40
        Number of shared bins over the pooled range.

    Returns
    -------
    path : pathlib.Path
    """
    _check_labels(returns_by_label, "returns_by_label")
    validate_parameter("bins", bins, [Interval(Integral, 1, None)], "plot_return_histograms")
    data = {str(k): np.asarray(v, dtype=np.float64).ravel() for k, v in returns_by_label.items()}
    pooled = np.concatenate([v for v in data.values() if v.size])
    if pooled.size == 0 or not np.all(np.isfinite(pooled)):
        raise InvalidParameterError("plot_return_histograms needs finite, non-empty returns.")
    lo, hi = float(pooled.min()), float(pooled.max())
    edges = np.linspace(lo - 0.5, hi + 0.5, bins + 1) if lo == hi else np.linspace(lo, hi,
                                                                                   bins + 1)
    fig, ax = _figure()
    colors = _colors(len(data))
    for (label, v), color in zip(data.items(), colors):
        ax.hist(v, bins=edges, density=True, histtype="stepfilled", alpha=0.25, color=color)
        ax.hist(v, bins=edges, density=True, histtype="step", lw=1.5, color=color,
                label=f"{label} (n={v.size})")
        if mean_lines and v.size:
            ax.axvline(v.mean(), color=color, ls="--", lw=1.5,
                       label=f"{label}: mean = {v.mean():.3g}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density")
    ax.set_title(title)
    ax.legend(fontsize="small")
    return _save(fig, path)


def _colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _plot_bands(curves: Mapping[str, Any], path: str | os.PathLike, title: str, xlabel: str,
                ylabel: str, smooth: int, owner: str) -> Path:
    _check_labels(curves, "curves")
    validate_parameter("smooth", smooth, [Interval(Integral, 1, None)], owner)
    fig, ax = _figure()
    styles = ("-", "--", "-.", ":")  # (identical curves stay visible under each other)
    for i, ((label, arr), color) in enumerate(zip(curves.items(), _colors(len(curves)))):
        y = np.asarray(arr, dtype=np.float64)
        if y.ndim == 1:
            y = y[None, :]
        if y.ndim != 2 or y.shape[1] == 0:
            raise InvalidParameterError(
                f"{owner}: curves[{label!r}] must have shape (n_seeds, n_episodes). "
                f"Got {y.shape}."
            )
        if smooth > 1 and y.shape[1] >= smooth:
            c = np.concatenate([np.zeros((y.shape[0], 1)), np.cumsum(y, axis=1)], axis=1)
            y = (c[:, smooth:] - c[:, :-smooth]) / smooth  # trailing moving average
            x = np.arange(smooth, smooth + y.shape[1])
        else:
            x = np.arange(1, y.shape[1] + 1)
        mean, lo, hi = t_interval(y, 0.95, axis=0)
        one = len(x) == 1  # a line through one point draws nothing: a marker and a bar
        ax.plot(x, mean, color=color, lw=1.8, ls=styles[i % len(styles)],
                label=f"{label} (n={y.shape[0]})", marker="o" if one else None)
        if y.shape[0] > 1 and one:
            ax.errorbar(x, mean, yerr=[mean - lo, hi - mean], color=color, capsize=4, lw=0,
                        elinewidth=1.5)
        elif y.shape[0] > 1:
            ax.fill_between(x, lo, hi, color=color, alpha=0.2, lw=0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize="small")
    return _save(fig, path)


def plot_regret_curves(
    curves: Mapping[str, Any],
    path: str | os.PathLike,
    title: str = "Cumulative regret",
    ylabel: str = "cumulative regret",
    xlabel: str = "episode",
) -> Path:
    """Mean cumulative-regret curve per label with a 95% band over seeds.

    Parameters
    ----------
    curves : dict of str to array-like of shape (n_seeds, n_episodes)
        Cumulative regret of each seed (already summed over episodes).
    path : path-like
        PNG file to write.
    title, ylabel, xlabel : str
        Labels.

    Returns
    -------
    path : pathlib.Path
    """
    return _plot_bands(curves, path, title, xlabel, ylabel, 1, "plot_regret_curves")


def plot_learning_curves(
    curves: Mapping[str, Any],
    path: str | os.PathLike,
    title: str = "Learning curves",
    ylabel: str = "return",
    xlabel: str = "episode",
    smooth: int = 1,
) -> Path:
    """Mean per-episode return per label with a 95% band over seeds.

    Parameters
    ----------
    curves : dict of str to array-like of shape (n_seeds, n_episodes)
        Per-episode training return of each seed.
    path : path-like
        PNG file to write.
    title, ylabel, xlabel : str
        Labels.
    smooth : int >= 1, default=1
        Width of a trailing moving average applied to each seed before the band.

    Returns
    -------
    path : pathlib.Path
    """
    return _plot_bands(curves, path, title, xlabel, ylabel, smooth, "plot_learning_curves")
