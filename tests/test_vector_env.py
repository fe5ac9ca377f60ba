"""CoTransportVectorEnv: Gymnasium vector API, equivalence with the single env, autoreset."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from cotransport_env import CoTransportEnv
from cotransport_env.vector_env import CoTransportVectorEnv

KW = {"episode_seconds": 3.0, "lost_contact_seconds": 1.0}  # short episodes, many boundaries


def _actions(rng, k, size, scale=1.2):
    return rng.uniform(-scale, scale, (k, size)).astype(np.float32)


def test_make_vec_returns_native_vector_env():
    envs = gym.make_vec(
        "cotransport_env:CoTransport-v1",
        num_envs=8,
        vectorization_mode="vector_entry_point",
        n_robots=4,
        dim=3,
    )
    assert isinstance(envs, CoTransportVectorEnv)
    assert envs.num_envs == 8 and envs.config.n_robots == 4
    assert envs.observation_space.shape == (8, 4 * 3 + 12)
    assert envs.action_space.shape == (8, 12)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    single = gym.make("cotransport_env:CoTransport-v1", n_robots=4, dim=3)
    assert envs.single_observation_space == single.observation_space
    assert envs.single_action_space == single.action_space
    with pytest.raises(TypeError, match="unknown config keyword"):
        gym.make_vec("CoTransport-v1", num_envs=2, vectorization_mode="vector_entry_point", foo=1)


@pytest.mark.parametrize("kwargs", [{}, {"dim": 3, "n_robots": 5}, {"dim": 1, "n_robots": 3}])
def test_sub_env_equals_single_env_across_episode_boundaries(kwargs):
    k, seed, steps = 5, 11, 260
    vec = CoTransportVectorEnv(num_envs=k, **KW, **kwargs)
    singles = [CoTransportEnv(**KW, **kwargs) for _ in range(k)]
    obs, info = vec.reset(seed=seed)
    for i, env in enumerate(singles):
        o, inf = env.reset(seed=seed + i)
        np.testing.assert_array_equal(obs[i], o)
        assert info["tracking_error"][i] == inf["tracking_error"]
    rng = np.random.default_rng(0)
    size = vec.single_action_space.shape[0]
    done = [False] * k
    boundaries = 0
    reasons = set()
    for _ in range(steps):
        acts = _actions(rng, k, size)
        obs, rew, term, trunc, info = vec.step(acts)
        for i, env in enumerate(singles):
            if done[i]:
                o, inf = env.reset()
                r, te, tr = 0.0, False, False
                boundaries += 1
            else:
                o, r, te, tr, inf = env.step(acts[i])
            np.testing.assert_allclose(obs[i], o, rtol=0, atol=1e-12)
            assert rew[i] == pytest.approx(r, abs=1e-12)
            assert (term[i], trunc[i]) == (te, tr)
            assert info["tracking_error"][i] == pytest.approx(inf["tracking_error"], abs=1e-12)
            for key in ("reward_tracking", "reward_termination"):
                assert info["_" + key][i] == (key in inf)
            # the reason, coded, present in every row (SyncVectorEnv gives the single's str)
            assert info["termination_code"][i] == inf["termination_code"]
            assert info["_termination_code"][i]
            reasons.add(inf["termination_reason"])
            done[i] = te or tr
    assert boundaries >= 2 * k  # the comparison really crossed episode ends
    assert len(reasons) >= 2  # "" and at least one rule


def test_seeding_rules():
    vec = CoTransportVectorEnv(num_envs=3)
    a, _ = vec.reset(seed=5)
    b, _ = vec.reset(seed=[5, 6, 7])
    np.testing.assert_array_equal(a, b)
    c, _ = vec.reset(seed=[7, 6, 5])
    np.testing.assert_array_equal(a[0], c[2])
    assert not np.allclose(a[0], a[1])
    with pytest.raises(ValueError, match="num_envs=3"):
        vec.reset(seed=[1, 2])
    np.testing.assert_array_equal(vec.reset(seed=np.arange(5, 8))[0], a)  # numpy ints are fine
    before = vec.reset(seed=5)[0]
    for bad, exc in (([5, 6, -1], ValueError), ([5, 6, 1.5], TypeError), (True, TypeError),
                     (-3, ValueError)):  # fmt: skip
        with pytest.raises(exc, match="seed"):
            vec.reset(seed=bad)
        # Nothing was re-seeded by the failed call: the next unseeded episode is as before.
    ref = CoTransportVectorEnv(num_envs=3)
    ref.reset(seed=5)
    np.testing.assert_array_equal(vec.reset()[0], ref.reset()[0])
    assert before.shape == (3, 14)


def test_reset_mask_resets_only_selected():
    vec = CoTransportVectorEnv(num_envs=4, autoreset_mode="Disabled")
    obs0, _ = vec.reset(seed=0)
    obs1, *_ = vec.step(np.zeros((4, 6), np.float32))
    mask = np.array([False, True, False, True])
    obs2, _ = vec.reset(seed=100, options={"reset_mask": mask})
    np.testing.assert_array_equal(obs2[~mask], obs1[~mask])
    single = CoTransportEnv()
    np.testing.assert_array_equal(obs2[1], single.reset(seed=101)[0])
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": np.ones(3, bool)})


def test_next_step_autoreset_semantics():
    vec = CoTransportVectorEnv(num_envs=2, episode_seconds=0.5, control_dt=0.1)
    single = CoTransportEnv(episode_seconds=0.5, control_dt=0.1)
    single.reset(seed=0)
    vec.reset(seed=0)
    zeros = np.zeros((2, 6), np.float32)
    for _ in range(4):
        _, _, term, trunc, _ = vec.step(zeros)
        assert not (term | trunc).any()
    _, rew, term, trunc, info = vec.step(zeros)
    assert trunc.all() and not term.any() and info["_reward_tracking"].all()
    obs, rew, term, trunc, info = vec.step(zeros)  # the reset step
    np.testing.assert_array_equal(rew, 0.0)
    assert not (term | trunc).any()
    assert not info["_reward_tracking"].any()
    np.testing.assert_array_equal(info["time"], 0.0)
    for _ in range(5):
        single.step(zeros[0])
    np.testing.assert_array_equal(obs[0], single.reset()[0])  # the second episode's start


def test_same_step_autoreset_reports_final_obs():
    kw = {"episode_seconds": 0.5, "control_dt": 0.1}
    vec = CoTransportVectorEnv(num_envs=2, autoreset_mode=AutoresetMode.SAME_STEP, **kw)
    single = CoTransportEnv(**kw)
    vec.reset(seed=3)
    single.reset(seed=3)
    acts = np.full((2, 6), 0.2, np.float32)
    for _ in range(4):
        vec.step(acts)
        single.step(acts[0])
    obs, rew, term, trunc, info = vec.step(acts)
    o_last, r_last, _, tr_last, inf_last = single.step(acts[0])
    assert trunc.all() and tr_last
    assert info["_final_obs"].all()
    np.testing.assert_allclose(info["final_obs"][0], o_last, atol=1e-12)
    assert info["final_info"]["reward_tracking"][0] == pytest.approx(inf_last["reward_tracking"])
    assert rew[0] == pytest.approx(r_last)
    np.testing.assert_allclose(obs[0], single.reset()[0], atol=1e-12)  # already the new episode
    np.testing.assert_array_equal(info["time"], 0.0)
    obs, _, term, trunc, _ = vec.step(acts)  # steps normally, no extra reset step
    assert not (term | trunc).any()


def test_disabled_autoreset_refuses_to_step_ended_envs():
    vec = CoTransportVectorEnv(num_envs=2, autoreset_mode="Disabled", episode_seconds=0.05)
    vec.reset(seed=0)
    vec.step(np.zeros((2, 6)))
    with pytest.raises(RuntimeError, match="reset_mask"):
        vec.step(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="autoreset_mode"):
        CoTransportVectorEnv(num_envs=2, autoreset_mode="sometimes")


@pytest.mark.parametrize(
    ("bad", "exc"),
    [
        (np.zeros((3, 6)), (ValueError, r"actions must have shape \(4, 6\), got \(3, 6\)")),
        (np.zeros((4, 5)), (ValueError, r"actions must have shape \(4, 6\), got \(4, 5\)")),
        (np.zeros(24), (ValueError, r"actions must have shape \(4, 6\)")),
        (
            np.where(np.eye(4, 6) > 0, np.nan, 0.0),
            (ValueError, r"actions must be finite; sub-envs \[0, 1, 2, 3\]"),
        ),
        (np.full((4, 6), -np.inf), (ValueError, "actions must be finite")),
        ("fast", (TypeError, "actions must be numeric with shape")),
    ],
)
def test_bad_actions_raise_before_any_sub_env_moves(bad, exc):
    vec = CoTransportVectorEnv(num_envs=4)
    vec.reset(seed=0)
    before = [vec.world_state(k) for k in range(4)]
    with pytest.raises(exc[0], match=exc[1]):
        vec.step(bad)
    for k in range(4):
        after = vec.world_state(k)
        for key in before[k]:
            np.testing.assert_array_equal(before[k][key], after[key])


def test_observations_stay_in_space_and_close():
    vec = CoTransportVectorEnv(num_envs=16, **KW)
    obs, _ = vec.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(150):
        obs, *_ = vec.step(_actions(rng, 16, 6, scale=3.0))
        assert vec.observation_space.contains(obs)
    vec.close()
    assert vec.closed


def test_step_before_reset_raises_and_bad_num_envs():
    with pytest.raises(RuntimeError, match="reset"):
        CoTransportVectorEnv(num_envs=2).step(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="num_envs"):
        CoTransportVectorEnv(num_envs=0)


def test_a_rejected_masked_reset_changes_no_generator():
    vec = CoTransportVectorEnv(num_envs=3)
    vec.reset(seed=1)
    before = vec.np_random.bit_generator.state
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(seed=99, options={"reset_mask": np.ones(2, dtype=bool)})
    assert vec.np_random.bit_generator.state == before


def test_the_first_reset_must_reset_every_sub_env_and_world_state_checks_its_index():
    vec = CoTransportVectorEnv(num_envs=3)
    with pytest.raises(ValueError, match="first reset must reset every sub-env"):
        vec.reset(seed=0, options={"reset_mask": np.array([True, False, True])})
    vec.reset(seed=0, options={"reset_mask": np.ones(3, dtype=bool)})
    vec.reset(options={"reset_mask": np.array([True, False, False])})  # later: fine
    for bad in (-1, 3, True, 1.0):
        with pytest.raises(ValueError, match=r"index must be an int in \[0, 3\)"):
            vec.world_state(bad)
    with pytest.raises(ValueError, match="one generator per index"):
        vec.sim.reset_many([0, 1], [np.random.default_rng(0)])
