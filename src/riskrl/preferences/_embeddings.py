"""Trajectories and trajectory embeddings phi(xi) of RA-PbRL's trajectory reward <w, phi(xi)>.

Trajectory format
-----------------
A trajectory of a horizon-H tabular episode is :class:`Trajectory`: ``states`` an int array of
shape (H + 1,) (``states[0]`` the start state, ``states[H]`` the state after the last action)
and ``actions`` an int array of shape (H,). Steps are 0-based: ``actions[h]`` is taken in
``states[h]`` at step h. Embeddings also accept a ``(states, actions)`` tuple or a mapping with
those two keys. As in the paper (xi = (s_1, a_1, ..., s_H, a_H)), the built-in embeddings use
the H state-action pairs; the final state is recorded but not embedded.

Embedding protocol (what :mod:`riskrl.planning.trajectory` needs)
-----------------------------------------------------------------
An embedding is a small frozen object with ``dim`` and ``__call__(trajectory) -> (dim,)``. To
be planned over exactly it also exposes a *sufficient statistic* of the history, a small
non-negative int vector updated one step at a time:

- ``stat_dim`` and ``stat_bound`` (every entry of a statistic is < ``stat_bound``);
- ``initial_stat()`` of shape (stat_dim,);
- ``update(stats (n, stat_dim), step, states (n,), actions (n,)) -> (n, stat_dim)``;
- ``features(stats (n, stat_dim)) -> (n, dim)``, with phi(xi) = features(stat after H steps).

The history tree merges histories with the same (statistic, current state): their futures and
rewards are identical. For visit counts the statistic is the count vector so far (at H = 6 with
S·A = 12 cells, 12,376 distinct leaves instead of (SA)^H = 3e6 histories); for the capped /
indicator embeddings it is the capped counts.

References
----------
Zhao, Aguilar Escamilla, Lu, Wang. RA-PbRL: Provably Efficient Risk-Aware Preference-Based
Reinforcement Learning. NeurIPS 2024, arXiv:2410.23569, Section 3.1 (reward r(xi) =
<w, phi(xi)>, Assumption 3.1) and Remark 3.2 (visit counts: the additive special case).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from numbers import Integral
from typing import Any

import numpy as np

from riskrl._validation import Interval, StrOptions, validate_parameter
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

__all__ = [
    "Trajectory",
    "TrajectoryEmbedding",
    "VisitCountEmbedding",
    "CappedVisitEmbedding",
    "visit_count_embedding",
    "capped_visit_embedding",
    "visited_indicator_embedding",
    "as_trajectory",
    "check_embedding",
    "EMBEDDING_PROTOCOL",
    "SAVED_EMBEDDINGS",
]


@dataclass(frozen=True)
class Trajectory:
    """One episode: ``states`` of shape (H + 1,) and ``actions`` of shape (H,), int64."""

    states: np.ndarray
    actions: np.ndarray

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])


def as_trajectory(trajectory: Any, owner: str = "embedding") -> Trajectory:
    """Coerce a :class:`Trajectory`, a ``(states, actions)`` pair or a mapping to a Trajectory."""
    if isinstance(trajectory, Trajectory):  # checked too: the dataclass takes anything
        states, actions = trajectory.states, trajectory.actions
    elif isinstance(trajectory, Mapping):
        try:
            states, actions = trajectory["states"], trajectory["actions"]
        except KeyError:
            raise InvalidParameterError(
                f"A trajectory mapping given to {owner} needs the keys 'states' and 'actions'. "
                f"Got keys {sorted(trajectory)!r}.") from None
    elif isinstance(trajectory, tuple | list) and len(trajectory) == 2:
        states, actions = trajectory
    else:
        raise InvalidParameterTypeError(
            f"{owner} takes a Trajectory, a (states, actions) pair or a mapping with 'states' "
            f"and 'actions'. Got {type(trajectory).__name__} instead.")
    s = np.asarray(states)
    a = np.asarray(actions)
    if s.ndim != 1 or a.ndim != 1 or s.shape[0] != a.shape[0] + 1:
        raise InvalidParameterError(
            f"A trajectory given to {owner} must have states of shape (H + 1,) and actions of "
            f"shape (H,). Got shapes {s.shape!r} and {a.shape!r}.")
    if not (np.issubdtype(s.dtype, np.integer) and np.issubdtype(a.dtype, np.integer)):
        raise InvalidParameterTypeError(
            f"A trajectory given to {owner} must hold int states and actions. Got dtypes "
            f"{s.dtype} and {a.dtype}.")
    return Trajectory(s.astype(np.int64), a.astype(np.int64))


class TrajectoryEmbedding:
    """Base class of trajectory embeddings phi(xi) with a per-step sufficient statistic.

    Writing your own (what the exact planners and the RA-PbRL learners need,
    :func:`check_embedding`): a ``@dataclass(frozen=True)`` subclass (hashable: the planners
    cache its history tree by it) with fields ``n_states``, ``n_actions``, ``horizon``, that
    defines

    - ``dim``: the length of phi(xi);
    - ``stat_dim`` and ``stat_bound``: the statistic of a history so far is an int (or bool)
      vector of ``stat_dim`` entries, each in ``[0, stat_bound)`` (checked: the history tree
      merges histories by a key built on that range);
    - ``initial_stat()`` (default zeros) and ``update(stats (n, stat_dim), step, states (n,),
      actions (n,)) -> (n, stat_dim)``: the statistic after one more step (return a new array);
    - ``features(stats (n, stat_dim)) -> (n, dim)``: phi(xi) from the statistic after H steps
      (default: the statistic itself, as floats).

    Histories with the same (statistic, current state) are merged, so a statistic that
    forgets more plans faster; phi must be a function of it. ``__call__(trajectory)`` and
    ``batch(states, actions)`` then work as for the built-ins. An agent saves a built-in
    embedding by its ``spec()``; yours is recorded by its repr and passed back to ``load``:
    ``RAPbRL.load(path, model, embedding=MyEmbedding(...))``.
    """

    n_states: int
    n_actions: int
    horizon: int
    is_additive: bool = False

    # --- protocol ---------------------------------------------------------------------------
    @property
    def dim(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def stat_dim(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def stat_bound(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def initial_stat(self) -> np.ndarray:
        return np.zeros(self.stat_dim, dtype=np.int64)

    def update(self, stats: np.ndarray, step: int, states: np.ndarray,
               actions: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def features(self, stats: np.ndarray) -> np.ndarray:
        return np.asarray(stats, dtype=np.float64)

    # --- trajectories -----------------------------------------------------------------------
    def stats_of(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Statistics after all steps of a batch: states (n, H + 1) or (n, h + 1), actions (n, h)."""
        states = np.asarray(states, dtype=np.int64)
        actions = np.asarray(actions, dtype=np.int64)
        n, h_len = actions.shape
        stats = np.broadcast_to(self.initial_stat(), (n, self.stat_dim)).copy()
        for h in range(h_len):
            stats = self.update(stats, h, states[:, h], actions[:, h])
        return stats

    def batch(self, states: Any, actions: Any) -> np.ndarray:
        """phi of a batch of trajectories: states (n, H + 1), actions (n, H) -> (n, dim)."""
        s = np.asarray(states)
        a = np.asarray(actions)
        if s.ndim != 2 or a.ndim != 2 or a.shape[1] != self.horizon or s.shape != (
                a.shape[0], self.horizon + 1):
            raise InvalidParameterError(
                f"{type(self).__name__}.batch needs states of shape (n, {self.horizon + 1}) and "
                f"actions of shape (n, {self.horizon}). Got {s.shape!r} and {a.shape!r}.")
        if not (np.issubdtype(s.dtype, np.integer) and np.issubdtype(a.dtype, np.integer)):
            raise InvalidParameterTypeError(  # (floats were truncated, NaN counted as 0)
                f"{type(self).__name__}.batch needs int states and actions. Got dtypes "
                f"{s.dtype} and {a.dtype}.")
        self._check_range(s, a)
        return self.features(self.stats_of(s, a))

    def __call__(self, trajectory: Any) -> np.ndarray:
        """phi(xi) of one trajectory, shape (dim,)."""
        traj = as_trajectory(trajectory, type(self).__name__)
        if traj.horizon != self.horizon:
            raise InvalidParameterError(
                f"{type(self).__name__} embeds trajectories of horizon {self.horizon}. Got a "
                f"trajectory with {traj.horizon} actions.")
        return self.batch(traj.states[None], traj.actions[None])[0]

    def _check_range(self, s: np.ndarray, a: np.ndarray) -> None:
        if s.size and (s.min() < 0 or s.max() >= self.n_states):
            raise InvalidParameterError(
                f"Trajectory states must be in [0, {self.n_states - 1}]. Got values in "
                f"[{s.min()}, {s.max()}].")
        if a.size and (a.min() < 0 or a.max() >= self.n_actions):
            raise InvalidParameterError(
                f"Trajectory actions must be in [0, {self.n_actions - 1}]. Got values in "
                f"[{a.min()}, {a.max()}].")

    def _cell(self, step: int, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Index of the embedded cell of each (step, state, action)."""
        raise NotImplementedError  # pragma: no cover

    def spec(self) -> dict[str, Any]:
        """A JSON-able description (for saving agents)."""
        out = {"kind": type(self).__name__}
        out.update({k: getattr(self, k) for k in self.__dataclass_fields__})  # type: ignore[attr-defined]
        return out


def _cells(emb: Any, step: int, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    S, A = emb.n_states, emb.n_actions
    if emb.over == "state":
        idx = np.asarray(states, dtype=np.int64)
        per = S
    else:
        idx = np.asarray(states, dtype=np.int64) * A + np.asarray(actions, dtype=np.int64)
        per = S * A
    return idx + (step * per if emb.per_step else 0)


def _n_cells(emb: Any) -> int:
    per = emb.n_states if emb.over == "state" else emb.n_states * emb.n_actions
    return per * (emb.horizon if emb.per_step else 1)


@dataclass(frozen=True)
class _CellEmbedding(TrajectoryEmbedding):
    """An embedding with one entry per cell (see ``_cells``), whose statistic is the
    embedding itself; subclasses add ``over`` and ``per_step`` fields and ``update``."""

    n_states: int
    n_actions: int
    horizon: int

    def __post_init__(self) -> None:
        # (the factories check too; this also covers direct construction and
        # embedding_from_spec, i.e. a saved agent's params.json)
        owner = type(self).__name__
        for name in ("n_states", "n_actions", "horizon"):
            validate_parameter(name, getattr(self, name), [Interval(Integral, 1, None)], owner)
        _check_common(self.over, self.per_step, owner)

    @property
    def dim(self) -> int:
        return _n_cells(self)

    @property
    def stat_dim(self) -> int:
        return _n_cells(self)


@dataclass(frozen=True)
class VisitCountEmbedding(_CellEmbedding):
    """phi(xi)[c] = number of steps of xi in cell c (additive; RA-PbRL Remark 3.2).

    Cells are (s, a) pairs (``over="state_action"``) or states (``over="state"``), and with
    ``per_step=True`` also indexed by the step (dimension H·S·A: then <w, phi> is any per-step
    reward R[h, s, a]). The statistic is the count vector so far.
    """

    over: str = "state_action"
    per_step: bool = False
    is_additive = True

    @property
    def stat_bound(self) -> int:
        return self.horizon + 1

    def update(self, stats, step, states, actions):
        out = np.array(stats, dtype=np.int64, copy=True)
        out[np.arange(out.shape[0]), _cells(self, step, states, actions)] += 1
        return out


@dataclass(frozen=True)
class CappedVisitEmbedding(_CellEmbedding):
    """phi(xi)[c] = min(visits of cell c, cap): non-additive (cap = 1: "ever visited c").

    The statistic is the capped count vector so far, which is sufficient: capping commutes
    with adding the future visits.
    """

    cap: int = 1
    over: str = "state_action"
    per_step: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        validate_parameter("cap", self.cap, [Interval(Integral, 1, None)], type(self).__name__)

    @property
    def is_additive(self) -> bool:  # type: ignore[override]
        """True where no count can reach the cap: cap >= H, or per-step cells (each cell
        visited at most once); then phi is the plain visit count."""
        return bool(self.cap >= self.horizon or self.per_step)

    @property
    def stat_bound(self) -> int:
        return self.cap + 1

    def update(self, stats, step, states, actions):
        out = np.array(stats, dtype=np.int64, copy=True)
        rows = np.arange(out.shape[0])
        cells = _cells(self, step, states, actions)
        out[rows, cells] = np.minimum(out[rows, cells] + 1, self.cap)
        return out


def _dims(model: Any, owner: str) -> tuple[int, int, int]:
    try:
        return int(model.n_states), int(model.n_actions), int(model.horizon)
    except AttributeError:
        raise InvalidParameterTypeError(
            f"The 'model' parameter of {owner} must expose n_states, n_actions and horizon "
            f"(a riskrl.envs.tabular.TabularModel). Got {type(model).__name__} instead."
        ) from None


_OVER = [StrOptions({"state_action", "state"})]


def _check_common(over: str, per_step: Any, owner: str) -> None:
    validate_parameter("over", over, _OVER, owner)
    if not isinstance(per_step, bool | np.bool_):
        raise InvalidParameterTypeError(
            f"The 'per_step' parameter of {owner} must be a bool. Got {per_step!r} instead.")


def visit_count_embedding(model: Any, over: str = "state_action",
                          per_step: bool = False) -> VisitCountEmbedding:
    """The visit-count embedding of a tabular model (additive, RA-PbRL Remark 3.2).

    Parameters
    ----------
    model : TabularModel (or any object with n_states, n_actions, horizon)
    over : {"state_action", "state"}, default="state_action"
        Count (s, a) pairs (dimension S·A) or states (dimension S).
    per_step : bool, default=False
        Also index cells by the step (dimension H·S·A): then the history tree does not merge
        anything, so exact planning is for tiny models only.

    Returns
    -------
    VisitCountEmbedding
        ``phi(xi)[c] = sum_h 1{cell(h, s_h, a_h) = c}``; with ``w = R`` (stationary, S·A) the
        trajectory reward is the usual return.

    References
    ----------
    RA-PbRL (arXiv:2410.23569), Remark 3.2: with phi(xi) = sum_h phi(s_h, a_h) the trajectory
    reward is additive and the setting of Chen et al. (2022) is recovered.
    """
    S, A, H = _dims(model, "visit_count_embedding")
    _check_common(over, per_step, "visit_count_embedding")
    return VisitCountEmbedding(S, A, H, over=over, per_step=bool(per_step))


def capped_visit_embedding(model: Any, cap: int = 1, over: str = "state_action",
                           per_step: bool = False) -> CappedVisitEmbedding:
    """Visit counts capped at ``cap``: a non-additive trajectory embedding.

    Parameters
    ----------
    model : TabularModel
    cap : int >= 1, default=1
        ``phi(xi)[c] = min(count_c(xi), cap)``; cap >= H is the plain visit count.
    over : {"state_action", "state"}, default="state_action"
    per_step : bool, default=False

    Returns
    -------
    CappedVisitEmbedding
    """
    S, A, H = _dims(model, "capped_visit_embedding")
    validate_parameter("cap", cap, [Interval(Integral, 1, None)], "capped_visit_embedding")
    _check_common(over, per_step, "capped_visit_embedding")
    return CappedVisitEmbedding(S, A, H, cap=int(cap), over=over, per_step=bool(per_step))


def visited_indicator_embedding(model: Any, over: str = "state_action") -> CappedVisitEmbedding:
    """phi(xi)[c] = 1 if xi ever visits cell c, else 0 (non-additive; counts capped at 1).

    Parameters
    ----------
    model : TabularModel
    over : {"state_action", "state"}, default="state_action"
        Indicator of each (s, a) pair (dimension S·A) or of each state (dimension S).

    Returns
    -------
    CappedVisitEmbedding
        With ``cap=1``. A trajectory reward <w, phi> then pays w_c once however often c is
        visited: no per-step reward reproduces it, and the optimal policy is history-dependent
        (the case RA-PbRL is about).
    """
    S, A, H = _dims(model, "visited_indicator_embedding")
    validate_parameter("over", over, _OVER, "visited_indicator_embedding")
    return CappedVisitEmbedding(S, A, H, cap=1, over=over, per_step=False)


EMBEDDING_PROTOCOL = ("n_states", "n_actions", "horizon", "dim", "stat_dim", "stat_bound",
                      "initial_stat", "update", "features")
"""What planners and learners need of an embedding (see :class:`TrajectoryEmbedding`)."""


def check_embedding(embedding: Any, owner: str, name: str = "embedding") -> Any:
    """Refuse an object that is not a usable trajectory embedding, saying what is missing.

    It needs every attribute of :data:`EMBEDDING_PROTOCOL` and must be hashable (the
    planners cache its history tree by it): a frozen dataclass, as the built-ins are.
    """
    missing = [a for a in EMBEDDING_PROTOCOL if not hasattr(embedding, a)]
    if missing:
        raise InvalidParameterTypeError(
            f"The {name!r} parameter of {owner} must be a trajectory embedding: an object with "
            f"{', '.join(EMBEDDING_PROTOCOL)} (e.g. riskrl.preferences.visit_count_embedding, "
            f"or a frozen dataclass subclassing TrajectoryEmbedding: "
            f"help(riskrl.preferences.TrajectoryEmbedding)). {type(embedding).__name__} lacks "
            f"{', '.join(missing)}.")
    try:
        hash(embedding)
    except TypeError:
        raise InvalidParameterTypeError(
            f"The {name!r} parameter of {owner} must be hashable (the planners cache its "
            f"history tree by it): make {type(embedding).__name__} a frozen dataclass "
            "(@dataclass(frozen=True)) with hashable fields (tuples, not arrays or lists), as "
            "the built-in embeddings are.") from None
    return embedding


def embedding_from_spec(spec: Mapping[str, Any]) -> TrajectoryEmbedding:
    """Rebuild an embedding from :meth:`TrajectoryEmbedding.spec` (used by agents' ``load``)."""
    spec = dict(spec)
    kind = spec.pop("kind", None)
    classes = SAVED_EMBEDDINGS
    if kind not in classes:
        from riskrl.errors import unknown_name

        raise unknown_name("embedding kind", kind, classes)
    cls = classes[kind]
    unknown = set(spec) - set(cls.__dataclass_fields__)
    if unknown:
        raise InvalidParameterError(
            f"The embedding spec of kind {kind!r} has unknown keys {sorted(unknown)!r}; valid "
            f"keys are {sorted(cls.__dataclass_fields__)!r}.")
    return cls(**spec)


SAVED_EMBEDDINGS: dict[str, type] = {"VisitCountEmbedding": VisitCountEmbedding,
                                     "CappedVisitEmbedding": CappedVisitEmbedding}
"""The embedding classes whose ``spec()`` a saved agent's params.json holds (an embedding of
one's own is recorded by its repr and passed back to ``load`` by name)."""
