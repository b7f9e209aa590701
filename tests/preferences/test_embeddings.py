"""Trajectory embeddings: hand-computed features, sufficient statistics, formats, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from riskrl.envs.tabular import random_mdp
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError
from riskrl.preferences import (
    Trajectory,
    as_trajectory,
    capped_visit_embedding,
    embedding_from_spec,
    visit_count_embedding,
    visited_indicator_embedding,
)

MODEL = random_mdp(3, 2, 4, rng=0)  # S = 3, A = 2, H = 4
STATES = np.array([0, 2, 2, 1, 0])
ACTIONS = np.array([1, 0, 0, 1])  # pairs (0,1), (2,0), (2,0), (1,1)


def test_visit_counts_by_hand():
    emb = visit_count_embedding(MODEL)
    phi = emb(Trajectory(STATES, ACTIONS))
    expected = np.zeros(6)
    expected[[0 * 2 + 1, 2 * 2 + 0, 1 * 2 + 1]] = [1, 2, 1]
    np.testing.assert_array_equal(phi, expected)
    assert emb.dim == 6 and emb.is_additive
    states = visit_count_embedding(MODEL, over="state")((STATES, ACTIONS))
    np.testing.assert_array_equal(states, [1, 1, 2])  # the final state is not embedded
    per_step = visit_count_embedding(MODEL, per_step=True)({"states": STATES,
                                                           "actions": ACTIONS})
    assert per_step.shape == (4 * 6,)
    np.testing.assert_array_equal(np.nonzero(per_step)[0], [1, 6 + 4, 12 + 4, 18 + 3])


def test_indicator_and_capped_by_hand():
    ind = visited_indicator_embedding(MODEL)(Trajectory(STATES, ACTIONS))
    expected = np.zeros(6)
    expected[[1, 4, 3]] = 1
    np.testing.assert_array_equal(ind, expected)
    capped = capped_visit_embedding(MODEL, cap=2)((STATES, ACTIONS))
    np.testing.assert_array_equal(capped, [0, 1, 0, 1, 2, 0])
    assert not visited_indicator_embedding(MODEL).is_additive
    # Non-additive: the embedding of the concatenation is not the sum of the parts' embeddings.
    emb = visited_indicator_embedding(MODEL, over="state")
    np.testing.assert_array_equal(emb((STATES, ACTIONS)), [1, 1, 1])


@pytest.mark.parametrize("make", [
    lambda m: visit_count_embedding(m), lambda m: visit_count_embedding(m, over="state"),
    lambda m: visited_indicator_embedding(m), lambda m: capped_visit_embedding(m, cap=2),
    lambda m: visit_count_embedding(m, per_step=True)])
def test_statistics_reproduce_a_direct_computation(make):
    """features(stats after H steps) equals counts computed independently with bincount."""
    emb = make(MODEL)
    rng = np.random.default_rng(1)
    n, H, S, A = 200, 4, 3, 2
    states = rng.integers(0, S, size=(n, H + 1))
    actions = rng.integers(0, A, size=(n, H))
    got = emb.batch(states, actions)
    cells_per = S if emb.over == "state" else S * A
    cell = states[:, :H] if emb.over == "state" else states[:, :H] * A + actions
    if emb.per_step:
        cell = cell + np.arange(H)[None, :] * cells_per
    counts = np.stack([np.bincount(c, minlength=emb.dim) for c in cell]).astype(float)
    cap = getattr(emb, "cap", None)
    expected = counts if cap is None else np.minimum(counts, cap)
    np.testing.assert_array_equal(got, expected)
    # One trajectory at a time gives the same rows.
    np.testing.assert_array_equal(emb(Trajectory(states[3], actions[3])), expected[3])


def test_trajectory_formats_and_errors():
    traj = as_trajectory((list(STATES), list(ACTIONS)))
    assert traj.horizon == 4 and traj.states.dtype == np.int64
    emb = visit_count_embedding(MODEL)
    with pytest.raises(InvalidParameterError, match="states of shape"):
        emb((STATES[:-1], ACTIONS))
    with pytest.raises(InvalidParameterTypeError, match="int"):
        emb((STATES.astype(float), ACTIONS))
    with pytest.raises(InvalidParameterError, match="states must be in"):
        emb((STATES + 5, ACTIONS))
    with pytest.raises(InvalidParameterError, match="actions must be in"):
        emb((STATES, ACTIONS + 2))
    with pytest.raises(InvalidParameterError, match="horizon 4"):
        emb((STATES[:3], ACTIONS[:2]))
    with pytest.raises(InvalidParameterError, match="'states' and 'actions'"):
        emb({"s": STATES})
    with pytest.raises(InvalidParameterTypeError, match="Trajectory"):
        emb(42)
    # the dataclass itself is checked too (it stores whatever it is given)
    assert np.array_equal(emb(Trajectory(list(STATES), list(ACTIONS))), emb((STATES, ACTIONS)))
    with pytest.raises(InvalidParameterError, match="states of shape"):
        emb(Trajectory(list(STATES[:-1]), list(ACTIONS)))


@pytest.mark.parametrize("call, match", [
    (lambda: visit_count_embedding(MODEL, over="pairs"), "over"),
    (lambda: visit_count_embedding(MODEL, per_step=1), "per_step"),
    (lambda: capped_visit_embedding(MODEL, cap=0), "cap"),
    (lambda: visited_indicator_embedding(MODEL, over="sa"), "over"),
    (lambda: visit_count_embedding(object()), "model"),
])
def test_bad_parameters(call, match):
    with pytest.raises((InvalidParameterError, InvalidParameterTypeError), match=match):
        call()


def test_spec_round_trip_and_hashable():
    for emb in (visit_count_embedding(MODEL, per_step=True), capped_visit_embedding(MODEL, 3)):
        again = embedding_from_spec(emb.spec())
        assert again == emb and hash(again) == hash(emb)


@pytest.mark.parametrize("states", [STATES + 0.7, np.r_[0, np.nan, 2, 1, 0], STATES.astype(bool)])
def test_batch_refuses_non_int_trajectories(states):
    """batch used to truncate floats (0.7 counted as state 0) and count NaN as cell 0."""
    actions = ACTIONS.astype(bool) if states.dtype == bool else ACTIONS
    with pytest.raises(InvalidParameterTypeError, match=r"batch needs int states and actions"):
        visit_count_embedding(MODEL).batch(states[None], actions[None])


@pytest.mark.parametrize(("spec", "match"), [
    ({"over": "bogus"}, r"'over' parameter of VisitCountEmbedding"),
    ({"n_states": -3}, r"'n_states' parameter of VisitCountEmbedding"),
    ({"per_step": "yes"}, r"'per_step' parameter of VisitCountEmbedding must be a bool"),
    ({"kind": "CappedVisitEmbedding", "cap": 0}, r"'cap' parameter of CappedVisitEmbedding"),
    ({"colour": 1}, r"unknown keys \['colour'\]"),
])
def test_spec_from_a_corrupt_file_is_refused(spec, match):
    """embedding_from_spec (agents' load) built whatever params.json said: over="bogus" read
    as state_action, dim -6 for n_states=-3, phi = 0 for cap = 0."""
    base = {"kind": "VisitCountEmbedding", "n_states": 3, "n_actions": 2, "horizon": 4}
    with pytest.raises((InvalidParameterError, InvalidParameterTypeError), match=match):
        embedding_from_spec({**base, **spec})


def test_capped_counts_that_cannot_reach_the_cap_are_additive():
    rng = np.random.default_rng(0)
    S = rng.integers(0, 3, size=(200, 5))
    A = rng.integers(0, 2, size=(200, 4))
    counts = visit_count_embedding(MODEL)
    for emb in (capped_visit_embedding(MODEL, cap=4), capped_visit_embedding(MODEL, per_step=True)):
        assert emb.is_additive
        plain = visit_count_embedding(MODEL, per_step=emb.per_step)
        np.testing.assert_array_equal(emb.batch(S, A), plain.batch(S, A))
    for emb in (capped_visit_embedding(MODEL, cap=3), visited_indicator_embedding(MODEL)):
        assert not emb.is_additive
        assert (emb.batch(S, A) != counts.batch(S, A)).any()


def test_visit_count_statistic_bound_keeps_distinct_counts_apart():
    """Counts lie in 0..H, so stat_bound must be H + 1 (the radix of the tree's keys).
    H = 1, S = A = 2: the 4 one-step histories have distinct counts (unit vectors), 4 leaves.
    S = 3, A = 2, H = 4: the leaves are the count vectors of 4 visits over 6 cells, C(9, 5) =
    126 of them, also counted directly over all 6^4 (s, a) sequences."""
    import itertools
    from math import comb

    from riskrl.planning.trajectory import build_history_tree

    small = visit_count_embedding(random_mdp(2, 2, 1, rng=0))
    assert build_history_tree(small).n_nodes(1) == 4
    emb = visit_count_embedding(MODEL)
    seqs = np.array(list(itertools.product(range(6), repeat=4)))  # cells c = s * A + a
    direct = {tuple(np.bincount(c, minlength=6)) for c in seqs}
    assert len(direct) == comb(9, 5) == 126
    assert build_history_tree(emb).n_nodes(4) == 126
    assert small.stat_bound == 2 and emb.stat_bound == 5


# --- an embedding of one's own (the recipe of TrajectoryEmbedding's docstring) -------------

from dataclasses import dataclass as _dataclass  # noqa: E402

from riskrl.preferences import TrajectoryEmbedding as _Base  # noqa: E402


@_dataclass(frozen=True)
class RiskyUse(_Base):
    """phi = [#times action 1, 1{state 1 ever visited}, (#action 1)^2 / H] (non-additive)."""

    n_states: int
    n_actions: int
    horizon: int
    bound: int = 0  # 0: the honest stat_bound H + 1; else this one (too small: refused)
    width: int = 3  # what features returns (dim is 3)

    @property
    def dim(self):
        return 3

    @property
    def stat_dim(self):
        return 2

    @property
    def stat_bound(self):
        return self.bound or self.horizon + 1

    def update(self, stats, step, states, actions):
        out = stats.copy()
        out[:, 0] += actions == 1
        out[:, 1] = np.maximum(out[:, 1], states == 1)
        return out

    def features(self, stats):
        c = stats[:, 0].astype(float)
        return np.stack([c, stats[:, 1].astype(float), c * c / self.horizon], axis=1)[
            :, :self.width]


def _brute_static_cvar(model, w, emb, alpha):
    """max over deterministic history-dependent policies of CVaR_alpha(<w, phi(xi)>), by
    enumerating them on a tiny model (an independent re-derivation)."""
    import itertools

    from riskrl.risk import CVaR

    S, A, H = model.n_states, model.n_actions, model.horizon
    s0 = int(np.argmax(model.initial_distribution))
    histories = [[]]  # the (s_0, a_0, ..., s_h) prefixes of each level
    levels = []
    for h in range(H):
        prefixes = [p + [s] for p in histories for s in range(S)] if h else [[s0]]
        levels.append(prefixes)
        histories = [p + [a] for p in prefixes for a in range(A)]
    keys = [tuple(p) for lvl in levels for p in lvl]

    def walk(pol, prefix, p, h, atoms, probs):
        if h == H:
            s, a = np.array(prefix[0::2]), np.array(prefix[1::2])
            atoms.append(float(w @ emb((s, a))))
            probs.append(p)
            return
        a = pol[tuple(prefix)]
        for s2 in range(S):
            q = model.P[h, prefix[-1], a, s2]
            if q > 0:
                walk(pol, prefix + [a, s2], p * q, h + 1, atoms, probs)

    best = -np.inf
    for acts in itertools.product(range(A), repeat=len(keys)):
        atoms, probs = [], []
        walk(dict(zip(keys, acts, strict=True)), [s0], 1.0, 0, atoms, probs)
        best = max(best, float(CVaR(alpha)(np.array(atoms), np.array(probs))))
    return best


def test_an_embedding_of_ones_own_plans_exactly_and_a_broken_promise_is_refused():
    """stat_bound = 2 where the counts reach 3 merged distinct histories silently: 1.3 came
    out where the optimum is 1.057. Now the planner refuses it; features of the wrong width
    and unhashable embeddings got raw numpy / TypeError messages."""
    from dataclasses import dataclass

    from riskrl.envs.tabular import random_mdp
    from riskrl.planning.trajectory import static_trajectory_plan

    model = random_mdp(2, 2, 2, 4)  # (32 history-dependent policies to enumerate)
    w = np.array([0.5, 1.0, -0.8])
    emb = RiskyUse(2, 2, 2)
    for alpha in (0.3, 0.5, 1.0):
        plan = static_trajectory_plan(model, w, emb, alpha)
        assert plan.value == pytest.approx(_brute_static_cvar(model, w, emb, alpha), abs=1e-12)
    with pytest.raises(InvalidParameterError, match=r"RiskyUse.update\(stats, 1, ...\) returned "
                                                    r"a statistic entry of 2; every entry must "
                                                    r"be in \[0, stat_bound\) = \[0, 2\)"):
        static_trajectory_plan(model, w, RiskyUse(2, 2, 2, bound=2), 0.5)
    with pytest.raises(InvalidParameterError, match=r"RiskyUse.features must return .* shape "
                                                    r"\(n, dim\) = \(\d+, 3\) .* Got shape"):
        static_trajectory_plan(model, w, RiskyUse(2, 2, 2, width=2), 0.5)

    @dataclass  # not frozen: unhashable
    class Loose(_Base):
        n_states: int
        n_actions: int
        horizon: int
        dim, stat_dim, stat_bound = 3, 2, 3
        update, features = RiskyUse.update, RiskyUse.features

    with pytest.raises(TypeError, match="must be hashable .* frozen dataclass"):
        static_trajectory_plan(model, w, Loose(2, 2, 2), 0.5)
    with pytest.raises(TypeError, match=r"must be a trajectory embedding: an object with "
                                        r"n_states, .* object lacks n_states"):
        static_trajectory_plan(model, w, object(), 0.5)


def test_an_agent_with_an_embedding_of_ones_own_saves_and_loads(tmp_path):
    """save crashed on an embedding that is not a built-in dataclass, and load warned that an
    identical embedding passed back 'differs'."""
    import warnings

    from riskrl.agents import RAPbRL
    from riskrl.envs.tabular import random_mdp
    from riskrl.preferences import BradleyTerryTeacher

    model = random_mdp(2, 2, 3, 4)
    emb = RiskyUse(2, 2, 3)
    teacher = BradleyTerryTeacher(np.array([0.5, 1.0, -0.8]), emb, rng=0)
    agent = RAPbRL(model, embedding=emb, seed=0)
    agent.learn(3, teacher)
    agent.save(tmp_path / "a")
    with pytest.raises(InvalidParameterError, match=r"records embedding=RiskyUse\(.*pass it "
                                                    r"back: RAPbRL.load\(path, model, "
                                                    r"embedding=...\)"):
        RAPbRL.load(tmp_path / "a", model)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = RAPbRL.load(tmp_path / "a", model, embedding=RiskyUse(2, 2, 3))
    np.testing.assert_array_equal(back.w_hat_, agent.w_hat_)
