"""Velocity commands: analytic derivatives, Assumption 1's bounds, the paper's signal."""

import numpy as np
import pytest

from cotransport_env.commands import COMMANDS, PaperCommand, VelocityCommand, make_command

DIMS = [1, 2, 3]


def _members(cmd, dim, count, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([cmd.sample(rng, dim) for _ in range(count)])


@pytest.mark.parametrize("name", sorted(COMMANDS))
@pytest.mark.parametrize("dim", DIMS)
def test_derivatives_match_finite_differences(name, dim):
    cmd = make_command(name)
    params = _members(cmd, dim, 8)
    t = np.linspace(0.0, 40.0, 8)
    eps = 1e-5
    v, dv, ddv = cmd.evaluate(t, params, dim)
    vp, dvp, _ = cmd.evaluate(t + eps, params, dim)
    vm, dvm, _ = cmd.evaluate(t - eps, params, dim)
    assert v.shape == dv.shape == ddv.shape == (8, dim)
    np.testing.assert_allclose(dv, (vp - vm) / (2 * eps), atol=1e-8)
    np.testing.assert_allclose(ddv, (dvp - dvm) / (2 * eps), atol=1e-8)


@pytest.mark.parametrize("name", sorted(COMMANDS))
@pytest.mark.parametrize("dim", DIMS)
def test_assumption_one_bounds_hold(name, dim):
    cmd = make_command(name)
    b = cmd.bounds()
    params = _members(cmd, dim, 50, seed=1)
    t = np.linspace(0.0, 100.0, 2001)
    for row in params:
        v, dv, ddv = cmd.evaluate(t, np.repeat(row[None], t.size, 0), dim)
        assert np.linalg.norm(v, axis=1).max() <= b.speed * (1 + 1e-12)
        assert np.linalg.norm(dv, axis=1).max() <= b.accel * (1 + 1e-12) + 1e-15
        assert np.linalg.norm(ddv, axis=1).max() <= b.jerk * (1 + 1e-12) + 1e-15


def test_paper_command_is_section_five():
    cmd = PaperCommand()
    t = np.array([0.0, 5.0, 10.0, 3.3])
    v, dv, _ = cmd.evaluate(t, np.zeros((4, 0)), 2)
    expected = -np.stack([np.cos(np.pi * t / 10), np.sin(np.pi * t / 10)], 1)
    np.testing.assert_allclose(v, expected, atol=1e-15)
    v3, _, _ = cmd.evaluate(t, np.zeros((4, 0)), 3)
    np.testing.assert_allclose(np.linalg.norm(v3, axis=1), 1.0)


@pytest.mark.parametrize("name", ["constant", "circle", "lissajous", "random_smooth"])
def test_random_families_differ_by_seed_and_repeat_by_seed(name):
    cmd = make_command(name)
    a = _members(cmd, 2, 3, seed=4)
    np.testing.assert_array_equal(a, _members(cmd, 2, 3, seed=4))
    assert not np.allclose(a, _members(cmd, 2, 3, seed=5))


def test_bad_family_arguments_raise():
    from cotransport_env.commands import CircleCommand, RandomSmoothCommand

    with pytest.raises(ValueError, match="speed"):
        CircleCommand(speed=(1.0, 0.5))
    with pytest.raises(ValueError, match="radius"):
        CircleCommand(radius=-1.0)
    with pytest.raises(ValueError, match="n_components"):
        RandomSmoothCommand(n_components=0)


def test_user_defined_command_drives_the_env():
    import gymnasium as gym

    class Ramp(VelocityCommand):
        """v_c = [tanh(t), 0]: smooth and bounded."""

        def param_size(self, dim):
            return 0

        def sample(self, rng, dim):
            return np.empty(0)

        def evaluate(self, t, params, dim):
            th = np.tanh(t)[:, None]
            e = np.eye(dim)[0]
            return th * e, (1 - th**2) * e, -2 * th * (1 - th**2) * e

        def bounds(self):
            from cotransport_env.commands import CommandBounds

            return CommandBounds(1.0, 1.0, 0.8)

    env = gym.make("cotransport_env:CoTransport-v1", command=Ramp())
    env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.sample() * 0)
    np.testing.assert_allclose(info["command_velocity"], [np.tanh(0.05), 0.0])


def test_normals_from_uniforms_are_standard_normal():
    from cotransport_env.commands import normals_from_uniforms

    z = normals_from_uniforms(np.random.default_rng(0).random((200_000, 2)))
    assert np.all(np.isfinite(z))
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1.0) < 0.01
    assert abs(np.mean(z[:, 0] * z[:, 1])) < 0.01  # the pair is uncorrelated
    assert abs(np.mean(np.abs(z) > 1.96) - 0.05) < 0.003


@pytest.mark.parametrize("name", ["constant", "circle", "lissajous", "random_smooth"])
@pytest.mark.parametrize("dim", DIMS)
def test_batched_sampling_is_rowwise_and_planes_are_orthonormal(name, dim):
    cmd = make_command(name)
    u = np.random.default_rng(3).random((50, cmd.n_uniforms(dim)))
    batch = cmd.from_uniforms(u, dim)
    assert batch.shape == (50, cmd.param_size(dim))
    for j in (0, 17, 49):
        np.testing.assert_array_equal(batch[j], cmd.from_uniforms(u[j : j + 1], dim)[0])
    if name in ("circle", "lissajous"):
        a, b = batch[:, 3 : 3 + dim], batch[:, 3 + dim :]
        if dim > 1:
            np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-12)
            np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-12)
            np.testing.assert_allclose((a * b).sum(axis=1), 0.0, atol=1e-12)
    if name == "circle":
        assert (batch[:, 1] > 0).any() and (batch[:, 1] < 0).any()  # both senses of rotation
