"""What an episode end means (CoTransport-v1): no rule ends an episode that tracks well, and
``info["termination_reason"]`` names the rule that fired, in every env."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import cotransport_env
from baselines.qp_controller import QPController
from cotransport_env import TERMINATION_REASONS, TransportConfig, TransportSim, cotransport_v1
from cotransport_env.vector_env import CoTransportVectorEnv

# Every test here on both backends (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("both_backends")


# The gains training/configs/tuned_gains.json holds for control_dt 0.05 (a fixed copy, so this
# test does not move when the gain search is re-run).
TUNED = {"velocity_gain": 13.6, "position_gain": 28.9392}


def rollout(config, policy, seeds, steps=None):
    """Play each seed's first episode in a Disabled-autoreset vector env; per-step records."""
    env = CoTransportVectorEnv(len(seeds), config=config, autoreset_mode=AutoresetMode.DISABLED)
    obs, _ = env.reset(seed=list(seeds))
    steps = steps or config.episode_steps
    rec = {"err": [], "pen": [], "term": [], "trunc": [], "reason": []}
    alive = np.ones(len(seeds), dtype=bool)
    for _ in range(steps):
        act = policy(obs)
        act[~alive] = 0.0
        if not alive.any():
            break
        # Ended sub-envs must not be stepped with autoreset disabled: reset them, ignore them.
        if (~alive).any():
            env.reset(options={"reset_mask": ~alive})
        obs, _, term, trunc, info = env.step(act)
        for key, val in (
            ("err", info["tracking_error"]),
            ("pen", info["penetration"]),
            ("term", term & alive),
            ("trunc", trunc & alive),
            ("reason", np.where(alive, REASON_NAMES[info["termination_code"]], "")),
        ):
            rec[key].append(np.array(val))
        alive &= ~(term | trunc)
    return {k: np.array(v) for k, v in rec.items()}


# The batched envs code the reason: k for TERMINATION_REASONS[k - 1], 0 for none.
REASON_NAMES = np.array(["", *TERMINATION_REASONS], dtype=object)


def qp_policy(config):
    ctrl = QPController(config, **TUNED)
    return lambda obs: ctrl.predict(obs)[0]


def coasting_rollout(**kwargs):
    """The issue's case: a constant command, the object already moving at v_c, the robots 2 mm
    outside contact in formation; the QP then needs no force and tracks to round-off while its
    robots approach the contact radius from outside (k_p dt = 0.05: no overshoot, so no
    contact at any step)."""
    env = gym.make("cotransport_env:CoTransport-v1", command="constant", **kwargs).unwrapped
    env.reset(seed=3)
    sim, cfg = env.sim, env.config
    sim.object_vel[0] = sim.command_vel[0]
    sim.robot_pos[0] = sim.object_pos[0] + cfg.direction_matrix * (cfg.contact_radius + 0.002)
    ctrl = QPController(cfg, velocity_gain=TUNED["velocity_gain"], position_gain=1.0)
    obs = sim.observation()[0]
    rec = {"err": [], "pen": [], "term": False, "reason": "", "steps": 0}
    for _ in range(cfg.episode_steps):
        obs, _, term, trunc, info = env.step(ctrl.predict(obs)[0])
        rec["err"].append(info["tracking_error"])
        rec["pen"].append(info["penetration"])
        rec["steps"] += 1
        if term or trunc:
            rec["term"], rec["reason"] = term, info["termination_reason"]
            break
    return env, {k: np.array(v) for k, v in rec.items()}


def test_an_object_coasting_at_a_constant_command_is_tracking_well_not_lost():
    env, rec = coasting_rollout()
    assert not rec["term"] and rec["steps"] == env.config.episode_steps
    assert rec["err"].max() < 1e-6  # tracking to round-off
    # ... with no robot in contact for longer than lost_contact_seconds: what v0 called "lost".
    no_contact = (rec["pen"] == 0).all(axis=1)
    assert no_contact[: env.config.lost_contact_steps + 1].all()


def test_v0_is_kept_and_ends_the_same_episode_as_lost():
    # CoTransport-v0 is v1 with tracking_tolerance=0: the same rollout ends after exactly
    # lost_contact_seconds without contact. This pins what changed between the versions.
    env, rec = coasting_rollout(**cotransport_env.V0_OVERRIDES)
    assert rec["term"] and rec["reason"] == "lost_contact"
    assert rec["steps"] == env.config.lost_contact_steps
    v0 = gym.make("cotransport_env:CoTransport-v0").unwrapped.config
    assert v0 == TransportConfig(**cotransport_env.V0_OVERRIDES)


def test_tuned_qp_on_random_constant_commands_is_never_ended():
    config = TransportConfig(command="constant")
    rec = rollout(config, qp_policy(config), seeds=range(16))
    assert not rec["term"].any(), set(rec["reason"][rec["term"]])
    assert rec["trunc"][-1].all()  # every episode ran to the time limit
    assert rec["err"][-40:].max() < 1e-6


def lost_step_reference(err, pen, tolerance, lost_steps):
    """The first step at which the lost-contact rule fires, counted in plain Python."""
    count = 0
    for t in range(len(err)):
        bad = (pen[t] == 0).all() and err[t] >= tolerance
        count = count + 1 if bad else 0
        if count >= lost_steps:
            return t
    return None


def test_lost_contact_fires_exactly_when_the_rule_says():
    config = TransportConfig()  # circle command
    lay = TransportSim(config).layout

    def back_off(obs):  # robots retreat to 1.5 m from the object and wait there
        rel = lay.unpack(obs)["robot_rel_pos"]
        dist = np.linalg.norm(rel, axis=-1, keepdims=True)
        return (0.1 * rel / dist * (dist < 1.5)).reshape(obs.shape[0], -1)

    rec = rollout(config, back_off, seeds=range(6))
    for k in range(6):
        t_ref = lost_step_reference(
            rec["err"][:, k], rec["pen"][:, k], config.tracking_tolerance, config.lost_contact_steps
        )
        assert t_ref is not None  # the rule is exercised in every episode
        ended = np.flatnonzero(rec["term"][:, k])
        assert ended.size and ended[0] == t_ref
        assert rec["reason"][t_ref, k] == "lost_contact"


def test_each_rule_is_named_and_the_reason_is_empty_otherwise():
    # separation: robot 0 drives straight out.
    env = gym.make("cotransport_env:CoTransport-v1").unwrapped
    obs, info = env.reset(seed=0)
    assert info["termination_reason"] == ""
    a = np.zeros(env.action_space.shape, np.float32)
    a[: env.config.dim] = env.config.direction_matrix[0]
    while True:
        obs, r, term, trunc, info = env.step(a)
        if term or trunc:
            break
        assert info["termination_reason"] == ""
    assert term and info["termination_reason"] == "separation"
    assert np.linalg.norm(env.layout.unpack(obs)["robot_rel_pos"][0]) > env.config.max_separation

    # object_speed: robot 0 chases the object's centre at full speed and kicks it ever faster.
    cfg = dict(command="constant", max_object_speed=1.2, max_separation=100.0)
    env = gym.make("cotransport_env:CoTransport-v1", **cfg).unwrapped
    obs, info = env.reset(seed=1)
    for _ in range(env.config.episode_steps):
        rel = env.layout.unpack(obs)["robot_rel_pos"][0]
        chase = np.zeros(env.action_space.shape, np.float32)
        chase[: env.config.dim] = -rel / np.linalg.norm(rel)
        obs, r, term, trunc, info = env.step(chase)
        if term:
            break
    assert term and info["termination_reason"] == "object_speed"
    assert np.linalg.norm(info["object_velocity"]) > 1.2
    assert r == pytest.approx(info["reward_tracking"] + info["reward_termination"])
    assert TERMINATION_REASONS == ("separation", "object_speed", "lost_contact")


def test_reason_is_coded_in_the_vector_env_and_per_agent_in_pettingzoo():
    n = 6
    for mode in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        venv = CoTransportVectorEnv(n, autoreset_mode=mode)
        obs, info = venv.reset(seed=0)
        assert "termination_reason" not in info  # numeric infos (TorchRL's wrappers)
        assert info["termination_code"].tolist() == [0] * n
        assert info["_termination_code"].all()
        rng = np.random.default_rng(0)
        singles = [gym.make("cotransport_env:CoTransport-v1").unwrapped for _ in range(n)]
        for k, e in enumerate(singles):
            e.reset(seed=k)
        seen = set()
        for _ in range(60):
            zeros = rng.uniform(-1, 1, venv.action_space.shape)  # random actions lose it
            obs, _, term, trunc, info = venv.step(zeros)
            step_info = info.get("final_info", info) if mode == AutoresetMode.SAME_STEP else info
            for k, e in enumerate(singles):
                if e._needs_reset:
                    continue
                _, _, t1, tr1, i1 = e.step(zeros[k])
                assert t1 == term[k]
                code = int(step_info["termination_code"][k]) if t1 else 0
                assert REASON_NAMES[code] == i1["termination_reason"]
                assert code == i1["termination_code"]
                if t1:
                    seen.add(i1["termination_reason"])
        assert seen and seen <= set(TERMINATION_REASONS)

    par = cotransport_v1.parallel_env()
    obs, infos = par.reset(seed=0)
    assert {i["termination_code"] for i in infos.values()} == {0}
    while par.agents:  # robot 0 drives away along its contact direction
        obs, rew, term, trunc, infos = par.step(
            {a: par.unwrapped.directions[i] * (i == 0) for i, a in enumerate(par.agents)}
        )
    assert all(term.values())
    code = TERMINATION_REASONS.index("separation") + 1
    assert {i["termination_code"] for i in infos.values()} == {code}


def test_sb3_adapters_report_the_reason_of_ended_copies():
    from cotransport_env.sb3 import CoTransportMultiAgentSB3VecEnv

    venv = CoTransportMultiAgentSB3VecEnv(num_copies=2)
    venv.seed(0)
    venv.reset()
    zeros = np.zeros((venv.num_envs, venv.action_space.shape[0]), np.float32)
    away = zeros.copy()
    away[0] = venv.config.direction_matrix[0]  # robot 0 of copy 0 drives away
    reasons = []
    for _ in range(100):
        _, _, dones, infos = venv.step(away)
        reasons += [(k, i["termination_reason"]) for k, i in enumerate(infos) if dones[k]]
    # every row of copy 0 (its 3 robots) reports it, copy 1 never ended
    assert {r for _, r in reasons} == {"separation"}
    assert {k for k, _ in reasons} == {0, 1, 2}
    # An action array with the right number of elements but the wrong shape is refused.
    with pytest.raises(ValueError, match="shape"):
        venv.step(zeros.reshape(-1))
    with pytest.raises(ValueError, match="shape"):
        venv.step(zeros.reshape(venv.action_space.shape[0], -1))


def test_aec_dead_agent_with_an_action_is_a_value_error_and_the_env_survives():
    aec = cotransport_v1.env(episode_seconds=0.1)
    aec.reset(seed=0)
    while True:
        agent = aec.agent_selection
        if aec.terminations[agent] or aec.truncations[agent]:
            break
        aec.step(np.zeros(aec.action_space(agent).shape, np.float32))
    with pytest.raises(ValueError, match="done"):
        aec.step(np.zeros(aec.action_space(agent).shape, np.float32))
    aec.step(None)  # the correct call still works afterwards
    aec.reset(seed=1)
    aec.step(np.zeros(aec.action_space(aec.agent_selection).shape, np.float32))


def test_the_v0_pettingzoo_module_is_v1_with_v0s_rule():
    from cotransport_env import cotransport_v0

    assert isinstance(cotransport_v0.raw_env, type)
    with pytest.warns(UserWarning, match="out of date"):
        par = cotransport_v0.parallel_env()
    assert isinstance(par, cotransport_v0.ParallelEnvV0)
    with pytest.warns(UserWarning, match="out of date"):
        aec = cotransport_v0.env()
    assert aec.metadata["name"] == "cotransport_v0"
    assert aec.unwrapped.config == TransportConfig(tracking_tolerance=0.0)
    assert par.metadata["name"] == "cotransport_v0"
    assert par.config == TransportConfig(tracking_tolerance=0.0)
    assert cotransport_v1.parallel_env().config.tracking_tolerance == 0.1


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_when_two_rules_fire_in_one_step_the_first_rule_is_the_reason(backend):
    """Separation and object speed in the same step (copy 0), each alone (copies 1 and 2),
    neither (copy 3): the reason is the first rule in TERMINATION_REASONS order, on both
    backends, with the same termination reward."""
    if backend == "numba":
        pytest.importorskip("numba")
    config = TransportConfig(command="constant", max_separation=3.0, max_object_speed=2.0)
    sim = TransportSim(config, batch_size=4, backend=backend)
    assert sim.backend == backend
    sim.reset_many(range(4), [np.random.default_rng(k) for k in range(4)])
    dirs = config.direction_matrix[None]
    far = sim.object_pos[:, None, :] + 5.0 * dirs  # 5 m apart > 3 m
    apart = sim.object_pos[:, None, :] + 1.0 * dirs  # out of contact, within 3 m
    robots, velocity = sim.robot_pos.copy(), sim.object_vel.copy()
    robots[0], robots[1], robots[2] = far[0], far[1], apart[2]
    velocity[0] = velocity[2] = [3.0, 0.0]  # 3 m/s > 2 m/s, nothing in contact to slow it
    sim.robot_pos, sim.object_vel = robots, velocity
    res = sim.act(np.zeros((4, config.n_robots * config.dim)))
    reasons = [REASON_NAMES[c] for c in res.termination_code]
    assert reasons == ["separation", "separation", "object_speed", ""], reasons
    assert res.terminated.tolist() == [True, True, True, False]
    left = config.episode_steps - 1
    expected = [-config.termination_penalty * left] * 3 + [0.0]  # the steps it will not track
    np.testing.assert_allclose(res.terms["reward_termination"], expected)
