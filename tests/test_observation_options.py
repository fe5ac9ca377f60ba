"""The observation options (``observe_last_actions``, ``observe_robot_velocity``): what they
observe, checked against what the test itself sent and against the robots' own motion, in
every env and both backends; off by default (``CoTransport-v1`` unchanged)."""

import json

import gymnasium as gym
import numpy as np
import pytest

from baselines.qp_controller import DecentralizedQPController, QPController
from cotransport_env import CoTransportEnv, TransportConfig, cotransport_v1, task
from cotransport_env.pettingzoo_env import agent_observations
from cotransport_env.vector_env import CoTransportVectorEnv

FIXED = ("robot_rel_pos", "object_vel", "command_vel", "command_acc", "tracking_error")
# Every hidden parameter and stage of "hard" but the sensors (the motion is then exact).
QUIET_HARD = dict(scenario="hard", position_noise=0.0, velocity_noise=0.0)


def test_the_options_are_off_by_default_and_observe_nothing_new():
    env = gym.make("CoTransport-v1")
    assert env.unwrapped.layout.names == FIXED
    assert env.observation_space.shape == (14,)
    cfg = TransportConfig()
    assert cfg.observation_options() == {
        "observe_last_actions": 0,
        "observe_robot_velocity": False,
    }


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_the_options_change_no_episode(backend):
    # Same seed, same actions: the fixed part of the observation, the rewards and the ends
    # are those of the env without options, bitwise.
    plain = CoTransportEnv(backend=backend, **QUIET_HARD, episode_seconds=6.0)
    rich = CoTransportEnv(
        backend=backend,
        **QUIET_HARD,
        episode_seconds=6.0,
        observe_last_actions=3,
        observe_robot_velocity=True,
    )
    a, _ = plain.reset(seed=4)
    b, _ = rich.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(120):
        action = rng.uniform(-1.3, 1.3, plain.action_space.shape).astype(np.float32)
        a, ra, ta, tra, _ = plain.step(action)
        b, rb, tb, trb, _ = rich.step(action)
        np.testing.assert_array_equal(b[: a.size], a)
        assert (ra, ta, tra) == (rb, tb, trb)
        if ta or tra:
            break


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("k", [1, 3])
def test_the_last_actions_are_the_ones_sent_clipped_newest_first(backend, k):
    env = CoTransportEnv(backend=backend, scenario="delayed", observe_last_actions=k)
    obs, _ = env.reset(seed=1)
    lay = env.layout
    names = [f"last_action_{j}" for j in range(1, k + 1)]
    assert lay.names == (*FIXED, *names)
    for name in names:  # nothing commanded before the episode
        np.testing.assert_array_equal(obs[getattr(lay, name)], 0.0)
    rng = np.random.default_rng(3)
    sent = []
    for _ in range(12):
        action = rng.uniform(-1.5, 1.5, env.action_space.shape).astype(np.float32)
        obs, *_ = env.step(action)
        sent.insert(0, np.clip(action.astype(np.float64), -1.0, 1.0))
        for j, name in enumerate(names):
            want = sent[j] if j < len(sent) else np.zeros(action.size)
            np.testing.assert_array_equal(obs[getattr(lay, name)], want)
    obs, _ = env.reset(seed=2)
    np.testing.assert_array_equal(obs[lay.size - k * action.size :], 0.0)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_the_robot_velocity_is_how_far_the_robots_moved(backend):
    # Speed limits, delay and a failure, no sensor noise: the observed velocity is the
    # robots' displacement over the step divided by the step (the robots move at the velocity
    # they hold), zero for the failed robot once it failed, and below the commanded speed.
    cfg = TransportConfig(**QUIET_HARD, observe_robot_velocity=True, failure_window=(0.0, 0.1))
    env = CoTransportEnv(config=cfg, backend=backend)
    obs, _ = env.reset(seed=5)
    lay = env.layout
    np.testing.assert_array_equal(obs[lay.robot_vel], 0.0)
    sim = env.sim
    robot, from_step = sim.episode_failure[0]
    assert robot >= 0
    delay = int(sim.episode_action_delay[0])
    rng = np.random.default_rng(6)
    held_still = 0
    for t in range(40):
        before = env.world_state()["robot_pos"]
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, _, term, trunc, _ = env.step(action)
        moved = (env.world_state()["robot_pos"] - before) / cfg.control_dt
        vel = obs[lay.robot_vel].reshape(cfg.n_robots, cfg.dim)
        np.testing.assert_allclose(vel, moved, rtol=1e-9, atol=1e-12)
        speed = np.abs(vel).max()
        assert speed <= cfg.max_robot_speed + 1e-12
        if t >= from_step:
            np.testing.assert_array_equal(vel[robot], 0.0)
            held_still += 1
        if t < delay:  # the delay line starts empty: nothing arrives yet
            np.testing.assert_array_equal(vel, 0.0)
        if term or trunc:
            break
    assert held_still > 0


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_the_robot_velocity_carries_the_velocity_noise(backend):
    # Robots standing still: what is observed is the noise alone, N(0, sigma) truncated at
    # 3 sigma, fresh each step; the observation space still holds it.
    sigma = 0.05
    vec = CoTransportVectorEnv(
        num_envs=64,
        scenario="noisy",
        velocity_noise=sigma,
        observe_robot_velocity=True,
        backend=backend,
    )
    obs, _ = vec.reset(seed=0)
    samples = [obs[:, vec.layout.robot_vel]]
    for _ in range(20):
        obs, *_ = vec.step(np.zeros(vec.action_space.shape))
        samples.append(obs[:, vec.layout.robot_vel])
    z = np.concatenate(samples).ravel() / sigma
    assert abs(z.mean()) < 0.05 and abs(z.std() - 1.0) < 0.05, (z.mean(), z.std())
    assert np.abs(z).max() <= 3.0 + 1e-9
    assert np.corrcoef(samples[1].ravel(), samples[2].ravel())[0, 1] < 0.1
    assert vec.single_observation_space.contains(obs[0])


def test_both_backends_agree_with_the_options_in_the_vector_env():
    kw = dict(num_envs=5, scenario="hard", observe_last_actions=2, observe_robot_velocity=True)
    envs = [CoTransportVectorEnv(**kw, backend=b) for b in ("numpy", "numba")]
    assert envs[1].sim.backend == "numba"
    obs = [e.reset(seed=7)[0] for e in envs]
    np.testing.assert_array_equal(obs[0], obs[1])
    rng = np.random.default_rng(8)
    for _ in range(150):  # with autoresets: a reset copy's memory is empty again
        action = rng.uniform(-1.2, 1.2, envs[0].action_space.shape)
        out = [e.step(action) for e in envs]
        np.testing.assert_array_equal(out[0][0], out[1][0])
        np.testing.assert_array_equal(out[0][1], out[1][1])


def test_each_agent_observes_its_own_options_and_the_others():
    par = cotransport_v1.parallel_env(
        scenario="delayed", observe_last_actions=2, observe_robot_velocity=True, observe_others=True
    )
    observations, _ = par.reset(seed=0)
    lay, glob = par.agent_layout, par.layout
    n, d = par.config.n_robots, par.config.dim
    for _ in range(5):
        actions = {a: par.action_space(a).sample() for a in par.agents}
        observations, *_ = par.step(actions)
    state = glob.unpack(par.state())
    for i, agent in enumerate(par.agents):
        mine = lay.unpack(observations[agent])
        others = [(i + j) % n for j in range(1, n)]
        for name in ("last_action_1", "last_action_2", "robot_vel"):
            np.testing.assert_array_equal(mine[name], state[name][i])
            np.testing.assert_array_equal(mine["others_" + name], state[name][others])
        np.testing.assert_allclose(mine["last_action_1"], np.clip(actions[agent], -1, 1))
    assert par.observation_space(par.agents[0]).shape == (lay.size,)
    assert lay.size == (1 + 2 + 1) * d + d + 4 * d + (n - 1) * (1 + 2 + 1) * d


def test_the_baseline_reads_neither_option():
    cfg = TransportConfig(scenario="delayed")
    rich_cfg = cfg.replace(observe_last_actions=2, observe_robot_velocity=True)
    plain, rich = CoTransportEnv(config=cfg), CoTransportEnv(config=rich_cfg)
    a, _ = plain.reset(seed=3)
    b, _ = rich.reset(seed=3)
    qp, qp_rich = QPController(cfg), QPController(rich_cfg)
    # The decentralised controller on each agent's observation, with the options and without.
    multi, multi_rich = DecentralizedQPController(cfg), DecentralizedQPController(rich_cfg)
    assert multi_rich.layout.size == cotransport_v1.parallel_env(config=rich_cfg).agent_layout.size
    for _ in range(30):
        act, _ = qp.predict(a)
        act_rich, _ = qp_rich.predict(b)
        np.testing.assert_array_equal(act, act_rich)
        own = multi.predict(agent_observations(a[None], cfg)[0])[0]
        own_rich = multi_rich.predict(agent_observations(b[None], rich_cfg)[0])[0]
        np.testing.assert_array_equal(own, own_rich)
        a, *_ = plain.step(act)
        b, *_ = rich.step(act_rich)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        (dict(observe_last_actions=-1), ValueError, r"observe_last_actions must be in \[0, 16\]"),
        (dict(observe_last_actions=17), ValueError, "observe_last_actions"),
        (dict(observe_last_actions=1.0), TypeError, "observe_last_actions must be an int"),
        (dict(observe_last_actions=True), TypeError, "observe_last_actions must be an int"),
        (dict(observe_robot_velocity=1), TypeError, "observe_robot_velocity must be a bool"),
        (dict(observe_robot_velocity="yes"), TypeError, "observe_robot_velocity"),
    ],
)
def test_bad_options_are_refused(kwargs, error, match):
    with pytest.raises(error, match=match):
        TransportConfig(**kwargs)
    with pytest.raises(error, match=match):
        gym.make("CoTransport-v1", **kwargs)


def test_records_keep_the_options_and_older_records_mean_none():
    cfg = TransportConfig(scenario="failure", observe_last_actions=2, observe_robot_velocity=True)
    record = json.loads(json.dumps(cfg.to_record()))
    assert TransportConfig.from_record(record) == cfg
    old = {k: v for k, v in record.items() if not k.startswith("observe_")}
    assert TransportConfig.from_record(old) == cfg.replace(
        observe_last_actions=0, observe_robot_velocity=False
    )


def test_the_docstring_tables_name_the_options():
    doc = CoTransportEnv.__doc__
    assert "``last_action_<j>``" in doc and "``robot_vel``" in doc
    assert "``others_last_action_<j>``" in cotransport_v1.parallel_env().__class__.__doc__
    # The layout from a config, not the declaration's tuple: the options' fields come last.
    fields = task.BUILTIN.observed(TransportConfig(observe_last_actions=2))
    assert [f.name for f in fields][-2:] == ["last_action_1", "last_action_2"]


def test_a_run_trained_with_an_option_loads_and_is_evaluated_with_it(tmp_path, tiny_ppo_hp):
    # The run's record carries the options; load_run's policy needs them observed, and the
    # evaluation gives a policy its own (the episodes are the same without them).
    from training.evaluation import evaluate_policy_on, evaluation_suite
    from training.policies import load_run
    from training.train_ppo import Args, main

    small = {**tiny_ppo_hp, "total_timesteps": 128}
    hp = tmp_path / "hp.json"
    hp.write_text(json.dumps(small))
    env_kwargs = {"episode_seconds": 1.0, "observe_last_actions": 2, "observe_robot_velocity": True}
    out = main(
        Args(
            mode="residual",
            seed=1,
            out=tmp_path / "run",
            config=hp,
            scenario="delayed",
            progress_bar=False,
            env_kwargs=json.dumps(env_kwargs),
        )
    )
    record = json.loads((out / "args.json").read_text())
    assert record["env_config"]["observe_last_actions"] == 2
    assert record["obs_size"] == 14 + 3 * 6
    policy = load_run(out)
    assert policy.config.observe_robot_velocity is True
    config, seeds = evaluation_suite(n_random=2, episode_seconds=1.0, scenario="delayed").groups[
        "random"
    ]
    assert config.observe_last_actions == 0
    res = evaluate_policy_on(policy, config, seeds)
    assert np.isfinite(res.returns).all()
    plain = CoTransportEnv(config=config)
    obs, _ = plain.reset(seed=0)
    with pytest.raises(ValueError, match=r"observation must have shape \(32,\)"):
        policy.predict(obs)
