"""The failover baseline (baselines.failover): the plain controller until a robot stops, a
fan whose contact force is the acceleration the paper's law asks for (the physics' own force,
dynamics.contact_acceleration), robots that go round the object, the closed loop against the
plain controller on failure episodes, its gain search, its row in the comparison and its
residual run."""

import json
import math

import numpy as np
import pytest

from baselines.failover import FailoverQPController, failover_config
from baselines.qp_controller import QPController
from cotransport_env import CoTransportEnv, TransportConfig
from cotransport_env.dynamics import contact_acceleration, penetrations
from training.evaluation.gains import read_gains, tuned_gains_path

GAINS = {"velocity_gain": 8.0, "position_gain": 18.0}
CFG = TransportConfig(scenario="failure", observe_robot_velocity=True)


def _observation(rel, robot_vel, object_vel=(0.8, 0.1), command_vel=(1.0, 0.0),
                 command_acc=(0.0, 0.4), cfg=CFG):  # fmt: skip
    """An observation of ``cfg`` with the given parts (the layout's own packing)."""
    ctrl = FailoverQPController(cfg, **GAINS)
    lay = ctrl.layout
    obs = np.zeros(lay.size)
    obs[lay.robot_rel_pos] = np.asarray(rel, dtype=float).ravel()
    obs[lay.object_vel] = object_vel
    obs[lay.command_vel] = command_vel
    obs[lay.command_acc] = command_acc
    obs[lay.tracking_error] = np.subtract(object_vel, command_vel)
    obs[lay.robot_vel] = np.asarray(robot_vel, dtype=float).ravel()
    return obs


def test_until_a_robot_stops_it_is_the_plain_controller():
    # Failure episodes up to the failing step (the earliest is a quarter of the episode in):
    # the same actions as the paper's controller, bit for bit.
    env = CoTransportEnv(config=CFG)
    plain, failover = QPController(CFG, **GAINS), FailoverQPController(CFG, **GAINS)
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        for _ in range(90):
            act, _ = failover.predict(obs)
            np.testing.assert_array_equal(act, plain.predict(obs)[0])
            assert failover.failed_robot(obs[None])[0] == -1
            obs, *_ = env.step(act)


def test_the_stopped_robot_is_the_one_the_env_stopped():
    env = CoTransportEnv(config=CFG)
    failover = FailoverQPController(CFG, **GAINS)
    for seed in (5, 6, 7):
        obs, _ = env.reset(seed=seed)
        robot, fail_at = (int(x) for x in env.sim.episode_failure[0])
        seen = []
        for _ in range(fail_at + 3):
            seen.append(int(failover.failed_robot(obs[None])[0]))
            obs, *_ = env.step(failover.predict(obs)[0])
        # none until the robot has held still for a step, then that robot
        assert set(seen[: fail_at + 1]) == {-1}, seen
        assert set(seen[fail_at + 1 :]) == {robot}, seen


def test_the_fan_pushes_with_the_acceleration_the_law_asks_for():
    # Robot 0 stopped far behind; robots 1 and 2 about their places. Where each tracks is
    # rel + (v - v_o) / k_p (equation (12) solved for p_i*); with the robots there, the
    # physics' contact force is a* = dv_c - k_v (v_o - v_c), from a fan of +-half_angle
    # around -a*/|a*|.
    failover = FailoverQPController(CFG, **GAINS)
    v_o, v_c, dv_c = np.array([0.8, 0.1]), np.array([1.0, 0.0]), np.array([0.0, 0.4])
    want = dv_c - GAINS["velocity_gain"] * (v_o - v_c)
    behind = math.atan2(-want[1], -want[0])
    r = CFG.contact_radius
    rel = [[-5.0, -5.0]] + [
        [r * math.cos(behind + d), r * math.sin(behind + d)] for d in (0.6, -0.7)
    ]
    moving = [[0.0, 0.0], [0.8, 0.1], [0.8, 0.1]]
    obs = _observation(rel, moving, v_o, v_c, dv_c)
    assert failover.failed_robot(obs[None])[0] == 0
    for _ in range(3):  # the tracked places are a fixed point: go there and ask again
        vel = failover.robot_velocities(obs[None])[0]
        places = np.asarray(rel) + (vel - v_o) / GAINS["position_gain"]
        places[0] = rel[0]  # the stopped robot stays where it is
        rel = places
        obs = _observation(rel, moving, v_o, v_c, dv_c)
    force = contact_acceleration(np.asarray(rel)[None], r, CFG.contact_gain)[0]
    np.testing.assert_allclose(force, want, rtol=1e-9, atol=1e-12)
    angles = sorted(math.remainder(math.atan2(p[1], p[0]) - behind, 2 * math.pi) for p in rel[1:])
    np.testing.assert_allclose(angles, [-math.pi / 4, math.pi / 4], atol=1e-12)
    pen = penetrations(np.asarray(rel)[None], r)[0]
    np.testing.assert_allclose(pen[1:], pen[1], rtol=1e-12)  # both push alike
    assert pen[0] == 0.0


def test_a_robot_in_front_goes_round_the_object():
    # Robot 2 sits in front of the object (where a* points): it heads for a point step_angle
    # further round, outside the contact distance, on its own side, not across the front.
    failover = FailoverQPController(CFG, **GAINS)
    v_o, v_c, dv_c = np.array([1.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 0.5])
    behind = math.atan2(-dv_c[1], -dv_c[0])  # -pi/2: the fan sits below the object
    r = CFG.contact_radius
    start = behind + math.pi - 0.2  # 0.2 rad short of the front (relative angle pi - 0.2)
    near = behind - math.pi / 4 + 0.1  # 0.1 rad from its place at the fan's end
    rel = np.array([[-5.0, 5.0], [r * math.cos(near), r * math.sin(near)],
                    [r * math.cos(start), r * math.sin(start)]])  # fmt: skip
    obs = _observation(rel, [[0, 0], [1, 0], [1, 0]], v_o, v_c, dv_c)
    vel = failover.robot_velocities(obs[None])[0]
    place = rel[2] + (vel[2] - v_o) / GAINS["position_gain"]
    assert np.linalg.norm(place) == pytest.approx(r + failover.clearance, rel=1e-12)
    turned = math.remainder(math.atan2(place[1], place[0]) - start, 2 * math.pi)
    assert turned == pytest.approx(-failover.step_angle, abs=1e-12)  # away from the front
    # the mirror case (just short of the front on the other side) turns the other way
    mirror = np.array([[-5.0, 5.0], [r * math.cos(behind + math.pi / 4 - 0.1),
                       r * math.sin(behind + math.pi / 4 - 0.1)],
                       [r * math.cos(behind - math.pi + 0.2), r * math.sin(behind - math.pi + 0.2)]])  # fmt: skip
    back = failover.robot_velocities(
        _observation(mirror, [[0, 0], [1, 0], [1, 0]], v_o, v_c, dv_c)[None]
    )[0]
    there = mirror[2] + (back[2] - v_o) / GAINS["position_gain"]
    turned = math.remainder(math.atan2(there[1], there[0]) - (behind - math.pi + 0.2), 2 * math.pi)
    assert turned == pytest.approx(+failover.step_angle, abs=1e-12)
    # robot 1, within step_angle of its place, goes to it: inside the contact distance
    place = rel[1] + (vel[1] - v_o) / GAINS["position_gain"]
    assert np.linalg.norm(place) < r


def test_it_tracks_far_better_than_the_plain_controller_after_a_failure():
    from training.evaluation.failure import failure_results, split_at

    seeds = [3_000_000 + k for k in range(6)]  # outside every suite
    plain = split_at(*failure_results(QPController(CFG, **GAINS), CFG, seeds))
    failover = split_at(*failure_results(FailoverQPController(CFG, **GAINS), CFG, seeds))
    assert failover["before"] == plain["before"]  # the same controller until then
    assert failover["lost"] == 0 and failover["reached"] == len(seeds)
    assert failover["after"] < 0.5 * plain["after"], (failover, plain)


def test_under_noise_and_delay_it_names_the_stopped_robot_and_no_other():
    # Scenario hard: velocity noise (a robot at rest reads up to 3 sqrt(2) 0.03 m/s), a 1-2
    # step delay, speed limits. Before the failing step no robot is taken for failed (a healthy
    # robot sent slowly can read as still: the sent actions tell them apart); after it, the
    # stopped robot on nearly every step (the detection is decided on each observation) and
    # never another.
    cfg = failover_config(TransportConfig(scenario="hard"))
    assert cfg.observe_robot_velocity and cfg.observe_last_actions == 3
    failover = FailoverQPController(cfg, velocity_gain=4.8, position_gain=7.77)
    env = CoTransportEnv(config=cfg)
    named = after = 0
    for seed in range(3_000_000, 3_000_006):
        obs, _ = env.reset(seed=seed)
        robot, fail_at = (int(x) for x in env.sim.episode_failure[0])
        for t in range(cfg.episode_steps):
            seen = int(failover.failed_robot(obs)[0])
            if t <= fail_at:
                assert seen == -1, (seed, t, fail_at)
            else:
                assert seen in (-1, robot), (seed, t, robot, seen)
                named, after = named + (seen == robot), after + 1
            obs, _, term, trunc, _ = env.step(failover.predict(obs)[0])
            if term or trunc:
                break
    assert after > 1000 and named >= 0.95 * after, (named, after)


def test_a_robot_sent_slowly_is_not_taken_for_failed():
    cfg = failover_config(TransportConfig(scenario="hard"))
    failover = FailoverQPController(cfg, **GAINS)
    lay = failover.layout
    rel = [[-0.8, 0.0], [0.4, 0.7], [0.4, -0.7]]
    obs = _observation(rel, [[0.05, -0.05], [0.7, 0.1], [0.6, 0.2]], cfg=cfg)
    fast = np.tile([0.3, 0.0], 3)  # 0.9 m/s each, above commanded_speed
    for j in (1, 2, 3):
        obs[getattr(lay, f"last_action_{j}")] = fast
    assert failover.failed_robot(obs)[0] == 0
    slow = np.r_[0.01, 0.0, fast[2:]]
    for j in (2, 3):  # robot 0 may have held a slow one (under a delay of 1 or 2 steps)
        obs[getattr(lay, f"last_action_{j}")] = slow
        assert failover.failed_robot(obs)[0] == -1, j
        obs[getattr(lay, f"last_action_{j}")] = fast
    obs[lay.last_action_1] = np.r_[0.01, 0.0, fast[2:]]  # sent now: not held yet (delay >= 1)
    assert failover.failed_robot(obs)[0] == 0
    # the robot taken for failed is sent at least twice commanded_speed (its next readings
    # tell whether it moves)
    sent = failover.robot_velocities(obs[None])[0, 0]
    assert np.linalg.norm(sent) >= 2 * failover.commanded_speed - 1e-12


def test_without_noise_nothing_but_the_readings_decide():
    # On failure (no noise) the sent actions are neither needed nor checked, and no probe is
    # sent: the compare row and a residual run's base (its record's config) are one controller.
    for cfg in (failover_config(TransportConfig(scenario="failure")),
                TransportConfig(scenario="failure", observe_robot_velocity=True,
                                observe_last_actions=2)):  # fmt: skip
        assert FailoverQPController(cfg, **GAINS).held == ()
    assert failover_config(TransportConfig(scenario="failure")).observe_last_actions == 0
    # Under noise a config that does not carry every action that can have been held is refused
    # (a healthy robot sent slowly could be taken for failed).
    hard = TransportConfig(scenario="hard", observe_robot_velocity=True, observe_last_actions=2)
    with pytest.raises(
        ValueError, match=r"observe_last_actions must be >= action_delay\[1\] \+ 1 = 3"
    ):
        FailoverQPController(hard, **GAINS)
    with pytest.raises(ValueError, match=r"commanded_speed .* must be below max_robot_speed"):
        FailoverQPController(failover_config(hard), commanded_speed=3.0, **GAINS)


def test_the_penetration_is_bounded():
    # A huge asked-for acceleration: each robot's place stays on its side, at most max_push
    # of the contact distance inside it.
    failover = FailoverQPController(CFG, **GAINS)
    r = CFG.contact_radius
    fan = [math.pi + d for d in (0.7, -0.7)]  # about their places (the fan at pi -+ pi/4)
    rel = [[-5.0, -5.0]] + [[r * math.cos(a), r * math.sin(a)] for a in fan]
    obs = _observation(rel, [[0, 0], [1, 0], [1, 0]], object_vel=(-20.0, 0.0), command_vel=(1.0, 0.0),
                       command_acc=(0.0, 0.0))  # fmt: skip
    vel = failover.robot_velocities(obs[None])[0]
    places = np.asarray(rel) + (vel - obs[failover.layout.object_vel]) / GAINS["position_gain"]
    dist = np.linalg.norm(places[1:], axis=1)
    np.testing.assert_allclose(dist, (1 - failover.max_push) * r, rtol=1e-12)
    assert (places[1:, 0] < 0).all()  # behind the object, opposite a* (+x)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="must observe them"):
        FailoverQPController(TransportConfig(scenario="failure"), **GAINS)
    with pytest.raises(ValueError, match="dim must be 2"):
        FailoverQPController(
            TransportConfig(dim=3, n_robots=4, observe_robot_velocity=True), **GAINS
        )
    with pytest.raises(TypeError, match="config must be a TransportConfig"):
        FailoverQPController({"scenario": "failure"}, **GAINS)
    with pytest.raises(ValueError, match=r"half_angle must be in \(0, 1.5708\)"):
        FailoverQPController(CFG, half_angle=2.0, **GAINS)
    with pytest.raises(TypeError, match="step_angle must be a number"):
        FailoverQPController(CFG, step_angle=True, **GAINS)
    with pytest.raises(ValueError, match="clearance must be a finite number >= 0"):
        FailoverQPController(CFG, clearance=float("nan"), **GAINS)
    with pytest.raises(ValueError, match=r"moving_speed .* must exceed still_speed"):
        FailoverQPController(CFG, still_speed=0.2, moving_speed=0.1, **GAINS)
    with pytest.raises(ValueError, match="position_gain"):
        FailoverQPController(CFG, velocity_gain=1.0, position_gain=-1.0)
    with pytest.raises(ValueError, match="has none"):
        failover_config(TransportConfig(scenario="noisy"))
    assert failover_config(TransportConfig(scenario="failure")).observe_robot_velocity
    ctrl = FailoverQPController(CFG, **GAINS)
    with pytest.raises(ValueError, match=r"observation must have shape \(20,\)"):
        ctrl.predict(np.zeros(14))
    with pytest.raises(ValueError, match=r"observation must have shape \(20,\)"):
        ctrl.failed_robot(np.zeros((2, 14)))
    with pytest.raises(ValueError, match=r"max_push must be in \(0, 1\)"):
        FailoverQPController(CFG, max_push=1.0, **GAINS)
    with pytest.raises(ValueError, match="finite"):
        ctrl.predict(np.full(20, np.nan))


def test_a_gains_file_of_one_kind_is_refused_as_another():
    with pytest.raises(ValueError, match="the plain QP's gains, the failover QP's were asked"):
        read_gains(tuned_gains_path(0.05, "failure"), 0.05, "failure", failover=True)
    failover_file = tuned_gains_path(0.05, "failure", failover=True)
    with pytest.raises(ValueError, match="the failover QP's gains, the predictor QP's were asked"):
        read_gains(failover_file, 0.05, "failure", predictor=True)
    with pytest.raises(ValueError, match="one kind"):
        tuned_gains_path(0.05, "hard", predictor=True, failover=True)
    gains = read_gains(None, 0.05, "failure", failover=True)
    assert gains["failover"] is True and set(gains) == {
        "velocity_gain",
        "position_gain",
        "failover",
    }


def test_the_gain_search_tunes_the_failover(tmp_path):
    from training.gain_search import main

    with pytest.raises(SystemExit):
        main(["--failover", "--scenario", "noisy", "--episodes", "1"])
    with pytest.raises(SystemExit):
        main(["--failover", "--predictor", "--scenario", "hard", "--episodes", "1"])
    out = tmp_path / "g.json"
    result = main(["--failover", "--scenario", "failure", "--episodes", "2", "--out", str(out)])
    data = json.loads(out.read_text())
    assert data["failover"] is True and "predictor" not in data
    best = max(data["table"], key=lambda r: r["mean_return"])
    assert (best["velocity_gain"], best["position_gain"]) == (
        result["velocity_gain"],
        result["position_gain"],
    )
    assert read_gains(out, 0.05, "failure", failover=True)["velocity_gain"] == data["velocity_gain"]
    # the table scores the failover, not the plain QP: the winner's error played again
    from training.evaluation import GAIN_SEARCH_SEED, evaluate_policy_on, summarize_episodes

    kw = {"velocity_gain": best["velocity_gain"], "position_gain": best["position_gain"]}
    seeds = [GAIN_SEARCH_SEED, GAIN_SEARCH_SEED + 1]
    again = summarize_episodes(evaluate_policy_on(FailoverQPController(CFG, **kw), CFG, seeds))
    plain = summarize_episodes(evaluate_policy_on(QPController(CFG, **kw), CFG, seeds))
    assert again["mean_tracking_error"] == pytest.approx(best["mean_tracking_error"], rel=1e-12)
    assert again["mean_tracking_error"] != pytest.approx(plain["mean_tracking_error"], rel=1e-3)


def test_the_comparison_has_the_failover_row_where_robots_fail(tmp_path):
    from training.compare import main

    rows = main(
        ["--scenario", "failure", "--runs", "--episodes", "2", "--no-plots", "--out", str(tmp_path)]
    )
    names = [r["policy"] for r in rows]
    assert any(n.startswith("QP + failover, tuned (k_v=") for n in names), names
    (qp,) = [r for r in rows if r["policy"].startswith("QP, tuned")]
    (failover,) = [r for r in rows if r["policy"].startswith("QP + failover")]
    assert failover["mean_tracking_error"] < 0.5 * qp["mean_tracking_error"], (failover, qp)
    rows = main(
        ["--scenario", "noisy", "--runs", "--episodes", "2", "--no-plots", "--out", str(tmp_path)]
    )
    assert not any("failover" in r["policy"] for r in rows)


def test_a_residual_on_the_failover_round_trips(tmp_path):
    from training.compare import main as compare
    from training.policies import load_run
    from training.train_ppo import Args, main

    hp = tmp_path / "hp.json"
    hp.write_text(json.dumps({
        "n_envs": 2, "n_steps": 16, "batch_size": 32, "n_epochs": 1, "learning_rate": 3e-4,
        "gamma": 0.98, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0,
        "max_grad_norm": 0.5, "net_arch": [8], "log_std_init": -1.0, "total_timesteps": 64,
        "residual_scale": 0.3, "eval_freq": 32, "n_eval_episodes": 1,
    }))  # fmt: skip
    kwargs = json.dumps({"observe_robot_velocity": True, "episode_seconds": 1.0})
    out = main(Args(mode="residual", scenario="failure", failover=True, seed=0,
                    out=tmp_path / "run", config=hp, progress_bar=False,
                    env_kwargs=kwargs))  # fmt: skip
    policy = load_run(out)
    assert type(policy.base).__name__ == "FailoverQPController"
    assert policy.record["gains"] == read_gains(None, 0.05, "failure", failover=True)
    assert policy.record["label"].endswith("on QP + failover")
    rows = compare(["--scenario", "failure", "--runs", str(out), "--episodes", "2",
                    "--no-plots", "--out", str(tmp_path / "cmp")])  # fmt: skip
    assert any(r["policy"].startswith("PPO residual on QP + failover") for r in rows), rows
    with pytest.raises(ValueError, match="--failover applies to --mode residual only"):
        main(Args(mode="single", failover=True, out=tmp_path / "x", config=hp))
    with pytest.raises(ValueError, match="one base controller"):
        main(Args(mode="residual", scenario="hard", failover=True, predictor=True,
                  out=tmp_path / "y", config=hp))  # fmt: skip
    # the base needs the robots' velocities in the observation
    with pytest.raises(ValueError, match="gains: the failover tells a failed robot"):
        main(Args(mode="residual", scenario="failure", failover=True, out=tmp_path / "z",
                  config=hp, progress_bar=False))  # fmt: skip


def test_a_record_or_gains_file_that_cannot_hold_the_failover_is_refused(tmp_path):
    from training.runs import read_record
    from training.runs.record import make_record

    cfg = TransportConfig(scenario="failure", observe_robot_velocity=True)
    gains = {**GAINS, "failover": True}
    record = make_record(mode="residual", config=cfg, args={}, hyperparameters={}, gains=gains,
                         residual_scale=0.3, label="PPO residual on QP + failover",
                         group_name="residual", seeds_used=[[0, 1]])  # fmt: skip
    (tmp_path / "args.json").write_text(json.dumps(record))
    assert read_record(tmp_path)["gains"] == gains
    for env_change in ({"observe_robot_velocity": False}, {"dim": 3, "n_robots": 4}):
        bad = {**record, "env_config": {**record["env_config"], **env_change}}
        (tmp_path / "args.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="observe_robot_velocity true"):
            read_record(tmp_path)
    bad = {**record, "gains": {**GAINS, "failover": "yes"}}
    (tmp_path / "args.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="failover: true"):
        read_record(tmp_path)
    data = json.loads(tuned_gains_path(0.05, "failure", failover=True).read_text())
    (tmp_path / "g.json").write_text(json.dumps({**data, "failover": "false"}))
    with pytest.raises(ValueError, match=r"has failover='false'; expected true or false"):
        read_gains(tmp_path / "g.json", 0.05, "failure", failover=True)


def test_a_gains_folder_without_the_failovers_gains_is_refused(tmp_path, capsys):
    import shutil

    from training.compare import main

    shutil.copy(tuned_gains_path(0.05, "failure"), tmp_path / "tuned_gains_failure.json")
    argv = ["--scenario", "failure", "--runs", "--episodes", "1", "--no-plots",
            "--gains-dir", str(tmp_path), "--out", str(tmp_path / "out")]  # fmt: skip
    with pytest.raises(SystemExit):
        main(argv)
    err = capsys.readouterr().err
    assert f"--gains-dir {tmp_path}, scenario failure" in err
    assert "tuned_gains_failover_failure.json" in err
    shutil.copy(tuned_gains_path(0.05, "failure", failover=True), tmp_path)
    rows = main(argv)
    assert any(r["policy"].startswith("QP + failover") for r in rows)
