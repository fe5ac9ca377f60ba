"""The numba kernels of cotransport_env.compiled against the numpy reference: control_step
against TransportSim.step + TransportSim.observation, reset_rows against
TransportSim.reset_many (+ the observation, tracking error and penetration after it); long
rollouts whose resets go through reset_rows, every built-in command family and start; the
scenario kernel (scenario_step, and reset_rows and observe with a scenario) against
TransportSim.act for every scenario and knob of cotransport_env.task."""

import math
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytest.importorskip("numba")

from cotransport_env import compiled, task
from cotransport_env.commands import (
    CircleCommand,
    ConstantCommand,
    LissajousCommand,
    PaperCommand,
    RandomSmoothCommand,
)
from cotransport_env.config import TransportConfig
from cotransport_env.sim import SCENARIO_ARRAYS as SCENARIO  # scenario_step's extra arguments
from cotransport_env.sim import STATE_ARRAYS as STATE  # the kernels' argument order
from cotransport_env.sim import TERMINATION_REASONS, TransportSim

TERM_NAMES = ("reward_tracking", "reward_action", "reward_penetration", "reward_termination")
TOL = 1e-12


@pytest.fixture(scope="module")
def kernels():
    # The tests hold the kernels to the reference even where a user disabled them.
    saved = os.environ.pop(compiled.DISABLE_ENV_VAR, None)
    try:
        yield compiled.load_kernels()
    finally:
        if saved is not None:
            os.environ[compiled.DISABLE_ENV_VAR] = saved


class Outputs:
    """The kernel's output arrays for a batch."""

    def __init__(self, b, n, d, size=None):
        self.obs = np.zeros((b, n * d + 4 * d if size is None else size))
        self.reward = np.zeros(b)
        self.terms = np.zeros((b, 4))
        self.err = np.zeros(b)
        self.pen = np.zeros((b, n))
        self.code = np.zeros(b, dtype=np.int8)
        self.terminated = np.zeros(b, dtype=bool)
        self.truncated = np.zeros(b, dtype=bool)

    def args(self):
        return (
            self.obs,
            self.reward,
            self.terms,
            self.err,
            self.pen,
            self.code,
            self.terminated,
            self.truncated,
        )


def runs_nominal_kernel(cfg) -> bool:
    """Whether the sim runs control_step: the nominal task without an observation option."""
    return cfg.is_nominal and not (cfg.observe_last_actions or cfg.observe_robot_velocity)


def kernel_step(k, sim, action, out, spec=None, params=None, scenario=None):
    """One step of the kernel on ``sim``'s arrays: control_step for the nominal task,
    scenario_step (with the sim's hidden parameters and delay line) otherwise, or with
    ``scenario`` given."""
    cfg = sim.config
    kind, consts = spec or compiled.command_spec(cfg.command, cfg.dim)
    params = compiled.step_params(cfg) if params is None else params
    args = (*(getattr(sim, name) for name in STATE), action, params, kind, consts, *out.args())
    if scenario is None and runs_nominal_kernel(cfg):
        return k.control_step(*args)
    scenario = compiled.scenario_spec(cfg) if scenario is None else scenario
    return k.scenario_step(*args, *(getattr(sim, name) for name in SCENARIO), scenario)


def draw_uniforms(sim, rngs):
    """The uniforms reset_many draws: one rng.random call per copy, the start's, the
    command's, then the scenario's hidden parameters'."""
    k_start, k_cmd = compiled.reset_uniforms(sim.config)
    k_all = k_start + k_cmd + int(compiled.scenario_spec(sim.config)[compiled.S_PARAMETER_UNIFORMS])
    u = np.empty((len(rngs), k_all))
    for j, rng in enumerate(rngs):
        u[j] = rng.random(k_all)
    return u


def kernel_reset(k, sim, rows, rngs):
    """reset_many through the reset_rows kernel: (obs, err, pen) of the reset rows. The
    scenario's hidden parameters are drawn here, before the kernel (which reads the noise
    keys), by each active task.EPISODE_PARAMETERS entry in order, as reset_many draws them."""
    cfg = sim.config
    start_kind, k_start, start_consts = compiled.start_spec(cfg)
    kind, consts = compiled.command_spec(cfg.command, cfg.dim)
    u = draw_uniforms(sim, rngs)
    idx = np.asarray(rows, dtype=np.int64)
    offset = k_start + compiled.reset_uniforms(cfg)[1]
    for p in task.EPISODE_PARAMETERS:
        if p.active(cfg):
            getattr(sim, p.array)[idx] = p.draw(cfg, u[:, offset : offset + p.n_uniforms(cfg)])
            offset += p.n_uniforms(cfg)
    assert offset == u.shape[1]
    sim.action_history[idx] = 0.0
    sim.last_actions[idx] = 0.0  # the observation options' memory (reset_many empties it)
    sim.robot_vel[idx] = 0.0
    m = idx.size
    obs, err, pen = np.empty((m, sim.layout.size)), np.empty(m), np.empty((m, cfg.n_robots))
    k.reset_rows(
        u, idx, start_kind, k_start, sim.directions, start_consts, kind, consts,
        *(getattr(sim, name) for name in STATE), obs, err, pen, sim.episode_noise_key,
        sim.last_actions, sim.robot_vel, compiled.scenario_spec(cfg),
    )  # fmt: skip
    return obs, err, pen


def reference_reset_outputs(sim, rows):
    """What the envs report after a numpy reset: observation, |v_o - v_c|, penetration."""
    e = sim.object_vel - sim.command_vel
    err = np.sqrt(np.einsum("bd,bd->b", e, e))
    return sim.observation()[rows], err[rows], sim.penetration()[rows]


def check_reset(diff, fast, ref, rows, outputs, label):
    for name in STATE + SCENARIO:
        diff.check(name, getattr(fast, name), getattr(ref, name), label)
    for name, got, want in zip(
        ("reset obs", "reset err", "reset pen"),
        outputs,
        reference_reset_outputs(ref, rows),
        strict=True,
    ):
        diff.check(name, got, want, label)


def reference_step(sim, action):
    """What the envs do with a normalised action (TransportSim.act), via the numpy step;
    a scenario through TransportSim.act itself (its action stages)."""
    cfg = sim.config
    if runs_nominal_kernel(cfg):
        a = np.clip(action, -1.0, 1.0)
        sq = (a * a).mean(axis=1) if cfg.action_penalty else None
        res = sim.step(a.reshape(sim.robot_pos.shape) * cfg.max_robot_speed, sq)
        res.observation = sim.observation()
    else:
        res = sim.act(action)
    terms = np.stack([res.terms[name] for name in TERM_NAMES], axis=1)
    return res, terms, res.observation


class Diff:
    """Largest relative difference |x - y| / (1 + |y|) seen, and how many entries differ."""

    def __init__(self):
        self.max = 0.0
        self.max_abs = 0.0
        self.unequal = 0
        self.compared = 0

    def check(self, what, got, want, step):
        got, want = np.asarray(got), np.asarray(want)
        assert got.shape == want.shape, what
        if got.dtype.kind in "biu":
            np.testing.assert_array_equal(got, want, err_msg=f"{what} at step {step}")
            return
        # Same NaN/inf pattern, and within TOL elsewhere.
        np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want), err_msg=what)
        fin = np.isfinite(want)
        diff = np.abs(got[fin] - want[fin])
        rel = diff / (1.0 + np.abs(want[fin]))
        if rel.size:
            self.max = max(self.max, float(rel.max()))
            self.max_abs = max(self.max_abs, float(diff.max()))
        self.unequal += int(np.count_nonzero(diff))
        self.compared += int(rel.size)
        assert rel.size == 0 or rel.max() <= TOL, (
            f"{what} differs by {rel.max():.3g} (relative) at step {step}"
        )


def rollout(k, cfg, batch, n_steps, seed, stats=None):
    """Step a numpy sim and a kernel sim side by side from the same resets; copies that end
    are reset in both with the same seed. Returns (Diff, codes seen, truncations); ``stats``
    (a dict) counts what a scenario's rollout went through: copy-steps with a failed robot
    held still, with a delayed action, resets."""
    n, d = cfg.n_robots, cfg.dim
    stats = {} if stats is None else stats
    for key in ("failed", "delayed", "resets"):
        stats.setdefault(key, 0)
    ref = TransportSim(cfg, batch_size=batch, backend="numpy")
    fast = TransportSim(cfg, batch_size=batch)
    next_seed = [seed * 1000]

    def reset(rows):
        # numpy's reset_many on one side, the reset_rows kernel on the other.
        seeds = list(range(next_seed[0], next_seed[0] + len(rows)))
        next_seed[0] += len(rows)
        ref.reset_many(rows, [np.random.default_rng(s) for s in seeds])
        outputs = kernel_reset(k, fast, rows, [np.random.default_rng(s) for s in seeds])
        check_reset(diff, fast, ref, rows, outputs, "reset")
        k.observe(
            fast.robot_pos,
            fast.object_pos,
            fast.object_vel,
            fast.command_vel,
            fast.command_acc,
            fast.steps,
            fast.episode_noise_key,
            fast.last_actions,
            fast.robot_vel,
            compiled.scenario_spec(cfg),
            out.obs,
        )
        diff.check("observe", out.obs, ref.observation(), "reset")
        stats["resets"] += len(rows)

    out = Outputs(batch, n, d, ref.layout.size)
    diff, codes, truncations = Diff(), set(), 0
    reset(list(range(batch)))
    spec = compiled.command_spec(cfg.command, d)
    params = compiled.step_params(cfg)
    rng = np.random.default_rng(seed)
    # Actions: a per-copy push direction held for a while plus noise, beyond [-1, 1] too.
    push = rng.uniform(-1.5, 1.5, (batch, n * d))
    for step in range(n_steps):
        if step % 17 == 0:
            push = rng.uniform(-1.5, 1.5, (batch, n * d))
        action = push + rng.normal(0.0, 0.7, (batch, n * d))
        failure = ref.episode_failure
        stats["failed"] += int(np.sum((failure[:, 0] >= 0) & (ref.steps >= failure[:, 1])))
        stats["delayed"] += int(np.sum(ref.episode_action_delay > 0))
        res, terms, obs = reference_step(ref, action)
        assert kernel_step(k, fast, action, out, spec, params) == -1
        for name in STATE + SCENARIO:
            diff.check(name, getattr(fast, name), getattr(ref, name), step)
        diff.check("obs", out.obs, obs, step)
        diff.check("reward", out.reward, res.reward, step)
        diff.check("terms", out.terms, terms, step)
        diff.check("err", out.err, res.tracking_error, step)
        diff.check("pen", out.pen, res.penetration, step)
        diff.check("code", out.code, res.termination_code, step)
        diff.check("terminated", out.terminated, res.terminated, step)
        diff.check("truncated", out.truncated, res.truncated, step)
        codes.update(int(c) for c in out.code[out.terminated])
        truncations += int(out.truncated.sum())
        ended = np.flatnonzero(out.terminated | out.truncated)
        if ended.size:
            reset(ended.tolist())
    return diff, codes, truncations


CASES = [
    # (dim, n_robots, command, config overrides)
    (1, 2, PaperCommand(), dict(max_separation=1.6, lost_contact_seconds=None)),
    (
        1,
        4,
        ConstantCommand(),
        dict(action_penalty=0.3, penetration_penalty=2.0, lost_contact_seconds=0.5),
    ),
    (2, 3, CircleCommand(), dict(max_object_speed=1.2, episode_seconds=4.0)),
    (
        2,
        8,
        LissajousCommand(),
        dict(action_penalty=0.1, penetration_penalty=1.0, lost_contact_seconds=None),
    ),
    (
        2,
        5,
        RandomSmoothCommand(n_components=9),
        dict(max_separation=1.5, lost_contact_seconds=0.3, penetration_penalty=0.5),
    ),
    (3, 4, RandomSmoothCommand(), dict(action_penalty=0.5, lost_contact_seconds=1.0)),
    (3, 6, PaperCommand(speed=0.8), dict(max_object_speed=1.0, episode_seconds=3.0)),
    (
        3,
        8,
        CircleCommand(),
        dict(penetration_penalty=3.0, lost_contact_seconds=0.3, physics_dt=0.01),
    ),
]


def _config(dim, n, command, overrides):
    return TransportConfig(n_robots=n, dim=dim, command=command, **overrides)


@pytest.mark.parametrize(
    "dim,n,command,overrides", CASES, ids=[f"{c[0]}d-{c[1]}-{c[2].name}" for c in CASES]
)
def test_kernel_matches_numpy_rollout(kernels, dim, n, command, overrides):
    cfg = _config(dim, n, command, overrides)
    diff, codes, truncations = rollout(kernels, cfg, batch=7, n_steps=300, seed=dim * 10 + n)
    assert diff.compared > 0
    assert codes, "the case should end some episodes"
    print(f"max rel diff {diff.max:.3g}, abs {diff.max_abs:.3g}, unequal {diff.unequal}")


def test_rollouts_cover_every_way_to_end(kernels):
    seen, truncations = set(), 0
    cfg = _config(2, 3, CircleCommand(), dict(max_object_speed=1.2, episode_seconds=2.0))
    cases = (
        cfg,  # separation and object speed
        cfg.replace(lost_contact_seconds=0.2, max_object_speed=5.0),  # lost contact
        cfg.replace(max_separation=50.0, max_object_speed=50.0, lost_contact_seconds=None),
    )
    for case in cases:
        _, codes, trunc = rollout(kernels, case, batch=7, n_steps=200, seed=5)
        seen |= codes
        truncations += trunc
    assert seen == {1, 2, 3}
    assert truncations > 0
    assert compiled.TERMINATION_REASONS == TERMINATION_REASONS


def test_kernel_matches_numpy_over_whole_episodes(kernels):
    # Nothing terminates: every copy runs its 400 steps to truncation, twice.
    cfg = _config(
        2,
        4,
        LissajousCommand(),
        dict(max_separation=1e3, max_object_speed=100.0, lost_contact_seconds=None),
    )
    diff, codes, truncations = rollout(kernels, cfg, batch=4, n_steps=810, seed=3)
    assert not codes and truncations == 8


@pytest.mark.parametrize("dim,n", [(2, 3), (3, 8), (1, 5)])
def test_kernel_matches_numpy_at_batch_one(kernels, dim, n):
    # numpy sums the force over robots in another order at B = 1; the kernel follows it.
    cfg = _config(dim, n, CircleCommand(), dict(action_penalty=0.2, penetration_penalty=1.0))
    diff, _, _ = rollout(kernels, cfg, batch=1, n_steps=200, seed=dim + n)
    assert diff.compared > 0


@pytest.mark.parametrize(
    "dim,n,command",
    [(3, 64, CircleCommand()), (2, 3, RandomSmoothCommand(n_components=300))],
    ids=["64-robots", "300-components"],
)
def test_kernel_matches_numpy_long_sums(kernels, dim, n, command):
    # Sums of more than 128 terms (192 action entries; 300 sinusoids per component), where
    # numpy's pairwise summation splits the run in halves.
    cfg = _config(dim, n, command, dict(action_penalty=0.2, penetration_penalty=1.0))
    diff, _, _ = rollout(kernels, cfg, batch=3, n_steps=30, seed=n)
    assert diff.compared > 0


# ---------------------------------------------------------------------------- scenarios
# The scenario kernel (task.SCENARIOS and their knobs: the action stages, the hidden
# episode parameters, the sensor noise, drag and external force) against TransportSim.act.
NON_NOMINAL = [s for s in task.SCENARIO_NAMES if s != "nominal"]


def _elementwise(f):
    def g(x):
        x = np.asarray(x, dtype=np.float64)
        return np.array([f(v) for v in x.ravel().tolist()], dtype=np.float64).reshape(x.shape)

    return g


class _LibmNumpy:
    """numpy, with sin, cos and log computed by the C library's functions."""

    sin, cos, log = (staticmethod(_elementwise(getattr(math, f))) for f in ("sin", "cos", "log"))

    def __getattr__(self, name):
        return getattr(np, name)


def _use_libm(patch):
    # In the modules of the numpy reference only (numba's own use of numpy stays as it is).
    from cotransport_env import commands, dynamics

    for module in (task, dynamics, commands):
        patch.setattr(module, "np", _LibmNumpy())


@pytest.fixture
def libm(monkeypatch):
    """The numpy reference with libm's sin, cos and log, which the kernels call. numpy's
    x86-64 wheel computes log with its own SIMD code, 1 ulp away from libm's in about 0.3% of
    inputs on this (AVX-512) machine (its sin and cos agree with libm here, but need not
    elsewhere); the sensor noise goes through log, cos and sin (Box-Muller), the external
    force through sin. With libm's in numpy's place the step is bitwise equal."""
    _use_libm(monkeypatch)


# (scenario, dim, n_robots, command, config overrides): every knob of task.KNOBS alone and
# combined, 1D to 3D.
SCENARIO_CASES = [
    ("mismatch", 1, 2, ConstantCommand(), {}),
    ("mismatch", 3, 5, CircleCommand(), dict(speed_limit_scale=(1.0, 1.0))),  # gain only
    ("noisy", 2, 3, CircleCommand(), {}),
    ("noisy", 3, 4, LissajousCommand(), dict(position_noise=0.0)),  # velocity noise only
    ("noisy", 1, 3, ConstantCommand(), dict(velocity_noise=0.0)),  # position noise only
    ("delayed", 2, 3, CircleCommand(), dict(action_delay=(0, 3))),  # some copies undelayed
    ("delayed", 3, 5, RandomSmoothCommand(), {}),
    ("disturbed", 1, 3, PaperCommand(), dict(object_drag=0.0)),  # external force only
    ("disturbed", 2, 4, CircleCommand(), dict(disturbance_force=0.0, object_drag=1.5)),
    ("disturbed", 3, 4, LissajousCommand(), dict(disturbance_period=2.0)),
    ("failure", 2, 3, CircleCommand(), dict(failure_window=(0.0, 0.3), episode_seconds=4.0)),
    ("failure", 1, 4, ConstantCommand(), dict(failure_window=(0.0, 0.0))),  # from step 0
    (
        "hard",
        2,
        3,
        CircleCommand(),
        dict(failure_window=(0.0, 0.2), penetration_penalty=1.0, action_penalty=0.2),
    ),
    ("hard", 3, 6, LissajousCommand(), dict(failure_window=(0.0, 0.05), lost_contact_seconds=0.5)),
    ("hard", 1, 2, RandomSmoothCommand(n_components=5), dict(failure_window=(0.0, 0.1))),
    (
        "hard",
        2,
        3,
        PaperCommand(),
        dict(start="paper", max_separation=3.0, action_delay=(2, 2), failure_window=(0.0, 0.1)),
    ),
    # 9 robots: at B = 1 the force's sum over robots runs in blocks of 8 (see compiled).
    ("hard", 2, 9, CircleCommand(), dict(failure_window=(0.0, 0.1), max_separation=3.0)),
    # Every knob neutral but disturbance_period (no force to time): the scenario kernel with
    # nothing on. The nominal kernel's own bitwise test is test_nominal_step_is_bitwise_...
    ("nominal", 2, 3, CircleCommand(), dict(disturbance_period=3.0)),
    # The observation options (the scenario kernel writes them after the fixed fields).
    ("nominal", 2, 3, CircleCommand(), dict(observe_last_actions=2, observe_robot_velocity=True)),
    ("noisy", 3, 4, LissajousCommand(), dict(observe_robot_velocity=True)),
    ("delayed", 1, 3, ConstantCommand(), dict(observe_last_actions=3)),
    (
        "hard",
        2,
        3,
        CircleCommand(),
        dict(failure_window=(0.0, 0.2), observe_last_actions=1, observe_robot_velocity=True),
    ),
]


def _scenario_id(case):
    scenario, d, n, command, overrides = case
    return f"{scenario}-{d}d-{n}-{command.name}-" + "-".join(sorted(overrides)) or "preset"


def _scenario_config(case):
    scenario, d, n, command, overrides = case
    return _config(d, n, command, dict(scenario=scenario, **overrides))


@pytest.mark.parametrize("batch", [1, 7])
@pytest.mark.parametrize("case", SCENARIO_CASES, ids=map(_scenario_id, SCENARIO_CASES))
def test_scenario_step_is_bitwise_from_the_same_state(kernels, libm, case, batch):
    # The numpy world copied into the kernel's before every step: the step alone, bitwise
    # (with libm's transcendental functions in numpy, see the fixture), episode ends and
    # numpy resets included; the delay line, the failures and the noise keys are part of it.
    cfg = _scenario_config(case)
    n, d = cfg.n_robots, cfg.dim
    ref = TransportSim(cfg, batch_size=batch, backend="numpy")
    fast = TransportSim(cfg, batch_size=batch)
    assert fast.backend == "numba"
    ref.reset_many(range(batch), [np.random.default_rng(s) for s in range(batch)])
    out = Outputs(batch, n, d, ref.layout.size)
    rng = np.random.default_rng(batch)
    seed, ends, failed = 100, 0, 0
    for step in range(120):
        for name in STATE + SCENARIO:
            getattr(fast, name)[...] = getattr(ref, name)
        if step % 17 == 0:  # a push held for a while (episodes end), plus noise
            push = rng.uniform(-1.5, 1.5, (batch, n * d))
        action = push + rng.normal(0.0, 0.7, (batch, n * d))
        failure = ref.episode_failure
        failed += int(np.sum((failure[:, 0] >= 0) & (ref.steps >= failure[:, 1])))
        res, terms, obs = reference_step(ref, action)
        assert kernel_step(kernels, fast, action, out) == -1
        for name in STATE + SCENARIO:
            np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), name)
        for name, got, want in [
            ("obs", out.obs, obs),
            ("reward", out.reward, res.reward),
            ("terms", out.terms, terms),
            ("err", out.err, res.tracking_error),
            ("pen", out.pen, res.penetration),
            ("code", out.code, res.termination_code),
            ("terminated", out.terminated, res.terminated),
            ("truncated", out.truncated, res.truncated),
        ]:
            np.testing.assert_array_equal(got, want, f"{name} at step {step}")
        ended = np.flatnonzero(res.terminated | res.truncated)
        if ended.size:
            ends += ended.size
            ref.reset_many(ended, [np.random.default_rng(seed + j) for j in range(ended.size)])
            seed += ended.size
    assert ends > 0
    if cfg.robot_failure and cfg.failure_window[1] <= 0.3:
        assert failed > 0


NOMINAL_STEP_CASES = [
    (1, 2, ConstantCommand(), {}),
    (2, 3, CircleCommand(), dict(action_penalty=0.1, penetration_penalty=1.0)),
    (2, 3, PaperCommand(), dict(start="paper", max_separation=3.0)),
    (3, 4, LissajousCommand(), {}),
    (2, 9, RandomSmoothCommand(n_components=5), {}),  # the force's sum in blocks of 8 at B = 1
]


@pytest.mark.parametrize("batch", [1, 7])
@pytest.mark.parametrize(
    "dim,n,command,overrides", NOMINAL_STEP_CASES,
    ids=[f"{c[0]}d-{c[1]}-{c[2].name}" for c in NOMINAL_STEP_CASES],
)  # fmt: skip
def test_nominal_step_is_bitwise_from_the_same_state(kernels, libm, dim, n, command, overrides,
                                                     batch):  # fmt: skip
    """The nominal kernel (control_step, what the envs run without a scenario) from the numpy
    world copied into it before every step: every state array and output entry equal, zero
    unequal entries (the rollouts' 1e-12 covers the resets' ulps, not the step)."""
    cfg = _config(dim, n, command, overrides)
    assert cfg.is_nominal
    ref = TransportSim(cfg, batch_size=batch, backend="numpy")
    fast = TransportSim(cfg, batch_size=batch)
    assert fast.backend == "numba" and fast._kernel is kernels.control_step
    ref.reset_many(range(batch), [np.random.default_rng(s) for s in range(batch)])
    out = Outputs(batch, n, dim)
    rng = np.random.default_rng(batch + n)
    seed, ends, compared = 100, 0, 0
    for step in range(150):
        for name in STATE:
            getattr(fast, name)[...] = getattr(ref, name)
        if step % 17 == 0:
            push = rng.uniform(-1.5, 1.5, (batch, n * dim))
        action = push + rng.normal(0.0, 0.7, (batch, n * dim))
        res, terms, obs = reference_step(ref, action)
        assert kernel_step(kernels, fast, action, out) == -1
        pairs = [*((name, getattr(fast, name), getattr(ref, name)) for name in STATE),
                 ("obs", out.obs, obs), ("reward", out.reward, res.reward),
                 ("terms", out.terms, terms), ("err", out.err, res.tracking_error),
                 ("pen", out.pen, res.penetration), ("code", out.code, res.termination_code),
                 ("terminated", out.terminated, res.terminated),
                 ("truncated", out.truncated, res.truncated)]  # fmt: skip
        for name, got, want in pairs:
            unequal = np.count_nonzero(~((got == want) | (np.isnan(got) & np.isnan(want)))
                                       if got.dtype.kind == "f" else got != want)  # fmt: skip
            assert unequal == 0, f"{name}: {unequal} entries not bitwise equal at step {step}"
            compared += got.size
        ended = np.flatnonzero(res.terminated | res.truncated)
        if ended.size:
            ends += ended.size
            ref.reset_many(ended, [np.random.default_rng(seed + j) for j in range(ended.size)])
            seed += ended.size
    assert ends > 0 and compared > 0


@pytest.mark.parametrize("case", SCENARIO_CASES, ids=map(_scenario_id, SCENARIO_CASES))
def test_scenario_step_with_numpys_own_functions(kernels, case):
    # The same, with numpy's own log (and sin, cos): where they round differently from libm
    # (the noise's log in about 0.3% of draws here), the observation differs by an ulp of
    # the noise, so everything is held to 1e-15 relative (|x - y| <= 1e-15 (1 + |y|)).
    cfg = _scenario_config(case)
    n, d = cfg.n_robots, cfg.dim
    batch = 16
    ref = TransportSim(cfg, batch_size=batch, backend="numpy")
    fast = TransportSim(cfg, batch_size=batch)
    ref.reset_many(range(batch), [np.random.default_rng(s) for s in range(batch)])
    out = Outputs(batch, n, d, ref.layout.size)
    rng = np.random.default_rng(0)
    unequal = 0
    for step in range(60):
        for name in STATE + SCENARIO:
            getattr(fast, name)[...] = getattr(ref, name)
        action = rng.uniform(-1.5, 1.5, (batch, n * d))
        res, terms, obs = reference_step(ref, action)
        assert kernel_step(kernels, fast, action, out) == -1
        for name, got, want in [
            *((name, getattr(fast, name), getattr(ref, name)) for name in STATE + SCENARIO),
            ("obs", out.obs, obs),
            ("reward", out.reward, res.reward),
            ("err", out.err, res.tracking_error),
        ]:
            if got.dtype.kind in "biu":
                np.testing.assert_array_equal(got, want, name)
                continue
            bound = 1e-15 * (1.0 + np.abs(want))
            assert np.all(np.abs(got - want) <= bound), f"{name} at step {step}"
            unequal += int(np.count_nonzero(got != want))
        ended = np.flatnonzero(res.terminated | res.truncated)
        if ended.size:
            ref.reset_many(ended, [np.random.default_rng(step * 50 + j) for j in ended])
    print(f"entries not bitwise equal: {unequal}")


@pytest.mark.parametrize("case", SCENARIO_CASES, ids=map(_scenario_id, SCENARIO_CASES))
def test_scenario_rollout_matches_numpy(kernels, case):
    # Long rollouts, every reset through reset_rows with the scenario's draws (hidden
    # parameters, an empty delay line, noise at reset): the kernel's world and outputs stay
    # within 1e-12 of numpy's (they differ by the reset's log1p/power ulps and the noise's).
    cfg = _scenario_config(case)
    stats = {}
    diff, codes, _ = rollout(kernels, cfg, batch=7, n_steps=250, seed=cfg.dim, stats=stats)
    assert diff.compared > 0 and codes and stats["resets"] > 7
    if cfg.robot_failure:
        assert stats["failed"] > 0, "the rollout should reach some failures"
    if cfg.action_delay != (0, 0):
        assert stats["delayed"] > 0
    print(f"max rel diff {diff.max:.3g}, unequal {diff.unequal} of {diff.compared}, {stats}")


@pytest.mark.parametrize("scenario", NON_NOMINAL)
@pytest.mark.parametrize("dim,n", [(1, 2), (2, 3), (3, 4)])
def test_reset_rows_matches_reset_many_in_scenarios(kernels, scenario, dim, n):
    # Partial resets in any order, negative indices too: the reset rows get their hidden
    # parameters, an empty delay line and the noisy first observation, the others keep theirs.
    cfg = _config(dim, n, CircleCommand(), dict(scenario=scenario, start_velocity_noise=0.3))
    batch = 9
    ref = TransportSim(cfg, batch_size=batch, backend="numpy")
    fast = TransportSim(cfg, batch_size=batch, backend="numpy")
    junk = np.random.default_rng(1).normal(size=ref.action_history.shape)  # a used line
    order = np.random.default_rng(dim * 10 + n)
    diff = Diff()
    for rep in range(6):
        if rep == 0:
            rows = list(range(batch))
        else:
            rows = order.choice(batch, size=rep + 1, replace=False).tolist()
            rows[0] -= batch
        ref.action_history[...] = junk
        fast.action_history[...] = junk
        seeds = [rep * 1000 + j for j in range(len(rows))]
        ref.reset_many(rows, [np.random.default_rng(s) for s in seeds])
        outputs = kernel_reset(kernels, fast, rows, [np.random.default_rng(s) for s in seeds])
        check_reset(diff, fast, ref, rows, outputs, f"reset {rep}")
        kept = np.setdiff1d(np.arange(batch), np.asarray(rows) % batch)
        np.testing.assert_array_equal(fast.action_history[rows], 0.0)
        np.testing.assert_array_equal(fast.action_history[kept], junk[kept])
    assert diff.compared > 0
    if dim == 1 and scenario not in ("noisy", "hard"):  # no log1p, power or log rounding
        assert diff.unequal == 0


def test_sensor_noise_is_task_sensor_normals(kernels, monkeypatch):
    # The observe kernel on a world at rest at the origin with unit noise observes the noise
    # itself: task.sensor_normals of each copy's key, step and stream, for every size.
    spec = np.zeros(compiled.N_SCENARIO)
    spec[compiled.S_POSITION_NOISE] = spec[compiled.S_VELOCITY_NOISE] = 1.0
    rng = np.random.default_rng(0)
    m = 3000
    keys = (rng.random(m) * 2.0**53).astype(np.uint64)
    steps = rng.integers(0, 10**6, m)
    counts = [0, 0]
    for n, d in [(2, 1), (3, 1), (2, 2), (3, 2), (4, 3), (5, 3)]:
        obs = np.empty((m, (n + 4) * d))
        zeros = np.zeros((m, d))
        none = np.zeros((m, 0, n, d)), np.zeros((m, n, d))  # no observation option
        kernels.observe(
            np.zeros((m, n, d)), zeros, zeros, zeros, zeros, steps, keys, *none, spec, obs
        )
        got = (obs[:, : n * d], obs[:, n * d : (n + 1) * d], obs[:, (n + 3) * d :])
        for mode in ("numpy", "libm"):
            with monkeypatch.context() as patch:
                if mode == "libm":
                    _use_libm(patch)
                want = (
                    task.sensor_normals(keys, steps, 0, n * d),
                    task.sensor_normals(keys, steps, 1, d),
                )
            for g, w in zip(got, (want[0], want[1], want[1]), strict=True):
                if mode == "libm":
                    np.testing.assert_array_equal(g, w)
                else:  # numpy's SIMD log: an ulp here and there (see the libm fixture)
                    np.testing.assert_allclose(g, w, rtol=1e-15, atol=1e-15)
                    counts[0] += int(np.count_nonzero(g != w))
                    counts[1] += g.size
    assert counts[0] < 0.02 * counts[1], counts
    print(f"normals not bitwise equal to numpy's: {counts[0]} of {counts[1]}")


@pytest.mark.parametrize("case", SCENARIO_CASES, ids=map(_scenario_id, SCENARIO_CASES))
def test_scenario_spec_is_what_the_sim_evaluates(case):
    cfg = _scenario_config(case)
    sim = TransportSim(cfg, batch_size=2, backend="numpy")
    spec = compiled.scenario_spec(cfg)
    assert spec.shape == (compiled.N_SCENARIO,) == (len(compiled.SCENARIO_NAMES),)
    stages = {st.name for st in sim._stages}
    params = {p.name for p in sim._episode_params}
    sensors = {sensor.knob for _, sensor in sim._sensors}
    assert spec[compiled.S_HAS_SPEED_LIMITS] == ("speed_limits" in stages)
    assert spec[compiled.S_DELAY_LINE] == sim.action_history.shape[1] * ("delay" in stages)
    assert spec[compiled.S_HAS_FAILURE] == ("failure" in stages)
    assert spec[compiled.S_HAS_CONTACT_GAIN] == sim._gain_varies == ("contact_gain" in params)
    assert spec[compiled.S_OBJECT_DRAG] == cfg.object_drag
    assert spec[compiled.S_HAS_FORCE] == sim._force
    if sim._force:
        assert spec[compiled.S_OMEGA] == sim._force_spec()[2]
    for knob, entry in (
        ("position_noise", "S_POSITION_NOISE"),
        ("velocity_noise", "S_VELOCITY_NOISE"),
    ):
        assert spec[getattr(compiled, entry)] == (getattr(cfg, knob) if knob in sensors else 0.0)
    assert spec[compiled.S_PARAMETER_UNIFORMS] == sum(
        p.n_uniforms(cfg) for p in sim._episode_params
    )
    # The sim's scenario arrays are the kernel's, in its order.
    assert set(SCENARIO) == {p.array for p in task.EPISODE_PARAMETERS} | {
        "action_history",
        "last_actions",
        "robot_vel",
    }
    for f in task.OBSERVATION:
        if f.option is not None:
            assert spec[compiled.SCENARIO_NAMES.index(f.option)] == f.count(cfg)
    fast = TransportSim(cfg, batch_size=2)
    assert fast.backend == "numba"
    kernels = compiled.load_kernels()
    assert fast._kernel is (
        kernels.control_step if runs_nominal_kernel(cfg) else kernels.scenario_step
    )


@pytest.mark.parametrize("batch", [1, 20])
def test_scenario_step_with_everything_off_is_control_step(kernels, batch):
    # Two kernels from one template (cotransport_env/kernel_template.py.in): with the
    # nominal spec, scenario_step is
    # control_step, bitwise.
    cfg = _config(2, 3, CircleCommand(), dict(action_penalty=0.1, penetration_penalty=1.0))
    sims = [TransportSim(cfg, batch_size=batch) for _ in range(2)]
    for sim in sims:
        sim.reset_many(range(batch), [np.random.default_rng(s) for s in range(batch)])
    outs = [Outputs(batch, 3, 2) for _ in sims]
    rng = np.random.default_rng(0)
    for _ in range(50):
        action = rng.uniform(-1.5, 1.5, (batch, 6))
        kernel_step(kernels, sims[0], action, outs[0])
        kernel_step(kernels, sims[1], action, outs[1], scenario=compiled.scenario_spec(cfg))
        for name in STATE:
            np.testing.assert_array_equal(getattr(sims[0], name), getattr(sims[1], name))
        for got, want in zip(outs[0].args(), outs[1].args(), strict=True):
            np.testing.assert_array_equal(got, want)


def _reset_commands(d):
    return [
        PaperCommand(speed=0.8),
        ConstantCommand(),
        ConstantCommand(speed=(0.2, 0.9), velocity=[0.6, -0.3, 0.2][:d]),
        CircleCommand(),
        LissajousCommand(speed=(0.4, 0.8)),
        RandomSmoothCommand(n_components=1),
        RandomSmoothCommand(n_components=3),
        RandomSmoothCommand(speed=0.7, n_components=9),
        RandomSmoothCommand(n_components=130),  # pairwise sums split above 128 terms
    ]


RESET_CASES = [
    (start, d, n, command)
    for start, shapes in (
        ("random", [(1, 2), (1, 5), (2, 3), (2, 8), (3, 4), (3, 8)]),
        ("paper", [(2, 3)]),  # defined for dim 2, N 3 only
    )
    for d, n in shapes
    for command in _reset_commands(d)
]
RESET_DIFF = Diff()  # over every case: printed by the last one


def _reset_id(case):
    start, d, n, command = case
    extra = ""
    if isinstance(command, RandomSmoothCommand):
        extra = str(command.n_components)
    elif isinstance(command, ConstantCommand) and command.velocity is not None:
        extra = "-fixed"
    return f"{start}-{d}d-{n}-{command.name}{extra}"


@pytest.mark.parametrize("start,dim,n,command", RESET_CASES, ids=map(_reset_id, RESET_CASES))
def test_reset_rows_matches_reset_many(kernels, start, dim, n, command):
    cfg = _config(dim, n, command, dict(start=start, start_velocity_noise=0.3))
    batch = 12
    ref = TransportSim(cfg, batch_size=batch, backend="numpy")
    fast = TransportSim(cfg, batch_size=batch, backend="numpy")
    order = np.random.default_rng(dim * 100 + n)
    diff = Diff()
    for rep in range(8):
        if rep % 2 == 0:  # every row, in order
            rows = list(range(batch))
        else:  # a few rows in any order, negative indices too (numpy's indexing)
            rows = order.choice(batch, size=rep, replace=False).tolist()
            rows[0] -= batch
        seeds = [rep * 1000 + j for j in range(len(rows))]
        ref.reset_many(rows, [np.random.default_rng(s) for s in seeds])
        outputs = kernel_reset(kernels, fast, rows, [np.random.default_rng(s) for s in seeds])
        check_reset(diff, fast, ref, rows, outputs, f"reset {rep}")
        check_reset(RESET_DIFF, fast, ref, rows, outputs, f"reset {rep}")
    assert diff.compared > 0
    if dim == 1:  # no log1p or power rounding reaches the state in 1D (see compiled)
        assert diff.unequal == 0
    print(f"max rel diff {diff.max:.3g}, abs {diff.max_abs:.3g}, unequal {diff.unequal}")
    if (start, dim, n, command) == RESET_CASES[-1]:
        d = RESET_DIFF
        print(
            f"all reset cases: max rel diff {d.max:.3g}, abs {d.max_abs:.3g}, "
            f"unequal {d.unequal} of {d.compared}"
        )


@pytest.mark.parametrize("start,dim,n,command", RESET_CASES, ids=map(_reset_id, RESET_CASES))
def test_reset_uniforms(start, dim, n, command):
    from cotransport_env.task import STARTS

    cfg = _config(dim, n, command, dict(start=start))
    want = (STARTS[start].n_uniforms(cfg), command.n_uniforms(dim))
    assert compiled.reset_uniforms(cfg) == want
    kind, k_start, consts = compiled.start_spec(cfg)
    assert k_start == want[0]
    assert kind == (compiled.START_PAPER if start == "paper" else compiled.START_RANDOM)
    np.testing.assert_array_equal(
        consts[:3], [cfg.contact_radius, cfg.start_position_noise, cfg.start_velocity_noise]
    )


def test_reset_uniforms_of_user_code(monkeypatch):
    from cotransport_env import task

    class MyCircle(CircleCommand):
        pass

    assert compiled.reset_uniforms(_config(2, 3, MyCircle(), {})) is None
    cfg = _config(2, 3, CircleCommand(), {})
    rule = task.STARTS["random"]
    monkeypatch.setitem(task.STARTS, "random", task.StartRule("random", "", rule.n_uniforms, print))
    assert compiled.start_spec(cfg) is None and compiled.reset_uniforms(cfg) is None


@pytest.mark.parametrize("scenario", ["nominal", "hard"])
def test_reset_rows_refuses_bad_arguments(kernels, scenario):
    cfg = _config(2, 3, CircleCommand(), dict(scenario=scenario))
    sim = TransportSim(cfg, batch_size=4, backend="numpy")
    start_kind, k_start, start_consts = compiled.start_spec(cfg)
    kind, consts = compiled.command_spec(cfg.command, 2)
    u = draw_uniforms(sim, [np.random.default_rng(0), np.random.default_rng(1)])
    out = (np.empty((2, sim.layout.size)), np.empty(2), np.empty((2, 3)))
    spec = compiled.scenario_spec(cfg)

    def call(u=u, idx=(0, 1), start_kind=start_kind, k_start=k_start, consts=consts, out=out,
             keys=sim.episode_noise_key, spec=spec):  # fmt: skip
        kernels.reset_rows(
            u, np.asarray(idx, dtype=np.int64), start_kind, k_start, sim.directions,
            start_consts, kind, consts, *(getattr(sim, name) for name in STATE), *out, keys,
            sim.last_actions, sim.robot_vel, spec,
        )  # fmt: skip

    before = {name: getattr(sim, name).copy() for name in STATE}
    with pytest.raises(ValueError, match="columns"):
        call(u=u[:, 1:])
    with pytest.raises(ValueError, match="scenario"):
        call(spec=spec[:-1])
    if scenario == "hard":  # the hidden parameters' uniforms are counted; noise keys needed
        # gain 1, speed scales N, delay 1, force amplitudes and phases 2 d, failure 2, key 1
        assert u.shape[1] == sum(compiled.reset_uniforms(cfg)) + 1 + 3 + 1 + 2 + 2 + 2 + 1
        with pytest.raises(ValueError, match="columns"):
            call(spec=compiled.scenario_spec(cfg.replace(scenario="noisy")))
        with pytest.raises(ValueError, match="shapes"):
            call(keys=sim.episode_noise_key[:3])
    with pytest.raises(ValueError, match="k_start"):
        call(k_start=k_start - 1)
    with pytest.raises(ValueError, match="start_kind"):
        call(start_kind=2)
    with pytest.raises(ValueError, match="consts"):
        call(consts=consts[:2])
    with pytest.raises(ValueError, match="shapes"):
        call(out=(out[0][:, 1:], out[1], out[2]))
    with pytest.raises(IndexError):
        call(idx=(0, 4))
    with pytest.raises(IndexError):
        call(idx=(-5, 0))
    for name in STATE:  # nothing written
        np.testing.assert_array_equal(getattr(sim, name), before[name], err_msg=name)
    call(idx=(-1, 0))
    assert sim.command_params[3].tolist() != before["command_params"][3].tolist()
    call(idx=(), u=u[:0], out=(out[0][:0], out[1][:0], out[2][:0]))  # no rows: no-op


@pytest.mark.parametrize("scenario", ["nominal", "hard"])
def test_non_finite_action_changes_nothing(kernels, scenario):
    cfg = _config(2, 3, CircleCommand(), dict(scenario=scenario))
    sim = TransportSim(cfg, batch_size=6)
    sim.reset_many(range(6), [np.random.default_rng(s) for s in range(6)])
    out = Outputs(6, 3, 2)
    action = np.random.default_rng(0).uniform(-1, 1, (6, 6))
    assert kernel_step(kernels, sim, action, out) == -1  # one ordinary step first
    action[4, 1] = np.inf
    action[2, 5] = np.nan
    before = {name: getattr(sim, name).copy() for name in STATE + SCENARIO}
    outputs = [a.copy() for a in out.args()]
    assert kernel_step(kernels, sim, action, out) == 2
    for name in STATE + SCENARIO:  # the delay line included
        np.testing.assert_array_equal(getattr(sim, name), before[name], err_msg=name)
    for got, want in zip(out.args(), outputs, strict=True):
        np.testing.assert_array_equal(got, want)
    action[2, 5] = 0.0
    assert kernel_step(kernels, sim, action, out) == 4


def test_inconsistent_shapes_raise(kernels):
    cfg = _config(2, 3, CircleCommand(), {})
    sim = TransportSim(cfg, batch_size=2)
    sim.reset_many(range(2), [np.random.default_rng(s) for s in range(2)])
    with pytest.raises(ValueError, match="shapes"):
        kernel_step(kernels, sim, np.zeros((2, 5)), Outputs(2, 3, 2))
    with pytest.raises(ValueError, match="columns"):  # circle parameters, paper kind
        kernel_step(kernels, sim, np.zeros((2, 6)), Outputs(2, 3, 2), spec=(0, np.ones(2)))


def test_scenario_step_refuses_bad_arguments(kernels):
    cfg = _config(2, 3, CircleCommand(), dict(scenario="hard", action_delay=(0, 2)))
    sim = TransportSim(cfg, batch_size=2)
    sim.reset_many(range(2), [np.random.default_rng(s) for s in range(2)])
    spec = compiled.scenario_spec(cfg)
    before = {name: getattr(sim, name).copy() for name in STATE + SCENARIO}

    def step(**arrays):
        for name, value in arrays.items():
            setattr(sim, name, value)
        try:
            return kernel_step(kernels, sim, np.zeros((2, 6)), Outputs(2, 3, 2), scenario=spec)
        finally:
            for name in arrays:
                setattr(sim, name, before[name].copy())

    with pytest.raises(ValueError, match="scenario"):
        kernel_step(kernels, sim, np.zeros((2, 6)), Outputs(2, 3, 2), scenario=spec[:-1])
    for name, bad in [
        ("episode_contact_gain", np.ones(3)),
        ("episode_speed_scale", np.ones((2, 2))),
        ("episode_action_delay", np.ones(1, dtype=np.int64)),
        ("action_history", np.zeros((2, 1, 3, 2))),  # spec: a delay line of 2
        ("episode_failure", np.zeros((2, 1), dtype=np.int64)),
        ("episode_force_amplitude", np.zeros((2, 3))),
        ("episode_force_phase", np.zeros((1, 2))),
        ("episode_noise_key", np.zeros(1, dtype=np.uint64)),
    ]:
        with pytest.raises(ValueError, match="shapes"):
            step(**{name: bad})
    with pytest.raises(ValueError, match="action_delay"):  # longer than the delay line
        step(episode_action_delay=np.array([0, 3]))
    with pytest.raises(ValueError, match="robot"):
        step(episode_failure=np.array([[0, 0], [3, 0]]))
    for name in STATE + SCENARIO:  # nothing moved
        np.testing.assert_array_equal(getattr(sim, name), before[name], err_msg=name)
    assert step() == -1


def test_command_spec():
    assert compiled.command_spec(CircleCommand(), 2)[0] == compiled.KIND_CIRCLE
    assert compiled.command_spec(ConstantCommand(), 1)[0] == compiled.KIND_CONSTANT
    assert compiled.command_spec(LissajousCommand(), 3)[0] == compiled.KIND_LISSAJOUS
    kind, consts = compiled.command_spec(PaperCommand(speed=0.5, angular_frequency=0.2), 2)
    assert kind == compiled.KIND_PAPER
    np.testing.assert_array_equal(consts, [0.5, 0.2])
    kind, consts = compiled.command_spec(
        RandomSmoothCommand(speed=0.9, angular_frequency=(0.2, 0.5), n_components=4), 3
    )
    assert kind == compiled.KIND_RANDOM_SMOOTH
    np.testing.assert_array_equal(consts, [4.0, 0.9, 0.2, 0.5])
    # What from_uniforms needs follows what the step reads.
    np.testing.assert_array_equal(
        compiled.command_spec(CircleCommand(speed=(0.5, 0.7), radius=(2.0, 3.0)), 2)[1],
        [0.5, 0.7, 2.0, 3.0],
    )
    np.testing.assert_array_equal(
        compiled.command_spec(LissajousCommand(speed=(0.4, 0.8), period=(10.0, 20.0)), 1)[1],
        [0.4, 0.8, 10.0, 20.0],
    )
    np.testing.assert_array_equal(
        compiled.command_spec(ConstantCommand(speed=(0.3, 0.6)), 2)[1], [0.3, 0.6, 0.0, 0.0, 0.0]
    )
    np.testing.assert_array_equal(
        compiled.command_spec(ConstantCommand(velocity=[0.5, -0.2]), 2)[1],
        [0.5, 1.0, 1.0, 0.5, -0.2],
    )
    with pytest.raises(ValueError, match="length"):  # a fixed velocity of another dim
        compiled.command_spec(ConstantCommand(velocity=[0.5, -0.2]), 3)

    class MyCircle(CircleCommand):  # a subclass is user code: not compiled
        pass

    assert compiled.command_spec(MyCircle(), 2) is None


def test_step_params():
    cfg = TransportConfig(lost_contact_seconds=None, termination_penalty=2.0)
    p = compiled.step_params(cfg)
    assert p.shape == (len(compiled.PARAM_NAMES),) and p.dtype == np.float64
    assert p[compiled.P_LOST_CONTACT_STEPS] == -1
    assert p[compiled.P_N_SUBSTEPS] == cfg.n_substeps
    assert p[compiled.P_EPISODE_STEPS] == cfg.episode_steps
    assert p[compiled.P_TERM_SCALE] == -2.0 * cfg.command_bounds.speed
    assert p[compiled.P_SEP2] == cfg.max_separation**2
    assert compiled.step_params(TransportConfig())[compiled.P_LOST_CONTACT_STEPS] == 100


def test_disabled_by_environment(kernels, monkeypatch):
    monkeypatch.setenv(compiled.DISABLE_ENV_VAR, "1")
    assert compiled.AVAILABLE is False
    with pytest.raises(ImportError, match="disabled"):
        compiled.load_kernels()
    monkeypatch.delenv(compiled.DISABLE_ENV_VAR)
    assert compiled.AVAILABLE is True


def _run(code, env_update, cwd):
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.pop(compiled.DISABLE_ENV_VAR, None)
    env.update(env_update, PYTHONDONTWRITEBYTECODE="1")
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout + proc.stderr


def test_import_without_numba(tmp_path):
    out = _run(
        """
        import sys
        sys.modules["numba"] = None  # numba not installed
        import cotransport_env.compiled as c
        assert c.AVAILABLE is False
        try:
            c.load_kernels()
        except ImportError as exc:
            print("refused:", exc)
        """,
        {},
        tmp_path,
    )
    assert "refused:" in out


def test_read_only_install_caches_in_user_dir(tmp_path):
    # The package in a directory where numba cannot write __pycache__: here a *file* of that
    # name (which stops root too) in a read-only package directory. numba falls back to its
    # user-wide cache ($XDG_CACHE_HOME/numba); with no writable place at all the kernels still
    # load, uncached. Only the small observe kernel is compiled (cheap).
    ro = tmp_path / "ro"
    package = ro / "cotransport_env"
    shutil.copytree(
        os.path.dirname(os.path.abspath(compiled.__file__)),
        package,
        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"),
    )
    (package / "__pycache__").write_text("not a directory")
    cache = tmp_path / "cache"
    code = """
        import warnings
        import numpy as np
        import cotransport_env.compiled as c
        assert c.__file__.startswith(ROOT), c.__file__
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            k = c.load_kernels()
        obs = np.zeros((2, 14))
        z = np.zeros((2, 2))
        k.observe(np.ones((2, 3, 2)), z, z + 1.0, z + 2.0, z, np.zeros(2, dtype=np.int64),
                  np.zeros(2, dtype=np.uint64), np.zeros((2, 0, 3, 2)), np.zeros((2, 3, 2)),
                  np.zeros(c.N_SCENARIO), obs)  # fmt: skip
        assert obs[0, :6].tolist() == [1.0] * 6 and obs[0, 6:].tolist() == [
            1.0, 1.0, 2.0, 2.0, 0.0, 0.0, -1.0, -1.0]
        print("cached", k.cached, [str(w.message)[:60] for w in caught])
        """.replace("ROOT", repr(str(ro)))
    package.chmod(0o555)
    try:
        out = _run(
            code, {"PYTHONPATH": str(ro), "XDG_CACHE_HOME": str(cache), "HOME": str(tmp_path)}, ro
        )
        assert "cached True" in out, out
        assert list(cache.glob("numba/*/_kernels._observe-*.nbi")), out
        blocked = str(package / "__pycache__" / "x")  # under a file: cannot be created
        out = _run(code, {"PYTHONPATH": str(ro), "XDG_CACHE_HOME": blocked, "HOME": blocked}, ro)
        assert "cached False" in out and "cannot cache" in out, out
    finally:
        package.chmod(0o755)


def test_default_backend_setting():
    assert compiled.default_backend() is None
    try:
        assert compiled.set_default_backend("numpy") is None
        assert compiled.default_backend() == "numpy"
        with pytest.raises(ValueError, match="backend"):
            compiled.set_default_backend("cuda")
        assert compiled.default_backend() == "numpy"
    finally:
        compiled.set_default_backend(None)
