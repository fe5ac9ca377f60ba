"""``normalization_freeze_steps``: the training env's VecNormalize statistics fixed after a
number of env-steps (an optional PPO hyperparameter; off in every shipped config)."""

from __future__ import annotations

import json

import numpy as np
import pytest


def _counts(folder):
    stats = np.load(folder / "normalization_final.npz")
    return float(stats["obs_count"]), float(stats["ret_count"]), stats["obs_mean"]


def test_the_statistics_count_the_steps_before_the_freeze_only(train_tiny, tiny_ppo_hp):
    """4 copies, so vector steps of 4 env-steps; frozen at 64, steps j = 1..15 (4 j < 64)
    update them, plus the first reset for the observations: 64 observation rows and 60
    returns, out of a run of 256 env-steps. The record carries the key."""
    out = train_tiny({**tiny_ppo_hp, "normalization_freeze_steps": 64})
    obs_count, ret_count, _ = _counts(out)
    assert obs_count == pytest.approx(4 + 4 * 15, abs=1e-3)
    assert ret_count == pytest.approx(4 * 15, abs=1e-3)
    record = json.loads((out / "args.json").read_text())
    assert record["hyperparameters"]["normalization_freeze_steps"] == 64


def test_without_it_the_statistics_count_every_step(train_tiny, tiny_ppo_hp):
    """The test above can fail: without the key the same run counts all 256 env-steps."""
    obs_count, ret_count, _ = _counts(train_tiny(dict(tiny_ppo_hp)))
    assert obs_count == pytest.approx(4 + 256, abs=1e-3)
    assert ret_count == pytest.approx(256, abs=1e-3)


def test_a_run_resumed_past_the_freeze_starts_frozen(tmp_path, train_tiny, tiny_ppo_hp):
    from training import train_ppo

    hp = {**tiny_ppo_hp, "normalization_freeze_steps": 64}
    out = train_tiny(hp)
    before = _counts(out)
    ckpt = sorted((out / "checkpoints").glob("*.zip"))[-1]
    train_ppo.cli(["--config", str(tmp_path / "hp.json"), "--no-progress-bar", "--resume",
                   str(ckpt), "--seed", "1", "--n-envs", "4", "--checkpoint-freq", "128",
                   "--total-timesteps", "512",
                   "--env-kwargs", json.dumps({"episode_seconds": 1.0})])  # fmt: skip
    after = _counts(out)
    assert after[:2] == pytest.approx(before[:2], abs=1e-9)
    np.testing.assert_array_equal(after[2], before[2])
    assert json.loads((out / "args.json").read_text())["hyperparameters"]["total_timesteps"] == 512


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (-1, r"normalization_freeze_steps \(from .*hp.json or its option\) must be >= 0"),
        (1.5, r"normalization_freeze_steps .* must be an integer, got 1.5"),
        (True, r"normalization_freeze_steps .* must be an integer, got True"),
        (256, r"normalization_freeze_steps .* = 256 must be below total_timesteps \(256\)"),
    ],
)
def test_bad_values_are_refused_naming_the_key(tmp_path, train_tiny, tiny_ppo_hp, value, message):
    with pytest.raises(ValueError, match=message):
        train_tiny({**tiny_ppo_hp, "normalization_freeze_steps": value})
    assert not (tmp_path / "run").exists()


def test_sac_refuses_it(train_tiny):
    from training import CONFIG_DIR

    hp = json.loads((CONFIG_DIR / "sac.json").read_text())
    hp["normalization_freeze_steps"] = 100
    with pytest.raises(
        ValueError, match=r"unknown hyperparameter\(s\) \['normalization_freeze_steps'\]"
    ):
        train_tiny(hp, mode="sac")
