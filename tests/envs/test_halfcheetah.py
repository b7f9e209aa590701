"""riskrl/RiskyHalfCheetah-v0: API conformance, the O-RAAC risk mechanism, seeding, extras."""

from __future__ import annotations

import sys

import gymnasium
import numpy as np
import pytest

import riskrl  # noqa: F401  (registers the environments)
from riskrl.errors import InvalidParameterError, MissingDependencyError

pytest.importorskip("mujoco")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from riskrl.envs.halfcheetah import RiskyHalfCheetahEnv, risky_forward_reward  # noqa: E402

ENV_ID = "riskrl/RiskyHalfCheetah-v0"


def _binomial_ok(k: int, n: int, p: float, z: float = 4.5) -> bool:
    return abs(k - n * p) <= z * np.sqrt(n * p * (1 - p))


def test_check_env_and_declared_attributes():
    env = gymnasium.make(ENV_ID, horizon=30)
    check_env(env.unwrapped, skip_render_check=True)
    base = env.unwrapped
    assert base.horizon == 30
    assert base.reward_bounds == pytest.approx((-70.6, 20.0))
    assert env.observation_space.shape == (17,) and env.action_space.shape == (6,)
    env.close()


def test_render_modes_are_known_before_construction():
    """gymnasium.make checks render_mode against the class's metadata: it used to be empty,
    so every render mode warned that it was not among the possible ones."""
    assert RiskyHalfCheetahEnv.metadata["render_modes"] == gymnasium.make(
        "HalfCheetah-v5").unwrapped.metadata["render_modes"]
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        env = gymnasium.make(ENV_ID, render_mode="rgb_array")
    assert env.unwrapped.metadata["render_fps"] == RiskyHalfCheetahEnv.metadata["render_fps"]
    env.close()



@pytest.mark.parametrize("kwargs, bounds", [
    ({"forward_reward_weight": 3.0}, (-70.6, 60.0)),     # 3 * 20 m/s above, the penalty below
    ({"forward_reward_weight": 5.0}, (-100.6, 100.0)),   # -5 * 20 below the penalty
    ({"risk_penalty": 50.0}, (-20.6, 50.0)),             # a "penalty" that pays more than speed
    ({"ctrl_cost_weight": 1.0}, (-76.0, 20.0)),          # six torques at most 1 each
])
def test_reward_bounds_follow_the_reward_weights(kwargs, bounds):
    env = gymnasium.make(ENV_ID, horizon=2, **kwargs)
    assert env.unwrapped.reward_bounds == pytest.approx(bounds)
    env.close()


def test_infinite_parameters_are_refused():
    with pytest.raises(InvalidParameterError, match="'risk_penalty'.*Got -inf"):
        gymnasium.make(ENV_ID, risk_penalty=-np.inf)


def test_risk_mechanism_with_stubbed_velocity():
    rng = np.random.default_rng(0)
    n = 200_000
    v = rng.uniform(0.0, 8.0, n)
    v[:10] = 4.0  # the threshold itself is not risky (strictly above 4)
    u = rng.random(n)
    reward, event = risky_forward_reward(v, v, u)
    risky = v > 4.0
    assert not event[~risky].any()
    assert _binomial_ok(int(event.sum()), int(risky.sum()), 0.05)
    np.testing.assert_array_equal(reward[event], -70.0)
    np.testing.assert_array_equal(reward[~event], v[~event])
    # The event is exactly {v > 4 and U < 0.05}: a re-derivation.
    np.testing.assert_array_equal(event, (v > 4.0) & (u < 0.05))
    reward2, event2 = risky_forward_reward(v, v, u, risk_velocity=2.0, risk_prob=0.5,
                                           risk_penalty=-5.0)
    assert _binomial_ok(int(event2.sum()), int((v > 2).sum()), 0.5)
    np.testing.assert_array_equal(reward2[event2], -5.0)


def _forced_run(seed: int, n_steps: int, speed: float | None):
    env = RiskyHalfCheetahEnv(horizon=n_steps)
    env.reset(seed=seed)
    out = []
    for _ in range(n_steps):
        if speed is not None:  # push the torso forward: x-velocity well above 4
            qvel = env.data.qvel.copy()
            qvel[0] = speed
            env.set_state(env.data.qpos.copy(), qvel)
        obs, reward, terminated, truncated, info = env.step(np.zeros(6, dtype=np.float32))
        out.append((reward, info["risk_event"], info["risky"], info["x_velocity"],
                    info["reward_forward"], info["reward_forward_nominal"], info["reward_ctrl"],
                    obs.copy()))
    env.close()
    return out, truncated


def test_risk_event_frequency_when_forced_fast():
    steps, truncated = _forced_run(seed=3, n_steps=3000, speed=10.0)
    assert truncated
    risky = np.array([s[2] for s in steps])
    events = np.array([s[1] for s in steps])
    rewards = np.array([s[0] for s in steps])
    assert risky.mean() > 0.99
    assert _binomial_ok(int(events.sum()), int(risky.sum()), 0.05)
    assert not events[~risky].any()
    fwd = np.array([s[4] for s in steps])
    ctrl = np.array([s[6] for s in steps])
    np.testing.assert_array_equal(fwd[events], -70.0)
    np.testing.assert_allclose(rewards, fwd + ctrl)
    nominal = np.array([s[5] for s in steps])
    np.testing.assert_allclose(nominal, [s[3] for s in steps])  # forward weight 1: v
    np.testing.assert_array_equal(fwd[~events], nominal[~events])


def test_no_events_when_slow():
    steps, _ = _forced_run(seed=0, n_steps=300, speed=None)  # zero torque: the cheetah stands
    assert max(abs(s[3]) for s in steps) < 4.0
    assert not any(s[1] for s in steps)


def test_seeds_reproduce_and_differ():
    a, _ = _forced_run(seed=7, n_steps=400, speed=9.0)
    b, _ = _forced_run(seed=7, n_steps=400, speed=9.0)
    c, _ = _forced_run(seed=8, n_steps=400, speed=9.0)
    for x, y in zip(a, b):
        assert x[:7] == y[:7]
        np.testing.assert_array_equal(x[7], y[7])
    assert [s[1] for s in a] != [s[1] for s in c]


def test_gymnasium_make_truncates_at_horizon():
    env = gymnasium.make(ENV_ID, horizon=7)
    env.reset(seed=0)
    flags = [env.step(env.action_space.sample())[3] for _ in range(7)]
    assert flags == [False] * 6 + [True]
    env.close()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"horizon": 0}, r"'horizon' parameter of RiskyHalfCheetahEnv must be an int in \[1, inf\)"),
        ({"risk_prob": 1.5}, r"'risk_prob' .* a float in \[0, 1\]. Got 1.5"),
        ({"horizon": 2.5}, r"'horizon'"),
    ],
)
def test_bad_parameters(kwargs, match):
    with pytest.raises((InvalidParameterError, TypeError), match=match):
        RiskyHalfCheetahEnv(**kwargs)


def test_bad_action_shape_and_type():
    """None said 'must have shape (6,)' (an InvalidParameterError, as for a short array)."""
    env = RiskyHalfCheetahEnv(horizon=5)
    env.reset(seed=0)
    with pytest.raises(InvalidParameterError, match=r"action must have shape \(6,\)"):
        env.step(np.zeros(3))
    for bad in (None, "fast", ["a"] * 6):
        with pytest.raises(TypeError, match=r"action must be an array of floats of shape "
                                            r"\(6,\)"):
            env.step(bad)
    env.close()


@pytest.mark.parametrize(("value", "match"), [
    (np.nan, r"must be finite\. Got .* clipping does not help"),  # (ClipAction keeps NaN)
    (np.inf, r"must be finite"),
    (1.5, r"in the action box \[-1.0, 1.0\]\^6\. Got .*; clip it"),
    (-100.0, r"in the action box"),
])
def test_bad_action_values(value, match):
    """Non-finite or out-of-box actions raise (MuJoCo clamped the control but charged the
    control cost of the raw action: -6000 against reward_bounds (-70.6, 20))."""
    env = RiskyHalfCheetahEnv(horizon=5)
    env.reset(seed=0)
    action = np.zeros(6)
    action[2] = value
    with pytest.raises(InvalidParameterError, match=match):
        env.step(action)
    lo, hi = env.reward_bounds
    assert lo <= env.step(np.ones(6))[1] <= hi  # the box's corner is fine
    env.close()


def test_step_after_the_horizon_raises():
    env = RiskyHalfCheetahEnv(horizon=3)
    env.reset(seed=0)
    assert [env.step(np.zeros(6))[3] for _ in range(3)] == [False, False, True]
    with pytest.raises(InvalidParameterError, match=r"after the episode ended; call reset"):
        env.step(np.zeros(6))
    env.reset(seed=1)
    env.step(np.zeros(6))
    env.close()


def test_missing_mujoco_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)  # `import mujoco` now raises ImportError
    for name in [m for m in sys.modules if m.startswith("gymnasium.envs.mujoco")]:
        monkeypatch.delitem(sys.modules, name)
    with pytest.raises(MissingDependencyError, match=r'pip install "riskrl\[mujoco\]"'):
        RiskyHalfCheetahEnv()
    with pytest.raises(MissingDependencyError, match=r"riskrl\[mujoco\]"):
        gymnasium.make(ENV_ID)
    assert isinstance(MissingDependencyError("x"), ImportError)


def test_copies_keep_mujoco_warnings_out_of_stderr_and_the_working_directory(
        tmp_path, monkeypatch, capfd):
    """deepcopy and pickle rebuild the MuJoCo env inside the warning capture too (they
    printed the model's 'settotalmass' warning and wrote MUJOCO_LOG.TXT in the cwd)."""
    import copy
    import pickle

    monkeypatch.chdir(tmp_path)
    env = RiskyHalfCheetahEnv(horizon=20)
    env.reset(seed=0)
    env.step(np.zeros(6))
    capfd.readouterr()
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert "WARNING" not in capfd.readouterr().err
    action = np.full(6, 0.3)
    rewards = [e.step(action)[1] for e in (env, *copies)]
    assert rewards[0] == rewards[1] == rewards[2]
