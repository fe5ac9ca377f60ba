"""The task declaration (cotransport_env/task.py) and everything derived from it agree."""

import gymnasium as gym
import numpy as np
import pytest

from cotransport_env import (
    TERMINATION_REASONS,
    AgentObsLayout,
    BackendFallbackWarning,
    CoTransportEnv,
    ObsLayout,
    TransportConfig,
    compiled,
    cotransport_v1,
    task,
)
from cotransport_env.pettingzoo_env import CoTransportParallelEnv
from cotransport_env.vector_env import CoTransportVectorEnv

# Changed declarations run numpy on purpose here (the test that adds a field expects the
# warning that says so).
pytestmark = pytest.mark.filterwarnings("ignore::cotransport_env.BackendFallbackWarning")


@pytest.mark.parametrize(("n", "d"), [(2, 1), (3, 2), (5, 3)])
def test_layouts_follow_the_declared_fields(n, d):
    lay = ObsLayout(n, d)
    assert lay.names == tuple(f.name for f in task.OBSERVATION)
    stops = [getattr(lay, f.name).stop - getattr(lay, f.name).start for f in task.OBSERVATION]
    assert stops == [f.size(n, d) for f in task.OBSERVATION]
    assert lay.size == sum(stops)
    agent = AgentObsLayout(n, d, observe_others=True)
    own = [f.name for f in task.OBSERVATION if f.per_robot]
    const = [f.name for f in task.AGENT_CONSTANTS]
    shared = [f.name for f in task.OBSERVATION if not f.per_robot]
    others = [f.others_name for f in task.OBSERVATION if f.per_robot]
    assert agent.names == (*own, *const, *shared, *others)
    assert AgentObsLayout(n, d).names == (*own, *const, *shared)
    with pytest.raises(AttributeError, match="no field 'nope'"):
        lay.nope


@pytest.mark.parametrize("kwargs", [{}, {"dim": 3, "n_robots": 5, "command": "lissajous"}])
def test_each_block_of_the_observation_is_its_field_read_from_the_world(kwargs):
    env = CoTransportEnv(**kwargs)
    obs, _ = env.reset(seed=2)
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
    sim, lay = env.sim, env.layout
    world = env.world_state()
    parts = lay.unpack(obs)
    np.testing.assert_array_equal(parts["robot_rel_pos"], world["robot_pos"] - world["object_pos"])
    np.testing.assert_array_equal(parts["object_vel"], world["object_vel"])
    np.testing.assert_array_equal(parts["command_vel"], sim.command_vel[0])
    np.testing.assert_array_equal(parts["command_acc"], sim.command_acc[0])
    np.testing.assert_array_equal(parts["tracking_error"], world["object_vel"] - sim.command_vel[0])
    limits = task.observation_limits(env.config)
    high = env.observation_space.high
    for f in task.OBSERVATION:
        expected = np.ceil(limits[f.bound] * 1.01 + 1e-6)
        np.testing.assert_array_equal(high[getattr(lay, f.name)], expected)


def test_info_keys_are_the_declared_ones_in_every_env():
    step_keys, reset_keys = set(task.info_keys(step=True)), set(task.info_keys(step=False))
    assert step_keys == reset_keys | {t.name for t in task.REWARD_TERMS}
    env = gym.make("CoTransport-v1")
    _, info = env.reset(seed=0)
    assert set(info) == reset_keys
    _, reward, *_, info = env.step(env.action_space.sample())
    assert set(info) == step_keys
    assert reward == pytest.approx(sum(info[t.name] for t in task.REWARD_TERMS), abs=1e-12)
    # The batched and PettingZoo envs: numeric, the same keys at reset and step (TorchRL's
    # wrappers need both), the string reason replaced by its code.
    numeric = set(task.numeric_info_keys())
    assert numeric == step_keys - {"termination_reason"}
    vec = CoTransportVectorEnv(num_envs=3)
    _, info = vec.reset(seed=0)
    assert {k for k in info if not k.startswith("_")} == numeric
    assert all(info[k].dtype != object for k in numeric)
    assert not any(info["_" + t.name].any() for t in task.REWARD_TERMS)  # none carried yet
    _, _, _, _, info = vec.step(vec.action_space.sample())
    assert {k for k in info if not k.startswith("_")} == numeric
    par = cotransport_v1.parallel_env()
    _, infos = par.reset(seed=0)
    assert all(set(i) == numeric for i in infos.values())
    assert all(i[t.name] == 0.0 for i in infos.values() for t in task.REWARD_TERMS)
    _, _, _, _, infos = par.step({a: par.action_space(a).sample() for a in par.agents})
    assert all(set(i) == numeric for i in infos.values())


def test_termination_reasons_are_reported():
    env = CoTransportEnv(max_separation=1.0, command="constant")
    env.reset(seed=0)
    seen = set()
    for _ in range(200):
        *_, term, trunc, info = env.step(np.ones(env.action_space.shape))
        seen.add(info["termination_reason"])
        if term or trunc:
            assert info["termination_reason"] in TERMINATION_REASONS
            break
    assert "separation" in seen


def test_docstring_tables_are_generated_from_the_declaration():
    gym_doc, par_doc = CoTransportEnv.__doc__, CoTransportParallelEnv.__doc__
    assert "{{" not in gym_doc and "{{" not in par_doc
    assert task.observation_table("    ") in gym_doc
    assert task.termination_table("    ") in gym_doc
    assert task.reward_list("    ") in gym_doc
    assert task.agent_observation_table("    ") in par_doc
    for f in task.OBSERVATION:
        assert f"``{f.name}``" in gym_doc
    for t in task.REWARD_TERMS:
        assert f"``{t.name}``" in gym_doc
    for f in task.INFO_FIELDS:
        assert f"``{f.name}``" in gym_doc


def test_a_field_and_a_term_added_in_one_place_reach_every_env(monkeypatch):
    """The README's recipe: one entry in task.OBSERVATION and one in task.REWARD_TERMS."""
    speed = task.ObsField(
        "object_speed", False, "m/s", "|v_o| in every component", "object_speed",
        lambda s: np.repeat(np.linalg.norm(s.object_vel, axis=1, keepdims=True), s.config.dim, 1),
    )  # fmt: skip
    bonus = task.RewardTerm("reward_bonus", "0.5 per step", lambda c: np.full(c.steps.shape, 0.5))
    monkeypatch.setattr(task, "OBSERVATION", (*task.OBSERVATION, speed))
    monkeypatch.setattr(task, "REWARD_TERMS", (*task.REWARD_TERMS, bonus))
    # Without their kernel rules (tests/test_kernel_rules.py adds those) the numpy reference
    # runs, and says so (once per reason and process).
    monkeypatch.setattr(compiled, "_warned", set())
    with pytest.warns(BackendFallbackWarning, match="not the built-in one"):
        env = CoTransportEnv()
    assert env.layout.names[-1] == "object_speed" and env.observation_space.shape == (16,)
    obs, _ = env.reset(seed=1)
    obs, reward, *_, info = env.step(env.action_space.sample())
    np.testing.assert_allclose(
        obs[env.layout.object_speed], np.linalg.norm(info["object_velocity"])
    )
    assert info["reward_bonus"] == 0.5
    assert reward == pytest.approx(info["reward_tracking"] + 0.5, abs=1e-12)
    assert env.observation_space.contains(obs)
    par = cotransport_v1.parallel_env()
    observations, _ = par.reset(seed=1)
    lay = par.agent_layout
    assert lay.names[-1] == "object_speed"
    assert all(o.shape == (lay.size,) for o in observations.values())
    vec = CoTransportVectorEnv(num_envs=2)
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (2, 16)
    obs, *_, info = vec.step(np.zeros(vec.action_space.shape))
    np.testing.assert_array_equal(info["reward_bonus"], 0.5)
    np.testing.assert_allclose(
        obs[:, vec.layout.object_speed],
        np.repeat(np.linalg.norm(info["object_velocity"], axis=1, keepdims=True), 2, 1),
    )


def test_a_termination_rule_added_in_one_place_is_reported_and_the_first_rule_wins(monkeypatch):
    late = task.TerminationRule("too_late", "after 3 steps", lambda c: c.steps >= 3)
    later = task.TerminationRule("later", "after 3 steps too", lambda c: c.steps >= 3)
    monkeypatch.setattr(task, "TERMINATION_RULES", (*task.TERMINATION_RULES, late, later))
    env = CoTransportEnv()
    assert env.sim.backend == "numpy"  # a changed declaration runs the reference
    env.reset(seed=0)
    for _ in range(3):
        *_, term, _, info = env.step(np.zeros(env.action_space.shape))
    assert term and info["termination_reason"] == "too_late"
    vec = CoTransportVectorEnv(num_envs=3, autoreset_mode="SameStep")
    vec.reset(seed=0)
    for _ in range(3):
        *_, term, _, info = vec.step(np.zeros(vec.action_space.shape))
    # the vector env codes it: k for the k-th rule
    code = [r.name for r in task.TERMINATION_RULES].index("too_late") + 1
    assert term.all() and list(info["final_info"]["termination_code"]) == [code] * 3


def test_fields_read_any_world_array_at_reset_and_autoreset(monkeypatch):
    steps = task.ObsField(
        "elapsed", False, "steps", "steps taken", "object_speed",
        lambda s: np.repeat(s.steps[:, None].astype(float), s.config.dim, 1),
    )  # fmt: skip
    monkeypatch.setattr(task, "OBSERVATION", (*task.OBSERVATION, steps))
    env = CoTransportEnv(episode_seconds=0.15)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs[env.layout.elapsed], 0.0)
    vec = CoTransportVectorEnv(num_envs=2, episode_seconds=0.15)
    obs, _ = vec.reset(seed=0)
    for t in range(1, 5):
        obs, *_ = vec.step(np.zeros(vec.action_space.shape))
        np.testing.assert_array_equal(obs[:, vec.layout.elapsed], t if t <= 3 else 0.0)


def test_a_changed_declaration_gets_its_own_layouts_and_built_envs_keep_theirs(monkeypatch):
    par_before = cotransport_v1.parallel_env()
    env_before = CoTransportEnv()
    moved = (task.OBSERVATION[-1], *task.OBSERVATION[:-1])  # tracking_error first
    monkeypatch.setattr(task, "OBSERVATION", moved)
    par = cotransport_v1.parallel_env()
    observations, _ = par.reset(seed=3)
    world = par._team.world_state()
    own = par.agent_layout.unpack(observations["robot_0"])["robot_rel_pos"]
    np.testing.assert_allclose(own, world["robot_pos"][0] - world["object_pos"])
    # Built before the change: still the old layout, on both backends alike.
    assert env_before.layout.names[0] == "robot_rel_pos"
    assert par_before.agent_layout.names[0] == "robot_rel_pos"
    obs, _ = env_before.reset(seed=1)
    obs, *_ = env_before.step(np.zeros(env_before.action_space.shape))
    world = env_before.world_state()
    np.testing.assert_allclose(
        env_before.layout.unpack(obs)["robot_rel_pos"], world["robot_pos"] - world["object_pos"]
    )


def test_layout_names_must_be_unique_and_not_its_attributes():
    with pytest.raises(ValueError, match="'size'"):
        task.Layout(3, 2, (("a", 2, 1), ("size", 2, 1)))
    with pytest.raises(ValueError, match="'a'"):
        task.Layout(3, 2, (("a", 2, 1), ("a", 2, 1)))


def test_start_rules_and_config_starts_agree():
    from cotransport_env.config import START_MODES

    assert set(task.STARTS) == set(START_MODES)
    for name, rule in task.STARTS.items():
        assert rule.name == name
        env = CoTransportEnv(config=TransportConfig(start=name))
        env.reset(seed=4)
        world = env.world_state()
        if name == "paper":
            from cotransport_env.config import PAPER_ROBOT_START

            np.testing.assert_array_equal(world["robot_pos"], PAPER_ROBOT_START)
        else:
            cfg = env.config
            offset = world["robot_pos"] - cfg.direction_matrix * cfg.contact_radius
            assert (np.linalg.norm(offset, axis=1) <= cfg.start_position_noise).all()


def test_the_checked_in_reference_is_what_the_docstrings_say():
    from pathlib import Path

    from cotransport_env import reference

    path = Path(__file__).resolve().parents[1] / "docs" / "reference.md"
    assert path.read_text() == reference.render(), (
        "docs/reference.md is stale: run python -m cotransport_env.reference"
    )
