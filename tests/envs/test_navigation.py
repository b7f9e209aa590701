"""riskrl/RobotNavigation-v0: API, seeding, the simulator's law, rewards, goal test, errors."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy import stats

import riskrl  # noqa: F401  (registers the environments)
from riskrl.envs.navigation import RobotNavigationEnv
from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3


def test_check_env_with_render():
    env = gymnasium.make("riskrl/RobotNavigation-v0", render_mode="rgb_array")
    check_env(env.unwrapped)
    assert isinstance(env.unwrapped, RobotNavigationEnv)
    assert env.observation_space.dtype == np.float64


def test_spaces_bounds_and_defaults():
    env = RobotNavigationEnv()
    assert env.horizon == 30 and env.action_space.n == 4
    np.testing.assert_array_equal(env.observation_space.high, [12.0, 4.0])
    c, P, B = env.step_cost, env.penalty_scale, env.cliff_penalty
    assert env.reward_bounds == (-(c + P + B), 10.0)
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs, [0.5, 0.5])


def _trajectory(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        out.append(np.append(obs, r))
        if term or trunc:
            break
    return np.concatenate(out)


def test_seed_reproduces_trajectory_bit_for_bit():
    env = RobotNavigationEnv()
    actions = [UP] + [RIGHT] * 12 + [DOWN, DOWN]
    a, b = _trajectory(env, 7, actions), _trajectory(env, 7, actions)
    np.testing.assert_array_equal(a, b)
    c = _trajectory(env, 8, actions)
    assert a.shape != c.shape or not np.array_equal(a, c)
    # A fresh instance with the same seed gives the same bits too.
    np.testing.assert_array_equal(a, _trajectory(RobotNavigationEnv(), 7, actions))


def test_step_uses_the_transition_core_with_np_random():
    env = RobotNavigationEnv()
    env.reset(seed=3, options={"state": (4.0, 2.0)})
    twin = np.random.Generator(np.random.PCG64())
    twin.bit_generator.state = env.np_random.bit_generator.state
    obs, reward, *_ = env.step(RIGHT)
    angle = twin.uniform(-np.pi, np.pi, size=(1, 1))
    nxt, rew, _ = env.transition(np.array([4.0, 2.0]), RIGHT, angle[0, 0])
    np.testing.assert_array_equal(obs, nxt)
    assert reward == rew


@pytest.mark.parametrize("state, action", [((3.0, 1.6), RIGHT), ((11.4, 1.7), DOWN)])
def test_simulator_and_step_have_the_same_law(state, action):
    env = RobotNavigationEnv()
    n = 1500
    env.reset(seed=123)
    draws = []
    for _ in range(n):
        env.reset(options={"state": state})
        obs, r, *_ = env.step(action)
        draws.append([obs[0], obs[1], r])
    draws = np.array(draws)
    nxt, rew, term = env.sample_transitions(np.array([state]), np.array([action]), n,
                                            np.random.default_rng(321))
    sim = np.column_stack([nxt[0, :, 0], nxt[0, :, 1], rew[0]])
    for k in range(3):
        assert stats.ks_2samp(draws[:, k], sim[:, k]).pvalue > 1e-3
    # Landing displacement has length exactly r = 0.3 away from the walls.
    if state[0] < 11:
        disp = nxt[0] - (np.array(state) + [1.0, 0.0])
        np.testing.assert_allclose(np.hypot(disp[:, 0], disp[:, 1]), 0.3, atol=1e-12)


def test_reward_formula_at_known_points():
    env = RobotNavigationEnv(penalty_scale=2.0, penalty_length=0.5, cliff_penalty=7.0,
                             step_cost=0.25, cliff="absorbing")
    # From (5, 2) up with slip angle 0: lands at (5.3, 3), distance 2 to the cliff.
    nxt, r, term = env.transition(np.array([5.0, 2.0]), UP, 0.0)
    np.testing.assert_allclose(nxt, [5.3, 3.0])
    assert r == pytest.approx(-0.25 - 2.0 * np.exp(-2.0 / 0.5)) and not term
    # Above the corner: (11.3, 2.4) down with slip pi (left) lands at (11.0, 1.4), d = 0.4;
    # right of the corner, the distance is to the corner (11, 1).
    nxt, r, _ = env.transition(np.array([11.3, 2.4]), DOWN, np.pi)
    np.testing.assert_allclose(nxt, [11.0, 1.4], atol=1e-12)
    assert r == pytest.approx(-0.25 - 2.0 * np.exp(-0.4 / 0.5))
    nxt, r, _ = env.transition(np.array([11.6, 2.4]), DOWN, 0.0)  # lands at (11.9, 1.4)
    assert env.distance_to_cliff(nxt) == pytest.approx(np.hypot(0.9, 0.4))
    assert r == pytest.approx(-0.25 - 2.0 * np.exp(-np.hypot(0.9, 0.4) / 0.5))
    # Landing in the cliff: -c - P - B, terminated (absorbing); r_min is attained.
    nxt, r, term = env.transition(np.array([5.0, 1.5]), DOWN, -np.pi / 2)
    np.testing.assert_allclose(nxt, [5.0, 0.2], atol=1e-12)
    assert r == pytest.approx(-(0.25 + 2.0 + 7.0)) == pytest.approx(env.reward_bounds[0])
    assert term
    # Clipping at the walls: (0.2, 3.9) left + up slip stays inside the room.
    nxt, _, _ = env.transition(np.array([0.2, 3.9]), LEFT, np.pi / 2)
    np.testing.assert_allclose(nxt, [0.0, 4.0])


def test_rewards_within_exact_bounds_over_many_angles():
    env = RobotNavigationEnv()
    rng = np.random.default_rng(0)
    states = rng.uniform([0, 1], [12, 4], size=(400, 2))
    _, r, _ = env.transition(states[:, None], rng.integers(0, 4, (400, 1)),
                             rng.uniform(-np.pi, np.pi, (400, 32)))
    lo, hi = env.reward_bounds
    assert r.min() >= lo and r.max() <= hi
    # Both bounds are attained: a fall into the cliff and a goal crossing.
    _, r, _ = env.transition(np.array([[5.0, 1.5], [11.5, 1.8]]), np.array([DOWN, DOWN]), 0.0)
    np.testing.assert_allclose(r, [lo, hi])


def test_goal_test_is_the_segment_not_the_landing_point():
    env = RobotNavigationEnv(step_size=2.0)
    # x = 11.2 line passes 0.3 from the goal centre; it lands at (11.2, 0), 0.58 away.
    nxt, r, term = env.transition(np.array([11.2, 1.8]), DOWN, 0.0, slip=0.0)
    np.testing.assert_allclose(nxt, [11.2, 0.0])
    assert not env.in_goal(nxt) and not env.in_cliff(nxt)
    assert r == 10.0 and term
    # A segment that passes 0.6 from the centre misses the goal and lands in the cliff.
    nxt, r, term = RobotNavigationEnv().transition(np.array([10.9, 1.8]), DOWN, 0.0, slip=0.0)
    assert env.in_cliff(nxt) and not term and r == pytest.approx(-(0.5 + 0.1 + 1.0))
    starts = np.array([[10.0, 0.5], [10.0, 1.01], [11.5, 2.0], [10.8, 1.2]])
    ends = np.array([[10.5, 1.2], [12.0, 1.01], [11.5, 1.1], [11.8, 0.9]])
    np.testing.assert_array_equal(env.crosses_goal(starts, ends), [False, False, False, True])


def test_episode_ends_terminated_at_goal_and_truncated_at_horizon():
    env = RobotNavigationEnv()
    env.reset(seed=0, options={"state": (11.5, 1.4)})  # lands within 0.4 of the centre
    _, r, term, trunc, info = env.step(DOWN)
    assert r == 10.0 and term and not trunc and info["reached_goal"]
    env.reset(seed=0)
    for t in range(30):
        _, r, term, trunc, _ = env.step(LEFT)  # against the wall near the start: no cliff
        assert not term and trunc == (t == 29)
    with pytest.raises(InvalidParameterError, match="reset"):
        env.step(LEFT)


def test_reset_into_a_soft_cliff_is_allowed_but_not_into_an_absorbing_one():
    obs, _ = RobotNavigationEnv().reset(options={"state": (5.0, 0.5)})
    np.testing.assert_array_equal(obs, [5.0, 0.5])
    with pytest.raises(InvalidParameterError, match="absorbing cliff"):
        RobotNavigationEnv(cliff="absorbing").reset(options={"state": (5.0, 0.5)})


def test_cliff_designs():
    kw = dict(penalty_scale=1.0, cliff_penalty=3.0, step_cost=0.5)
    state, down = np.array([[5.0, 1.5]]), np.array([DOWN])
    for cliff, terminal, lands in [("absorbing", True, (5.0, 0.5)),
                                   ("penalty", False, (5.0, 0.5)),
                                   ("restart", False, (0.5, 0.5))]:
        env = RobotNavigationEnv(cliff=cliff, **kw)
        nxt, r, term = env.transition(state, down, np.array([0.0]), slip=0.0)
        np.testing.assert_allclose(nxt[0], lands)
        assert r[0] == pytest.approx(-4.5) and bool(term[0]) is terminal


def test_simulator_absorbs_terminal_states_and_leaves_episode_alone():
    env = RobotNavigationEnv(cliff="absorbing")
    states = np.array([[11.5, 0.5], [5.0, 0.5], [5.0, 2.0]])
    nxt, r, term = env.sample_transitions(states, np.array([UP, UP, UP]), 5, 0, step=3)
    assert nxt.shape == (3, 5, 2) and r.shape == term.shape == (3, 5)
    np.testing.assert_array_equal(nxt[:2], np.broadcast_to(states[:2, None], (2, 5, 2)))
    np.testing.assert_array_equal(r[:2], 0.0)
    assert term[:2].all() and not term[2].any()
    # With the default soft cliff, a robot inside the cliff climbs out as usual.
    env = RobotNavigationEnv()
    nxt, r, term = env.sample_transitions(states, np.array([UP, UP, UP]), 5, 0)
    assert term[0].all() and not term[1:].any()
    np.testing.assert_allclose(np.hypot(*(nxt[1] - [5.0, 1.5]).T), 0.3, atol=1e-12)
    a, _ = env.reset(seed=4)
    env.sample_transitions(states, np.array([UP, UP, UP]), 5, np.random.default_rng(9))
    b = env.step(UP)[0]
    env.reset(seed=4)
    np.testing.assert_array_equal(env.step(UP)[0], b)
    # Same generator seed, same draws.
    one = env.sample_transitions(states, np.array([0, 1, 2]), 4, np.random.default_rng(5))
    two = env.sample_transitions(states, np.array([0, 1, 2]), 4, np.random.default_rng(5))
    for x, y in zip(one, two):
        np.testing.assert_array_equal(x, y)


def test_render_draws_room_cliff_goal_and_path():
    env = RobotNavigationEnv(render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (160, 480, 3) and first.dtype == np.uint8
    np.testing.assert_array_equal(first[150, 200], (90, 30, 30))  # cliff at (5, 0.25)
    np.testing.assert_array_equal(first[140, 460], (40, 170, 60))  # goal at (11.5, 0.5)
    np.testing.assert_array_equal(first[10, 240], (255, 255, 255))  # open floor at (6, 3.75)
    env.step(UP)
    env.step(RIGHT)
    assert (env.render() != first).sum() > 100
    assert RobotNavigationEnv().render() is None


@pytest.mark.parametrize(
    "call, error, match",
    [
        (lambda e: e.step(4), InvalidParameterError, "action must be an int in"),
        (lambda e: e.step(-1), InvalidParameterError, "action must be an int in"),
        (lambda e: e.step(1.0), InvalidParameterTypeError, "Got 1.0"),
        (lambda e: e.step("up"), InvalidParameterTypeError, "action"),
        (lambda e: e.reset(options={"state": (13.0, 1.0)}), InvalidParameterError, "room"),
        (lambda e: e.reset(options={"state": (11.6, 0.4)}), InvalidParameterError, "goal disc"),
        (lambda e: e.reset(options={"state": (1.0, 2.0, 3.0)}), InvalidParameterError, "(x, y)"),
        (lambda e: e.sample_transitions(np.zeros((2, 3)), np.zeros(2, int), 1, 0),
         InvalidParameterError, r"shape \(N, 2\)"),
        (lambda e: e.sample_transitions(np.full((1, 2), np.nan), np.zeros(1, int), 1, 0),
         InvalidParameterError, "room"),
        (lambda e: e.sample_transitions(np.ones((2, 2)), np.array([0, 4]), 1, 0),
         InvalidParameterError, "Got 4"),
        (lambda e: e.sample_transitions(np.ones((2, 2)), np.array([0.0, 1.0]), 1, 0),
         InvalidParameterTypeError, "int array"),
        (lambda e: e.sample_transitions(np.ones((1, 2)), np.zeros(1, int), 0, 0),
         InvalidParameterError, "'m'"),
        (lambda e: e.sample_transitions(np.ones((1, 2)), np.zeros(1, int), 1, 0, step=30),
         InvalidParameterError, "'step'"),
    ],
)
def test_bad_actions_and_states_raise_clear_errors(call, error, match):
    env = RobotNavigationEnv()
    env.reset(seed=0)
    with pytest.raises(error, match=match):
        call(env)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"slip": -0.1}, "'slip' parameter of RobotNavigationEnv must be a float in"),
        ({"horizon": 0}, "'horizon'"),
        ({"penalty_length": 0.0}, "'penalty_length'"),
        ({"cliff": "absorb"}, "Did you mean 'absorbing'"),
        ({"render_mode": "human"}, "'render_mode'"),
        ({"start": (11.5, 0.5)}, "'start' parameter .* outside the goal disc"),
        ({"start": (5.0, 0.5), "cliff": "absorbing"}, "'start' parameter .* the cliff when"),
        ({"goal_center": (13.0, 0.5)}, "'goal_center'"),
        ({"cliff_box": (11.0, 1.0, 0.0, 1.0)}, "'cliff_box'"),
    ],
)
def test_bad_constructor_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RobotNavigationEnv(**kwargs)


def test_info_reports_a_fall_also_when_the_cliff_restarts():
    """With cliff="restart" the robot is back at the start after a fall, so in_cliff is False;
    info["fell"] says what happened (the penalty was paid)."""
    for cliff, in_cliff in (("restart", False), ("penalty", True)):
        env = RobotNavigationEnv(cliff=cliff, slip=0.0)
        env.reset(seed=0, options={"state": (5.0, 1.5)})
        _, r, _, _, info = env.step(1)  # down into the cliff
        assert info["fell"] and info["in_cliff"] is in_cliff and r < -1.0
        _, _, _, _, info = env.step(0)  # up: no fall
        assert not info["fell"]


def test_unclear_inputs_get_errors_naming_them():
    env = RobotNavigationEnv()
    rng = np.random.default_rng(0)
    with pytest.raises(InvalidParameterTypeError, match="'states' must be an array of real"):
        env.sample_transitions("abc", np.array([0]), 2, rng)
    with pytest.raises(InvalidParameterTypeError, match="'actions' must be an int array"):
        env.sample_transitions(np.ones((1, 2)), np.array([True]), 2, rng)  # bool: refused
    for bad in ("ab", (1 + 2j, 1.0)):
        with pytest.raises((InvalidParameterError, InvalidParameterTypeError),
                           match=r"options\['state'\]"):
            env.reset(options={"state": bad})


def test_unknown_reset_options_raise():
    with pytest.raises(InvalidParameterError, match=r"unknown options \['sate'\]; the valid key is 'state'"):
        RobotNavigationEnv().reset(options={"sate": (1.0, 1.0)})
