"""``log_std_min``: a floor on a PPO policy's log standard deviation (an optional
hyperparameter; of the shipped configs only ``mappo_floor.json`` sets it), kept after every
update."""

from __future__ import annotations

import json

import numpy as np
import pytest


@pytest.mark.parametrize("mode", ["single", "mappo"])
def test_a_run_with_a_floor_keeps_it_records_it_and_loads(tmp_path, train_tiny, tiny_ppo_hp, mode):
    """With a large learning rate the log-std moves in the first updates; with the floor at
    its initial value every exported log-std (best, final) and every checkpoint's stays at or
    above it (single: some entry was pushed down onto it, where the run without the floor
    goes below, the next test)."""
    from stable_baselines3 import PPO

    from training.policies import load_run

    hp = {**tiny_ppo_hp, "learning_rate": 0.05, "n_epochs": 4, "log_std_min": -1.0}
    if mode == "mappo":
        hp["critic_input"] = "agent_specific"
    out = train_tiny(hp, mode=mode)
    record = json.loads((out / "args.json").read_text())
    assert record["hyperparameters"]["log_std_min"] == -1.0
    exported = [np.load(out / f"policy_{w}.npz")["log_std"] for w in ("best", "final")]
    zips = sorted((out / "checkpoints").glob("*.zip"))
    assert zips
    saved = [PPO.load(z, device="cpu").policy.log_std.detach().numpy() for z in zips]
    for log_std in [*exported, *saved]:
        assert (log_std >= -1.0 - 1e-7).all(), log_std
    if mode == "single":
        assert np.isclose(exported[1], -1.0, atol=1e-7).any(), exported[1]  # the floor held
    load_run(out)  # the exported arrays, as for any run


def test_without_the_floor_the_same_run_goes_below_it(tmp_path, train_tiny, tiny_ppo_hp):
    """The test above can fail: the same run without the floor ends with a log-std below
    the initial value."""
    hp = {**tiny_ppo_hp, "learning_rate": 0.05, "n_epochs": 4}
    out = train_tiny(hp)
    assert (np.load(out / "policy_final.npz")["log_std"] < -1.0 - 1e-3).any()


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (
            float("nan"),
            r"log_std_min \(from .*hp.json or its option\) must be a finite number, got nan",
        ),
        ("0.01", r"log_std_min \(from .*\) must be a number, got '0.01'"),
        (None, r"log_std_min \(from .*\) must be a number, got None"),
        (True, r"log_std_min \(from .*\) must be a number, got True"),
        (-0.5, r"log_std_min \(from .*\) = -0.5 must be <= log_std_init \(-1.0\)"),
    ],
)
def test_bad_floors_are_refused_naming_the_key(tmp_path, train_tiny, tiny_ppo_hp, value, message):
    hp = {**tiny_ppo_hp, "log_std_min": value}
    with pytest.raises(ValueError, match=message):
        train_tiny(hp)
    assert not (tmp_path / "run").exists()


def test_sac_refuses_the_floor(tmp_path, train_tiny):
    """SAC's log-std is a network output (clipped by SB3), not a parameter: its own set
    refuses the key, naming it."""
    from training import CONFIG_DIR

    hp = json.loads((CONFIG_DIR / "sac.json").read_text())
    hp["log_std_min"] = -3.0
    with pytest.raises(ValueError, match=r"unknown hyperparameter\(s\) \['log_std_min'\]"):
        train_tiny(hp, mode="sac")


def test_a_resumed_run_keeps_its_floor_and_refuses_another(
    tmp_path, train_tiny, tiny_ppo_hp, capsys
):
    from training import train_ppo

    hp = {**tiny_ppo_hp, "learning_rate": 0.05, "n_epochs": 4, "log_std_min": -1.0}
    out = train_tiny(hp)
    ckpt = sorted((out / "checkpoints").glob("*.zip"))[-1]
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**hp, "log_std_min": -1.5}))
    argv = ["--config", str(other), "--no-progress-bar", "--resume", str(ckpt), "--seed", "1",
            "--n-envs", "4", "--checkpoint-freq", "128",
            "--total-timesteps", "512", "--env-kwargs", json.dumps({"episode_seconds": 1.0})]  # fmt: skip
    with pytest.raises(SystemExit) as exc:
        train_ppo.cli(argv)
    assert exc.value.code == 2
    assert "hyperparameter log_std_min" in capsys.readouterr().err
    argv[1] = str(tmp_path / "hp.json")  # the run's own file: resumes, the floor still held
    train_ppo.cli(argv)
    record = json.loads((out / "args.json").read_text())
    assert record["hyperparameters"]["total_timesteps"] == 512
    assert (np.load(out / "policy_final.npz")["log_std"] >= -1.0 - 1e-7).all()


@pytest.mark.parametrize("policy", ["single", "mappo"])
def test_the_callback_raises_every_entry_below_the_floor_to_it_and_leaves_the_others(policy):
    """On both policy classes (SB3's and MAPPO's own), whatever the tiny runs above do to
    their log-std: entries below the floor are set to it at training start and before every
    rollout, the others are left alone."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO

    from training.trainers.sb3.mappo import MappoPolicy
    from training.trainers.sb3.residual import LogStdFloor

    env = gym.make("Pendulum-v1")  # 3 observations: MAPPO's actor reads the first 2
    env.action_space = gym.spaces.Box(-2.0, 2.0, (2,))
    if policy == "mappo":
        model = PPO(MappoPolicy, env, n_steps=8, batch_size=8, device="cpu",
                    policy_kwargs={"actor_obs_size": 2})  # fmt: skip
    else:
        model = PPO("MlpPolicy", env, n_steps=8, batch_size=8, device="cpu")
    cb = LogStdFloor(-2.5)
    cb.init_callback(model)
    for hook in (lambda: cb.on_training_start({}, {}), cb.on_rollout_start):
        with torch.no_grad():
            model.policy.log_std.copy_(torch.tensor([-5.0, -1.0]))
        hook()
        np.testing.assert_array_equal(model.policy.log_std.detach().numpy(), [-2.5, -1.0])


def test_an_interrupted_run_saves_its_final_policy_above_the_floor(
    tmp_path, train_tiny, tiny_ppo_hp, monkeypatch
):
    """A stop (SIGINT/SIGTERM) during an update ends learn() without on_training_end: the
    final model and policy are still clamped before they are saved."""
    import signal

    import torch
    from stable_baselines3 import PPO

    from training.runs.stop_signals import Stopped

    calls = []
    original = PPO.train

    def train_then_stop(self):
        original(self)
        calls.append(1)
        if len(calls) == 3:  # an update pushed the log-std below the floor, then the signal
            with torch.no_grad():
                self.policy.log_std.fill_(-1.7)
            raise Stopped(int(signal.SIGINT))

    monkeypatch.setattr(PPO, "train", train_then_stop)
    hp = {**tiny_ppo_hp, "log_std_min": -1.0, "total_timesteps": 2048, "eval_freq": 100000}
    out = train_tiny(hp)
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["interrupted"] and len(calls) == 3
    for name in ("policy_final.npz", "policy_best.npz"):
        assert (np.load(out / name)["log_std"] >= -1.0 - 1e-7).all(), name
    final = PPO.load(out / "final_model.zip", device="cpu")
    assert (final.policy.log_std.detach().numpy() >= -1.0 - 1e-7).all()
