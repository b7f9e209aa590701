"""Sweeps over a config's grid on a local process pool or a Ray cluster, resumable.

``run_sweep(config, out_dir)`` expands the grid (:mod:`riskrl.experiments.config`), skips
the cells already finished in ``out_dir``, runs the others on the chosen backend, writes
each cell atomically as soon as it finishes (on the driver), and merges everything into
``out_dir/results.parquet`` in grid order. Since a cell is a pure function of its config,
an interrupted and resumed sweep gives the same table as an uninterrupted one, on either
backend (only ``wall_time`` differs).

Backends
--------
``local`` (default)
    ``concurrent.futures.ProcessPoolExecutor`` with the ``spawn`` start method (safe with
    threads, BLAS and torch); ``workers=1`` runs in the calling process. Workers get
    ``OMP_NUM_THREADS=1`` (and MKL/OpenBLAS) unless set, exit if the driver dies, and a
    crashed worker (a broken pool) is retried up to ``max_retries`` times.
``ray``
    ``ray.init(address=address)`` (``"auto"`` joins a running cluster; None starts a local
    instance with ``workers`` CPUs) unless Ray is already initialised; one task per cell
    with ``max_retries`` (retried when a worker process dies); results gathered on the
    driver, so workers need no shared filesystem. Ray is joined before the run directory is
    written, so an unreachable ``address`` is a one-line error that leaves nothing behind.
"""

from __future__ import annotations

import os
import sys
import threading
import warnings
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

from riskrl.errors import MissingDependencyError, RiskrlError
from riskrl.experiments import _rundir
from riskrl.experiments.runner import CellResult, execute_cell

__all__ = ["run_sweep", "SweepError", "BACKENDS"]

BACKENDS = ("local", "ray")
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class SweepError(RiskrlError, RuntimeError):
    """Some cells of a sweep failed; the finished ones are saved (re-run to resume)."""


def _watch_parent(parent: int) -> None:
    import time

    while True:
        time.sleep(0.5)
        if os.getppid() != parent:
            os._exit(1)


def _worker_init(parent: int, formatwarning: Callable | None = None) -> None:
    """A local worker: it ends when its parent does (watched), ignores SIGTERM (a scheduler
    signals the whole group; the parent merges the finished cells and shuts the pool down)
    and formats warnings as the parent does (the CLI: one plain line)."""
    import signal

    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if formatwarning is not None:
        warnings.formatwarning = formatwarning


def _run_local(todo: list[dict], workers: int, max_retries: int, start_method: str,
               on_result: Callable, on_error: Callable, progress: bool) -> None:
    if workers == 1:
        for cell in todo:
            try:
                result = execute_cell(cell, progress=progress)
            except Exception as exc:  # a failing cell must not lose the others
                on_error(cell, exc)
            else:
                on_result(cell, result)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    for k in _THREAD_VARS:
        os.environ.setdefault(k, "1")
    context = mp.get_context(start_method)

    def run_pool(cells: list[dict], n_workers: int) -> list[dict]:
        """Run ``cells`` in one pool; return those lost to a broken pool (a dead worker
        breaks every pending future of its pool, whichever cell killed it)."""
        broken: list[dict] = []
        pool = ProcessPoolExecutor(max_workers=n_workers, mp_context=context,
                                   initializer=_worker_init,
                                   initargs=(os.getpid(), warnings.formatwarning))
        try:
            futures = {pool.submit(execute_cell, cell): cell for cell in cells}
            for fut in as_completed(futures):
                cell = futures[fut]
                try:
                    result = fut.result()
                except BrokenProcessPool:
                    broken.append(cell)
                except Exception as exc:
                    on_error(cell, exc)
                else:
                    on_result(cell, result)
        except BaseException:  # Ctrl-C, SIGTERM: the running cells are dropped at once
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.kill()  # (workers ignore SIGTERM; their unfinished cells are redone)
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        return broken

    try:
        # All cells share one pool. A crash there cannot be pinned on one cell, so the cells
        # it took down run again one per process: only a cell that kills its own worker
        # max_retries times fails (as with Ray, where a task dies alone).
        broken = run_pool(list(todo), min(workers, len(todo)))
        for cell in broken:
            crashes = 0
            while crashes < max_retries and run_pool([cell], 1):
                crashes += 1
            if crashes == max_retries and max_retries > 0:
                on_error(cell, RuntimeError(
                    f"worker crashed {crashes} times running this cell alone"))
            elif max_retries == 0:
                on_error(cell, RuntimeError("worker crashed (max_retries = 0)"))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextmanager
def _ray_session(workers: int | None, address: str | None, quiet: bool) -> Iterator[Any]:
    """Join or start Ray (unless already initialised) and shut down what was started."""
    try:
        import ray
    except ImportError:
        raise MissingDependencyError(
            "--backend ray needs Ray: pip install 'riskrl[ray]'."
        ) from None
    if ray.is_initialized():
        yield ray
        return
    kwargs: dict[str, Any] = {"address": address, "include_dashboard": False,
                              "log_to_driver": not quiet}
    if address is None and workers:
        kwargs["num_cpus"] = workers
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError) as exc:
        where = "start a local Ray instance" if address is None else (
            f"join the Ray cluster at --address {address!r}")
        reason = " ".join(str(exc).split())  # Ray's message, on one line
        raise RiskrlError(
            f"--backend ray could not {where}: {reason} Start a cluster with `ray start "
            "--head`, fix --address, or leave --address out to start a local instance."
        ) from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _run_ray(ray: Any, todo: list[dict], max_retries: int, on_result: Callable,
             on_error: Callable) -> None:
    task = ray.remote(num_cpus=1, max_retries=max_retries)(execute_cell)
    refs = {task.remote(cell): cell for cell in todo}
    pending = list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        for ref in ready:
            try:
                result = ray.get(ref)
            except Exception as exc:
                on_error(refs[ref], getattr(exc, "cause", None) or exc)
            else:
                on_result(refs[ref], result)


def _note_risk_neutral(resolved: dict[str, Any], cells: list[dict[str, Any]],
                       quiet: bool) -> None:
    """Say on stderr when risk-neutral algorithms (KOVI, ...) ran once per seed with risk
    'mean' although the grid has several risk values (expand_grid's rule)."""
    from riskrl.experiments.algorithms import get_algorithm

    neutral = sorted({str(c["algo"]) for c in cells if get_algorithm(c["algo"]).risk_neutral})
    if quiet or not neutral or len(resolved["risk"]) < 2:
        return
    verb = "ignores" if len(neutral) == 1 else "ignore"
    print(f"note: {', '.join(neutral)} {verb} the risk measure: one run per seed with risk "
          f"'mean'; the {len(resolved['risk'])} risk values apply to the risk-aware algorithms.",
          file=sys.stderr)


def run_sweep(
    config: dict[str, Any] | str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    max_retries: int = 2,
    force: bool = False,
    quiet: bool = False,
    start_method: str = "spawn",
) -> Any:
    """Run (or resume) every cell of a config's grid and return the merged results table.

    Parameters
    ----------
    config : dict or path-like
        A config mapping (keys as ``riskrl run`` flags) or a TOML file.
    out_dir : path-like
        The run directory (layout in :mod:`riskrl.experiments._rundir`).
    backend : {"local", "ray"}, default="local"
        Where cells run (see the module docstring).
    workers : int >= 1 or None
        Parallel workers; None: ``min(#cells to run, os.cpu_count())``.
    address : str or None
        Ray cluster address (``"auto"``); ignored by ``local``.
    max_retries : int >= 0, default=2
        Retries of a cell whose worker process died.
    force : bool, default=False
        Accept a config different from the one already in ``out_dir`` (cells of the new grid
        that are already finished are reused, their grid-axis columns refilled from their
        configs; cells not in the new grid are ignored).
    quiet : bool, default=False
        No progress bars.
    start_method : {"spawn", "forkserver"}, default="spawn"
        Start method of the local pool.

    Returns
    -------
    results : pandas.DataFrame
        One row per episode and cell, grid order (``results.parquet``); its ``reward``
        column says what each ``return`` measures (``"teacher"`` or ``"env"``, see
        :data:`riskrl.experiments.runner.RESULT_COLUMNS`).

    Raises
    ------
    SweepError
        If some cells failed (after the finished ones were saved and merged).
    """
    from numbers import Integral

    from tqdm.auto import tqdm

    from riskrl._validation import Interval, StrOptions, validate_parameter
    from riskrl.experiments.algorithms import check_cells
    from riskrl.experiments.config import expand_grid, load_config, resolve_config

    validate_parameter("backend", backend, [StrOptions(BACKENDS)], "run_sweep")
    if workers is not None:
        validate_parameter("workers", workers, [Interval(Integral, 1, None)], "run_sweep")
    validate_parameter("max_retries", max_retries, [Interval(Integral, 0, None)], "run_sweep")
    validate_parameter("start_method", start_method, [StrOptions({"spawn", "forkserver"})],
                       "run_sweep")
    if isinstance(config, dict):
        resolved = resolve_config(config)
    else:
        resolved = load_config(config)
    cells = expand_grid(resolved)
    _note_risk_neutral(resolved, cells, quiet)
    out = Path(out_dir)
    done = _rundir.finished_cells(out)
    todo = [c for c in cells if c["cell_id"] not in done or _rundir.lacks_agent(out, c)
            or _rundir.stale_evaluation(out, c)]
    check_cells(todo, source=str(config) if not isinstance(config, dict) else "config")
    with ExitStack() as stack:
        # Ray first: a cluster that cannot be reached leaves no run directory behind
        ray = (stack.enter_context(_ray_session(workers, address, quiet))
               if todo and backend == "ray" else None)
        _rundir.prepare_run_dir(out, resolved, force=force,
                                extra_meta={"backend": backend, "n_cells": len(cells)})
        n_workers = workers or max(1, min(len(todo), os.cpu_count() or 1))
        failures: list[tuple[dict, BaseException]] = []
        bar = tqdm(total=len(cells), initial=len(cells) - len(todo), desc=f"sweep {out.name}",
                   unit="cell", disable=quiet, dynamic_ncols=True)

        def on_result(cell: dict, result: CellResult) -> None:
            _rundir.write_cell(out, cell, result)
            bar.update(1)

        def on_error(cell: dict, exc: BaseException) -> None:
            failures.append((cell, exc))
            bar.update(1)

        try:
            if todo and backend == "local":
                _run_local(todo, n_workers, max_retries, start_method, on_result, on_error,
                           progress=not quiet and n_workers == 1 and len(cells) == 1)
            elif todo:
                _run_ray(ray, todo, max_retries, on_result, on_error)
        finally:
            bar.close()
            frame = _rundir.merge(out, cells)
    if failures:
        cell, exc = failures[0]
        kept = _rundir.finished_cells(out) & {c["cell_id"] for c in cells}
        saved = (f"none finished (the folder {str(out)!r} keeps the config; fix the cause "
                 "below, then re-run)" if not kept else
                 f"the finished ones are saved in {str(out)!r} (re-run the same command to "
                 "retry the others)")
        raise SweepError(
            f"{len(failures)} of {len(cells)} cells failed; {saved}. First failure: algo="
            f"{cell['algo']!r} env={cell['env']!r} risk={cell['risk']!r} seed={cell['seed']}: "
            f"{type(exc).__name__}: {exc}"
        )
    return frame
