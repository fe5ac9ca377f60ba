"""Impossible configs, config records and user commands: refused with a clear error, never a
silently wrong episode."""

import json
import warnings

import numpy as np
import pytest

from cotransport_env import COMMANDS, TransportConfig, TransportSim, VelocityCommand
from cotransport_env.commands import CircleCommand, CommandBounds, ConstantCommand
from cotransport_env.gym_env import CoTransportEnv


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        # below the command's speed bound (1 m/s) + tracking_tolerance: tracking well would end
        (dict(max_object_speed=0.9), "max_object_speed"),
        (dict(max_object_speed=1.05), "max_object_speed"),
        (dict(max_object_speed=2.5, command=ConstantCommand(speed=(1.0, 2.5))), "max_object_speed"),
        # overflowed mid-episode before
        (dict(episode_seconds=1e20), "episode_seconds"),
        (dict(max_object_speed=1e200), "max_object_speed"),
        (dict(max_separation=1e300), "max_separation"),
        (dict(episode_seconds=1e8, control_dt=0.01), "episode_seconds"),
        # far too coarse for the contact springs: energy x8.9 in one episode before
        (dict(physics_dt=0.05, contact_gain=3000.0), "physics_dt"),
        # 31.6M substeps per step
        (dict(control_dt=1e6, episode_seconds=1e6), "substeps"),
        # a command faster than the robots can push
        (
            dict(command=ConstantCommand(speed=(20.0, 30.0)), max_object_speed=100.0),
            "max_robot_speed",
        ),
        (dict(contact_directions=5), "contact_directions"),
        (dict(contact_directions=[[1, 0], [0, 1], "ab"]), "contact_directions"),
    ],
)
def test_impossible_configs_are_refused_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        TransportConfig(**kwargs)


def test_a_coarse_physics_dt_warns_and_a_float32_one_is_accepted():
    with pytest.warns(UserWarning, match="physics_dt"):
        TransportConfig(physics_dt=0.05)  # phase 0.47: accepted, less accurate than default
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cfg = TransportConfig(physics_dt=np.float32(0.025))
    assert cfg.n_substeps == 2
    with pytest.raises(ValueError, match="whole number"):
        TransportConfig(physics_dt=0.03)


def test_max_object_speed_just_above_the_bound_is_accepted():
    assert TransportConfig(max_object_speed=1.11).max_object_speed == 1.11
    assert TransportConfig(max_object_speed=1.01, tracking_tolerance=0.0).tracking_tolerance == 0


def test_replace_derives_default_directions_again_and_keeps_given_ones():
    cfg = TransportConfig()
    five = cfg.replace(n_robots=5)
    assert five.contact_directions == TransportConfig(n_robots=5).contact_directions
    three_d = cfg.replace(n_robots=4, dim=3)
    assert three_d == TransportConfig(n_robots=4, dim=3)
    given = TransportConfig(contact_directions=[[1, 0], [0, 1], [-0.6, -0.8]])
    assert given.replace(control_dt=0.1).contact_directions == given.contact_directions
    with pytest.raises(ValueError, match="contact_directions"):
        given.replace(n_robots=4)  # the given directions do not fit: said, not re-derived


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_config_records_round_trip_through_json(name):
    dim = 2
    cfg = TransportConfig(
        command=name, control_dt=0.1, n_robots=4, dim=dim, start_position_noise=0.05
    )
    again = TransportConfig.from_record(json.loads(json.dumps(cfg.to_record())))
    assert again == cfg
    assert again.contact_directions == cfg.contact_directions
    assert again.command == cfg.command


def test_records_check_the_derived_substep_and_commands_fill_defaults():
    rec = TransportConfig().to_record()
    assert rec["n_substeps"] == 2
    with pytest.raises(ValueError, match="n_substeps=3"):
        TransportConfig.from_record({**rec, "n_substeps": 3})
    old = {k: v for k, v in rec.items() if k != "n_substeps"}  # older records lack it
    assert TransportConfig.from_record(old) == TransportConfig()
    assert TransportConfig(command={"name": "constant"}).command == ConstantCommand()
    assert TransportConfig(command={"name": "circle", "radius": [2, 3]}).command == CircleCommand(
        radius=(2.0, 3.0)
    )
    with pytest.raises(ValueError, match="speed must be a number"):
        CircleCommand(speed="fast")


def test_bounds_of_a_user_command_are_checked():
    class BadBounds(Broken):
        def bounds(self):
            return CommandBounds(1.0, float("nan"), 0.0)

    with pytest.raises(ValueError, match=r"BadBounds.bounds\(\).accel"):
        TransportConfig(command=BadBounds("ok"))


def test_config_records_refuse_unknown_missing_and_custom():
    rec = TransportConfig().to_record()
    with pytest.raises(ValueError, match="unknown fields \\['friction'\\]"):
        TransportConfig.from_record({**rec, "friction": 0.1})
    missing = dict(rec)
    del missing["tracking_tolerance"]
    with pytest.raises(ValueError, match="missing fields \\['tracking_tolerance'\\]"):
        TransportConfig.from_record(missing)
    with pytest.raises(ValueError, match="unknown command"):
        TransportConfig.from_record({**rec, "command": {"name": "spiral"}})
    with pytest.raises(ValueError, match="not a built-in"):
        TransportConfig(command=Broken("ok")).to_record()


class Broken(VelocityCommand):
    """A user command that misbehaves in one chosen way."""

    def __init__(self, fault: str, when: float = 0.0):
        self.fault, self.when = fault, when

    def param_size(self, dim):
        return 1

    def sample(self, rng, dim):
        if self.fault == "sample_nan":
            return np.array([np.nan])
        if self.fault == "sample_shape":
            return np.zeros(3)
        return np.array([rng.random()])

    def evaluate(self, t, params, dim):
        b = len(t)
        v = np.tile([0.5] + [0.0] * (dim - 1), (b, 1))
        late = np.asarray(t) >= self.when
        if self.fault == "nan":
            v[late] = np.nan
        elif self.fault == "too_fast":
            v[late] *= 4.0  # |v_c| = 2 > bounds().speed = 1
        elif self.fault == "shape":
            return v[:, :1], np.zeros((b, dim)), np.zeros((b, dim))
        return v, np.zeros((b, dim)), np.zeros((b, dim))

    def bounds(self):
        return CommandBounds(1.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("fault", "message"),
    [
        ("sample_nan", "non-finite parameters"),
        ("sample_shape", "shape \\(3,\\)"),
        ("nan", "non-finite v_c"),
        ("too_fast", "above its own bounds\\(\\).speed"),
        ("shape", "v_c of shape \\(1, 1\\)"),
    ],
)
def test_a_bad_user_command_is_refused_at_reset(fault, message):
    env = CoTransportEnv(command=Broken(fault))
    with pytest.raises(ValueError, match=f"Broken .*{message}"):
        env.reset(seed=0)


@pytest.mark.parametrize("fault", ["nan", "too_fast"])
def test_a_bad_user_command_is_refused_at_the_step_it_fails_and_nothing_moves(fault):
    env = CoTransportEnv(command=Broken(fault, when=0.5))
    env.reset(seed=0)
    action = np.full(env.action_space.shape, 0.3, np.float32)
    for _ in range(9):  # t = 0.05 .. 0.45 are fine
        obs, *_ = env.step(action)
    before = env.world_state()
    with pytest.raises(ValueError, match="Broken"):
        env.step(action)
    after = env.world_state()
    for key in before:
        np.testing.assert_array_equal(before[key], after[key])
    np.testing.assert_array_equal(env.sim.observation()[0], obs)


def test_built_in_commands_skip_the_checks_and_a_subclass_does_not():
    assert not TransportSim(TransportConfig())._check_command

    class MyCircle(CircleCommand):
        pass

    assert TransportSim(TransportConfig(command=MyCircle()))._check_command


class BadSizes(Broken):
    def __init__(self, which: str):
        super().__init__("ok")
        self.which = which

    def param_size(self, dim):
        return -1 if self.which == "param_size" else 1

    def n_uniforms(self, dim):
        return 2.5 if self.which == "n_uniforms" else None

    def evaluate(self, t, params, dim):
        if self.which == "evaluate":
            return None
        return super().evaluate(t, params, dim)


@pytest.mark.parametrize(
    ("which", "message"),
    [
        ("param_size", "param_size\\(2\\) must be an int >= 0, got -1"),
        ("n_uniforms", "n_uniforms\\(2\\) must be an int >= 0, got 2.5"),
        ("evaluate", "must return \\(v_c, dv_c, ddv_c\\), got NoneType"),
    ],
)
def test_bad_sizes_or_outputs_of_a_user_command_are_named(which, message):
    with pytest.raises(ValueError, match=f"BadSizes .*{message}"):
        CoTransportEnv(command=BadSizes(which)).reset(seed=0)


def test_a_record_without_contact_directions_is_refused():
    rec = TransportConfig().to_record()
    with pytest.raises(ValueError, match="contact_directions=None"):
        TransportConfig.from_record({**rec, "contact_directions": None})
