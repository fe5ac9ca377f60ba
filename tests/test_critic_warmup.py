"""The critic warm-up (``critic_warmup_steps``): the actor frozen while the critic learns."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cotransport_env.sb3 import CoTransportSB3VecEnv
from training.trainers.sb3.residual import (
    CriticWarmup,
    actor_parameters,
    freeze_actor,
    zero_init_policy,
)


@pytest.fixture
def small(tiny_ppo_hp):
    return {**tiny_ppo_hp, "n_epochs": 2, "learning_rate": 1e-3}


def _model():
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    venv = CoTransportSB3VecEnv(num_envs=4, episode_seconds=1.0)
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=2, learning_rate=1e-3,
                policy_kwargs={"net_arch": [16, 16]}, seed=0, device="cpu")  # fmt: skip
    zero_init_policy(model, log_std=-1.0)
    return model


def _snapshot(params) -> list[np.ndarray]:
    return [p.detach().numpy().copy() for p in params]


def _critic_parameters(model) -> list:
    actor = {id(p) for p in actor_parameters(model)}
    return [p for p in model.policy.parameters() if id(p) not in actor]


def test_the_actor_parameters_are_the_policy_net_action_head_and_log_std():
    model = _model()
    policy = model.policy
    actor = {id(p) for p in actor_parameters(model)}
    assert id(policy.log_std) in actor
    assert {id(p) for p in policy.action_net.parameters()} <= actor
    assert {id(p) for p in policy.mlp_extractor.policy_net.parameters()} <= actor
    # the critic's side is untouched by the freeze
    assert not actor & {id(p) for p in policy.value_net.parameters()}
    assert not actor & {id(p) for p in policy.mlp_extractor.value_net.parameters()}


def test_a_frozen_actor_does_not_move_while_the_critic_learns_then_both_learn():
    model = _model()
    actor0, critic0 = _snapshot(actor_parameters(model)), _snapshot(_critic_parameters(model))
    # warm-up longer than this learn call: two updates with the actor frozen
    model.learn(64, callback=CriticWarmup(10_000))
    actor1, critic1 = _snapshot(actor_parameters(model)), _snapshot(_critic_parameters(model))
    assert all(np.array_equal(a, b) for a, b in zip(actor0, actor1, strict=True))
    assert any(not np.array_equal(a, b) for a, b in zip(critic0, critic1, strict=True))
    # past the warm-up the actor learns again
    model.learn(64, callback=CriticWarmup(0), reset_num_timesteps=False)
    actor2 = _snapshot(actor_parameters(model))
    assert any(not np.array_equal(a, b) for a, b in zip(actor1, actor2, strict=True))


def test_the_warmup_ends_at_the_first_update_after_its_steps():
    model = _model()
    actor0 = _snapshot(actor_parameters(model))
    # a rollout is 4 copies x 32 steps = 128 timesteps: the warm-up of 64 is over at its end,
    # so the first update already trains the actor
    model.learn(128, callback=CriticWarmup(64))
    assert all(p.requires_grad for p in actor_parameters(model))
    actor1 = _snapshot(actor_parameters(model))
    assert any(not np.array_equal(a, b) for a, b in zip(actor0, actor1, strict=True))
    freeze_actor(model, True)
    assert not any(p.requires_grad for p in actor_parameters(model))


def test_a_run_with_the_warmup_trains_records_it_and_loads(tmp_path, small):
    from training.policies import load_run
    from training.train_ppo import Args, main

    cfg = tmp_path / "hp.json"
    cfg.write_text(json.dumps({**small, "critic_warmup_steps": 128}))
    out = main(Args(mode="residual", seed=1, out=tmp_path / "run", config=cfg, n_envs=4,
                    progress_bar=False, checkpoint_freq=128,
                    env_kwargs=json.dumps({"episode_seconds": 1.0})))  # fmt: skip
    record = json.loads((out / "args.json").read_text())
    assert record["hyperparameters"]["critic_warmup_steps"] == 128
    policy = load_run(out)
    assert np.isfinite(policy.predict(np.zeros((2, policy.actor.obs_size)))[0]).all()


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (-1, "critic_warmup_steps .* must be >= 0"),
        (1.5, "critic_warmup_steps .* must be an integer"),
        (True, "critic_warmup_steps .* must be an integer"),
        (256, "must be below total_timesteps"),
    ],
)
def test_bad_warmup_values_are_refused_naming_the_key(tmp_path, small, value, message):
    from training.train_ppo import Args, main

    cfg = tmp_path / "hp.json"
    cfg.write_text(json.dumps({**small, "critic_warmup_steps": value}))
    with pytest.raises(ValueError, match=message):
        main(Args(mode="residual", seed=1, out=tmp_path / "run", config=cfg, progress_bar=False))
    assert not (tmp_path / "run").exists()


def test_the_warmup_is_refused_for_modes_whose_actor_it_does_not_know(tmp_path, small):
    from training.train_ppo import Args, main

    cfg = tmp_path / "hp.json"
    cfg.write_text(json.dumps({**small, "critic_warmup_steps": 64}))
    with pytest.raises(ValueError, match="critic_warmup_steps applies to mode"):
        main(Args(mode="mappo", seed=1, out=tmp_path / "run", config=cfg, progress_bar=False))
