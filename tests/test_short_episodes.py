"""``short_episode_copies`` / ``short_episode_seconds``: the last copies of a run's training env
play shorter episodes (``training.trainers.sb3.short_episodes``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cotransport_env import TransportConfig
from cotransport_env.sb3 import CoTransportSB3VecEnv
from training.trainers.sb3.short_episodes import ConcatVecEnv, short_episode_venv


def _config():
    return TransportConfig.from_kwargs(episode_seconds=1.0)  # 20 control steps


def test_the_short_copies_end_at_their_length_and_the_others_play_the_plain_env():
    """4 copies, the last 2 in 0.5 s episodes, against one plain VecEnv of 4 copies seeded the
    same: the long rows are the plain env's step for step; the short rows are too until their
    first end (the same seeds: row r gets seed + r), which comes at step 10 as a time limit
    (bootstrapped by SB3), twice in 20 steps, while the long rows end once, at step 20."""
    config = _config()
    mixed = short_episode_venv(config, 4, 2, 0.5)
    plain = CoTransportSB3VecEnv(num_envs=4, config=config)
    assert mixed.seed(7) == [7, 8, 9, 10]
    plain.seed(7)
    obs_m, obs_p = mixed.reset(), plain.reset()
    np.testing.assert_array_equal(obs_m, obs_p)
    rng = np.random.default_rng(0)
    ends = np.zeros(4, dtype=int)
    for t in range(1, 21):
        actions = rng.uniform(-1, 1, size=(4, 6)).astype(np.float32)
        obs_m, rew_m, done_m, info_m = mixed.step(actions)
        obs_p, rew_p, done_p, _ = plain.step(actions)
        rows = slice(0, 4) if t < 10 else slice(0, 2)
        np.testing.assert_array_equal(obs_m[rows], obs_p[rows])
        np.testing.assert_array_equal(rew_m[rows], rew_p[rows])
        for r in np.flatnonzero(done_m):
            assert info_m[r]["TimeLimit.truncated"] is True
            assert info_m[r]["terminal_observation"].shape == obs_m[r].shape
        ends += done_m
        if t == 10:
            assert done_m.tolist() == [False, False, True, True]
    assert ends.tolist() == [1, 1, 2, 2]


def test_concatenation_checks_its_parts_and_routes_attribute_calls():
    a = CoTransportSB3VecEnv(num_envs=2, config=_config())
    b = CoTransportSB3VecEnv(num_envs=3, config=_config().replace(episode_seconds=0.5))
    venv = ConcatVecEnv([a, b])
    assert venv.num_envs == 5
    # one value per requested row, from the part that holds it
    assert venv.get_attr("config", [1, 2]) == [a.config, b.config]
    # in the order asked, negative rows counted from the end (as a list's)
    assert venv.get_attr("config", [3, 0, -1]) == [b.config, a.config, b.config]
    assert [c.episode_seconds for c in venv.get_attr("config")] == [1.0, 1.0, 0.5, 0.5, 0.5]
    assert venv.env_is_wrapped(object) == [False] * 5
    with pytest.raises(IndexError, match="row 5 is outside the 5 rows"):
        venv.get_attr("config", [5])
    with pytest.raises(ValueError, match="at least one VecEnv"):
        ConcatVecEnv([])
    with pytest.raises(ValueError, match=r"copies must be one positive integer per part dividing its rows \[2, 3\], got \[2, 2\]"):  # fmt: skip
        ConcatVecEnv([a, b], copies=[2, 2])
    other = CoTransportSB3VecEnv(num_envs=1, config=_config().replace(n_robots=4))
    with pytest.raises(ValueError, match=r"part 1's observation and action spaces \(shapes \(\(16,\), \(8,\)\)\) differ from part 0's \(shapes \(\(14,\), \(6,\)\)\): the parts must have equal spaces, bounds included"):  # fmt: skip
        ConcatVecEnv([a, other])


def test_a_failure_config_is_refused_and_unequal_bounds_are_named():
    """Where robots fail the observation bounds grow with the episode's length: two parts of
    different lengths have spaces of equal shapes and different bounds, which the concatenation
    refuses (train_ppo refuses the config before, test below)."""
    failing = TransportConfig.from_kwargs(scenario="failure", episode_seconds=2.0)
    a = CoTransportSB3VecEnv(num_envs=1, config=failing)
    b = CoTransportSB3VecEnv(num_envs=1, config=failing.replace(episode_seconds=1.0))
    assert a.observation_space.shape == b.observation_space.shape
    with pytest.raises(ValueError, match="equal shapes with other bounds"):
        ConcatVecEnv([a, b])


def test_train_ppo_refuses_it_where_robots_fail(tmp_path, train_tiny, tiny_ppo_hp):
    hp = {**tiny_ppo_hp, "short_episode_copies": 2, "short_episode_seconds": 0.5}
    with pytest.raises(ValueError, match=r"short_episode_seconds is not available where robots fail .*scenario 'failure'"):  # fmt: skip
        train_tiny(hp, scenario="failure")
    assert not (tmp_path / "run").exists()


def test_the_per_agent_copies_are_seeded_as_one_adapter_of_all_copies_would():
    """Copy k of the mixed per-agent env gets seed s + k (its rows are its 3 robots), so the
    short copy starts where copy 1 of one plain adapter of 2 copies starts."""
    from cotransport_env.sb3 import CoTransportMultiAgentSB3VecEnv
    from training.train_ppo import Args, make_venv

    hp = {"n_envs": 2, "short_episode_copies": 1, "short_episode_seconds": 0.5}
    mixed = make_venv(Args(mode="mappo"), hp, _config(), 2, None)
    plain = CoTransportMultiAgentSB3VecEnv(num_copies=2, config=_config(), global_state=True)
    mixed.seed(5)
    plain.seed(5)
    obs = mixed.reset()
    np.testing.assert_array_equal(obs, plain.reset())
    other = CoTransportMultiAgentSB3VecEnv(num_copies=2, config=_config(), global_state=True)
    other.seed(7)  # copy 1 here at s + 3, what offsetting by the 3 rows before it would give
    assert not np.array_equal(obs[3:], other.reset()[3:])


@pytest.mark.parametrize(
    ("mode", "label"), [("single", "PPO single"), ("residual", "PPO residual")]
)
def test_a_run_records_it_trains_and_loads(train_tiny, tiny_ppo_hp, mode, label):
    from training.policies import load_run

    hp = {**tiny_ppo_hp, "short_episode_copies": 2, "short_episode_seconds": 0.5}
    out = train_tiny(hp, mode=mode)
    record = json.loads((out / "args.json").read_text())
    assert record["hyperparameters"]["short_episode_copies"] == 2
    assert record["hyperparameters"]["short_episode_seconds"] == 0.5
    assert record["label"] == f"{label}, 2 of 4 copies in 0.5 s episodes"
    # the record's env config is the evaluation's: the config's own episodes
    assert record["env_config"]["episode_seconds"] == 1.0
    assert load_run(out).config.episode_seconds == 1.0
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["env_steps"] >= tiny_ppo_hp["total_timesteps"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"short_episode_copies": 2}, r"short_episode_copies .* needs short_episode_seconds too"),
        ({"short_episode_seconds": 0.5}, r"short_episode_seconds .* needs short_episode_copies too"),
        ({"short_episode_copies": 4, "short_episode_seconds": 0.5},
         r"short_episode_copies .* = 4 must be below n_envs \(4\)"),
        ({"short_episode_copies": 0, "short_episode_seconds": 0.5},
         r"short_episode_copies .* must be >= 1, got 0"),
        ({"short_episode_copies": 1.5, "short_episode_seconds": 0.5},
         r"short_episode_copies .* must be an integer, got 1.5"),
        ({"short_episode_copies": 2, "short_episode_seconds": 0},
         r"short_episode_seconds .* must be a finite number > 0, got 0"),
        ({"short_episode_copies": 2, "short_episode_seconds": float("nan")},
         r"short_episode_seconds .* must be a finite number > 0, got nan"),
        ({"short_episode_copies": 2, "short_episode_seconds": "1"},
         r"short_episode_seconds .* must be a number, got '1'"),
        ({"short_episode_copies": 2, "short_episode_seconds": 1.0},
         r"short_episode_seconds = 1.0 must be below the env config's episode_seconds \(1.0\)"),
        ({"short_episode_copies": 2, "short_episode_seconds": 0.01},
         r"short_episode_seconds = 0.01: episode_seconds=0.01 is shorter than one control_dt"),
    ],
)  # fmt: skip
def test_bad_values_are_refused_naming_the_key(tmp_path, train_tiny, tiny_ppo_hp, extra, message):
    with pytest.raises(ValueError, match=message):
        train_tiny({**tiny_ppo_hp, **extra})
    assert not (tmp_path / "run").exists()


def test_the_recurrent_mode_refuses_it(tmp_path, train_tiny, tiny_ppo_hp):
    hp = {**tiny_ppo_hp, "short_episode_copies": 2, "short_episode_seconds": 0.5,
          "lstm_hidden_size": 8}  # fmt: skip
    with pytest.raises(ValueError, match=r"short_episode_copies applies to mode\(s\) \['single', 'residual', 'multi', 'mappo'\] only, not 'recurrent'"):  # fmt: skip
        train_tiny(hp, mode="recurrent")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("mode", ["multi", "mappo"])
def test_the_per_agent_modes_train_with_it(train_tiny, tiny_ppo_hp, mode):
    """The multi-agent adapter's rows are the copies' robots: the last copy's 3 rows end at
    the short length, the others' at the config's."""
    from training.policies import load_run
    from training.train_ppo import Args, make_venv

    hp = {**tiny_ppo_hp, "short_episode_copies": 1, "short_episode_seconds": 0.5}
    venv = make_venv(Args(mode=mode), hp, _config(), 2, None)
    assert venv.sizes == [3, 3]
    venv.seed(0)
    venv.reset()
    for _ in range(10):
        _, _, done, _ = venv.step(np.zeros((6, 2), dtype=np.float32))
    assert done.tolist() == [False] * 3 + [True] * 3  # at step 10, the 0.5 s episodes
    out = train_tiny(hp, mode=mode)
    assert json.loads((out / "args.json").read_text())["label"].endswith(
        ", 1 of 4 copies in 0.5 s episodes"
    )
    assert load_run(out).config.episode_seconds == 1.0


def test_the_trainer_builds_the_mixed_env_from_the_hyperparameters(tiny_ppo_hp):
    from training.train_ppo import Args, make_venv

    hp = {**tiny_ppo_hp, "short_episode_copies": 1, "short_episode_seconds": 0.5}
    venv = make_venv(Args(mode="single"), hp, _config(), 4, None)
    assert isinstance(venv, ConcatVecEnv) and venv.sizes == [3, 1]
    assert [c.episode_seconds for c in venv.get_attr("config")] == [1.0, 1.0, 1.0, 0.5]
    plain = make_venv(Args(mode="single"), tiny_ppo_hp, _config(), 4, None)
    assert isinstance(plain, CoTransportSB3VecEnv)
