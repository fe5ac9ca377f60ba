"""The scenarios of cotransport_env.task (config ``scenario`` and its knobs): physics against
closed-form solutions and finer steps, every hidden parameter and action stage against what
it must do to the world, the sensor noise's statistics, and the envs' agreement."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats

from cotransport_env import TransportConfig, task
from cotransport_env.dynamics import _step_rk4, step_zoh
from cotransport_env.pettingzoo_env import CoTransportParallelEnv
from cotransport_env.sim import TransportSim
from cotransport_env.vector_env import CoTransportVectorEnv

NON_NOMINAL = [s for s in task.SCENARIO_NAMES if s != "nominal"]


def _sim(seed=0, batch=1, **kwargs):
    sim = TransportSim(TransportConfig(**kwargs), batch)
    sim.reset_many(range(batch), [np.random.default_rng(seed + k) for k in range(batch)])
    return sim


# ---------------------------------------------------------------------------- config
def test_presets_fill_the_knobs_and_explicit_knobs_win():
    hard = TransportConfig(scenario="hard")
    for name, value in task.SCENARIOS["hard"].items():
        assert getattr(hard, name) == value
    assert not hard.is_nominal and TransportConfig().is_nominal
    mixed = TransportConfig(scenario="delayed", action_delay=(3, 3))
    assert mixed.action_delay == (3, 3)
    # A knob set to its neutral value is the nominal task whatever the name says.
    assert TransportConfig(scenario="delayed", action_delay=(0, 0)).is_nominal
    # replace() re-derives the knobs that were not given from the new scenario ...
    assert TransportConfig(scenario="hard").replace(scenario="noisy").action_delay == (0, 0)
    # ... and keeps the given ones.
    assert mixed.replace(scenario="nominal").action_delay == (3, 3)
    # The stiffest contact a scenario can draw sets the substep.
    assert TransportConfig(scenario="mismatch").n_substeps == 3
    assert TransportConfig().n_substeps == 2


def test_records_round_trip_and_old_records_are_nominal():
    for name in task.SCENARIO_NAMES:
        cfg = TransportConfig(scenario=name)
        assert TransportConfig.from_record(cfg.to_record()) == cfg
    old = TransportConfig().to_record()
    for key in ["scenario", *(k.name for k in task.KNOBS)]:
        del old[key]
    assert TransportConfig.from_record(old) == TransportConfig()


@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"scenario": "windy"}, ValueError),
        ({"scenario": 3}, ValueError),
        ({"contact_gain_scale": (0.0, 2.0)}, ValueError),
        ({"contact_gain_scale": (2.0, 1.0)}, ValueError),
        ({"contact_gain_scale": 2.0}, ValueError),
        ({"speed_limit_scale": (0.5, 1.5)}, ValueError),
        ({"speed_limit_scale": (0.1, 0.5)}, ValueError),  # slower than the command
        ({"position_noise": -0.1}, ValueError),
        ({"velocity_noise": float("nan")}, ValueError),
        ({"action_delay": (1.5, 2)}, TypeError),
        ({"action_delay": (2, 1)}, ValueError),
        ({"action_delay": (0, 400)}, ValueError),  # as long as the episode
        ({"object_drag": "a"}, TypeError),
        ({"disturbance_period": 0.0}, ValueError),
        ({"robot_failure": 1}, TypeError),
        ({"failure_window": (0.5, 1.5)}, ValueError),
        ({"failure_window": (0.8, 0.2)}, ValueError),
    ],
)
def test_bad_knobs_are_refused_naming_them(kwargs, error):
    with pytest.raises(error, match=next(iter(kwargs)).split("_")[0]):
        TransportConfig(**kwargs)


# ---------------------------------------------------------------------------- draws
@pytest.mark.parametrize("scenario", NON_NOMINAL)
def test_a_scenario_draws_after_the_start_and_command(scenario):
    # Same seed: the same start and command as the nominal task (the hidden parameters'
    # uniforms come after), so the scenarios differ only in what they add.
    a, b = _sim(3, 4), _sim(3, 4, scenario=scenario)
    for name in ("robot_pos", "object_vel", "command_params", "command_vel"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_hidden_parameters_are_drawn_from_their_ranges_and_not_observed():
    sim = _sim(0, 4000, scenario="hard")
    nominal = TransportConfig()
    gain = sim.episode_contact_gain / nominal.contact_gain
    assert 0.5 <= gain.min() and gain.max() <= 2.0
    # Log-uniform: log(gain) uniform on [log 0.5, log 2], mean 0.
    assert abs(np.log(gain).mean()) < 0.03
    assert stats.kstest(np.log(gain), stats.uniform(np.log(0.5), np.log(4)).cdf).pvalue > 1e-3
    assert 0.6 <= sim.episode_speed_scale.min() and sim.episode_speed_scale.max() <= 1.0
    assert set(np.unique(sim.episode_action_delay)) == {1, 2}
    robot, step = sim.episode_failure[:, 0], sim.episode_failure[:, 1]
    assert set(np.unique(robot)) == {0, 1, 2}
    assert 100 <= step.min() and step.max() <= 300
    assert np.all(np.abs(sim.episode_force_amplitude) <= 0.5)
    assert sim.layout.size == TransportSim(nominal).layout.size


# ---------------------------------------------------------------------------- physics
def test_drag_and_force_match_the_closed_form_without_contact():
    # dv/dt = -c v + A sin(w t + phi): v(t) = v_p(t) + (v0 - v_p(0)) e^{-ct}.
    c, w = 0.7, 2 * np.pi / 3.0
    amp, phase = np.array([[0.4, -0.3]]), np.array([[0.2, 1.1]])
    v0, t0, dt = np.array([[0.5, -0.2]]), 1.3, 0.05
    far = np.array([[[5.0, 5.0], [-5.0, 5.0], [0.0, -5.0]]])  # no contact
    p, v = np.zeros((1, 2)), v0.copy()

    def v_p(t):
        x = w * t + phase
        return amp * (c * np.sin(x) - w * np.cos(x)) / (c * c + w * w)

    t = t0
    for _ in range(40):
        _, p, v = step_zoh(far, p, v, np.zeros((1, 3, 2)), dt, 2, 0.8, 30.0, c,
                           (amp, phase, w, np.array([t])))  # fmt: skip
        t += dt
    exact = v_p(t) + (v0 - v_p(t0)) * np.exp(-c * (t - t0))
    np.testing.assert_allclose(v, exact, rtol=0, atol=1e-9)


def test_the_rk4_form_equals_the_nystrom_form_without_disturbance():
    rng = np.random.default_rng(0)
    rp = rng.normal(0, 0.5, (16, 3, 2))
    op, ov, rv = np.zeros((16, 2)), rng.normal(0, 0.3, (16, 2)), rng.normal(0, 1, (16, 3, 2))
    a = step_zoh(rp, op, ov, rv, 0.05, 2, 0.8, 30.0)
    b = _step_rk4(rp, op, ov, rv, 0.05, 2, 0.8, 30.0, 0.0, None)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-13)


def test_disturbed_contact_dynamics_converge_with_the_substep():
    rng = np.random.default_rng(1)
    rp = np.array([[[0.7, 0.0], [-0.35, 0.6], [-0.35, -0.6]]])
    op, ov = np.zeros((1, 2)), np.array([[0.2, 0.1]])
    rv = rng.normal(0, 0.5, (1, 3, 2))
    force = (np.array([[0.5, -0.4]]), np.array([[0.3, 2.0]]), 0.6, np.array([2.0]))
    ref = _step_rk4(rp, op, ov, rv, 0.2, 512, 0.8, np.array([45.0]), 0.5, force)
    errs = [
        np.abs(
            _step_rk4(rp, op, ov, rv, 0.2, n, 0.8, np.array([45.0]), 0.5, force)[2] - ref[2]
        ).max()
        for n in (8, 16, 32)
    ]
    assert errs[2] < 1e-6
    # At least second order (the contact force has kinks, so not always fourth).
    assert errs[0] / errs[1] > 3.5 and errs[1] / errs[2] > 3.5


def test_a_per_copy_contact_gain_is_each_copy_with_its_own_gain():
    rng = np.random.default_rng(2)
    rp, ov = rng.normal(0, 0.5, (2, 3, 2)), rng.normal(0, 0.3, (2, 2))
    rv, op = rng.normal(0, 1, (2, 3, 2)), np.zeros((2, 2))
    both = step_zoh(rp, op, ov, rv, 0.05, 3, 0.8, np.array([20.0, 55.0]))
    for k, g in enumerate((20.0, 55.0)):
        one = step_zoh(rp[k : k + 1], op[k : k + 1], ov[k : k + 1], rv[k : k + 1], 0.05, 3, 0.8, g)
        for x, y in zip(both, one, strict=True):
            np.testing.assert_array_equal(x[k : k + 1], y)


# ---------------------------------------------------------------------------- action stages
def test_speed_limits_scale_each_robot():
    sim = _sim(0, 3, scenario="mismatch")
    before = sim.robot_pos.copy()
    a = np.full((3, 6), 0.5)
    sim.act(a)
    moved = (sim.robot_pos - before) / sim.config.control_dt
    expect = 0.5 * sim.config.max_robot_speed * sim.episode_speed_scale[:, :, None]
    np.testing.assert_allclose(moved, np.broadcast_to(expect, moved.shape), rtol=1e-12)


def test_actions_take_effect_the_episode_delay_late():
    sim = _sim(0, 1, scenario="delayed", action_delay=(2, 2))
    dt, speed = sim.config.control_dt, sim.config.max_robot_speed
    actions = [np.full((1, 6), x) for x in (0.1, 0.2, 0.3, 0.4)]
    moved = []
    for a in actions:
        before = sim.robot_pos.copy()
        sim.act(a)
        moved.append(((sim.robot_pos - before) / dt / speed)[0, 0, 0])
    np.testing.assert_allclose(moved, [0.0, 0.0, 0.1, 0.2], atol=1e-12)
    # A reset empties the delay line.
    sim.reset(0, np.random.default_rng(1))
    before = sim.robot_pos.copy()
    sim.act(actions[3])
    np.testing.assert_array_equal(sim.robot_pos, before)


def test_the_failed_robot_holds_still_from_its_failure_step():
    sim = _sim(4, 2, scenario="failure", failure_window=(0.01, 0.01))  # step 4 of 400
    robot = sim.episode_failure[:, 0]
    a = np.full((2, 6), 0.2)
    for step in range(8):
        before = sim.robot_pos.copy()
        sim.act(a)
        moved = np.abs(sim.robot_pos - before).max(axis=2)
        for k in range(2):
            others = np.delete(moved[k], robot[k])
            assert np.all(others > 0)
            assert (moved[k, robot[k]] == 0) == (step >= 4)


# ---------------------------------------------------------------------------- sensor noise
def test_sensor_normals_are_standard_normal_and_independent():
    keys = np.arange(2000, dtype=np.uint64) * np.uint64(7919) + np.uint64(12345)
    steps = np.arange(2000) % 37
    z = task.sensor_normals(keys, steps, 0, 7)
    assert z.shape == (2000, 7) and np.abs(z).max() <= 3.0
    flat = z.ravel()
    truncated = stats.truncnorm(-3, 3)
    assert stats.kstest(flat, truncated.cdf).pvalue > 1e-3
    # Independent across components, steps, streams and copies (no correlation above noise).
    others = [
        task.sensor_normals(keys, steps + 1, 0, 7),
        task.sensor_normals(keys, steps, 1, 7),
        task.sensor_normals(keys + np.uint64(1), steps, 0, 7),
    ]
    for other in others:
        assert abs(np.corrcoef(flat, other.ravel())[0, 1]) < 0.03
    assert np.abs(np.corrcoef(z.T) - np.eye(7)).max() < 0.08
    # A pure function of (key, step, stream).
    np.testing.assert_array_equal(z, task.sensor_normals(keys, steps, 0, 7))


def test_noise_perturbs_the_observation_only_and_by_its_standard_deviation():
    cfg = TransportConfig(scenario="noisy")
    sim = _sim(0, 3000, scenario="noisy")
    clean = TransportSim(TransportConfig(), 3000)
    for name in ("robot_pos", "object_pos", "object_vel", "command_vel", "command_acc"):
        setattr(clean, name, getattr(sim, name).copy())
    obs, ref = sim.observation(), clean.observation()
    diff = sim.layout.unpack(obs - ref)
    sd = stats.truncnorm(-3, 3).std()
    np.testing.assert_allclose(diff["robot_rel_pos"].std(), cfg.position_noise * sd, rtol=0.05)
    np.testing.assert_allclose(diff["object_vel"].std(), cfg.velocity_noise * sd, rtol=0.05)
    # The error block reads the same noisy velocity; the command is known exactly.
    np.testing.assert_allclose(diff["tracking_error"], diff["object_vel"], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(diff["command_vel"], 0.0)
    # The same state reads the same; the info is the world's truth.
    np.testing.assert_array_equal(sim.observation(), obs)
    np.testing.assert_array_equal(sim.info()["tracking_error"], clean.info()["tracking_error"])


# ---------------------------------------------------------------------------- envs
def _rollout_single(seed, steps, actions, **kwargs):
    env = gym.make("cotransport_env:CoTransport-v1", disable_env_checker=True, **kwargs)
    out = [env.reset(seed=seed)[0]]
    for a in actions[:steps]:
        obs, r, te, tr, info = env.step(a)
        out.append((obs, r, info["tracking_error"]))
        if te or tr:
            break
    return out


@pytest.mark.parametrize("scenario", ["hard", "noisy", "delayed"])
def test_vector_env_copies_replay_single_envs_in_a_scenario(scenario):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (30, 3, 6)).astype(np.float32)
    vec = CoTransportVectorEnv(num_envs=3, scenario=scenario)
    obs, _ = vec.reset(seed=10)
    vec_out = [obs]
    for a in actions:
        vec_out.append(vec.step(a))
    for k in range(3):
        single = _rollout_single(10 + k, 30, actions[:, k], scenario=scenario)
        # numpy's SIMD loops round differently for other batch sizes: equal to round-off.
        close = {"rtol": 1e-12, "atol": 1e-14}
        np.testing.assert_allclose(single[0], vec_out[0][k], **close)
        assert len(single) == 31
        for t, (o, r, err) in enumerate(single[1:], start=1):
            obs, rew, *_, infos = vec_out[t]
            np.testing.assert_allclose(o, obs[k], **close)
            np.testing.assert_allclose([r, err], [rew[k], infos["tracking_error"][k]], **close)


def test_pettingzoo_agents_see_the_noisy_observation():
    par = CoTransportParallelEnv(scenario="hard")
    obs, _ = par.reset(seed=5)
    vec = CoTransportVectorEnv(num_envs=1, scenario="hard")
    vobs, _ = vec.reset(seed=5)
    np.testing.assert_array_equal(par.state(), vobs[0])
    lay = par.agent_layout
    for i, agent in enumerate(par.agents):
        own = lay.unpack(obs[agent])["robot_rel_pos"]
        np.testing.assert_array_equal(own, vec.layout.unpack(vobs[0])["robot_rel_pos"][i])


def _assert_random_steps_stay_in_space(env, steps: int) -> None:
    """``steps`` random actions from a seeded reset (resetting at episode ends): every
    observation lies in the observation space."""
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        obs, _, te, tr, _ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        if te or tr:
            obs, _ = env.reset()


@pytest.mark.parametrize("scenario", NON_NOMINAL)
def test_every_scenario_passes_gymnasiums_checker_and_stays_in_its_space(scenario):
    from gymnasium.utils.env_checker import check_env

    env = gym.make("cotransport_env:CoTransport-v1", scenario=scenario)
    check_env(env.unwrapped, skip_render_check=True)
    _assert_random_steps_stay_in_space(env, 200)


def test_a_scenario_runs_on_the_default_backend_and_neutral_knobs_are_nominal():
    default = TransportSim(TransportConfig()).backend
    for name in task.SCENARIO_NAMES:
        assert TransportSim(TransportConfig(scenario=name)).backend == default
    assert TransportConfig(scenario="delayed", action_delay=(0, 0)).is_nominal


def test_the_qp_baseline_is_given_the_nominal_model():
    from baselines.qp_controller import QPController

    cfg = TransportConfig(scenario="mismatch")
    assert QPController(cfg).qp.contact_gain == TransportConfig().contact_gain


def test_hard_is_every_other_scenario_at_once():
    union = {}
    for name in NON_NOMINAL:
        if name != "hard":
            union.update(task.SCENARIOS[name])
    assert task.SCENARIOS["hard"] == union


def test_a_failed_robot_left_behind_does_not_end_the_episode():
    # The team drives the object away from the failed robot (from step 0 on): the workspace
    # rule watches the others only, and the observation still lies in its space.
    env = gym.make("cotransport_env:CoTransport-v1", scenario="failure",
                   failure_window=(0.0, 0.0), command="constant")  # fmt: skip
    obs, _ = env.reset(seed=1)
    from baselines.qp_controller import QPController

    ctrl = QPController(env.unwrapped.config)
    failed = int(env.unwrapped.world_state()["episode_failure"][0])
    far = 0.0
    for _ in range(200):
        obs, _, te, tr, info = env.step(ctrl.predict(obs)[0])
        rel = env.unwrapped.layout.unpack(obs)["robot_rel_pos"]
        far = max(far, float(np.linalg.norm(rel[failed])))
        assert env.observation_space.contains(obs)
        if te:
            assert info["termination_reason"] != "separation"
            break
    assert far > env.unwrapped.config.max_separation


def test_knobs_that_would_overflow_or_go_unresolved_are_refused_or_resolved():
    with pytest.raises(ValueError, match="six decades"):
        TransportConfig(contact_gain_scale=(5e-324, 1.0))
    with pytest.raises(ValueError, match="disturbance_period"):
        TransportConfig(disturbance_force=0.5, disturbance_period=1e-300)
    # A strong drag gets substeps of its own (RK4 on -c v is unstable from h c = 2.785 on).
    cfg = TransportConfig(object_drag=300.0)
    assert cfg.substep_dt * cfg.object_drag <= 0.3
    env = gym.make("cotransport_env:CoTransport-v1", object_drag=300.0)
    _assert_random_steps_stay_in_space(env, 100)
    with pytest.raises(ValueError, match="object_drag"):
        TransportConfig(object_drag=300.0, physics_dt=0.025)


def test_a_config_loaded_from_its_record_replaces_like_the_original():
    for cfg in (
        TransportConfig(scenario="hard"),
        TransportConfig(scenario="delayed", action_delay=(3, 3)),
    ):
        loaded = TransportConfig.from_record(cfg.to_record())
        assert loaded == cfg
        for name in task.SCENARIO_NAMES:
            assert loaded.replace(scenario=name) == cfg.replace(scenario=name)


# ---------------------------------------------------------------------------- knobs, arrays
def test_knobs_are_grouped_with_their_own_validators():
    import dataclasses

    from cotransport_env import knobs

    fields = TransportConfig.field_names()
    after = fields[fields.index("scenario") + 1 :]
    grouped = tuple(f.name for f in dataclasses.fields(knobs.ScenarioKnobs))
    assert (
        after == grouped == tuple(k.name for k in knobs.KNOBS) == tuple(k.name for k in task.KNOBS)
    )
    cfg = TransportConfig(scenario="hard", action_delay=(1, 2))
    assert cfg.knobs == knobs.ScenarioKnobs.of_scenario("hard")
    assert cfg.knobs.to_dict() == {name: getattr(cfg, name) for name in grouped}
    assert TransportConfig().knobs == knobs.ScenarioKnobs() and knobs.ScenarioKnobs().is_nominal
    for knob in knobs.KNOBS:  # each entry carries its validator; the neutral value passes it
        assert callable(knob.check) and knob.validate(knob.neutral) == knob.neutral
    # The rules of single knobs are the validators' (not the config's by name).
    with pytest.raises(ValueError, match=r"speed_limit_scale .*<= 1 \(a fraction"):
        knobs.ScenarioKnobs(speed_limit_scale=(0.5, 1.5))
    with pytest.raises(ValueError, match=r"failure_window .*fractions of the episode"):
        knobs.ScenarioKnobs(failure_window=(0.5, 1.5))
    assert knobs.ScenarioKnobs(failure_window=(0.0, 0.0)).failure_window == (0.0, 0.0)
    with pytest.raises(ValueError, match="action_delay must be <= 1000 steps"):
        knobs.ScenarioKnobs(action_delay=(0, 1001))
    with pytest.raises(ValueError, match="disturbance_period must be > 0"):
        knobs.ScenarioKnobs(disturbance_period=0)


def test_drawn_values_are_named_apart_from_the_config_values():
    from cotransport_env.sim import SCENARIO_ARRAYS

    sim = _sim(0, 2, scenario="hard")
    state = sim.world_state(0)
    for p in task.EPISODE_PARAMETERS:
        assert p.array == "episode_" + p.name and p.array in state
        assert not hasattr(sim, p.name)  # config.contact_gain is the config's, not the sim's
    # The compiled scenario kernel takes them in this order.
    assert SCENARIO_ARRAYS == (
        "episode_contact_gain",
        "episode_speed_scale",
        "episode_action_delay",
        "action_history",
        "episode_failure",
        "episode_force_amplitude",
        "episode_force_phase",
        "episode_noise_key",
        "last_actions",
        "robot_vel",
    )


@pytest.mark.parametrize("knob", ["contact_gain_scale", "speed_limit_scale", "action_delay",
                                  "failure_window"])  # fmt: skip
@pytest.mark.parametrize("value", [{1, 2}, {"lo": 1, "hi": 2}, "12", frozenset({1, 2})])
def test_a_knob_pair_must_be_ordered(knob, value):
    """A set's order is arbitrary, a dict unpacks its keys, a string its characters."""
    with pytest.raises(ValueError, match=f"{knob} must be a pair \\(lo, hi\\) as a tuple or list"):
        TransportConfig(**{knob: value})


def test_a_record_keeps_which_knobs_were_given():
    """A knob given at its scenario's value or against it stays given through to_record and
    from_record, so replace(scenario=...) of the loaded config is the original's (it was 40
    mismatches over 7 scenarios x 6 variants x 7 targets); an older record, which does not say,
    still takes a knob at its scenario's value as not given."""
    variants = [{"action_delay": (1, 2)}, {"robot_failure": False}, {"position_noise": 0.0},
                {}, {"contact_gain_scale": (0.5, 2.0)}, {"object_drag": 0.5}]  # fmt: skip
    mismatches = []
    for scenario in task.SCENARIO_NAMES:
        for kwargs in variants:
            config = TransportConfig(scenario=scenario, **kwargs)
            loaded = TransportConfig.from_record(json.loads(json.dumps(config.to_record())))
            assert loaded == config
            for target in task.SCENARIO_NAMES:
                if loaded.replace(scenario=target) != config.replace(scenario=target):
                    mismatches.append((scenario, kwargs, target))
    assert not mismatches
    record = TransportConfig(scenario="delayed", action_delay=(1, 2)).to_record()
    assert record["knobs_given"] == ["action_delay"]
    old = dict(record)
    del old["knobs_given"]
    assert TransportConfig.from_record(old).replace(scenario="nominal").action_delay == (0, 0)
    for bad in (["warp"], "action_delay", ["action_delay", "action_delay"]):
        with pytest.raises(ValueError, match="knobs_given must be a list of knob names"):
            TransportConfig.from_record({**record, "knobs_given": bad})
