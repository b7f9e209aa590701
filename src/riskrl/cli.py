"""The ``riskrl`` command line: a thin layer over the Python API with the same defaults.

::

    riskrl run --algo ra-ucb --env riskrl/RobotNavigation-v0 --risk cvar:0.1 --episodes 300 \\
        --seed 0 --out runs/nav
    riskrl sweep sweeps/navigation.toml --backend local --workers 2 --out runs/sweep1
    riskrl sweep sweeps/navigation.toml --backend ray --address auto --out runs/sweep1
    riskrl plot runs/sweep1
    riskrl evaluate runs/nav --episodes 1000
    riskrl reproduce ra-ucb-navigation --quick --out DIR
    riskrl list envs | algos | risks | reproductions

Errors a user can fix (unknown algorithm, env or risk string, a bad value, a missing file)
print one line naming the problem (with "did you mean") and exit with code 2, no traceback;
they are caught here, at the boundary, and nowhere else.
"""

from __future__ import annotations

import json
import re
import threading
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

import riskrl
from riskrl.errors import RiskrlError, did_you_mean

app = typer.Typer(
    name="riskrl",
    help="Risk-aware reinforcement learning with coherent risk measures.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"riskrl {riskrl.__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version_callback, is_eager=True, help="Print the version."
    ),
) -> None:
    """Risk-aware RL: RA-UCB, RA-PbRL, baselines, environments, sweeps and reproductions."""


@contextmanager
def _user_errors() -> Iterator[None]:
    """Turn riskrl's (and ValueError) errors into a one-line message and exit code 2."""
    from riskrl.experiments.sweep import SweepError

    try:
        yield
    except SweepError as exc:
        typer.echo(f"Error: {exc}", err=True)
        raise typer.Exit(1) from None
    except (RiskrlError, ValueError, FileNotFoundError, FileExistsError,
            NotADirectoryError) as exc:
        typer.echo(f"Error: {exc}", err=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt as exc:
        typer.echo("Interrupted: finished cells are saved; re-run the same command to resume.",
                   err=True)
        raise typer.Exit(143 if isinstance(exc, Terminated) else 130) from None


@contextmanager
def _config_keys_as_flags() -> Iterator[None]:
    """A config error about a key that ``riskrl run`` built from a flag names the flag
    ("--eval-episodes must be ...", not "config: key 'eval_episodes' must be ...")."""
    from riskrl.experiments.config import ConfigError

    try:
        yield
    except ConfigError as exc:
        def flag(m: re.Match) -> str:
            name = "--" + m.group(1).replace("_", "-")
            return name + (f": key {m.group(2)!r}" if m.group(2) else "")

        text = re.sub(r"^config: key '(\w+)(?:\.([^']+))?'", flag, str(exc))
        raise ConfigError(text) from None


class Terminated(KeyboardInterrupt):
    """SIGTERM (kill, a batch scheduler's time limit), handled as Ctrl-C is."""


def _on_sigterm(signum: int, frame: Any) -> None:
    raise Terminated()


def _plain_warning(message: Any, category: type, filename: str, lineno: int,
                   line: str | None = None) -> str:
    """One line: ``warning: <message>`` (the category named unless a UserWarning)."""
    kind = "" if category is UserWarning else f" ({category.__name__})"
    return f"warning{kind}: {message}\n"


class RiskrlValueError(RiskrlError, ValueError):
    """A malformed command-line value."""


def _check_flag_int(flag: str, value: int | None, low: int) -> None:
    """A command-line int below its range, named by its flag (not the function's name)."""
    if value is not None and value < low:
        raise RiskrlValueError(f"{flag} must be an int >= {low}. Got {value}.")


def _check_backend(backend: str) -> None:
    from riskrl.experiments.sweep import BACKENDS

    if backend not in BACKENDS:
        raise RiskrlValueError(f"--backend must be one of {', '.join(sorted(BACKENDS))}. Got "
                               f"{backend!r}.{did_you_mean(backend, BACKENDS)}")


#: How ``key=value`` values are read (the ``--env-kwargs`` etc. help text).
KWARGS_RULE = ("JSON object, or key=value pairs separated by commas whose values are TOML "
               "(3, 0.5, true, \"s\", [1, 2], {k = 1}); true/false in any case are booleans, "
               "any other unquoted text is a string (model=random, path=./data/x.csv), and "
               "none/null or a broken number, list, table or string is an error")

#: Bare words read as a literal in any case (TOML only knows true, false, inf, nan).
_WORD_LITERALS: dict[str, Any] = {"true": True, "false": False, "inf": float("inf"),
                                  "+inf": float("inf"), "-inf": float("-inf"),
                                  "nan": float("nan")}
_KEY = re.compile(r"\s*[A-Za-z_][\w.-]*\s*=")
#: Unquoted text that looks like a number, a list, a table or a quoted string but does not
#: parse as one (4.0.1, [1, 2, "abc): an error rather than a string.
_BROKEN_LITERAL = re.compile(r"[+-]?\.?\d[\w.+-]*|[\[{\"'].*", re.DOTALL)


def _split_pairs(text: str) -> list[str]:
    """Split at the commas that are outside quotes, lists and tables and followed by
    ``key=`` (so lists, tables and strings keep their commas)."""
    parts, depth, quote, start = [], 0, "", 0
    i = 0
    while i < len(text):
        ch = text[i]
        if quote:
            if ch == "\\" and quote == '"':
                i += 1  # an escaped character
            elif ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth = max(depth - 1, 0)
        elif ch == "," and depth == 0 and _KEY.match(text, i + 1):
            parts.append(text[start:i])
            start = i + 1
        i += 1
    parts.append(text[start:])
    return parts


def _parse_value(key: str, raw: str, flag: str) -> Any:
    """One ``key=value`` value (see :data:`KWARGS_RULE`)."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        pass
    word = raw.lower()
    if word in _WORD_LITERALS:
        return _WORD_LITERALS[word]
    if word in ("none", "null"):
        raise RiskrlValueError(
            f"{flag}: {key}={raw} is not a value: TOML (config.toml) has no null. Leave {key} "
            "out to use its default.")
    if not raw or _BROKEN_LITERAL.fullmatch(raw):
        raise RiskrlValueError(
            f"{flag}: the value of {key!r} is not valid TOML: {raw!r}. Write numbers as 3 or "
            f"0.5, booleans as true/false, lists as [1, 2], tables as {{k = 1}}, strings as "
            "\"...\" (other unquoted text, such as random or ./data/x.csv, is a string too).")
    return raw


def _parse_kwargs(text: str | None, flag: str) -> dict[str, Any]:
    """A JSON object, or ``key=value,key=value`` with TOML values (see :data:`KWARGS_RULE`).

    ``stationary=False`` is the boolean False (not the truthy string ``"False"``); other
    unquoted text such as ``random``, ``cvar:0.1`` or ``./data/x.csv`` is a string; commas
    inside quotes, lists and tables do not split pairs; ``x=None`` and values that look like
    a broken literal (``1.2.3``, ``[1, 2``, ``"abc``) raise, naming the key.
    """
    if text is None or not text.strip():
        return {}
    text = text.strip()
    if text.startswith("{"):
        try:
            value = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RiskrlValueError(f"{flag}: not a valid JSON object ({exc}).") from None
        if not isinstance(value, dict):
            raise RiskrlValueError(f"{flag} must be a JSON object. Got {text!r}.")
        return value
    out: dict[str, Any] = {}
    for part in _split_pairs(text):
        key, sep, raw = part.partition("=")
        key = key.strip()
        if not sep or not key:
            raise RiskrlValueError(
                f"{flag} must be a JSON object or key=value pairs separated by commas. "
                f"Got {text!r}."
            )
        if key in out:
            raise RiskrlValueError(f"{flag}: key {key!r} is given twice.")
        out[key] = _parse_value(key, raw.strip(), flag)
    return out


def _check_out(out: Path | None) -> None:
    """Refuse an ``--out`` that is a file before any work is done."""
    if out is not None and out.exists() and not out.is_dir():
        raise RiskrlValueError(f"--out {str(out)!r} exists and is not a directory.")


def _one_or_list(values: list | None) -> Any:
    if not values:
        return None
    return values[0] if len(values) == 1 else list(values)


def _print_results(frame: Any, out: Path) -> None:
    from riskrl.experiments.evaluation import format_table
    from riskrl.experiments.report import cell_columns

    if frame.empty:
        return
    cell = cell_columns(frame)  # algo, env, risk, seed and other grid axes (episodes)
    last = frame[frame["episode"] >= frame.groupby(cell)["episode"].transform("max") * 0.9]
    keys = [c for c in cell if c != "seed"]
    agg = {"seeds": ("seed", "nunique"), "final_return": ("return", "mean")}
    if "reward" in last.columns:  # what the return measures: teacher r(xi) or env return
        agg["reward"] = ("reward", "first")
    table = last.groupby(keys, sort=False).agg(**agg).reset_index()
    regret = frame.groupby([*keys, "seed"], sort=False)["regret"].sum(min_count=1)
    table["cum_regret"] = [  # (no exact optimum outside tabular models: no regret)
        "n/a" if r != r else float(r)
        for r in regret.groupby(keys, sort=False).mean().to_numpy()]
    explain = False
    if "optima_differ" in frame.columns and frame["optima_differ"].notna().any():
        # SPEC §6: per row (its algorithm's own objective), the models (seeds) where the
        # mean-optimal policy is strictly suboptimal for the CVaR objective
        per_seed = frame.groupby([*keys, "seed"], sort=False)["optima_differ"].first()
        cells = []
        for _, part in per_seed.groupby(keys, sort=False):
            known = part.dropna()
            unknown = len(part) - len(known)
            text = "n/a" if not len(known) else f"{int(known.sum())}/{len(known)}"
            cells.append(text + (f" ({unknown} unknown)" if len(known) and unknown else ""))
        table["optima_differ"] = cells
        explain = True
    if "reward" in table.columns:  # last: teacher (r(xi) = <w*, phi>) or env
        table = table[[c for c in table.columns if c != "reward"] + ["reward"]]
    typer.echo(format_table(table, columns={"final_return": "return (last 10%)",
                                            "cum_regret": "cumulative regret",
                                            "optima_differ": "optima differ",
                                            "reward": "reward of return"}))
    if explain:
        typer.echo("optima differ: of the models (seeds) of a row, those whose mean-optimal "
                   "policy is strictly suboptimal for the row's CVaR objective; only there can "
                   "a risk-aware learner beat a risk-neutral one (unknown: cells run by an "
                   "older riskrl).")
    typer.echo(f"{len(frame)} rows -> {out / 'results.parquet'}")


Opt = typer.Option
Arg = typer.Argument


@app.command()
def run(
    algo: Annotated[list[str], Opt("--algo", help="Algorithm (riskrl list algos); repeat for "
                                   "a grid.")],
    env: Annotated[list[str], Opt("--env", help="Environment id (riskrl list envs).")],
    out: Annotated[Path, Opt("--out", help="Run directory.")],
    risk: Annotated[list[str] | None, Opt("--risk", help="Risk string, e.g. cvar:0.1 (default "
                                          "cvar:0.1); repeat for a grid.")] = None,
    episodes: Annotated[int | None, Opt("--episodes", help="Training episodes (default "
                                        "100).")] = None,
    seed: Annotated[list[int] | None, Opt("--seed", help="Seed (default 0); repeat for a "
                                          "grid.")] = None,
    n_seeds: Annotated[int | None, Opt("--n-seeds", help="Spawn this many seeds from "
                                       "--root-seed instead of --seed.")] = None,
    root_seed: Annotated[int | None, Opt("--root-seed", help="Root of --n-seeds (default "
                                         "0).")] = None,
    eval_episodes: Annotated[int | None, Opt("--eval-episodes", help="Evaluate the learned "
                                             "policy over this many episodes (default "
                                             "0).")] = None,
    env_kwargs: Annotated[str | None, Opt("--env-kwargs", help="Env arguments: " + KWARGS_RULE
                                          + "; e.g. model=random,S=4 or '{\"S\": 4}'"
                                          ".")] = None,
    algo_kwargs: Annotated[str | None, Opt("--algo-kwargs", help="Agent arguments, as "
                                           "--env-kwargs (not seed, risk, alpha: use --seed, "
                                           "--risk).")] = None,
    teacher_kwargs: Annotated[str | None, Opt("--teacher-kwargs", help="Preference teacher "
                                              "arguments, as --env-kwargs (e.g. "
                                              "w_star=rewards).")] = None,
    save_agent: Annotated[bool, Opt("--save-agent/--no-save-agent", help="Save the learned "
                                    "agent (for riskrl evaluate).")] = True,
    workers: Annotated[int, Opt("--workers", help="Local worker processes.")] = 1,
    force: Annotated[bool, Opt("--force", help="Replace a different run in --out.")] = False,
    quiet: Annotated[bool, Opt("--quiet", help="No progress bars and no summary table "
                               "(errors and warnings still print).")] = False,
) -> None:
    """Train one algorithm on one environment (or a small grid) and save the results."""
    with _user_errors():
        from riskrl.experiments.sweep import run_sweep

        if root_seed is not None and n_seeds is None:
            raise RiskrlValueError("--root-seed is the root of --n-seeds: give --n-seeds too, "
                                   "or use --seed.")
        raw = {"algo": _one_or_list(algo), "env": _one_or_list(env),
               "risk": _one_or_list(risk), "episodes": episodes, "seed": _one_or_list(seed),
               "n_seeds": n_seeds, "root_seed": root_seed, "eval_episodes": eval_episodes,
               "save_agent": save_agent,
               "env_kwargs": _parse_kwargs(env_kwargs, "--env-kwargs"),
               "algo_kwargs": _parse_kwargs(algo_kwargs, "--algo-kwargs"),
               "teacher_kwargs": _parse_kwargs(teacher_kwargs, "--teacher-kwargs")}
        raw = {k: v for k, v in raw.items() if v is not None}
        _check_flag_int("--workers", workers, 1)
        with _config_keys_as_flags():
            frame = run_sweep(raw, out, backend="local", workers=workers, force=force,
                              quiet=quiet)
        if not quiet:
            _print_results(frame, out)


@app.command()
def sweep(
    config: Annotated[Path, Arg(help="TOML config (keys: the riskrl run flags).")],
    backend: Annotated[str, Opt("--backend", help="local (process pool) or ray.")] = "local",
    workers: Annotated[int | None, Opt("--workers", help="Parallel workers (default: "
                                       "the cells to run or the cores, the fewer).")] = None,
    address: Annotated[str | None, Opt("--address", help="Ray address, e.g. auto.")] = None,
    max_retries: Annotated[int, Opt("--max-retries", help="Retries of a crashed "
                                    "worker.")] = 2,
    out: Annotated[Path | None, Opt("--out", help="Run directory (default "
                                    "runs/<config>).")] = None,
    force: Annotated[bool, Opt("--force", help="Replace a different run in --out.")] = False,
    quiet: Annotated[bool, Opt("--quiet", help="No progress bar and no summary table "
                               "(errors and warnings still print).")] = False,
) -> None:
    """Run (or resume) every cell of a config's grid; results in OUT/results.parquet."""
    with _user_errors():
        from riskrl.experiments.sweep import run_sweep

        _check_backend(backend)
        _check_flag_int("--workers", workers, 1)
        _check_flag_int("--max-retries", max_retries, 0)
        out = out if out is not None else Path("runs") / config.stem
        frame = run_sweep(config, out, backend=backend, workers=workers, address=address,
                          max_retries=max_retries, force=force, quiet=quiet)
        if not quiet:
            _print_results(frame, out)


@app.command()
def plot(
    run_dir: Annotated[Path, Arg(help="A run directory (riskrl run / sweep).")],
    out: Annotated[Path | None, Opt("--out", help="Folder of the PNGs (default: "
                                    "RUN_DIR).")] = None,
) -> None:
    """PNG figures of a run: regret curves (95% bands), learning curves, return histograms."""
    with _user_errors():
        from riskrl.experiments.report import plot_run

        _check_out(out)
        for path in plot_run(run_dir, out):
            typer.echo(str(path))


@app.command()
def evaluate(
    run_dir: Annotated[Path, Arg(help="A run directory with saved agents.")],
    episodes: Annotated[int, Opt("--episodes", help="Evaluation episodes per agent.")] = 1000,
    seed: Annotated[int, Opt("--seed", help="Root seed of the evaluation episodes.")] = 0,
    env_kwargs: Annotated[str | None, Opt("--env-kwargs", help="Env arguments replacing the "
                                          "run's for the evaluation, e.g. split=test (forex "
                                          "out of sample); " + KWARGS_RULE)] = None,
) -> None:
    """Return distribution of saved policies: n, mean, std, CVaR_0.05/0.1/0.25, min, max."""
    with _user_errors():
        from riskrl.experiments.evaluation import format_table
        from riskrl.experiments.report import evaluate_run

        _check_flag_int("--episodes", episodes, 1)
        _check_flag_int("--seed", seed, 0)
        summary = evaluate_run(run_dir, n_episodes=episodes, seed=seed,
                               env_kwargs=_parse_kwargs(env_kwargs, "--env-kwargs"))
        # four significant digits: forex returns are of order 1e-3, navigation's of 1-10
        typer.echo(format_table(summary, floatfmt=".4g"))


@app.command()
def reproduce(
    name: Annotated[str, Arg(help="A reproduction (riskrl list reproductions).")],
    quick: Annotated[bool, Opt("--quick", help="The small, CI-sized form.")] = False,
    out: Annotated[Path | None, Opt("--out", help="Output folder (default "
                                    "runs/<name>).")] = None,
    seeds: Annotated[str | None, Opt("--seeds", help="Comma-separated seeds, e.g. "
                                     "0,1,2.")] = None,
    quiet: Annotated[bool, Opt("--quiet", help="No progress bars.")] = False,
) -> None:
    """Reproduce a paper figure: PNG, results.parquet and a table in OUT."""
    with _user_errors():
        from riskrl.experiments.reproductions import get_reproduction

        fn = get_reproduction(name)
        seed_list = None
        if seeds is not None:  # ('' too: it used to run the default seeds without a word)
            try:
                seed_list = [int(s) for s in seeds.split(",") if s.strip()]
            except ValueError:
                raise RiskrlValueError(
                    f"--seeds must be comma-separated ints. Got {seeds!r}.") from None
            if not seed_list:
                raise RiskrlValueError(f"--seeds must name at least one seed, e.g. 0,1,2. Got "
                                       f"{seeds!r}.")
        out = out if out is not None else Path("runs") / name
        _check_out(out)  # the reproduction creates it once its arguments are checked
        fn(out, quick=quick, seeds=seed_list, progress=not quiet)


LISTS = ("envs", "algos", "risks", "reproductions")


@app.command("list")
def list_(what: Annotated[str, Arg(help="envs, algos, risks or reproductions.")]) -> None:
    """List the registered environments, algorithms, risk strings or reproductions."""
    with _user_errors():
        if what not in LISTS:
            raise RiskrlValueError(f"Cannot list {what!r}.{did_you_mean(what, LISTS)} "
                                   f"Choose one of: {', '.join(LISTS)}.")
        if what == "envs":
            from riskrl.envs import ENV_IDS

            for env_id in ENV_IDS:
                typer.echo(env_id)
        elif what == "algos":
            from riskrl.experiments.algorithms import ALGORITHMS

            width = max(map(len, ALGORITHMS))
            for name, spec in ALGORITHMS.items():
                typer.echo(f"{name.ljust(width)}  {spec.description}")
        elif what == "risks":
            from riskrl.risk._parse import RISK_FORM_DESCRIPTIONS, RISK_FORMS

            width = max(map(len, RISK_FORMS))
            for form in RISK_FORMS:
                typer.echo(f"{form.ljust(width)}  {RISK_FORM_DESCRIPTIONS[form]}")
            typer.echo("(your own measure: 'module:name:P1:...', a RiskMeasure subclass with "
                       "its own _spec_name in an importable module; help(riskrl.risk."
                       "RiskMeasure))")
        else:
            from riskrl.experiments.reproductions import (
                DESCRIPTIONS,
                REPRODUCTIONS,
                reproduction_available,
            )

            width = max(map(len, REPRODUCTIONS))
            for name in REPRODUCTIONS:
                state = "" if reproduction_available(name) else "  [not available yet]"
                typer.echo(f"{name.ljust(width)}  {DESCRIPTIONS.get(name, '')}{state}")


@app.command()
def demo(
    out: Annotated[Path | None, Opt("--out", help="Folder for the route picture "
                                    "(default: the current folder).")] = None,
) -> None:
    """Run a quick demo on an embedded default and print a readable result."""
    with _user_errors():
        from riskrl.experiments.demo import run_demo

        _check_out(out)
        run_demo(echo=typer.echo, out_dir=out)


def main() -> None:
    """The ``riskrl`` command: SIGTERM is handled as Ctrl-C (finished cells are merged and
    kept), and warnings print as one plain line."""
    import signal
    import warnings

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)
    warnings.formatwarning = _plain_warning
    app()


if __name__ == "__main__":
    main()
