"""The task declaration (cotransport_env/task.py) and everything derived from it agree."""

import gymnasium as gym
import numpy as np
import pytest

from cotransport_env import (
    TERMINATION_REASONS,
    AgentObsLayout,
    CoTransportEnv,
    ObsLayout,
    TransportConfig,
    TransportSim,
    cotransport_v1,
    task,
)
from cotransport_env.pettingzoo_env import CoTransportParallelEnv, agent_observations
from cotransport_env.vector_env import CoTransportVectorEnv

# Changed declarations run numpy on purpose here (the test that adds a field expects the
# warning that says so).
pytestmark = pytest.mark.filterwarnings("ignore::cotransport_env.BackendFallbackWarning")


#: The fields every config observes (the observation options off: task.active_fields).
OBSERVED = task.active_fields(task.OBSERVATION)


@pytest.mark.parametrize(("n", "d"), [(2, 1), (3, 2), (5, 3)])
def test_layouts_follow_the_declared_fields(n, d):
    lay = ObsLayout(n, d)
    assert lay.names == tuple(f.name for f in OBSERVED)
    stops = [getattr(lay, f.name).stop - getattr(lay, f.name).start for f in OBSERVED]
    assert stops == [f.size(n, d) for f in OBSERVED]
    assert lay.size == sum(stops)
    agent = AgentObsLayout(n, d, observe_others=True)
    own = [f.name for f in OBSERVED if f.per_robot]
    const = [f.name for f in task.AGENT_CONSTANTS]
    shared = [f.name for f in OBSERVED if not f.per_robot]
    others = [f.others_name for f in OBSERVED if f.per_robot]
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
    for f in OBSERVED:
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
    for f in task.OBSERVATION:  # an int option's blocks as <name>_<j>
        assert f"``{f.name}``" in gym_doc or f"``{f.name}_<j>``" in gym_doc
    for t in task.REWARD_TERMS:
        assert f"``{t.name}``" in gym_doc
    for f in task.INFO_FIELDS:
        assert f"``{f.name}``" in gym_doc


def _speed_field():
    return task.ObsField(
        "object_speed", False, "m/s", "|v_o| in every component", "object_speed",
        lambda s: np.repeat(np.linalg.norm(s.object_vel, axis=1, keepdims=True), s.config.dim, 1),
    )  # fmt: skip


def test_a_field_and_a_term_added_to_a_task_value_reach_every_env():
    """The README's recipe: a task value with one more ObsField and one more RewardTerm,
    given to the envs as a keyword (no module global changes)."""
    bonus = task.RewardTerm("reward_bonus", "0.5 per step", lambda c: np.full(c.steps.shape, 0.5))
    spec = task.BUILTIN.extend(observation=(_speed_field(),), reward_terms=(bonus,))
    assert task.current() == task.BUILTIN and task.is_builtin()  # nothing global changed
    env = gym.make("CoTransport-v1", task=spec).unwrapped
    assert env.config.task is spec and env.sim.declaration is spec
    assert env.sim.backend == "numpy"  # another task runs the reference
    assert env.layout.names[-1] == "object_speed" and env.observation_space.shape == (16,)
    obs, info = env.reset(seed=1)
    assert set(info) == set(task.info_keys(step=False, spec=spec))
    obs, reward, *_, info = env.step(env.action_space.sample())
    assert set(info) == set(task.info_keys(spec=spec))
    np.testing.assert_allclose(
        obs[env.layout.object_speed], np.linalg.norm(info["object_velocity"])
    )
    assert info["reward_bonus"] == 0.5
    assert reward == pytest.approx(info["reward_tracking"] + 0.5, abs=1e-12)
    assert env.observation_space.contains(obs)
    par = cotransport_v1.parallel_env(task=spec)
    observations, infos = par.reset(seed=1)
    lay = par.agent_layout
    assert lay.names[-1] == "object_speed"
    assert all(o.shape == (lay.size,) for o in observations.values())
    assert all(par.observation_space(a).contains(o) for a, o in observations.items())
    assert all(set(i) == set(task.numeric_info_keys(spec)) for i in infos.values())
    vec = gym.make_vec("CoTransport-v1", 2, vectorization_mode="vector_entry_point", task=spec)
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (2, 16)
    obs, *_, info = vec.step(np.zeros(vec.action_space.shape))
    np.testing.assert_array_equal(info["reward_bonus"], 0.5)
    np.testing.assert_allclose(
        obs[:, vec.unwrapped.layout.object_speed],
        np.repeat(np.linalg.norm(info["object_velocity"], axis=1, keepdims=True), 2, 1),
    )
    # The same task through a config; the built-in envs next to them are untouched.
    cfg = TransportConfig(task=spec, n_robots=4)
    assert CoTransportVectorEnv(num_envs=2, config=cfg).observation_space.shape == (2, 18)
    assert cfg.replace(dim=3).task is spec
    assert CoTransportEnv().observation_space.shape == (14,)


def test_a_termination_rule_added_to_a_task_is_reported_and_the_first_rule_wins():
    late = task.TerminationRule("too_late", "after 3 steps", lambda c: c.steps >= 3)
    later = task.TerminationRule("later", "after 3 steps too", lambda c: c.steps >= 3)
    spec = task.BUILTIN.extend(termination_rules=(late, later))
    env = CoTransportEnv(task=spec)
    assert env.sim.backend == "numpy"  # a changed task runs the reference
    with pytest.raises(ValueError, match="declaration"):
        CoTransportEnv(task=spec, backend="numba")
    env.reset(seed=0)
    for _ in range(3):
        *_, term, _, info = env.step(np.zeros(env.action_space.shape))
    assert term and info["termination_reason"] == "too_late"
    vec = CoTransportVectorEnv(num_envs=3, autoreset_mode="SameStep", task=spec)
    vec.reset(seed=0)
    for _ in range(3):
        *_, term, _, info = vec.step(np.zeros(vec.action_space.shape))
    # the vector env codes it: k for the k-th rule
    code = spec.reasons.index("too_late") + 1
    assert term.all() and list(info["final_info"]["termination_code"]) == [code] * 3


def test_fields_read_any_world_array_at_reset_and_autoreset():
    steps = task.ObsField(
        "elapsed", False, "steps", "steps taken", "object_speed",
        lambda s: np.repeat(s.steps[:, None].astype(float), s.config.dim, 1),
    )  # fmt: skip
    spec = task.BUILTIN.extend(observation=(steps,))
    env = CoTransportEnv(episode_seconds=0.15, task=spec)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs[env.layout.elapsed], 0.0)
    vec = CoTransportVectorEnv(num_envs=2, episode_seconds=0.15, task=spec)
    obs, _ = vec.reset(seed=0)
    for t in range(1, 5):
        obs, *_ = vec.step(np.zeros(vec.action_space.shape))
        np.testing.assert_array_equal(obs[:, vec.layout.elapsed], t if t <= 3 else 0.0)


def test_a_reordered_task_gets_its_own_layouts_and_other_envs_keep_theirs():
    moved = task.BUILTIN.replace(observation=(OBSERVED[-1], *OBSERVED[:-1]))
    par_before = cotransport_v1.parallel_env()
    env_before = CoTransportEnv()
    par = cotransport_v1.parallel_env(task=moved)
    assert par.layout.names[0] == "tracking_error"
    observations, _ = par.reset(seed=3)
    world = par._team.world_state()
    own = par.agent_layout.unpack(observations["robot_0"])["robot_rel_pos"]
    np.testing.assert_allclose(own, world["robot_pos"][0] - world["object_pos"])
    # The same per-agent observations as agent_observations() of the task's global ones.
    glob = par.state()[None]
    np.testing.assert_array_equal(
        agent_observations(glob, par.config)[0, 0], observations["robot_0"]
    )
    assert env_before.layout.names[0] == "robot_rel_pos"
    assert par_before.agent_layout.names[0] == "robot_rel_pos"
    obs, _ = env_before.reset(seed=1)
    obs, *_ = env_before.step(np.zeros(env_before.action_space.shape))
    world = env_before.world_state()
    np.testing.assert_allclose(
        env_before.layout.unpack(obs)["robot_rel_pos"], world["robot_pos"] - world["object_pos"]
    )


def test_the_old_module_global_path_still_works_with_a_pending_deprecation(monkeypatch):
    """Changing the module's tuples (what the README said before the task was a value) still
    reaches sims built afterwards from configs without a task, with a
    PendingDeprecationWarning; a config's own task wins over the globals."""
    bonus = task.RewardTerm("reward_bonus", "1", lambda c: np.ones(c.steps.shape))
    monkeypatch.setattr(task, "REWARD_TERMS", (*task.REWARD_TERMS, bonus))
    assert not task.is_builtin()
    with pytest.warns(PendingDeprecationWarning, match="task as a value"):
        env = CoTransportEnv()
    assert env.sim.backend == "numpy"
    env.reset(seed=0)
    assert env.step(np.zeros(6))[4]["reward_bonus"] == 1.0
    explicit = CoTransportEnv(task=task.builtin())  # the built-in task, whatever the globals say
    explicit.reset(seed=0)
    assert "reward_bonus" not in explicit.step(np.zeros(6))[4]


def test_a_task_value_is_checked():
    with pytest.raises(TypeError, match="RewardTerm"):
        task.BUILTIN.replace(reward_terms=("reward_tracking",))
    with pytest.raises(ValueError, match="unique"):
        task.BUILTIN.extend(reward_terms=(task.REWARD_TERMS[0],))
    with pytest.raises(ValueError, match="unique"):  # a reward term named like an info key
        task.BUILTIN.extend(reward_terms=(task.RewardTerm("time", "", lambda c: None),))
    with pytest.raises(TypeError, match="unknown TaskSpec entries"):
        task.BUILTIN.replace(observations=())
    with pytest.raises(TypeError, match="TaskSpec"):
        TransportConfig(task="nominal")
    with pytest.raises(ValueError, match="unknown knob"):
        task.BUILTIN.extend(scenarios={"windy": {"wind": 1.0}})
    with pytest.raises(ValueError, match="position_noise"):
        task.BUILTIN.extend(scenarios={"loud": {"position_noise": -1.0}})
    # The built-in task given explicitly is the default config.
    assert TransportConfig(task=task.BUILTIN) == TransportConfig()
    assert TransportConfig(task=task.BUILTIN).to_record() == TransportConfig().to_record()
    assert hash(TransportConfig(task=task.BUILTIN.extend(scenarios={"x": {}})))


def _still_start(sim, idx, u):
    sim.object_pos[idx] = 0.0
    sim.object_vel[idx] = 0.0
    sim.robot_pos[idx] = sim.directions * sim.config.contact_radius


def test_a_task_adds_scenarios_and_starts_that_its_configs_accept():
    still = task.StartRule("still", "every robot on its contact point", lambda c: 0, _still_start)
    spec = task.BUILTIN.extend(
        scenarios={"laggy": {"action_delay": (3, 3), "object_drag": 0.1}}, starts={"still": still}
    )
    cfg = TransportConfig(task=spec, scenario="laggy")
    assert cfg.action_delay == (3, 3) and cfg.object_drag == 0.1 and cfg.knobs.object_drag == 0.1
    assert cfg.replace(scenario="nominal").action_delay == (0, 0)
    with pytest.raises(ValueError, match="laggy"):  # not a scenario of the built-in task
        TransportConfig(scenario="laggy")
    # Scenarios resolve config values only: the kernel still implements this task.
    only_scenarios = task.BUILTIN.extend(scenarios={"laggy": {"action_delay": (3, 3)}})
    assert only_scenarios.is_builtin() and not only_scenarios.is_default()
    sim = TransportSim(TransportConfig(task=only_scenarios, scenario="laggy"), 2)
    assert sim.backend == TransportSim(TransportConfig(scenario="delayed"), 2).backend
    with pytest.raises(ValueError, match="start must be one of"):
        TransportConfig(start="still")
    env = CoTransportEnv(task=spec, start="still", scenario="laggy")
    assert env.sim.backend == "numpy"
    env.reset(seed=0)
    world = env.world_state()
    np.testing.assert_allclose(world["robot_pos"], env.config.direction_matrix * 0.8)
    assert world["episode_action_delay"] == 3


def test_a_config_with_another_task_is_not_recorded_or_pickled():
    import pickle

    spec = task.BUILTIN.extend(reward_terms=(task.RewardTerm("r", "0", lambda c: None),))
    cfg = TransportConfig(task=spec)
    with pytest.raises(ValueError, match=r"cannot be recorded.*code"):
        cfg.to_record()
    with pytest.raises(TypeError, match="cannot be pickled"):
        pickle.dumps(cfg)
    with pytest.raises(TypeError, match="cannot be pickled"):
        pickle.dumps(CoTransportEnv(task=spec))
    # A record never holds a task, and one that names a task is refused as unknown.
    record = TransportConfig().to_record()
    assert "task" not in record and "task" not in TransportConfig.field_names()
    with pytest.raises(ValueError, match=r"unknown fields \['task'\]"):
        TransportConfig.from_record({**record, "task": "custom"})
    assert TransportConfig.from_record(record) == TransportConfig()
    # The built-in task pickles (as a reference to itself).
    assert pickle.loads(pickle.dumps(task.BUILTIN)) is task.BUILTIN
    assert pickle.loads(pickle.dumps(TransportConfig(task=task.BUILTIN))) == TransportConfig()


def test_config_and_knobs_do_not_import_the_task():
    """The import cycle config <-> task is broken: the config (and the knobs it validates
    with) import neither the task nor anything that imports it."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "cotransport_env"
    for module in ("config.py", "knobs.py"):
        tree = ast.parse((root / module).read_text())
        imported = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                imported.add(node.module)
                imported.update(f"{node.module}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                imported.update(a.name for a in node.names)
        assert not {m for m in imported if m and "task" in m}, (module, imported)
        assert not {m for m in imported if m and m.split(".")[-1] in {"sim", "gym_env"}}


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
        elif name == "ring":
            cfg = env.config
            dist = np.linalg.norm(world["robot_pos"] - world["object_pos"], axis=1)
            assert (dist >= cfg.contact_radius).all()
            assert (dist <= cfg.contact_radius + cfg.start_position_noise).all()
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


def test_the_qp_controllers_read_the_observation_through_the_configs_task():
    from baselines.qp_controller import DecentralizedQPController, QPController

    spec = task.BUILTIN.replace(observation=(_speed_field(), *task.OBSERVATION))  # one in front
    env, plain = CoTransportEnv(task=spec), CoTransportEnv()
    obs, _ = env.reset(seed=5)
    ref, _ = plain.reset(seed=5)
    np.testing.assert_array_equal(obs[2:], ref)
    action, _ = QPController(env.config).predict(obs)
    np.testing.assert_array_equal(action, QPController(plain.config).predict(ref)[0])
    par = cotransport_v1.parallel_env(task=spec)
    observations, _ = par.reset(seed=5)
    ctrl = DecentralizedQPController(par.config)
    assert ctrl.layout == par.agent_layout
    ctrl.predict(observations["robot_0"])


def _ring_world(cfg, batch=4000, seed=0):
    sim = TransportSim(cfg, batch_size=batch, backend="numpy")
    sim.reset_many(range(batch), [np.random.default_rng(seed + k) for k in range(batch)])
    return sim


@pytest.mark.parametrize(("n", "d"), [(2, 1), (3, 2), (4, 3)])
def test_ring_start_lies_around_the_object_never_inside(n, d):
    """The ring start's support, checked against its definition on many draws: robot ``i`` at a
    distance in ``[D + D_o, D + D_o + noise]`` (never penetrating), within asin(0.75) of
    ``l_i``; the distances fill the range (uniform: mean at its middle); the object's speed
    below ``start_velocity_noise``."""
    cfg = TransportConfig(n_robots=n, dim=d, start="ring", start_position_noise=0.7)
    sim = _ring_world(cfg)
    rel = sim.robot_pos - sim.object_pos[:, None, :]
    dist = np.linalg.norm(rel, axis=-1)
    lo, hi = cfg.contact_radius, cfg.contact_radius + 0.7
    assert dist.min() >= lo - 1e-12 and dist.max() <= hi + 1e-12
    assert abs(dist.mean() - (lo + hi) / 2) < 0.02
    cos = np.einsum("bnd,nd->bn", rel / dist[..., None], cfg.direction_matrix)
    assert cos.min() >= np.sqrt(1 - task.RING_DIRECTION_SPREAD**2) - 1e-12
    if d > 1:  # the directions spread (in 1D each robot stays on its side)
        assert cos.min() < np.cos(np.radians(40))
    assert np.linalg.norm(sim.object_vel, axis=-1).max() <= cfg.start_velocity_noise
    np.testing.assert_array_equal(sim.object_pos, 0.0)


def test_ring_start_holds_the_papers_start():
    """With ``start_position_noise`` 0.7 the paper's Section V start (relative to the object)
    is inside the ring's support: some draws come within 0.15 m of every robot's place."""
    from cotransport_env.config import PAPER_OBJECT_START, PAPER_ROBOT_START

    cfg = TransportConfig(start="ring", start_position_noise=0.7)
    want = np.asarray(PAPER_ROBOT_START) - np.asarray(PAPER_OBJECT_START)
    sim = _ring_world(cfg, batch=20000)
    rel = sim.robot_pos - sim.object_pos[:, None, :]
    for i in range(3):
        assert np.linalg.norm(rel[:, i] - want[i], axis=-1).min() < 0.15
    narrow = _ring_world(cfg.replace(start_position_noise=0.1), batch=20000)
    rel = narrow.robot_pos - narrow.object_pos[:, None, :]
    assert np.linalg.norm(rel[:, 0] - want[0], axis=-1).min() > 0.4  # the default noise does not


def test_ring_start_same_on_both_backends():
    """The compiled backend resets a ring start with the numpy rule (no kernel for it) and
    steps it compiled: the same episodes as the numpy reference, across an autoreset."""
    from cotransport_env import compiled

    if not compiled.AVAILABLE:
        pytest.fail("numba is a dependency of the package; it must be importable here")
    cfg = TransportConfig(start="ring", start_position_noise=0.7, scenario="disturbed",
                          episode_seconds=1.0)  # fmt: skip
    envs = [CoTransportVectorEnv(3, config=cfg, backend=b) for b in ("numpy", "numba")]
    obs = [e.reset(seed=7)[0] for e in envs]
    np.testing.assert_allclose(obs[0], obs[1], rtol=1e-9, atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(30):  # episodes of 20 steps: one autoreset
        a = rng.uniform(-1, 1, size=envs[0].action_space.shape)
        out = [e.step(a) for e in envs]
        np.testing.assert_allclose(out[0][0], out[1][0], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(out[0][1], out[1][1], rtol=1e-7, atol=1e-9)
