"""What ``training.compare`` does with the runs it is given (issue 10 review, items 2, 3, 4, 18
and the n_substeps record key of 8): a run is played on the suite's config only where that
does not change what its actions, observations or physics mean, and every other difference is
in its row label; no run disappears from the table; a policy is never paired with the
statistics of another export. Issue 12: one table per scenario, the seeds of one policy as one
row (and never two trainings merged), the statistics columns, every error before any work."""

import csv
import functools
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from cotransport_env import TransportConfig
from cotransport_env.config import V0_OVERRIDES
from cotransport_env.task import SCENARIO_NAMES
from training import MODELS_DIR, compare, gains, runs
from training.evaluation import evaluation_suite
from training.policies import load_run
from training.trainers.sb3.checks import LABELS
from training.trainers.sb3.export import export_policy

SINGLE = {"label": "PPO single", "group_name": "single", "seeds_used": []}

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


def _run(folder: Path, model, mode="single", seed=None, hyperparameters=None,
         **config_kwargs) -> Path:  # fmt: skip
    """A run folder (best policy only) whose record says it was trained on ``config_kwargs``
    (with ``seed``: and that seed, as ``train_ppo`` records it)."""
    folder.mkdir(parents=True)
    export_policy(model, None, folder, "best")
    kw = {"gains": GAINS, "residual_scale": 0.3} if mode == "residual" else {}
    if seed is not None:
        kw["args"] = {"mode": mode, "seed": seed, "out": str(folder)}
    config = TransportConfig(**config_kwargs)
    record = runs.make_record(mode=mode, config=config, hyperparameters=hyperparameters,
                              label=LABELS[mode], group_name=mode, seeds_used=[], **kw)  # fmt: skip
    record["run_id"] = f"{seed}-{folder.name}"  # train_ppo stamps a random one per run
    runs.write_record(folder, record)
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
    known = {*compare.MUST_MATCH, *compare.SUITE_SETS, *compare.SCENARIO_SETS, "physics_dt",
             "n_substeps", *compare.BOOKKEEPING, *compare.OWN_OBSERVATION}  # fmt: skip
    assert fields <= known, sorted(fields - known)
    assert not set(compare.MUST_MATCH) & set(compare.SUITE_SETS)
    assert not set(compare.SCENARIO_SETS) & {*compare.MUST_MATCH, *compare.SUITE_SETS}
    assert {"scenario", "contact_gain_scale", "action_delay", "failure_window"} <= set(
        compare.SCENARIO_SETS
    )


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
    for name in (*compare.SHIPPED_RUNS, "extra"):
        (models / name).mkdir(parents=True)
        for file in compare.SHIPPED_FILES:
            (models / name / file).write_text("{}")
    assert compare.shipped_runs(models) == [models / n for n in compare.SHIPPED_RUNS]
    second = compare.SHIPPED_RUNS[1]
    (models / second / "args.json").unlink()
    with pytest.raises(ValueError, match=rf"{second}/args\.json is missing"):
        compare.shipped_runs(models)
    monkeypatch.setattr(compare, "MODELS_DIR", models)
    out = tmp_path / "results"
    err = _refused(capsys, ["--episodes", "1", "--no-plots", "--no-tuned", "--out", str(out)])
    assert str(models / second / "args.json") in err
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
    export_policy(model, vn, run, "best")
    runs.write_record(run, runs.make_record(mode="single", config=TransportConfig(), **SINGLE))
    old_statistics = (run / "normalization_best.npz").read_bytes()
    # Training goes on and exports a new best while a reader is between the two files.
    for _ in range(3):
        vn.step(np.zeros((1, 6), np.float32))
    export_policy(model, vn, run, "best")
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


# ------------------------------------------------ issue 12: scenarios, seeds and statistics
STATISTICS = [
    "iqm_tracking_error", "iqm_tracking_error_ci_low", "iqm_tracking_error_ci_high",
    "diff_to_tuned_qp", "diff_to_tuned_qp_ci_low", "diff_to_tuned_qp_ci_high",
    "rel_diff_to_tuned_qp", "prob_improvement_over_tuned_qp",
    "prob_improvement_over_tuned_qp_ci_low", "prob_improvement_over_tuned_qp_ci_high",
]  # fmt: skip
OLD_COLUMNS = ["mean_tracking_error", "mean_tracking_error_ci95", "steady_tracking_error",
               "p95_tracking_error", "mean_return", "episodes_lost", "episodes"]  # fmt: skip
FAST = ["--no-plots", "--bootstrap-reps", "100"]


def _table(out: Path) -> list[dict]:
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture
def short_suite(monkeypatch):
    """The suite with 2 s episodes (the scenarios other than nominal step in numpy)."""
    monkeypatch.setattr(compare, "evaluation_suite",
                        functools.partial(evaluation_suite, episode_seconds=2.0))  # fmt: skip


def test_one_scenario_writes_every_column_and_the_labels(tmp_path):
    out = tmp_path / "results"
    rows = compare.main(["--scenario", "nominal", "--episodes", "2", *FAST, "--out", str(out)])
    assert (out / "results.csv").read_text().splitlines()[0].split(",") == compare.COLUMNS
    assert {"scenario", "policy", *OLD_COLUMNS, *STATISTICS} <= set(compare.COLUMNS)
    table = _table(out)
    labels = [r["policy"] for r in table]
    assert labels == [r["policy"] for r in rows]
    # The shipped groups in their order (compare.SHIPPED_RUNS: "<preset>/<mode>"), between
    # the QP rows and the zero policy; a group trained on another preset says so.
    shipped = []
    for name in compare.SHIPPED_RUNS:
        preset, mode = name.split("/")
        # The record's label (a residual on the QP + predictor says so) and what the group
        # observes beyond the built-in fields (the hard runs: the preset's options).
        policy = load_run(MODELS_DIR / name / "seed0")
        label = runs.row_label(policy.record) + compare.observing_label(policy.config)
        assert label.startswith(LABELS[mode])
        shipped.append(label if preset == "nominal" else f"{label}, trained on scenario={preset}")
    assert labels[0].startswith("QP, paper gains") and labels[1].startswith("QP, tuned")
    assert labels[2:-1] == shipped and labels[-1] == "zero"
    # each mode's nominal row: its name, or its name and what its run changed ("PPO single, 64
    # of 128 copies in 2 s episodes"), not a row trained on another preset
    own = {l.split(",")[0] for l in labels if ", trained on scenario=" not in l}  # noqa: E741
    assert {"PPO single", "PPO residual"} <= own and ("MAPPO" in own or "PPO multi" in own)
    assert {r["scenario"] for r in table} == {"nominal"}
    by = {r["policy"].split(" (")[0]: r for r in rows}
    for r in rows:
        assert r["episodes"] == 3 * r["seeds"]  # the paper's episode + 2, per seed
        assert r["iqm_tracking_error_ci_low"] <= r["iqm_tracking_error"]
        assert r["iqm_tracking_error"] <= r["iqm_tracking_error_ci_high"]
    tuned = by["QP, tuned gains"]
    assert tuned["diff_to_tuned_qp"] == 0 and tuned["prob_improvement_over_tuned_qp"] == 0.5
    paper = by["QP, paper gains"]  # 100x the tuned QP's error on every episode
    assert paper["diff_to_tuned_qp_ci_low"] > 0 and paper["rel_diff_to_tuned_qp"] > 10
    assert paper["prob_improvement_over_tuned_qp_ci_high"] == 0
    md = (out / "results.md").read_text()
    assert md.count("<!-- ") == 1 and md.count("\n|") == len(rows) + 2
    assert "| reference |" in md and "scenario nominal" in md


def test_every_scenario_gets_its_table_on_the_same_episodes(model, tmp_path, short_suite):
    hard = _run(tmp_path / "hard" / "single", model, scenario="hard", episode_seconds=2.0)
    file = tmp_path / "gains.json"
    file.write_text(json.dumps(GAINS))
    out = tmp_path / "results"
    argv = ["--scenario", "all", "--episodes", "1", "--gains", str(file), "--runs", str(hard)]
    rows = compare.main([*argv, *FAST, "--out", str(out)])
    table = _table(out)
    # Paper and tuned QP, the run, zero; and the QP + predictor where there is a delay, the
    # QP + failover where robots fail.
    delayed = {s for s in SCENARIO_NAMES if TransportConfig(scenario=s).action_delay[1] > 0}
    failing = {s for s in SCENARIO_NAMES if TransportConfig(scenario=s).robot_failure}
    assert delayed == {"delayed", "hard"} and failing == {"failure", "hard"}
    assert [r["scenario"] for r in table] == [
        s for s in SCENARIO_NAMES for _ in range(4 + (s in delayed) + (s in failing))
    ]
    assert [r["policy"].startswith("QP + failover") for r in rows].count(True) == 2
    assert [r["policy"].startswith("QP + predictor") for r in rows].count(True) == 2
    label = {r["scenario"]: r["policy"] for r in rows if r["policy"].startswith("PPO")}
    assert label["nominal"] == "PPO single, trained on scenario=hard"
    assert label["hard"] == "PPO single"
    assert label["noisy"] == "PPO single, trained on scenario=hard"
    paper = {r["scenario"]: r for r in rows if r["policy"].startswith("QP, paper")}
    errors = {s: paper[s]["mean_tracking_error"] for s in SCENARIO_NAMES}
    assert len(set(errors.values())) == len(SCENARIO_NAMES), errors  # each plays its own
    for r in rows:
        assert r["episodes"] == 2 and np.isfinite(r["prob_improvement_over_tuned_qp"])
    md = (out / "results.md").read_text()
    assert md.count("<!-- ") == len(SCENARIO_NAMES)
    for scenario in SCENARIO_NAMES:
        assert f"### Scenario `{scenario}`" in md and f"scenario {scenario})" in md


def test_the_seeds_of_one_policy_are_one_row(model, tmp_path):
    config = _suite_config()
    models = tmp_path / "models"
    for k in (0, 1):
        _run(models / "single" / f"seed{k}", model, seed=k)
    policies = compare.build_policies(config, [models / "single"], 0.05, False, gains=None)
    assert list(policies) == ["QP, paper gains (set 1)", "PPO single", "zero"]
    assert [p.record["args"]["seed"] for p in policies["PPO single"]] == [0, 1]
    # train_ppo's default folders, as one row
    a, b = (_run(tmp_path / "runs" / f"single-{k}", model, seed=k) for k in (3, 4))
    policies = compare.build_policies(config, [], 0.05, False, gains=None, groups=[[a, b]])
    assert "PPO single (single-3, single-4)" in policies
    # The table pools both seeds: twice the episodes; the same weights in both seeds give
    # the numbers of one seed alone.
    alone = _run(tmp_path / "alone", model)
    out = tmp_path / "results"
    argv = ["--runs", str(models / "single"), "--runs", str(alone), "--group", str(a), str(b)]
    rows = compare.main([*argv, "--episodes", "1", "--no-tuned", "--bootstrap-reps", "100",
                         "--out", str(out)])  # fmt: skip
    by = {r["policy"]: r for r in rows}
    group, single = by["PPO single"], by["PPO single (alone)"]
    assert (group["seeds"], group["episodes"], group["training_seeds"]) == (2, 4, "0 1")
    assert (single["seeds"], single["episodes"], single["training_seeds"]) == (1, 2, "")
    assert by["PPO single (single-3, single-4)"]["training_seeds"] == "3 4"
    for column in ("mean_tracking_error", "iqm_tracking_error", "p95_tracking_error"):
        assert group[column] == pytest.approx(single[column], rel=1e-12)
    assert np.isnan(group["diff_to_tuned_qp"])  # --no-tuned: nothing to compare with
    assert "| 2 |" in (out / "results.md").read_text()
    for name in ("tracking_error_paper", "trajectories_paper", "performance_profile"):
        assert (out / f"{name}.png").stat().st_size > 1000


def _seed_group(tmp_path, model, second: dict) -> Path:
    folder = tmp_path / "single"
    _run(folder / "seed0", model, seed=0, hyperparameters={"learning_rate": 3e-4})
    kw = {"seed": 1, "hyperparameters": {"learning_rate": 3e-4}, **second}
    _run(folder / "seed1", model, **kw)
    return folder


@pytest.mark.parametrize(
    ("second", "fragments"),
    [
        ({"hyperparameters": {"learning_rate": 1e-3}},
         ["hyperparameters.learning_rate (0.0003 vs 0.001)", "not only in the seed"]),
        ({"tracking_tolerance": 0.0}, ["env_config.tracking_tolerance (0.1 vs 0)"]),
        ({"mode": "residual"}, ["mode (single vs residual)"]),
        ({"seed": 0}, ["seed 0 twice"]),
        ({"seed": None}, ["records no training seed"]),
    ],
)  # fmt: skip
def test_a_group_of_runs_that_differ_in_more_than_the_seed_is_refused(
    model, tmp_path, capsys, second, fragments
):
    folder = _seed_group(tmp_path, model, second)
    out = tmp_path / "results"
    argv = ["--runs", str(folder), "--episodes", "1", "--no-tuned", *FAST, "--out", str(out)]
    err = _refused(capsys, argv)
    assert f"run group {folder}" in err
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    assert not out.exists()
    if "hyperparameters" in second:  # named one by one they are two rows: nothing merged
        assert _labels([folder / "seed0", folder / "seed1"]) == [
            "PPO single (seed0)", "PPO single (seed1)"
        ]  # fmt: skip


def test_a_group_that_mixes_a_stopped_run_with_finished_ones_is_refused(model, tmp_path):
    folder = _seed_group(tmp_path, model, {})
    for k, stopped in enumerate((False, True)):
        summary = {"env_steps": 100, "interrupted": stopped}
        (folder / f"seed{k}" / "train_summary.json").write_text(json.dumps(summary))
    with pytest.raises(ValueError, match=r"train_summary\.json\.interrupted \(False vs True\)"):
        _labels([folder])
    (folder / "seed1" / "train_summary.json").write_text(json.dumps({"interrupted": False}))
    assert _labels([folder]) == ["PPO single"]


def test_an_interrupted_or_diverged_run_is_marked_in_its_row_label(model, tmp_path):
    """A run stopped by a signal or by divergence read as an ordinary row; its label says so,
    and a group does not mix a diverged run with finished ones."""
    folder = _seed_group(tmp_path, model, {})
    summaries = {"interrupted": {"interrupted": True, "signal": "SIGTERM"},
                 "diverged": {"interrupted": False, "diverged": True}}  # fmt: skip
    for how, summary in summaries.items():
        for k in (0, 1):
            (folder / f"seed{k}" / "train_summary.json").write_text(json.dumps(summary))
        assert _labels([folder]) == [f"PPO single, {how}"]
        assert _labels([folder / "seed0"]) == [f"PPO single (seed0), {how}"]
    (folder / "seed0" / "train_summary.json").write_text(json.dumps({"interrupted": False}))
    with pytest.raises(ValueError, match=r"train_summary\.json\.diverged \(False vs True\)"):
        _labels([folder])


def test_a_run_in_two_rows_or_a_folder_that_is_both_is_refused(model, tmp_path, capsys):
    folder = _seed_group(tmp_path, model, {})
    out = tmp_path / "results"
    argv = ["--episodes", "1", "--no-tuned", *FAST, "--out", str(out)]
    err = _refused(capsys, ["--runs", str(folder), "--group", str(folder / "seed1"), *argv])
    assert "given twice" in err and str(folder / "seed1") in err
    runs.write_record(folder, json.loads((folder / "seed0" / "args.json").read_text()))
    err = _refused(capsys, ["--runs", str(folder), *argv])
    assert "holds both a run (args.json) and seed runs (seed0/...)" in err
    assert not out.exists()


@pytest.mark.parametrize(
    ("argv", "fragments"),
    [
        (["--scenario", "windy"], ["--scenario", "windy", *SCENARIO_NAMES, "all"]),
        (["--episodes", "0"], ["--episodes", "must be an integer >= 1, got 0"]),
        (["--seed-base", "-1"], ["--seed-base", "integer >= 0"]),
        (["--seed-base", "1999999"], ["gain search", "2000000"]),
        (["--bootstrap-reps", "0"], ["--bootstrap-reps"]),
        (["--group"], ["--group", "expected at least one argument"]),
    ],
)
def test_bad_arguments_are_usage_errors_before_anything_runs(tmp_path, capsys, argv, fragments):
    out = tmp_path / "results"
    err = _refused(capsys, [*argv, "--runs", "--no-plots", "--out", str(out)])
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    assert not out.exists()


def test_missing_tuned_gains_for_a_scenario_are_an_error_naming_the_file(tmp_path, capsys,
                                                                           monkeypatch):  # fmt: skip
    # Never the paper's gains instead: the error names the file and how to make it.
    monkeypatch.setattr(gains, "CONFIG_DIR", tmp_path / "configs")
    out = tmp_path / "results"
    for scenario, name in [("mismatch", "tuned_gains_mismatch.json"), ("all", "tuned_gains.json")]:
        err = _refused(capsys, ["--scenario", scenario, "--runs", "--no-plots", "--out", str(out)])
        assert str(tmp_path / "configs" / name) in err
        assert "training.gain_search" in err and "--no-tuned" in err
    assert not out.exists()


def test_scenario_labels_say_what_the_scenario_does_not(model, tmp_path):
    hard = _run(tmp_path / "hard" / "single", model, scenario="hard")
    assert _labels([hard]) == ["PPO single, trained on scenario=hard"]  # its knobs: implied
    noise = _run(tmp_path / "noise" / "single", model, position_noise=0.05)
    assert _labels([noise]) == ["PPO single, trained with position_noise=0.05 (here 0)"]
    own = _run(tmp_path / "own" / "single", model, scenario="noisy", position_noise=0.05)
    assert _labels([own]) == [
        "PPO single, trained on scenario=noisy, trained with position_noise=0.05 (here 0)"
    ]
    # Knobs set off the run's own scenario are named, even where the suite has the same value
    # (a hard run without failures and delay on the nominal suite read "scenario=hard" alone).
    odd = _run(tmp_path / "odd" / "single", model, scenario="hard", robot_failure=False,
               action_delay=(0, 0))  # fmt: skip
    assert _labels([odd]) == ["PPO single, trained on scenario=hard, its scenario hard trained "
                              "with action_delay=[0, 0], robot_failure=False"]  # fmt: skip
    # A nominal run on the mismatch suite: more substeps there (its stiffest contact), fine.
    nominal = _run(tmp_path / "nominal" / "single", model)
    mismatch = evaluation_suite(n_random=1, scenario="mismatch").groups["random"][0]
    assert mismatch.n_substeps != _suite_config().n_substeps
    policies = compare.build_policies(mismatch, [nominal], 0.05, False, gains=None)
    assert "PPO single, trained on scenario=nominal" in policies
    explicit = _run(tmp_path / "explicit" / "single", model, physics_dt=0.025)
    with pytest.raises(ValueError, match=r"physics_dt=0\.025, the suite has physics_dt=None"):
        compare.build_policies(mismatch, [explicit], 0.05, False, gains=None)


def test_the_default_table_finds_seed_folders_of_the_shipped_modes(tmp_path):
    models = tmp_path / "models"
    first, second, *rest = compare.SHIPPED_RUNS
    layout = {first: ["seed0", "seed1", "seed10", "seed2"], second: [""]}
    layout.update({name: ["seed0"] for name in rest})
    for mode, seeds in layout.items():
        for seed in seeds:
            (models / mode / seed).mkdir(parents=True)
            for file in compare.SHIPPED_FILES:
                (models / mode / seed / file).write_text("{}")
    assert compare.shipped_runs(models) == [models / n for n in compare.SHIPPED_RUNS]
    seeds = compare.seed_folders(models / first)
    assert [p.name for p in seeds] == ["seed0", "seed1", "seed2", "seed10"]
    assert compare.run_group(models / first).runs == seeds
    assert compare.run_group(models / second).runs == [models / second]
    (models / first / "seed2" / "policy_best.npz").unlink()
    with pytest.raises(ValueError, match=rf"{first}/seed2/policy_best\.npz is missing"):
        compare.shipped_runs(models)


def test_a_suite_on_the_episodes_a_run_was_evaluated_or_selected_on_is_refused(tmp_path, capsys):
    """The shipped seed 0's training-time evaluations (EVAL_ENV_SEED + 0 + k) chose its
    policy_best: a suite on them is refused naming the range and the row; so are the training
    envs' first episodes (seed + k). Old records (no seeds_used) get theirs from the seed and
    the hyperparameters."""
    from training.evaluation import EVAL_ENV_SEED

    shipped = compare.MODELS_DIR / "nominal" / "single"
    record = runs.read_record(shipped / "seed0")
    n_eval = record["hyperparameters"]["n_eval_episodes"]
    assert [EVAL_ENV_SEED, EVAL_ENV_SEED + n_eval] in runs.seeds_used(record)
    out = tmp_path / "results"
    argv = ["--runs", str(shipped), "--no-tuned", "--no-plots", "--out", str(out)]
    err = _refused(capsys, [*argv, "--seed-base", str(EVAL_ENV_SEED - 1), "--episodes", "8"])
    assert f"reach into seeds {EVAL_ENV_SEED}..{EVAL_ENV_SEED + n_eval - 1}" in err, err
    # the edge: the paper's seed is seed_base, the random ones seed_base + 1 .. + episodes
    err = _refused(capsys, [*argv, "--seed-base", str(EVAL_ENV_SEED - 8), "--episodes", "8"])
    assert f"the suite's seeds {EVAL_ENV_SEED - 8}..{EVAL_ENV_SEED} reach into" in err, err
    assert "row 'PPO single" in err and "seed 0" in err
    err = _refused(capsys, [*argv, "--seed-base", "2", "--episodes", "1"])
    assert "reach into seeds" in err and "seed 0" in err  # seed 0's copies start at seeds 0..
    assert not out.exists()
    new = runs.make_record(
        mode="single", config=TransportConfig(), **{**SINGLE, "seeds_used": [[5, 9]]}
    )
    assert runs.seeds_used(new) == [[5, 9]]
    with pytest.raises(ValueError, match="seed ranges"):
        runs.make_record(
            mode="single", config=TransportConfig(), **{**SINGLE, "seeds_used": [[9, 5]]}
        )


def test_a_sigterm_during_a_comparison_leaves_the_previous_results_and_no_staging(tmp_path):
    """The study forwards SIGTERM to a running comparison: it ends with 143, its staging folder
    removed, --out as it was."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "res"
    out.mkdir()
    (out / "results.md").write_text("previous\n")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(
        [sys.executable, "-m", "training.compare", "--runs", "--no-tuned", "--no-plots",
         "--episodes", "5000", "--scenario", "all", "--out", str(out)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".res.compare-*")):  # the suite has started
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "keeps its previous tables and plots" in err and "Traceback" not in err
    assert not list(tmp_path.glob(".res.compare-*"))
    assert [p.name for p in out.iterdir()] == ["results.md"]
    assert (out / "results.md").read_text() == "previous\n"
