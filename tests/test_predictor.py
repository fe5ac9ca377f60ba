"""The delay-compensating baseline (baselines.predictor): its prediction against the world's
own future, the plain controller at delay 0, its gain search and its row in the comparison."""

import json

import numpy as np
import pytest

from baselines.predictor import PredictorQPController
from baselines.qp_controller import QPController
from cotransport_env import CoTransportEnv, TransportConfig
from training.evaluation.gains import read_gains, tuned_gains_path

GAINS = {"velocity_gain": 6.0, "position_gain": 8.0}


def test_delay_zero_is_the_plain_controller():
    cfg = TransportConfig(scenario="delayed", observe_last_actions=2)
    env = CoTransportEnv(config=cfg)
    obs, _ = env.reset(seed=1)
    plain, pred = QPController(cfg, **GAINS), PredictorQPController(cfg, 0, **GAINS)
    for _ in range(50):
        act, _ = pred.predict(obs)
        np.testing.assert_array_equal(act, plain.predict(obs)[0])
        obs, *_ = env.step(act)


@pytest.mark.parametrize("delay", [1, 2])
def test_the_prediction_is_the_world_delay_steps_later(delay):
    # With the episode's delay the one assumed and the nominal model the world's, the
    # predicted robots and object are what the env observes `delay` steps later (the same
    # physics, run by the predictor); the command is moved to first order only.
    cfg = TransportConfig(
        scenario="delayed", action_delay=(delay, delay), observe_last_actions=delay
    )
    env = CoTransportEnv(config=cfg)
    pred = PredictorQPController(cfg, delay, **GAINS)
    lay = pred.layout
    obs, _ = env.reset(seed=3)
    history, rng = [obs], np.random.default_rng(0)
    for _ in range(60):
        obs, *_ = env.step(rng.uniform(-0.5, 0.5, env.action_space.shape).astype(np.float32))
        history.append(obs)
    for t in range(delay, 60 - delay):
        now, later = history[t], history[t + delay]
        guess = pred.predicted_observation(now[None])[0]
        for name in ("robot_rel_pos", "object_vel"):
            np.testing.assert_allclose(
                guess[getattr(lay, name)], later[getattr(lay, name)], rtol=0, atol=1e-9
            )
        step = delay * cfg.control_dt  # v_c(t + step) = v_c + step dv_c + O(step^2)
        np.testing.assert_allclose(guess[lay.command_vel], later[lay.command_vel], atol=step**2)


def test_the_predictor_beats_the_plain_controller_under_its_delay():
    from training.evaluation import evaluate_policy_on, summarize_episodes

    cfg = TransportConfig(scenario="delayed", action_delay=(2, 2), observe_last_actions=2)
    seeds = list(range(500, 508))
    plain = summarize_episodes(evaluate_policy_on(QPController(cfg, **GAINS), cfg, seeds))
    pred = summarize_episodes(
        evaluate_policy_on(PredictorQPController(cfg, 2, **GAINS), cfg, seeds)
    )
    assert pred["mean_tracking_error"] < 0.8 * plain["mean_tracking_error"], (pred, plain)


def test_bad_arguments_are_refused():
    cfg = TransportConfig(scenario="delayed", observe_last_actions=1)
    with pytest.raises(ValueError, match=r"delay must be in \[0, observe_last_actions=1\]"):
        PredictorQPController(cfg, 2, **GAINS)
    with pytest.raises(TypeError, match="delay must be an int"):
        PredictorQPController(cfg, 1.0, **GAINS)
    with pytest.raises(TypeError, match="config must be a TransportConfig"):
        PredictorQPController({"scenario": "delayed"}, 1, **GAINS)
    pred = PredictorQPController(cfg, 1, **GAINS)
    with pytest.raises(ValueError, match=r"observation must have shape \(20,\)"):
        pred.predict(np.zeros(14))
    with pytest.raises(ValueError, match="finite"):
        pred.predict(np.full(20, np.nan))


def test_a_gains_file_of_one_kind_is_refused_as_the_other():
    with pytest.raises(ValueError, match="the plain QP's gains, the predictor QP's were asked"):
        read_gains(tuned_gains_path(0.05, "delayed"), 0.05, "delayed", predictor=True)
    with pytest.raises(ValueError, match="the predictor QP's gains, the plain QP's were asked"):
        read_gains(tuned_gains_path(0.05, "delayed", True), 0.05, "delayed")
    gains = read_gains(None, 0.05, "delayed", predictor=True)
    assert set(gains) == {"velocity_gain", "position_gain", "delay"}
    assert 1 <= gains["delay"] <= 2


def test_the_gain_search_tunes_the_delay_too(tmp_path):
    from training.gain_search import main

    with pytest.raises(SystemExit):
        main(["--predictor", "--scenario", "noisy", "--episodes", "1"])
    out = tmp_path / "g.json"
    result = main(["--predictor", "--scenario", "delayed", "--episodes", "2", "--out", str(out)])
    data = json.loads(out.read_text())
    assert data["predictor"] is True and data["delay"] in (1, 2)
    assert {row["delay"] for row in data["table"]} == {1, 2}
    best = max(data["table"], key=lambda r: r["mean_return"])
    assert (best["velocity_gain"], best["position_gain"], best["delay"]) == (
        result["velocity_gain"],
        result["position_gain"],
        result["delay"],
    )
    assert read_gains(out, 0.05, "delayed", predictor=True)["delay"] == data["delay"]


def test_the_comparison_has_the_predictor_row_where_there_is_a_delay(tmp_path):
    from training.compare import main

    rows = main(
        ["--scenario", "delayed", "--runs", "--episodes", "2", "--no-plots", "--out", str(tmp_path)]
    )
    names = [r["policy"] for r in rows]
    assert any(n.startswith("QP + predictor, tuned (delay=") for n in names), names
    rows = main(
        ["--scenario", "noisy", "--runs", "--episodes", "2", "--no-plots", "--out", str(tmp_path)]
    )
    assert not any("predictor" in r["policy"] for r in rows)
