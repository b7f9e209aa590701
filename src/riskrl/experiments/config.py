"""Run and sweep configs: TOML files whose keys are the ``riskrl run`` flag names.

A config is a flat TOML table; a list value of a *grid key* is an axis of the grid, every
other value is shared by all cells::

    algo = ["ra-pbrl", "pbop"]          # grid axis
    env = "riskrl/TabularMDP-v0"
    risk = ["cvar:0.1", "cvar:0.4"]     # grid axis
    seed = [0, 1]                       # grid axis (or n_seeds = 10, root_seed = 0)
    episodes = 200
    eval_episodes = 0
    [env_kwargs]                        # passed to the env / model generator
    model = "random"
    S = 4
    A = 3
    H = 6
    [algo_kwargs]                       # shared by all algorithms ...
    delta = 0.1
    [algo_kwargs.ra-pbrl]               # ... or for one of them
    objective = "static"
    [teacher_kwargs]                    # the simulated preference teacher (PbRL algorithms)
    temperature = 1.0

Keys may be written with ``-`` or ``_``. Grid keys: ``algo``, ``env``, ``risk``,
``episodes``, ``seed``; the grid is their Cartesian product in that order (seed fastest).
Seeds come either from the explicit ``seed`` axis (used as given: the agent's ``seed`` and
the root of the cell's streams) or from ``n_seeds`` children of ``SeedSequence(root_seed)``
(child ``i``'s first 32-bit word); the two are exclusive. Unknown keys, wrong types, unknown
algorithms, environments or risk strings are errors naming the key (with "did you mean"),
and so is a null (``None``) inside a kwargs table: TOML has no null, so leave the key out to
get the default.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import os
import tomllib
from numbers import Integral
from pathlib import Path
from typing import Any

import numpy as np

from riskrl.errors import InvalidParameterError, did_you_mean

__all__ = [
    "GRID_KEYS",
    "CONFIG_KEYS",
    "load_config",
    "resolve_config",
    "expand_grid",
    "cell_id",
    "dump_config",
    "ConfigError",
]

GRID_KEYS = ("algo", "env", "risk", "episodes", "seed")

#: key -> (description of the rule, default); ``...`` marks a required key.
CONFIG_KEYS: dict[str, tuple[str, Any]] = {
    "algo": ("an algorithm name (riskrl list algos) or a list of them", ...),
    "env": ("an environment id (riskrl list envs) or a list of them", ...),
    "risk": ("a risk string such as 'cvar:0.1' (riskrl list risks) or a list of them",
             "cvar:0.1"),
    "episodes": ("an int >= 1 or a list of them", 100),
    "seed": ("an int in [0, 2**63) or a list of them", None),
    "n_seeds": ("an int >= 1 (seeds spawned from root_seed; exclusive with seed)", None),
    "root_seed": ("an int >= 0", 0),
    "eval_episodes": ("an int >= 0 (evaluation episodes of the learned policy per cell)", 0),
    "save_agent": ("a bool (save each learned agent in the run dir)", True),
    "env_kwargs": ("a table", {}),
    "algo_kwargs": ("a table (per-algorithm sub-tables allowed)", {}),
    "teacher_kwargs": ("a table", {}),
}


class ConfigError(InvalidParameterError):
    """A run or sweep config is invalid (the message names the key)."""


def _int(value: Any, lo: int, hi: int | None = None) -> bool:
    """An int (not a bool) in [lo, hi)."""
    return (isinstance(value, Integral | np.integer) and not isinstance(value, bool)
            and value >= lo and (hi is None or value < hi))


SEED_BOUND = 2 ** 63
"""Seeds are stored as int64 in the result tables, so they must be below 2**63."""


def _fail(source: str, key: str, value: Any) -> ConfigError:
    rule = CONFIG_KEYS[key][0]
    return ConfigError(f"{source}: key {key!r} must be {rule}. Got {value!r} instead.")


def load_config(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate a TOML config; returns the resolved config (see resolve_config)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"Config file {str(path)!r} does not exist.")
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc}).") from None
    return resolve_config(raw, source=str(path))


def _normalise_keys(raw: dict[str, Any], source: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in raw.items():
        k = str(key).replace("-", "_")
        if k not in CONFIG_KEYS:
            hint = did_you_mean(k, CONFIG_KEYS)
            cli = " (it is a command-line option, not a config key)" if k in {
                "out", "backend", "workers", "address", "force", "quiet", "max_retries"} else ""
            raise ConfigError(
                f"{source}: unknown key {key!r}{cli}.{hint} Valid keys are: "
                f"{', '.join(CONFIG_KEYS)}."
            )
        if k in out:
            raise ConfigError(f"{source}: key {k!r} is given twice.")
        out[k] = value
    return out


def _axis(cfg: dict[str, Any], key: str, source: str, check: Any) -> list:
    value = cfg[key]
    values = value if isinstance(value, list) else [value]
    if not values or not all(check(v) for v in values):
        raise _fail(source, key, value)
    if len(set(map(str, values))) != len(values):
        raise ConfigError(f"{source}: key {key!r} lists a value twice: {value!r}.")
    return values


def _no_equivalent_risks(risks: list[str], source: str) -> None:
    """Refuse two risk strings of the same measure ("cvar:0.1", "CVaR:0.10"): they would be
    two cells (two ids) of the same runs."""
    from riskrl.risk import risk_measure

    seen: dict[Any, str] = {}
    values: list[tuple[np.ndarray, str, Any]] = []
    values_in, weights_in = _probe_distributions()
    for risk in risks:
        try:
            rho = risk_measure(risk)
        except (ValueError, TypeError):
            continue  # (reported by _check_risk)
        if rho in seen:
            raise ConfigError(f"{source}: key 'risk' lists the same measure twice: "
                              f"{seen[rho]!r} and {risk!r} are both {rho!r}.")
        seen[rho] = risk
        try:  # equal objects aside, the same function: 'mean' and 'cvar:1'
            with np.errstate(all="ignore"):
                v = np.asarray(rho(values_in, weights=weights_in), dtype=np.float64)
        except Exception:  # noqa: BLE001 - a measure of one's own that cannot take the probe
            continue
        for other, name, other_rho in values:
            if np.isfinite(v).all() and np.allclose(v, other, rtol=1e-13, atol=1e-13):
                raise ConfigError(
                    f"{source}: key 'risk' lists the same measure twice: {name!r} and {risk!r} "
                    f"({other_rho!r} and {rho!r}) cannot be told apart (they agree to 1e-13 on "
                    "every test distribution), so they would be two cells of the same runs. "
                    "Keep one of them.")
        values.append((v, risk, rho))


def _probe_distributions() -> tuple[np.ndarray, np.ndarray]:
    """Weighted distributions that tell measures apart: 8 atoms, weights from a sparse
    Dirichlet and some tiny (1e-15: CVaR at a tiny alpha is not the minimum there)."""
    rng = np.random.default_rng(20261215)
    values = rng.normal(size=(48, 8))
    weights = rng.dirichlet(np.full(8, 0.3), size=48)
    weights[:8, 0] = 1e-15
    weights /= weights.sum(axis=1, keepdims=True)
    return values, weights


def resolve_config(raw: dict[str, Any], source: str = "config") -> dict[str, Any]:
    """Validate a config mapping and fill defaults: grid keys become lists, seeds resolved.

    Parameters
    ----------
    raw : dict
        Keys are ``riskrl run`` flag names (``-`` or ``_``); see the module docstring.
    source : str
        Named in error messages (the file path).

    Returns
    -------
    config : dict
        Every key of :data:`CONFIG_KEYS`; grid keys as lists; ``seed`` the resolved seeds.

    Raises
    ------
    ConfigError
        Naming the bad key, the rule and the value.
    """
    from riskrl.experiments.algorithms import get_algorithm

    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: a config must be a table of keys. Got {raw!r}.")
    cfg = _normalise_keys(raw, source)
    for key, (_, default) in CONFIG_KEYS.items():
        if key not in cfg or cfg[key] is None:
            if default is ...:
                raise ConfigError(f"{source}: missing required key {key!r} "
                                  f"({CONFIG_KEYS[key][0]}).")
            cfg[key] = copy.deepcopy(default)
    out: dict[str, Any] = {}
    out["algo"] = _axis(cfg, "algo", source, lambda v: isinstance(v, str) and v)
    for name in out["algo"]:
        try:
            get_algorithm(name)
        except InvalidParameterError as exc:
            raise ConfigError(f"{source}: key 'algo': {exc}") from None
    out["env"] = _axis(cfg, "env", source, lambda v: isinstance(v, str) and v)
    for env_id in out["env"]:
        _check_env(env_id, source)
    out["risk"] = _axis(cfg, "risk", source, lambda v: isinstance(v, str) and v)
    for risk in out["risk"]:
        _check_risk(risk, source)
    _no_equivalent_risks(out["risk"], source)
    out["episodes"] = _axis(cfg, "episodes", source, lambda v: _int(v, 1))
    if not _int(cfg["root_seed"], 0):
        raise _fail(source, "root_seed", cfg["root_seed"])
    out["root_seed"] = int(cfg["root_seed"])
    if cfg["n_seeds"] is not None:
        if not _int(cfg["n_seeds"], 1):
            raise _fail(source, "n_seeds", cfg["n_seeds"])
        out["n_seeds"] = int(cfg["n_seeds"])
        children = np.random.SeedSequence(out["root_seed"]).spawn(out["n_seeds"])
        out["seed"] = [int(c.generate_state(1, dtype=np.uint32)[0]) for c in children]
        # a saved config.toml holds both; accept it when the seeds are the spawned ones
        if cfg["seed"] is not None and cfg["seed"] != out["seed"]:
            raise ConfigError(f"{source}: give either 'seed' or 'n_seeds', not both.")
    else:
        if out["root_seed"] != 0:  # (the CLI refuses --root-seed without --n-seeds too)
            raise ConfigError(f"{source}: key 'root_seed' is the root of 'n_seeds' seeds; "
                              "without 'n_seeds' it would be ignored. Give 'n_seeds' or "
                              "leave 'root_seed' out.")
        seeds = cfg["seed"] if cfg["seed"] is not None else 0
        out["seed"] = [int(s) for s in _axis({"seed": seeds}, "seed", source,
                                             lambda v: _int(v, 0, SEED_BOUND))]
    if not _int(cfg["eval_episodes"], 0):
        raise _fail(source, "eval_episodes", cfg["eval_episodes"])
    out["eval_episodes"] = int(cfg["eval_episodes"])
    if not isinstance(cfg["save_agent"], bool):
        raise _fail(source, "save_agent", cfg["save_agent"])
    out["save_agent"] = cfg["save_agent"]
    for key in ("env_kwargs", "algo_kwargs", "teacher_kwargs"):
        if not isinstance(cfg[key], dict):
            raise _fail(source, key, cfg[key])
        _check_no_null(cfg[key], key, source)
        out[key] = copy.deepcopy(cfg[key])
    from riskrl.experiments.algorithms import ALGORITHMS

    for name, sub in out["algo_kwargs"].items():
        # a sub-table named after an algorithm holds its own arguments; any other table is a
        # table-valued argument shared by all (e.g. embedding = {kind = "capped_visit"})
        if isinstance(sub, dict) and name in ALGORITHMS and name not in out["algo"]:
            hint = did_you_mean(name, out["algo"])
            raise ConfigError(
                f"{source}: [algo_kwargs.{name}] names an algorithm that is not in 'algo' "
                f"{out['algo']}.{hint}"
            )
    return out


def _check_no_null(value: Any, where: str, source: str) -> None:
    """Refuse a None anywhere in a kwargs table: config.toml could not hold it."""
    if isinstance(value, dict):
        children = [(f"{where}.{k}", v) for k, v in value.items()]
    elif isinstance(value, list):
        children = [(f"{where}[{i}]", v) for i, v in enumerate(value)]
    else:
        return
    for inner, v in children:
        if v is None:
            raise ConfigError(
                f"{source}: key {inner!r} is null, which TOML (config.toml) cannot hold. "
                "Leave the key out to use its default, or give a value."
            )
        _check_no_null(v, inner, source)


def _check_env(env_id: str, source: str) -> None:
    import riskrl.envs
    from riskrl.errors import unknown_name
    from riskrl.experiments.algorithms import env_is_registered

    try:
        registered = env_is_registered(env_id)
    except ValueError as exc:
        raise ConfigError(f"{source}: key 'env': {exc}") from None
    if not registered:
        import gymnasium

        from riskrl.errors import did_you_mean
        from riskrl.experiments.algorithms import _split_env_id

        module, name = _split_env_id(env_id)
        if module:  # the module imported, but registered no such id
            def origin(entry: Any) -> str:  # the module of a 'mod:Class' string or a class
                return (entry.partition(":")[0] if isinstance(entry, str)
                        else str(getattr(entry, "__module__", "")))

            own = sorted(k for k, spec in gymnasium.registry.items()
                         if origin(spec.entry_point) == module
                         or origin(spec.entry_point).startswith(module + "."))
            raise ConfigError(
                f"{source}: key 'env': module {module!r} was imported but registers no "
                f"environment {name!r}.{did_you_mean(name, own)}"
                + (f" It registers: {', '.join(own)}." if own else ""))
        exc = unknown_name("environment", env_id, riskrl.envs.ENV_IDS)
        raise ConfigError(f"{source}: key 'env': {exc} (or any registered Gymnasium id, or "
                          "'module:EnvName-v0' for an env that module registers)")


def _check_risk(risk: str, source: str) -> None:
    from riskrl.risk import risk_measure

    try:
        risk_measure(risk)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{source}: key 'risk': {exc}") from None


def algo_kwargs_for(config: dict[str, Any], algo: str) -> dict[str, Any]:
    """Shared ``algo_kwargs`` merged with the ``[algo_kwargs.<algo>]`` sub-table."""
    table = config.get("algo_kwargs") or {}
    shared = {k: v for k, v in table.items() if not isinstance(v, dict) or k not in
              config["algo"]}
    own = table.get(algo) if isinstance(table.get(algo), dict) else {}
    return {**shared, **own}


def expand_grid(config: dict[str, Any]) -> list[dict[str, Any]]:
    """The cells of a resolved config, in grid order (``algo, env, risk, episodes, seed``).

    A risk-neutral algorithm (``AlgorithmSpec.risk_neutral``, e.g. KOVI) gets one cell per
    seed with ``risk = "mean"`` rather than identical copies for every risk value.

    Each cell has scalar grid values, the shared scalars, its ``algo_kwargs`` (shared merged
    with the algorithm's own), ``grid_axes`` (the grid keys with more than one value) and
    ``cell_id`` (a hash of its content, see :func:`cell_id`).
    """
    from riskrl.experiments.algorithms import get_algorithm

    axes = [config[k] for k in GRID_KEYS]
    varying = [k for k in GRID_KEYS if len(config[k]) > 1]
    cells: list[dict[str, Any]] = []
    seen: set[str] = set()
    for values in itertools.product(*axes):
        cell: dict[str, Any] = dict(zip(GRID_KEYS, values))
        if get_algorithm(cell["algo"]).risk_neutral:
            cell["risk"] = "mean"  # one run per seed, not one per risk value
        cell["eval_episodes"] = config["eval_episodes"]
        cell["save_agent"] = config["save_agent"]
        cell["env_kwargs"] = copy.deepcopy(config["env_kwargs"])
        cell["algo_kwargs"] = algo_kwargs_for(config, cell["algo"])
        cell["teacher_kwargs"] = copy.deepcopy(config["teacher_kwargs"])
        cell["cell_id"] = cell_id(cell)
        if cell["cell_id"] in seen:
            continue
        seen.add(cell["cell_id"])
        cell["grid_axes"] = varying
        cell["index"] = len(cells)
        cells.append(cell)
    return cells


_ID_KEYS = ("algo", "env", "risk", "episodes", "seed", "eval_episodes", "env_kwargs",
            "algo_kwargs", "teacher_kwargs")


def cell_id(cell: dict[str, Any]) -> str:
    """A 16-hex-digit hash of what determines a cell's numbers (not where it is stored)."""
    content = {k: cell[k] for k in _ID_KEYS}
    text = json.dumps(content, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def dump_config(config: dict[str, Any]) -> str:
    """The resolved config as TOML text (the run dir's ``config.toml``)."""
    import tomli_w

    return tomli_w.dumps({k: v for k, v in config.items() if v is not None})
