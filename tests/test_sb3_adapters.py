"""SB3 adapters: SB3's own expectations (seeding, bootstrapped truncations, wrappers)."""

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from cotransport_env import CoTransportEnv
from cotransport_env.sb3 import CoTransportSB3VecEnv

torch.set_num_threads(1)
SHORT = {"episode_seconds": 0.5, "control_dt": 0.05, "lost_contact_seconds": None}


def test_infos_carry_terminal_observation_and_time_limit_flag():
    venv = CoTransportSB3VecEnv(num_envs=3, **SHORT)
    venv.seed(7)
    obs = venv.reset()
    singles = [CoTransportEnv(**SHORT) for _ in range(3)]
    for k, env in enumerate(singles):
        np.testing.assert_array_equal(obs[k], env.reset(seed=7 + k)[0])
    acts = np.full((3, 6), 0.1, np.float32)
    for step in range(10):
        obs, rew, dones, infos = venv.step(acts)
        last = [env.step(acts[k]) for k, env in enumerate(singles)]
        if step < 9:
            assert not dones.any() and all(i == {} for i in infos)
    assert dones.all()
    for k, env in enumerate(singles):
        o_last, r_last, term, trunc, _ = last[k]
        assert trunc and not term
        assert infos[k]["TimeLimit.truncated"] is True
        np.testing.assert_allclose(infos[k]["terminal_observation"], o_last, atol=1e-12)
        assert rew[k] == pytest.approx(r_last)
        np.testing.assert_allclose(obs[k], env.reset()[0], atol=1e-12)  # already reset


def test_termination_is_not_flagged_as_time_limit():
    venv = CoTransportSB3VecEnv(num_envs=2, lost_contact_seconds=0.2)
    venv.reset()
    outward = np.tile(venv.config.direction_matrix.ravel(), (2, 1)).astype(np.float32)
    for _ in range(40):
        _, _, dones, infos = venv.step(outward)
        if dones.any():
            break
    assert dones.all()
    assert all(i["TimeLimit.truncated"] is False for i in infos)


def test_ppo_with_seed_is_reproducible():
    def train():
        venv = CoTransportSB3VecEnv(num_envs=4, **SHORT)
        model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=3, device="cpu")
        model.learn(256)
        return model.policy.state_dict(), model.rollout_buffer.observations.copy()

    (p1, o1), (p2, o2) = train(), train()
    np.testing.assert_array_equal(o1, o2)
    for k in p1:
        assert torch.equal(p1[k], p2[k])


def test_ppo_bootstraps_truncations():
    """With V(s) forced to a constant C, PPO's buffer reward at a time-limit end is
    r + gamma * C; at other steps it is r."""
    venv = CoTransportSB3VecEnv(num_envs=2, **SHORT)
    model = PPO("MlpPolicy", venv, n_steps=25, batch_size=50, n_epochs=1, seed=0, device="cpu")
    const = 5.0
    model.policy.predict_values = lambda obs: torch.full((obs.shape[0], 1), const)
    raw = []

    class Recorder:
        def __init__(self, venv):
            self._step = venv.step_wait

        def __call__(self):
            out = self._step()
            raw.append((out[1].copy(), out[2].copy()))
            return out

    venv.step_wait = Recorder(venv)
    model.learn(50)
    buf = model.rollout_buffer.rewards  # (n_steps, n_envs)
    rewards = np.array([r for r, _ in raw])[-25:]
    dones = np.array([d for _, d in raw])[-25:]
    assert dones.sum() >= 2  # 10-step episodes: truncations happened in this rollout
    np.testing.assert_allclose(buf[dones], rewards[dones] + model.gamma * const, rtol=1e-5)
    np.testing.assert_allclose(buf[~dones], rewards[~dones], rtol=1e-5)


def test_vec_normalize_and_vec_monitor_wrap_it():
    venv = VecMonitor(VecNormalize(CoTransportSB3VecEnv(num_envs=4, **SHORT)))
    model = PPO("MlpPolicy", venv, n_steps=20, batch_size=40, n_epochs=1, seed=0, device="cpu")
    model.learn(160)
    # VecMonitor saw whole episodes (10 steps each) from the adapter's dones.
    assert len(model.ep_info_buffer) >= 8
    assert all(ep["l"] == 10 for ep in model.ep_info_buffer)
    norm = venv.venv
    assert norm.obs_rms.count > 100


def test_attribute_access_and_bad_actions():
    venv = CoTransportSB3VecEnv(num_envs=2)
    assert venv.get_attr("render_mode") == [None, None]
    assert venv.get_attr("num_envs", indices=[0]) == [2]
    assert venv.env_is_wrapped(object) == [False, False]
    venv.reset()
    venv.step_async(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="shape"):
        venv.step_wait()
    with pytest.raises(RuntimeError, match="step_async"):
        venv.step_wait()


def test_multi_agent_adapter_rows_seeds_and_terminal_observations():
    from cotransport_env.pettingzoo_env import agent_observations
    from cotransport_env.sb3 import CoTransportMultiAgentSB3VecEnv

    venv = CoTransportMultiAgentSB3VecEnv(num_copies=2, **SHORT)
    assert venv.num_envs == 6 and venv.action_space.shape == (2,)
    venv.seed(7)
    obs = venv.reset()
    singles = [CoTransportEnv(**SHORT) for _ in range(2)]
    cfg = venv.config
    for k, env in enumerate(singles):
        o, _ = env.reset(seed=7 + k)  # copy k is seeded 7 + k, as in the vector env
        np.testing.assert_array_equal(obs[3 * k : 3 * k + 3], agent_observations(o[None], cfg)[0])
    rng = np.random.default_rng(0)
    last = [None, None]
    for step in range(10):
        acts = rng.uniform(-1, 1, (6, 2)).astype(np.float32)
        obs, rew, dones, infos = venv.step(acts)
        for k, env in enumerate(singles):
            o, r, term, trunc, _ = env.step(acts[3 * k : 3 * k + 3].ravel())  # row k*N + i
            last[k] = o
            np.testing.assert_allclose(rew[3 * k : 3 * k + 3], r)
            assert (dones[3 * k : 3 * k + 3] == (term or trunc)).all()
            if step < 9:
                np.testing.assert_allclose(
                    obs[3 * k : 3 * k + 3], agent_observations(o[None], cfg)[0], atol=1e-12
                )
    assert dones.all()
    for k in range(2):
        rows = infos[3 * k : 3 * k + 3]
        assert all(info["TimeLimit.truncated"] is True for info in rows)
        np.testing.assert_allclose(
            np.stack([info["terminal_observation"] for info in rows]),
            agent_observations(last[k][None], cfg)[0],
            atol=1e-12,
        )
