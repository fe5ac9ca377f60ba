"""``normalization_freeze_steps``: the training env's VecNormalize statistics fixed after a
number of env-steps (an optional PPO hyperparameter; off in every shipped config)."""

from __future__ import annotations

import json

import numpy as np
import pytest


def _counts(folder):
    stats = np.load(folder / "normalization_final.npz")
    return float(stats["obs_count"]), float(stats["ret_count"]), stats["obs_mean"]


@pytest.mark.parametrize(("mode", "rows"), [("single", 1), ("multi", 3)])
def test_the_statistics_count_the_steps_before_the_freeze_only(train_tiny, tiny_ppo_hp, mode, rows):
    """4 copies, so vector steps of 4 env-steps; frozen at 64, steps j = 1..15 (4 j < 64)
    update them, plus the first reset for the observations: 64 observation rows and 60
    returns, out of a run of 256 env-steps; in mode multi each env-step is one row per robot
    (3), and the point is in env-steps all the same. The record carries the key."""
    out = train_tiny({**tiny_ppo_hp, "normalization_freeze_steps": 64}, mode=mode)
    obs_count, ret_count, _ = _counts(out)
    assert obs_count == pytest.approx(rows * (4 + 4 * 15), abs=1e-3)
    assert ret_count == pytest.approx(rows * 4 * 15, abs=1e-3)
    record = json.loads((out / "args.json").read_text())
    assert record["hyperparameters"]["normalization_freeze_steps"] == 64


def test_without_it_the_statistics_count_every_step(train_tiny, tiny_ppo_hp):
    """The test above can fail: without the key the same run counts all 256 env-steps."""
    obs_count, ret_count, _ = _counts(train_tiny(dict(tiny_ppo_hp)))
    assert obs_count == pytest.approx(4 + 256, abs=1e-3)
    assert ret_count == pytest.approx(256, abs=1e-3)


def test_a_run_resumed_past_the_freeze_starts_frozen(tmp_path, train_tiny, tiny_ppo_hp):
    """Frozen at 132: the vector step ending at 128 env-steps is the last that updates, so the
    checkpoint saved there is saved just as the freeze is set. Resumed from it (SB3 resets the
    env first, which would count 4 more observations), the statistics stay those of the run."""
    from training import train_ppo

    hp = {**tiny_ppo_hp, "normalization_freeze_steps": 132}
    out = train_tiny(hp)
    before = _counts(out)
    assert before[:2] == pytest.approx((4 + 128, 128), abs=1e-3)
    ckpt = out / "checkpoints" / "rl_model_128_steps.zip"
    train_ppo.cli(["--config", str(tmp_path / "hp.json"), "--no-progress-bar", "--resume",
                   str(ckpt), "--seed", "1", "--n-envs", "4", "--checkpoint-freq", "128",
                   "--total-timesteps", "512",
                   "--env-kwargs", json.dumps({"episode_seconds": 1.0})])  # fmt: skip
    after = _counts(out)
    assert after[:2] == pytest.approx(before[:2], abs=1e-9)
    np.testing.assert_array_equal(after[2], before[2])
    assert json.loads((out / "args.json").read_text())["hyperparameters"]["total_timesteps"] == 512


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (-1, r"normalization_freeze_steps \(from .*hp.json or its option\) must be >= 0"),
        (4, r"normalization_freeze_steps .* = 4 must be above n_envs \(4\)"),
        (1.5, r"normalization_freeze_steps .* must be an integer, got 1.5"),
        (True, r"normalization_freeze_steps .* must be an integer, got True"),
        (256, r"normalization_freeze_steps .* = 256 must be below total_timesteps \(256\)"),
    ],
)
def test_bad_values_are_refused_naming_the_key(tmp_path, train_tiny, tiny_ppo_hp, value, message):
    with pytest.raises(ValueError, match=message):
        train_tiny({**tiny_ppo_hp, "normalization_freeze_steps": value})
    assert not (tmp_path / "run").exists()


def test_sac_refuses_it(train_tiny):
    from training import CONFIG_DIR

    hp = json.loads((CONFIG_DIR / "sac.json").read_text())
    hp["normalization_freeze_steps"] = 100
    with pytest.raises(
        ValueError, match=r"unknown hyperparameter\(s\) \['normalization_freeze_steps'\]"
    ):
        train_tiny(hp, mode="sac")


def test_the_options_override_the_file_only_where_it_sets_the_key(
    tmp_path, train_tiny, tiny_ppo_hp
):
    """``--normalization-freeze-steps`` and ``--critic-warmup-steps`` (what a study scaled with
    ``--budget-scale`` passes) replace the file's value, checked like it; on a file without
    the key they are refused, naming the option."""
    out = train_tiny(
        {**tiny_ppo_hp, "normalization_freeze_steps": 200}, normalization_freeze_steps=64
    )
    assert _counts(out)[0] == pytest.approx(4 + 4 * 15, abs=1e-3)
    record = json.loads((out / "args.json").read_text())
    assert record["hyperparameters"]["normalization_freeze_steps"] == 64
    for option in ("normalization_freeze_steps", "critic_warmup_steps"):
        with pytest.raises(ValueError, match=f"--{option.replace('_', '-')} overrides {option} of"):
            train_tiny(dict(tiny_ppo_hp), **{option: 64, "overwrite": True})
    with pytest.raises(ValueError, match=r"normalization_freeze_steps .* = 300 must be below"):
        train_tiny({**tiny_ppo_hp, "normalization_freeze_steps": 200},
                   normalization_freeze_steps=300, overwrite=True)  # fmt: skip


def test_a_scaled_study_scales_the_warmup_of_the_failure_residual(tmp_path):
    """``--budget-scale`` scales the config's step counts with its budget (here the failure
    residual's 300k env-steps of critic warm-up in its 4M), and the job's argv is one that
    ``train_ppo`` accepts and records as the job expects."""
    from training.evaluation.study.jobs import PRESET_CONFIG, Layout, train_job
    from training.train_ppo import parse_args, prepare

    assert PRESET_CONFIG[("failure", "residual")] == "residual_large_batch.json"
    job = train_job(tmp_path / "models", Layout.of(tmp_path), "failure", "residual", 0, 0.01, True)
    want = job.expect["hyperparameters"]
    assert (want["total_timesteps"], want["critic_warmup_steps"]) == (40_000, 3_000)
    assert job.argv[job.argv.index("--critic-warmup-steps") + 1] == "3000"
    argv = list(job.argv[1:])
    argv[argv.index("--out") + 1] = str(tmp_path / "run")
    plan = prepare(parse_args(argv))
    assert plan.hp == want


def test_the_study_scales_every_step_count_train_ppo_overrides():
    """The study's list (the evaluation room does not import the trainers) is the trainer's."""
    from training.evaluation.study import jobs
    from training.trainers.sb3 import checks

    assert jobs.STEP_OVERRIDES == checks.STEP_OVERRIDES
