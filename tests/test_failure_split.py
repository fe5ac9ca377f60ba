"""training.evaluation.failure: the failing steps, the stop-at-failure oracle and the split."""

import numpy as np
import pytest

from baselines.qp_controller import QPController
from cotransport_env import CoTransportEnv, TransportConfig
from training.evaluation import failure
from training.evaluation.episodes import evaluate_policy_on

SEEDS = [11, 12, 13, 14]


def _config(**kw):
    return TransportConfig.from_kwargs(scenario="failure", episode_seconds=3.0, **kw)


def test_failure_steps_are_each_episode_s_hidden_draw():
    """The same steps as a single env reset with each seed shows (world_state)."""
    config = _config()
    steps = failure.failure_steps(config, SEEDS)
    for seed, step in zip(SEEDS, steps, strict=True):
        env = CoTransportEnv(config=config)
        env.reset(seed=seed)
        assert env.world_state()["episode_failure"][1] == step
    lo, hi = config.failure_window
    assert np.all((steps >= lo * config.episode_steps) & (steps <= hi * config.episode_steps))


class _Spy:
    """The QP, recording what it was asked and what the oracle made of it."""

    def __init__(self, config):
        self.qp = QPController(config, velocity_gain=2.0, position_gain=10.0)
        self.config = config
        self.actions = []

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        action, state = self.qp.predict(obs)
        self.actions.append(action.copy())
        return action, state


def test_the_oracle_acts_as_its_policy_until_the_failing_step_and_zero_from_it_on():
    config = _config()
    steps = failure.failure_steps(config, SEEDS)
    spy = _Spy(config)
    oracle = failure.StopAtFailure(spy, steps)
    given = []

    class _Record:
        config = spy.config

        def predict(self, *a):
            action, state = oracle.predict(*a)
            given.append(action.copy())
            return action, state

    res = evaluate_policy_on(_Record(), config, SEEDS)
    inner, outer = np.array(spy.actions), np.array(given)  # (steps, episodes, action)
    for k, step in enumerate(steps):
        np.testing.assert_array_equal(outer[:step, k], inner[:step, k])
        assert np.all(outer[step:, k] == 0.0) and np.any(inner[step:, k] != 0.0)
    # Before the failing step the episodes are the plain policy's, to the bit
    plain = evaluate_policy_on(_Spy(config), config, SEEDS)
    for k, step in enumerate(steps):
        np.testing.assert_array_equal(res.tracking_error[k, :step], plain.tracking_error[k, :step])
        assert not np.array_equal(res.tracking_error[k, step:], plain.tracking_error[k, step:])


def test_the_split_is_the_mean_of_each_part_and_the_parts_weigh_up_to_the_whole():
    """Independently of split_at: each episode's mean is its two parts weighted by their
    steps."""
    config = _config()
    res, steps = failure.failure_results(_Spy(config), config, SEEDS)
    split = failure.split_at(res, steps)
    err = res.tracking_error
    n = err.shape[1]
    assert not res.lost.any() and np.isfinite(err).all()
    before = [err[k, :s].mean() for k, s in enumerate(steps)]
    after = [err[k, s:].mean() for k, s in enumerate(steps)]
    assert split["before"] == pytest.approx(np.mean(before))
    assert split["after"] == pytest.approx(np.mean(after))
    whole = [(s * b + (n - s) * a) / n for s, b, a in zip(steps, before, after, strict=True)]
    assert split["mean"] == pytest.approx(np.mean(whole)) == pytest.approx(err.mean())
    assert split["lost"] == 0


def test_one_oracle_plays_two_evaluations_as_two_fresh_ones():
    """Its step counter starts again at an evaluation's first call (every episode starting)."""
    config = _config()
    steps = failure.failure_steps(config, SEEDS)
    oracle = failure.StopAtFailure(_Spy(config), steps)
    first = evaluate_policy_on(oracle, config, SEEDS)
    second = evaluate_policy_on(oracle, config, SEEDS)
    fresh = evaluate_policy_on(failure.StopAtFailure(_Spy(config), steps), config, SEEDS)
    np.testing.assert_array_equal(second.tracking_error, first.tracking_error)
    np.testing.assert_array_equal(second.tracking_error, fresh.tracking_error)


def test_bad_input_is_refused_naming_it():
    with pytest.raises(ValueError, match="robot_failure=False"):
        failure.failure_steps(TransportConfig(), SEEDS)
    with pytest.raises(TypeError, match="TransportConfig"):
        failure.failure_steps({"scenario": "failure"}, SEEDS)
    config = _config()
    oracle = failure.StopAtFailure(_Spy(config), np.array([3, 4]))
    with pytest.raises(ValueError, match="given 2 failing steps, the evaluation plays 4"):
        evaluate_policy_on(oracle, config, SEEDS)
    for bad, error, match in [
        ([2.7, 1.2], TypeError, "must be integers, got an array of float64"),
        ([True, False], TypeError, "must be integers"),
        (["3", "4"], TypeError, "must be integers"),
        (5, ValueError, r"one per episode \(1-D\), got shape \(\)"),
        ([[1], [2]], ValueError, r"got shape \(2, 1\)"),
        ([3, -1], ValueError, "must be >= 0, got -1"),
    ]:
        with pytest.raises(error, match=match):
            failure.StopAtFailure(_Spy(config), bad)
    res, steps = failure.failure_results(_Spy(config), config, SEEDS)
    with pytest.raises(ValueError, match="1 failing steps for 4 episodes"):
        failure.split_at(res, steps[:1])
    with pytest.raises(TypeError, match="must be integers"):
        failure.split_at(res, steps.astype(float))


def test_the_command_prints_the_tuned_qp_and_the_oracle(capsys):
    rows = failure.main([])
    out = capsys.readouterr().out
    assert [r["policy"] for r in rows] == [
        "QP, tuned gains", "QP, tuned gains, zero from the failing step (oracle)",
        "QP + failover, tuned gains"]  # fmt: skip
    assert rows[0]["episodes"] == rows[1]["episodes"] == rows[2]["episodes"] == 25
    assert rows[0]["before"] == pytest.approx(rows[1]["before"])  # the same until the failure
    assert rows[0]["mean"] < rows[1]["mean"]  # stopping is no answer to the failure
    assert rows[2]["after"] < 0.5 * rows[0]["after"]  # a new formation is
    assert "| QP, tuned gains |" in out
    assert rows[0]["reached"] == 25
    for argv, message in [(["--scenario", "nominal"], "no robot fails there"),
                          (["--scenario", "nope"], "scenario"),
                          (["--runs", "/no/such/run"], "--runs /no/such/run")]:  # fmt: skip
        with pytest.raises(SystemExit) as exit_:
            failure.main(argv)
        assert exit_.value.code == 2
        assert message in capsys.readouterr().err
