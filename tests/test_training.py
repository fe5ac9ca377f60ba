"""Training and comparison: smoke tests per mode, the residual wrapper, the evaluation suite."""

import json

import gymnasium as gym
import numpy as np
import pytest

from baselines.qp_controller import QPController
from cotransport_env import CoTransportEnv, TransportConfig
from cotransport_env.sb3 import CoTransportSB3VecEnv
from training.evaluation import EVAL_SEED, evaluate_policy_on, evaluation_suite, summarize_episodes
from training.residual import ResidualActionWrapper, ResidualVecEnv


def _tiny(mode, tmp_path, **kw):
    from training.train_ppo import Args, main

    options = {
        "mode": mode,
        "seed": 1,
        "out": tmp_path / mode,
        "total_timesteps": 256,
        "n_envs": 4,
        "eval_freq": 128,
        "checkpoint_freq": 128,
        "progress_bar": False,
        "env_kwargs": json.dumps({"episode_seconds": 1.0}),
    }
    return main(Args(**{**options, **kw}))


@pytest.mark.parametrize("mode", ["single", "residual", "multi", "mappo", "recurrent"])
def test_training_smoke_per_mode(mode, tmp_path, monkeypatch, tiny_ppo_hp):
    # A tiny config so the smoke test runs in seconds.
    small = tiny_ppo_hp
    if mode == "recurrent":  # sb3-contrib's LSTM options apply to this mode only
        small.update(lstm_hidden_size=8, n_lstm_layers=1, shared_lstm=False)
    cfg = tmp_path / "hp.json"
    cfg.write_text(json.dumps(small))
    out = _tiny(mode, tmp_path, config=cfg)
    for name in (
        "args.json", "final_model.zip", "best_model.zip", "vecnormalize.pkl",
        "vecnormalize_best.pkl", "evaluations.npz", "eval_log.csv", "train_summary.json",
    ):  # fmt: skip
        assert (out / name).exists(), name
    assert list((out / "checkpoints").glob("rl_model_*_steps.zip"))
    from training.policies import load_run

    policy = load_run(out)
    env = CoTransportEnv(episode_seconds=1.0)
    obs, _ = env.reset(seed=0)
    act, state = policy.predict(obs)
    assert act.shape == env.action_space.shape
    if mode == "recurrent":  # (h, c) of one layer of 8 units, for a batch of one
        assert policy.recurrent and [s.shape for s in state] == [(1, 1, 8)] * 2
    else:
        assert state is None and not policy.recurrent
    assert env.action_space.contains(act)
    batch = np.stack([obs, obs])
    np.testing.assert_allclose(policy.predict(batch)[0][0], act, atol=1e-6)
    first = json.loads((out / "train_summary.json").read_text())
    rows = 3 if mode in ("multi", "mappo") else 1  # SB3 counts one step per robot
    assert first["sb3_timesteps"] == first["env_steps"] * rows and first["env_steps"] >= 256
    # The training-time evaluation played the policy load_run loads, on the seeds
    # EVAL_ENV_SEED + seed + k: the best evaluation's episodes are the best policy's.
    from training.train_ppo import EVAL_ENV_SEED

    with np.load(out / "evaluations.npz") as log:
        returns, errors, wall = log["results"], log["tracking_error"], log["wall_seconds"]
        assert returns.shape == errors.shape == (len(log["timesteps"]), 2)
        best = int(np.argmax(returns.mean(axis=1)))
    assert np.all(np.diff(wall) > 0) and wall[0] > 0
    seeds = [EVAL_ENV_SEED + 1 + k for k in range(2)]
    res = evaluate_policy_on(policy, policy.config, seeds)
    np.testing.assert_allclose(res.returns, returns[best], rtol=1e-9)
    np.testing.assert_allclose(np.nanmean(res.tracking_error, axis=1), errors[best], rtol=1e-9)
    header, *lines = (out / "eval_log.csv").read_text().splitlines()
    assert header.split(",") == ["timesteps", "mean_return", "std_return", "mean_length",
                                 "env_steps", "mean_tracking_error", "wall_seconds"]  # fmt: skip
    row = [float(x) for x in lines[best].split(",")]
    assert row[4] * rows == row[0] and row[5] == pytest.approx(errors[best].mean())
    # Resume from a checkpoint continues the step count in the run's own folder, up to the
    # new total budget.
    ckpt = sorted((out / "checkpoints").glob("rl_model_*_steps.zip"))[-1]
    out2 = _tiny(mode, tmp_path, config=cfg, resume=ckpt, total_timesteps=512)
    assert out2 == out
    summary = json.loads((out2 / "train_summary.json").read_text())
    assert summary["env_steps"] >= 512


def test_an_older_evaluation_log_is_read_on_resume(tmp_path):
    from training.runs import History

    # A multi-mode log from before: one entry per agent (3 equal ones per episode), no
    # tracking errors or wall times.
    results = np.repeat([[-1.0, -2.0], [-3.0, -4.0]], 3, axis=1)
    np.savez(tmp_path / "evaluations.npz", timesteps=[96, 192], results=results,
             ep_lengths=np.full((2, 6), 5))  # fmt: skip
    history = History(tmp_path, rows=3)
    history.load(n_episodes=2)
    assert history.results == [[-1.0, -2.0], [-3.0, -4.0]] and history.lengths == [[5, 5]] * 2
    assert np.isnan(history.errors).all() and history.last_wall() == 0.0
    history.append(288, [-5.0, -6.0], [5, 5], [0.1, 0.2], 3.0)
    history.write()  # a log of one shape again
    last = (tmp_path / "eval_log.csv").read_text().splitlines()[-1].split(",")
    assert [float(x) for x in last] == pytest.approx([288, -5.5, 0.5, 5, 96, 0.15, 3.0])


def test_zero_residual_reproduces_the_baseline_exactly():
    config = TransportConfig(command="paper", start="paper")
    ctrl = QPController(config, velocity_gain=4.0, position_gain=10.0)
    plain = CoTransportEnv(config=config)
    wrapped = ResidualActionWrapper(CoTransportEnv(config=config), ctrl, scale=0.3)
    o1, _ = plain.reset(seed=0)
    o2, _ = wrapped.reset(seed=0)
    zero = np.zeros(6, np.float32)
    for _ in range(100):
        o1, r1, *_ = plain.step(ctrl.predict(o1)[0])
        o2, r2, *_ = wrapped.step(zero)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2
    # (the batched SB3 wrapper is checked against the controller in the next test)
    with pytest.raises(ValueError, match="scale"):
        ResidualActionWrapper(CoTransportEnv(), ctrl, scale=0.0)


def test_residual_vec_env_with_zero_residual_matches_controller_in_loop():
    config = TransportConfig()
    ctrl = QPController(config, velocity_gain=4.0, position_gain=10.0)
    venv = ResidualVecEnv(CoTransportSB3VecEnv(num_envs=3, config=config), ctrl, scale=0.5)
    ref = CoTransportSB3VecEnv(num_envs=3, config=config)
    venv.seed(4)
    ref.seed(4)
    a, b = venv.reset(), ref.reset()
    for _ in range(50):
        a, ra, *_ = venv.step(np.zeros((3, 6), np.float32))
        b, rb, *_ = ref.step(ctrl.predict(b)[0])
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(ra, rb)


def test_evaluation_suite_is_deterministic_and_disjoint_from_training_seeds():
    suite = evaluation_suite(n_random=5, episode_seconds=3.0)
    assert suite.groups["paper"][0].start == "paper"
    seeds = suite.groups["random"][1]
    assert min(seeds) > EVAL_SEED and len(set(seeds)) == 5
    config = suite.groups["random"][0]
    ctrl = QPController(config)
    a = evaluate_policy_on(ctrl, config, seeds)
    b = evaluate_policy_on(ctrl, config, seeds)
    np.testing.assert_array_equal(a.tracking_error, b.tracking_error)
    m = summarize_episodes(a)
    assert m["episodes"] == 5 and m["episodes_lost"] == 0
    # Each batched episode equals the same episode played alone in a single env.
    env = gym.make("cotransport_env:CoTransport-v1", config=config)
    obs, _ = env.reset(seed=seeds[2])
    errs = []
    for _ in range(config.episode_steps):
        obs, _, term, trunc, info = env.step(ctrl.predict(obs)[0])
        errs.append(info["tracking_error"])
        if term or trunc:
            break
    np.testing.assert_allclose(a.tracking_error[2, : len(errs)], errs, atol=1e-8)


def test_compare_on_a_tiny_suite_produces_the_table(tmp_path):
    from training.compare import main

    rows = main(["--runs", "--episodes", "3", "--out", str(tmp_path), "--random", "--no-plots"])
    names = [r["policy"] for r in rows]
    assert names[0] == "QP, paper gains (set 1)"
    assert any(n.startswith("QP, tuned gains") for n in names)
    assert names[-2:] == ["zero", "random"]
    text = (tmp_path / "results.md").read_text()
    assert text.count("\n|") == len(rows) + 2
    assert (tmp_path / "results.csv").read_text().count("\n") == len(rows) + 1
    tuned = next(r for r in rows if r["policy"].startswith("QP, tuned"))
    paper = rows[0]
    assert tuned["mean_tracking_error"] < paper["mean_tracking_error"] / 10
