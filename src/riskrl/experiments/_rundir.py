"""The layout of a run directory, written so that an interrupted sweep can resume.

::

    run_dir/
      config.toml            the resolved config (grid keys as lists, seeds resolved)
      meta.json              riskrl + dependency versions, git revision, python, platform;
                             code_history: each riskrl version / code tree that ran
                             here (resuming with other code warns: its cells are reused)
      cells/<id>.json        one cell's resolved config       (written first)
      cells/<id>.eval.parquet  its evaluation returns, if any
      agents/<id>/...        its saved agent, if any
      cells/<id>.parquet     its training table               (written last: "finished")
      results.parquet        all finished cells, merged in grid order
      evaluation.parquet     all evaluation returns, merged in grid order (if any)
      evaluate.parquet       riskrl evaluate's returns (+ evaluate_summary.csv), one block per
                             --env-kwargs (the same ones replace their block); deleted
                             when --force replaces the config

Every file is written atomically (temp file + rename), and a cell counts as finished only
when ``cells/<id>.parquet`` exists, so a process killed at any instant leaves either a
finished cell or one that the next run redoes from scratch: no duplicate, no half cell.
A cell finished without its agent (``save_agent = false``) is redone once a run asks for
the agent (:func:`lacks_agent`), and so is a preference-based cell whose evaluation was
written before evaluations were scored by the teacher's reward (:func:`stale_evaluation`).

The merged tables are conformed to the current grid (:func:`merge`): a cell reused by
``--force`` from a grid with other axes gets its axis columns (e.g. ``episodes``) from its
config, and loses those that are no longer axes.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
import tomllib
import warnings
from importlib import metadata
from pathlib import Path
from typing import Any

from riskrl._io import atomic_write_bytes, read_json, write_json, write_parquet
from riskrl.errors import InvalidParameterError

__all__ = ["RunDirConflict", "prepare_run_dir", "finished_cells", "lacks_agent",
           "stale_evaluation", "write_cell", "merge", "read_cells", "DEPENDENCIES",
           "EVALUATE_FILES"]

DEPENDENCIES = ("numpy", "scipy", "pandas", "pyarrow", "gymnasium", "gym-anytrading",
                "matplotlib", "typer", "tqdm", "ray", "torch", "mujoco")
#: What ``riskrl evaluate`` writes into a run directory.
EVALUATE_FILES = ("evaluate.parquet", "evaluate_summary.csv")


class RunDirConflict(InvalidParameterError):
    """The run directory holds a different config (re-run with ``force=True``/``--force``)."""


def _canon(obj: Any) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def _git_revision() -> dict[str, Any]:
    import riskrl

    here = Path(riskrl.__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"git_revision": None, "git_dirty": None, "code_tree": None}
    return {"git_revision": rev, "git_dirty": bool(dirty), "code_tree": _code_tree(here)}


def _code_tree(here: Path) -> str | None:
    """The git tree hash of the riskrl package itself (``+dirty`` with local edits), or None
    where the package is not tracked by the repository around it (e.g. a venv inside some
    other project): unlike HEAD, it changes only when riskrl's code does."""
    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True,
                              timeout=5)

    try:
        if git("ls-files", "--error-unmatch", "__init__.py").returncode != 0:
            return None
        tree = git("rev-parse", "HEAD:./").stdout.strip()
        dirty = git("status", "--porcelain", "--", ".").stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (tree + "+dirty" if dirty else tree) or None


def _versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in DEPENDENCIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


def prepare_run_dir(out: Path, config: dict[str, Any], *, force: bool,
                    extra_meta: dict[str, Any] | None = None) -> None:
    """Create ``out`` or check it holds the same config; write config.toml and meta.json.

    Raises
    ------
    RunDirConflict
        ``out`` holds a run of a different config, or files that are not a run, and
        ``force`` is False.
    """
    import riskrl
    from riskrl.experiments.config import dump_config

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunDirConflict(f"--out {str(out)!r} exists and is not a directory.")
    cfg_path = out / "config.toml"
    replaced = False
    if cfg_path.is_file():
        with open(cfg_path, "rb") as fh:
            old = _canon(tomllib.load(fh))
        diff = _differences(old, _canon(config))
        if diff and not force:
            raise RunDirConflict(
                f"Run directory {str(out)!r} holds a run of a different config (differs in: "
                f"{', '.join(diff)}). Re-run with --force to replace it (finished cells of "
                "the new grid are kept), or choose another --out."
            )
        replaced = bool(diff)
    elif out.is_dir() and any(out.iterdir()) and not force:
        raise RunDirConflict(
            f"Directory {str(out)!r} is not empty and is not a riskrl run directory (no "
            "config.toml). Choose another --out, or pass --force to write into it."
        )
    text = dump_config(config)  # before creating anything: a failure leaves no half run dir
    (out / "cells").mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(cfg_path, text.encode())
    if replaced:  # riskrl evaluate's outputs describe the agents of the old config
        for name in EVALUATE_FILES:
            (out / name).unlink(missing_ok=True)
    meta_path = out / "meta.json"
    old_meta = read_json(meta_path) if meta_path.is_file() else {}
    created = old_meta.get("created")
    now = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    revision = _git_revision()
    code = {"riskrl_version": riskrl.__version__, "code_tree": revision["code_tree"]}
    history = list(old_meta.get("code_history", []))
    if old_meta and not history:  # a run directory of before the history was kept
        history = [{k: old_meta.get(k) for k in code} | {"since": created}]
    if not history or {k: history[-1].get(k) for k in code} != code:
        if history and finished_cells(out):  # cells of other code are reused, not redone
            warnings.warn(
                f"Run directory {str(out)!r} holds cells computed by riskrl "
                f"{history[-1].get('riskrl_version')} (code tree {history[-1].get('code_tree')}); "
                f"this is {code['riskrl_version']} (code tree {code['code_tree']}). Finished "
                "cells are reused as they are (except stale evaluations, which are redone); use "
                "another --out to recompute them (meta.json's code_history lists the versions).",
                RuntimeWarning, stacklevel=2)
        history.append(code | {"since": now})
    meta = {
        "riskrl_version": riskrl.__version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "versions": _versions(),
        **revision,
        "code_history": history,
        "created": created or now,
        "last_run": now,
        "command": sys.argv,
        "config": _canon(config),
        **(extra_meta or {}),
    }
    write_json(meta_path, meta)


def finished_cells(out: Path) -> set[str]:
    """Ids of the cells whose training table exists."""
    cells = Path(out) / "cells"
    if not cells.is_dir():
        return set()
    return {p.name[: -len(".parquet")] for p in cells.glob("*.parquet")
            if not p.name.endswith(".eval.parquet") and not p.name.startswith(".")}


def lacks_agent(out: Path, cell: dict[str, Any]) -> bool:
    """Whether ``cell`` asks for its agent but finished without saving it (``--no-save-agent``).

    Such a cell counts as unfinished, so that a rerun with ``save_agent = true`` saves it.
    """
    cid = cell["cell_id"]
    if not cell["save_agent"] or (Path(out) / "agents" / cid).is_dir():
        return False
    record = Path(out) / "cells" / f"{cid}.json"
    # an agent class without ``save`` leaves no folder even when asked: not a missing agent
    return not record.is_file() or not read_json(record).get("save_agent", True)


def _reward_source(algo: str) -> str | None:
    """What the returns of ``algo`` measure, or None if its class cannot be imported here."""
    from riskrl.experiments.algorithms import reward_source

    return reward_source(algo, unknown=None)


def stale_evaluation(out: Path, cell: dict[str, Any]) -> bool:
    """Whether ``cell``'s stored evaluation predates the ``reward`` column while its agent
    learns from a teacher (such an evaluation summed the env's rewards, not the teacher's
    reward r(xi) that the cell trains and measures regret in) or sets its env's horizon
    (DeepPbRL: it ran the env's own, longer episodes): then the cell is redone."""
    import pyarrow.parquet as pq

    path = Path(out) / "cells" / f"{cell['cell_id']}.eval.parquet"
    if not path.is_file() or "reward" in pq.read_schema(path).names:
        return False
    if _reward_source(cell["algo"]) == "teacher":
        return True
    try:
        from riskrl.experiments.algorithms import agent_horizon, load_agent_class

        return agent_horizon(load_agent_class(cell["algo"]), cell.get("algo_kwargs")) is not None
    except (ImportError, ValueError):
        return False


def _conform(frame: Any, cell: dict[str, Any], columns: tuple[str, ...],
             legacy_reward: str | None) -> Any:
    """A stored cell table with the columns of the current grid: ``columns``, then the
    cell's grid axes (values from its config), without axes of another grid."""
    frame = frame.copy()
    if "reward" not in frame.columns:  # written before the column existed
        frame["reward"] = legacy_reward
    axes = [a for a in cell.get("grid_axes", ()) if a not in columns]
    for axis in axes:
        frame[axis] = cell[axis]
    return frame[[*(c for c in columns if c in frame.columns), *axes]]


def write_cell(out: Path, cell: dict[str, Any], result: Any) -> None:
    """Write a finished cell: its config, agent and evaluation first, its table last."""
    out = Path(out)
    cid = cell["cell_id"]
    write_json(out / "cells" / f"{cid}.json", cell)
    if result.agent_files:
        for rel, data in result.agent_files.items():
            atomic_write_bytes(out / "agents" / cid / rel, data)
    if result.eval_frame is not None:
        write_parquet(out / "cells" / f"{cid}.eval.parquet", result.eval_frame)
    write_parquet(out / "cells" / f"{cid}.parquet", result.frame)


def read_cells(out: Path) -> list[dict[str, Any]]:
    """The configs of the finished cells of ``out``'s current grid, in grid order."""
    from riskrl.experiments.config import expand_grid

    out = Path(out)
    cfg_path = out / "config.toml"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{str(out)!r} is not a riskrl run directory (no config.toml).")
    with open(cfg_path, "rb") as fh:
        config = tomllib.load(fh)
    done = finished_cells(out)
    return [c for c in expand_grid(config) if c["cell_id"] in done]


def merge(out: Path, cells: list[dict[str, Any]]) -> Any:
    """Merge the finished cells among ``cells`` (grid order) into results/evaluation.parquet.

    Each cell's table is conformed to the grid of ``cells`` first: its grid-axis columns
    (``cells[i]["grid_axes"]`` beyond algo, env, risk, seed: e.g. ``episodes``) are filled
    from the cell's config and columns of axes the grid no longer has are dropped, so that a
    cell reused by ``--force`` from another grid is neither NaN in an axis nor drops out of
    a summary. A table from before the ``reward`` column gets it: the algorithm's reward
    source for the training table, ``"env"`` for an evaluation (what it then measured).
    """
    import pandas as pd

    from riskrl.experiments.runner import EVAL_COLUMNS, RESULT_COLUMNS

    out = Path(out)
    done = finished_cells(out)
    frames, evals = [], []
    for cell in cells:
        cid = cell["cell_id"]
        if cid not in done:
            continue
        table = pd.read_parquet(out / "cells" / f"{cid}.parquet")
        legacy = _reward_source(cell["algo"]) if "reward" not in table.columns else None
        frames.append(_conform(table, cell, RESULT_COLUMNS, legacy))
        ev = out / "cells" / f"{cid}.eval.parquet"
        if ev.is_file():
            evals.append(_conform(pd.read_parquet(ev), cell, EVAL_COLUMNS, "env"))

    frame = (pd.concat(frames, ignore_index=True) if frames
             else pd.DataFrame({c: [] for c in RESULT_COLUMNS}))
    write_parquet(out / "results.parquet", frame)
    if evals:
        write_parquet(out / "evaluation.parquet", pd.concat(evals, ignore_index=True))
    elif (out / "evaluation.parquet").exists():
        os.unlink(out / "evaluation.parquet")
    return frame
