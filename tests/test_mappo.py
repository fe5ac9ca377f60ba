"""MAPPO (``train_ppo --mode mappo``): the adapter's global-state rows, the policy's split
inputs, a tiny run end to end (record, export, ``load_run``, resume and its checks)."""

import json
import pickle
import re
import shutil
import zipfile

import numpy as np
import pytest
import torch
from gymnasium import spaces

from cotransport_env import CoTransportEnv, TransportConfig
from cotransport_env.pettingzoo_env import agent_observations
from cotransport_env.sb3 import CoTransportMultiAgentSB3VecEnv, CoTransportSB3VecEnv
from training import train_ppo
from training.mappo import MappoPolicy

torch.set_num_threads(1)
SHORT = {"episode_seconds": 0.5, "control_dt": 0.05}
TINY_HP = {
    "n_envs": 2, "n_steps": 16, "batch_size": 32, "n_epochs": 1, "learning_rate": 3e-4,
    "gamma": 0.98, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0, "max_grad_norm": 0.5,
    "net_arch": [8], "log_std_init": -1.0, "total_timesteps": 64, "eval_freq": 32,
    "n_eval_episodes": 1,
}  # fmt: skip


@pytest.mark.parametrize("observe_others", [False, True])
def test_global_state_rows_are_agent_observation_then_state(observe_others):
    venv = CoTransportMultiAgentSB3VecEnv(
        num_copies=2, global_state=True, observe_others=observe_others, **SHORT
    )
    plain = CoTransportMultiAgentSB3VecEnv(num_copies=2, observe_others=observe_others, **SHORT)
    team = CoTransportSB3VecEnv(num_envs=2, **SHORT)  # the state: the single-agent observation
    a = venv.agent_obs_size
    assert a == plain.observation_space.shape[0] and venv.state_size == 14
    assert venv.observation_space.shape == (a + 14,)
    for v in (venv, plain, team):
        v.seed(3)
    obs, ref, states = venv.reset(), plain.reset(), team.reset()
    rng = np.random.default_rng(0)
    for _ in range(10):
        np.testing.assert_array_equal(obs[:, :a], ref)
        np.testing.assert_array_equal(obs[:, a:], np.repeat(states, 3, axis=0))
        assert all(venv.observation_space.contains(row) for row in obs)
        acts = rng.uniform(-1, 1, (6, 2)).astype(np.float32)
        obs, rew, dones, infos = venv.step(acts)
        ref, rew_ref, dones_ref, infos_ref = plain.step(acts)
        states, _, _, infos_team = team.step(acts.reshape(2, 6))
        np.testing.assert_array_equal(rew, rew_ref)
        np.testing.assert_array_equal(dones, dones_ref)
    # every episode ended at the time limit: the terminal rows have the same layout
    assert dones.all()
    for row, info in enumerate(infos):
        terminal = info["terminal_observation"]
        np.testing.assert_array_equal(terminal[:a], infos_ref[row]["terminal_observation"])
        np.testing.assert_array_equal(terminal[a:], infos_team[row // 3]["terminal_observation"])
        assert info["TimeLimit.truncated"] is True


@pytest.mark.parametrize("critic_input", ["agent_specific", "state"])
def test_the_actor_reads_only_the_agent_observation_the_critic_what_it_is_told(critic_input):
    obs_space, act_space = spaces.Box(-5, 5, (26,)), spaces.Box(-1, 1, (2,))
    policy = MappoPolicy(obs_space, act_space, lambda _: 3e-4, actor_obs_size=12,
                         critic_input=critic_input, net_arch={"pi": [8], "vf": [16, 16]})  # fmt: skip
    extractor = policy.mlp_extractor
    assert extractor.policy_net[0].in_features == 12
    assert extractor.value_net[0].in_features == (26 if critic_input == "agent_specific" else 14)
    x = torch.randn(5, 26)
    y = x.clone()
    y[:, 12:] += 1.0  # another state, the same agent observations
    z = x.clone()
    z[:, :12] += 1.0  # other agent observations, the same state
    with torch.no_grad():
        mean = policy.get_distribution(x).distribution.mean
        assert torch.equal(mean, policy.get_distribution(y).distribution.mean)
        assert not torch.allclose(mean, policy.get_distribution(z).distribution.mean)
        v = policy.predict_values(x)
        assert not torch.allclose(v, policy.predict_values(y))
        assert torch.equal(v, policy.predict_values(z)) == (critic_input == "state")
    with pytest.raises(ValueError, match="critic_input"):
        MappoPolicy(obs_space, act_space, lambda _: 3e-4, actor_obs_size=12, critic_input="x")
    with pytest.raises(ValueError, match="actor_obs_size"):
        MappoPolicy(obs_space, act_space, lambda _: 3e-4, actor_obs_size=26)


def _argv(hp, out, *extra):
    argv = ["--mode", "mappo", "--config", str(hp), "--no-progress-bar", "--checkpoint-freq", "32",
            "--env-kwargs", json.dumps({"episode_seconds": 0.25}), *extra]  # fmt: skip
    return argv + (["--out", str(out)] if out is not None else [])


def test_a_mappo_run_records_exports_loads_and_resumes(tmp_path, capsys):
    from stable_baselines3 import PPO

    from training.policies import load_run

    hp = tmp_path / "hp.json"
    hp.write_text(json.dumps(TINY_HP))
    out = tmp_path / "run"
    train_ppo.cli(_argv(hp, out))
    record = json.loads((out / "args.json").read_text())
    assert record["mode"] == "mappo"
    assert record["hyperparameters"]["critic_input"] == "agent_specific"
    assert (record["obs_size"], record["action_size"]) == (12, 2)  # the actor's row
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["sb3_timesteps"] == 3 * summary["env_steps"] and summary["env_steps"] >= 64

    # load_run: the actor alone, on the single-agent observation, as SB3's model predicts
    # on the rows (agent observation + state) of the same observations.
    policy = load_run(out, best=False)
    assert policy.mode == "mappo" and policy.normalize.size == 12
    config = TransportConfig(episode_seconds=0.25)
    obs = np.stack([CoTransportEnv(config=config).reset(seed=s)[0] for s in range(4)])
    action, _ = policy.predict(obs)
    assert action.shape == (4, 6)
    model = PPO.load(out / "final_model.zip", device="cpu")  # our own run's zip
    vecnormalize = pickle.loads((out / "vecnormalize.pkl").read_bytes())
    rows = np.concatenate([agent_observations(obs, config), np.repeat(obs[:, None], 3, 1)], -1)
    ref, _ = model.predict(vecnormalize.normalize_obs(rows.reshape(12, -1)), deterministic=True)
    np.testing.assert_allclose(action.reshape(12, 2), ref, atol=1e-5)

    # Resume continues the run; another critic input is refused naming it.
    ckpt = out / "checkpoints" / "rl_model_96_steps.zip"  # SB3 steps: 32 env-steps x 3 robots
    state = hp.with_name("state.json")
    state.write_text(json.dumps({**TINY_HP, "critic_input": "state"}))
    with pytest.raises(SystemExit) as exc:
        train_ppo.cli(_argv(state, None, "--resume", str(ckpt), "--total-timesteps", "96"))
    assert exc.value.code == 2  # a usage error, before anything is written
    err = capsys.readouterr().err
    assert "critic_input: recorded 'agent_specific', now 'state'" in err
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    train_ppo.cli(_argv(hp, None, "--resume", str(ckpt), "--total-timesteps", "96"))
    resumed = json.loads((out / "train_summary.json").read_text())
    assert resumed["env_steps"] >= 96 and resumed["sb3_timesteps"] == 3 * resumed["env_steps"]
    assert load_run(out).mode == "mappo"

    # The checkpoint's own data are checked too: one without the actor's size is refused.
    ckpt2 = copy / "checkpoints" / "rl_model_96_steps.zip"
    with zipfile.ZipFile(ckpt2) as z:
        members = {n: z.read(n) for n in z.namelist()}
    data = json.loads(members["data"])
    data["policy_kwargs"].pop("actor_obs_size")
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(ckpt2, "w") as z:
        for name, content in members.items():
            z.writestr(name, content)
    argv = _argv(hp, None, "--resume", str(ckpt2), "--total-timesteps", "96")
    with pytest.raises(ValueError, match="actor_obs_size: the checkpoint records none"):
        train_ppo.prepare(train_ppo.parse_args(argv))


@pytest.mark.parametrize(
    ("extra", "config", "fragment"),
    [
        (["--mode", "multi"], {"critic_input": "state"}, "critic_input applies to mode(s) ['mappo']"),
        ([], {"critic_input": "global"}, "critic_input"),
    ],
)  # fmt: skip
def test_critic_input_is_checked(tmp_path, extra, config, fragment):
    hp = tmp_path / "hp.json"
    hp.write_text(json.dumps({**TINY_HP, **config}))
    with pytest.raises(ValueError, match=re.escape(fragment)):
        train_ppo.prepare(train_ppo.parse_args([*_argv(hp, tmp_path / "run"), *extra]))
    assert not (tmp_path / "run").exists()
