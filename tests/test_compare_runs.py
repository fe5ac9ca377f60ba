"""What ``training.compare`` does with the runs it is given (issue 10 review, items 2, 3, 4, 18
and the n_substeps record key of 8): a run is played on the suite's config only where that
does not change what its actions, observations or physics mean, and every other difference is
in its row label; no run disappears from the table; a policy is never paired with the
statistics of another export."""

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from cotransport_env import TransportConfig
from cotransport_env.config import V0_OVERRIDES
from training import compare, runs
from training.evaluation import evaluation_suite
from training.policies import load_run

REPO = Path(__file__).resolve().parents[1]
GAINS = {"velocity_gain": 4.0, "position_gain": 10.0}
# Three unit vectors that positively span the plane, not the default ones.
OTHER_DIRECTIONS = (
    (0.955336489125606, 0.29552020666133955),
    (-0.8539859765994631, 0.5202960232131908),
    (-0.317980601499244, -0.9480972192081247),
)


@pytest.fixture(scope="module")
def model():
    """One tiny PPO model for the default robot count: the runs differ only in their record."""
    from stable_baselines3 import PPO

    from cotransport_env.sb3 import CoTransportSB3VecEnv

    venv = CoTransportSB3VecEnv(num_envs=1)
    return PPO("MlpPolicy", venv, seed=0, device="cpu", policy_kwargs={"net_arch": [8]})


def _run(folder: Path, model, mode="single", **config_kwargs) -> Path:
    """A run folder (best policy only) whose record says it was trained on ``config_kwargs``."""
    folder.mkdir(parents=True)
    runs.export_policy(model, None, folder, "best")
    kw = {"gains": GAINS, "residual_scale": 0.3} if mode == "residual" else {}
    config = TransportConfig(**config_kwargs)
    runs.write_record(folder, runs.make_record(mode=mode, config=config, **kw))
    return folder


def _suite_config(control_dt=0.05):
    return evaluation_suite(control_dt=control_dt, n_random=1).groups["random"][0]


def _labels(run_dirs, control_dt=0.05) -> list[str]:
    policies = compare.build_policies(_suite_config(control_dt), run_dirs, control_dt, False,
                                      gains=None)  # fmt: skip
    return [name for name in policies if name.startswith("PPO")]


def _refused(capsys, argv) -> str:
    with pytest.raises(SystemExit) as exc:
        compare.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


# ------------------------------------------------------------------- item 2: recorded config
@pytest.mark.parametrize(
    ("change", "fragments"),
    [
        ({"max_robot_speed": 1.5}, ["max_robot_speed=1.5", "max_robot_speed=3"]),
        ({"contact_gain": 60.0}, ["contact_gain=60", "contact_gain=30"]),
        ({"robot_radius": 0.25}, ["robot_radius=0.25", "robot_radius=0.2"]),
        ({"object_radius": 0.5}, ["object_radius=0.5", "object_radius=0.6"]),
        ({"contact_directions": OTHER_DIRECTIONS}, ["contact_directions=[[0.955", "[[1, 0]"]),
        ({"physics_dt": 0.0125}, ["n_substeps=4", "n_substeps=2"]),
    ],
)
def test_a_run_trained_with_other_physics_or_action_scale_is_refused(
    model, tmp_path, capsys, change, fragments
):
    # The reviewer's reproduction: two runs that differ in one field gave two identical rows.
    a = _run(tmp_path / "a", model)
    b = _run(tmp_path / "b", model, **change)
    out = tmp_path / "results"
    argv = ["--runs", str(a), str(b), "--episodes", "1", "--no-plots", "--no-tuned"]
    err = _refused(capsys, [*argv, "--out", str(out)])
    assert f"run {b}" in err
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    assert not out.exists()


def test_a_residual_run_with_other_contact_directions_is_refused(model, tmp_path):
    # Its QP base would solve for the recorded l_i while the env pushes along the defaults.
    run = _run(tmp_path / "residual", model, mode="residual", contact_directions=OTHER_DIRECTIONS)
    with pytest.raises(ValueError, match=r"contact_directions=\[\[0\.955"):
        _labels([run])


def test_another_control_period_needs_the_same_physics_dt_rule(model, tmp_path):
    # The 0.01 s table plays the 0.05 s runs on purpose: each period's default substep is fine.
    default = _run(tmp_path / "single", model)
    assert _labels([default], control_dt=0.01) == ["PPO single, trained at dt=0.05"]
    explicit = _run(tmp_path / "explicit", model, physics_dt=0.025)
    assert _labels([explicit]) == ["PPO single (explicit)"]  # same substep at 0.05 s
    with pytest.raises(ValueError, match=r"physics_dt=0\.025, the suite has physics_dt=None"):
        _labels([explicit], control_dt=0.01)


def test_fields_the_suite_sets_may_differ_and_each_one_is_in_the_row_label(model, tmp_path):
    same = _run(tmp_path / "single", model)
    assert _labels([same]) == ["PPO single"]  # nothing to say: nothing hidden either
    task = {
        "episode_seconds": 10.0,
        "command": "lissajous",
        "start_position_noise": 0.05,
        "max_separation": 4.0,
        "lost_contact_seconds": None,
        "tracking_tolerance": 0.0,
        "action_penalty": 0.01,
        "termination_penalty": 0.5,
    }
    other = _run(tmp_path / "other", model, control_dt=0.1, **task)
    (label,) = _labels([other])
    assert label.startswith("PPO single (other), trained at dt=0.1, trained with ")
    for fragment in [
        "episode_seconds=10 (here 20)",
        "command=lissajous(speed=[0.5, 1], period=[15, 30]) (here circle(",
        "start_position_noise=0.05 (here 0.1)",
        "max_separation=4 (here 3)",
        "lost_contact_seconds=None (here 5)",
        "tracking_tolerance=0 (here 0.1)",
        "action_penalty=0.01 (here 0)",
        "termination_penalty=0.5 (here 1)",
    ]:
        assert fragment in label, (fragment, label)


def test_every_recorded_field_is_classified():
    # A field in neither list must match; this keeps the lists in step with TransportConfig.
    fields = set(TransportConfig().to_record())
    known = {*compare.MUST_MATCH, *compare.SUITE_SETS, "physics_dt", "n_substeps"}
    assert fields <= known, sorted(fields - known)
    assert not set(compare.MUST_MATCH) & set(compare.SUITE_SETS)


# ---------------------------------------------------------------- item 3: two runs, one label
def test_runs_with_the_same_label_are_told_apart_by_their_path(model, tmp_path):
    a = _run(tmp_path / "fake" / "single", model)
    b = _run(tmp_path / "fake2" / "single", model)
    c = _run(tmp_path / "mine", model)
    assert _labels([a, b, c]) == [f"PPO single ({a})", f"PPO single ({b})", "PPO single (mine)"]
    with pytest.raises(ValueError, match="given twice"):
        _labels([a, tmp_path / "fake" / ".." / "fake" / "single"])


# ------------------------------------------------------------- item 4: the default run set
def test_the_default_table_has_exactly_the_shipped_runs(tmp_path, monkeypatch, capsys):
    assert compare.MODELS_DIR == REPO / "training" / "models"
    models = tmp_path / "models"
    for name in ("single", "multi", "residual", "extra"):
        (models / name).mkdir(parents=True)
        for file in compare.SHIPPED_FILES:
            (models / name / file).write_text("{}")
    assert compare.shipped_runs(models) == [models / n for n in ("single", "multi", "residual")]
    (models / "multi" / "args.json").unlink()
    with pytest.raises(ValueError, match=r"multi/args\.json is missing"):
        compare.shipped_runs(models)
    monkeypatch.setattr(compare, "MODELS_DIR", models)
    out = tmp_path / "results"
    err = _refused(capsys, ["--episodes", "1", "--no-plots", "--no-tuned", "--out", str(out)])
    assert str(models / "multi" / "args.json") in err
    assert not out.exists()


# ------------------------------------------------------- item 18: policy and statistics pair
def _stamp(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as data:
        return json.loads(str(data["export_stamp"]))


def test_policy_and_statistics_of_different_exports_are_refused(model, tmp_path):
    from stable_baselines3.common.vec_env import VecNormalize

    from cotransport_env.sb3 import CoTransportSB3VecEnv

    vn = VecNormalize(CoTransportSB3VecEnv(num_envs=1))
    vn.reset()
    run = tmp_path / "run"
    run.mkdir()
    runs.export_policy(model, vn, run, "best")
    runs.write_record(run, runs.make_record(mode="single", config=TransportConfig()))
    old_statistics = (run / "normalization_best.npz").read_bytes()
    # Training goes on and exports a new best while a reader is between the two files.
    for _ in range(3):
        vn.step(np.zeros((1, 6), np.float32))
    runs.export_policy(model, vn, run, "best")
    load_run(run)
    new_statistics = (run / "normalization_best.npz").read_bytes()
    (run / "normalization_best.npz").write_bytes(old_statistics)
    with pytest.raises(ValueError, match="not from the same export") as info:
        load_run(run)
    assert "policy_best.npz" in str(info.value) and "normalization_best.npz" in str(info.value)
    (run / "normalization_best.npz").write_bytes(new_statistics)
    stamp = _stamp(run / "policy_best.npz")
    assert stamp == _stamp(run / "normalization_best.npz")
    assert stamp["num_timesteps"] == model.num_timesteps and len(stamp["export_id"]) == 16


@pytest.mark.parametrize("target", ["policy_best.npz", "normalization_best.npz"])
def test_a_file_without_the_stamp_is_refused_naming_it(model, tmp_path, target):
    run = _run(tmp_path / "run", model)
    with np.load(run / target, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k != "export_stamp"}
    runs.atomic_write_npz(run / target, **arrays)
    with pytest.raises(ValueError, match=rf"{target.replace('.', '[.]')}: no export_stamp"):
        load_run(run)


def test_convert_run_stamps_both_files_with_the_zip_timesteps(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from cotransport_env.sb3 import CoTransportSB3VecEnv
    from training.convert_run import convert_run

    config = TransportConfig(**V0_OVERRIDES)
    vn = VecNormalize(CoTransportSB3VecEnv(num_envs=1, config=config))
    vn.reset()
    old = tmp_path / "old"
    old.mkdir()
    trained = PPO("MlpPolicy", vn, seed=0, device="cpu", policy_kwargs={"net_arch": [8]})
    trained.num_timesteps = 4321
    trained.save(old / "best_model.zip")
    (old / "vecnormalize_best.pkl").write_bytes(pickle.dumps(vn))
    fields = {k: repr(v) for k, v in config.to_kwargs().items() if k not in V0_OVERRIDES}
    record = {"args": {"mode": "single"}, "hyperparameters": {}, "env_config": fields}
    (old / "args.json").write_text(json.dumps(record))
    out = convert_run(old, tmp_path / "new")
    stamp = _stamp(out / "policy_best.npz")
    assert stamp == _stamp(out / "normalization_best.npz")
    assert stamp["num_timesteps"] == 4321
    with pytest.warns(UserWarning):
        load_run(out, allow_env_id=runs.OLD_FORMAT_ENV_ID)


# ----------------------------------------------------- item 8 (part): n_substeps in records
@pytest.fixture
def n_substeps_recorded(monkeypatch):
    """``to_record`` with the derived ``n_substeps`` key (and ``from_record`` checking it), as
    ``cotransport_env.config`` is about to write it; a no-op once it does."""
    if "n_substeps" in TransportConfig().to_record():
        return
    to_record, from_record = TransportConfig.to_record, TransportConfig.from_record.__func__

    def recording(self):
        return {**to_record(self), "n_substeps": self.n_substeps}

    def checking(cls, record):
        record = dict(record)
        n = record.pop("n_substeps", None)
        config = from_record(cls, record)
        if n is not None and n != config.n_substeps:
            raise ValueError(f"n_substeps {n} != {config.n_substeps}")
        return config

    monkeypatch.setattr(TransportConfig, "to_record", recording)
    monkeypatch.setattr(TransportConfig, "from_record", classmethod(checking))


def test_records_with_n_substeps_load_and_compare(model, tmp_path, n_substeps_recorded):
    run = _run(tmp_path / "single", model)
    assert json.loads((run / "args.json").read_text())["env_config"]["n_substeps"] == 2
    assert load_run(run).config.n_substeps == 2
    assert _labels([run]) == ["PPO single"]
    # n_substeps follows control_dt: the 0.01 s table (1 substep) still takes the run.
    assert _labels([run], control_dt=0.01) == ["PPO single, trained at dt=0.05"]
