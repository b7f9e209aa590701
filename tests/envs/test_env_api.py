"""Conformance over every registered riskrl environment (as Gymnasium's test_all_env_api)."""

from __future__ import annotations

import importlib.util

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import riskrl  # noqa: F401  (registers the environments)
from riskrl.envs import ENV_IDS, has_weak_simulator

QUICK_KWARGS = {"riskrl/RiskyHalfCheetah-v0": {"horizon": 50}}


def _make(env_id):
    if env_id == "riskrl/RiskyHalfCheetah-v0" and importlib.util.find_spec("mujoco") is None:
        pytest.skip("mujoco is not installed (pip install 'riskrl[mujoco]')")
    return gymnasium.make(env_id, **QUICK_KWARGS.get(env_id, {}))


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_registered_env_passes_check_env(env_id):
    env = _make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_env_declares_horizon_and_reward_bounds(env_id):
    env = _make(env_id).unwrapped
    assert isinstance(env.horizon, int) and env.horizon >= 1
    r_min, r_max = env.reward_bounds
    assert np.isfinite(r_min) and np.isfinite(r_max) and r_min <= r_max
    if hasattr(env, "model"):  # a tabular model: exactly the range of its reward table
        assert (r_min, r_max) == (float(env.model.R.min()), float(env.model.R.max()))
    env.close()


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_episode_rewards_within_bounds_and_seeded(env_id):
    env = _make(env_id)
    base = env.unwrapped
    r_min, r_max = base.reward_bounds

    def episode(seed):
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        rewards, observations = [], [np.asarray(obs, dtype=float).copy()]
        for _ in range(base.horizon):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            rewards.append(float(reward))
            observations.append(np.asarray(obs, dtype=float).copy())
            if terminated or truncated:
                break
        return np.array(rewards), observations

    rewards, obs_a = episode(11)
    rewards_b, obs_b = episode(11)
    np.testing.assert_array_equal(rewards, rewards_b)
    for a, b in zip(obs_a, obs_b):
        np.testing.assert_array_equal(a, b)
    if env_id != "riskrl/RiskyHalfCheetah-v0":  # its bounds are documented as approximate
        assert rewards.min() >= r_min - 1e-12 and rewards.max() <= r_max + 1e-12
    env.close()


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_weak_simulator_shapes_and_episode_untouched(env_id):
    env = _make(env_id)
    base = env.unwrapped
    if not has_weak_simulator(base):
        pytest.skip(f"{env_id} has no weak simulator")
    obs, _ = env.reset(seed=0)
    obs = np.asarray(obs)
    states = np.stack([obs, obs, obs])
    actions = np.array([0, 1, 0])
    snapshot = np.asarray(env.reset(seed=5)[0]).copy()
    rng = np.random.default_rng(0)
    next_states, rewards, terminated = base.sample_transitions(snapshot[None].repeat(3, 0), actions, 7, rng, step=0)
    assert next_states.shape == (3, 7, *obs.shape)
    assert rewards.shape == (3, 7) and terminated.shape == (3, 7)
    assert terminated.dtype == bool
    r_min, r_max = base.reward_bounds
    assert rewards.min() >= r_min - 1e-12 and rewards.max() <= r_max + 1e-12
    # The running episode continues exactly as if the simulator had not been called: the
    # episode's generator is not touched (this also covers Forex, whose step is a replay)
    # and the next step gives the same observation, reward, flags and info.
    env.reset(seed=5)
    ref = env.step(1)
    env.reset(seed=5)
    before = base.np_random.bit_generator.state
    base.sample_transitions(states, actions, 7, np.random.default_rng(1), step=0)
    assert base.np_random.bit_generator.state == before
    got = env.step(1)
    np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(ref[0]))
    assert got[1:4] == ref[1:4]
    assert got[4].keys() == ref[4].keys()
    for key, value in ref[4].items():
        np.testing.assert_array_equal(np.asarray(got[4][key]), np.asarray(value))
    env.close()


def _run_to_the_end(env, seed):
    env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(env.unwrapped.horizon):
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            return


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_step_after_the_end_is_one_error_type_everywhere(env_id):
    """Every env raises EpisodeEndedError: a ValueError and Gymnasium's ResetNeeded (forex
    raised the second alone, the others the first alone)."""
    from riskrl.errors import EpisodeEndedError

    base = _make(env_id).unwrapped
    _run_to_the_end(base, 3)
    while not getattr(base, "_done", False) and env_id == "riskrl/RobotNavigation-v0":
        base.step(base.action_space.sample())  # (navigation ends only at the goal/cliff)
    with pytest.raises(EpisodeEndedError, match="reset") as info:
        for _ in range(base.horizon + 1):
            base.step(base.action_space.sample())
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, gymnasium.error.ResetNeeded)
    base.close()


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_reset_options_are_checked_everywhere(env_id):
    from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

    base = _make(env_id).unwrapped
    with pytest.raises(InvalidParameterError, match=r"unknown options \['sate'\]"):
        base.reset(seed=0, options={"sate": 1})
    with pytest.raises(InvalidParameterTypeError, match="'options' .* must be a dict"):
        base.reset(seed=0, options=[("state", 1)])
    base.reset(seed=0, options={})
    base.close()


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_copies_mid_episode_continue_identically(env_id):
    """deepcopy and pickle (vector envs, Ray) of an env mid-episode: the copy's rewards and
    observations are the original's, bit for bit (HalfCheetah's physics used to restart)."""
    import copy
    import pickle

    env = _make(env_id)
    env.reset(seed=5)
    env.action_space.seed(5)
    env.step(env.action_space.sample())  # (the default tabular model has H = 3)
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    env.action_space.seed(9)
    actions = [env.action_space.sample() for _ in range(6)]

    def rollout(e):
        out = []
        for a in actions:
            obs, r, terminated, truncated, _ = e.step(a)
            out.append((np.asarray(obs, dtype=float).copy(), float(r)))
            if terminated or truncated:
                break
        return out

    ref = rollout(env)
    for c in copies:
        got = rollout(c)
        assert len(got) == len(ref)
        for (o1, r1), (o2, r2) in zip(ref, got, strict=True):
            np.testing.assert_array_equal(o1, o2)
            assert r1 == r2
    env.close()


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_step_before_the_first_reset_is_refused_everywhere(env_id):
    """The unwrapped envs refuse a step before reset, as forex did (Navigation, Tabular and
    HalfCheetah stepped from their default state with an unseeded generator)."""
    from riskrl.errors import EpisodeEndedError

    base = _make(env_id).unwrapped
    with pytest.raises(EpisodeEndedError, match=r"before reset\(\)"):
        base.step(base.action_space.sample())
    base.reset(seed=0)
    base.step(base.action_space.sample())
    base.close()


DISCRETE_IDS = sorted(i for i in ENV_IDS if i != "riskrl/RiskyHalfCheetah-v0")


@pytest.mark.parametrize("env_id", DISCRETE_IDS)
def test_discrete_actions_accept_and_refuse_the_same_forms_everywhere(env_id):
    """One check for every discrete env (forex refused np.array([1]), which Navigation and
    Tabular accepted): int forms of shape () or (1,) step alike; bools, floats, longer arrays
    are TypeErrors and out-of-range ints ValueErrors, naming the range."""
    from riskrl.errors import InvalidParameterError, InvalidParameterTypeError

    base = _make(env_id).unwrapped
    n = int(base.action_space.n)
    outcomes = []
    for form in (1, np.int64(1), np.array(1), np.array([1]), np.array([1], dtype=np.int32)):
        base.reset(seed=4)
        obs, reward, *_ = base.step(form)
        outcomes.append((np.asarray(obs, dtype=float).tolist(), reward))
    assert all(o == outcomes[0] for o in outcomes)
    base.reset(seed=4)
    for bad in (True, np.bool_(True), 1.0, np.array([1.0]), np.array([1, 0]), "1", None):
        with pytest.raises(InvalidParameterTypeError, match=rf"action.* must be an int in \[0, {n - 1}\]"):
            base.step(bad)
    for bad in (n, -1, np.array([n])):
        with pytest.raises(InvalidParameterError, match=rf"action.* must be an int in \[0, {n - 1}\]"):
            base.step(bad)
    base.close()


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_weak_simulator_answers_an_empty_batch_with_empty_arrays(env_id):
    """N = 0 pairs give arrays of N = 0 rows everywhere (forex raised)."""
    base = _make(env_id).unwrapped
    if not has_weak_simulator(base):
        pytest.skip(f"{env_id} has no weak simulator")
    obs = np.asarray(base.reset(seed=0)[0])
    states = np.empty((0, *obs.shape), dtype=obs.dtype)
    next_states, rewards, terminated = base.sample_transitions(
        states, np.empty(0, dtype=np.intp), 3, np.random.default_rng(0), step=0)
    assert next_states.shape == (0, 3, *obs.shape)
    assert rewards.shape == terminated.shape == (0, 3)
    assert rewards.dtype == np.float64 and terminated.dtype == np.bool_
    base.close()
