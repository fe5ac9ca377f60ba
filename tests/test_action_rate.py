"""``action_rate_penalty``: a training-reward term ``-w * mean((a(t) - a(t-1))^2)`` between
the env and SB3 (``training.trainers.sb3.action_rate``; off in every shipped config)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cotransport_env import TransportConfig
from cotransport_env.sb3 import CoTransportSB3VecEnv
from training.trainers.sb3.action_rate import ActionRateVecEnv

WEIGHT = 0.3


def _config():
    # 0.5 s episodes: 10 steps, so 25 steps cross two episode ends
    return TransportConfig.from_kwargs(episode_seconds=0.5, observe_last_actions=1)


def test_the_reward_differs_by_the_penalty_and_the_previous_action_restarts_at_zero():
    """Two copies of the same seeded env, one wrapped, the same actions (some outside the
    bounds): every reward differs by the penalty computed here on its own (the clipped
    action, zero before each episode's first), observations and dones are equal, and the
    previous action is the one the env's own last-action observation shows."""
    config = _config()
    plain = CoTransportSB3VecEnv(num_envs=3, config=config)
    wrapped = ActionRateVecEnv(CoTransportSB3VecEnv(num_envs=3, config=config), WEIGHT)
    for venv in (plain, wrapped):
        venv.seed(7)
    obs_p, obs_w = plain.reset(), wrapped.reset()
    np.testing.assert_array_equal(obs_p, obs_w)
    last = plain.vector_env.layout.last_action_1
    rng = np.random.default_rng(0)
    previous = np.zeros((3, 6))
    ends = 0
    for _ in range(25):
        actions = rng.uniform(-1.5, 1.5, size=(3, 6))
        obs_p, rew_p, done_p, _ = plain.step(actions)
        obs_w, rew_w, done_w, _ = wrapped.step(actions)
        clipped = np.clip(actions, -1.0, 1.0)
        expected = rew_p - WEIGHT * ((clipped - previous) ** 2).mean(axis=1)
        np.testing.assert_allclose(rew_w, expected, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(obs_p, obs_w)
        np.testing.assert_array_equal(done_p, done_w)
        previous = np.where(done_p[:, None], 0.0, clipped)
        # what the policy sees as its last action: the reset episode's zero, or this one
        np.testing.assert_allclose(obs_w[:, last], previous, atol=1e-12)
        ends += int(done_p.sum())
    assert ends == 6  # every copy ended twice: the restart at zero was exercised


def test_a_run_records_it_and_trains(train_tiny, tiny_ppo_hp, tmp_path):
    from training.policies import load_run

    out = train_tiny({**tiny_ppo_hp, "action_rate_penalty": 0.01},
                     env_kwargs=json.dumps({"episode_seconds": 1.0, "observe_last_actions": 1}))  # fmt: skip
    record = json.loads((out / "args.json").read_text())
    assert record["hyperparameters"]["action_rate_penalty"] == 0.01
    assert record["label"] == "PPO single with action-rate penalty 0.01"  # its compare row says so
    policy = load_run(out)
    assert policy.config.observe_last_actions == 1  # it acts on what it was trained on


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (0, r"action_rate_penalty \(from .*hp.json or its option\) must be a finite number > 0"),
        (-0.1, r"action_rate_penalty .* must be a finite number > 0, got -0.1"),
        (float("nan"), r"action_rate_penalty .* must be a finite number > 0, got nan"),
        ("0.1", r"action_rate_penalty .* must be a number, got '0.1'"),
        (True, r"action_rate_penalty .* must be a number, got True"),
    ],
)
def test_bad_values_are_refused_naming_the_key(tmp_path, train_tiny, tiny_ppo_hp, value, message):
    with pytest.raises(ValueError, match=message):
        train_tiny({**tiny_ppo_hp, "action_rate_penalty": value},
                   env_kwargs=json.dumps({"episode_seconds": 1.0, "observe_last_actions": 1}))  # fmt: skip
    assert not (tmp_path / "run").exists()


def test_it_needs_the_last_action_observed(tmp_path, train_tiny, tiny_ppo_hp):
    with pytest.raises(ValueError, match=r"observe_last_actions.*got observe_last_actions=0"):
        train_tiny({**tiny_ppo_hp, "action_rate_penalty": 0.01})
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("mode", ["multi", "mappo"])
def test_the_per_agent_modes_refuse_it(tmp_path, train_tiny, tiny_ppo_hp, mode):
    with pytest.raises(ValueError, match=r"action_rate_penalty applies to mode\(s\) \['single', 'residual', 'recurrent'\] only"):  # fmt: skip
        train_tiny({**tiny_ppo_hp, "action_rate_penalty": 0.01}, mode=mode,
                   env_kwargs=json.dumps({"episode_seconds": 1.0, "observe_last_actions": 1}))  # fmt: skip
    assert not (tmp_path / "run").exists()
