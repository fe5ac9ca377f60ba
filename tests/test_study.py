"""training.study: the commands it runs, its job runner, its time-to-quality reading."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

from cotransport_env.task import SCENARIO_NAMES
from training import study


def _dry(capsys, argv) -> list[str]:
    study.main(["--dry-run", *argv])
    return capsys.readouterr().out.strip().splitlines()


def test_dry_run_lists_every_gain_search_run_and_the_comparison(capsys, tmp_path):
    import json

    lines = _dry(capsys, ["--seeds", "2", "--out", str(tmp_path), "--ablation-seeds", "0"])
    gains = [line for line in lines if "training.gain_search" in line]
    trains = [line for line in lines if "training.train_ppo" in line]
    assert len(gains) == (len(SCENARIO_NAMES) + len(study.PREDICTOR_PRESETS)
                          + len(study.FAILOVER_ROWS))  # fmt: skip
    assert sum("--predictor" in line for line in gains) == len(study.PREDICTOR_PRESETS)
    assert study.FAILOVER_ROWS == ("failure", "hard")  # every preset with robot failures
    for scenario in study.FAILOVER_ROWS:
        (line,) = [g for g in gains if f"--scenario {scenario} --failover" in g]
        assert f"tuned_gains_failover_{scenario}.json" in line
    assert all(f"--out {tmp_path / 'configs'}/tuned_gains" in line for line in gains)
    pairs = [(s, m) for s in study.TRAIN_SCENARIOS for m in study.MODES
             if s in study.MODE_PRESETS[m]]  # fmt: skip
    assert len(pairs) == 2 * len(SCENARIO_NAMES) + 2  # single, residual everywhere; MAPPO twice
    assert len(trains) == 2 * len(pairs)
    for scenario, mode in pairs:
        for seed in (0, 1):  # trained in a staging folder beside its place
            folder = tmp_path / "models" / scenario / mode / f".seed{seed}.incomplete"
            (line,) = [t for t in trains if f"--out {folder} " in t]
            # Where the preset's learners start and what they observe, and the residual's base.
            from training.evaluation.study.jobs import PRESET_CONFIG, PRESET_START

            kwargs = {
                **PRESET_START.get(scenario, {}),
                **study.PRESET_OBSERVATION.get(scenario, {}),
            }
            if kwargs:
                assert f"--env-kwargs {json.dumps(kwargs, sort_keys=True)}" in line
            else:
                assert "--env-kwargs" not in line
            own = PRESET_CONFIG.get((scenario, mode))
            assert ("--config" in line) == (own is not None)
            if own is not None:
                assert f"--config training/configs/{own} " in line
            predictor = mode == "residual" and scenario in study.PREDICTOR_PRESETS
            failover = mode == "residual" and scenario in study.FAILOVER_PRESETS
            assert ("--predictor" in line) == predictor
            assert ("--failover" in line) == failover
            if mode == "residual":
                kind = "_predictor" if predictor else "_failover" if failover else ""
                assert f"tuned_gains{kind}_{scenario}" in line or (
                    scenario == "nominal" and "tuned_gains.json" in line
                )
    # Seed-major: every (mode, preset) has seed 0 before any has seed 1.
    first_seed1 = next(k for k, line in enumerate(trains) if "--seed 1 " in line)
    assert first_seed1 == len(pairs)
    compare = lines[-1]
    assert "training.compare" in compare and "--scenario all" in compare
    assert f"--gains-dir {tmp_path / 'configs'}" in compare
    groups = [g.split() for g in compare.split(" # ")[0].split("--group ")[1:]]
    assert groups == [[str(tmp_path / "models" / s / m / f"seed{k}") for k in (0, 1)]
                      for s, m in pairs]  # fmt: skip
    assert all(line.startswith("run ") for line in lines)  # nothing there yet


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--ablation-seeds", "-1"], "--ablation-seeds: must be an integer >= 0, got -1"),
        (["--jobs", "1000"], "--jobs 1000: this machine has"),
        (["--modes", "single,ppo"], "--modes: 'single,ppo': give a comma-separated list of"),
        (["--scenarios", "nominal,nominal"], "names one twice"),
        (["--budget-scale", "0"], "--budget-scale: must be a number in (0, 100]"),
        (["--backend", "ray", "--address", "127.0.0.1:1"], "no Ray cluster answers there"),
    ],
)
def test_bad_arguments_are_usage_errors(capsys, tmp_path, argv, message):
    with pytest.raises(SystemExit) as exc:
        study.main([*argv, "--out", str(tmp_path / "s")])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_the_budget_scale_multiplies_the_budget_and_the_evaluation_period(capsys, tmp_path):
    import json

    from training import CONFIG_DIR

    hp = json.loads((CONFIG_DIR / "residual.json").read_text())
    lines = _dry(capsys, ["--modes", "residual", "--scenarios", "hard", "--seeds", "1",
                          "--budget-scale", "0.5", "--skip-gains", "--ablation-seeds", "0",
                          "--out", str(tmp_path)])  # fmt: skip
    (train,) = [line for line in lines if "train_ppo" in line]
    assert f"--total-timesteps {round(hp['total_timesteps'] * 0.5)} " in train
    assert f"--eval-freq {round(hp['eval_freq'] * 0.5)}" in train
    assert "--gains" not in train  # --skip-gains: the checked-in tuned gains, train_ppo's default
    assert not [line for line in lines if "gain_search" in line]


def test_a_pair_of_its_own_budget_trains_for_it_and_the_others_for_their_file(capsys, tmp_path):
    import json

    from training import CONFIG_DIR
    from training.evaluation.study.jobs import PRESET_BUDGET

    (pair, budget), *_ = PRESET_BUDGET.items()
    preset, mode = pair
    other = next(s for s in SCENARIO_NAMES if (s, mode) not in PRESET_BUDGET)
    hp = json.loads((CONFIG_DIR / f"{mode}.json").read_text())
    assert budget != hp["total_timesteps"]
    for scale in (1.0, 0.5):
        lines = _dry(capsys, ["--modes", mode, "--scenarios", f"{preset},{other}", "--seeds",
                              "1", "--budget-scale", str(scale), "--skip-gains",
                              "--ablation-seeds", "0", "--out", str(tmp_path)])  # fmt: skip
        own, plain = (next(line for line in lines if "train_ppo" in line and f"--scenario {s} " in line)
                      for s in (preset, other))  # fmt: skip
        assert f"--total-timesteps {round(budget * scale)}" in own
        if scale == 1.0:
            assert "--total-timesteps" not in plain  # the config file's budget
        else:
            assert f"--total-timesteps {round(hp['total_timesteps'] * scale)}" in plain
    # the job expects what train_ppo will record, so a finished run of it is kept
    from training.evaluation.study.jobs import Layout, train_job

    job = train_job(tmp_path / "models", Layout.of(tmp_path), preset, mode, 0, 1.0, True)
    assert job.expect["hyperparameters"]["total_timesteps"] == budget


def test_time_to_quality_is_the_first_evaluation_at_the_target(tmp_path):
    (tmp_path / "eval_log.csv").write_text(
        "env_steps,mean_return,wall_seconds,mean_tracking_error\n"
        "100,-9,10.0,0.5\n200,-5,20.0,0.04\n300,-3,30.0,0.01\n400,-4,40.0,0.03\n"
    )
    assert study.time_to_quality(tmp_path, 0.03) == (30.0, 300.0)
    assert study.time_to_quality(tmp_path, 0.04) == (20.0, 200.0)
    assert study.time_to_quality(tmp_path, 0.001) == (math.inf, math.inf)
    (tmp_path / "eval_log.csv").write_text("timesteps,mean_return\n100,-9\n")
    with pytest.raises(ValueError, match="wall_seconds"):
        study.time_to_quality(tmp_path, 0.03)


def test_strip_run_keeps_the_data_files_only(tmp_path):
    for name in ("args.json", "eval_log.csv", "policy_best.npz", "best_model.zip", "stats.pkl"):
        (tmp_path / name).write_text("x")
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "c.zip").write_text("x")
    study.strip_run(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "args.json", "eval_log.csv", "policy_best.npz"
    ]  # fmt: skip


def test_the_ablation_trains_without_the_options_and_compares_on_the_preset(capsys, tmp_path):
    lines = _dry(capsys, ["--ablation-seeds", "2", "--seeds", "3", "--out", str(tmp_path),
                          "--skip-gains"])  # fmt: skip
    presets = list(study.PRESET_OBSERVATION)
    trains = [line for line in lines if "training.train_ppo" in line and "scratch" in line]
    compares = [
        line for line in lines if "training.compare" in line and "--scenario all" not in line
    ]
    assert len(trains) == 2 * len(presets) * len(study.ABLATION_MODES)
    assert len(compares) == len(presets)
    # Without the options, so the residual on the plain QP (the predictor needs them).
    assert not any("--env-kwargs" in t or "--predictor" in t for t in trains)
    for preset, line in zip(presets, compares, strict=True):
        assert f"--scenario {preset} " in line
        groups = [g.split() for g in line.split(" # ")[0].split("--group ")[1:]]
        want = []
        for mode in study.ABLATION_MODES:
            want.append([str(tmp_path / "scratch" / "ablation" / preset / mode / f"seed{k}")
                         for k in (0, 1)])  # fmt: skip
            want.append([str(tmp_path / "models" / preset / mode / f"seed{k}") for k in (0, 1)])
        assert groups == want


def test_the_shipped_study_keeps_the_ablation_runs_in_the_repository():
    """Without ``--out`` the ablation trains into ``training/models/ablation`` (checked in, its
    data files not ignored by git, its zips and pickles ignored), so a fresh clone resumes the
    study without training it again."""
    import subprocess

    from training import MODELS_DIR
    from training.evaluation.study.jobs import Layout, ablation_jobs

    layout = Layout.of(None)
    trains, _ = ablation_jobs(layout, 1, study.ABLATION_MODES, ["noisy"], 1, 1.0, True, None)
    assert [job.output for job in trains] == [
        MODELS_DIR / "ablation" / "noisy" / mode / "seed0" for mode in study.ABLATION_MODES
    ]
    repo = MODELS_DIR.parent.parent
    run = Path("training/models/ablation/noisy/single/seed0")
    kept = ["args.json", "policy_best.npz", "normalization_best.npz", "eval_log.csv"]
    ignored = ["best_model.zip", "vecnormalize_best.pkl", "checkpoints/rl_model_1_steps.zip"]
    for name in kept + ignored:
        out = subprocess.run(["git", "check-ignore", "-q", str(run / name)], cwd=repo,
                             check=False)  # fmt: skip
        assert out.returncode == (0 if name in ignored else 1), name


def test_the_ablation_comparisons_wait_for_and_read_the_baselines_gains(tmp_path):
    from training.evaluation.study.jobs import Layout, ablation_jobs

    layout = Layout.of(tmp_path)
    _, compares = ablation_jobs(layout, 2, study.ABLATION_MODES, study.TRAIN_SCENARIOS, 2, 1.0,
                                False, None)  # fmt: skip
    by_preset = {job.key.split("/")[-1]: job for job in compares}
    for preset, job in by_preset.items():
        kinds = [""] + [k for k, where in (("predictor", study.PREDICTOR_PRESETS),
                                            ("failover", study.FAILOVER_ROWS)) if preset in where]  # fmt: skip
        want = {f"gains-{k}/{preset}" if k else f"gains/{preset}" for k in kinds}
        assert {d for d in job.deps if d.startswith("gains")} == want, preset
        assert {p.name for p in job.reads} == {
            f"tuned_gains{f'_{k}' if k else ''}_{preset}.json" for k in kinds
        }, preset
    assert study.FAILOVER_ROWS == ("failure", "hard")
    assert "gains-failover/failure" in by_preset["failure"].deps
    assert {"gains-predictor/hard", "gains-failover/hard"} <= set(by_preset["hard"].deps)


def test_goals_are_read_off_the_results(tmp_path):
    import csv

    cols = ["scenario", "policy", "mean_tracking_error", "rel_diff_to_tuned_qp",
            "rel_diff_to_tuned_qp_ci_low", "rel_diff_to_tuned_qp_ci_high",
            "diff_to_tuned_qp_ci_high", "episodes_lost", "episodes"]  # fmt: skip
    rows = []
    for scenario in ("nominal", *study.GOAL_SCENARIOS):
        qp_lost = 2 if scenario == "failure" else 0
        rows.append([scenario, "QP, tuned gains (k_v=1)", 0.10, 0, 0, 0, 0, qp_lost, 100])
        rows.append([scenario, "zero", 0.01, -0.9, -0.95, -0.85, -0.05, 0, 100])  # not learned
        # 35% below with the CI below zero (met) on mismatch, failure (lost: 2 + 2% of 100),
        # noisy (one more lost: not met) and delayed (the predictor is better: not met);
        # elsewhere 20% below, or the CI across 0.
        rel, high = {"mismatch": (-0.35, -0.01), "noisy": (-0.35, -0.01),
                     "failure": (-0.35, -0.01), "delayed": (-0.35, -0.01),
                     "hard": (-0.4, 0.002)}.get(scenario, (-0.2, -0.01))  # fmt: skip
        lost = {"failure": 4, "noisy": 3}.get(scenario, 0)
        rows.append([scenario, "PPO single", 0.1 * (1 + rel), rel, rel - 0.05, rel + 0.05, high,
                     lost, 100])  # fmt: skip
        rows.append([scenario, "MAPPO", 0.1 * (1 + rel) * 1.6, 0, 0, 0, 0, 0, 100])
        if scenario in ("delayed", "hard"):
            pred = 0.06 if scenario == "delayed" else 0.2
            rows.append([scenario, "QP + predictor, tuned (delay=1)", pred, -0.4, -0.5, -0.3,
                         -0.01, 0, 100])  # fmt: skip
        if scenario in ("failure", "hard"):  # above PPO single's 0.065 and 0.06
            rows.append([scenario, "QP + failover, tuned (k_v=1)", 0.07, -0.3, -0.4, -0.2,
                         -0.01, 0, 100])  # fmt: skip

    def write(rows):
        with open(tmp_path / "results.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            w.writerows(rows)

    write(rows)
    goals = {g["goal"].split(":")[0] + (" " + g["policy"] if g["goal"].startswith("nominal") else ""): g["met"]
             for g in study.goal_rows(tmp_path)}  # fmt: skip
    assert goals == {"mismatch": "yes", "noisy": "no", "delayed": "no", "disturbed": "no",
                     "failure": "yes", "hard": "no", "nominal PPO single": "yes",
                     "nominal MAPPO": "no"}  # fmt: skip
    by_scenario = {g["goal"].split(":")[0]: g for g in study.goal_rows(tmp_path)}
    assert "below the QP + predictor" in by_scenario["delayed"]["goal"]
    assert "QP + predictor 0.06" in by_scenario["delayed"]["value"]
    assert "below the QP + failover" in by_scenario["failure"]["goal"]
    assert "QP + failover 0.07" in by_scenario["failure"]["value"]
    # a QP + failover below the best learned row: not met
    write([r if not r[1].startswith("QP + failover") else [*r[:2], 0.05, *r[3:]] for r in rows])
    by_scenario = {g["goal"].split(":")[0]: g for g in study.goal_rows(tmp_path)}
    assert by_scenario["failure"]["met"] == "no" and by_scenario["mismatch"]["met"] == "yes"
    # a nominal row labelled with what its run changed is still that mode's row; one trained
    # on another preset is not, and two of one mode are an error naming them
    named = [
        r
        if r[:2] != ["nominal", "PPO single"]
        else ["nominal", "PPO single, 64 of 128 copies in 2 s episodes", *r[2:]]
        for r in rows
    ]
    named.append(["nominal", "PPO single, trained on scenario=hard", 0.01, 0, 0, 0, 0, 0, 100])
    write(named)
    nominal = [g for g in study.goal_rows(tmp_path) if g["goal"].startswith("nominal")]
    assert [(g["policy"], g["met"]) for g in nominal] == [
        ("PPO single, 64 of 128 copies in 2 s episodes", "yes"),
        ("MAPPO", "no"),
    ]
    write([*named, ["nominal", "PPO single, observing last 2 actions", 0.1, 0, 0, 0, 0, 0, 100]])
    with pytest.raises(ValueError, match=r"2 nominal rows of PPO single trained on nominal, expected one: \['PPO single, 64 of 128"):  # fmt: skip
        study.goal_rows(tmp_path)
    with pytest.raises(ValueError, match=r"results\.csv is missing"):
        study.goal_rows(tmp_path / "none")


def test_the_plateau_is_the_last_quarters_gain(tmp_path):
    # 8 evaluations up to 800 env-steps: the last quarter is after 600.
    errors = [0.5, 0.2, 0.1, 0.08, 0.07, 0.07, 0.069, 0.0686]
    lines = ["env_steps,mean_return,wall_seconds,mean_tracking_error"]
    lines += [f"{100 * (k + 1)},-1,{k + 1}.0,{e}" for k, e in enumerate(errors)]
    (tmp_path / "eval_log.csv").write_text("\n".join(lines) + "\n")
    assert study.last_quarter_gain(tmp_path) == pytest.approx((0.07 - 0.0686) / 0.07)
    assert study.last_quarter_gain(tmp_path) < study.PLATEAU_GAIN  # a plateau
    errors[-1] = 0.05  # still improving: 29% in the last quarter
    lines[-1] = f"800,-1,8.0,{errors[-1]}"
    (tmp_path / "eval_log.csv").write_text("\n".join(lines) + "\n")
    assert study.last_quarter_gain(tmp_path) == pytest.approx((0.07 - 0.05) / 0.07)


def test_the_overview_has_one_row_per_mode_and_training_preset(tmp_path):
    import csv

    cols = ["scenario", "policy", "mean_tracking_error", "rel_diff_to_tuned_qp",
            "episodes_lost", "episodes"]  # fmt: skip
    rows = [
        ["nominal", "QP, tuned gains (k_v=1)", 0.01, "", 0, 25],
        ["nominal", "PPO single", 0.02, 1.0, 0, 125],
        ["nominal", "PPO single, trained on scenario=hard", 0.04, 3.0, 5, 125],
        ["hard", "QP, tuned gains (k_v=2)", 0.5, "", 3, 25],
        ["hard", "PPO single, trained on scenario=nominal", 0.6, 0.2, 10, 125],
        ["hard", "PPO single", 0.25, -0.5, 0, 125],
        # a run trained from another start: the suite's start here, its label says so
        [
            "nominal",
            "PPO single, trained on scenario=hard, trained with start=ring (here random)",
            0.05,
            4.0,
            0,
            125,
        ],
        ["hard", "PPO single, trained with start=ring (here random)", 0.3, -0.4, 1, 125],
    ]
    with open(tmp_path / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        w.writerows(rows)
    table = {r["policy"]: r for r in study.overview_rows(tmp_path)}
    ring = "PPO single, trained on hard, trained with start=ring (here random)"
    assert list(table) == ["QP, tuned gains (per scenario)", "PPO single, trained on nominal",
                           "PPO single, trained on hard", ring]  # fmt: skip
    assert table[ring]["nominal"] == "0.0500 (+400%)"
    assert table[ring]["hard"] == "0.3000 (-40%), 1/125 lost"  # one row, both cells
    assert table["QP, tuned gains (per scenario)"]["hard"] == "0.5000, 3/25 lost"
    assert table["PPO single, trained on nominal"]["nominal"] == "0.0200 (+100%)"
    assert table["PPO single, trained on nominal"]["hard"] == "0.6000 (+20%), 10/125 lost"
    assert table["PPO single, trained on hard"]["hard"] == "0.2500 (-50%)"


# --------------------------------------------------------------------- the study, run for real
TINY = ["--scenarios", "nominal", "--modes", "single", "--seeds", "2", "--budget-scale", "0.002",
        "--skip-gains", "--ablation-seeds", "0", "--episodes", "2", "--no-plots"]  # fmt: skip


def _files(folder):
    return {p.relative_to(folder).as_posix(): p.stat().st_mtime_ns
            for p in sorted(folder.rglob("*")) if p.is_file()}  # fmt: skip


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Two short training runs and one comparison on the local pool."""
    root = tmp_path_factory.mktemp("study") / "local"
    summary = study.main([*TINY, "--out", str(root)])
    return root, summary


def test_a_tiny_study_runs_end_to_end_and_a_second_invocation_does_nothing(tiny, capsys):
    import csv

    root, summary = tiny
    assert summary["counts"] == {"done": 3}
    jobs = summary["jobs"]
    assert {k: v["status"] for k, v in jobs.items()} == {
        "train/nominal/single/seed0": "done", "train/nominal/single/seed1": "done",
        "compare": "done"}  # fmt: skip
    assert all(v["where"] == "local" and v["wall_seconds"] > 0 for v in jobs.values())
    single = root / "models" / "nominal" / "single"
    assert sorted(p.name for p in single.iterdir()) == ["seed0", "seed1"]  # no staging left
    for k in (0, 1):  # data files only, in place
        names = {p.name for p in (single / f"seed{k}").iterdir()}
        assert {"args.json", "policy_best.npz", "train_summary.json"} <= names
        assert not [n for n in names if n.endswith((".zip", ".pkl"))]
    with open(root / "results" / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    learned = [r for r in rows if r["policy"].startswith("PPO single")]
    assert len(learned) == 7 and all(r["seeds"] == "2" for r in learned)  # every scenario
    assert (root / "results" / "time_to_quality.md").is_file()
    before = _files(root)
    again = study.main([*TINY, "--out", str(root)])
    assert again["counts"] == {"kept": 3}
    after = _files(root)
    assert {k: v for k, v in after.items() if "study_summary" not in k} == {
        k: v for k, v in before.items() if "study_summary" not in k}  # fmt: skip
    # the kept runs keep their wall times
    assert (
        again["jobs"]["train/nominal/single/seed0"]["wall_seconds"]
        == jobs["train/nominal/single/seed0"]["wall_seconds"]
    )
    # a changed input is stale: another budget redoes the runs (shown by --dry-run)
    capsys.readouterr()
    lines = _dry(capsys, [*[a if a != "0.002" else "0.003" for a in TINY], "--out", str(root)])
    assert [line.split()[0] for line in lines] == ["run", "run", "run"]
    assert "hyperparameters differs" in lines[0]


def test_a_column_added_to_the_comparison_redoes_it_and_keeps_the_runs(tiny, capsys, monkeypatch):
    """The comparison's table has another column when compare.COLUMNS grows: the study's
    fingerprint of a comparison holds its columns, so it is stale, the runs are not."""
    from training.evaluation.study import jobs

    root, _ = tiny
    capsys.readouterr()
    lines = _dry(capsys, [*TINY, "--out", str(root)])
    assert [line.split()[0] for line in lines] == ["keep", "keep", "keep"]
    monkeypatch.setattr(jobs, "COMPARE_COLUMNS", [*jobs.COMPARE_COLUMNS, "another_metric"])
    lines = _dry(capsys, [*TINY, "--out", str(root)])
    assert [line.split()[0] for line in lines] == ["keep", "keep", "run"]
    assert "what it reads changed" in lines[2]


def test_a_run_replaced_outside_the_study_is_kept_with_its_own_time(tiny, tmp_path):
    """A kept run's time in the summary is its job's, unless the run is no longer the one the
    job trained (its recorded training time differs): then the run's own time, so marked."""
    import json
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(tiny[0], root)
    first = json.loads((root / "results" / "study_summary.json").read_text())["jobs"]
    run = root / "models" / "nominal" / "single" / "seed0"
    record = json.loads((run / "train_summary.json").read_text())
    assert first["train/nominal/single/seed0"]["run_seconds"] == record["wall_seconds"]
    record["wall_seconds"] = 1234.5  # the same run, trained again by hand
    (run / "train_summary.json").write_text(json.dumps(record))
    summary = study.main([*TINY, "--out", str(root)])
    jobs = summary["jobs"]
    replaced, other = jobs["train/nominal/single/seed0"], jobs["train/nominal/single/seed1"]
    assert replaced["status"] == "kept" and replaced["wall_seconds"] == 1234.5
    # the study's job time sums what every job took, the replaced run's own time included
    # (this invocation, which kept everything, took next to nothing: its wall_seconds)
    walls = [j["wall_seconds"] for j in jobs.values()]
    assert summary["job_seconds"]["total"] == pytest.approx(sum(walls), abs=0.2)
    assert summary["job_seconds"]["total"] > 1234.5
    assert summary["job_seconds"]["by_kind"]["train"] > 1234.5
    assert summary["job_seconds"]["untimed"] == []
    assert summary["wall_seconds"] < summary["job_seconds"]["total"]
    assert replaced["where"].startswith("outside the study")
    assert other["wall_seconds"] == first["train/nominal/single/seed1"]["wall_seconds"]
    assert other["where"] == "local"
    # a summary from before the run's time was recorded: a job shorter than its run's training
    # did not train it
    path = root / "results" / "study_summary.json"
    summary = json.loads(path.read_text())
    legacy = summary["jobs"]["train/nominal/single/seed1"]
    del legacy["run_seconds"]
    legacy["wall_seconds"] = 0.001
    path.write_text(json.dumps(summary))
    again = study.main([*TINY, "--out", str(root)])["jobs"]["train/nominal/single/seed1"]
    own = json.loads((root / "models/nominal/single/seed1/train_summary.json").read_text())
    assert again["wall_seconds"] == own["wall_seconds"] > 0.001
    assert again["where"].startswith("outside the study")


def test_job_seconds_sums_the_recorded_times_per_kind_and_names_the_untimed():
    jobs = {"g": {"kind": "gains", "wall_seconds": 2.5}, "t0": {"kind": "train", "wall_seconds": 10},
            "t1": {"kind": "train", "wall_seconds": 4.5}, "c": {"kind": "compare", "wall_seconds": 1.0},
            "nan": {"kind": "train", "wall_seconds": float("nan")},
            "flag": {"kind": "train", "wall_seconds": True}, "none": {"kind": "gains"},
            "text": {"kind": "train", "wall_seconds": "12"}}  # fmt: skip
    assert study.job_seconds(jobs) == {
        "total": 18.0, "by_kind": {"gains": 2.5, "train": 14.5, "compare": 1.0},
        "untimed": ["nan", "flag", "none", "text"]}  # fmt: skip
    assert study.job_seconds({}) == {"total": 0.0, "by_kind": {}, "untimed": []}


def test_the_ray_backend_gives_the_same_runs(tiny, tmp_path):
    """The same study as Ray tasks on a local Ray: the same policy arrays (one torch thread,
    the same seeds; the export stamps differ)."""
    import numpy as np

    pytest.importorskip("ray")  # the rllib extra, which make test installs
    local, _ = tiny
    root = tmp_path / "ray"
    summary = study.main([*TINY, "--backend", "ray", "--num-cpus", "2", "--out", str(root)])
    assert summary["counts"] == {"done": 3} and summary["backend"] == "ray"
    assert all(v["where"].startswith("ray:") for v in summary["jobs"].values())
    for k in (0, 1):
        for name in ("policy_best.npz", "policy_final.npz", "normalization_final.npz"):
            a = np.load(local / "models" / "nominal" / "single" / f"seed{k}" / name)
            b = np.load(root / "models" / "nominal" / "single" / f"seed{k}" / name)
            assert a.files == b.files
            for key in a.files:
                if key != "export_stamp":
                    np.testing.assert_array_equal(a[key], b[key], err_msg=f"seed{k}/{name}:{key}")


def test_a_failed_job_is_retried_once_then_reported_and_what_needs_it_does_not_run(
    tmp_path, monkeypatch, capsys
):
    real = study.train_jobs

    def failing(*args, **kwargs):
        jobs = real(*args, **kwargs)
        jobs[1].argv = ["training.no_such_tool"]  # exits 1 at once
        return jobs

    monkeypatch.setattr(study, "train_jobs", failing)
    root = tmp_path / "s"
    with pytest.raises(RuntimeError) as exc:
        study.main([*TINY, "--budget-scale", "0.0005", "--out", str(root)])
    message = str(exc.value)
    assert "1 job(s) failed twice" in message and "train single nominal seed 1 (exit 1)" in message
    assert "No module named training.no_such_tool" in message
    assert "not run, they need those: compare" in message
    import json

    summary = json.loads((root / "results" / "study_summary.json").read_text())
    jobs = summary["jobs"]
    assert jobs["train/nominal/single/seed1"]["status"] == "failed"
    assert jobs["train/nominal/single/seed1"]["attempts"] == 2
    assert jobs["train/nominal/single/seed0"]["status"] == "done"
    assert jobs["compare"]["status"] == "blocked"
    assert not (root / "results" / "results.csv").exists()  # never a smaller table


@pytest.mark.parametrize(
    ("backend", "signame", "status"),
    [("local", "SIGINT", 130), ("local", "SIGHUP", 143), ("ray", "SIGINT", 130)],
)
def test_ctrl_c_stops_the_study_and_its_jobs_cleanly_and_the_next_run_continues(
    tmp_path, backend, signame, status
):
    import json
    import os
    import signal
    import subprocess
    import time

    if backend == "ray":
        pytest.importorskip("ray")
    root = tmp_path / "s"
    argv = [*TINY, "--budget-scale", "0.05", "--out", str(root)]
    run_argv = [*argv, "--backend", "ray", "--num-cpus", "2"] if backend == "ray" else argv
    env = {**os.environ, "PYTHONPATH": str(study.Path(study.__file__).resolve().parents[3])}
    proc = subprocess.Popen([sys.executable, "-m", "training.study", *run_argv], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip
    staging = root / "models" / "nominal" / "single" / ".seed0.incomplete"
    deadline = time.monotonic() + 120
    while not (staging / "args.json").is_file():  # training has started
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()
        time.sleep(0.2)
    proc.send_signal(getattr(signal, signame))  # the study alone, not its process group
    out = proc.communicate(timeout=120)[0].decode()
    assert proc.returncode == status, out
    assert f"stopped by signal {status - 128}; run the same command again to continue" in out
    summary = json.loads((root / "results" / "study_summary.json").read_text())
    statuses = {k: v["status"] for k, v in summary["jobs"].items()}
    assert statuses["train/nominal/single/seed0"] == "interrupted"
    assert statuses["compare"] in ("pending", "blocked")
    # the jobs ended with the study (they wrote their interrupted summary; nothing runs on)
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(staging) not in ps
    assert json.loads((staging / "train_summary.json").read_text())["interrupted"]
    assert not (root / "models" / "nominal" / "single" / "seed0").exists()  # never installed
    lines = subprocess.run([sys.executable, "-m", "training.study", *argv, "--dry-run"], env=env,
                           capture_output=True, text=True, check=True).stdout.splitlines()  # fmt: skip
    assert [line.split()[0] for line in lines] == ["run", "run", "run"]
    assert "no run yet" in lines[0]  # started again from scratch


def test_a_second_study_on_the_same_root_and_an_out_that_is_a_file_are_refused(tmp_path, capsys):
    import fcntl

    results = tmp_path / "s" / "results"
    results.mkdir(parents=True)
    with open(results / ".study.lock", "a") as held:  # a study running on the root
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(SystemExit) as exc:
            study.main([*TINY, "--out", str(tmp_path / "s")])
        assert exc.value.code == 2
    assert "another study is running on" in capsys.readouterr().err
    assert not (tmp_path / "s" / "models").exists()
    (tmp_path / "afile").write_text("x")
    with pytest.raises(SystemExit) as exc:
        study.main([*TINY, "--out", str(tmp_path / "afile")])
    assert exc.value.code == 2 and "exists and is not a folder" in capsys.readouterr().err


def test_a_pair_of_its_own_config_file_trains_with_it_and_is_kept_when_it_did(tmp_path):
    """PRESET_CONFIG: the job passes the pair's file, expects its hyperparameters (what
    train_ppo records from it, checked like any config), and so does the ablation's job of the
    same pair; the other presets' runs of that mode keep the mode's file."""
    import json

    from training import CONFIG_DIR
    from training.evaluation.study.jobs import PRESET_BUDGET, PRESET_CONFIG, Layout, train_job
    from training.train_ppo import Args, load_hyperparameters

    assert PRESET_CONFIG
    for (preset, mode), name in PRESET_CONFIG.items():
        path = CONFIG_DIR / name
        hp = load_hyperparameters(Args(mode=mode, config=str(path)))  # a valid file of the mode
        plain = json.loads((CONFIG_DIR / f"{mode}.json").read_text())
        assert any(hp[k] != plain.get(k) for k in hp)  # it is not the mode's file again
        for ablation in (False, True):
            job = train_job(tmp_path / "models", Layout.of(tmp_path), preset, mode, 0, 1.0,
                            True, ablation=ablation)  # fmt: skip
            k = job.argv.index("--config")
            assert Path(job.argv[k + 1]).resolve() == path.resolve()
            budget = PRESET_BUDGET.get((preset, mode), hp["total_timesteps"])  # nominal single
            assert job.expect["hyperparameters"] == {**hp, "total_timesteps": budget}
    # the study's other presets of each mode keep the mode's file (residual on nominal)
    kept = 0
    for mode in {mode for _, mode in PRESET_CONFIG}:
        plain = json.loads((CONFIG_DIR / f"{mode}.json").read_text())
        others = [s for s in study.MODE_PRESETS[mode] if (s, mode) not in PRESET_CONFIG]
        kept += len(others)
        for other in others:
            job = train_job(tmp_path / "models", Layout.of(tmp_path), other, mode, 0, 1.0, True)
            assert "--config" not in job.argv
            want = {k: v for k, v in plain.items() if not k.startswith("_")}
            if (other, mode) in PRESET_BUDGET:
                want["total_timesteps"] = PRESET_BUDGET[(other, mode)]
            assert job.expect["hyperparameters"] == want
    assert kept


def test_a_preset_of_its_own_start_trains_from_it(tmp_path):
    """PRESET_START: the preset's runs (every mode) train from its start, and the job expects
    that config, so a finished run from the suite's start is not kept (and one from its own
    start is)."""
    import json

    from cotransport_env import TransportConfig
    from training.evaluation.study.jobs import PRESET_START, Layout, run_staleness, train_job

    assert PRESET_START
    for preset, start in PRESET_START.items():
        for mode in ("single", "residual"):
            job = train_job(tmp_path / "models", Layout.of(tmp_path), preset, mode, 0, 1.0, True)
            cfg = TransportConfig.from_record(job.expect["env_config"])
            assert {k: getattr(cfg, k) for k in start} == start
            assert cfg.scenario == preset
        # the shipped run of the last job (trained from that start) is kept; the same run with
        # a record from the suite's start is not
        import shutil

        from training import MODELS_DIR

        shutil.copytree(MODELS_DIR / preset / mode / "seed0", job.output)
        assert run_staleness(job) is None
        record = json.loads((job.output / "args.json").read_text())
        record["env_config"] = cfg.replace(start="random", start_position_noise=0.1).to_record()
        (job.output / "args.json").write_text(json.dumps(record))
        assert "env_config differs" in run_staleness(job)
