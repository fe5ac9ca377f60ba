"""``target_kl``: SB3's early stop of an update's epochs, an optional PPO hyperparameter (off
in every shipped config)."""

from __future__ import annotations

import json

import numpy as np
import pytest


@pytest.mark.parametrize("mode", ["single", "mappo"])
def test_a_run_with_target_kl_records_it_gives_it_to_ppo_and_loads(
    tmp_path, train_tiny, tiny_ppo_hp, mode
):
    from stable_baselines3 import PPO

    from training.policies import load_run

    hp = {**tiny_ppo_hp, "target_kl": 0.015, "n_epochs": 4}
    if mode == "mappo":
        hp["critic_input"] = "agent_specific"
    out = train_tiny(hp, mode=mode)
    record = json.loads((out / "args.json").read_text())
    assert record["hyperparameters"]["target_kl"] == 0.015
    zips = sorted((out / "checkpoints").glob("*.zip"))
    assert zips and PPO.load(zips[-1], device="cpu").target_kl == 0.015
    policy = load_run(out)  # the exported arrays, as for any run
    if mode == "single":
        assert np.isfinite(policy.predict(np.zeros((2, policy.actor.obs_size)))[0]).all()


@pytest.mark.parametrize("value", [0, -0.01, float("nan"), "0.01", None, True])
def test_bad_target_kl_values_are_refused_naming_the_key(tmp_path, train_tiny, tiny_ppo_hp, value):
    hp = {**tiny_ppo_hp, "target_kl": value}
    with pytest.raises(ValueError, match="target_kl"):
        train_tiny(hp)
    assert not (tmp_path / "run").exists()
