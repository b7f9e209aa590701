"""Fine-grid nested risk planner: brute-force and quadrature references, resolution
agreement, the route property of RobotNavigation-v0's defaults, policy evaluation, errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from riskrl.envs.navigation import RobotNavigationEnv
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError
from riskrl.planning.grid import GridPlanner, nested_policy_value, no_slip_route, simulate
from riskrl.risk import CVaR, Expectation

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3


def _lowest_mean(k):
    """CVaR_{k/n} of n equally weighted atoms: the mean of the k lowest (independent form)."""
    return lambda v: float(np.sort(v)[:k].mean())


def _brute_q(env, rho, res, n_angles):
    """Backward induction with explicit loops and scipy's bilinear interpolator."""
    xs, ys = np.linspace(0, env.width, round(env.width / res) + 1), np.linspace(
        0, env.height, round(env.height / res) + 1)
    angles = -np.pi + (np.arange(n_angles) + 0.5) * 2 * np.pi / n_angles
    H = env.horizon
    V = np.zeros((H + 1, len(xs), len(ys)))
    Q = np.zeros((H, len(xs), len(ys), 4))
    for h in range(H - 1, -1, -1):
        interp = RegularGridInterpolator((xs, ys), V[h + 1], method="linear")
        for i, x in enumerate(xs):
            for j, y in enumerate(ys):
                for a in range(4):
                    atoms = []
                    for phi in angles:
                        nxt, r, term = env.transition(np.array([x, y]), a, phi)
                        atoms.append(float(r) + (0.0 if term else float(interp(nxt[None])[0])))
                    Q[h, i, j, a] = rho(np.array(atoms))
        V[h] = Q[h].max(-1)
    return Q, V


@pytest.mark.parametrize("risk, rho", [(Expectation(), np.mean), (CVaR(0.25), _lowest_mean(2))])
def test_planner_equals_loop_brute_force_on_tiny_grid(risk, rho):
    env = RobotNavigationEnv(horizon=3)
    planner = GridPlanner(env, risk, resolution=1.0, n_angles=8).plan()
    Q, V = _brute_q(env, rho, 1.0, 8)
    np.testing.assert_allclose(planner.Q_, Q, atol=1e-10)
    np.testing.assert_allclose(planner.V_, V, atol=1e-10)
    np.testing.assert_array_equal(planner.policy_, np.argmax(planner.Q_, -1))


def _exact_q0_two_steps(env, x, a, n=256):
    """Q_0 of a 2-step env under Expectation by fine angle quadrature, no grid at all."""
    phi = -np.pi + (np.arange(n) + 0.5) * 2 * np.pi / n
    nxt, r, term = env.transition(np.asarray(x, float), a, phi)
    _, r1, _ = env.transition(nxt[:, None, None], np.arange(4)[None, :, None], phi[None, None])
    v1 = r1.mean(-1).max(-1)
    return float(np.mean(r + np.where(term, 0.0, v1)))


@pytest.fixture(scope="module")
def two_step_plan():
    env = RobotNavigationEnv(horizon=2)
    return env, GridPlanner(env, Expectation(), resolution=0.1, n_angles=64).plan()


# Away from the goal the integrand is smooth (tolerance 1e-3); beside the goal disc the
# crossing indicator jumps and 64 angles are good to a few hundredths.
@pytest.mark.parametrize("x, a, tol", [((3.0, 2.5), RIGHT, 1e-3), ((6.0, 1.8), RIGHT, 1e-3),
                                       ((6.0, 1.8), UP, 1e-3), ((0.5, 0.5), UP, 1e-3),
                                       ((11.3, 1.9), DOWN, 0.04), ((10.6, 1.6), RIGHT, 0.04)])
def test_expectation_matches_independent_quadrature(two_step_plan, x, a, tol):
    env, planner = two_step_plan
    i, j = round(x[0] / 0.1), round(x[1] / 0.1)
    assert planner.Q_[0, i, j, a] == pytest.approx(_exact_q0_two_steps(env, x, a), abs=tol)


def _fixed_policy(step, pos):
    x, y = pos[:, 0], pos[:, 1]
    return np.where(x >= 11.2, DOWN, np.where(y < 2.2, UP, RIGHT))


def test_policy_value_under_expectation_matches_monte_carlo():
    env = RobotNavigationEnv()
    V, v0 = nested_policy_value(env, Expectation(), _fixed_policy, resolution=0.1, n_angles=48)
    assert V.shape == (31, 121, 41) and np.all(V[-1] == 0.0)
    ro = simulate(env, _fixed_policy, n_episodes=6000, seed=11)
    se = ro.returns.std() / np.sqrt(len(ro.returns))
    assert v0 == pytest.approx(ro.returns.mean(), abs=4 * se + 0.05)
    assert ro.reached_goal.mean() > 0.99


def test_evaluating_the_greedy_policy_gives_the_planned_values():
    env = RobotNavigationEnv()
    planner = GridPlanner(env, CVaR(0.5), resolution=0.25, n_angles=24).plan()
    np.testing.assert_allclose(planner.evaluate(planner.act), planner.V_, atol=1e-9)
    np.testing.assert_array_equal(planner.act(4, planner.nodes_), planner.policy_[4].ravel())


def test_more_risk_averse_values_are_lower_everywhere():
    env = RobotNavigationEnv()
    values = [GridPlanner(env, r, resolution=0.25, n_angles=24).plan().V_
              for r in (Expectation(), CVaR(0.5), CVaR(0.1))]
    assert np.all(values[1] <= values[0] + 1e-9) and np.all(values[2] <= values[1] + 1e-9)
    assert values[2][0].mean() < values[1][0].mean() < values[0][0].mean()


def test_risk_string_form_and_seeded_simulation():
    env = RobotNavigationEnv(horizon=5)
    a = GridPlanner(env, "cvar:0.5", resolution=0.5, n_angles=16).plan()
    b = GridPlanner(env, CVaR(0.5), resolution=0.5, n_angles=16).plan()
    np.testing.assert_array_equal(a.V_, b.V_)
    one, two = simulate(env, a.act, 50, seed=3), simulate(env, a.act, 50, seed=3)
    np.testing.assert_array_equal(one.paths, two.paths)
    np.testing.assert_array_equal(one.returns, two.returns)
    assert not np.array_equal(one.returns, simulate(env, a.act, 50, seed=4).returns)


@pytest.mark.parametrize(
    "make, error, match",
    [
        (lambda e: GridPlanner(e, Expectation(), resolution=0.35).plan(), InvalidParameterError,
         "must divide the room"),
        (lambda e: GridPlanner(e, Expectation(), n_angles=0).plan(), InvalidParameterError,
         "'n_angles'"),
        (lambda e: GridPlanner(e, 3.0).plan(), InvalidParameterTypeError, "'risk'"),
        (lambda e: GridPlanner(object(), Expectation()).plan(), InvalidParameterTypeError,
         "transition"),
        (lambda e: GridPlanner(e, Expectation()).act(0, np.zeros((1, 2))),
         InvalidParameterError, "plan()"),
        (lambda e: GridPlanner(e, Expectation(), 1.0, 4).plan().act(30, np.ones((1, 2))),
         InvalidParameterError, "'step'"),
        (lambda e: GridPlanner(e, Expectation(), 1.0, 4).evaluate(lambda h, p: p[:, 0] * 0 + 5),
         InvalidParameterError, "one int action"),
        # (lookahead(-1) backed up V_[0] silently; NaN positions gave an IndexError)
        (lambda e: GridPlanner(e, Expectation(), 1.0, 4).plan().lookahead(-1, np.ones((1, 2))),
         InvalidParameterError, r"'step' parameter of GridPlanner.lookahead"),
        (lambda e: GridPlanner(e, Expectation(), 1.0, 4).plan().lookahead(99, np.ones((1, 2))),
         InvalidParameterError, r"'step' parameter of GridPlanner.lookahead"),
        (lambda e: GridPlanner(e, Expectation(), 1.0, 4).plan().act(0, [[np.nan, 1.0]]),
         InvalidParameterError, r"'positions' must lie in the room .* Got \[nan, 1.0\]"),
        (lambda e: (lambda g: g.value_at(g.V_[0], [50.0, 1.0]))(
            GridPlanner(e, Expectation(), 1.0, 4).plan()),
         InvalidParameterError, r"'positions' must lie in the room"),
        (lambda e: simulate(e, _fixed_policy, 3, start=[np.nan, np.nan]),
         InvalidParameterError, r"'start' must lie in the room"),
        (lambda e: simulate(e, _fixed_policy, 3, start=[50.0, 50.0]),
         InvalidParameterError, r"'start' must lie in the room"),
        (lambda e: simulate(e, _fixed_policy, 3, start=[11.5, 0.5]),
         InvalidParameterError, r"'start' of simulate must lie outside the goal disc"),
        (lambda e: no_slip_route(e, _fixed_policy, start=[11.5, 0.5]),
         InvalidParameterError, r"'start' of no_slip_route must lie outside the goal"),
    ],
)
def test_bad_parameters_raise_clear_errors(make, error, match):
    with pytest.raises(error, match=match):
        make(RobotNavigationEnv())


def test_simulate_draws_what_the_weak_simulator_draws():
    env = RobotNavigationEnv()
    ro = simulate(env, _fixed_policy, n_episodes=64, seed=17)
    starts = np.repeat(np.array([[0.5, 0.5]]), 64, 0)
    nxt, rew, _ = env.sample_transitions(starts, _fixed_policy(0, starts), 1,
                                         np.random.default_rng(17))
    np.testing.assert_array_equal(ro.paths[:, 1], nxt[:, 0])
    # Two climbs (>= 0.7 each), >= 9 moves right (<= 1.3 each) and one descent at least.
    assert np.all(ro.returns <= 10.0) and np.all(ro.lengths >= 12)


def test_no_slip_route_is_deterministic_and_ends_at_goal():
    env = RobotNavigationEnv()
    route = no_slip_route(env, _fixed_policy)
    np.testing.assert_allclose(route[:3], [[0.5, 0.5], [0.5, 1.5], [0.5, 2.5]])
    assert env.crosses_goal(route[-2], route[-1]) and len(route) - 1 <= env.horizon


@pytest.fixture(scope="module")
def coarse_plans():
    env = RobotNavigationEnv()  # the documented defaults of docs/navigation_study.md
    risks = {"mean": Expectation(), "cvar0.5": CVaR(0.5), "cvar0.1": CVaR(0.1)}
    return env, {k: GridPlanner(env, r, resolution=0.25, n_angles=24).plan()
                 for k, r in risks.items()}


def test_route_property_of_the_default_geometry(coarse_plans):
    """SPEC §3: the risk-neutral route hugs the cliff, CVaR_0.1 keeps away, CVaR_0.5 between."""
    env, plans = coarse_plans
    routes = {k: no_slip_route(env, p.act) for k, p in plans.items()}
    for route in routes.values():
        assert len(route) - 1 <= env.horizon and env.crosses_goal(route[-2], route[-1])
    gap = {k: env.distance_to_cliff(r[1:-1]).min() for k, r in routes.items()}
    assert gap["mean"] < gap["cvar0.1"] and gap["mean"] <= gap["cvar0.5"] <= gap["cvar0.1"]
    sims = {k: simulate(env, p.act, 600, seed=0) for k, p in plans.items()}
    closest, falls = {}, {}
    for k, ro in sims.items():
        pos = np.nan_to_num(ro.paths, nan=0.0)
        live = ~np.isnan(ro.paths[..., 0]) & ~env.in_cliff(pos) & ~env.in_goal(pos)
        live[:, 0] = False
        closest[k] = np.median(np.where(live, env.distance_to_cliff(pos), np.inf).min(1))
        falls[k] = ro.fell.mean()
        assert ro.reached_goal.all()
    assert closest["mean"] < closest["cvar0.5"] < closest["cvar0.1"]
    assert falls["mean"] > falls["cvar0.5"] > falls["cvar0.1"] and falls["mean"] > 0.05
    assert sims["mean"].returns.mean() > sims["cvar0.1"].returns.mean()
    v0 = [plans[k].start_value_ for k in ("mean", "cvar0.5", "cvar0.1")]
    assert v0[0] > v0[1] > v0[2] > -5.0  # CVaR_0.1 still plans to reach the goal


# Measured: |V0(0.2) - V0(0.1)| = 0.056 (mean) and 0.135 (CVaR_0.1); far from the cliff the
# largest nodal gap is 0.064 (mean) and 0.50 (CVaR_0.1, whose worst-case atoms sample the
# step-count staircase of V; see docs/navigation_study.md).
@pytest.mark.parametrize("risk, tol, tol_max", [(Expectation(), 0.1, 0.15), (CVaR(0.1), 0.3, 0.8)])
def test_two_resolutions_agree(risk, tol, tol_max):
    env = RobotNavigationEnv()
    coarse = GridPlanner(env, risk, resolution=0.2, n_angles=24).plan()
    fine = GridPlanner(env, risk, resolution=0.1, n_angles=24).plan()
    np.testing.assert_allclose(no_slip_route(env, coarse.act), no_slip_route(env, fine.act))
    assert coarse.start_value_ == pytest.approx(fine.start_value_, abs=tol)
    # Values agree at every node of the coarse grid away from the cliff's edge.
    xs, ys = np.meshgrid(coarse.xs_, coarse.ys_, indexing="ij")
    far = env.distance_to_cliff(np.stack([xs, ys], -1)) > 0.5
    gap = np.abs(coarse.V_[0] - fine.V_[0][::2, ::2])[far]
    assert gap.max() < tol_max and np.median(gap) < tol


def test_changed_parameters_are_used_by_the_next_plan():
    """Editing risk or resolution between two plan() calls plans the new problem (the same
    numbers as a fresh planner), not the cached one."""
    env = RobotNavigationEnv()
    planner = GridPlanner(env, "mean", resolution=0.5, n_angles=8).plan()
    mean_value = planner.start_value_
    planner.risk = "cvar:0.1"
    planner.plan()
    fresh = GridPlanner(env, "cvar:0.1", resolution=0.5, n_angles=8).plan()
    assert planner.start_value_ == fresh.start_value_ < mean_value - 1.0
    planner.resolution = 0.25
    planner.plan()
    finer = GridPlanner(env, "cvar:0.1", resolution=0.25, n_angles=8).plan()
    assert planner.V_.shape == finer.V_.shape != fresh.V_.shape
    np.testing.assert_array_equal(planner.V_, finer.V_)


def test_plan_again_after_the_env_is_edited_in_place():
    """The setup was keyed on id(env) alone: env.slip = 0 between two plan() calls reused the
    slippery transitions."""
    env = RobotNavigationEnv()
    planner = GridPlanner(env, CVaR(0.5), 1.0, 4).plan()
    slippery = planner.start_value_
    env.slip = 0.0
    assert planner.plan().start_value_ == GridPlanner(env, CVaR(0.5), 1.0, 4).plan().start_value_
    assert planner.start_value_ != slippery
