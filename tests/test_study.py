"""training.study: the commands it runs, its job runner, its time-to-quality reading."""

from __future__ import annotations

import math
import sys

import pytest

from cotransport_env.task import SCENARIO_NAMES
from training import study


def test_dry_run_lists_every_gain_search_run_and_the_comparison(capsys, tmp_path):
    study.main(["--dry-run", "--seeds", "2", "--models", str(tmp_path), "--out", str(tmp_path),
                "--per-preset-seeds", "0"])  # fmt: skip
    lines = capsys.readouterr().out.strip().splitlines()
    gains = [line for line in lines if "training.gain_search" in line]
    trains = [line for line in lines if "training.train_ppo" in line]
    assert len(gains) == len(SCENARIO_NAMES)
    assert len(trains) == 2 * len(study.MODES) * len(study.TRAIN_SCENARIOS)
    for mode in study.MODES:
        for scenario in study.TRAIN_SCENARIOS:
            for seed in (0, 1):
                folder = tmp_path / scenario / mode / f"seed{seed}"
                assert sum(f"--out {folder} " in line for line in trains) == 1
    # Seed-major: every (mode, preset) has seed 0 before any has seed 1.
    first_seed1 = next(k for k, line in enumerate(trains) if "--seed 1 " in line)
    assert first_seed1 == len(study.MODES) * len(study.TRAIN_SCENARIOS)
    compare = lines[-1]
    assert "training.compare" in compare and "--scenario all" in compare
    groups = compare.split("--runs ")[1].split()
    assert groups == [str(tmp_path / s / m) for s in study.TRAIN_SCENARIOS for m in study.MODES]


def test_a_failing_job_stops_the_study_naming_it_and_its_log(tmp_path):
    ok = study.Job("ok", [sys.executable, "-c", "print('fine')"], tmp_path / "ok.log")
    bad = study.Job("bad", [sys.executable, "-c", "import sys; print('boom'); sys.exit(3)"],
                    tmp_path / "bad.log")  # fmt: skip
    never = study.Job("never", [sys.executable, "-c", "print('x')"], tmp_path / "never.log")
    with pytest.raises(RuntimeError, match=r"bad failed with exit status 3(.|\n)*boom"):
        study.run_jobs([ok, bad, never], 1, {})
    assert (tmp_path / "ok.log").read_text().strip() == "fine"
    assert not (tmp_path / "never.log").exists()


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


def test_the_per_preset_step_trains_each_other_scenario_and_compares_on_it(capsys, tmp_path):
    study.main(
        [
            "--dry-run",
            "--steps",
            "per-preset",
            "--per-preset-seeds",
            "2",
            "--models",
            str(tmp_path / "m"),
            "--scratch",
            str(tmp_path / "s"),
            "--out",
            str(tmp_path),
        ]
    )
    lines = capsys.readouterr().out.strip().splitlines()
    presets = [s for s in SCENARIO_NAMES if s not in study.TRAIN_SCENARIOS]
    trains = [line for line in lines if "training.train_ppo" in line]
    compares = [line for line in lines if "training.compare" in line]
    assert len(trains) == 2 * len(presets) and len(compares) == len(presets)
    assert not [line for line in lines if "gain_search" in line]
    for preset, line in zip(presets, compares, strict=True):
        assert f"--scenario {preset} " in line
        groups = line.split("--runs ")[1].split()
        assert groups[0] == str(tmp_path / "s" / "per_preset" / preset / "single")
        assert groups[1:] == [str(tmp_path / "m" / t / "single") for t in study.TRAIN_SCENARIOS]
    with pytest.raises(ValueError, match="per-preset-seeds"):
        study.main(["--dry-run", "--per-preset-seeds", "-1"])


def test_goals_are_read_off_the_results(tmp_path):
    import csv

    cols = ["scenario", "policy", "mean_tracking_error", "rel_diff_to_tuned_qp",
            "rel_diff_to_tuned_qp_ci_low", "rel_diff_to_tuned_qp_ci_high",
            "diff_to_tuned_qp_ci_high"]  # fmt: skip
    rows = []
    for scenario in ("nominal", *study.GOAL_SCENARIOS):
        rows.append([scenario, "QP, tuned gains (k_v=1)", 0.10, 0, 0, 0, 0])
        rows.append([scenario, "zero", 0.01, -0.9, -0.95, -0.85, -0.05])  # not learned
        # mismatch: 35% below with the CI below zero; elsewhere 20% below, or CI across 0.
        rel, high = {"mismatch": (-0.35, -0.01), "delayed": (-0.4, 0.002)}.get(
            scenario, (-0.2, -0.01)
        )
        rows.append([scenario, "PPO single", 0.1 * (1 + rel), rel, rel - 0.05, rel + 0.05, high])
        rows.append([scenario, "MAPPO", 0.1 * (1 + rel) * 1.6, 0, 0, 0, 0])
    with open(tmp_path / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        w.writerows(rows)
    goals = {g["goal"].split(":")[0] + (" " + g["policy"] if g["goal"].startswith("nominal") else ""): g["met"]
             for g in study.goal_rows(tmp_path)}  # fmt: skip
    assert goals == {"mismatch": "yes", "delayed": "no", "disturbed": "no", "hard": "no",
                     "nominal PPO single": "yes", "nominal MAPPO": "no"}  # fmt: skip
    with pytest.raises(ValueError, match=r"results\.csv is missing"):
        study.goal_rows(tmp_path / "none")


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
    ]
    with open(tmp_path / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        w.writerows(rows)
    table = {r["policy"]: r for r in study.overview_rows(tmp_path)}
    assert list(table) == ["QP, tuned gains (per scenario)", "PPO single, trained on nominal",
                           "PPO single, trained on hard"]  # fmt: skip
    assert table["QP, tuned gains (per scenario)"]["hard"] == "0.5000, 3/25 lost"
    assert table["PPO single, trained on nominal"]["nominal"] == "0.0200 (+100%)"
    assert table["PPO single, trained on nominal"]["hard"] == "0.6000 (+20%), 10/125 lost"
    assert table["PPO single, trained on hard"]["hard"] == "0.2500 (-50%)"
