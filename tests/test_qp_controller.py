"""QPController: closed loop on the paper's scenario, constant commands, and the policy API."""

import gymnasium as gym
import numpy as np
import pytest

from baselines.qp_controller import PAPER_GAINS, QPController
from baselines.reproduce_paper import paper_config, simulate, summarize_paper_run
from cotransport_env import CoTransportEnv
from training.policies import ZeroPolicy

# Section V at control_dt = 0.005 s over 60 s (the reproduction's control_dt table gives the
# same figures). Refining the physics substep 4x moves these by < 1e-8 (the integration
# error), so a tolerance of 1e-5 leaves room only for round-off across platforms.
PAPER_SET1_STEADY_MEAN = 0.196851
PAPER_SET2_STEADY_MEAN = 1.182122
TOL = 1e-5


@pytest.fixture(scope="module")
def paper_runs():
    out = {}
    for ps in (1, 2):
        cfg = paper_config(control_dt=0.005, seconds=60.0)
        ctrl = QPController(cfg, **PAPER_GAINS[ps])
        run = simulate(cfg, ctrl)
        out[ps] = (run, summarize_paper_run(run, cfg, ctrl))
    return out


def test_paper_set1_settles_to_small_bounded_error_in_contact(paper_runs):
    run, m = paper_runs[1]
    assert m.steady_mean_tracking_error == pytest.approx(PAPER_SET1_STEADY_MEAN, abs=TOL)
    # Settled: the error is nearly constant over the last 20 s.
    assert m.steady_max_tracking_error - m.steady_mean_tracking_error < 1e-3
    # All three robots push throughout the steady state; position tracking is tight.
    assert m.steady_min_contacts == 3
    assert m.steady_max_position_error < 0.005


def test_paper_set2_does_clearly_worse(paper_runs):
    _, m1 = paper_runs[1]
    _, m2 = paper_runs[2]
    assert m2.steady_mean_tracking_error == pytest.approx(PAPER_SET2_STEADY_MEAN, abs=TOL)
    assert m2.steady_mean_tracking_error > 5 * m1.steady_mean_tracking_error
    assert m2.steady_max_position_error > 5 * m1.steady_max_position_error


def test_paper_run_follows_the_circle(paper_runs):
    run, _ = paper_runs[1]
    late = run["t"] >= 40
    speed = np.linalg.norm(run["v_o"][late], axis=1)
    # Steady rotation: |v_o| is constant (about 1.11 m/s, the lagging force allocation makes
    # the object overshoot |v_c| = 1 on a wider circle) and the path is a circle.
    assert np.ptp(speed) < 0.01 and 1.0 < speed.mean() < 1.2
    centre = run["p_o"][late].mean(axis=0)
    radius = np.linalg.norm(run["p_o"][late] - centre, axis=1)
    assert np.ptp(radius) < 0.05


@pytest.mark.parametrize(("dim", "n"), [(1, 2), (2, 3), (2, 6), (3, 4), (3, 6)])
def test_constant_command_error_goes_to_zero(dim, n):
    env = CoTransportEnv(
        dim=dim, n_robots=n, command="constant", control_dt=0.01, episode_seconds=30.0
    )
    ctrl = QPController.from_env(env)
    obs, info = env.reset(seed=1)
    first = info["tracking_error"]
    while True:
        obs, _, term, trunc, info = env.step(ctrl.predict(obs)[0])
        if term or trunc:
            break
    assert trunc and not term
    assert first > 0.4
    assert info["tracking_error"] < 1e-5


def test_single_and_batched_predict_agree():
    env = CoTransportEnv(dim=3, n_robots=5)
    ctrl = QPController.from_env(env, solver="auto")
    rng = np.random.default_rng(0)
    obs = []
    for seed in range(32):
        o, _ = env.reset(seed=seed)
        for _ in range(rng.integers(0, 30)):
            o, *_ = env.step(rng.uniform(-0.3, 0.3, 15))
        obs.append(o)
    obs = np.array(obs)
    batched, state = ctrl.predict(obs)  # exact solver, vectorised
    assert state is None and batched.shape == (32, 15) and batched.dtype == np.float32
    single = np.array([ctrl.predict(o)[0] for o in obs])  # piqp per observation
    np.testing.assert_allclose(batched, single, atol=1e-6)  # float32 actions
    vb = ctrl.robot_velocities(obs)
    vs = np.concatenate([ctrl.robot_velocities(o[None]) for o in obs])
    np.testing.assert_allclose(vb, vs, atol=1e-8)
    assert np.all(np.abs(batched) <= 1.0)


def test_exposes_allocation_and_ideal_positions():
    env = CoTransportEnv(command="paper", start="paper")
    ctrl = QPController.from_env(env)
    obs, _ = env.reset(seed=0)
    ctrl.predict(obs)
    s = ctrl.last_allocation[0]
    parts = env.layout.unpack(obs)
    np.testing.assert_allclose(s, ctrl.qp.solve(parts["tracking_error"], parts["command_acc"]))
    expected = env.config.direction_matrix * (env.config.contact_radius - s)[:, None]
    np.testing.assert_allclose(ctrl.last_ideal_offsets[0], expected)


@pytest.mark.parametrize("bad", [np.zeros(13), np.zeros((2, 3, 14)), np.zeros((4, 10))])
def test_bad_observation_shapes_raise(bad):
    ctrl = QPController.from_env(CoTransportEnv())
    with pytest.raises(ValueError, match="observation must have shape"):
        ctrl.predict(bad)
    with pytest.raises(ValueError, match="finite"):
        ctrl.predict(np.full(14, np.nan))


def test_bad_gains_and_env():
    env = CoTransportEnv()
    with pytest.raises(ValueError, match="position_gain"):
        QPController.from_env(env, position_gain=0.0)
    with pytest.raises(ValueError, match="velocity_gain"):
        QPController.from_env(env, velocity_gain=-1.0)
    with pytest.raises(ValueError, match="known solvers"):
        QPController.from_env(env, solver="cvx")
    with pytest.raises(TypeError, match="not a cotransport_env"):
        QPController.from_env(gym.make("Pendulum-v1"))


def test_works_through_sb3_evaluate_policy():
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    def venv():
        v = DummyVecEnv(
            [lambda: Monitor(gym.make("cotransport_env:CoTransport-v1", command="constant"))]
        )
        v.seed(0)  # both policies see the same episodes
        return v

    probe = venv()
    ctrl = QPController.from_env(probe.envs[0])
    mean_qp, _ = evaluate_policy(ctrl, probe, n_eval_episodes=3, deterministic=True)

    zero = ZeroPolicy(ctrl.config)
    mean_zero, _ = evaluate_policy(zero, venv(), n_eval_episodes=3)
    # Over 20 s the paper's gains leave less than 60% of the zero policy's (negative) return,
    # whose |v_o - v_c| stays near |v_c| (a few seconds are not enough: set 1's slow position
    # loop can first make the error grow).
    assert mean_qp > 0.6 * mean_zero


def test_reproduction_tables_are_csv_and_markdown_of_the_same_rows(tmp_path):
    from baselines.tables import write_table

    rows = [{"control_dt": 0.005, "set1_err": 0.19687, "lost": 0}, {"control_dt": 0.2, "set1_err": 0.7924, "lost": 2}]  # fmt: skip
    write_table(rows, tmp_path / "control_dt", "err vs control_dt")
    assert (tmp_path / "control_dt.csv").read_text().splitlines() == [
        "control_dt,set1_err,lost", "0.005,0.19687,0", "0.2,0.7924,2",
    ]  # fmt: skip
    assert (tmp_path / "control_dt.md").read_text() == (
        "<!-- err vs control_dt -->\n| control_dt | set1_err | lost |\n|---:|---:|---:|\n"
        "| 0.005 | 0.1969 | 0 |\n| 0.2 | 0.7924 | 2 |\n"
    )
