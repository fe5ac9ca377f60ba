"""The command change per step (``EpisodeResults.command_change``, compare's ``steady |Δv_i|``
column): checked against policies whose commands are known in closed form."""

import numpy as np

from baselines.qp_controller import QPController
from cotransport_env import TransportConfig
from training.evaluation.episodes import (
    EpisodeResults,
    evaluate_policy_on,
    summarize_episodes,
)
from training.evaluation.gains import read_gains

SEEDS = [21, 22, 23]


class _Alternating:
    """Sends ``a`` at even steps and ``b`` at odd ones (a flip-flop, the period-2 cycle)."""

    def __init__(self, a, b):
        self.a, self.b, self.t = np.asarray(a, float), np.asarray(b, float), 0

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        action = self.a if self.t % 2 == 0 else self.b
        self.t += 1
        return np.tile(action, (obs.shape[0], 1)), None


def _config(**kw):
    return TransportConfig.from_kwargs(episode_seconds=1.0, **kw)


def test_a_flip_flop_changes_by_the_distance_between_its_commands():
    config = _config()
    a = np.array([0.10, -0.05, 0.0, 0.02, -0.03, 0.04])
    b = np.array([-0.02, 0.01, 0.05, 0.02, 0.01, 0.0])
    res = evaluate_policy_on(_Alternating(a, b), config, SEEDS)
    # mean over robots of |v_i(t) - v_i(t-1)|, v = a * max_robot_speed
    per_robot = np.linalg.norm((a - b).reshape(3, 2), axis=1) * config.max_robot_speed
    assert not res.lost.any()
    assert np.isnan(res.command_change[:, 0]).all()  # no step before the first
    np.testing.assert_allclose(res.command_change[:, 1:], per_robot.mean(), rtol=1e-12)
    m = summarize_episodes(res)  # a 1 s episode: its whole length is the window
    np.testing.assert_allclose(m["steady_command_change"], per_robot.mean(), rtol=1e-12)
    assert m["steady_command_change_ci95"] < 1e-12


def test_the_change_is_of_the_clipped_action_the_env_applies():
    """Actions beyond [-1, 1] are clipped by the env: 2 then 1 is no change at all."""
    config = _config()
    res = evaluate_policy_on(_Alternating(np.full(6, 2.0), np.full(6, 1.0)), config, SEEDS[:1])
    finite = res.command_change[np.isfinite(res.command_change)]
    assert finite.size and np.all(finite == 0.0)


def test_episodes_lost_before_the_window_are_left_out_of_the_steady_mean():
    err = np.full((2, 200), 0.01)
    change = np.full((2, 200), 0.5)
    change[:, 0] = np.nan
    err[1, 50:] = np.nan  # lost at 2.5 s, before the 5 s window
    change[1, 50:] = np.nan
    res = EpisodeResults(err, np.zeros(2), np.array([False, True]), np.zeros((2, 201, 2)),
                         0.05, change)  # fmt: skip
    m = summarize_episodes(res)
    assert m["steady_command_change"] == 0.5 and np.isnan(m["steady_command_change_ci95"])
    legacy = EpisodeResults(err, np.zeros(2), np.array([False, True]), np.zeros((2, 201, 2)), 0.05)
    assert np.isnan(summarize_episodes(legacy)["steady_command_change"])


def test_the_qp_commands_change_slowly_in_the_steady_state():
    """The QP's commands follow the smooth command signal: in the steady state they change
    by about the command's own change per step, ``|dv_c/dt| * dt`` (here at most
    ``speed^2 / radius * dt``), far below one m/s."""
    config = TransportConfig.from_kwargs(episode_seconds=8.0)
    qp = QPController(config, **read_gains(None, config.control_dt, scenario="nominal"))
    m = summarize_episodes(evaluate_policy_on(qp, config, SEEDS))
    bound = config.command.speed[1] ** 2 / config.command.radius[0] * config.control_dt
    assert 0.0 < m["steady_command_change"] < 3 * bound
