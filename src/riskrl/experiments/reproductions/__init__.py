"""One-command reproductions of the papers' figures (``riskrl reproduce NAME``).

``REPRODUCTIONS`` maps a name to ``"module:function"``; the module is imported only when the
reproduction runs, so listing them is cheap and a missing optional extra (mujoco, torch)
only matters for the reproduction that needs it. Every function has the signature::

    reproduce(out_dir: Path, quick: bool = False, seeds: list[int] | None = None,
              progress: bool = True) -> pandas.DataFrame

and writes at least one PNG, ``results.parquet`` and a table file (``table.md`` / ``.csv``)
into ``out_dir``, prints the table, and returns it. ``quick=True`` is the CI-sized form.
:func:`get_reproduction` wraps it so that it first writes ``reproduction.json`` (its
arguments and provenance, :func:`prepare_reproduction_dir`) and refuses a folder that holds
anything but an earlier output of the same reproduction.
:func:`save_outputs` writes the table files and the results the same way for all of them.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from riskrl.errors import UnknownNameError, unknown_name

__all__ = ["REPRODUCTIONS", "DESCRIPTIONS", "get_reproduction", "reproduction_available",
           "save_outputs", "check_reproduction_dir", "prepare_reproduction_dir", "MARKER"]

REPRODUCTIONS: dict[str, str] = {
    "ra-ucb-navigation": "riskrl.experiments.reproductions.ra_ucb_navigation:reproduce",
    "ra-ucb-forex": "riskrl.experiments.reproductions.ra_ucb_forex:reproduce",
    "ra-pbrl-static": "riskrl.experiments.reproductions.ra_pbrl:reproduce_static",
    "ra-pbrl-nested": "riskrl.experiments.reproductions.ra_pbrl:reproduce_nested",
    "halfcheetah": "riskrl.experiments.reproductions.halfcheetah:reproduce",
}

DESCRIPTIONS: dict[str, str] = {
    "ra-ucb-navigation": "RA-UCB Fig. 2: navigation return histograms, CVaR alpha in {0.9, 0.5, 0.1}",
    "ra-ucb-forex": "RA-UCB Fig. 3: EUR/USD terminal wealth per alpha (out of sample)",
    "ra-pbrl-static": "RA-PbRL Fig. 1: static-CVaR regret vs PbOP and ICVaR-RLHF",
    "ra-pbrl-nested": "RA-PbRL Fig. 2: nested-CVaR regret vs PbOP and ICVaR-RLHF",
    "halfcheetah": "Deep risk-aware PbRL vs risk-neutral on RiskyHalfCheetah-v0",
}


def _split(name: str) -> tuple[str, str]:
    if name not in REPRODUCTIONS:
        raise unknown_name("reproduction", name, REPRODUCTIONS)
    module, _, func = REPRODUCTIONS[name].partition(":")
    return module, func


def reproduction_available(name: str) -> bool:
    """True if the module of reproduction ``name`` exists (without importing it)."""
    module, _ = _split(name)
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def get_reproduction(name: str) -> Callable:
    """The reproduction function registered as ``name`` (its module imported now).

    Raises
    ------
    UnknownNameError
        For an unregistered name (with a "did you mean"), or a registered one whose module
        is not written yet.
    """
    module, func = _split(name)
    if not reproduction_available(name):
        raise UnknownNameError(
            f"Reproduction {name!r} is registered but its module {module!r} is not available "
            "in this installation yet."
        )
    fn = getattr(importlib.import_module(module), func)

    @functools.wraps(fn)
    def reproduce(out_dir: str | os.PathLike, *args: Any, **kwargs: Any) -> Any:
        check_reproduction_dir(out_dir, name)  # before any work (the function writes the
        return fn(out_dir, *args, **kwargs)  # marker once its own arguments are checked)

    return reproduce


MARKER = "reproduction.json"
"""What a reproduction writes first into its folder: its name, arguments and provenance."""


def check_reproduction_dir(out_dir: str | os.PathLike, name: str) -> Path:
    """``out_dir`` as a Path, refused (InvalidParameterError) when it is a file or holds
    anything but an earlier output of reproduction ``name`` (:data:`MARKER` says whose)."""
    from riskrl._io import read_json
    from riskrl.errors import InvalidParameterError

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InvalidParameterError(
            f"The output folder {str(out)!r} (--out) exists and is not a directory.")
    if out.is_dir() and any(out.iterdir()):
        marker = out / MARKER
        previous = read_json(marker).get("reproduction") if marker.is_file() else None
        if previous is None and _legacy_output(out):
            return out  # written by a reproduction before the marker existed
        if previous != name:
            what = (f"the output of reproduction {previous!r}" if previous is not None else
                    "a run directory (config.toml)" if (out / "config.toml").exists() else
                    "other files (" + ", ".join(sorted(p.name for p in out.iterdir())[:5])
                    + ")")
            raise InvalidParameterError(
                f"The output folder {str(out)!r} holds {what}; reproduction {name!r} would "
                "overwrite its results.parquet and tables. Choose another folder (--out), or "
                "empty that one.")
    return out


_LEGACY = re.compile(r".+\.png|results\.parquet|runs\.parquet|table.*\.(md|csv)|claims\.md"
                     r"|config\.json")


def _legacy_output(out: Path) -> bool:
    """Whether ``out`` holds only what reproductions wrote before :data:`MARKER` existed."""
    return all(p.is_file() and _LEGACY.fullmatch(p.name) for p in out.iterdir())


def prepare_reproduction_dir(out_dir: str | os.PathLike, name: str, *, quick: bool,
                             seeds: list[int] | None, arguments: dict | None = None) -> Path:
    """Create ``out_dir`` (or check it is empty or an earlier output of the same
    reproduction, which is then overwritten) and write :data:`MARKER` into it: the
    reproduction, its arguments (``quick``, ``seeds`` and the others given as ``arguments``:
    a reproduction's budget and settings), riskrl's and the dependencies' versions, the git
    revision, python and platform (as a run directory's ``meta.json``).

    Raises
    ------
    InvalidParameterError
        ``out_dir`` is a file, or holds other files: a run directory, another
        reproduction's output or anything else (a reproduction would overwrite its
        ``results.parquet`` and tables).
    """
    import platform
    import sys
    import time

    import riskrl
    from riskrl._io import write_json
    from riskrl.experiments._rundir import _git_revision, _versions

    out = check_reproduction_dir(out_dir, name)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / MARKER, {
        "reproduction": name, "quick": bool(quick),
        "seeds": None if seeds is None else [int(s) for s in seeds],
        "arguments": arguments or {},
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "riskrl_version": riskrl.__version__, **_git_revision(),
        "python": sys.version.split()[0], "platform": platform.platform(),
        "versions": _versions()})
    return out


def save_outputs(out_dir: str | os.PathLike, results: Any, table: Any, *,
                 title: str = "", echo: Callable[[str], None] | None = print) -> list[Path]:
    """Write ``results.parquet``, ``table.csv`` and ``table.md`` atomically; print the table.

    Parameters
    ----------
    out_dir : path-like
        The reproduction's output folder.
    results : pandas.DataFrame
        The long per-episode (or per-evaluation-episode) table.
    table : pandas.DataFrame
        The summary table (e.g. :func:`riskrl.experiments.evaluation.summary_table`); printed
        with :func:`~riskrl.experiments.evaluation.format_table` (``m [lo, hi]`` cells).
    title : str
        A heading for ``table.md`` and the printout.
    echo : callable or None, default=print
        Where the table is printed (None: silent).

    Returns
    -------
    paths : list of pathlib.Path
    """
    from riskrl._io import atomic_write_bytes, write_parquet
    from riskrl.experiments.evaluation import format_table

    out = Path(out_dir)
    text = format_table(table)
    heading = f"# {title}\n\n" if title else ""
    paths = [write_parquet(out / "results.parquet", results),
             atomic_write_bytes(out / "table.csv", table.to_csv(index=False).encode()),
             atomic_write_bytes(out / "table.md", f"{heading}```\n{text}\n```\n".encode())]
    if echo is not None:
        echo((title + "\n" if title else "") + text)
    return paths
