"""The training command lines: run folders, argument checks, resume, Ctrl-C and SIGTERM, gain
search output, comparison and rendering errors. Every training run here is tiny (64 env-steps,
2 envs)."""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

import cotransport_env
from training import compare, gain_search, render, train_checks, train_ppo
from training.evaluation.gains import read_gains

# The manual page that documents train_ppo (moved from the README with the rest of the manual).
README = Path(__file__).resolve().parents[1] / "docs" / "guide" / "training.md"

TINY_HP = {
    "n_envs": 2, "n_steps": 16, "batch_size": 32, "n_epochs": 1, "learning_rate": 3e-4,
    "gamma": 0.98, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0, "max_grad_norm": 0.5,
    "net_arch": [8], "log_std_init": -1.0, "total_timesteps": 64, "residual_scale": 0.3,
    "eval_freq": 32, "n_eval_episodes": 1,
}  # fmt: skip
SHORT = json.dumps({"episode_seconds": 0.25})  # 5 steps: evaluations cost nothing


def _checkout_env() -> dict:
    """The environment of a subprocess run from a temporary folder: the checkout under test
    first on the path (not whichever tree is installed)."""
    root = str(Path(__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}


def _write(path: Path, data) -> Path:
    path.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return path


def _argv(hp: Path, out: Path | None, *extra: str) -> list[str]:
    argv = ["--config", str(hp), "--no-progress-bar", "--checkpoint-freq", "32"]
    argv += ["--env-kwargs", SHORT, *extra]
    return argv + (["--out", str(out)] if out is not None else [])


def _snapshot(folder: Path) -> dict:
    """Every file's bytes (and the folders), to check that a refused call wrote nothing."""
    return {
        str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None)
        for p in sorted(folder.rglob("*"))
    }


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """One tiny single-mode run (evaluations and checkpoints at 32 and 64 env-steps)."""
    root = tmp_path_factory.mktemp("base")
    hp = _write(root / "hp.json", TINY_HP)
    train_ppo.cli(_argv(hp, root / "run"))
    return root / "run", hp


@pytest.fixture
def run(base, tmp_path):
    """A private copy of the base run."""
    src, hp = base
    shutil.copytree(src, tmp_path / "run")
    return tmp_path / "run", hp


def _refused(capsys, argv, *fragments, entry=None):
    """``entry(argv)`` exits with status 2 and a message holding every fragment."""
    with pytest.raises(SystemExit) as exc:
        (entry or train_ppo.cli)(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    return err


# ---------------------------------------------------------------------------- run folders


def test_non_empty_run_folder_is_refused_unless_overwrite_which_empties_it(run, tmp_path, capsys):
    folder, hp = run
    stale = folder / "checkpoints" / "rl_model_4096_steps.zip"  # from an older, longer run
    shutil.copy(folder / "checkpoints" / "rl_model_32_steps.zip", stale)
    before = _snapshot(folder)
    gains = _write(tmp_path / "gains.json", {"velocity_gain": 4.0, "position_gain": 5.0})
    second = _argv(hp, folder, "--mode", "residual", "--control-dt", "0.1", "--gains", str(gains))
    second += ["--eval-freq", "100000"]  # no evaluation: nothing would replace the old best
    _refused(capsys, second, "not empty", "--overwrite")
    assert _snapshot(folder) == before

    # A folder that is not a run folder is never emptied.
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    _refused(capsys, _argv(hp, other, "--overwrite"), "not a training run folder")
    assert (other / "mine.txt").read_text() == "keep"

    train_ppo.cli([*second, "--overwrite"])
    assert not stale.exists()
    assert not (folder / "evaluations.npz").exists()  # the old run's log went with it
    record = json.loads((folder / "args.json").read_text())
    assert record["mode"] == "residual" and record["env_config"]["control_dt"] == 0.1
    from training.policies import load_run

    policy = load_run(folder)
    assert policy.mode == "residual" and policy.config.control_dt == 0.1
    best = np.load(folder / "policy_best.npz")
    final = np.load(folder / "policy_final.npz")
    np.testing.assert_array_equal(best["action_weight"], final["action_weight"])


BAD_ARGUMENTS = [
    (["--mode", "foo"], "invalid choice"),
    (["--total-timesteps", "-5"], "--total-timesteps"),
    (["--total-timesteps", "0"], "--total-timesteps"),
    (["--n-envs", "0"], "--n-envs"),
    (["--eval-freq", "0"], "--eval-freq"),
    (["--checkpoint-freq", "0"], "--checkpoint-freq"),
    (["--n-eval-episodes", "-1"], "--n-eval-episodes: must be an integer >= 1"),
    (["--seed", "-1"], "--seed"),
    (["--control-dt", "0"], "control_dt"),
    (["--control-dt", "nan"], "control_dt"),
    (["--control-dt", "1e-12"], "episode_seconds / control_dt"),
    (["--env-kwargs", '{"control_dt": 0.1}'], "control_dt"),
    (["--env-kwargs", '{"scenario": "noisy"}'], "give it with --scenario"),
    (["--scenario", "bogus"], "invalid choice"),
    (
        ["--mode", "residual", "--scenario", "noisy", "--control-dt", "0.03"],
        "gain_search --scenario noisy --control-dt 0.03 --write-configs",
    ),
    (["--env-kwargs", '{"n_robot": 4}'], "n_robot"),
    (["--env-kwargs", "[1, 2]"], "JSON object"),
    (["--env-kwargs", "{not json"], "JSON object"),
    (["--env-kwargs", '{"n_robots": 1}'], "n_robots"),
    (["--env-kwargs", '{"command": "spiral"}'], "spiral"),
    (["--verbose", "5"], "--verbose"),
    (["--observe-others"], "multi"),
    (["--gains", "{tmp}/gains.json"], "residual"),
    (["--mode", "residual", "--gains", "{tmp}/missing.json"], "missing.json"),
    (["--mode", "residual", "--gains", "{tmp}/hp.json"], "velocity_gain"),
    (["--mode", "residual", "--control-dt", "0.03"], "tuned gains"),
    (["--config", "{tmp}/missing.json"], "missing.json"),
    (["--config", "{tmp}/broken.json"], "broken.json"),
    (["--config", "{tmp}/typo.json"], "n_step"),
    (["--config", "{tmp}/zero_steps.json"], "n_steps"),
    (["--resume", "{tmp}/missing.zip"], "missing.zip"),
    (["--resume", "{tmp}/lonely/rl_model_32_steps.zip"], "rl_model_vecnormalize_32_steps.pkl"),
    (["--out", "{tmp}/hp.json"], "not a folder"),
    (["--out", "{tmp}/hp.json/run"], "not a folder"),
]


@pytest.mark.parametrize(("extra", "fragment"), BAD_ARGUMENTS)
def test_every_argument_is_checked_before_anything_is_written(
    run, tmp_path, capsys, extra, fragment
):
    folder, _ = run
    hp = _write(tmp_path / "hp.json", TINY_HP)
    _write(tmp_path / "gains.json", {"velocity_gain": 4.0, "position_gain": 5.0})
    _write(tmp_path / "broken.json", "{")
    _write(tmp_path / "typo.json", {**TINY_HP, "n_step": 16})
    _write(tmp_path / "zero_steps.json", {**TINY_HP, "n_steps": 0})
    (tmp_path / "lonely").mkdir()
    shutil.copy(folder / "checkpoints" / "rl_model_32_steps.zip", tmp_path / "lonely")
    extra = [e.replace("{tmp}", str(tmp_path)) for e in extra]
    before = _snapshot(folder)
    # into a new folder: it is not even created
    new = tmp_path / "new"
    if "--out" not in extra:
        err = _refused(capsys, [*_argv(hp, new), *extra], fragment)
        assert "Traceback" not in err
        assert not new.exists()
    # into an existing run with --overwrite (--resume: into its folder): not one byte changes
    into = [*extra] if "--resume" in extra else [*extra, "--overwrite"]
    _refused(capsys, [*_argv(hp, None if "--out" in extra else folder), *into], fragment)
    assert _snapshot(folder) == before


def test_overwrite_empties_only_a_folder_that_train_ppo_wrote(run, tmp_path, capsys):
    folder, hp = run
    # Any file named args.json does not make a run folder.
    proj = tmp_path / "proj"
    proj.mkdir()
    _write(proj / "args.json", {"lr": 0.1})
    _write(proj / "thesis.tex", "x")
    before = _snapshot(proj)
    _refused(capsys, _argv(hp, proj, "--overwrite"), "not a training run folder", "args.json")
    assert _snapshot(proj) == before

    # A run folder holding files a run never writes: refused, naming them.
    _write(folder / "notes.txt", "mine")
    (folder / "plots").mkdir()
    _write(folder / "checkpoints" / "keep.md", "mine too")
    before = _snapshot(folder)
    _refused(capsys, _argv(hp, folder, "--overwrite"), "does not write", "notes.txt", "plots/",
             "checkpoints/keep.md")  # fmt: skip
    assert _snapshot(folder) == before

    # A record of the old format (before format_version), as train_ppo wrote it, is a run's.
    old = tmp_path / "old"
    old.mkdir()
    _write(old / "args.json", {"args": {"mode": "single", "seed": 0}, "hyperparameters": TINY_HP,
                               "env_config": {"n_robots": "3"}, "gains": None})  # fmt: skip
    shutil.copy(folder / "final_model.zip", old)
    plan = train_ppo.prepare(train_ppo.parse_args(_argv(hp, old, "--overwrite")))
    assert plan.empty_out and plan.out == old and (old / "final_model.zip").is_file()


@pytest.mark.parametrize("option", ["--config", "--gains"])
def test_overwrite_never_deletes_the_runs_own_inputs(run, capsys, option):
    folder, hp = run
    if option == "--config":
        inside = shutil.copy(hp, folder / "my_hp.json")
        argv = _argv(inside, folder, "--overwrite")
    else:
        inside = _write(folder / "my_gains.json", {"velocity_gain": 4.0, "position_gain": 5.0})
        argv = _argv(hp, folder, "--mode", "residual", "--gains", str(inside), "--overwrite")
    before = _snapshot(folder)
    _refused(capsys, argv, option, "inside --out")
    assert _snapshot(folder) == before


def test_an_out_folder_that_cannot_be_created_is_a_usage_error(tmp_path, capsys):
    hp = _write(tmp_path / "hp.json", TINY_HP)
    # /proc accepts no new entries, whatever the permissions say (and root passes os.access).
    err = _refused(capsys, _argv(hp, Path("/proc/cotransport-run")), "--out", "/proc")
    assert "Traceback" not in err
    assert not Path("/proc/cotransport-run").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["hp.json"]  # no probe left behind


def test_main_raises_value_error_for_a_bad_argument(tmp_path):
    hp = _write(tmp_path / "hp.json", TINY_HP)
    common = {"config": hp, "out": tmp_path / "run", "progress_bar": False}
    with pytest.raises(ValueError, match="total-timesteps"):
        train_ppo.main(train_ppo.Args(total_timesteps=-5, **common))
    with pytest.raises(ValueError, match="control_dt"):
        train_ppo.main(train_ppo.Args(env_kwargs='{"control_dt": 0.1}', **common))
    with pytest.raises(ValueError, match="mode"):
        train_ppo.main(train_ppo.Args(mode="Single", **common))
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("option", "module", "fragment"),
    [
        ("--tensorboard", "tensorboard", "cotransport-env[train]"),
        ("--progress-bar", "rich", "rich"),
    ],
)
def test_a_missing_optional_package_is_named_before_anything_is_written(
    tmp_path, capsys, monkeypatch, option, module, fragment
):
    real = train_checks.have_module
    monkeypatch.setattr(train_checks, "have_module", lambda name: name != module and real(name))
    hp = _write(tmp_path / "hp.json", TINY_HP)
    _refused(capsys, [*_argv(hp, tmp_path / "run"), option], module, fragment)
    assert not (tmp_path / "run").exists()


def test_scenario_sets_the_env_config_and_the_residual_modes_tuned_gains(tmp_path, monkeypatch):
    from training import gains

    hp = _write(tmp_path / "hp.json", TINY_HP)
    plan = train_ppo.prepare(train_ppo.parse_args([*_argv(hp, tmp_path / "run"), "--scenario", "noisy"]))  # fmt: skip
    assert plan.config.scenario == "noisy" and plan.config.position_noise > 0
    assert plan.record["env_config"]["scenario"] == "noisy"
    assert plan.record["args"]["scenario"] == "noisy"
    # the training env and the training-time evaluation's env are built from this config
    venv = train_ppo.make_venv(plan.args, plan.hp, plan.config, 2, None)
    assert venv.config == plan.config and venv.vector_env.config.scenario == "noisy"

    # Residual mode: the base QP's gains are the training scenario's tuned gains.
    monkeypatch.setattr(gains, "CONFIG_DIR", tmp_path)
    tuned = {"control_dt": 0.05, "scenario": "delayed", "velocity_gain": 3.0, "position_gain": 7.0}
    _write(tmp_path / "tuned_gains_delayed.json", tuned)
    argv = [*_argv(hp, tmp_path / "run"), "--mode", "residual", "--scenario", "delayed"]
    plan = train_ppo.prepare(train_ppo.parse_args(argv))
    assert plan.gains == {"velocity_gain": 3.0, "position_gain": 7.0}
    assert plan.record["gains"] == plan.gains and plan.config.scenario == "delayed"
    # a file tuned for another scenario is refused, and so is one from before scenarios
    # (a gain_search result without "scenario" is the nominal task's)
    old = {k: v for k, v in tuned.items() if k != "scenario"}
    for data in ({**tuned, "scenario": "nominal"}, old):
        _write(tmp_path / "tuned_gains_delayed.json", data)
        with pytest.raises(ValueError, match="tuned for scenario 'nominal'"):
            train_ppo.prepare(train_ppo.parse_args(argv))


# ---------------------------------------------------------------------------------- resume


RESUME_MISMATCHES = [
    (["--mode", "residual"], "mode: recorded 'single', now 'residual'"),
    (["--control-dt", "0.1"], "control_dt: recorded 0.05, now 0.1"),
    (["--env-kwargs", json.dumps({"episode_seconds": 0.25, "n_robots": 4})], "n_robots: recorded 3, now 4"),
    (["--env-kwargs", json.dumps({"episode_seconds": 0.25, "command": "constant"})], "command"),
    (["--env-kwargs", json.dumps({"episode_seconds": 0.25, "termination_penalty": 0.0})],
     "termination_penalty: recorded 1.0, now 0.0"),
    (["--env-kwargs", "{}"], "episode_seconds: recorded 0.25, now 20.0"),
    (["--seed", "7"], "seed: recorded 0, now 7"),
    (["--scenario", "noisy"], "env config scenario: recorded 'nominal', now 'noisy'"),
    (["--n-envs", "4"], "n_envs: recorded 2, now 4"),
    (["--n-eval-episodes", "2"], "n_eval_episodes: recorded 1, now 2"),
    (["--config", "{tmp}/wider.json"], "net_arch: recorded [8], now [16]"),
    (["--config", "{tmp}/gamma.json"], "gamma: recorded 0.98, now 0.9"),
]  # fmt: skip


@pytest.mark.parametrize(("extra", "fragment"), RESUME_MISMATCHES)
def test_resume_refuses_another_config_naming_the_field(run, tmp_path, capsys, extra, fragment):
    folder, hp = run
    _write(tmp_path / "wider.json", {**TINY_HP, "net_arch": [16]})
    _write(tmp_path / "gamma.json", {**TINY_HP, "gamma": 0.9})
    extra = [e.replace("{tmp}", str(tmp_path)) for e in extra]
    ckpt = folder / "checkpoints" / "rl_model_32_steps.zip"
    before = _snapshot(folder)
    argv = _argv(hp, None, "--resume", str(ckpt), "--total-timesteps", "128")
    # the later --config / --env-kwargs replace the earlier ones
    _refused(capsys, [*argv, *extra], fragment, "differs from the run")
    assert _snapshot(folder) == before


def test_resume_continues_in_its_run_folder_up_to_the_budget(run, tmp_path, capsys):
    folder, hp = run
    ckpt = folder / "checkpoints" / "rl_model_32_steps.zip"
    before = _snapshot(folder)
    # Elsewhere, or with a budget already reached, or with --overwrite: refused.
    _refused(capsys, _argv(hp, tmp_path / "elsewhere", "--resume", str(ckpt), "--total-timesteps", "128"),
             "own run folder")  # fmt: skip
    final = folder / "final_model.zip"
    _refused(capsys, _argv(hp, None, "--resume", str(final)), "nothing is left to train")
    _refused(capsys, _argv(hp, folder, "--resume", str(ckpt), "--overwrite"), "--overwrite")
    assert _snapshot(folder) == before

    # From the first checkpoint: the evaluation and checkpoint after it are replaced.
    train_ppo.cli(_argv(hp, folder, "--resume", str(ckpt), "--total-timesteps", "128"))
    summary = json.loads((folder / "train_summary.json").read_text())
    assert summary["env_steps"] >= 128 and summary["interrupted"] is False
    record = json.loads((folder / "args.json").read_text())
    assert record["hyperparameters"]["total_timesteps"] == 128
    assert [e["env_steps"] for e in record["resumed_from"]] == [32]
    with np.load(folder / "evaluations.npz") as log:
        assert log["timesteps"].tolist() == [32, 64, 96, 128]
    steps = sorted(int(p.name.split("_")[2]) for p in (folder / "checkpoints").glob("rl_model_*_steps.zip"))  # fmt: skip
    assert steps == [32, 64, 96, 128]
    # A checkpoint of the resumed part is a model of the resumed run (its step count).
    assert train_checks._zip_num_timesteps(folder / "checkpoints" / "rl_model_96_steps.zip") == 96
    from training.policies import load_run

    assert load_run(folder).mode == load_run(folder, best=False).mode == "single"


def _rewrite_zip_data(path: Path, change) -> None:
    """Apply ``change`` to the JSON data member of an SB3 zip (the rest copied as it is)."""
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    data = json.loads(members["data"])
    change(data)
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as z:
        for name, content in members.items():
            z.writestr(name, content)


def test_resume_checks_the_checkpoint_itself_not_only_the_invocation(base, tmp_path, capsys):
    src, hp = base  # run A: net [8], gamma 0.98, control_dt 0.05
    tiny2 = _write(tmp_path / "tiny2.json", {**TINY_HP, "net_arch": [16], "gamma": 0.9})
    run_b, run_c = tmp_path / "runB", tmp_path / "runC"
    train_ppo.cli(_argv(tiny2, run_b, "--control-dt", "0.1"))
    train_ppo.cli(_argv(hp, run_c, "--control-dt", "0.1"))  # A's hyperparameters, another dt
    loose = tmp_path / "loose"
    loose.mkdir()
    for name in ("rl_model_32_steps.zip", "rl_model_vecnormalize_32_steps.pkl"):
        shutil.copy(src / "checkpoints" / name, loose)
    ckpt = str(loose / "rl_model_32_steps.zip")
    for folder, config, fragments in (
        (run_b, tiny2, ("gamma: checkpoint 0.98, run 0.9", "net_arch: checkpoint [8], run [16]")),
        (run_c, hp, ("run_id",)),  # the data agree: the run id tells the runs apart
    ):
        before = _snapshot(folder)
        argv = _argv(config, folder, "--control-dt", "0.1", "--resume", ckpt,
                     "--total-timesteps", "128")  # fmt: skip
        _refused(capsys, argv, "not a checkpoint of the run", *fragments)
        assert _snapshot(folder) == before

    # A run from before run ids: its own checkpoint (no id, the same data) still resumes, and a
    # checkpoint carrying an id is not one of its own.
    old = tmp_path / "old"
    shutil.copytree(src, old)
    record = json.loads((old / "args.json").read_text())
    del record["run_id"]
    _write(old / "args.json", record)
    own = old / "checkpoints" / "rl_model_32_steps.zip"
    argv = _argv(hp, None, "--resume", str(own), "--total-timesteps", "128")
    _refused(capsys, argv, "run_id")
    _rewrite_zip_data(own, lambda data: data.pop(train_ppo.RUN_ID_ATTRIBUTE))
    assert train_ppo.prepare(train_ppo.parse_args(argv)).out == old.resolve()
    # an optional hyperparameter is checked too: SB3's target_kl, off in the run
    _rewrite_zip_data(own, lambda data: data.update(target_kl=0.05))
    _refused(capsys, argv, "not a checkpoint of the run", "target_kl: checkpoint 0.05, run None")


def test_the_docs_say_exactly_which_options_a_resume_may_change(run, monkeypatch):
    folder, hp = run
    monkeypatch.setattr(train_checks, "have_module", lambda name: True)  # --tensorboard's import
    ckpt = folder / "checkpoints" / "rl_model_32_steps.zip"
    argv = _argv(hp, None, "--resume", str(ckpt), "--total-timesteps", "128")
    changes = {
        "--total-timesteps": ["--total-timesteps", "256"], "--eval-freq": ["--eval-freq", "64"],
        "--checkpoint-freq": ["--checkpoint-freq", "64"], "--progress-bar": ["--progress-bar"],
        "--tensorboard": ["--tensorboard"], "--verbose": ["--verbose", "1"],
    }  # fmt: skip
    assert tuple(changes) == train_ppo.RESUME_MAY_CHANGE_OPTIONS
    for extra in changes.values():  # accepted (the other options: RESUME_MISMATCHES)
        train_ppo.prepare(train_ppo.parse_args([*argv, *extra]))
    text = README.read_text()
    section = text[text.index("## Training PPO") : text.index("### Files you can trust")]
    (bullet,) = [b for b in section.split("\n- ") if b.startswith("`--resume")]
    doc = train_ppo.__doc__
    for option in changes:
        assert f"`{option}`" in bullet and f"``{option}``" in doc, option
    assert "Only the budget" not in bullet
    assert cotransport_env.ENV_ID in doc and "CoTransport-v0" not in doc


def test_resume_multi_mode_counts_env_steps(tmp_path):
    hp = _write(tmp_path / "hp.json", TINY_HP)
    out = tmp_path / "multi"
    train_ppo.cli(_argv(hp, out, "--mode", "multi"))
    first = json.loads((out / "train_summary.json").read_text())
    assert first["sb3_timesteps"] == 3 * first["env_steps"] and first["env_steps"] >= 64
    final = out / "final_model.zip"
    train_ppo.cli(_argv(hp, None, "--mode", "multi", "--resume", str(final), "--total-timesteps", "96"))  # fmt: skip
    second = json.loads((out / "train_summary.json").read_text())
    assert second["env_steps"] >= 96 and second["sb3_timesteps"] == 3 * second["env_steps"]


# --------------------------------------------------------------------------------- Ctrl-C


@pytest.mark.parametrize(
    ("signum", "handler", "status"),
    [
        # Ctrl-C: the child gets Python's usual handler even where this process ignores SIGINT.
        (signal.SIGINT, "signal.default_int_handler", 130),
        # What `timeout` or a scheduler sends; the child starts with SIGTERM's default action.
        (signal.SIGTERM, "signal.SIG_DFL", 143),
    ],
    ids=["SIGINT", "SIGTERM"],
)
def test_a_stop_signal_saves_the_run_marks_it_interrupted_and_exits_128_plus_it(
    tmp_path, signum, handler, status
):
    hp = _write(tmp_path / "hp.json", TINY_HP)
    out = tmp_path / "run"
    name = signal.Signals(signum).name
    code = (
        f"import signal, sys; signal.signal(signal.{name}, {handler}); "
        "from training.train_ppo import cli; cli(sys.argv[1:])"
    )
    budget = "20000"  # far more than the test lets it do
    argv = _argv(hp, out, "--total-timesteps", budget, "--checkpoint-freq", budget)
    proc = subprocess.Popen([sys.executable, "-c", code, *argv], cwd=tmp_path, env=_checkout_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    # The first evaluation's log shows that training has started.
    while proc.poll() is None and not (out / "evaluations.npz").exists():
        time.sleep(0.01)
    proc.send_signal(signum)
    stdout, stderr = proc.communicate()
    assert proc.returncode == status, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr and name in stderr
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["interrupted"] is True and summary["signal"] == name
    assert 32 <= summary["env_steps"] < int(budget)
    for file in ("final_model.zip", "vecnormalize.pkl", "policy_final.npz",
                 "normalization_final.npz", "policy_best.npz", "best_model.zip"):  # fmt: skip
        assert (out / file).is_file(), file
    assert not list(out.glob(".*tmp"))  # no half-written file left behind
    from training.policies import load_run

    obs = np.zeros((1, 14))  # 3 robots in 2D
    for best in (True, False):
        action, _ = load_run(out, best=best).predict(obs)
        assert action.shape == (1, 6) and np.all(np.isfinite(action))
    # The interrupted run resumes from its final model.
    done = summary["env_steps"]
    train_ppo.cli(_argv(hp, None, "--resume", str(out / "final_model.zip"),
                        "--total-timesteps", str(done + 32)))  # fmt: skip
    resumed = json.loads((out / "train_summary.json").read_text())
    assert resumed["interrupted"] is False and resumed["env_steps"] >= done + 32


def test_the_training_cli_reports_a_bad_argument_without_traceback(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "training.train_ppo", "--total-timesteps", "-5", "--out", "run"],
        cwd=tmp_path, capture_output=True, text=True, env=_checkout_env(),
    )  # fmt: skip
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "--total-timesteps" in proc.stderr
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------------------- gain search


def _fake_search(control_dt, episodes, scenario="nominal", predictor=False, failover=False):
    return {"control_dt": control_dt, "scenario": scenario, "episodes": episodes, "velocity_gain": 4.0,
            "position_gain": 5.0, "mean_tracking_error": 0.01,
            "paper_gains_mean_tracking_error": 0.3,
            "table": [{"velocity_gain": 4.0, "mean_tracking_error_ci95": math.nan}]}  # fmt: skip


CHECKED_IN_CONFIGS = gain_search.tuned_gains_path(0.05).parent


def _checked_in_gains() -> dict:
    return {p.name: p.read_bytes() for p in CHECKED_IN_CONFIGS.glob("tuned_gains*.json")}


def test_gain_search_never_writes_the_checked_in_gains_unless_asked(tmp_path, monkeypatch):
    monkeypatch.setattr(gain_search, "search", _fake_search)
    # The checked-in files' place, redirected into tmp_path (the real ones are checked too).
    configs = tmp_path / "configs"
    configs.mkdir()
    real = gain_search.tuned_gains_path
    monkeypatch.setattr(gain_search, "tuned_gains_path",
                        lambda dt, scenario="nominal", predictor=False, failover=False:
                        configs / real(dt, scenario, predictor, failover).name)  # fmt: skip
    monkeypatch.chdir(tmp_path)
    before = _checked_in_gains()
    for dt in ("0.05", "0.01"):
        gain_search.main(["--control-dt", dt, "--episodes", "1"])
    gain_search.main(["--scenario", "noisy", "--control-dt", "0.01", "--episodes", "1"])
    assert _checked_in_gains() == before
    assert not list(configs.iterdir())
    written = tmp_path / "outputs" / "gain_search"
    assert sorted(p.name for p in written.iterdir()) == [
        "tuned_gains.json", "tuned_gains_dt0.01.json", "tuned_gains_noisy_dt0.01.json",
    ]  # fmt: skip
    # Each file records its scenario; read for another one, it is refused.
    noisy = written / "tuned_gains_noisy_dt0.01.json"
    assert json.loads(noisy.read_text())["scenario"] == "noisy"
    assert read_gains(noisy, 0.01, scenario="noisy")["velocity_gain"] == 4.0
    with pytest.raises(
        ValueError, match="tuned for scenario 'noisy', this run uses scenario 'nominal'"
    ):
        read_gains(noisy, 0.01)
    # standard JSON (NaN written as null), readable by the training CLI
    data = json.loads((written / "tuned_gains.json").read_text(), parse_constant=pytest.fail)
    assert data["table"][0]["mean_tracking_error_ci95"] is None
    assert read_gains(written / "tuned_gains.json", 0.05) == {
        "velocity_gain": 4.0, "position_gain": 5.0,
    }  # fmt: skip
    # --write-configs writes the checked-in file (here: its stand-in in tmp_path).
    gain_search.main(["--episodes", "1", "--write-configs"])
    assert json.loads((configs / "tuned_gains.json").read_text())["velocity_gain"] == 4.0
    assert _checked_in_gains() == before


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--episodes", "0"], "--episodes"),
        (["--episodes", "-3"], "--episodes"),
        (["--control-dt", "0"], "control_dt"),
        (["--control-dt", "-0.05"], "control_dt"),
        (["--out", "{tmp}/missing/gains.json"], "does not exist"),
        (["--out", "{tmp}"], "is a folder"),
        (["--out", "{tmp}/g.json", "--write-configs"], "not allowed with"),
        (["--scenario", "bogus"], "invalid choice"),
    ],
)
def test_gain_search_refuses_bad_arguments_before_searching(
    tmp_path, capsys, monkeypatch, argv, fragment
):
    def search(*_):
        raise AssertionError("the search ran")

    monkeypatch.setattr(gain_search, "search", search)
    monkeypatch.chdir(tmp_path)
    before = _checked_in_gains()
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    _refused(capsys, argv, fragment, entry=gain_search.main)
    assert _checked_in_gains() == before
    assert not (tmp_path / "outputs").exists()


# ------------------------------------------------------------------------------- compare


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--episodes", "-3"], "--episodes"),
        (["--episodes", "0"], "--episodes"),
        (["--control-dt", "0"], "control_dt"),
        (["--control-dt", "inf"], "control_dt"),
        (["--control-dt", "0.03"], "tuned_gains_dt0.03.json"),
        (["--gains", "{tmp}/missing.json"], "missing.json"),
        (["--runs", "{tmp}/missing"], "missing"),
        (["--runs", "{tmp}/corrupted"], "corrupted/args.json"),
        (["--runs", "{tmp}/empty"], "empty"),
        (["--runs", "{tmp}/nopolicy"], "policy_best.npz"),
        (["--out", "{tmp}/file.txt"], "not a folder"),
    ],
)
def test_compare_reports_bad_arguments_and_runs_as_errors(base, tmp_path, capsys, argv, fragment):
    (tmp_path / "corrupted").mkdir()
    _write(tmp_path / "corrupted" / "args.json", '{"format_version": 1, "mode": "sin')
    (tmp_path / "empty").mkdir()
    shutil.copytree(base[0], tmp_path / "nopolicy")
    (tmp_path / "nopolicy" / "policy_best.npz").unlink()
    _write(tmp_path / "file.txt", "x")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if "--runs" not in argv:
        argv += ["--runs"]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "results")]
    err = _refused(capsys, [*argv, "--no-plots"], fragment, entry=compare.main)
    assert "Traceback" not in err
    assert not (tmp_path / "results").exists()


def test_compare_cli_exits_with_an_error_on_a_corrupted_run(tmp_path):
    (tmp_path / "bad").mkdir()
    _write(tmp_path / "bad" / "args.json", "{")
    proc = subprocess.run(
        [sys.executable, "-m", "training.compare", "--runs", "bad", "--episodes", "1",
         "--no-plots", "--out", "results"],
        cwd=tmp_path, capture_output=True, text=True, env=_checkout_env(),
    )  # fmt: skip
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "args.json" in proc.stderr
    assert not (tmp_path / "results").exists()


def test_compare_names_a_run_of_another_env_id_and_accepts_it_when_told(base, tmp_path, capsys):
    old = tmp_path / "old"
    shutil.copytree(base[0], old)
    record = json.loads((old / "args.json").read_text())
    record["env_id"] = "CoTransport-v0"
    _write(old / "args.json", record)
    argv = ["--runs", str(old), "--episodes", "1", "--no-plots", "--out", str(tmp_path / "c")]
    _refused(capsys, argv, "CoTransport-v0", entry=compare.main)
    with pytest.warns(UserWarning, match="CoTransport-v0"):
        rows = compare.main([*argv, "--allow-env-id", "CoTransport-v0"])
    label = (
        "PPO single (old), trained on CoTransport-v0, trained with episode_seconds=0.25 (here 20)"
    )
    assert label in [r["policy"] for r in rows]


# ------------------------------------------------------------------------------- render


def _v0_copy(base, tmp_path) -> Path:
    old = tmp_path / "old"
    shutil.copytree(base[0], old)
    record = json.loads((old / "args.json").read_text())
    record["env_id"] = "CoTransport-v0"
    _write(old / "args.json", record)
    return old


@pytest.mark.parametrize(
    ("argv", "fragments"),
    [
        (["--policy", "{old}"], ("CoTransport-v0", "--allow-env-id")),
        (["--policy", "{tmp}/missing"], ("--policy", "missing")),
        (["--policy", "{run}", "--n-robots", "4"], ("--n-robots 4", "n_robots=3", "args.json")),
        (["--policy", "{run}", "--control-dt", "0.1"], ("--control-dt", "control_dt=0.05")),
        (["--policy", "{run}", "--max-separation", "9"], ("--max-separation", "max_separation")),
        (["--n-robots", "1"], ("n_robots",)),
        (["--out", "{tmp}/a.avi"], ("--out",)),
        (["--out", "/proc/cotransport/a.gif"], ("--out", "/proc")),
        (["--seed", "-1"], ("--seed",)),
    ],
)
def test_render_reports_bad_arguments_as_usage_errors(base, tmp_path, capsys, argv, fragments):
    names = {"{old}": str(_v0_copy(base, tmp_path)), "{run}": str(base[0]), "{tmp}": str(tmp_path)}
    for key, value in names.items():
        argv = [a.replace(key, value) for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "r.gif")]
    err = _refused(capsys, [*argv, "--steps", "2"], *fragments, entry=render.cli)
    assert "Traceback" not in err
    assert not (tmp_path / "r.gif").exists()


def test_render_plays_a_run_on_its_config_with_only_the_scenario_changed(base, tmp_path):
    out = tmp_path / "r.gif"
    # The scenario options pick the episode; a value equal to the recorded one is no conflict.
    argv = ["--policy", str(base[0]), "--out", str(out), "--steps", "2", "--command", "paper",
            "--start", "paper", "--episode-seconds", "1", "--n-robots", "3"]  # fmt: skip
    assert render.cli(argv)["steps"] == 2 and out.is_file()
    with pytest.warns(UserWarning, match="CoTransport-v0"):
        render.cli(["--policy", str(_v0_copy(base, tmp_path)), "--allow-env-id", "CoTransport-v0",
                    "--out", str(out), "--steps", "1"])  # fmt: skip
    proc = subprocess.run([sys.executable, "-m", "training.render", "--policy", "missing"],
                          cwd=tmp_path, capture_output=True, text=True, env=_checkout_env())  # fmt: skip
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "--policy" in proc.stderr


def test_a_rollout_buffer_too_large_for_memory_is_refused_before_anything(tmp_path):
    out = tmp_path / "run"
    args = train_ppo.Args(out=out, n_envs=99_999_999_999, progress_bar=False)
    with pytest.raises(ValueError, match="rollout rows"):
        train_ppo.main(args)
    assert not out.exists()
