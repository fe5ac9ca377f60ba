"""The TorchRL env (cotransport_env.torchrl) and our envs under TorchRL's own wrappers."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from torchrl.envs import GymWrapper  # noqa: E402
from torchrl.envs.libs.pettingzoo import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from cotransport_env import CoTransportEnv  # noqa: E402
from cotransport_env.pettingzoo_env import (  # noqa: E402
    CoTransportParallelEnv,
    agent_observations,
)
from cotransport_env.torchrl import CoTransportTorchRLEnv  # noqa: E402
from cotransport_env.vector_env import CoTransportVectorEnv  # noqa: E402

# Short episodes with tight limits: random actions end (and truncate) some sub-envs early.
SHORT = {"episode_seconds": 0.6, "max_separation": 1.0, "lost_contact_seconds": 0.2}


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"observe_others": True, "n_robots": 4, "dim": 3, "dtype": torch.float64},
        {"backend": "numpy", **SHORT},
    ],
)
def test_check_env_specs(kwargs):
    env = CoTransportTorchRLEnv(num_envs=3, **kwargs)
    check_env_specs(env, seed=0)
    k, n = 3, env.n_robots
    assert env.batch_size == torch.Size([k])
    assert env.full_action_spec["robots", "action"].shape == (k, n, env.dim)
    assert env.full_reward_spec["robots", "reward"].shape == (k, n, 1)
    assert env.full_done_spec["done"].shape == (k, 1)
    assert env.observation_spec["robots", "observation"].shape == (
        k,
        n,
        env.agent_observation_size,
    )
    assert env.observation_spec["info", "termination_code"].dtype == torch.int64
    # A rollout through episode ends stays inside the specs.
    td = env.rollout(30, break_when_any_done=False)
    keys = list(env.observation_spec.keys(True, True))
    for t in range(td.shape[1]):
        assert env.observation_spec.is_in(td[:, t]["next"].select(*keys))


def _vector_step_reference(vec, actions):
    """One step of the vector env (autoreset disabled) as the TorchRL env reports it."""
    obs, reward, terminated, truncated, info = vec.step(actions)
    return obs, reward, terminated, truncated, info["tracking_error"], info["termination_code"]


def test_steps_match_vector_env():
    k, seed = 6, 11
    cfg = {"n_robots": 3, **SHORT}
    env = CoTransportTorchRLEnv(num_envs=k, dtype=torch.float64, **cfg)
    vec = CoTransportVectorEnv(num_envs=k, autoreset_mode="Disabled", **cfg)
    directions = vec.config.direction_matrix
    env.set_seed(seed)
    td = env.reset()
    obs, _ = vec.reset(seed=seed)
    np.testing.assert_array_equal(td["state"].numpy(), obs)
    rng = np.random.default_rng(0)
    n_ends = 0
    codes = set()
    for _ in range(40):
        actions = rng.uniform(-1.5, 1.5, size=(k, 3, 2)).astype(np.float32)
        td["robots", "action"] = torch.from_numpy(actions)
        td, td_next = env.step_and_maybe_reset(td)
        obs, reward, terminated, truncated, err, code = _vector_step_reference(
            vec, actions.astype(np.float64).reshape(k, -1)
        )
        nxt = td["next"]
        np.testing.assert_array_equal(nxt["state"].numpy(), obs)
        np.testing.assert_array_equal(
            nxt["robots", "observation"].numpy(), agent_observations(obs, directions)
        )
        np.testing.assert_array_equal(
            nxt["robots", "reward"].numpy(), np.broadcast_to(reward[:, None, None], (k, 3, 1))
        )
        np.testing.assert_array_equal(nxt["terminated"].numpy()[:, 0], terminated)
        np.testing.assert_array_equal(nxt["truncated"].numpy()[:, 0], truncated)
        np.testing.assert_array_equal(nxt["done"].numpy()[:, 0], terminated | truncated)
        np.testing.assert_array_equal(nxt["info", "tracking_error"].numpy()[:, 0], err)
        np.testing.assert_array_equal(nxt["info", "termination_code"].numpy()[:, 0], code)
        ended = terminated | truncated
        if ended.any():
            n_ends += int(ended.sum())
            codes.update(code[terminated].tolist())
            obs, _ = vec.reset(options={"reset_mask": ended})
        # The next step starts from the reset rows' first observations (the rest unchanged).
        np.testing.assert_array_equal(td_next["state"].numpy(), obs)
        td = td_next
    assert n_ends >= k  # partial resets were exercised (each sub-env ends at least once)
    assert codes - {0}  # and some ended by termination, not only truncation


def test_partial_reset_merge_is_torchrls():
    # The env's shortcut for TorchRL's masked merge after a partial reset gives TorchRL's result.
    from torchrl.envs import EnvBase

    k = 5
    env = CoTransportTorchRLEnv(num_envs=k)
    env.set_seed(0)
    td = env.reset()
    td["robots", "action"] = env.full_action_spec["robots", "action"].rand()
    td = env.step(td)
    nxt = td["next"].clone()
    nxt["robots", "action"] = td["robots", "action"]  # step_mdp keeps the action
    reset = torch.tensor([True, False, True, False, False]).unsqueeze(-1)
    out = env._reset(nxt.clone().set("_reset", reset))
    ours = env._reset_proc_data(nxt.clone().set("_reset", reset), out.clone())
    theirs = EnvBase._reset_proc_data(env, nxt.clone().set("_reset", reset), out.clone())
    assert set(ours.keys(True, True)) == set(theirs.keys(True, True))
    assert (ours == theirs).all()
    assert not ours["robots", "action"][reset[:, 0]].any()
    # With entries of its own in the input (a policy's), TorchRL's merge runs (zero-padded).
    extra = nxt.clone().set("_reset", reset).set("hidden", torch.ones(k, 2))
    merged = env._reset_proc_data(extra, out.clone())
    assert torch.equal(merged["hidden"][:, 0], (~reset[:, 0]).float())


def test_float32_is_the_cast_of_the_core():
    env32 = CoTransportTorchRLEnv(num_envs=4)
    env64 = CoTransportTorchRLEnv(num_envs=4, dtype=torch.float64)
    for env in (env32, env64):
        env.set_seed(3)
    td32, td64 = env32.reset(), env64.reset()
    assert td32["robots", "observation"].dtype == torch.float32
    assert torch.equal(td32["state"], td64["state"].float())
    action = env32.full_action_spec.rand()
    td32.update(action), td64.update(action)
    n32, n64 = env32.step(td32)["next"], env64.step(td64)["next"]
    assert torch.equal(n32["robots", "reward"], n64["robots", "reward"].float())


def test_seeding_matches_single_envs():
    k, seed = 4, 123
    env = CoTransportTorchRLEnv(num_envs=k, dtype=torch.float64, n_robots=4)
    env.set_seed(seed)
    td = env.reset()
    actions = np.random.default_rng(1).uniform(-1, 1, size=(5, k, 4, 2)).astype(np.float32)
    states = [td["state"].numpy().copy()]
    for a in actions:
        td["robots", "action"] = torch.from_numpy(a)
        td = env.step(td)["next"].clone()
        states.append(td["state"].numpy().copy())
    for i in range(k):
        single = CoTransportEnv(n_robots=4)
        obs, _ = single.reset(seed=seed + i)
        np.testing.assert_array_equal(states[0][i], obs)
        for t, a in enumerate(actions, start=1):
            obs = single.step(a[i].reshape(-1))[0]
            # batch K and batch 1 round alike up to an ulp (einsum order)
            np.testing.assert_allclose(states[t][i], obs, rtol=1e-12, atol=1e-12)
    # Re-seeding reproduces the first reset; no seed gives another draw.
    env.set_seed(seed)
    np.testing.assert_array_equal(env.reset()["state"].numpy(), states[0])
    assert not np.array_equal(env.reset()["state"].numpy(), states[0])


def test_bad_arguments():
    with pytest.raises(TypeError, match="no_such_key"):
        CoTransportTorchRLEnv(num_envs=2, no_such_key=1)
    with pytest.raises(TypeError, match="observe_others must be a bool, got str"):
        CoTransportTorchRLEnv(num_envs=2, observe_others="yes")
    with pytest.raises(ValueError, match="num_envs must be an int >= 1, got 0"):
        CoTransportTorchRLEnv(num_envs=0)
    with pytest.raises(ValueError, match=r"dtype must be torch\.float32 or torch\.float64"):
        CoTransportTorchRLEnv(num_envs=2, dtype=torch.int32)
    env = CoTransportTorchRLEnv(num_envs=2)
    td = env.reset()
    td["robots", "action"] = torch.full((2, 3, 2), float("nan"))
    with pytest.raises(ValueError, match="finite"):
        env.step(td)


# ---------------------------------------------------------------- TorchRL's own wrappers
# Our vector and PettingZoo envs report numeric infos with the same keys at reset and step,
# which is what TorchRL's GymWrapper and PettingZooWrapper need.


def test_gym_wrapper_refuses_next_step_autoreset():
    with pytest.raises(RuntimeError, match="SAME_STEP or DISABLED"):
        GymWrapper(CoTransportVectorEnv(num_envs=3))


def test_gym_wrapper_same_step_gives_the_vector_envs_numbers():
    k, seed = 3, 5
    env = GymWrapper(CoTransportVectorEnv(num_envs=k, autoreset_mode="SameStep", **SHORT))
    vec = CoTransportVectorEnv(num_envs=k, autoreset_mode="SameStep", **SHORT)
    check_env_specs(env, seed=0)
    env.set_seed(seed)  # resets with the seed (torchrl's rule); the next reset draws again
    td = env.reset()
    vec.reset(seed=seed)
    obs, _ = vec.reset()
    np.testing.assert_array_equal(td["observation"].numpy(), obs)
    rng = np.random.default_rng(0)
    n_ends = 0
    for _ in range(30):
        actions = rng.uniform(-1, 1, (k, 6)).astype(np.float32)
        td["action"] = torch.from_numpy(actions)
        td, td_next = env.step_and_maybe_reset(td)
        obs, reward, terminated, truncated, info = vec.step(actions)
        ended = terminated | truncated
        # "next" is the step's own result (the final observation and info of an ended
        # sub-env); the next root is the reset's.
        final_obs, final = obs.copy(), dict(info)
        if ended.any():
            n_ends += int(ended.sum())
            final_obs[ended] = np.stack(info["final_obs"][ended])
            final = {key: np.where(ended, info["final_info"][key], info[key]) for key in
                     ("tracking_error", "termination_code", "reward_tracking")}  # fmt: skip
        nxt = td["next"]
        np.testing.assert_array_equal(nxt["observation"].numpy(), final_obs)
        np.testing.assert_array_equal(td_next["observation"].numpy(), obs)
        np.testing.assert_array_equal(nxt["reward"].numpy()[:, 0], reward.astype(np.float32))
        np.testing.assert_array_equal(nxt["terminated"].numpy()[:, 0], terminated)
        np.testing.assert_array_equal(nxt["truncated"].numpy()[:, 0], truncated)
        for key in ("tracking_error", "termination_code", "reward_tracking"):
            np.testing.assert_array_equal(nxt[key].numpy(), final[key])
        td = td_next
    assert n_ends >= k


def test_gym_wrapper_disabled_autoreset_runs():
    # Disabled: torchrl resets ended sub-envs through reset_mask.
    env = GymWrapper(CoTransportVectorEnv(num_envs=3, autoreset_mode="Disabled", **SHORT))
    assert env.batch_size == torch.Size([3])
    td = env.rollout(20, break_when_any_done=False)
    assert td["next", "done"].any()
    # torchrl registers no info reader in this mode (it reads infos only with SameStep)
    assert "tracking_error" not in td["next"].keys()


def test_pettingzoo_wrapper_gives_the_parallel_envs_numbers():
    env = PettingZooWrapper(CoTransportParallelEnv(**SHORT), use_mask=False, seed=3)
    par = CoTransportParallelEnv(**SHORT)
    check_env_specs(env, seed=0)
    env.set_seed(3)  # resets with the seed
    par.reset(seed=3)
    td = env.reset()
    observations, _ = par.reset()
    agents = par.possible_agents
    rng = np.random.default_rng(0)
    n_ends, codes = 0, set()
    for _ in range(40):
        np.testing.assert_array_equal(
            td["robot", "observation"].numpy(), np.stack([observations[a] for a in agents])
        )
        actions = rng.uniform(-1, 1, (3, 2)).astype(np.float32)
        td["robot", "action"] = torch.from_numpy(actions)
        td, td_next = env.step_and_maybe_reset(td)
        observations, rewards, terms, truncs, infos = par.step(
            dict(zip(agents, actions, strict=True))
        )
        nxt = td["next", "robot"]
        np.testing.assert_array_equal(
            nxt["observation"].numpy(), np.stack([observations[a] for a in agents])
        )
        np.testing.assert_array_equal(
            nxt["reward"].numpy()[:, 0], np.float32([rewards[a] for a in agents])
        )
        np.testing.assert_array_equal(nxt["terminated"].numpy()[:, 0], [terms[a] for a in agents])
        for key in ("tracking_error", "termination_code", "reward_tracking", "reward_termination"):
            np.testing.assert_array_equal(
                nxt["info", key].numpy(), np.float32([infos[a][key] for a in agents])
            )
        if not par.agents:
            n_ends += 1
            codes.add(infos[agents[0]]["termination_code"])
            observations, _ = par.reset()
        td = td_next
    assert n_ends >= 2 and codes - {0}  # across episode ends, some by termination


def test_a_missing_action_or_one_that_is_not_real_floating_point_is_refused():
    env = CoTransportTorchRLEnv(num_envs=2)
    td = env.reset(seed=0)
    with pytest.raises(KeyError, match=r"no \('robots', 'action'\) entry"):
        env.step(td.clone())
    shape = env.full_action_spec["robots", "action"].shape
    for bad in (torch.zeros(shape, dtype=torch.bool), torch.zeros(shape, dtype=torch.int64),
                torch.zeros(shape, dtype=torch.complex64)):  # fmt: skip
        step = td.clone()
        step.set(("robots", "action"), bad)
        with pytest.raises(TypeError, match=f"real floating-point tensor, got {bad.dtype}"):
            env.step(step)
    ok = td.clone()
    ok.set(("robots", "action"), torch.zeros(shape))
    assert env.step(ok)["next", "robots", "observation"].shape[0] == 2
