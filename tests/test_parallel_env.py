"""cotransport_v1 (PettingZoo): API tests, equivalence with CoTransport-v1, bad actions, the
per-agent observation function and the decentralised QP controller."""

import types
import warnings

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test
from pettingzoo.test.max_cycles_test import max_cycles_test
from pettingzoo.utils import BaseWrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

import cotransport_env
from baselines.qp_controller import DecentralizedQPController, QPController
from cotransport_env import CoTransportEnv, ObsLayout, cotransport_v1
from cotransport_env.pettingzoo_env import (
    AgentObsLayout,
    CoTransportParallelEnv,
    agent_observations,
)
from cotransport_env.task import REWARD_TERMS

# (dim, N) from 2 to 8 robots, N >= dim + 1; 1D N=4 has repeated directions (+1, -1, +1, -1).
SHAPES = [(1, 2), (1, 4), (2, 3), (2, 4), (2, 8), (3, 4), (3, 5), (3, 8)]


def split(obs, layout: ObsLayout, i: int, direction, others: bool) -> np.ndarray:
    """Robot i's agent observation built by hand from the single env's observation."""
    p = layout.unpack(obs)
    rel = p["robot_rel_pos"]
    parts = [rel[i], direction, p["object_vel"], p["command_vel"], p["command_acc"]]
    parts += [p["tracking_error"]]
    if others:
        n = layout.n_robots
        parts += [rel[(i + k) % n] for k in range(1, n)]
    return np.concatenate(parts)


def check_agent_obs(obs, single_obs, env: CoTransportParallelEnv):
    for i, agent in enumerate(env.possible_agents):
        assert env.observation_space(agent).contains(obs[agent]), (agent, obs[agent])
        ref = split(single_obs, env.layout, i, env.config.direction_matrix[i], env.observe_others)
        np.testing.assert_array_equal(obs[agent], ref)


# ---------------------------------------------------------------- PettingZoo's own tests


@pytest.mark.parametrize("observe_others", [False, True])
@pytest.mark.parametrize("kwargs", [{}, {"dim": 3, "n_robots": 5}, {"dim": 1, "n_robots": 2}])
def test_pettingzoo_parallel_and_aec_api_tests_without_warnings(kwargs, observe_others):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(cotransport_v1.parallel_env(observe_others=observe_others, **kwargs), 500)
        api_test(cotransport_v1.env(observe_others=observe_others, **kwargs), 100)


def test_pettingzoo_seed_test_and_seeds_matter():
    parallel_seed_test(lambda: cotransport_v1.parallel_env(dim=3, n_robots=4), 200)
    env = cotransport_v1.parallel_env()
    a = env.reset(seed=1)[0]["robot_0"]
    b = env.reset(seed=2)[0]["robot_0"]
    c = env.reset(seed=1)[0]["robot_0"]
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(a, c)


def test_pettingzoo_max_cycles_test_via_episode_seconds():
    # PettingZoo's max_cycles is episode_seconds / control_dt here.
    dt = 0.05
    mod = types.SimpleNamespace(
        parallel_env=lambda max_cycles: cotransport_v1.parallel_env(
            episode_seconds=max_cycles * dt
        ),
        env=lambda max_cycles: cotransport_v1.env(episode_seconds=max_cycles * dt),
    )
    max_cycles_test(mod)


# ---------------------------------------------------------------- episode end


def test_truncation_after_episode_steps_empties_agents():
    env = cotransport_v1.parallel_env(episode_seconds=1.0, control_dt=0.05)
    env.reset(seed=0)
    zero = {a: np.zeros(2, np.float32) for a in env.possible_agents}
    for _ in range(19):
        _, _, term, trunc, _ = env.step(zero)
        assert not any(term.values()) and not any(trunc.values())
        assert env.agents == env.possible_agents
    obs, rew, term, trunc, info = env.step(zero)
    assert all(trunc.values()) and not any(term.values())
    assert set(obs) == set(rew) == set(info) == set(env.possible_agents)
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step(zero)
    env.reset()
    assert env.agents == env.possible_agents


def test_termination_matches_single_env_and_empties_agents():
    # Every robot drives straight away from the object: separation termination.
    kw = {"dim": 2, "n_robots": 3}
    env, single = cotransport_v1.parallel_env(**kw), CoTransportEnv(**kw)
    obs, _ = env.reset(seed=4)
    single.reset(seed=4)
    away = {a: env.config.direction_matrix[i] for i, a in enumerate(env.possible_agents)}
    for step in range(100):  # noqa: B007 (read after the loop)
        obs, rew, term, trunc, info = env.step(away)
        s_obs, s_rew, s_term, s_trunc, s_info = single.step(np.concatenate(list(away.values())))
        check_agent_obs(obs, s_obs, env)
        assert rew == dict.fromkeys(env.possible_agents, s_rew)
        if s_term:
            break
    assert 0 < step < 99
    assert all(term.values()) and not any(trunc.values())
    assert info["robot_1"]["reward_termination"] < 0
    assert env.agents == []
    assert env.state_space.contains(env.state())


# ---------------------------------------------------------------- equivalence with CoTransport-v1


@pytest.mark.parametrize("observe_others", [False, True])
@pytest.mark.parametrize(("dim", "n"), SHAPES)
def test_matches_single_env_step_for_step(dim, n, observe_others):
    kw = {"dim": dim, "n_robots": n, "action_penalty": 0.1, "penetration_penalty": 1.0}
    env = cotransport_v1.parallel_env(observe_others=observe_others, **kw)
    single = CoTransportEnv(**kw)
    agents = env.possible_agents
    assert agents == [f"robot_{i}" for i in range(n)]
    lay = env.agent_layout
    assert lay.size == 6 * dim + (n - 1) * dim * observe_others
    rng = np.random.default_rng(0)
    obs, infos = env.reset(seed=7)
    s_obs, s_info = single.reset(seed=7)
    for _ in range(60):
        check_agent_obs(obs, s_obs, env)
        np.testing.assert_array_equal(env.state(), s_obs)
        assert env.state_space.contains(env.state())
        for a in agents:
            # the single env's infos, numeric (no string reason, reward terms 0.0 at reset)
            expected = {k: v for k, v in s_info.items() if k != "termination_reason"}
            for term in REWARD_TERMS:
                expected.setdefault(term.name, 0.0)
            assert infos[a].keys() == expected.keys()
            for k, v in expected.items():
                np.testing.assert_array_equal(infos[a][k], v)
        action = rng.uniform(-1.2, 1.2, (n, dim))  # some out of range: clipped in both
        obs, rew, term, trunc, infos = env.step(dict(zip(agents, action, strict=True)))
        s_obs, s_rew, s_term, s_trunc, s_info = single.step(action.reshape(-1))
        assert rew == dict.fromkeys(agents, s_rew)
        assert term == dict.fromkeys(agents, s_term)
        assert trunc == dict.fromkeys(agents, s_trunc)
        if s_term or s_trunc:
            assert env.agents == []
            obs, infos = env.reset()
            s_obs, s_info = single.reset()
    assert env.observation_space(agents[0]).shape == (lay.size,)


# ---------------------------------------------------------------- spaces and construction


def test_spaces_are_cached_per_agent_and_finite():
    env = cotransport_v1.parallel_env(dim=3, n_robots=4, observe_others=True)
    spaces_ = [env.observation_space(a) for a in env.possible_agents]
    for a, space in zip(env.possible_agents, spaces_, strict=True):
        assert env.observation_space(a) is space
        assert env.action_space(a) is env.action_space(a)
        assert space.dtype == np.float64 and space.shape == ((4 + 5) * 3,)
        assert np.all(np.isfinite(space.high)) and np.all(space.high > 0)
        act = env.action_space(a)
        assert act.dtype == np.float32 and act.shape == (3,)
        assert np.all(act.low == -1) and np.all(act.high == 1)
    assert spaces_[0] is not spaces_[1]  # seeding one agent's space leaves the others alone
    lay = env.agent_layout
    np.testing.assert_array_equal(spaces_[0].high[lay.contact_direction], 1.0)
    assert env.state_space == CoTransportEnv(dim=3, n_robots=4).observation_space
    with pytest.raises(ValueError, match="unknown agent 'robot_4'"):
        env.observation_space("robot_4")


def test_metadata_module_alias_and_aec_wrapping():
    assert cotransport_env.parallel_env is cotransport_v1.parallel_env
    assert cotransport_env.env is cotransport_v1.env
    assert cotransport_env.raw_env is cotransport_v1.raw_env
    # PettingZoo's convention (MPE2): raw_env is the AEC env unwrapped, env wraps it, and
    # parallel_env is the parallel form.
    aec = cotransport_v1.raw_env(n_robots=4)
    assert isinstance(aec, pettingzoo.AECEnv) and not isinstance(aec, BaseWrapper)
    assert isinstance(aec.unwrapped, CoTransportParallelEnv)
    wrapped = cotransport_v1.env(n_robots=4)
    assert isinstance(wrapped, OrderEnforcingWrapper) and isinstance(
        wrapped.env, cotransport_v1.raw_env
    )
    assert isinstance(cotransport_v1.parallel_env(), CoTransportParallelEnv)
    import cotransport_env.pettingzoo_env as module  # a module, not shadowed by a function

    assert module.parallel_env is cotransport_env.parallel_env
    env = cotransport_v1.parallel_env(control_dt=0.01)
    assert env.metadata["name"] == "cotransport_v1" and env.metadata["is_parallelizable"]
    assert env.metadata["render_fps"] == 100 and env.metadata["render_modes"] == [
        "human",
        "rgb_array",
    ]
    aec = cotransport_v1.env()
    assert isinstance(aec, OrderEnforcingWrapper)  # around raw_env, which checks each action
    assert isinstance(aec.unwrapped, CoTransportParallelEnv)


def test_bad_config_and_calls_before_reset():
    with pytest.raises(TypeError, match="unknown config keyword"):
        cotransport_v1.parallel_env(n_robot=3)
    with pytest.raises(ValueError, match="n_robots"):
        cotransport_v1.parallel_env(n_robots=2, dim=2)
    with pytest.raises(TypeError, match="observe_others must be a bool"):
        cotransport_v1.parallel_env(observe_others="yes")
    with pytest.raises(ValueError, match="render_mode"):
        cotransport_v1.parallel_env(render_mode="ascii")
    env = cotransport_v1.parallel_env()
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({a: np.zeros(2) for a in env.possible_agents})
    with pytest.raises(RuntimeError, match="reset"):
        env.state()


# ---------------------------------------------------------------- bad actions


def _good(env):
    return {a: np.full(env.config.dim, 0.1 * i) for i, a in enumerate(env.possible_agents)}


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        (lambda acts: acts.pop("robot_1"), ValueError, r"no action for agent\(s\) \['robot_1'\]"),
        (lambda acts: acts.update(robot_7=np.zeros(2)), ValueError, "unknown agent.*'robot_7'"),
        (lambda acts: acts.update(robot_2=np.zeros(3)), ValueError, "'robot_2'.*shape \\(2,\\)"),
        (lambda acts: acts.update(robot_0=[np.nan, 0]), ValueError, "'robot_0'.*finite"),
        (lambda acts: acts.update(robot_2=[0, np.inf]), ValueError, "'robot_2'.*finite"),
        (lambda acts: acts.update(robot_1="fast"), TypeError, "'robot_1'.*numeric"),
    ],
)
def test_bad_actions_raise_and_leave_state_untouched(change, error, match):
    env, ref = cotransport_v1.parallel_env(), cotransport_v1.parallel_env()
    env.reset(seed=3)
    ref.reset(seed=3)
    env.step(_good(env))
    ref.step(_good(ref))
    before = env._team.world_state()
    bad = _good(env)
    change(bad)
    with pytest.raises(error, match=match):
        env.step(bad)
    after = env._team.world_state()
    for k, v in before.items():
        np.testing.assert_array_equal(after[k], v)
    # Nothing consumed: the next good step is the reference env's.
    obs, *_ = env.step(_good(env))
    ref_obs, *_ = ref.step(_good(ref))
    np.testing.assert_array_equal(obs["robot_0"], ref_obs["robot_0"])
    assert env.agents == env.possible_agents


def test_actions_not_a_dict_and_out_of_range_clipped():
    env, ref = cotransport_v1.parallel_env(), cotransport_v1.parallel_env()
    env.reset(seed=0)
    ref.reset(seed=0)
    with pytest.raises(TypeError, match="dict"):
        env.step([np.zeros(2)] * 3)
    big = {"robot_0": [5.0, -7.0], "robot_1": [0.5, 2.0], "robot_2": [-3.0, 0.0]}
    clipped = {"robot_0": [1.0, -1.0], "robot_1": [0.5, 1.0], "robot_2": [-1.0, 0.0]}
    obs, *_ = env.step(big)
    ref_obs, *_ = ref.step(clipped)
    np.testing.assert_array_equal(env.state(), ref.state())


def test_aec_bad_action_names_agent_and_cycle_can_be_completed():
    aec = cotransport_v1.env()
    aec.reset(seed=0)
    aec.step(np.zeros(2, np.float32))
    aec.step(np.zeros(2, np.float32))
    assert aec.agent_selection == "robot_2"
    with pytest.raises(ValueError, match="'robot_2'"):
        aec.step(np.array([np.nan, 0.0]))
    aec.step(np.zeros(2, np.float32))
    assert aec.agent_selection == "robot_0"
    assert aec.unwrapped._team.world_state()["steps"] == 1


def test_aec_bad_action_of_a_first_agent_is_rejected_at_once():
    aec = cotransport_v1.env()
    aec.reset(seed=0)
    with pytest.raises(ValueError, match="'robot_0'"):
        aec.step(np.array([np.nan, 0.0]))
    assert aec.agent_selection == "robot_0"  # not stored: robot_0 steps again
    for _ in range(3):
        aec.step(np.zeros(2, np.float32))
    assert aec.agent_selection == "robot_0"
    assert aec.unwrapped._team.world_state()["steps"] == 1
    with pytest.raises(TypeError, match="'robot_0'"):
        aec.step("fast")


# ---------------------------------------------------------------- agent_observations


@pytest.mark.parametrize("observe_others", [False, True])
@pytest.mark.parametrize(("dim", "n"), [(1, 3), (2, 5), (3, 4)])
def test_agent_observations_batched_equals_per_row_reference(dim, n, observe_others, rng):
    layout = ObsLayout(n, dim)
    dirs = rng.normal(size=(n, dim))
    glob = rng.normal(size=(9, layout.size))
    out = agent_observations(glob, dirs, observe_others)
    lay = AgentObsLayout(n, dim, observe_others)
    assert out.shape == (9, n, lay.size)
    for b in range(9):
        for i in range(n):
            ref = split(glob[b], layout, i, dirs[i], observe_others)
            np.testing.assert_array_equal(out[b, i], ref)
    parts = lay.unpack(out)
    assert set(parts) == set(lay.names)
    np.testing.assert_array_equal(parts["contact_direction"], np.broadcast_to(dirs, (9, n, dim)))
    if observe_others:
        # The k-th other of robot i is robot i+k+1 (mod N), for every i.
        rel = layout.unpack(glob)["robot_rel_pos"]
        for i in range(n):
            np.testing.assert_array_equal(parts["others_rel_pos"][:, i, 0], rel[:, (i + 1) % n])
    if dim == 3 and not observe_others:  # a config stands for its directions
        cfg = cotransport_env.TransportConfig(dim=dim, n_robots=n)
        np.testing.assert_array_equal(
            agent_observations(glob, cfg), agent_observations(glob, cfg.direction_matrix)
        )
    glob[0, 0] = 123.0  # the result is a copy, not a view
    assert out[0, 0, 0] != 123.0


def test_agent_observations_rejects_bad_shapes():
    dirs = np.eye(2)[[0, 1, 0]]
    with pytest.raises(ValueError, match=r"global_obs must have shape \(batch, 14\)"):
        agent_observations(np.zeros(14), dirs)
    with pytest.raises(ValueError, match=r"global_obs must have shape \(batch, 14\)"):
        agent_observations(np.zeros((2, 13)), dirs)
    with pytest.raises(ValueError, match="directions must have shape"):
        agent_observations(np.zeros((2, 14)), np.zeros(6))
    with pytest.raises(ValueError, match="last axis of length 12"):
        AgentObsLayout(3, 2).unpack(np.zeros(13))


# ---------------------------------------------------------------- decentralised controller


@pytest.mark.parametrize(
    ("kwargs", "solver", "batched"),
    [
        ({"command": "paper", "start": "paper"}, "auto", False),  # piqp, one agent at a time
        ({"command": "paper", "start": "paper"}, "exact", True),
        ({"dim": 3, "n_robots": 5, "command": "lissajous"}, "exact", True),
        ({"dim": 1, "n_robots": 4}, "exact", True),  # repeated directions
    ],
)
def test_decentralized_controller_reproduces_centralized(kwargs, solver, batched):
    env = cotransport_v1.parallel_env(observe_others=True, **kwargs)
    single = CoTransportEnv(**kwargs)
    central = QPController.from_env(single, solver=solver)
    policy = DecentralizedQPController.from_env(env, solver=solver)
    obs, _ = env.reset(seed=5)
    s_obs, _ = single.reset(seed=5)
    worst = 0.0
    for _ in range(300):
        if batched:
            actions = policy.act(obs)
        else:
            actions = {a: policy.predict(o)[0] for a, o in obs.items()}
        obs, _, term, trunc, _ = env.step(actions)
        s_obs, _, s_term, s_trunc, _ = single.step(central.predict(s_obs)[0])
        worst = max(worst, np.abs(env.state() - s_obs).max())
        assert not (s_term or s_trunc)
    assert worst <= 1e-12
    assert single.unwrapped.world_state()["steps"] == 300
    # The controller did its job: the object tracks the command.
    assert np.linalg.norm(s_obs[single.layout.tracking_error]) < 0.6


def test_decentralized_predict_api(rng):
    env = cotransport_v1.parallel_env(dim=3, n_robots=5)
    policy = DecentralizedQPController.from_env(cotransport_v1.env(dim=3, n_robots=5))
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, *_ = env.step({a: rng.uniform(-0.3, 0.3, 3) for a in env.agents})
    rows = np.stack([obs[a] for a in env.possible_agents])[[3, 0, 4, 4, 1, 2]]
    batch, state = policy.predict(rows)  # mixed agents; exact solver
    assert state is None and batch.shape == (6, 3) and batch.dtype == np.float32
    one = np.array([policy.predict(r)[0] for r in rows])  # piqp
    np.testing.assert_allclose(batch, one, atol=1e-6)
    assert np.all(np.abs(batch) <= 1.0)
    with pytest.raises(ValueError, match=r"shape \(18,\)"):
        policy.predict(np.zeros(17))
    with pytest.raises(ValueError, match="finite"):
        policy.predict(np.full(18, np.nan))
    foreign = rows[0].copy()
    foreign[policy.layout.contact_direction] = [1.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="matches no robot"):
        policy.predict(foreign)
    with pytest.raises(TypeError, match="not a cotransport_v1"):
        DecentralizedQPController.from_env(CoTransportEnv())
