"""CoTransport-v1: API checks, seeding, rewards, termination, bad actions, pickling."""

import pickle
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cotransport_env import CoTransportEnv, TransportConfig

# Every test here on both backends (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("both_backends")


ENV_ID = "cotransport_env:CoTransport-v1"


def rollout(env, seed, steps, action_seed=0):
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        out.append(np.append(obs, r))
        if term or trunc:
            obs, _ = env.reset()
            out.append(obs)
    return out


@pytest.mark.parametrize(
    "kwargs", [{}, {"dim": 1, "n_robots": 2}, {"dim": 3, "n_robots": 4}, {"start": "paper"}]
)
def test_gymnasium_check_env_without_warnings(kwargs):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ENV_ID, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)


@pytest.mark.parametrize("kwargs", [{}, {"dim": 3, "n_robots": 5}])
def test_sb3_check_env_without_warnings(kwargs):
    from stable_baselines3.common.env_checker import check_env

    env = CoTransportEnv(**kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, warn=True)


def test_registered_on_import_and_make_without_prior_import():
    code = (
        "import gymnasium as gym\n"
        "env = gym.make('cotransport_env:CoTransport-v1', n_robots=4, dim=3, control_dt=0.01,"
        " command='paper')\n"
        "o, _ = env.reset(seed=0)\n"
        "assert o.shape == (4 * 3 + 12,), o.shape\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"
    import cotransport_env  # noqa: F401

    assert gym.make("CoTransport-v1").unwrapped.config == TransportConfig()


def test_unknown_keyword_raises_type_error():
    with pytest.raises(TypeError, match="unknown config keyword"):
        gym.make(ENV_ID, n_robot=3)
    with pytest.raises(TypeError, match="either config"):
        CoTransportEnv(config=TransportConfig(), dim=3)


def test_same_seed_same_rollout_different_seed_differs():
    a = rollout(CoTransportEnv(), seed=3, steps=150)
    b = rollout(CoTransportEnv(), seed=3, steps=150)
    c = rollout(CoTransportEnv(), seed=4, steps=150)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[0], c[0])


def test_observation_layout_matches_state():
    env = CoTransportEnv(n_robots=4, dim=3)
    obs, _ = env.reset(seed=1)
    obs, *_ = env.step(env.action_space.sample())
    parts = env.layout.unpack(obs)
    s = env.world_state()
    np.testing.assert_allclose(parts["robot_rel_pos"], s["robot_pos"] - s["object_pos"])
    np.testing.assert_allclose(parts["object_vel"], s["object_vel"])
    v, dv, _ = env.config.command.evaluate(
        np.array([s["time"]]), s["command_params"][None], env.config.dim
    )
    np.testing.assert_allclose(parts["command_vel"], v[0])
    np.testing.assert_allclose(parts["command_acc"], dv[0])
    np.testing.assert_allclose(parts["tracking_error"], s["object_vel"] - v[0])
    with pytest.raises(ValueError, match="last axis"):
        env.layout.unpack(obs[:-1])


def test_paper_start_is_section_five():
    env = CoTransportEnv(start="paper", command="paper")
    obs, info = env.reset(seed=0)
    s = env.world_state()
    np.testing.assert_array_equal(s["robot_pos"], [[-7, 1], [-9, 1], [-9, -1]])
    np.testing.assert_array_equal(s["object_pos"], [-8, 0])
    np.testing.assert_array_equal(s["object_vel"], [0, 0])
    np.testing.assert_allclose(info["command_velocity"], [-1.0, 0.0])


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_random_start_respects_theorem_bounds(dim):
    cfg = TransportConfig(dim=dim, n_robots=dim + 2, start_position_noise=0.07)
    env = CoTransportEnv(config=cfg)
    dirs = cfg.direction_matrix
    for seed in range(30):
        env.reset(seed=seed)
        s = env.world_state()
        off = s["robot_pos"] - s["object_pos"] - dirs * cfg.contact_radius
        assert np.linalg.norm(off, axis=1).max() < 0.07
        assert np.linalg.norm(s["object_vel"]) < cfg.start_velocity_noise


def test_reward_terms_add_up_and_info_keys():
    env = CoTransportEnv(action_penalty=0.3, penetration_penalty=2.0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    seen_pen = False
    for _ in range(100):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 6))
        terms = ("reward_tracking", "reward_action", "reward_penetration", "reward_termination")
        assert r == pytest.approx(sum(info[k] for k in terms), abs=1e-12)
        assert info["reward_tracking"] == pytest.approx(-info["tracking_error"])
        err = info["object_velocity"] - info["command_velocity"]
        assert info["tracking_error"] == pytest.approx(np.linalg.norm(err))
        seen_pen |= info["reward_penetration"] < 0
        if term or trunc:
            break
    assert seen_pen


def test_clipping_out_of_range_actions():
    a, b = CoTransportEnv(), CoTransportEnv()
    a.reset(seed=0)
    b.reset(seed=0)
    big = np.array([5.0, -7.0, 0.3, 2.0, -0.2, -3.0])
    oa, *_ = a.step(big)
    ob, *_ = b.step(np.clip(big, -1, 1))
    np.testing.assert_array_equal(oa, ob)


@pytest.mark.parametrize(
    "bad",
    [np.zeros(5), np.zeros((2, 3)), np.array([np.nan, 0, 0, 0, 0, 0]), np.full(6, np.inf)],
)
def test_bad_actions_raise_and_leave_state_untouched(bad):
    env = CoTransportEnv()
    env.reset(seed=0)
    before = env.world_state()
    with pytest.raises(ValueError, match="action must"):
        env.step(bad)
    after = env.world_state()
    for k in before:
        np.testing.assert_array_equal(before[k], after[k])
    with pytest.raises(TypeError, match="numeric"):
        env.step("fast")


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        CoTransportEnv().step(np.zeros(6))


def test_truncation_at_episode_seconds():
    env = CoTransportEnv(episode_seconds=1.0, control_dt=0.1, lost_contact_seconds=None)
    env.reset(seed=0)
    flags = [env.step(np.zeros(6))[3] for _ in range(10)]
    assert flags == [False] * 9 + [True]
    with pytest.raises(
        RuntimeError, match=r"call reset\(\) before step\(\) \(and after an episode ends\)"
    ):
        env.step(np.zeros(6))


def test_termination_when_object_is_lost_and_penalty():
    env = CoTransportEnv(lost_contact_seconds=0.5, max_separation=3.0)
    env.reset(seed=0)
    # All robots flee outward: contact ends, then 0.5 s later the episode terminates.
    outward = env.config.direction_matrix.ravel()
    steps = 0
    while True:
        steps += 1
        obs, r, term, trunc, info = env.step(outward)
        if term or trunc:
            break
    assert term and not trunc
    assert info["termination_reason"] == "lost_contact"  # not separation: 3 m is not reached
    assert np.linalg.norm(env.layout.unpack(obs)["robot_rel_pos"], axis=1).max() < 3.0
    remaining = env.config.episode_steps - steps
    assert info["reward_termination"] == pytest.approx(-1.0 * remaining)  # circle speed bound 1
    assert env.observation_space.contains(obs)


def test_termination_on_separation_bound():
    env = CoTransportEnv(lost_contact_seconds=None, max_separation=1.5)
    env.reset(seed=0)
    outward = env.config.direction_matrix.ravel()
    steps, term = 0, False
    while not term and steps < 100:
        obs, r, term, trunc, info = env.step(outward)
        steps += 1
    sep = np.linalg.norm(env.layout.unpack(obs)["robot_rel_pos"], axis=1).max()
    assert term and sep > 1.5 and steps < 20
    assert info["termination_reason"] == "separation"
    assert env.observation_space.contains(obs)


def test_pickle_roundtrip_continues_identically():
    env = CoTransportEnv(dim=3, n_robots=4)
    env.reset(seed=5)
    env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    a = np.full(12, 0.3)
    np.testing.assert_array_equal(env.step(a)[0], clone.step(a)[0])
    np.testing.assert_array_equal(env.reset()[0], clone.reset()[0])


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    dim=st.sampled_from([1, 2, 3]),
    extra=st.integers(0, 4),
    command=st.sampled_from(["paper", "constant", "circle", "lissajous", "random_smooth"]),
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(0.0, 3.0),
)
def test_long_random_rollouts_stay_finite_and_in_space(dim, extra, command, seed, scale):
    env = CoTransportEnv(dim=dim, n_robots=dim + 1 + extra, command=command, control_dt=0.1)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(600):
        obs, r, term, trunc, info = env.step(rng.uniform(-scale, scale, env.action_space.shape))
        assert np.isfinite(r) and np.all(np.isfinite(obs))
        assert env.observation_space.contains(obs)
        if term or trunc:
            obs, _ = env.reset()
