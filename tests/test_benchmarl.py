"""The BenchMARL task (cotransport_env.benchmarl), training.train_benchmarl and its export."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("benchmarl")

from benchmarl.experiment import Callback  # noqa: E402
from benchmarl.utils import _read_yaml_config  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type  # noqa: E402
from torchrl.modules import TanhNormal  # noqa: E402

from cotransport_env import TransportConfig  # noqa: E402
from cotransport_env.benchmarl import CONFIG_PATH, CoTransportTask, CoTransportTaskEnum  # noqa: E402
from cotransport_env.torchrl import CoTransportTorchRLEnv  # noqa: E402
from training import compare, runs, train_benchmarl  # noqa: E402
from training.policies import load_run  # noqa: E402

# A few seconds an iteration on 2 cores: short episodes, tiny batches.
TINY = {
    "num_envs": 8,
    "frames_per_batch": 256,
    "minibatch_size": 128,
    "epochs": 2,
    "optimizer_steps": 4,
    "train_batch_size": 64,
    "memory_size": 4096,
    "eval_every": 256,
    "eval_episodes": 2,
    "hidden": "32,32",
    "env_kwargs": '{"episode_seconds": 1.0}',
}


def test_task_builds_the_native_batched_env_and_its_specs():
    task = CoTransportTaskEnum.TRANSPORT.get_task()
    assert task.transport_config == TransportConfig()  # the YAML holds the defaults
    make = task.get_env_fun(num_envs=4, continuous_actions=True, seed=0, device="cpu")
    env = make()
    assert isinstance(env, CoTransportTorchRLEnv) and env.batch_size == torch.Size([4])
    check_env_specs(env, seed=0)
    assert task.group_map(env) == {"robots": ["robot_0", "robot_1", "robot_2"]}
    assert task.max_steps(env) == TransportConfig().episode_steps
    assert task.observation_spec(env)["robots", "observation"].shape == (3, 12)
    assert task.action_spec(env)["robots", "action"].shape == (3, 2)
    assert task.state_spec(env)["state"].shape == (14,)
    assert task.info_spec(env) is None and task.action_mask_spec(env) is None
    assert env.done_keys == ["done", "terminated", "truncated"]  # at the root, as VMAS's
    assert task.supports_continuous_actions() and not task.supports_discrete_actions()
    with pytest.raises(ValueError, match="continuous actions only"):
        task.get_env_fun(4, False, 0, "cpu")
    # The seed: sub-env k starts as the vector env's reset(seed=seed) does.
    from cotransport_env.vector_env import CoTransportVectorEnv

    first = make().reset()["state"]
    want, _ = CoTransportVectorEnv(num_envs=4).reset(seed=0)
    np.testing.assert_array_equal(first.numpy(), want.astype(np.float32))  # float32 specs
    assert torch.equal(first, make().reset()["state"])


def test_the_shipped_yaml_holds_every_config_keyword():
    keys = set(_read_yaml_config(str(CONFIG_PATH)))
    assert keys == set(TransportConfig.field_names()) | {
        "observe_others",
        "backend",
        "reward_scale",
    }


def test_task_config_is_checked_when_the_task_is_made():
    task = CoTransportTaskEnum.TRANSPORT.get_task(
        {"n_robots": 4, "dim": 3, "scenario": "hard", "observe_others": True}
    )
    env = task.get_env_fun(2, True, None, "cpu")()
    assert env.n_robots == 4 and env.observe_others and env.config.scenario == "hard"
    with pytest.raises(TypeError, match="no_such_key"):
        CoTransportTaskEnum.TRANSPORT.get_task({"no_such_key": 1})
    with pytest.raises(ValueError, match="scenario"):
        CoTransportTaskEnum.TRANSPORT.get_task({"scenario": "nope"})
    with pytest.raises(ValueError, match="backend"):
        CoTransportTaskEnum.TRANSPORT.get_task({"backend": "cuda"})
    task = CoTransportTask.from_config(TransportConfig(n_robots=5))
    assert task.transport_config.n_robots == 5


# ---------------------------------------------------------------- training and export
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One iteration of BenchMARL MAPPO through train_benchmarl (the run and the torch
    experiment)."""
    out = tmp_path_factory.mktemp("bm") / "mappo"
    args = train_benchmarl.Args(algorithm="mappo", iterations=1, out=out, seed=3, **TINY)
    outcome = train_benchmarl.train(train_benchmarl.prepare(args))
    return outcome


def test_one_iteration_of_mappo_writes_a_run_of_data_files(trained):
    out = trained.out
    names = {p.name for p in out.iterdir()}
    assert names == {
        "args.json", "train_summary.json", "evaluations.npz", "eval_log.csv", "policy_best.npz",
        "policy_final.npz", "normalization_best.npz", "normalization_final.npz",
    }  # fmt: skip
    record = runs.read_record(out)
    assert (record["trainer"], record["algorithm"], record["mode"]) == (
        "benchmarl",
        "mappo",
        "mappo",
    )
    assert trained.summary["env_steps"] == 256 and trained.summary["iterations"] == 1
    for path in out.glob("*.npz"):
        with np.load(path, allow_pickle=False) as data:
            assert all(data[k].dtype != object for k in data.files)


def _torch_actor(trained):
    return trained.experiment.group_policies["robots"]


def test_the_numpy_actor_computes_the_torch_actor(trained):
    policy = _torch_actor(trained)
    arrays = train_benchmarl.export_actor(policy, 0)
    actor = runs.MlpActor.from_arrays(arrays, "test")
    rng = np.random.default_rng(1)
    obs = rng.normal(0, 2, size=(64, 3, actor.obs_size)).astype(np.float32)
    td = TensorDict({"robots": TensorDict({"observation": torch.from_numpy(obs)}, [64, 3])}, [64])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(td)
    flat = obs.reshape(-1, actor.obs_size)
    want = out["robots", "action"].numpy().reshape(-1, 2)
    np.testing.assert_allclose(actor.act(flat), want, atol=1e-5, rtol=0)
    loc, scale = actor.loc_scale(flat)
    np.testing.assert_allclose(loc, out["robots", "loc"].numpy().reshape(-1, 2), atol=1e-5)
    np.testing.assert_allclose(scale, out["robots", "scale"].numpy().reshape(-1, 2), atol=1e-5)
    # Stochastic: the Normal's sample through TorchRL's TanhNormal transforms, on the same noise.
    z = np.random.default_rng(7).standard_normal(loc.shape).astype(np.float32)
    dist = TanhNormal(torch.from_numpy(loc), torch.from_numpy(scale), low=-1.0, high=1.0)
    u = torch.from_numpy(loc + scale * z)
    for t in dist.transforms:
        u = t(u)
    sampled = actor.act(flat, deterministic=False, rng=np.random.default_rng(7))
    np.testing.assert_allclose(sampled, u.numpy(), atol=1e-5, rtol=0)


def test_load_run_gives_benchmarls_actions(trained):
    policy = load_run(trained.out, best=False)
    env = CoTransportTorchRLEnv(num_envs=5, dtype=torch.float64)
    env.set_seed(0)
    td = env.reset()
    state = td["state"].numpy()
    actions, _ = policy.predict(state)  # (5, N * dim) from the global observations
    td32 = TensorDict(
        {"robots": TensorDict({"observation": td["robots", "observation"].float()}, [5, 3])}, [5]
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        want = _torch_actor(trained)(td32)["robots", "action"].numpy().reshape(5, -1)
    np.testing.assert_allclose(actions, want, atol=1e-5, rtol=0)
    assert load_run(trained.out).record["algorithm"] == "mappo"


def test_compare_evaluates_the_exported_run(trained, tmp_path):
    argv = ["--runs", str(trained.out), "--episodes", "1", "--no-tuned", "--no-plots"]
    rows = compare.main([*argv, "--bootstrap-reps", "100", "--out", str(tmp_path / "cmp")])
    ours = [r for r in rows if f"({trained.out.name})" in r["policy"]]
    assert len(ours) == 1 and ours[0]["episodes"] == 2
    assert np.isfinite(ours[0]["mean_tracking_error"]) and np.isfinite(ours[0]["mean_return"])


def test_the_old_policy_format_still_loads_unchanged(trained):
    # A TanhNormalMlp file is told apart by its architecture; MlpPolicy files are untouched:
    # a shipped SB3 run loads and acts as its arrays say (tanh layers, the mean clipped).
    arrays = dict(np.load(trained.out / "policy_final.npz", allow_pickle=False))
    arrays["output"] = arrays.pop("output_weight")
    with pytest.raises(ValueError, match="unexpected"):
        runs.MlpActor.from_arrays(arrays, "bad")
    sb3_run = compare.MODELS_DIR / "nominal" / "single" / "seed0"
    policy = load_run(sb3_run)
    assert policy.actor.architecture["policy"] == "MlpPolicy"
    data = dict(np.load(sb3_run / "policy_best.npz", allow_pickle=False))
    obs = np.random.default_rng(0).uniform(-1, 1, (16, policy.obs_size)).astype(np.float32)
    x = policy.normalize(obs)
    for k in range(len(policy.actor.hidden)):
        x = np.tanh(x @ data[f"hidden_{k}_weight"].T + data[f"hidden_{k}_bias"])
    mean = x @ data["action_weight"].T + data["action_bias"]
    want = np.clip(mean, data["action_low"], data["action_high"])
    np.testing.assert_allclose(policy.predict(obs)[0], want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"algorithm": "qmix"}, "--algorithm"),
        ({"scenario": "nope"}, "--scenario"),
        ({"frames": 10, "iterations": 1}, "--frames or --iterations"),
        ({"minibatch_size": 10_000}, "--minibatch-size"),
        ({"frames_per_batch": 250}, "multiple of --num-envs"),
        ({"hidden": "64,x"}, "--hidden"),
        ({"env_kwargs": '{"no_such_field": 1}'}, "no_such_field"),
        ({"gamma": 1.5}, "--gamma"),
        ({"init_scale": 0.005}, "--init-scale must exceed 0.01"),
        # nonsense that BenchMARL accepted: a learning rate above 1, fewer frames than one
        # iteration (256 frames trained, 1 recorded), a replay memory smaller than a batch
        ({"lr": 2.0}, r"--lr must be in \(0, 1\]"),
        ({"frames": 1, "iterations": None}, "--frames 1 is below one iteration"),
        ({"algorithm": "masac", "memory_size": 32}, "--memory-size 32 is smaller than --train-b"),
        ({"algorithm": "masac", "memory_size": 128}, "smaller than --frames-per-batch 256"),
    ],
)
def test_bad_arguments_are_refused_before_anything_is_written(tmp_path, change, match):
    out = tmp_path / "run"
    args = dataclasses.replace(train_benchmarl.Args(out=out, iterations=1, **TINY), **change)
    with pytest.raises(ValueError, match=match):
        train_benchmarl.prepare(args)
    assert not out.exists()


@pytest.mark.parametrize(
    "bad",
    [
        ["--iterations", "1", "--lr", "10000"],
        ["--frames", "1"],
        ["--iterations", "1", "--algorithm", "masac", "--memory-size", "32"],
    ],
)
def test_nonsense_hyperparameters_are_a_one_line_usage_error(tmp_path, capsys, bad):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        train_benchmarl.cli(["--out", str(out), *_cli_options(), *bad])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and err[0].startswith("usage:"), err
    assert [line for line in err if ": error: " in line] == [err[-1]], err  # one line
    assert not out.exists()


def test_a_non_empty_folder_is_refused(trained):
    with pytest.raises(ValueError, match="not empty"):
        train_benchmarl.prepare(train_benchmarl.Args(out=trained.out, iterations=1, **TINY))


@pytest.mark.parametrize("algorithm", ["ippo", "masac"])
def test_ippo_and_masac_run_and_export_as_multi_runs(tmp_path, algorithm):
    out = tmp_path / algorithm
    args = train_benchmarl.Args(algorithm=algorithm, iterations=1, out=out, **TINY)
    outcome = train_benchmarl.train(train_benchmarl.prepare(args))
    record = runs.read_record(out)
    assert (record["mode"], record["algorithm"]) == ("multi", algorithm)
    policy = load_run(out)
    obs = np.random.default_rng(0).normal(size=(4, policy.obs_size))
    actions, _ = policy.predict(obs)
    assert actions.shape == (4, 6) and np.all(np.abs(actions) <= 1)
    assert outcome.summary["env_steps"] == 256


def test_a_task_from_a_config_is_rebuilt_from_its_own_config_dict():
    """CoTransportTask.from_config stored to_record()'s derived n_substeps, which the task's
    constructor refused: CoTransportTask("transport", task.config) raised TypeError."""
    config = TransportConfig(scenario="hard", control_dt=0.04)
    task = CoTransportTask.from_config(config, observe_others=True)
    again = CoTransportTask("transport", task.config)
    assert again.transport_config == config and again.env_kwargs == task.env_kwargs


def _cli_options(**changes) -> list[str]:
    options = {**TINY, **changes}
    return [f"--{k.replace('_', '-')}={v}" for k, v in options.items()]


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT"])
def test_a_signal_ends_training_after_the_iteration_and_saves_the_run(tmp_path, signame):
    """SIGTERM killed train_benchmarl (no policy_final.npz, no train_summary.json, BenchMARL's
    temporary folder with its config.pkl left behind) and SIGINT ended it in a traceback; now
    the iteration ends, the final policy is exported, the run is marked interrupted, the exit
    status is 128 + the signal, the temporary folder is gone, and compare marks the row."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    signum = getattr(signal, signame)
    out, tmp = tmp_path / "run", tmp_path / "tmp"
    tmp.mkdir()
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "TMPDIR": str(tmp),
           "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "training.train_benchmarl", "--iterations", "100000",
         "--out", str(out), *_cli_options()],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while not (out / "eval_log.csv").is_file():  # training has begun
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"training did not start: {proc.communicate()[1][-2000:]}")
            time.sleep(0.2)
        assert any(tmp.iterdir())  # BenchMARL's folder, while it trains
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 128 + signum, err[-2000:]
    assert "Traceback" not in err, err[-2000:]
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["interrupted"] and summary["signal"] == signame and not summary["diverged"]
    assert 1 <= summary["iterations"] < 100_000
    assert summary["env_steps"] == 256 * summary["iterations"]
    assert load_run(out, best=False).record["algorithm"] == "mappo"  # the final policy
    assert list(tmp.iterdir()) == []  # BenchMARL's temporary folder is removed
    if signum == signal.SIGTERM:
        argv = ["--runs", str(out), "--episodes", "1", "--no-tuned", "--no-plots"]
        rows = compare.main([*argv, "--bootstrap-reps", "10", "--out", str(tmp_path / "cmp")])
        (ours,) = [r for r in rows if r["policy"].startswith("BenchMARL")]
        assert "interrupted" in ours["policy"]


class _Poison(Callback):
    """Turns the actor's weights NaN after each iteration's training (BenchMARL pickles its
    callbacks: a module-level class)."""

    def on_train_end(self, training_td, group):
        with torch.no_grad():
            for p in self.experiment.group_policies[group].parameters():
                p.fill_(float("nan"))


def test_a_diverged_training_keeps_its_best_policy_and_says_so(tmp_path, monkeypatch):
    """Weights gone NaN after the first iteration (what a huge learning rate gives): the
    env refuses the actions, TrainingDiverged, the summary says diverged, the best evaluated
    policy stays, there is no final policy, BenchMARL's temporary folder is removed."""
    import json
    import tempfile

    build = train_benchmarl._experiment
    monkeypatch.setattr(train_benchmarl, "_experiment",
                        lambda plan, folder, callbacks: build(plan, folder, [*callbacks, _Poison()]))  # fmt: skip
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    out = tmp_path / "run"
    args = train_benchmarl.Args(iterations=3, out=out, **TINY)
    with pytest.raises(train_benchmarl.TrainingDiverged, match="diverged after 256 env-steps"):
        train_benchmarl.train(train_benchmarl.prepare(args))
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["diverged"] and not summary["interrupted"] and summary["env_steps"] == 256
    names = {p.name for p in out.iterdir()}
    assert "policy_best.npz" in names and "policy_final.npz" not in names
    assert list((tmp_path / "tmp").iterdir()) == []


def test_a_signal_before_the_run_folder_is_written_writes_nothing(tmp_path):
    """SIGTERM while the experiment is being built: exit status 143, no run folder, no
    BenchMARL folder left behind."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    out, tmp = tmp_path / "run", tmp_path / "tmp"
    tmp.mkdir()
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "TMPDIR": str(tmp),
           "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}  # fmt: skip
    script = (
        "import signal, sys\n"
        "from training.trainers import benchmarl as t\n"
        "build = t._experiment\n"
        "def signalled(*a):\n"
        "    signal.raise_signal(signal.SIGTERM)\n"
        "    return build(*a)\n"
        "t._experiment = signalled\n"
        "t.cli(sys.argv[1:])\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script, "--iterations", "1", "--out", str(out), *_cli_options()],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=240,
    )  # fmt: skip
    assert proc.returncode == 143, proc.stderr[-2000:]
    assert "nothing was written" in proc.stderr
    assert not out.exists() and list(tmp.iterdir()) == []
