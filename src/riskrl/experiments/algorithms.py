"""The algorithm registry of the experiment runner: names -> agents, and how to build them.

Every name maps to an agent class (``"module:Class"``, imported lazily) that subclasses
:class:`riskrl.agents._base.BaseAgent`. :func:`build_agent` builds the environment (or the
tabular model) and the agent of one grid cell from its ``env``, ``env_kwargs``, ``risk``,
``seed`` and ``algo_kwargs``, reading the agent's constructor signature:

- first parameter ``env``: the agent gets the Gymnasium env; ``model``: the
  :class:`riskrl.envs.tabular.TabularModel` (only with ``riskrl/TabularMDP-v0``);
- a ``risk`` parameter gets ``riskrl.risk.risk_measure(risk)``; otherwise an ``alpha``
  parameter gets the CVaR level of the risk string (``cvar:a`` -> a, ``mean`` -> 1);
  otherwise the risk string is only recorded (risk-neutral learners such as KOVI);
- an ``embedding`` parameter gets :func:`build_embedding` of ``algo_kwargs.embedding``
  (default: ``riskrl.preferences.visit_count_embedding(model)``);
- ``seed`` gets the cell's seed;
- an env-based agent with a ``horizon`` parameter (DeepPbRL, which sets its riskrl env's
  ``horizon`` to its own) gets an env built with that horizon, so that the runner evaluates
  the policy on the episode length it trained on;
- if ``learn`` takes a ``teacher``, a ``riskrl.preferences.BradleyTerryTeacher`` is built
  (see :func:`build_teacher`) with the agent's embedding, and by default the agent's own
  ``temperature`` and ``link`` (a well-specified preference model); ``teacher_kwargs``
  override them.

What the runner sets from the cell cannot also come from ``algo_kwargs`` (it is refused,
see :data:`RESERVED_ALGO_KWARGS`): ``seed`` (the cell's seed), ``risk`` and the ``alpha``
derived from it (the risk axis), and the ``objective`` of the algorithms whose objective
follows the risk string; otherwise ``results.parquet`` would record a risk or seed that the
agent did not use.

What the ``return`` columns measure (:func:`reward_source`, column ``reward`` of the result
tables): ``"teacher"`` for the agents that learn from a teacher's preferences (ra-pbrl,
pbop, icvar-rlhf): the teacher's trajectory reward r(xi) = <w*, phi(xi)>, the reward their
regret is measured in; ``"env"`` for the others: the sum of the env's rewards. With
``w_star = "rewards"`` (see :func:`build_teacher`) the two coincide.

Tabular models for ``riskrl/TabularMDP-v0`` come from ``env_kwargs``: ``model = "random"``
(``random_mdp(S, A, H, rng, **rest)``, drawn from the cell seed so that every algorithm and
alpha with the same seed faces the same model), ``"risky_shortcut"``,
``"du_lower_bound_chain"``; without ``model`` the env's default instance is used
(``risky_shortcut()``: 4 states, 2 actions, H = 3).

Seed streams of a cell with seed ``s`` (independent children of ``SeedSequence(s)``):
spawn key 0: the tabular model; 1: the teacher's noise; 2: a random ``w_star``; 3: the
evaluation episodes. The agent itself gets ``seed=s``.
"""

from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass
from typing import Any

import numpy as np

from riskrl.errors import InvalidParameterError, MissingDependencyError, unknown_name

__all__ = [
    "AlgorithmSpec",
    "ALGORITHMS",
    "TABULAR_ENV",
    "MODEL_GENERATORS",
    "register_algorithm",
    "get_algorithm",
    "load_agent_class",
    "build_env",
    "build_agent",
    "build_teacher",
    "build_embedding",
    "check_cells",
    "risk_alpha",
    "cell_rng",
    "agent_horizon",
    "cell_teacher",
    "reward_source",
    "teacher_score",
    "REWARD_SOURCES",
    "RESERVED_ALGO_KWARGS",
]

TABULAR_ENV = "riskrl/TabularMDP-v0"

#: ``env_kwargs["model"]`` -> generator function in :mod:`riskrl.envs.tabular`.
MODEL_GENERATORS = {
    "random": "random_mdp",
    "risky_shortcut": "risky_shortcut",
    "du_lower_bound_chain": "du_lower_bound_chain",
}

#: ``algo_kwargs["embedding"]`` -> factory in :mod:`riskrl.preferences`.
EMBEDDINGS = {
    "visit_count": "visit_count_embedding",
    "capped_visit": "capped_visit_embedding",
    "visited_indicator": "visited_indicator_embedding",
}

#: Stream indices under ``SeedSequence(seed)`` (see the module docstring).
STREAMS = {"model": 0, "teacher": 1, "w_star": 2, "evaluation": 3}

#: Values of the ``reward`` column: what a ``return`` measures (see the module docstring).
REWARD_SOURCES = {
    "teacher": "the simulated teacher's trajectory reward r(xi) = <w*, phi(xi)>",
    "env": "the sum of the env's rewards",
}

#: ``algo_kwargs`` keys the runner sets itself from the cell -> where to give them instead.
RESERVED_ALGO_KWARGS = {
    "seed": "the cell's seed: use --seed / config key 'seed'",
    "risk": "the cell's risk: use --risk / config key 'risk'",
    "alpha": "the CVaR level of the cell's risk: use --risk cvar:<alpha> (or mean) / config "
             "key 'risk'",
    "objective": "the cell's risk ('mean' -> mean, 'cvar:a' -> cvar): use --risk",
}


@dataclass(frozen=True)
class AlgorithmSpec:
    """One registered algorithm.

    Attributes
    ----------
    target : str
        ``"module:Class"`` of the agent class.
    description : str
        One line for ``riskrl list algos``.
    risk_neutral : bool
        The agent ignores the risk: a sweep runs it once per seed with ``risk = "mean"``
        instead of once per value of the risk axis.
    objective_from_risk : bool
        The agent's ``objective`` in {"cvar", "mean"} follows the risk string (``mean`` ->
        "mean", ``cvar:a`` -> "cvar" with ``alpha = a``).
    """

    target: str
    description: str = ""
    risk_neutral: bool = False
    objective_from_risk: bool = False


ALGORITHMS: dict[str, AlgorithmSpec] = {
    "ra-ucb": AlgorithmSpec("riskrl.agents.ra_ucb:RAUCB",
                            "RA-UCB, kernel risk-aware optimistic VI (Lam et al., ICLR 2023)"),
    "kovi": AlgorithmSpec("riskrl.agents.kovi:KOVI",
                          "KOVI, risk-neutral kernel optimistic VI (Yang et al., NeurIPS 2020)",
                          risk_neutral=True),
    "icvar-rm": AlgorithmSpec("riskrl.agents.icvar_rm:ICVaRRM",
                              "ICVaR-RM, tabular nested-CVaR UCB (Du et al., ICLR 2023)"),
    "ra-pbrl": AlgorithmSpec("riskrl.agents.ra_pbrl:RAPbRL",
                             "RA-PbRL, risk-aware preference-based RL (Zhao et al., NeurIPS 2024)"),
    "pbop": AlgorithmSpec("riskrl.agents.pbop:PbOP",
                          "PbOP, risk-neutral preference-based RL (Chen et al., ICML 2022)"),
    "icvar-rlhf": AlgorithmSpec("riskrl.agents.icvar_rlhf:ICVaRRLHF",
                                "ICVaR-RLHF-style baseline (Chen et al., ICLR 2024)"),
    "deep-pbrl": AlgorithmSpec("riskrl.agents.deep_pbrl:DeepPbRL",
                               "Deep CVaR preference-based RL (torch; RiskyHalfCheetah)",
                               objective_from_risk=True),
    "deep-pbrl-neutral": AlgorithmSpec("riskrl.agents.deep_pbrl:DeepPbRL",
                                       "Deep risk-neutral preference-based RL (baseline)",
                                       risk_neutral=True, objective_from_risk=True),
}


def register_algorithm(name: str, target: str, description: str = "",
                       overwrite: bool = False, risk_neutral: bool = False) -> None:
    """Register an agent class under ``name`` (e.g. a plugin or a test stand-in).

    A config may also name a class directly as ``algo = "package.module:Class"``; that form
    needs no registration and also works in spawned and Ray workers.
    """
    if not overwrite and name in ALGORITHMS:
        raise InvalidParameterError(f"Algorithm {name!r} is already registered.")
    if ":" not in target:
        raise InvalidParameterError(
            f"The 'target' of algorithm {name!r} must be 'module:Class'. Got {target!r}."
        )
    ALGORITHMS[name] = AlgorithmSpec(target, description, risk_neutral)


def get_algorithm(name: str) -> AlgorithmSpec:
    """The spec registered as ``name``; ``"module:Class"`` strings are accepted as is."""
    if name in ALGORITHMS:
        return ALGORITHMS[name]
    if isinstance(name, str) and ":" in name:
        return AlgorithmSpec(name, "user class")
    raise unknown_name("algorithm", name, ALGORITHMS)


def load_agent_class(name: str) -> type:
    """Import the agent class of algorithm ``name``, with a clear error if not available."""
    module, _, cls = get_algorithm(name).target.partition(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and (exc.name == module or module.startswith(exc.name + ".")):
            raise MissingDependencyError(
                f"Algorithm {name!r} is registered but its module {module!r} is not "
                "available in this installation."
            ) from exc
        raise MissingDependencyError(
            f"Algorithm {name!r} needs the missing package {exc.name!r} ({exc})."
        ) from exc
    try:
        return getattr(mod, cls)
    except AttributeError:
        raise MissingDependencyError(f"Module {module!r} has no class {cls!r}.") from None


def cell_rng(seed: int, stream: str) -> np.random.Generator:
    """Generator of one named stream of a cell: ``SeedSequence(seed, spawn_key=(i,))``."""
    return np.random.default_rng(np.random.SeedSequence(int(seed),
                                                        spawn_key=(STREAMS[stream],)))


def risk_alpha(risk: str, algo: str) -> float:
    """The CVaR level of a risk string for agents that take ``alpha`` (``mean`` -> 1)."""
    from riskrl.risk import CVaR, Expectation, risk_measure

    rho = risk_measure(risk)
    if isinstance(rho, CVaR):
        return float(rho.alpha)
    if isinstance(rho, Expectation):
        return 1.0
    raise InvalidParameterError(
        f"Algorithm {algo!r} takes its objective as a CVaR level (the one it optimises, or "
        f"for a risk-neutral baseline the one its regret is measured in): its 'risk' must be "
        f"'cvar:<alpha>' or 'mean'. Got {risk!r} instead."
    )


def _call_with_known(fn: Any, args: tuple, kwargs: dict[str, Any], what: str,
                     set_here: tuple[str, ...] = (), also: tuple[str, ...] = ()) -> Any:
    """``fn(*args, **kwargs)``, refusing unknown keyword names; the valid ones listed leave
    out those the caller sets itself (``set_here``: the runner's seed, risk, ...) and add
    those it reads before the call (``also``: the teacher's w_star)."""
    params = inspect.signature(fn).parameters
    if not any(p.kind == p.VAR_KEYWORD for p in params.values()):
        positional = [p for p in params if p != "self"][: len(args)]
        for key in kwargs:
            if key not in params or key in positional:
                raise unknown_name(f"argument of {what}", key,
                                   [*(p for p in params
                                      if p not in ("rng", "self", *positional, *set_here)),
                                    *also])
    return fn(*args, **kwargs)


def build_env(env_id: str, env_kwargs: dict[str, Any] | None, seed: int,
              horizon: Any = None) -> tuple[Any, Any]:
    """Build the Gymnasium env of a cell, and its tabular model (or None).

    Parameters
    ----------
    env_id : str
    env_kwargs : dict or None
    seed : int
        The cell's seed (the tabular model is drawn from it).
    horizon : int or None, default=None
        The horizon of an agent that sets its env's (:func:`agent_horizon`): given to a
        riskrl env that takes a ``horizon``. An ``env_kwargs.horizon`` that differs is an
        error (the agent would train and be evaluated on another length than it says).

    Returns
    -------
    env : gymnasium.Env
    model : riskrl.envs.tabular.TabularModel or None
    """
    import gymnasium

    import riskrl.envs  # noqa: F401  (registers the riskrl/ ids)

    kwargs = dict(env_kwargs or {})
    if env_id == TABULAR_ENV:
        model = build_model(kwargs, seed)
        env = gymnasium.make(env_id, model=model) if model is not None else gymnasium.make(env_id)
        return env, env.unwrapped.model
    if not env_is_registered(env_id):
        from riskrl.envs import ENV_IDS

        raise unknown_name("environment", env_id, ENV_IDS)
    if horizon is not None and _env_takes_horizon(env_id):
        if "horizon" in kwargs and kwargs["horizon"] != horizon:
            raise InvalidParameterError(
                f"env_kwargs.horizon = {kwargs['horizon']!r} but the agent runs {env_id!r} "
                f"with its own horizon {horizon!r} (algo_kwargs.horizon or its default): give "
                f"the episode length as algo_kwargs.horizon = {kwargs['horizon']!r} instead."
            )
        kwargs["horizon"] = horizon
    _check_env_kwargs(env_id, kwargs)
    return gymnasium.make(env_id, **kwargs), None


def _check_env_kwargs(env_id: str, kwargs: dict[str, Any]) -> None:
    """Unknown env arguments named with a "did you mean" (Gymnasium's own error names the
    constructor only), when the env's entry point is a class without ``**kwargs``."""
    import gymnasium

    spec = gymnasium.registry.get(_split_env_id(env_id)[1])
    entry = getattr(spec, "entry_point", None)
    try:
        if isinstance(entry, str):
            module, _, attr = entry.partition(":")
            entry = getattr(importlib.import_module(module), attr)
        params = inspect.signature(entry).parameters
    except (ImportError, AttributeError, TypeError, ValueError):
        return  # (not inspectable: Gymnasium reports it)
    if any(p.kind == p.VAR_KEYWORD for p in params.values()):
        return
    for key in kwargs:
        if key not in params:
            raise unknown_name(f"argument of environment {env_id!r} (env_kwargs)", key,
                               [p for p in params if p != "self"])


def env_is_registered(env_id: str) -> bool:
    """Whether ``env_id`` is a registered Gymnasium id, after importing ``module`` for
    Gymnasium's ``"module:EnvName-v0"`` form (the module registers the user's own env; it
    must be importable, e.g. on ``PYTHONPATH``, in the sweep's worker processes too).

    Raises
    ------
    riskrl.errors.InvalidParameterError
        When the module of a ``"module:..."`` id cannot be imported.
    """
    import gymnasium

    module, name = _split_env_id(env_id)
    if module:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise InvalidParameterError(
                f"Environment {env_id!r}: its module {module!r} could not be imported ({exc}). "
                "Put the module on PYTHONPATH (the sweep's workers import it too).") from None
    return name in gymnasium.registry


def _split_env_id(env_id: str) -> tuple[str, str]:
    """``("module", "EnvName-v0")`` for Gymnasium's ``"module:EnvName-v0"``, else ``("",
    env_id)``: the module to import and the registry key."""
    module, sep, name = str(env_id).rpartition(":")
    return (module, name) if sep and module else ("", str(env_id))


def _env_takes_horizon(env_id: str) -> bool:
    """Whether ``env_id`` is a riskrl env whose constructor takes a ``horizon``."""
    from riskrl.envs import ENV_IDS

    if env_id not in ENV_IDS or env_id == TABULAR_ENV:
        return False
    module, _, cls = ENV_IDS[env_id].partition(":")
    env_cls = getattr(importlib.import_module(module), cls)
    return "horizon" in inspect.signature(env_cls.__init__).parameters


def agent_horizon(cls: type, algo_kwargs: dict[str, Any] | None) -> Any:
    """The episode length an env-based agent imposes on its env, or None.

    That is the ``horizon`` argument (``algo_kwargs.horizon``, else its default) of an agent
    class that declares ``sets_env_horizon = True``, whose first parameter is the env (not
    ``model``) and that takes a ``horizon``: DeepPbRL runs its envs for ``self.horizon``
    steps (riskrl envs get it as their ``horizon``; evaluations stop there on any env).
    """
    if not getattr(cls, "sets_env_horizon", False):  # opt-in (a plug-in's own 'horizon'
        return None                                    # may mean something else)
    params = inspect.signature(cls.__init__).parameters
    names = [p for p in params if p != "self"]
    if not names or names[0] == "model" or "horizon" not in params:
        return None
    default = params["horizon"].default
    value = (algo_kwargs or {}).get("horizon", default)
    return None if value is inspect.Parameter.empty else value


def build_model(kwargs: dict[str, Any], seed: int) -> Any:
    """The tabular model described by ``env_kwargs`` (None: the env's default instance)."""
    kwargs = dict(kwargs)
    kind = kwargs.pop("model", None)
    if kind is None:
        if kwargs:
            raise InvalidParameterError(
                f"env_kwargs {sorted(kwargs)} for {TABULAR_ENV} need a generator: add "
                f"model = one of {sorted(MODEL_GENERATORS)}."
            )
        return None
    if kind not in MODEL_GENERATORS:
        raise unknown_name("tabular model generator (env_kwargs.model)", kind, MODEL_GENERATORS)
    from riskrl.envs import tabular

    gen = getattr(tabular, MODEL_GENERATORS[kind])
    params = inspect.signature(gen).parameters
    if "rng" in params:
        kwargs["rng"] = cell_rng(seed, "model")
    return _call_with_known(gen, (), kwargs, f"{MODEL_GENERATORS[kind]}")


def build_embedding(model: Any, spec: Any) -> Any:
    """A trajectory embedding from ``algo_kwargs.embedding``.

    ``None`` or ``"visit_count"``: :func:`riskrl.preferences.visit_count_embedding`;
    ``"capped_visit"``, ``"visited_indicator"``: the non-additive ones; a table
    ``{kind = "capped_visit", cap = 2, over = "state", per_step = false}`` passes arguments.
    An embedding object is returned as is.
    """
    from riskrl import preferences

    if spec is None:
        spec = "visit_count"
    if isinstance(spec, str):
        spec = {"kind": spec}
    if not isinstance(spec, dict):
        return spec
    spec = dict(spec)
    kind = spec.pop("kind", "visit_count")
    if kind not in EMBEDDINGS:
        raise unknown_name("embedding (algo_kwargs.embedding)", kind, EMBEDDINGS)
    return _call_with_known(getattr(preferences, EMBEDDINGS[kind]), (model,), spec,
                            EMBEDDINGS[kind])


def _reward_weights(model: Any, embedding: Any) -> np.ndarray | None:
    """The model's rewards as weights of ``embedding``, if then <w, phi(xi)> is the return.

    That needs an additive embedding (``is_additive``: visit counts, whose
    <w, phi(xi)> = sum_h w[cell_h]) over (s, a) cells whose layout fits the rewards: per-step
    counts (dim H*S*A) or, on a stationary model, counts over (s, a) (dim S*A). A
    non-additive embedding (capped counts, the visited indicator) pays a cell once however
    often it is visited: no weights make <w, phi> the model's return, so None.
    """
    if not getattr(embedding, "is_additive", False):
        return None
    if getattr(embedding, "over", "state_action") != "state_action":
        return None
    dim = int(embedding.dim)
    R = np.asarray(model.R, dtype=np.float64)  # (H, S, A); cell index s * A + a (+ h * S * A)
    if dim == R.size:
        return R.ravel()
    if dim == R[0].size and getattr(model, "is_stationary", False):
        return R[0].ravel()
    return None


def build_teacher(model: Any, embedding: Any, seed: int,
                  teacher_kwargs: dict[str, Any] | None) -> Any:
    """The simulated preference teacher of a PbRL cell.

    ``teacher_kwargs`` go to ``BradleyTerryTeacher`` except ``w_star``, the true weights of
    r(xi) = <w_star, phi(xi)>:

    - ``"rewards"``: the model's rewards, when they make r(xi) the model's own return: an
      additive embedding (``embedding.is_additive``, visit counts) over (s, a) cells whose
      layout fits them (counts on a stationary model, dim S*A, or per-step counts, dim
      H*S*A); then the per-step planners' optima apply. Otherwise an error;
    - ``"random"``: ``U[0, 1]^dim`` drawn from the cell seed (stream ``w_star``);
    - ``"auto"`` (default): ``"rewards"`` where they fit, else ``"random"`` (so a
      non-stationary model with S*A counts, or any non-additive embedding such as
      ``"visited_indicator"``, gets random weights unrelated to the model's rewards);
    - a list of ``dim`` floats.
    """
    from riskrl.preferences import BradleyTerryTeacher

    kwargs = dict(teacher_kwargs or {})
    spec = kwargs.pop("w_star", "auto")
    dim = int(embedding.dim)
    rewards = _reward_weights(model, embedding)
    if isinstance(spec, str) and spec in ("rewards", "auto") and rewards is not None:
        w_star = rewards
    elif isinstance(spec, str) and spec == "rewards":
        additive = bool(getattr(embedding, "is_additive", False))
        why = (f"a non-additive embedding ({type(embedding).__name__}) pays a cell once "
               "however often it is visited" if not additive else
               f"this embedding has dim {dim} and the model is "
               f"{'' if getattr(model, 'is_stationary', False) else 'not '}stationary")
        raise InvalidParameterError(
            f"teacher_kwargs.w_star = 'rewards' needs an additive embedding whose cells match "
            f"the model's rewards (visit counts over (s, a) of a stationary model, dim S*A, or "
            f"per-step counts, dim H*S*A), so that r(xi) is the model's return; {why}. Use "
            f"w_star = 'random', give the weights, or (random_mdp) set env_kwargs.stationary "
            f"= true."
        )
    elif isinstance(spec, str) and spec in ("random", "auto"):
        w_star = cell_rng(seed, "w_star").uniform(0.0, 1.0, size=dim)
    elif isinstance(spec, list):
        w_star = np.asarray(spec, dtype=np.float64)
    else:
        raise InvalidParameterError(
            f"teacher_kwargs.w_star must be 'auto', 'rewards', 'random' or a list of {dim} floats. "
            f"Got {spec!r} instead."
        )
    kwargs.setdefault("rng", cell_rng(seed, "teacher"))
    return _call_with_known(BradleyTerryTeacher, (w_star, embedding), kwargs,
                            "BradleyTerryTeacher", also=("w_star",))


def build_agent(cell: dict[str, Any]) -> tuple[Any, Any, dict[str, Any]]:
    """Build the env and the agent of a cell, and the extra arguments of its ``learn``.

    Parameters
    ----------
    cell : dict
        A resolved grid cell (:func:`riskrl.experiments.config.expand_grid`): scalar
        ``algo``, ``env``, ``risk``, ``seed`` and the ``env_kwargs``, ``algo_kwargs``,
        ``teacher_kwargs`` tables.

    Returns
    -------
    env : gymnasium.Env
    agent : BaseAgent
    learn_kwargs : dict
        ``teacher`` where the agent's ``learn`` takes one.
    """
    name, seed = cell["algo"], int(cell["seed"])
    cls = load_agent_class(name)
    params = inspect.signature(cls.__init__).parameters
    names = [p for p in params if p != "self"]
    kwargs = dict(cell.get("algo_kwargs") or {})
    user_keys = set(kwargs)
    _check_reserved(name, cls, kwargs)
    check_env_id = getattr(cls, "check_env_id", None)  # (an agent's own refusal by env id,
    if callable(check_env_id):                          # before the env and its kwargs)
        check_env_id(cell["env"])
    env, model = build_env(cell["env"], cell.get("env_kwargs"), seed,
                           horizon=agent_horizon(cls, kwargs))
    first = names[0] if names else None
    if first == "model":
        if model is None:
            raise InvalidParameterError(
                f"Algorithm {name!r} learns on a tabular model: its env must be "
                f"{TABULAR_ENV!r}. Got {cell['env']!r} instead."
            )
        args: tuple = (model,)
    else:
        args = (env,)
    spec = get_algorithm(name)
    if spec.objective_from_risk and "objective" not in kwargs:
        alpha = risk_alpha(cell["risk"], name)
        kwargs["objective"] = "mean" if alpha == 1.0 else "cvar"
    if "risk" in params and "risk" not in kwargs:
        from riskrl.risk import risk_measure

        kwargs["risk"] = risk_measure(cell["risk"])
    elif "alpha" in params and "alpha" not in kwargs:
        kwargs["alpha"] = risk_alpha(cell["risk"], name)
    if "embedding" in params and model is not None:
        kwargs["embedding"] = build_embedding(model, kwargs.get("embedding"))
    if "seed" in params:
        kwargs["seed"] = seed
    set_here = tuple(k for k in ("seed", "risk", "alpha", "objective")
                     if k in kwargs and k not in user_keys)
    try:
        agent = _call_with_known(cls, args, kwargs, f"algorithm {name!r} ({cls.__name__})",
                                 set_here)
        learn_kwargs: dict[str, Any] = {}
        if "teacher" in inspect.signature(agent.learn).parameters:
            learn_kwargs["teacher"] = cell_teacher(cell, agent, model)
    except BaseException:
        env.close()
        raise
    return env, agent, learn_kwargs


def _check_reserved(name: str, cls: type, kwargs: dict[str, Any]) -> None:
    """Refuse ``algo_kwargs`` that would override what the runner sets from the cell."""
    params = inspect.signature(cls.__init__).parameters
    set_by_runner = {"seed": "seed" in params, "risk": "risk" in params,
                     "alpha": "alpha" in params and "risk" not in params,
                     "objective": get_algorithm(name).objective_from_risk}
    for key, reserved in set_by_runner.items():
        if reserved and key in kwargs:
            raise InvalidParameterError(
                f"algo_kwargs.{key} = {kwargs[key]!r} cannot be given to algorithm {name!r}: "
                f"the runner sets {key!r} from {RESERVED_ALGO_KWARGS[key]}."
            )


def cell_teacher(cell: dict[str, Any], agent: Any, model: Any) -> Any:
    """The simulated teacher of a cell whose agent learns from preferences.

    Built from the cell's seed and ``teacher_kwargs`` with the agent's embedding (and by
    default its ``temperature`` and ``link``): the same teacher, hence the same w*, for the
    agent that learned and for the one loaded back by ``riskrl evaluate``.
    """
    embedding = getattr(agent, "embedding", None)
    if embedding is None:
        embedding = build_embedding(model, None)
    teacher_kwargs = dict(cell.get("teacher_kwargs") or {})
    for key in ("temperature", "link"):  # well-specified by default: the agent's model
        if key not in teacher_kwargs and isinstance(getattr(agent, key, None), str | float
                                                    | int):
            teacher_kwargs[key] = getattr(agent, key)
    return build_teacher(model, embedding, int(cell["seed"]), teacher_kwargs)


def reward_source(algo: str, unknown: Any = ...) -> Any:
    """``"teacher"`` if algorithm ``algo`` learns from a teacher (its ``learn`` takes one),
    else ``"env"``: what its ``return`` columns measure (:data:`REWARD_SOURCES`). If the
    class cannot be loaded, the error, or ``unknown`` where one is given."""
    try:
        cls = load_agent_class(algo)
    except (ImportError, ValueError, TypeError):
        if unknown is ...:
            raise
        return unknown
    return "teacher" if "teacher" in inspect.signature(cls.learn).parameters else "env"


def teacher_score(teacher: Any) -> Any:
    """``trajectory_score`` for :func:`riskrl.experiments.evaluation.evaluate_policy` that
    scores a tabular episode by the teacher's trajectory reward r(xi) = <w*, phi(xi)>."""
    def score(states: np.ndarray, actions: np.ndarray) -> float:
        return float(teacher.reward((np.asarray(states, dtype=np.int64),
                                     np.asarray(actions, dtype=np.int64))))

    return score


def check_cells(cells: list[dict[str, Any]], source: str = "config") -> None:
    """Build (without learning) one agent per distinct setting of ``cells`` and validate it.

    Catches, before a sweep starts, what would otherwise fail in every worker: an agent
    module that is not installed, an unknown or invalid ``algo_kwargs`` entry, one the
    runner sets itself (``seed``, ``risk``, ``alpha``, ``objective``:
    :data:`RESERVED_ALGO_KWARGS`), an algorithm run on an env it cannot use, a bad
    ``env_kwargs`` / ``teacher_kwargs``. Cells differing only in ``seed`` or ``episodes``
    are checked once.

    Raises
    ------
    riskrl.experiments.config.ConfigError
        Naming the cell's algorithm and env and the underlying problem.
    """
    import json

    from riskrl.experiments.config import ConfigError

    # (an algorithm that cannot be loaded counts as a teacher's: its error comes below)
    with_teacher = [reward_source(c["algo"], unknown="teacher") == "teacher" for c in cells]
    if any(cell.get("teacher_kwargs") for cell in cells) and not any(with_teacher):
        algos = sorted({str(cell["algo"]) for cell in cells})
        raise ConfigError(
            f"{source}: teacher_kwargs are given but no algorithm of the grid ({', '.join(algos)}) "
            "learns from a preference teacher (ra-pbrl, pbop, icvar-rlhf): they would be "
            "ignored. Remove them, or add such an algorithm.")
    seen: set[str] = set()
    for cell in cells:
        key = json.dumps([cell[k] for k in ("algo", "env", "risk", "env_kwargs", "algo_kwargs",
                                            "teacher_kwargs")], sort_keys=True, default=str)
        if key in seen:
            continue
        seen.add(key)
        try:
            env, agent, _ = build_agent(cell)
            try:
                validate = getattr(agent, "_validate_params", None)
                if callable(validate):
                    validate()
            finally:
                env.close()
        except (ValueError, TypeError, ImportError) as exc:
            hint = ""
            if "argument of algorithm" in str(exc):
                hint = (f" Arguments that only some algorithms take go in [algo_kwargs."
                        f"{cell['algo']}] (or --algo-kwargs '{{\"{cell['algo']}\": {{...}}}}').")
            raise ConfigError(
                f"{source}: algo {cell['algo']!r} on env {cell['env']!r} (risk "
                f"{cell['risk']!r}): {exc}{hint}"
            ) from None
