"""Ray RLlib (training.train_rllib): training on a local Ray, the exported policy against
RLlib's own actions, the comparison of RLlib runs, and what the multi-agent path needs."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import pytest

from cotransport_env import TransportConfig
from training import compare, train_rllib
from training.policies import load_run

# A few seconds an iteration on 2 cores: tiny rollouts and updates.
SMALL = {
    "iterations": 2, "num_envs_per_env_runner": 4, "rollout_fragment_length": 16,
    "train_batch_size_per_learner": 64, "minibatch_size": 32, "num_epochs": 1, "lr": 3e-4,
    "gamma": 0.98, "lambda": 0.95, "clip_param": 0.2, "vf_clip_param": 1e6,
    "vf_loss_coeff": 0.5, "entropy_coeff": 0.0, "grad_clip": None, "net_arch": [16, 16],
    "log_std_init": -1.0, "reward_scale": 0.05, "eval_every": 1, "n_eval_episodes": 2,
}  # fmt: skip
ENV = {"episode_seconds": 2.0}


def _config_file(tmp_path: Path, **changes) -> Path:
    path = tmp_path / "hp.json"
    path.write_text(json.dumps({**SMALL, **changes}))
    return path


def _args(tmp_path: Path, mode: str, out: str, **kw) -> train_rllib.Args:
    return train_rllib.Args(
        mode=mode,
        out=tmp_path / out,
        config=_config_file(tmp_path),
        env_kwargs=json.dumps(ENV),
        num_env_runners=kw.pop("num_env_runners", 1),
        **kw,
    )


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two iterations of each mode on a local Ray with one env-runner process."""
    tmp = tmp_path_factory.mktemp("rllib")
    out = {}
    for mode in train_rllib.MODES:
        args = _args(tmp, mode, f"rllib_{mode}", seed=3)
        train_rllib.main(args)
        out[mode] = args.out
    return out


@pytest.mark.parametrize("mode", train_rllib.MODES)
def test_two_iterations_write_a_run_folder(trained, mode):
    out = trained[mode]
    assert {p.name for p in out.iterdir()} == set(train_rllib.RUN_FILES) | {"rllib_checkpoint"}
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["iterations"] == 2 and not summary["interrupted"]
    # two iterations of at least a batch each (train_batch_size counts env-steps, multi too)
    assert summary["env_steps"] >= 2 * SMALL["train_batch_size_per_learner"]
    log = (out / "eval_log.csv").read_text().splitlines()
    assert len(log) == 1 + 2  # header, one evaluation per iteration
    record = json.loads((out / "args.json").read_text())
    assert record["trainer"] == "rllib" and record["mode"] == mode
    assert record["env_config"]["episode_seconds"] == 2.0
    policy = load_run(out, best=False)
    # log_std starts at log_std_init and moves little in two tiny updates
    assert np.all(np.abs(policy.actor.log_std + 1.0) < 0.05)


def test_exported_actor_is_what_rllib_acts_with(tmp_path):
    """Actions RLlib's env runner sent to the env (explore=False) are what the loaded run
    predicts for the same observations, in both modes."""
    import ray
    from ray.rllib.env.multi_agent_episode import MultiAgentEpisode

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        for mode in train_rllib.MODES:
            plan = train_rllib.prepare(_args(tmp_path, mode, mode, num_env_runners=0))
            train_rllib.register_envs()
            algo = train_rllib.algorithm_config(plan).build_algo()
            algo.train()
            obs_space, act_space = train_rllib._spaces(plan)
            module = train_rllib._module(algo, mode)
            plan.out.mkdir()
            train_rllib.export_module(module, obs_space, act_space, plan.out, "final", 1)
            train_rllib.export_module(module, obs_space, act_space, plan.out, "best", 1)
            plan.record["run_id"] = "x"
            train_rllib.runs.write_record(plan.out, plan.record)
            policy = load_run(plan.out)
            # force_reset: episodes begun by training (explore=True) would mix its extra
            # outputs with these (RLlib then fails to stack them)
            episodes = algo.env_runner.sample(num_timesteps=40, explore=False, force_reset=True)
            n = 0
            # The episodes hold the module's actions; the env got them clipped to the
            # action bounds (clip_actions=True), which is what predict returns.
            for ep in episodes:
                if isinstance(ep, MultiAgentEpisode):
                    # per agent observations: the multi-mode predict maps the team's to these
                    # (agent_observations, held to the PettingZoo env's in test_parallel_env)
                    for aid, sa in ep.agent_episodes.items():
                        obs, act = np.asarray(sa.get_observations()), np.asarray(sa.get_actions())
                        want = policy.actor.act(obs[: len(act)], deterministic=True)
                        sent = np.clip(act, -1.0, 1.0)
                        np.testing.assert_allclose(sent, want, atol=1e-5, err_msg=aid)
                        n += len(act)
                else:
                    obs, act = np.asarray(ep.get_observations()), np.asarray(ep.get_actions())
                    got, _ = policy.predict(obs[: len(act)], deterministic=True)
                    sent = np.clip(act, -1.0, 1.0)
                    np.testing.assert_allclose(got, sent, atol=1e-5)
                    n += len(act)
            assert n >= 40
            algo.stop()
    finally:
        ray.shutdown()


def test_compare_evaluates_rllib_runs(trained, tmp_path):
    out = tmp_path / "cmp"
    compare.main(
        [
            "--runs", str(trained["single"]), "--runs", str(trained["multi"]),
            "--episodes", "2", "--no-plots", "--out", str(out),
        ]
    )  # fmt: skip
    rows = (out / "results.csv").read_text()
    assert "RLlib PPO single" in rows and "RLlib PPO multi" in rows


def test_multi_agent_env_passes_rllibs_precheck_and_ends_episodes_whole():
    """ray issue 39453 (the PettingZoo wrapper failing RLlib's pre-check), and no episode
    whose agents end with a mix of terminated and truncated flags (RLlib's __all__ would
    then never be set)."""
    from ray.rllib.utils.pre_checks.env import check_multiagent_environments

    check_multiagent_environments(
        train_rllib.make_multi_agent_env({"config": TransportConfig().to_record()})
    )
    rng = np.random.default_rng(0)
    # standing robots run out the clock; large random actions lose contact (in 0.1 s: ended)
    cases = (
        (TransportConfig(episode_seconds=1.0), 0.0, "truncated"),
        (TransportConfig(episode_seconds=5.0, lost_contact_seconds=0.1), 1.0, "terminated"),
    )
    for cfg, scale, expected in cases:
        env = train_rllib.make_multi_agent_env({"config": cfg.to_record(), "reward_scale": 0.5})
        ends = []
        for episode in range(10):
            env.reset(seed=episode)
            for _ in range(200):
                act = {a: (scale * rng.uniform(-1, 1, 2)).astype(np.float32) for a in env.agents}
                _, rew, term, trunc, _ = env.step(act)
                agents_term = {v for k, v in term.items() if k != "__all__"}
                agents_trunc = {v for k, v in trunc.items() if k != "__all__"}
                assert len(agents_term) == 1 and len(agents_trunc) == 1  # one flag for all
                if term["__all__"] or trunc["__all__"]:
                    ends.append("terminated" if term["__all__"] else "truncated")
                    break
            else:
                pytest.fail(f"an episode of {cfg.episode_seconds} s did not end in 200 steps")
        assert expected in ends, (expected, ends)


def test_reward_scale_scales_the_training_rewards_only():
    """The creators' reward_scale multiplies every reward; observations and ends are the
    env's own."""
    cfg = TransportConfig(episode_seconds=1.0)
    plain = train_rllib.make_multi_agent_env({"config": cfg.to_record()})
    scaled = train_rllib.make_multi_agent_env({"config": cfg.to_record(), "reward_scale": 0.05})
    vec = train_rllib.make_vector_env({"config": cfg.to_record(), "num_envs": 3})
    vec_scaled = train_rllib.make_vector_env(
        {"config": cfg.to_record(), "num_envs": 3, "reward_scale": 0.05}
    )
    for a, b in ((plain, scaled), (vec, vec_scaled)):
        oa, _ = a.reset(seed=1)
        ob, _ = b.reset(seed=1)
        for _ in range(5):
            if isinstance(oa, dict):
                act = {k: np.full(2, 0.3, np.float32) for k in oa}
            else:
                act = np.full((3, 6), 0.3, np.float32)
            oa, ra, *_ = a.step(act)
            ob, rb, *_ = b.step(act)
            if isinstance(oa, dict):
                for k in oa:
                    np.testing.assert_array_equal(oa[k], ob[k])
                    assert rb[k] == pytest.approx(0.05 * ra[k], rel=1e-12)
            else:
                np.testing.assert_array_equal(oa, ob)
                np.testing.assert_allclose(rb, 0.05 * ra, rtol=1e-12)


def test_bad_address_is_a_clear_error(tmp_path, monkeypatch):
    with socket.socket() as s:  # a port nothing listens at
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for address, match in (
        ("nonsense", "host:port"),
        ("127.0.0.1:99999", "host:port"),
        (f"127.0.0.1:{port}", "no Ray cluster answers"),
    ):
        with pytest.raises(ValueError, match=match):
            train_rllib.prepare(_args(tmp_path, "single", "a", address=address))
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")
    with pytest.raises(ValueError, match="RAY_ADDRESS"):
        train_rllib.prepare(_args(tmp_path, "single", "a"))
    assert not (tmp_path / "a").exists()
    # the command line: exit status 2 and the reason
    with pytest.raises(SystemExit) as exc:
        train_rllib.cli(["--address", f"127.0.0.1:{port}", "--out", str(tmp_path / "b")])
    assert exc.value.code == 2 and not (tmp_path / "b").exists()


def test_bad_arguments_write_nothing(tmp_path):
    bad = [
        ({"mode": "mappo"}, "--mode"),
        ({"seed": -1}, "--seed"),
        ({"num_env_runners": -2}, "--num-env-runners"),
        ({"scenario": "nope"}, "scenario"),
        ({"env_kwargs": '{"n_robots": 0}'}, "n_robots"),
        ({"env_kwargs": '{"control_dt": 0.1}'}, "control_dt"),
        ({"num_cpus": 1}, "needs 2 CPUs"),
        ({"num_cpus": 2, "address": "auto"}, "--num-cpus"),
    ]
    for changes, match in bad:
        args = _args(tmp_path, "single", "x")
        for k, v in changes.items():
            setattr(args, k, v)
        with pytest.raises(ValueError, match=match):
            train_rllib.prepare(args)
    for changes, match in (({"lr": -1}, "lr"), ({"net_arch": []}, "net_arch"),
                           ({"minibatch_size": 10_000}, "minibatch_size"),
                           # nonsense that was accepted (lr 1e4 ended in NaN weights)
                           ({"lr": 1e4}, r"lr must be in \(0, 1\]"),
                           ({"clip_param": 1.5}, r"clip_param must be in \(0, 1\)"),
                           ({"log_std_init": 50.0}, "RLlib clips the log_std"),
                           ({"bogus": 1}, "unknown keys")):  # fmt: skip
        args = _args(tmp_path, "single", "x")
        args.config = _config_file(tmp_path, **changes)
        with pytest.raises(ValueError, match=match):
            train_rllib.prepare(args)
    assert not (tmp_path / "x").exists()
    with pytest.raises(SystemExit) as exc:  # a one-line usage error, before Ray starts
        train_rllib.cli(["--config", str(_config_file(tmp_path, lr=1e4)),
                         "--out", str(tmp_path / "x")])  # fmt: skip
    assert exc.value.code == 2 and not (tmp_path / "x").exists()


def test_run_folders_are_never_mixed(trained, tmp_path):
    # a non-empty folder is refused without --overwrite
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty"):
        train_rllib.prepare(_args(tmp_path, "single", "busy"))
    # --overwrite empties only a folder train_rllib wrote
    with pytest.raises(ValueError, match="not a training run folder"):
        train_rllib.prepare(_args(tmp_path, "single", "busy", overwrite=True))
    from training.runs import check_overwritable

    sb3_run = compare.MODELS_DIR / "nominal" / "single" / "seed0"
    with pytest.raises(ValueError, match="trainer 'sb3'"):
        check_overwritable(sb3_run, [], trainer="rllib", own_dirs=("rllib_checkpoint",))
    # nor do train_ppo's and train_benchmarl's --overwrite empty another trainer's run

    rllib_data_only = tmp_path / "rllib_copy"
    rllib_data_only.mkdir()
    for name in ("args.json", "policy_best.npz", "normalization_best.npz"):
        (rllib_data_only / name).write_bytes((trained["single"] / name).read_bytes())
    with pytest.raises(ValueError, match="trainer 'rllib'"):
        check_overwritable(rllib_data_only, [])
    with pytest.raises(ValueError, match="trainer 'sb3'"):
        check_overwritable(sb3_run, [], trainer="benchmarl")
    check_overwritable(sb3_run, [])  # train_ppo's own run: allowed (nothing is emptied here)
    plan = train_rllib.prepare(
        train_rllib.Args(mode="single", out=trained["single"], overwrite=True)
    )
    assert plan.empty_out
    extra = trained["single"] / "mine.txt"
    extra.write_text("x")
    try:
        with pytest.raises(ValueError, match=r"mine\.txt"):
            train_rllib.prepare(
                train_rllib.Args(mode="single", out=trained["single"], overwrite=True)
            )
    finally:
        extra.unlink()


def test_export_refuses_what_it_cannot_run():
    """The exporter reads RLlib's default PPO module; a state-dependent log_std head is
    refused by name (not exported wrong)."""
    import gymnasium as gym
    from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import (
        DefaultPPOTorchRLModule,
    )
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    obs = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def build(**model):
        return RLModuleSpec(module_class=DefaultPPOTorchRLModule, observation_space=obs,
                            action_space=act, model_config=DefaultModelConfig(**model)).build()  # fmt: skip

    arrays = train_rllib.module_arrays(
        build(fcnet_hiddens=[8, 8], fcnet_activation="tanh", free_log_std=True), obs, act, 0
    )
    assert arrays["hidden_1_weight"].shape == (8, 8) and arrays["action_weight"].shape == (2, 8)
    with pytest.raises(ValueError, match="free log_std"):
        train_rllib.module_arrays(build(fcnet_hiddens=[8], free_log_std=False), obs, act, 0)
    with pytest.raises(ValueError, match="tanh"):
        train_rllib.module_arrays(
            build(fcnet_hiddens=[8], fcnet_activation="relu", free_log_std=True), obs, act, 0
        )


@pytest.mark.parametrize(("signame", "runners"), [("SIGTERM", 0), ("SIGINT", 1)])
def test_a_signal_ends_training_after_the_iteration_and_saves_the_run(tmp_path, signame, runners):
    """ray.init installs a SIGTERM handler that ends the driver at once; train_rllib takes it
    over: the run is saved, marked interrupted, exit status 128 + the signal. SIGINT goes to
    the whole process group, as Ctrl-C in a terminal sends it (env runners included)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    signum = getattr(signal, signame)
    hp = _config_file(tmp_path, iterations=100_000)
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(
        [sys.executable, "-m", "training.train_rllib", "--config", str(hp), "--out", str(out),
         "--env-kwargs", json.dumps(ENV), "--num-env-runners", str(runners)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while not (out / "eval_log.csv").is_file():  # training has begun
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"training did not start: {proc.communicate()[1][-2000:]}")
            time.sleep(0.2)
        if signum == signal.SIGINT:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 128 + signum, err[-2000:]
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["interrupted"] and summary["signal"] == signame
    assert 1 <= summary["iterations"] < 100_000
    load_run(out, best=False)  # the final policy was exported


def test_env_runners_do_not_replay_each_others_streams():
    """RLlib seeds runner w with seed + w and its copy k with + k: runner 2's copies would
    replay runner 1's. The creators give every (runner, copy) its own stream, reproducibly."""
    from ray.rllib.env.env_context import EnvContext

    record = TransportConfig().to_record()

    def vector(worker, seed):
        env = train_rllib.make_vector_env(EnvContext({"config": record, "num_envs": 4}, worker))
        return env.reset(seed=seed)[0]

    starts = np.concatenate([vector(1, 7 + 1), vector(2, 7 + 2)])  # as RLlib seeds them
    assert len({row.tobytes() for row in starts}) == 8
    np.testing.assert_array_equal(vector(1, 8), vector(1, 8))

    def agents(worker, seed):
        env = train_rllib.make_multi_agent_env(EnvContext({"config": record}, worker))
        return env.reset(seed=seed)[0]["robot_0"]

    # copy 1 of runner 1 and copy 0 of runner 2 both get seed 7 + 2 from RLlib
    assert not np.array_equal(agents(1, 7 + 2), agents(2, 7 + 2))
    np.testing.assert_array_equal(agents(2, 9), agents(2, 9))


def test_a_diverged_training_stops_cleanly_and_compare_marks_it(tmp_path, monkeypatch, capsys):
    """Weights gone NaN (what lr 1e4 gives) ended in the exporter's misleading 'does not
    compute what the RLlib module computes', exit 1 after a traceback, and a half-written
    folder that compare took for a run. Now: TrainingDiverged, exit status 1, the summary says
    diverged, the best evaluated policy stays, no final policy, no checkpoint, and compare
    marks the row. The divergence is made by turning the weights NaN after iteration 2."""
    import torch
    from ray.rllib.algorithms.ppo import PPO

    train = PPO.train
    done = []

    def poison(learner):
        with torch.no_grad():
            for module in learner.module.values():
                for p in module.parameters():
                    p.fill_(float("nan"))

    def diverging_train(algo):
        result = train(algo)
        done.append(1)
        if len(done) == 2:
            algo.learner_group.foreach_learner(poison)
            algo.env_runner_group.sync_weights(
                from_worker_or_learner_group=algo.learner_group, inference_only=True
            )
        return result

    monkeypatch.setattr(PPO, "train", diverging_train)
    out = tmp_path / "run"
    argv = ["--config", str(_config_file(tmp_path, iterations=5)), "--out", str(out),
            "--env-kwargs", json.dumps(ENV), "--num-env-runners", "0"]  # fmt: skip
    with pytest.raises(SystemExit) as exc:
        train_rllib.cli(argv)
    assert exc.value.code == 1 and "diverged" in capsys.readouterr().err
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["diverged"] and not summary["interrupted"] and summary["iterations"] == 1
    names = {p.name for p in out.iterdir()}
    assert "policy_best.npz" in names and "args.json" in names
    assert not names & {"policy_final.npz", "normalization_final.npz", "rllib_checkpoint"}
    config = TransportConfig(**ENV)
    policies = compare.build_policies(config, [out], 0.05, False, gains=None)
    (label,) = [name for name in policies if name.startswith("RLlib")]
    assert label.endswith(", diverged"), label
