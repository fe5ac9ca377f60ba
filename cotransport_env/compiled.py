"""numba-compiled kernels for the built-in command families, starts and scenarios: a control
step (``TransportSim.act``: the action stages, ``TransportSim.step`` and
``TransportSim.observation`` in one call) and a reset (``TransportSim.reset_many`` after the
random draws and the scenario's hidden parameters, with the observation, tracking error and
penetration of the reset copies).

The nominal task steps with ``control_step``; a scenario (``cotransport_env.task.SCENARIOS``:
any knob off its neutral value) with ``scenario_step``, which also takes the sim's hidden
episode parameters and delay line (:data:`cotransport_env.sim.SCENARIO_ARRAYS`) and
:func:`scenario_spec`: per-robot speed limits, the action delay line, the failing robot, a
contact gain per copy, drag and the external force (then classical RK4 on ``(q, v)``, as
``dynamics._step_rk4``), and the sensor noise of ``task.sensor_normals`` on the observation.
The nominal kernel is the one from before the scenarios, unchanged (a shared body cost its
first compile or its step, see ``_scenario_step``); the scenario kernel repeats it with the
scenario's additions, and the tests hold both to the numpy reference. The hidden parameters
are drawn on the host, by the declaration's own ``EpisodeParameter.draw``
(``TransportSim._draw_parameters``), before ``reset_rows``.

The numpy code of :mod:`cotransport_env.sim` and :mod:`cotransport_env.dynamics` is the
reference; the kernels here repeat its arithmetic scalar by scalar, in the same order, so that
results agree bitwise (``tests/test_compiled.py`` holds them within ``1e-12`` over long
rollouts and records the differences). Where the numpy reference's summation order is not
left to right it is reproduced too:

- ``np.einsum`` over a short contiguous axis (``"bnd,bnd->bn"``, ``"bd,bd->b"``) sums in two
  interleaved lanes (numpy's SIMD loop with two doubles per vector, no FMA: x86-64 wheels):
  ``x0 + x1`` for two components, ``(x0 + x2) + x1`` for three;
- the force's sum over robots (``"dnb,nb->db"``) is left to right when the batch axis is the
  contiguous inner loop, i.e. for ``B > 1``; at ``B = 1`` numpy sums over the robots with the
  same two-lane loop, and so does the kernel;
- ``ndarray.sum``/``mean`` over an axis (penetration sum, action mean, ``random_smooth``'s sum
  over components) is numpy's pairwise summation.

The step is measured bitwise equal on x86-64 (numpy 2.4 wheel). The reset is bitwise equal
except where numpy's own ``log1p`` (Box-Muller normals) and ``power`` (the ball radius
``u ** (1/3)`` in 3D) differ from libm's, which numba calls: numpy's x86-64 wheel evaluates
them with its SIMD (SVML) code on AVX-512 machines, 1 ulp apart from libm in about 7% and 6%
of inputs. Those ulps reach the state in 2D and 3D (relative differences of a few ``1e-16``,
``tests/test_compiled.py`` prints them); in 1D a normalised normal is ``+-1`` and the radius
``u`` itself, so the reset is bitwise equal there. With libm's ``log1p`` in numpy's place the
2D reset is bitwise equal too (checked once by hand). Where numpy's ``einsum`` loop fuses
multiply-adds (its aarch64 SIMD code does) or uses wider vectors, or numba's ``sin``/``cos``
differ from numpy's, results may differ by a few ulps (far inside the tests' ``1e-12``).

The scenario step is bitwise equal too, except the sensor noise: its Box-Muller takes
``np.log`` of the uniforms, and numpy's SIMD ``log`` is 1 ulp apart from libm's in about 0.3%
of inputs here, so a noisy observation entry differs by an ulp of the noise there (about
``1e-17``; the state, reward and info are not affected). The external force's ``np.sin``
equals libm's ``sin`` on this machine; where it does not, the disturbed state differs by a few
ulps. With libm's ``sin``, ``cos`` and ``log`` in numpy's place the scenario step is bitwise
equal everywhere (``tests/test_compiled.py`` checks both ways).

numba is optional and imported only by :func:`load_kernels`: ``import cotransport_env.compiled``
works without it. :data:`AVAILABLE` says whether it can be used (numba imports and
``COTRANSPORT_DISABLE_NUMBA`` is not ``1``); reading it imports numba once.

Compiled code is cached on disk (``cache=True``). numba writes the cache next to this file
(``__pycache__``); where that is not writable (a read-only install) numba itself falls back to
its user-wide cache directory (``$XDG_CACHE_HOME/numba``, default ``~/.cache/numba``), and
``NUMBA_CACHE_DIR`` overrides both. If no location is writable at all the kernels are compiled
without a cache (every process compiles them again) and a warning says so.

Public API
----------
- :data:`AVAILABLE`, :func:`load_kernels` (returns a namespace with ``control_step``,
  ``scenario_step``, ``reset_rows`` and ``observe``, see :func:`load_kernels`);
- :func:`command_spec` ``(command, dim) -> (kind, consts) | None``;
- :func:`start_spec` ``(config) -> (start_kind, k_start, start_consts) | None`` and
  :func:`reset_uniforms` ``(config) -> (k_start, k_cmd) | None`` (the uniforms per copy that
  ``reset_rows`` maps to the world, counted by the kernel's own rules); the start codes
  ``START_RANDOM``, ``START_PAPER``;
- :func:`step_params` ``(config) -> ndarray`` with the entries ``P_*`` (:data:`PARAM_NAMES`);
- :func:`scenario_spec` ``(config) -> ndarray`` with the entries ``S_*``
  (:data:`SCENARIO_NAMES`, length :data:`N_SCENARIO`): what ``scenario_step``, ``reset_rows``
  and ``observe`` evaluate of the scenario;
- the kind codes ``KIND_PAPER`` .. ``KIND_RANDOM_SMOOTH``;
- :func:`set_default_backend`, :func:`default_backend`: the per-process default of
  ``TransportSim(backend=None)``.
"""

from __future__ import annotations

import importlib
import math
import os
import threading
import types
import warnings

import numpy as np

from cotransport_env.commands import (
    CircleCommand,
    ConstantCommand,
    LissajousCommand,
    PaperCommand,
    RandomSmoothCommand,
)
from cotransport_env.task import _GOLDEN, _KEY_BITS, _M1, _M2
from cotransport_env.task import TERMINATION_REASONS as _task_reasons

__all__ = [
    "DISABLE_ENV_VAR",
    "KIND_CIRCLE",
    "KIND_CONSTANT",
    "KIND_LISSAJOUS",
    "KIND_PAPER",
    "KIND_RANDOM_SMOOTH",
    "N_SCENARIO",
    "PARAM_NAMES",
    "SCENARIO_NAMES",
    "START_PAPER",
    "START_RANDOM",
    "TERMINATION_REASONS",
    "command_spec",
    "default_backend",
    "load_kernels",
    "reset_uniforms",
    "scenario_spec",
    "set_default_backend",
    "start_spec",
    "step_params",
]

#: Set to ``1`` to disable the compiled kernels (``AVAILABLE`` is then false).
DISABLE_ENV_VAR = "COTRANSPORT_DISABLE_NUMBA"

# Command kinds (:func:`command_spec`).
KIND_PAPER, KIND_CONSTANT, KIND_CIRCLE, KIND_LISSAJOUS, KIND_RANDOM_SMOOTH = 0, 1, 2, 3, 4
_KINDS = (
    (PaperCommand, KIND_PAPER),
    (ConstantCommand, KIND_CONSTANT),
    (CircleCommand, KIND_CIRCLE),
    (LissajousCommand, KIND_LISSAJOUS),
    (RandomSmoothCommand, KIND_RANDOM_SMOOTH),
)

#: The termination codes the kernel writes: code ``k`` is ``TERMINATION_REASONS[k - 1]`` (the
#: built-in rules of :mod:`cotransport_env.task`, in order; the first rule that fires wins).
TERMINATION_REASONS = _task_reasons

#: The entries of :func:`step_params`, in order (index ``P_<NAME>``).
PARAM_NAMES = (
    "control_dt",
    "n_substeps",
    "contact_radius",
    "contact_gain",
    "max_robot_speed",
    "action_penalty",
    "penetration_penalty",
    "term_scale",  # -termination_penalty * command_bounds.speed
    "radius2",  # contact_radius ** 2
    "sep2",  # max_separation ** 2
    "speed2",  # max_object_speed ** 2
    "tracking_tolerance",
    "lost_contact_steps",  # -1: the rule is off (lost_contact_seconds=None)
    "episode_steps",
)
(
    P_CONTROL_DT,
    P_N_SUBSTEPS,
    P_CONTACT_RADIUS,
    P_CONTACT_GAIN,
    P_MAX_ROBOT_SPEED,
    P_ACTION_PENALTY,
    P_PENETRATION_PENALTY,
    P_TERM_SCALE,
    P_RADIUS2,
    P_SEP2,
    P_SPEED2,
    P_TRACKING_TOLERANCE,
    P_LOST_CONTACT_STEPS,
    P_EPISODE_STEPS,
) = range(len(PARAM_NAMES))
N_PARAMS = len(PARAM_NAMES)

#: The entries of :func:`scenario_spec`, in order (index ``S_<NAME>``): what the scenario
#: kernel evaluates of :mod:`cotransport_env.task`'s scenario declaration.
SCENARIO_NAMES = (
    "speed_limits",  # 1.0: the action stage "speed_limits" (sim.speed_scale)
    "delay_line",  # action_delay[1] with the stage "delay" on (sim.action_history), else 0
    "failure",  # 1.0: the stage "failure" (sim.failure)
    "contact_gain",  # 1.0: the episode parameter "contact_gain" (one gain per copy)
    "object_drag",
    "force",  # 1.0: the external force (sim.force_amplitude, sim.force_phase)
    "position_noise",  # the sensors' standard deviations (0: off)
    "velocity_noise",
    "omega",  # 2 pi / disturbance_period
    "parameter_uniforms",  # the hidden parameters' uniforms per reset (after the world's)
)
(
    S_SPEED_LIMITS,
    S_DELAY_LINE,
    S_FAILURE,
    S_CONTACT_GAIN,
    S_OBJECT_DRAG,
    S_FORCE,
    S_POSITION_NOISE,
    S_VELOCITY_NOISE,
    S_OMEGA,
    S_PARAMETER_UNIFORMS,
) = range(len(SCENARIO_NAMES))
N_SCENARIO = len(SCENARIO_NAMES)

# Added to distances before dividing (dynamics._TINY).
_TINY = 1e-300


# ---------------------------------------------------------------------------- availability
_numba_import: list = []  # [module or None], filled on first use
_kernels = None
_lock = threading.Lock()


def _import_numba():
    if not _numba_import:
        try:
            _numba_import.append(importlib.import_module("numba"))
        except Exception:  # ImportError, or numba refusing this numpy version
            _numba_import.append(None)
    return _numba_import[0]


def _available() -> bool:
    if os.environ.get(DISABLE_ENV_VAR, "").strip() == "1":
        return False
    return _import_numba() is not None


def __getattr__(name: str):
    # AVAILABLE is computed on first read: importing numba takes a while, and this module
    # is imported by the package whether or not the kernels are used.
    if name == "AVAILABLE":
        return _available()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_BACKENDS = (None, "numba", "numpy")
_default_backend: list = [None]


def set_default_backend(backend: str | None) -> str | None:
    """Set the backend a ``TransportSim`` built with ``backend=None`` uses, for this process:
    ``"numba"``, ``"numpy"`` or ``None`` (numba where it covers the config, else numpy).
    Returns the previous setting."""
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be 'numba', 'numpy' or None, got {backend!r}")
    previous = _default_backend[0]
    _default_backend[0] = backend
    return previous


def default_backend() -> str | None:
    """The setting of :func:`set_default_backend` (``None`` unless changed)."""
    return _default_backend[0]


# ---------------------------------------------------------------------------- host side
def command_spec(command, dim: int) -> tuple[int, np.ndarray] | None:
    """``(kind, consts)`` of a built-in command family for the kernels, ``None`` for any other
    class (a subclass of a built-in family included: it is user code).

    ``consts`` (float64) holds what ``evaluate`` and ``from_uniforms`` need beyond the
    per-copy parameters (the rows ``from_uniforms`` makes), the step's entries first:

    - ``paper``: ``[speed, angular_frequency]``;
    - ``constant``: ``[speed_low, speed_high, fixed, v_1 .. v_dim]`` (``fixed`` 1.0 with the
      ``velocity`` that is then tiled, 0.0 and zeros for a random one);
    - ``circle``: ``[speed_low, speed_high, radius_low, radius_high]``;
    - ``lissajous``: ``[speed_low, speed_high, period_low, period_high]``;
    - ``random_smooth``: ``[n_components, speed, frequency_low, frequency_high]``.
    """
    if dim not in (1, 2, 3):
        raise ValueError(f"dim must be 1, 2 or 3, got {dim!r}")
    kind = next((k for cls, k in _KINDS if type(command) is cls), None)
    if kind is None:
        return None
    if kind == KIND_PAPER:
        values = [command.speed, command.angular_frequency]
    elif kind == KIND_CONSTANT:
        fixed = command.velocity is not None
        if fixed:
            command.validate(dim)  # the length of the velocity
        values = [*command.speed, float(fixed), *(command.velocity if fixed else [0.0] * dim)]
    elif kind == KIND_CIRCLE:
        values = [*command.speed, *command.radius]
    elif kind == KIND_LISSAJOUS:
        values = [*command.speed, *command.period]
    else:
        values = [command.n_components, command.speed, *command.angular_frequency]
    return kind, np.array(values, dtype=np.float64)


# Start kinds (:func:`start_spec`): the built-in entries of cotransport_env.task.STARTS.
START_RANDOM, START_PAPER = 0, 1


def start_spec(config) -> tuple[int, int, np.ndarray] | None:
    """``(start_kind, k_start, start_consts)`` of ``config``'s start for ``reset_rows``, or
    ``None`` where ``cotransport_env.task.STARTS[config.start]`` is not a built-in rule.

    ``start_consts`` (float64): ``[contact_radius, start_position_noise,
    start_velocity_noise]``, for the paper start followed by ``PAPER_ROBOT_START`` (``N * d``,
    robot by robot) and ``PAPER_OBJECT_START`` (``d``). ``k_start`` is the start's number of
    uniforms, from the kernel's own count (:func:`reset_uniforms`)."""
    from cotransport_env import task
    from cotransport_env.config import PAPER_OBJECT_START, PAPER_ROBOT_START

    rule = task.STARTS.get(config.start)
    if rule is None:
        return None
    if rule.apply is task._random_start and rule.n_uniforms is task._random_start_uniforms:
        kind = START_RANDOM
    elif rule.apply is task._paper_start and rule.n_uniforms(config) == 0:
        kind = START_PAPER
    else:
        return None
    values = [config.contact_radius, config.start_position_noise, config.start_velocity_noise]
    if kind == START_PAPER:
        values += [x for row in PAPER_ROBOT_START for x in row] + list(PAPER_OBJECT_START)
    k_start = _py(_start_uniforms)(kind, config.n_robots, config.dim)
    return kind, k_start, np.array(values, dtype=np.float64)


def reset_uniforms(config) -> tuple[int, int] | None:
    """``(k_start, k_cmd)``: how many uniforms ``reset_rows`` reads per copy for ``config``
    (the start's, then the command's; ``u[j] = rng.random(k_start + k_cmd)``), counted by the
    kernel's own rules; ``None`` where the start or the command is not built in.
    ``tests/test_compiled.py`` holds them equal to ``TransportSim.reset_many``'s counts."""
    spec = command_spec(config.command, config.dim)
    start = start_spec(config)
    if spec is None or start is None:
        return None
    return start[1], _py(_command_uniforms)(spec[0], spec[1], config.dim)


def _py(func):
    """The Python function behind a helper (rebound to its compiled dispatcher by
    :func:`load_kernels`): host-side calls should not compile specialisations."""
    return getattr(func, "py_func", func)


def step_params(config) -> np.ndarray:
    """The constants of one control step of ``config`` (a ``TransportConfig``), float64, in the
    order of :data:`PARAM_NAMES` (indices ``P_*``); integers are stored exactly."""
    lost = config.lost_contact_steps
    out = np.empty(N_PARAMS)
    out[P_CONTROL_DT] = config.control_dt
    out[P_N_SUBSTEPS] = config.n_substeps
    out[P_CONTACT_RADIUS] = config.contact_radius
    out[P_CONTACT_GAIN] = config.contact_gain
    out[P_MAX_ROBOT_SPEED] = config.max_robot_speed
    out[P_ACTION_PENALTY] = config.action_penalty
    out[P_PENETRATION_PENALTY] = config.penetration_penalty
    # The same expressions as TransportSim and cotransport_env.task.
    out[P_TERM_SCALE] = -config.termination_penalty * config.command_bounds.speed
    out[P_RADIUS2] = config.contact_radius**2
    out[P_SEP2] = config.max_separation**2
    out[P_SPEED2] = config.max_object_speed**2
    out[P_TRACKING_TOLERANCE] = config.tracking_tolerance
    out[P_LOST_CONTACT_STEPS] = -1 if lost is None else lost
    out[P_EPISODE_STEPS] = config.episode_steps
    return out


def scenario_spec(config) -> np.ndarray:
    """The scenario of ``config`` for the kernels, float64 in the order of
    :data:`SCENARIO_NAMES` (indices ``S_*``): which of the built-in declaration's action
    stages and hidden episode parameters are active (``active(config)`` of ``task.builtin()``'s
    entries, as ``TransportSim`` decides), the sensors' standard deviations and the
    disturbance's constants. The kernels implement the built-in declaration only; the caller
    checks that the sim's declaration is that one."""
    from cotransport_env import task

    decl = task.builtin()
    stages = {s.name for s in decl.action_stages if s.active(config)}
    active = [p for p in decl.episode_parameters if p.active(config)]
    out = np.zeros(N_SCENARIO)
    out[S_SPEED_LIMITS] = "speed_limits" in stages
    out[S_DELAY_LINE] = config.action_delay[1] if "delay" in stages else 0
    out[S_FAILURE] = "failure" in stages
    out[S_CONTACT_GAIN] = any(p.name == "contact_gain" for p in active)
    # The same expressions as TransportSim.step and TransportSim._force_spec.
    out[S_OBJECT_DRAG] = config.object_drag
    out[S_FORCE] = config.disturbance_force > 0.0
    out[S_POSITION_NOISE] = config.position_noise  # stream 0 of task.SENSORS
    out[S_VELOCITY_NOISE] = config.velocity_noise  # stream 1
    out[S_OMEGA] = 2.0 * np.pi / config.disturbance_period
    out[S_PARAMETER_UNIFORMS] = sum(p.n_uniforms(config) for p in active)
    return out


# ---------------------------------------------------------------------------- kernels
# Plain Python until load_kernels() compiles them (and rebinds the helper globals to their
# compiled dispatchers, so that the kernels' calls resolve to compiled code).
#
# Performance (default config, B = 1024):
# - the loop over copies calls no compiled function with array arguments and makes no array
#   views: numba increments and decrements an array's reference count (an atomic operation)
#   for each such call or view, even when the call is inlined; with helpers taking arrays
#   that was 40% of the time and made the kernel slower than numpy. The loop works on one
#   scratch buffer (allocated once per call) and views of it made once per call (a view
#   costs about 0.1 us: the scenario kernel's extra lanes are rows of the same views), and
#   the only helpers it calls take scalars (3x faster);
# - one copy's RK4 step is a chain of dependent square roots and divisions (latency-bound),
#   so the physics steps a group of copies side by side, the copy innermost, indexed by loop
#   variables only (negative-index wraparound checks then vanish and LLVM vectorises; 2x);
# - no recursion: numba's on-disk cache crashed (segfault) on a recursive helper.


def _dot_short(x0, x1, x2, d):
    """``np.einsum("bd,bd->b")``'s sum of ``d <= 3`` products into a zeroed output: numpy's
    loop adds them in two lanes (even and odd terms), then the lanes."""
    if d == 1:
        return 0.0 + (x0 + 0.0)
    if d == 2:
        return 0.0 + (x0 + x1)
    return 0.0 + ((x0 + x2) + (x1 + 0.0))


def _param_size(kind, consts, d):
    if kind == 0:
        return 0
    if kind == 1:
        return d
    if kind == 2 or kind == 3:
        return 3 + 2 * d
    return 3 * int(consts[0]) * d


def _check_kind(kind, consts, d, n_params):
    if kind < 0 or kind > 4:
        raise ValueError("kind must be 0..4 (see command_spec)")
    if kind == 0 and consts.shape[0] < 2:
        raise ValueError("kind 0 (paper) needs consts [speed, angular_frequency]")
    if kind == 4 and (consts.shape[0] < 1 or consts[0] < 1.0):
        raise ValueError("kind 4 (random_smooth) needs consts [n_components]")
    if n_params != _param_size(kind, consts, d):
        raise ValueError("command_params has the wrong number of columns for this kind")


# The sensor noise of task.sensor_normals: SplitMix64's finaliser in wrapping uint64
# arithmetic (every operand uint64: numba types uint64 mixed with int64 as float64), then
# Box-Muller, one pair of normals at a time and on scalars only (see the note above).
_SHIFT11, _SHIFT27, _SHIFT30, _SHIFT31 = (np.uint64(s) for s in (11, 27, 30, 31))
_INV_KEY_BITS = 1.0 / _KEY_BITS
_TWO_PI = 2.0 * math.pi


def _mix(x):
    """task._mix (x uint64)."""
    x = x + _GOLDEN
    x = (x ^ (x >> _SHIFT30)) * _M1
    x = (x ^ (x >> _SHIFT27)) * _M2
    return x ^ (x >> _SHIFT31)


def _noise_base(key, step, stream):
    """task.sensor_normals' counter of a copy's key, step and stream, before its column
    offset ``j * _M1``."""
    return _mix(_mix(key ^ (np.uint64(stream) * _GOLDEN)) + np.uint64(step))


def _normal_pair(base, p, pairs):
    """Normals ``p`` and ``pairs + p`` of task.sensor_normals (of ``2 * pairs`` uniforms): the
    cosine and sine of Box-Muller's pair ``p``, truncated to ``[-3, 3]``."""
    bu = _mix(base + np.uint64(p) * _M1) >> _SHIFT11
    ba = _mix(base + np.uint64(pairs + p) * _M1) >> _SHIFT11
    u = (float(bu) + 0.5) * _INV_KEY_BITS
    a = (float(ba) + 0.5) * _INV_KEY_BITS
    r = math.sqrt(-2.0 * math.log(u))
    th = _TWO_PI * a
    zc = r * math.cos(th)
    zs = r * math.sin(th)
    if zc > 3.0:  # np.clip(z, -3.0, 3.0)
        zc = 3.0
    elif zc < -3.0:
        zc = -3.0
    if zs > 3.0:
        zs = 3.0
    elif zs < -3.0:
        zs = -3.0
    return zc, zs


def _check_scenario(scenario):
    if scenario.shape[0] < N_SCENARIO:
        raise ValueError("scenario must have the entries of scenario_spec")


def _observe(
    robot_pos, object_pos, object_vel, command_vel, command_acc, steps, noise_key, scenario, obs
):
    nb, n, d = robot_pos.shape
    nd = n * d
    if (
        object_pos.shape != (nb, d)
        or object_vel.shape != (nb, d)
        or command_vel.shape != (nb, d)
        or command_acc.shape != (nb, d)
        or steps.shape[0] != nb
        or obs.shape != (nb, nd + 4 * d)
    ):
        raise ValueError("observe: inconsistent array shapes")
    _check_scenario(scenario)
    pos_sigma = scenario[S_POSITION_NOISE]
    vel_sigma = scenario[S_VELOCITY_NOISE]
    if (pos_sigma > 0.0 or vel_sigma > 0.0) and noise_key.shape[0] != nb:
        raise ValueError("observe: inconsistent array shapes")
    z = np.empty(nd + 1)
    for b in range(nb):
        for i in range(n):
            for k in range(d):
                obs[b, i * d + k] = robot_pos[b, i, k] - object_pos[b, k]
        for k in range(d):
            vo = object_vel[b, k]
            vc = command_vel[b, k]
            obs[b, nd + k] = vo
            obs[b, nd + d + k] = vc
            obs[b, nd + 2 * d + k] = command_acc[b, k]
            obs[b, nd + 3 * d + k] = vo - vc
        # The sensed entries (sim._Sensed): the true array plus sigma times the noise.
        if pos_sigma > 0.0:
            base = _noise_base(noise_key[b], steps[b], 0)
            pairs = (nd + 1) // 2
            for p in range(pairs):
                zc, zs = _normal_pair(base, p, pairs)
                z[p] = zc
                z[pairs + p] = zs
            for i in range(n):
                for k in range(d):
                    x = robot_pos[b, i, k] + pos_sigma * z[i * d + k]
                    obs[b, i * d + k] = x - object_pos[b, k]
        if vel_sigma > 0.0:
            base = _noise_base(noise_key[b], steps[b], 1)
            pairs = (d + 1) // 2
            for p in range(pairs):
                zc, zs = _normal_pair(base, p, pairs)
                z[p] = zc
                z[pairs + p] = zs
            for k in range(d):
                vo = object_vel[b, k] + vel_sigma * z[k]
                obs[b, nd + k] = vo
                obs[b, nd + 3 * d + k] = vo - command_vel[b, k]


# Pairwise sums (numpy's np.add.reduce over a contiguous axis) run on an explicit stack of
# (start, length, op) triples in the scratch buffer; this bounds its depth (halving from
# 2**63 terms down to 128 takes 56 splits, two entries each).
_STACK_ENTRIES = 130
_STACK_VALUES = 66
# Copies stepped side by side in the physics (see _control_step).
_GROUP = 16


def _control_step(
    robot_pos,
    object_pos,
    object_vel,
    time,
    steps,
    lost_steps,
    command_params,
    command_vel,
    command_acc,
    action,
    params,
    kind,
    consts,
    obs,
    reward,
    terms,
    err,
    pen,
    code,
    terminated,
    truncated,
):
    nb, n, d = robot_pos.shape
    nd = n * d
    if (
        object_pos.shape != (nb, d)
        or object_vel.shape != (nb, d)
        or time.shape[0] != nb
        or steps.shape[0] != nb
        or lost_steps.shape[0] != nb
        or command_params.shape[0] != nb
        or command_vel.shape != (nb, d)
        or command_acc.shape != (nb, d)
        or action.shape != (nb, nd)
        or obs.shape != (nb, nd + 4 * d)
        or reward.shape[0] != nb
        or terms.shape != (nb, 4)
        or err.shape[0] != nb
        or pen.shape != (nb, n)
        or code.shape[0] != nb
        or terminated.shape[0] != nb
        or truncated.shape[0] != nb
    ):
        raise ValueError("control_step: inconsistent array shapes")
    if params.shape[0] < 14:
        raise ValueError("control_step: params must have the 14 entries of step_params")
    _check_kind(kind, consts, d, command_params.shape[1])

    # Nothing moves if an action is not finite.
    for b in range(nb):
        for j in range(nd):
            if not math.isfinite(action[b, j]):
                return b

    dt = params[0]
    n_sub = int(params[1])
    radius = params[2]
    neg_gain = -params[3]
    vmax = params[4]
    w_action = params[5]
    w_pen = params[6]
    term_scale = params[7]
    radius2 = params[8]
    sep2 = params[9]
    speed2_max = params[10]
    tolerance = params[11]
    lost_limit = int(params[12])
    episode_steps = int(params[13])
    # dynamics.step_zoh's constants.
    h = dt / n_sub
    half = 0.5 * h
    c3 = half * half
    c4 = half * h
    cp = h * h / 6.0
    cv = h / 6.0
    lanes = nb == 1  # numpy's sum over robots at B = 1 (see the module docstring)
    nc = int(consts[0]) if kind == 4 else 0
    sqrt_half = math.sqrt(0.5)
    sqrt2 = math.sqrt(2.0)

    # Copies are stepped in groups of up to _GROUP: the physics runs with the copies of a
    # group innermost (independent chains of square roots and divisions side by side, which
    # LLVM also vectorises), everything else copy by copy. One scratch buffer: "lanes"
    # blocks have a last axis of _GROUP (one entry per copy of the group), the others are
    # flat at offsets o_*.
    gs = _GROUP
    o_q = 0  # q, q_mid, q_end, q_end - a2 c4: lanes (4, n, d)
    o_vel = o_q + 4 * nd * gs  # robot velocities: lanes (n, d)
    o_coef = o_vel + nd * gs  # lanes (n)
    o_a = o_coef + n * gs  # a1..a4: lanes (4, d)
    o_p = o_a + 4 * d * gs  # p, v, dp: lanes (3, d)
    o_vc = o_p + 3 * d * gs  # per copy of the group: v_c (d), dv_c (d)
    o_dvc = o_vc + d * gs
    o_asq = o_dvc + d * gs  # per copy: action squares (nd)
    o_cmd = o_asq + nd * gs  # per copy: random_smooth terms, v_c,k at 2k nc, dv_c,k at (2k+1) nc
    o_pen = o_cmd + 2 * d * nc * gs  # the copy's penetrations (n)
    o_jobs = o_pen + n  # (start, length, stride per copy of the group) of each sum
    o_sums = o_jobs + 3 * (2 + 2 * d)
    o_stack = o_sums + 2 + 2 * d
    o_vals = o_stack + 3 * _STACK_ENTRIES
    buf = np.empty(o_vals + _STACK_VALUES)
    # Views of the lanes blocks, indexed by loop variables only (which lets LLVM drop the
    # negative-index checks and keep the copies' loops tight).
    qq = buf[o_q : o_q + 4 * nd * gs].reshape((4, n, d, gs))
    vel = buf[o_vel : o_vel + nd * gs].reshape((n, d, gs))
    coef = buf[o_coef : o_coef + n * gs].reshape((n, gs))
    acc = buf[o_a : o_a + 4 * d * gs].reshape((4, d, gs))
    pv = buf[o_p : o_p + 3 * d * gs].reshape((3, d, gs))
    # The sums each copy needs: the action mean, the penetration sum, random_smooth's.
    n_jobs = 0
    j_action = -1
    j_pen = -1
    if w_action != 0.0:
        j_action = n_jobs
        buf[o_jobs + 3 * n_jobs] = o_asq
        buf[o_jobs + 3 * n_jobs + 1] = nd
        buf[o_jobs + 3 * n_jobs + 2] = nd
        n_jobs += 1
    if w_pen != 0.0:
        j_pen = n_jobs
        buf[o_jobs + 3 * n_jobs] = o_pen
        buf[o_jobs + 3 * n_jobs + 1] = n
        buf[o_jobs + 3 * n_jobs + 2] = 0
        n_jobs += 1
    j_cmd = n_jobs
    if kind == 4:
        for k in range(2 * d):
            buf[o_jobs + 3 * n_jobs] = o_cmd + k * nc
            buf[o_jobs + 3 * n_jobs + 1] = nc
            buf[o_jobs + 3 * n_jobs + 2] = 2 * d * nc
            n_jobs += 1

    for b0 in range(0, nb, gs):
        ng = min(gs, nb - b0)
        for g in range(ng):
            b = b0 + g
            # Action: clipped, scaled, squared (for (a * a).mean(axis=1)).
            for i in range(n):
                for k in range(d):
                    j = i * d + k
                    a = action[b, j]
                    if a > 1.0:
                        a = 1.0
                    elif a < -1.0:
                        a = -1.0
                    vel[i, k, g] = a * vmax
                    buf[o_asq + g * nd + j] = a * a
            # The command at the new time (evaluated before the state moves).
            t = (steps[b] + 1) * dt
            ov = o_vc + g * d
            odv = o_dvc + g * d
            if kind == 0:  # paper: v = (-s [cos wt, sin wt]) @ basis
                ms = -consts[0]
                w = consts[1]
                wt = w * t
                c = math.cos(wt)
                sn = math.sin(wt)
                x0 = ms * c
                x1 = ms * sn
                msw = ms * w
                y0 = msw * -sn
                y1 = msw * c
                buf[ov] = x0 * 1.0 + x1 * 0.0
                buf[odv] = y0 * 1.0 + y1 * 0.0
                if d == 2:
                    buf[ov + 1] = x0 * 0.0 + x1 * 1.0
                    buf[odv + 1] = y0 * 0.0 + y1 * 1.0
                elif d == 3:
                    buf[ov + 1] = x0 * 0.0 + x1 * sqrt_half
                    buf[ov + 2] = x0 * 0.0 + x1 * sqrt_half
                    buf[odv + 1] = y0 * 0.0 + y1 * sqrt_half
                    buf[odv + 2] = y0 * 0.0 + y1 * sqrt_half
            elif kind == 1:  # constant
                for k in range(d):
                    buf[ov + k] = command_params[b, k]
                    buf[odv + k] = 0.0
            elif kind == 2:  # circle
                s = command_params[b, 0]
                om = command_params[b, 1]
                th = om * t + command_params[b, 2]
                c = math.cos(th)
                sn = math.sin(th)
                som = s * om
                for k in range(d):
                    u = command_params[b, 3 + k]
                    w = command_params[b, 3 + d + k]
                    buf[ov + k] = s * (c * u + sn * w)
                    buf[odv + k] = som * (c * w - sn * u)
            elif kind == 3:  # lissajous
                a = command_params[b, 0] / sqrt2
                om = command_params[b, 1]
                th = om * t + command_params[b, 2]
                c1 = math.cos(th)
                c2 = math.cos(2.0 * th)
                s1 = math.sin(th)
                s2 = math.sin(2.0 * th)
                aom = a * om
                for k in range(d):
                    u = command_params[b, 3 + k]
                    w = command_params[b, 3 + d + k]
                    buf[ov + k] = a * (c1 * u + c2 * w)
                    buf[odv + k] = aom * (-s1 * u - 2.0 * s2 * w)
            else:  # random_smooth: amplitudes, frequencies, phases, each (d, nc); summed below
                dk = d * nc
                oc = o_cmd + g * 2 * dk
                for k in range(d):
                    for j in range(nc):
                        idx = k * nc + j
                        amp = command_params[b, idx]
                        om = command_params[b, dk + idx]
                        th = om * t + command_params[b, 2 * dk + idx]
                        buf[oc + 2 * k * nc + j] = amp * math.sin(th)
                        buf[oc + (2 * k + 1) * nc + j] = amp * om * math.cos(th)
            # The state, in relative coordinates.
            for k in range(d):
                pv[0, k, g] = object_pos[b, k]
                pv[1, k, g] = object_vel[b, k]
            for i in range(n):
                for k in range(d):
                    qq[0, i, k, g] = robot_pos[b, i, k] - object_pos[b, k]

        # dynamics.step_zoh: RK4 (Runge-Kutta-Nystrom) in relative coordinates; qq[0] is q,
        # qq[1] the midpoint, qq[2] the end point, qq[3] the corrected end point.
        for _ in range(n_sub):
            for i in range(n):
                for k in range(d):
                    for g in range(ng):
                        w = vel[i, k, g] - pv[1, k, g]
                        qq[1, i, k, g] = w * half + qq[0, i, k, g]
                        qq[2, i, k, g] = w * h + qq[0, i, k, g]
            # The four stages' accelerations a1..a4 (dynamics._acceleration_t) of q, the
            # midpoint, the corrected midpoint and the corrected end point.
            for stage in range(4):
                src = 0
                if stage == 1:
                    src = 1
                elif stage == 2:
                    src = 1
                    for i in range(n):
                        for k in range(d):
                            for g in range(ng):
                                qq[1, i, k, g] = qq[1, i, k, g] - acc[0, k, g] * c3
                elif stage == 3:
                    src = 3
                    for i in range(n):
                        for k in range(d):
                            for g in range(ng):
                                qq[3, i, k, g] = qq[2, i, k, g] - acc[1, k, g] * c4
                for i in range(n):
                    for g in range(ng):
                        coef[i, g] = 0.0
                    for k in range(d):
                        for g in range(ng):
                            x = qq[src, i, k, g]
                            coef[i, g] = x * x + coef[i, g]
                    for g in range(ng):
                        c = math.sqrt(coef[i, g])
                        c += _TINY
                        c = radius / c
                        c -= 1.0
                        if c < 0.0:  # np.maximum(c, 0.0): NaN stays NaN
                            c = 0.0
                        coef[i, g] = c * neg_gain
                for k in range(d):
                    if lanes:  # B = 1: two lanes (even, odd robots), blocks of 8 unrolled
                        l0 = 0.0
                        l1 = 0.0
                        i = 0
                        while n - i >= 8:
                            for r in (6, 4, 2, 0):
                                l0 = qq[src, i + r, k, 0] * coef[i + r, 0] + l0
                                l1 = qq[src, i + r + 1, k, 0] * coef[i + r + 1, 0] + l1
                            i += 8
                        while i < n:
                            l0 = qq[src, i, k, 0] * coef[i, 0] + l0
                            if i + 1 < n:
                                l1 = qq[src, i + 1, k, 0] * coef[i + 1, 0] + l1
                            else:
                                l1 = 0.0 + l1
                            i += 2
                        acc[stage, k, 0] = 0.0 + (l0 + l1)
                    else:  # left to right
                        for g in range(ng):
                            acc[stage, k, g] = 0.0
                        for i in range(n):
                            for g in range(ng):
                                acc[stage, k, g] = qq[src, i, k, g] * coef[i, g] + acc[stage, k, g]
            for k in range(d):
                for g in range(ng):
                    a1 = acc[0, k, g]
                    a2 = acc[1, k, g]
                    a3 = acc[2, k, g]
                    a4 = acc[3, k, g]
                    dp = (a1 + a2 + a3) * cp
                    pv[2, k, g] = dp
                    vk = pv[1, k, g]
                    pv[0, k, g] = pv[0, k, g] + vk * h + dp
                    pv[1, k, g] = vk + (a1 + a4 + (a2 + a3) * 2.0) * cv
            for i in range(n):
                for k in range(d):
                    for g in range(ng):
                        qq[0, i, k, g] = qq[2, i, k, g] - pv[2, k, g]

        for g in range(ng):
            b = b0 + g
            st = steps[b] + 1
            for k in range(d):
                object_pos[b, k] = pv[0, k, g]
                object_vel[b, k] = pv[1, k, g]
            for i in range(n):
                for k in range(d):
                    robot_pos[b, i, k] = robot_pos[b, i, k] + vel[i, k, g] * dt
            steps[b] = st
            time[b] = st * dt

            # TransportSim.step after the physics, with the observation row.
            dmin = 0.0
            dmax = 0.0
            for i in range(n):
                x0 = robot_pos[b, i, 0] - object_pos[b, 0]
                obs[b, i * d] = x0
                t1 = 0.0
                t2 = 0.0
                if d > 1:
                    x1 = robot_pos[b, i, 1] - object_pos[b, 1]
                    obs[b, i * d + 1] = x1
                    t1 = x1 * x1
                    if d > 2:
                        x2 = robot_pos[b, i, 2] - object_pos[b, 2]
                        obs[b, i * d + 2] = x2
                        t2 = x2 * x2
                d2 = _dot_short(x0 * x0, t1, t2, d)
                if i == 0:
                    dmin = d2
                    dmax = d2
                else:  # np.minimum / np.maximum chains: NaN propagates
                    if d2 < dmin or d2 != d2:
                        dmin = d2
                    if d2 > dmax or d2 != d2:
                        dmax = d2
                pi = radius - math.sqrt(d2)
                if pi < 0.0:
                    pi = 0.0
                pen[b, i] = pi
                buf[o_pen + i] = pi

            # The sums (numpy's pairwise summation), on the stack: op 0 sums a run (at most
            # 128 terms directly, longer ones split in two halves, a multiple of 8 first),
            # op 1 adds the last two values. The same algorithm as _pairwise_sum, written out
            # here on purpose: a call of a helper that takes arrays costs numba a reference
            # count update per call and per view, which was 40% of this loop (measured).
            for jb in range(n_jobs):
                ej = o_jobs + 3 * jb
                buf[o_stack] = buf[ej] + g * buf[ej + 2]
                buf[o_stack + 1] = buf[ej + 1]
                buf[o_stack + 2] = 0.0
                top = 1
                nv = 0
                while top > 0:
                    top -= 1
                    ep = o_stack + 3 * top
                    s0 = int(buf[ep])
                    m = int(buf[ep + 1])
                    if buf[ep + 2] == 1.0:
                        nv -= 1
                        buf[o_vals + nv - 1] = buf[o_vals + nv - 1] + buf[o_vals + nv]
                    elif m < 8:
                        res = 0.0
                        for i in range(s0, s0 + m):
                            res += buf[i]
                        buf[o_vals + nv] = res
                        nv += 1
                    elif m <= 128:
                        r0 = buf[s0]
                        r1 = buf[s0 + 1]
                        r2 = buf[s0 + 2]
                        r3 = buf[s0 + 3]
                        r4 = buf[s0 + 4]
                        r5 = buf[s0 + 5]
                        r6 = buf[s0 + 6]
                        r7 = buf[s0 + 7]
                        i = s0 + 8
                        stop = s0 + m - m % 8
                        while i < stop:
                            r0 += buf[i]
                            r1 += buf[i + 1]
                            r2 += buf[i + 2]
                            r3 += buf[i + 3]
                            r4 += buf[i + 4]
                            r5 += buf[i + 5]
                            r6 += buf[i + 6]
                            r7 += buf[i + 7]
                            i += 8
                        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
                        while i < s0 + m:
                            res += buf[i]
                            i += 1
                        buf[o_vals + nv] = res
                        nv += 1
                    else:
                        m2 = m // 2
                        m2 -= m2 % 8
                        buf[ep + 2] = 1.0  # after both halves: add them
                        buf[ep + 3] = s0 + m2  # right half, summed second
                        buf[ep + 4] = m - m2
                        buf[ep + 5] = 0.0
                        buf[ep + 6] = s0  # left half, summed first
                        buf[ep + 7] = m2
                        buf[ep + 8] = 0.0
                        top += 3
                buf[o_sums + jb] = buf[o_vals]
            r_action = 0.0
            if j_action >= 0:
                r_action = -w_action * (buf[o_sums + j_action] / nd)
            r_pen = 0.0
            if j_pen >= 0:
                r_pen = -w_pen * buf[o_sums + j_pen]
            ov = o_vc + g * d
            odv = o_dvc + g * d
            if kind == 4:
                for k in range(d):
                    buf[ov + k] = buf[o_sums + j_cmd + 2 * k]
                    buf[odv + k] = buf[o_sums + j_cmd + 2 * k + 1]

            sq_v = 0.0
            sq_e = 0.0
            t1 = 0.0
            t2 = 0.0
            u1 = 0.0
            u2 = 0.0
            for k in range(d):
                vo = pv[1, k, g]
                vc = buf[ov + k]
                e = vo - vc
                command_vel[b, k] = vc
                command_acc[b, k] = buf[odv + k]
                obs[b, nd + k] = vo
                obs[b, nd + d + k] = vc
                obs[b, nd + 2 * d + k] = buf[odv + k]
                obs[b, nd + 3 * d + k] = e
                if k == 0:
                    sq_v = vo * vo
                    sq_e = e * e
                elif k == 1:
                    t1 = vo * vo
                    u1 = e * e
                else:
                    t2 = vo * vo
                    u2 = e * e
            speed2 = _dot_short(sq_v, t1, t2, d)
            e_norm = math.sqrt(_dot_short(sq_e, u1, u2, d))

            ls = lost_steps[b] + 1
            if dmin < radius2 or e_norm < tolerance:
                ls = 0
            lost_steps[b] = ls
            separated = not (dmax <= sep2)
            too_fast = not (speed2 <= speed2_max)
            lost = lost_limit >= 0 and ls >= lost_limit
            ended = separated or too_fast or lost
            rc = 0
            if separated:
                rc = 1
            elif too_fast:
                rc = 2
            elif lost:
                rc = 3
            code[b] = rc
            terminated[b] = ended
            truncated[b] = st >= episode_steps and not ended

            r_track = -e_norm
            r_term = 0.0
            if ended:
                r_term = term_scale * (episode_steps - st)
            terms[b, 0] = r_track
            terms[b, 1] = r_action
            terms[b, 2] = r_pen
            terms[b, 3] = r_term
            err[b] = e_norm
            reward[b] = r_track + r_action + r_pen + r_term
    return -1


def _scenario_step(
    robot_pos,
    object_pos,
    object_vel,
    time,
    steps,
    lost_steps,
    command_params,
    command_vel,
    command_acc,
    action,
    params,
    kind,
    consts,
    obs,
    reward,
    terms,
    err,
    pen,
    code,
    terminated,
    truncated,
    contact_gain,
    speed_scale,
    action_delay,
    action_history,
    failure,
    force_amplitude,
    force_phase,
    noise_key,
    scenario,
):
    # A second body beside _control_step's, on purpose: one body for both made the nominal
    # kernel's first compile 4x slower (numba inlining it into each entry point: 6.5 s ->
    # 27 s, measured), and calling it cost the single env 0.36 us a step. Both bodies are
    # held to the numpy reference (tests/test_compiled.py), and to each other.
    nb, n, d = robot_pos.shape
    nh = action_history.shape[1]
    if action_history.shape != (nb, nh, n, d):
        raise ValueError("scenario_step: inconsistent array shapes")
    history = action_history.reshape((nb, nh * n * d))  # the delay line, robot by robot
    nd = n * d
    if (
        object_pos.shape != (nb, d)
        or object_vel.shape != (nb, d)
        or time.shape[0] != nb
        or steps.shape[0] != nb
        or lost_steps.shape[0] != nb
        or command_params.shape[0] != nb
        or command_vel.shape != (nb, d)
        or command_acc.shape != (nb, d)
        or action.shape != (nb, nd)
        or obs.shape != (nb, nd + 4 * d)
        or reward.shape[0] != nb
        or terms.shape != (nb, 4)
        or err.shape[0] != nb
        or pen.shape != (nb, n)
        or code.shape[0] != nb
        or terminated.shape[0] != nb
        or truncated.shape[0] != nb
    ):
        raise ValueError("scenario_step: inconsistent array shapes")
    if params.shape[0] < 14:
        raise ValueError("scenario_step: params must have the 14 entries of step_params")
    _check_kind(kind, consts, d, command_params.shape[1])
    # The scenario (scenario_spec): which stages, parameters and sensors are on.
    _check_scenario(scenario)
    speed_limits = scenario[S_SPEED_LIMITS] != 0.0
    n_delay = int(scenario[S_DELAY_LINE])
    fails = scenario[S_FAILURE] != 0.0
    gain_varies = scenario[S_CONTACT_GAIN] != 0.0
    drag = scenario[S_OBJECT_DRAG]
    forced = scenario[S_FORCE] != 0.0
    pos_sigma = scenario[S_POSITION_NOISE]
    vel_sigma = scenario[S_VELOCITY_NOISE]
    omega = scenario[S_OMEGA]
    classic = drag != 0.0 or forced  # dynamics._step_rk4 instead of the Nystrom form
    if (
        (gain_varies and contact_gain.shape[0] != nb)
        or (speed_limits and speed_scale.shape != (nb, n))
        or (n_delay > 0 and (action_delay.shape[0] != nb or history.shape != (nb, n_delay * nd)))
        or (fails and failure.shape != (nb, 2))
        or (forced and (force_amplitude.shape != (nb, d) or force_phase.shape != (nb, d)))
        or ((pos_sigma > 0.0 or vel_sigma > 0.0) and noise_key.shape[0] != nb)
    ):
        raise ValueError("scenario_step: inconsistent array shapes")

    # Nothing moves if an action is not finite (or a hidden parameter is out of range).
    for b in range(nb):
        for j in range(nd):
            if not math.isfinite(action[b, j]):
                return b
    staged = speed_limits or n_delay > 0 or fails  # an action stage is on
    if staged:
        for b in range(nb):
            if n_delay > 0 and not 0 <= action_delay[b] <= n_delay:
                raise ValueError("scenario_step: an action_delay is outside [0, the delay line]")
            if fails and failure[b, 0] >= n:
                raise ValueError("scenario_step: a failing robot is not one of the robots")

    dt = params[0]
    n_sub = int(params[1])
    radius = params[2]
    neg_gain = -params[3]
    vmax = params[4]
    w_action = params[5]
    w_pen = params[6]
    term_scale = params[7]
    radius2 = params[8]
    sep2 = params[9]
    speed2_max = params[10]
    tolerance = params[11]
    lost_limit = int(params[12])
    episode_steps = int(params[13])
    # dynamics.step_zoh's constants (and _step_rk4's h / 6).
    h = dt / n_sub
    half = 0.5 * h
    c3 = half * half
    c4 = half * h
    cp = h * h / 6.0
    cv = h / 6.0
    lanes = nb == 1  # numpy's sum over robots at B = 1 (see the module docstring)
    nc = int(consts[0]) if kind == 4 else 0
    sqrt_half = math.sqrt(0.5)
    sqrt2 = math.sqrt(2.0)

    # Copies are stepped in groups of up to _GROUP: the physics runs with the copies of a
    # group innermost (independent chains of square roots and divisions side by side, which
    # LLVM also vectorises), everything else copy by copy. One scratch buffer: "lanes"
    # blocks have a last axis of _GROUP (one entry per copy of the group), the others are
    # flat at offsets o_*.
    gs = _GROUP
    o_q = 0  # q, q_mid, q_end, q_end - a2 c4: lanes (4, n, d)
    o_vel = o_q + 4 * nd * gs  # robot velocities: lanes (n, d)
    o_coef = o_vel + nd * gs  # lanes (n + 2): n coefficients, -contact gain, start time
    o_a = o_coef + (n + 2) * gs  # a1..a4: lanes (4, d)
    # Lanes (12, d): p, v, dp; _step_rk4's stage velocities v, v2, v3, v4; the external
    # force's amplitude and phase, and the force at a substep's three stage times.
    o_p = o_a + 4 * d * gs
    o_vc = o_p + 12 * d * gs  # per copy of the group: v_c (d), dv_c (d)
    o_dvc = o_vc + d * gs
    o_asq = o_dvc + d * gs  # per copy: action squares (nd)
    o_cmd = o_asq + nd * gs  # per copy: random_smooth terms, v_c,k at 2k nc, dv_c,k at (2k+1) nc
    o_pen = o_cmd + 2 * d * nc * gs  # the copy's penetrations (n)
    o_z = o_pen + n  # the copy's sensor noise (nd + 1)
    o_jobs = o_z + nd + 1  # (start, length, stride per copy of the group) of each sum
    o_sums = o_jobs + 3 * (2 + 2 * d)
    o_stack = o_sums + 2 + 2 * d
    o_vals = o_stack + 3 * _STACK_ENTRIES
    buf = np.empty(o_vals + _STACK_VALUES)
    # Views of the lanes blocks, indexed by loop variables only (which lets LLVM drop the
    # negative-index checks and keep the copies' loops tight).
    qq = buf[o_q : o_q + 4 * nd * gs].reshape((4, n, d, gs))
    vel = buf[o_vel : o_vel + nd * gs].reshape((n, d, gs))
    coef = buf[o_coef : o_coef + (n + 2) * gs].reshape((n + 2, gs))
    acc = buf[o_a : o_a + 4 * d * gs].reshape((4, d, gs))
    pv = buf[o_p : o_p + 12 * d * gs].reshape((12, d, gs))
    # The sums each copy needs: the action mean, the penetration sum, random_smooth's.
    n_jobs = 0
    j_action = -1
    j_pen = -1
    if w_action != 0.0:
        j_action = n_jobs
        buf[o_jobs + 3 * n_jobs] = o_asq
        buf[o_jobs + 3 * n_jobs + 1] = nd
        buf[o_jobs + 3 * n_jobs + 2] = nd
        n_jobs += 1
    if w_pen != 0.0:
        j_pen = n_jobs
        buf[o_jobs + 3 * n_jobs] = o_pen
        buf[o_jobs + 3 * n_jobs + 1] = n
        buf[o_jobs + 3 * n_jobs + 2] = 0
        n_jobs += 1
    j_cmd = n_jobs
    if kind == 4:
        for k in range(2 * d):
            buf[o_jobs + 3 * n_jobs] = o_cmd + k * nc
            buf[o_jobs + 3 * n_jobs + 1] = nc
            buf[o_jobs + 3 * n_jobs + 2] = 2 * d * nc
            n_jobs += 1

    for b0 in range(0, nb, gs):
        ng = min(gs, nb - b0)
        for g in range(ng):
            b = b0 + g
            # The robot whose velocity is zero (task's failure stage), -1 for none.
            failed = -1
            if fails and failure[b, 0] >= 0 and steps[b] >= failure[b, 1]:
                failed = failure[b, 0]
            # Action: clipped, scaled, squared (for (a * a).mean(axis=1)), then the
            # scenario's stages in task.ACTION_STAGES order: speed limits, delay, failure.
            for i in range(n):
                for k in range(d):
                    j = i * d + k
                    a = action[b, j]
                    if a > 1.0:
                        a = 1.0
                    elif a < -1.0:
                        a = -1.0
                    v = a * vmax
                    buf[o_asq + g * nd + j] = a * a
                    if staged:
                        if speed_limits:
                            v = v * speed_scale[b, i]
                        if n_delay > 0:  # history[b, r * nd + j]: the command r + 1 steps ago
                            now = v
                            lag = action_delay[b]
                            if lag > 0:
                                v = history[b, (lag - 1) * nd + j]
                            for r in range(n_delay - 1, 0, -1):
                                history[b, r * nd + j] = history[b, (r - 1) * nd + j]
                            history[b, j] = now
                        if i == failed:
                            v = 0.0
                    vel[i, k, g] = v
            coef[n, g] = neg_gain
            if gain_varies:
                coef[n, g] = -contact_gain[b]
            if forced:
                coef[n + 1, g] = time[b]
                for k in range(d):
                    pv[7, k, g] = force_amplitude[b, k]
                    pv[8, k, g] = force_phase[b, k]
            # The command at the new time (evaluated before the state moves).
            t = (steps[b] + 1) * dt
            ov = o_vc + g * d
            odv = o_dvc + g * d
            if kind == 0:  # paper: v = (-s [cos wt, sin wt]) @ basis
                ms = -consts[0]
                w = consts[1]
                wt = w * t
                c = math.cos(wt)
                sn = math.sin(wt)
                x0 = ms * c
                x1 = ms * sn
                msw = ms * w
                y0 = msw * -sn
                y1 = msw * c
                buf[ov] = x0 * 1.0 + x1 * 0.0
                buf[odv] = y0 * 1.0 + y1 * 0.0
                if d == 2:
                    buf[ov + 1] = x0 * 0.0 + x1 * 1.0
                    buf[odv + 1] = y0 * 0.0 + y1 * 1.0
                elif d == 3:
                    buf[ov + 1] = x0 * 0.0 + x1 * sqrt_half
                    buf[ov + 2] = x0 * 0.0 + x1 * sqrt_half
                    buf[odv + 1] = y0 * 0.0 + y1 * sqrt_half
                    buf[odv + 2] = y0 * 0.0 + y1 * sqrt_half
            elif kind == 1:  # constant
                for k in range(d):
                    buf[ov + k] = command_params[b, k]
                    buf[odv + k] = 0.0
            elif kind == 2:  # circle
                s = command_params[b, 0]
                om = command_params[b, 1]
                th = om * t + command_params[b, 2]
                c = math.cos(th)
                sn = math.sin(th)
                som = s * om
                for k in range(d):
                    u = command_params[b, 3 + k]
                    w = command_params[b, 3 + d + k]
                    buf[ov + k] = s * (c * u + sn * w)
                    buf[odv + k] = som * (c * w - sn * u)
            elif kind == 3:  # lissajous
                a = command_params[b, 0] / sqrt2
                om = command_params[b, 1]
                th = om * t + command_params[b, 2]
                c1 = math.cos(th)
                c2 = math.cos(2.0 * th)
                s1 = math.sin(th)
                s2 = math.sin(2.0 * th)
                aom = a * om
                for k in range(d):
                    u = command_params[b, 3 + k]
                    w = command_params[b, 3 + d + k]
                    buf[ov + k] = a * (c1 * u + c2 * w)
                    buf[odv + k] = aom * (-s1 * u - 2.0 * s2 * w)
            else:  # random_smooth: amplitudes, frequencies, phases, each (d, nc); summed below
                dk = d * nc
                oc = o_cmd + g * 2 * dk
                for k in range(d):
                    for j in range(nc):
                        idx = k * nc + j
                        amp = command_params[b, idx]
                        om = command_params[b, dk + idx]
                        th = om * t + command_params[b, 2 * dk + idx]
                        buf[oc + 2 * k * nc + j] = amp * math.sin(th)
                        buf[oc + (2 * k + 1) * nc + j] = amp * om * math.cos(th)
            # The state, in relative coordinates.
            for k in range(d):
                pv[0, k, g] = object_pos[b, k]
                pv[1, k, g] = object_vel[b, k]
            for i in range(n):
                for k in range(d):
                    qq[0, i, k, g] = robot_pos[b, i, k] - object_pos[b, k]

        # dynamics.step_zoh: RK4 (Runge-Kutta-Nystrom) in relative coordinates; qq[0] is q,
        # qq[1] the midpoint, qq[2] the end point, qq[3] the corrected end point. With drag
        # or an external force, dynamics._step_rk4: classical RK4 on (q, v), qq[1] the
        # stage's point q + c (v_i - v_s) and pv[3:7] the stage velocities v, v2, v3, v4.
        tau_end = -1.0  # the last substep's end time tau + h
        for sub in range(n_sub):
            tau = sub * h
            if classic:
                for k in range(d):
                    for g in range(ng):
                        pv[3, k, g] = pv[1, k, g]
            if forced:  # F = A sin(omega (t0 + tau_s) + phi) at tau, tau + h/2, tau + h
                for j in range(3):
                    tau_s = tau
                    if j == 1:
                        tau_s = tau + half
                    elif j == 2:
                        tau_s = tau + h
                    for k in range(d):
                        for g in range(ng):
                            if j == 0 and tau == tau_end:  # the same time: the same value
                                pv[9, k, g] = pv[11, k, g]
                            else:
                                ph = omega * (coef[n + 1, g] + tau_s) + pv[8, k, g]
                                pv[9 + j, k, g] = pv[7, k, g] * math.sin(ph)
                tau_end = tau + h
            if not classic:
                for i in range(n):
                    for k in range(d):
                        for g in range(ng):
                            w = vel[i, k, g] - pv[1, k, g]
                            qq[1, i, k, g] = w * half + qq[0, i, k, g]
                            qq[2, i, k, g] = w * h + qq[0, i, k, g]
            # The four stages' accelerations a1..a4 (dynamics._acceleration_t): Nystrom, of
            # q, the midpoint, the corrected midpoint and the corrected end point.
            for stage in range(4):
                src = 0
                if classic:
                    if stage > 0:
                        src = 1
                        step_c = half if stage < 3 else h
                        for i in range(n):
                            for k in range(d):
                                for g in range(ng):
                                    w = vel[i, k, g] - pv[2 + stage, k, g]
                                    qq[1, i, k, g] = qq[0, i, k, g] + step_c * w
                elif stage == 1:
                    src = 1
                elif stage == 2:
                    src = 1
                    for i in range(n):
                        for k in range(d):
                            for g in range(ng):
                                qq[1, i, k, g] = qq[1, i, k, g] - acc[0, k, g] * c3
                elif stage == 3:
                    src = 3
                    for i in range(n):
                        for k in range(d):
                            for g in range(ng):
                                qq[3, i, k, g] = qq[2, i, k, g] - acc[1, k, g] * c4
                for i in range(n):
                    for g in range(ng):
                        coef[i, g] = 0.0
                    for k in range(d):
                        for g in range(ng):
                            x = qq[src, i, k, g]
                            coef[i, g] = x * x + coef[i, g]
                    for g in range(ng):
                        c = math.sqrt(coef[i, g])
                        c += _TINY
                        c = radius / c
                        c -= 1.0
                        if c < 0.0:  # np.maximum(c, 0.0): NaN stays NaN
                            c = 0.0
                        coef[i, g] = c * coef[n, g]
                for k in range(d):
                    if lanes:  # B = 1: two lanes (even, odd robots), blocks of 8 unrolled
                        l0 = 0.0
                        l1 = 0.0
                        i = 0
                        while n - i >= 8:
                            for r in (6, 4, 2, 0):
                                l0 = qq[src, i + r, k, 0] * coef[i + r, 0] + l0
                                l1 = qq[src, i + r + 1, k, 0] * coef[i + r + 1, 0] + l1
                            i += 8
                        while i < n:
                            l0 = qq[src, i, k, 0] * coef[i, 0] + l0
                            if i + 1 < n:
                                l1 = qq[src, i + 1, k, 0] * coef[i + 1, 0] + l1
                            else:
                                l1 = 0.0 + l1
                            i += 2
                        acc[stage, k, 0] = 0.0 + (l0 + l1)
                    else:  # left to right
                        for g in range(ng):
                            acc[stage, k, g] = 0.0
                        for i in range(n):
                            for g in range(ng):
                                acc[stage, k, g] = qq[src, i, k, g] * coef[i, g] + acc[stage, k, g]
                if classic:  # _step_rk4's accel: - drag v_s + F(t0 + tau_s); the next v_s
                    row = 9  # F at tau_s: tau, tau + h/2 (stages 1, 2) or tau + h
                    if stage == 1 or stage == 2:
                        row = 10
                    elif stage == 3:
                        row = 11
                    for k in range(d):
                        for g in range(ng):
                            a = acc[stage, k, g]
                            if drag != 0.0:
                                a -= drag * pv[3 + stage, k, g]
                            if forced:
                                a += pv[row, k, g]
                            acc[stage, k, g] = a
                    if stage < 3:
                        step_c = half if stage < 2 else h
                        for k in range(d):
                            for g in range(ng):
                                pv[4 + stage, k, g] = pv[3, k, g] + step_c * acc[stage, k, g]
            if classic:
                for k in range(d):
                    for g in range(ng):
                        v1 = pv[3, k, g]
                        dp = cv * (((v1 + 2.0 * pv[4, k, g]) + 2.0 * pv[5, k, g]) + pv[6, k, g])
                        a1 = acc[0, k, g]
                        da = ((a1 + 2.0 * acc[1, k, g]) + 2.0 * acc[2, k, g]) + acc[3, k, g]
                        pv[1, k, g] = v1 + cv * da
                        pv[0, k, g] = pv[0, k, g] + dp
                        pv[2, k, g] = dp
                for i in range(n):
                    for k in range(d):
                        for g in range(ng):
                            x = qq[0, i, k, g] + h * vel[i, k, g]
                            qq[0, i, k, g] = x - pv[2, k, g]
            else:
                for k in range(d):
                    for g in range(ng):
                        a1 = acc[0, k, g]
                        a2 = acc[1, k, g]
                        a3 = acc[2, k, g]
                        a4 = acc[3, k, g]
                        dp = (a1 + a2 + a3) * cp
                        pv[2, k, g] = dp
                        vk = pv[1, k, g]
                        pv[0, k, g] = pv[0, k, g] + vk * h + dp
                        pv[1, k, g] = vk + (a1 + a4 + (a2 + a3) * 2.0) * cv
                for i in range(n):
                    for k in range(d):
                        for g in range(ng):
                            qq[0, i, k, g] = qq[2, i, k, g] - pv[2, k, g]

        for g in range(ng):
            b = b0 + g
            st = steps[b] + 1
            for k in range(d):
                object_pos[b, k] = pv[0, k, g]
                object_vel[b, k] = pv[1, k, g]
            for i in range(n):
                for k in range(d):
                    robot_pos[b, i, k] = robot_pos[b, i, k] + vel[i, k, g] * dt
            steps[b] = st
            time[b] = st * dt

            # TransportSim.step after the physics, with the observation row. The workspace
            # rule (task's "separation") watches the responding robots only: the failed one
            # (held still by this step's failure stage) counts 0 there (sim._team_dist2).
            dmin = 0.0
            dmax = 0.0
            left = -1
            if fails and failure[b, 0] >= 0 and st - 1 >= failure[b, 1]:
                left = failure[b, 0]
            for i in range(n):
                x0 = robot_pos[b, i, 0] - object_pos[b, 0]
                obs[b, i * d] = x0
                t1 = 0.0
                t2 = 0.0
                if d > 1:
                    x1 = robot_pos[b, i, 1] - object_pos[b, 1]
                    obs[b, i * d + 1] = x1
                    t1 = x1 * x1
                    if d > 2:
                        x2 = robot_pos[b, i, 2] - object_pos[b, 2]
                        obs[b, i * d + 2] = x2
                        t2 = x2 * x2
                d2 = _dot_short(x0 * x0, t1, t2, d)
                watched = 0.0 if i == left else d2
                if i == 0:
                    dmin = d2
                    dmax = watched
                else:  # np.minimum / np.maximum chains: NaN propagates
                    if d2 < dmin or d2 != d2:
                        dmin = d2
                    if watched > dmax or watched != watched:
                        dmax = watched
                pi = radius - math.sqrt(d2)
                if pi < 0.0:
                    pi = 0.0
                pen[b, i] = pi
                buf[o_pen + i] = pi

            # The sums (numpy's pairwise summation), on the stack: op 0 sums a run (at most
            # 128 terms directly, longer ones split in two halves, a multiple of 8 first),
            # op 1 adds the last two values. The same algorithm as _pairwise_sum, written out
            # here on purpose: a call of a helper that takes arrays costs numba a reference
            # count update per call and per view, which was 40% of this loop (measured).
            for jb in range(n_jobs):
                ej = o_jobs + 3 * jb
                buf[o_stack] = buf[ej] + g * buf[ej + 2]
                buf[o_stack + 1] = buf[ej + 1]
                buf[o_stack + 2] = 0.0
                top = 1
                nv = 0
                while top > 0:
                    top -= 1
                    ep = o_stack + 3 * top
                    s0 = int(buf[ep])
                    m = int(buf[ep + 1])
                    if buf[ep + 2] == 1.0:
                        nv -= 1
                        buf[o_vals + nv - 1] = buf[o_vals + nv - 1] + buf[o_vals + nv]
                    elif m < 8:
                        res = 0.0
                        for i in range(s0, s0 + m):
                            res += buf[i]
                        buf[o_vals + nv] = res
                        nv += 1
                    elif m <= 128:
                        r0 = buf[s0]
                        r1 = buf[s0 + 1]
                        r2 = buf[s0 + 2]
                        r3 = buf[s0 + 3]
                        r4 = buf[s0 + 4]
                        r5 = buf[s0 + 5]
                        r6 = buf[s0 + 6]
                        r7 = buf[s0 + 7]
                        i = s0 + 8
                        stop = s0 + m - m % 8
                        while i < stop:
                            r0 += buf[i]
                            r1 += buf[i + 1]
                            r2 += buf[i + 2]
                            r3 += buf[i + 3]
                            r4 += buf[i + 4]
                            r5 += buf[i + 5]
                            r6 += buf[i + 6]
                            r7 += buf[i + 7]
                            i += 8
                        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
                        while i < s0 + m:
                            res += buf[i]
                            i += 1
                        buf[o_vals + nv] = res
                        nv += 1
                    else:
                        m2 = m // 2
                        m2 -= m2 % 8
                        buf[ep + 2] = 1.0  # after both halves: add them
                        buf[ep + 3] = s0 + m2  # right half, summed second
                        buf[ep + 4] = m - m2
                        buf[ep + 5] = 0.0
                        buf[ep + 6] = s0  # left half, summed first
                        buf[ep + 7] = m2
                        buf[ep + 8] = 0.0
                        top += 3
                buf[o_sums + jb] = buf[o_vals]
            r_action = 0.0
            if j_action >= 0:
                r_action = -w_action * (buf[o_sums + j_action] / nd)
            r_pen = 0.0
            if j_pen >= 0:
                r_pen = -w_pen * buf[o_sums + j_pen]
            ov = o_vc + g * d
            odv = o_dvc + g * d
            if kind == 4:
                for k in range(d):
                    buf[ov + k] = buf[o_sums + j_cmd + 2 * k]
                    buf[odv + k] = buf[o_sums + j_cmd + 2 * k + 1]

            sq_v = 0.0
            sq_e = 0.0
            t1 = 0.0
            t2 = 0.0
            u1 = 0.0
            u2 = 0.0
            for k in range(d):
                vo = pv[1, k, g]
                vc = buf[ov + k]
                e = vo - vc
                command_vel[b, k] = vc
                command_acc[b, k] = buf[odv + k]
                obs[b, nd + k] = vo
                obs[b, nd + d + k] = vc
                obs[b, nd + 2 * d + k] = buf[odv + k]
                obs[b, nd + 3 * d + k] = e
                if k == 0:
                    sq_v = vo * vo
                    sq_e = e * e
                elif k == 1:
                    t1 = vo * vo
                    u1 = e * e
                else:
                    t2 = vo * vo
                    u2 = e * e
            # The sensed entries of the observation (sim._Sensed): the true array plus sigma
            # times task.sensor_normals of the copy's key, its new step and the sensor's
            # stream (0: robot positions, 1: object velocity); the info keeps the truth.
            if pos_sigma > 0.0:
                base = _noise_base(noise_key[b], st, 0)
                pairs = (nd + 1) // 2
                for p in range(pairs):
                    zc, zs = _normal_pair(base, p, pairs)
                    buf[o_z + p] = zc
                    buf[o_z + pairs + p] = zs
                for i in range(n):
                    for k in range(d):
                        x = robot_pos[b, i, k] + pos_sigma * buf[o_z + i * d + k]
                        obs[b, i * d + k] = x - object_pos[b, k]
            if vel_sigma > 0.0:
                base = _noise_base(noise_key[b], st, 1)
                pairs = (d + 1) // 2
                for p in range(pairs):
                    zc, zs = _normal_pair(base, p, pairs)
                    buf[o_z + p] = zc
                    buf[o_z + pairs + p] = zs
                for k in range(d):
                    vo = object_vel[b, k] + vel_sigma * buf[o_z + k]
                    obs[b, nd + k] = vo
                    obs[b, nd + 3 * d + k] = vo - command_vel[b, k]
            speed2 = _dot_short(sq_v, t1, t2, d)
            e_norm = math.sqrt(_dot_short(sq_e, u1, u2, d))

            ls = lost_steps[b] + 1
            if dmin < radius2 or e_norm < tolerance:
                ls = 0
            lost_steps[b] = ls
            separated = not (dmax <= sep2)
            too_fast = not (speed2 <= speed2_max)
            lost = lost_limit >= 0 and ls >= lost_limit
            ended = separated or too_fast or lost
            rc = 0
            if separated:
                rc = 1
            elif too_fast:
                rc = 2
            elif lost:
                rc = 3
            code[b] = rc
            terminated[b] = ended
            truncated[b] = st >= episode_steps and not ended

            r_track = -e_norm
            r_term = 0.0
            if ended:
                r_term = term_scale * (episode_steps - st)
            terms[b, 0] = r_track
            terms[b, 1] = r_action
            terms[b, 2] = r_pen
            terms[b, 3] = r_term
            err[b] = e_norm
            reward[b] = r_track + r_action + r_pen + r_term
    return -1


# ---------------------------------------------------------------------------- reset
# TransportSim.reset_many after the draws: command.from_uniforms, command.evaluate at t = 0,
# the start (task.STARTS) and the observation, tracking error and penetration of the reset
# rows (sim.observation(), task's tracking error at reset, sim.penetration()).


def _start_uniforms(start_kind, n, d):
    """task.STARTS[...].n_uniforms: random, _even((N + 1) d) + N + 1; paper, 0."""
    if start_kind == 0:
        k = (n + 1) * d
        return k + k % 2 + n + 1
    return 0


def _command_uniforms(kind, consts, d):
    """command.n_uniforms(d) of the built-in families (consts of command_spec)."""
    if kind == 0:
        return 0
    if kind == 1:
        return 0 if consts[2] != 0.0 else 1 + d + d % 2
    plane = 6 if d == 3 else 0
    if kind == 2:
        return 4 + plane
    if kind == 3:
        return 3 + plane
    return 4 * d * int(consts[0])


def _check_sampling(kind, consts, d):
    need = 2
    if kind == 1:
        need = 3 + d
    elif kind != 0:
        need = 4
    if consts.shape[0] < need:
        raise ValueError("consts is too short for reset_rows (use command_spec)")


def _box_muller(u, j, c0, count, out):
    """commands.normals_from_uniforms of u[j, c0 : c0 + count] (count even) into out[:count]."""
    two_pi = 2.0 * math.pi
    for p in range(0, count, 2):
        r = math.sqrt(-2.0 * math.log1p(-u[j, c0 + p]))
        th = two_pi * u[j, c0 + p + 1]
        out[p] = r * math.cos(th)
        out[p + 1] = r * math.sin(th)


def _pairwise_sum(x, s0, m, stack, vals):
    """numpy's pairwise summation (np.add.reduce over a contiguous axis) of x[s0 : s0 + m],
    without recursion: a stack of (start, length, op) entries, op 1 adding the last two
    values (as in _control_step)."""
    stack[0] = s0
    stack[1] = m
    stack[2] = 0
    top = 1
    nv = 0
    while top > 0:
        top -= 1
        ep = 3 * top
        a = stack[ep]
        n = stack[ep + 1]
        if stack[ep + 2] == 1:
            nv -= 1
            vals[nv - 1] = vals[nv - 1] + vals[nv]
        elif n < 8:
            res = 0.0
            for i in range(a, a + n):
                res += x[i]
            vals[nv] = res
            nv += 1
        elif n <= 128:
            r0 = x[a]
            r1 = x[a + 1]
            r2 = x[a + 2]
            r3 = x[a + 3]
            r4 = x[a + 4]
            r5 = x[a + 5]
            r6 = x[a + 6]
            r7 = x[a + 7]
            i = a + 8
            stop = a + n - n % 8
            while i < stop:
                r0 += x[i]
                r1 += x[i + 1]
                r2 += x[i + 2]
                r3 += x[i + 3]
                r4 += x[i + 4]
                r5 += x[i + 5]
                r6 += x[i + 6]
                r7 += x[i + 7]
                i += 8
            res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
            while i < a + n:
                res += x[i]
                i += 1
            vals[nv] = res
            nv += 1
        else:
            n2 = n // 2
            n2 -= n2 % 8
            stack[ep + 2] = 1  # after both halves: add them
            stack[ep + 3] = a + n2  # right half, summed second
            stack[ep + 4] = n - n2
            stack[ep + 5] = 0
            stack[ep + 6] = a  # left half, summed first
            stack[ep + 7] = n2
            stack[ep + 8] = 0
            top += 3
    return vals[0]


def _reset_rows(
    u,
    idx,
    start_kind,
    k_start,
    directions,
    start_consts,
    kind,
    consts,
    robot_pos,
    object_pos,
    object_vel,
    time,
    steps,
    lost_steps,
    command_params,
    command_vel,
    command_acc,
    obs,
    err,
    pen,
    noise_key,
    scenario,
):
    nb, n, d = robot_pos.shape
    nd = n * d
    m = idx.shape[0]
    if (
        object_pos.shape != (nb, d)
        or object_vel.shape != (nb, d)
        or time.shape[0] != nb
        or steps.shape[0] != nb
        or lost_steps.shape[0] != nb
        or command_params.shape[0] != nb
        or command_vel.shape != (nb, d)
        or command_acc.shape != (nb, d)
        or directions.shape != (n, d)
        or u.shape[0] != m
        or obs.shape != (m, nd + 4 * d)
        or err.shape[0] != m
        or pen.shape != (m, n)
    ):
        raise ValueError("reset_rows: inconsistent array shapes")
    if start_kind != 0 and start_kind != 1:
        raise ValueError("start_kind must be 0 (random) or 1 (paper), see start_spec")
    if start_consts.shape[0] < 3 or (start_kind == 1 and start_consts.shape[0] < 3 + nd + d):
        raise ValueError("start_consts is too short (use start_spec)")
    _check_kind(kind, consts, d, command_params.shape[1])
    _check_sampling(kind, consts, d)
    if k_start != _start_uniforms(start_kind, n, d):
        raise ValueError("k_start is not the start's number of uniforms (see reset_uniforms)")
    _check_scenario(scenario)
    k_params = int(scenario[S_PARAMETER_UNIFORMS])
    if u.shape[1] != k_start + _command_uniforms(kind, consts, d) + k_params:
        raise ValueError("u has the wrong number of columns (see reset_uniforms)")
    pos_sigma = scenario[S_POSITION_NOISE]
    vel_sigma = scenario[S_VELOCITY_NOISE]
    if (pos_sigma > 0.0 or vel_sigma > 0.0) and noise_key.shape[0] != nb:
        raise ValueError("reset_rows: inconsistent array shapes")
    rows = np.empty(m, dtype=np.int64)
    for j in range(m):  # numpy's indexing: negative indices count from the end
        b = idx[j]
        if b < 0:
            b += nb
        if b < 0 or b >= nb:
            raise IndexError("reset_rows: index out of range")
        rows[j] = b

    radius = start_consts[0]
    pos_noise = start_consts[1]
    vel_noise = start_consts[2]
    two_pi = 2.0 * math.pi
    k_ball = (n + 1) * d
    k_dir = k_ball + k_ball % 2
    nc = int(consts[0]) if kind == 4 else 0
    g = np.empty(max(k_dir, 8))  # normals
    tmp = np.empty(max(3 * d * nc, 9))  # the command's parameter rows before writing
    terms = np.empty(max(2 * nc, 1))
    stack = np.empty(3 * _STACK_ENTRIES, dtype=np.int64)
    vals = np.empty(_STACK_VALUES)

    for j in range(m):
        b = rows[j]
        uc = k_start
        # command.from_uniforms, then command.evaluate at t = 0.
        if kind == 0:  # paper: no parameters; v = (-s [cos wt, sin wt]) @ basis
            ms = -consts[0]
            w = consts[1]
            wt = w * 0.0
            c = math.cos(wt)
            sn = math.sin(wt)
            x0 = ms * c
            x1 = ms * sn
            msw = ms * w
            y0 = msw * -sn
            y1 = msw * c
            command_vel[b, 0] = x0 * 1.0 + x1 * 0.0
            command_acc[b, 0] = y0 * 1.0 + y1 * 0.0
            if d == 2:
                command_vel[b, 1] = x0 * 0.0 + x1 * 1.0
                command_acc[b, 1] = y0 * 0.0 + y1 * 1.0
            elif d == 3:
                h = math.sqrt(0.5)
                command_vel[b, 1] = x0 * 0.0 + x1 * h
                command_vel[b, 2] = x0 * 0.0 + x1 * h
                command_acc[b, 1] = y0 * 0.0 + y1 * h
                command_acc[b, 2] = y0 * 0.0 + y1 * h
        elif kind == 1:  # constant: speed * a Gaussian direction, or the fixed velocity
            if consts[2] != 0.0:
                for k in range(d):
                    tmp[k] = consts[3 + k]
            else:
                _box_muller(u, j, uc + 1, d + d % 2, g)
                t1 = 0.0
                t2 = 0.0
                if d > 1:
                    t1 = g[1] * g[1]
                if d > 2:
                    t2 = g[2] * g[2]
                norm = math.sqrt(_dot_short(g[0] * g[0], t1, t2, d))
                speed = consts[0] + (consts[1] - consts[0]) * u[j, uc]
                for k in range(d):
                    x = 1.0 if k == 0 else 0.0
                    if norm > 1e-9:
                        x = g[k] / norm
                    tmp[k] = speed * x
            for k in range(d):
                command_params[b, k] = tmp[k]
                command_vel[b, k] = tmp[k]
                command_acc[b, k] = 0.0
        elif kind == 2 or kind == 3:  # circle, lissajous: head, then the plane (u, w)
            s = consts[0] + (consts[1] - consts[0]) * u[j, uc]
            r = consts[2] + (consts[3] - consts[2]) * u[j, uc + 1]
            if kind == 2:
                sense = 1.0 if u[j, uc + 2] < 0.5 else -1.0
                om = s / r * sense
                phase = two_pi * u[j, uc + 3]
                c0 = uc + 4
            else:
                om = two_pi / r
                phase = two_pi * u[j, uc + 2]
                c0 = uc + 3
            tmp[0] = s
            tmp[1] = om
            tmp[2] = phase
            for k in range(2 * d):
                tmp[3 + k] = 0.0
            if d < 3:  # 1D: u = [1], w = [0]; 2D: the fixed plane
                tmp[3] = 1.0
                if d == 2:
                    tmp[6] = 1.0
            else:  # commands._planes: Gram-Schmidt on two Gaussian vectors
                _box_muller(u, j, c0, 6, g)
                na = math.sqrt(_dot_short(g[0] * g[0], g[1] * g[1], g[2] * g[2], 3))
                for k in range(3):
                    x = 1.0 if k == 0 else 0.0
                    if na > 1e-9:
                        x = g[k] / na
                    tmp[3 + k] = x
                a0 = tmp[3]
                a1 = tmp[4]
                a2 = tmp[5]
                dot = _dot_short(g[3] * a0, g[4] * a1, g[5] * a2, 3)
                b0 = g[3] - dot * a0
                b1 = g[4] - dot * a1
                b2 = g[5] - dot * a2
                # The fallback: a x e_z (a x e_x when a is along e_z), normalised (np.cross,
                # np.linalg.norm).
                e0 = 0.0
                e2 = 1.0
                if not abs(a2) < 0.9:
                    e0 = 1.0
                    e2 = 0.0
                e1 = 0.0
                f0 = a1 * e2 - a2 * e1
                f1 = a2 * e0 - a0 * e2
                f2 = a0 * e1 - a1 * e0
                nf = math.sqrt((0.0 + f0 * f0 + f1 * f1) + f2 * f2)
                f0 /= nf
                f1 /= nf
                f2 /= nf
                nb2 = math.sqrt(_dot_short(b0 * b0, b1 * b1, b2 * b2, 3))
                if nb2 > 1e-9:
                    tmp[6] = b0 / nb2
                    tmp[7] = b1 / nb2
                    tmp[8] = b2 / nb2
                else:
                    tmp[6] = f0
                    tmp[7] = f1
                    tmp[8] = f2
            for k in range(3 + 2 * d):
                command_params[b, k] = tmp[k]
            th = om * 0.0 + phase
            if kind == 2:
                c = math.cos(th)
                sn = math.sin(th)
                som = s * om
                for k in range(d):
                    uu = tmp[3 + k]
                    ww = tmp[3 + d + k]
                    command_vel[b, k] = s * (c * uu + sn * ww)
                    command_acc[b, k] = som * (c * ww - sn * uu)
            else:
                a = s / math.sqrt(2.0)
                c1 = math.cos(th)
                c2 = math.cos(2.0 * th)
                s1 = math.sin(th)
                s2 = math.sin(2.0 * th)
                aom = a * om
                for k in range(d):
                    uu = tmp[3 + k]
                    ww = tmp[3 + d + k]
                    command_vel[b, k] = a * (c1 * uu + c2 * ww)
                    command_acc[b, k] = aom * (-s1 * uu - 2.0 * s2 * ww)
        else:  # random_smooth: amplitudes, frequencies, phases, each (d, nc)
            dk = d * nc
            scale = consts[1] / math.sqrt(d)
            lo = consts[2]
            span = consts[3] - consts[2]
            for q in range(dk):
                amp = 0.2 + 0.8 * u[j, uc + q]
                if u[j, uc + dk + q] < 0.5:
                    amp = amp * 1.0
                else:
                    amp = amp * -1.0
                tmp[q] = amp
                tmp[dk + q] = lo + span * u[j, uc + 2 * dk + q]
                tmp[2 * dk + q] = two_pi * u[j, uc + 3 * dk + q]
            for k in range(d):
                for i in range(nc):
                    terms[i] = abs(tmp[k * nc + i])
                f = scale / _pairwise_sum(terms, 0, nc, stack, vals)
                for i in range(nc):
                    tmp[k * nc + i] = tmp[k * nc + i] * f
            for q in range(3 * dk):
                command_params[b, q] = tmp[q]
            for k in range(d):
                for i in range(nc):
                    q = k * nc + i
                    amp = tmp[q]
                    om = tmp[dk + q]
                    th = om * 0.0 + tmp[2 * dk + q]
                    terms[i] = amp * math.sin(th)
                    terms[nc + i] = amp * om * math.cos(th)
                command_vel[b, k] = _pairwise_sum(terms, 0, nc, stack, vals)
                command_acc[b, k] = _pairwise_sum(terms, nc, nc, stack, vals)

        # The start.
        if start_kind == 0:  # uniform points in balls: rows 0..N-1 robots, row N v_o
            _box_muller(u, j, 0, k_dir, g)
            inv_d = 1.0 / d
            for i in range(n + 1):
                x0 = g[i * d]
                t1 = 0.0
                t2 = 0.0
                if d > 1:
                    t1 = g[i * d + 1] * g[i * d + 1]
                if d > 2:
                    t2 = g[i * d + 2] * g[i * d + 2]
                norm = math.sqrt(_dot_short(x0 * x0, t1, t2, d))
                if not norm > 0.0:
                    norm = 1.0
                ur = u[j, k_dir + i]
                if d == 1:  # numpy's power: exponent 1 is the identity, 0.5 a square root
                    rad = ur
                elif d == 2:
                    rad = math.sqrt(ur)
                else:
                    rad = ur**inv_d
                for k in range(d):
                    ball = g[i * d + k] / norm * rad
                    if i < n:
                        robot_pos[b, i, k] = directions[i, k] * radius + pos_noise * ball
                    else:
                        object_vel[b, k] = vel_noise * ball
            for k in range(d):
                object_pos[b, k] = 0.0
        else:  # the paper's state
            for i in range(n):
                for k in range(d):
                    robot_pos[b, i, k] = start_consts[3 + i * d + k]
            for k in range(d):
                object_pos[b, k] = start_consts[3 + nd + k]
                object_vel[b, k] = 0.0
        time[b] = 0.0
        steps[b] = 0
        lost_steps[b] = 0

    # The outputs, read back from the state (as sim.observation()[idx] would).
    for j in range(m):
        b = rows[j]
        for i in range(n):
            x0 = robot_pos[b, i, 0] - object_pos[b, 0]
            obs[j, i * d] = x0
            t1 = 0.0
            t2 = 0.0
            if d > 1:
                x1 = robot_pos[b, i, 1] - object_pos[b, 1]
                obs[j, i * d + 1] = x1
                t1 = x1 * x1
                if d > 2:
                    x2 = robot_pos[b, i, 2] - object_pos[b, 2]
                    obs[j, i * d + 2] = x2
                    t2 = x2 * x2
            pi = radius - math.sqrt(_dot_short(x0 * x0, t1, t2, d))
            if pi < 0.0:  # np.maximum(., 0.0): NaN stays NaN
                pi = 0.0
            pen[j, i] = pi
        sq0 = 0.0
        sq1 = 0.0
        sq2 = 0.0
        for k in range(d):
            vo = object_vel[b, k]
            vc = command_vel[b, k]
            e = vo - vc
            obs[j, nd + k] = vo
            obs[j, nd + d + k] = vc
            obs[j, nd + 2 * d + k] = command_acc[b, k]
            obs[j, nd + 3 * d + k] = e
            if k == 0:
                sq0 = e * e
            elif k == 1:
                sq1 = e * e
            else:
                sq2 = e * e
        err[j] = math.sqrt(_dot_short(sq0, sq1, sq2, d))
        # The sensed entries (as in _observe), of the key the host drew for the episode.
        if pos_sigma > 0.0:
            base = _noise_base(noise_key[b], steps[b], 0)
            pairs = (nd + 1) // 2
            for p in range(pairs):
                zc, zs = _normal_pair(base, p, pairs)
                g[p] = zc
                g[pairs + p] = zs
            for i in range(n):
                for k in range(d):
                    x = robot_pos[b, i, k] + pos_sigma * g[i * d + k]
                    obs[j, i * d + k] = x - object_pos[b, k]
        if vel_sigma > 0.0:
            base = _noise_base(noise_key[b], steps[b], 1)
            pairs = (d + 1) // 2
            for p in range(pairs):
                zc, zs = _normal_pair(base, p, pairs)
                g[p] = zc
                g[pairs + p] = zs
            for k in range(d):
                vo = object_vel[b, k] + vel_sigma * g[k]
                obs[j, nd + k] = vo
                obs[j, nd + 3 * d + k] = vo - command_vel[b, k]


_HELPERS = (
    "_dot_short",
    "_param_size",
    "_check_kind",
    "_start_uniforms",
    "_command_uniforms",
    "_check_sampling",
    "_box_muller",
    "_pairwise_sum",
    "_mix",
    "_noise_base",
    "_normal_pair",
    "_check_scenario",
)


def load_kernels() -> types.SimpleNamespace:
    """Compile (or load from numba's cache) the kernels; the result is cached per process.

    Returns a namespace with

    ``control_step(robot_pos, object_pos, object_vel, time, steps, lost_steps, command_params,
    command_vel, command_acc, action, params, kind, consts, obs, reward, terms, err, pen, code,
    terminated, truncated) -> int``
        One control step of every copy of the nominal task, in place. Inputs: the state arrays of a
        ``TransportSim`` (``robot_pos (B, N, d)``, ``object_pos``/``object_vel``/
        ``command_vel``/``command_acc (B, d)`` float64, ``time (B,)`` float64,
        ``steps``/``lost_steps (B,)`` int64, ``command_params (B, P)``), the normalised
        actions ``(B, N * d)`` float64 (clipped here), :func:`step_params`, and ``kind``,
        ``consts`` of :func:`command_spec`. Outputs (written): ``obs (B, N*d + 4*d)``,
        ``reward (B,)``, ``terms (B, 4)`` (tracking, action, penetration, termination),
        ``err (B,)`` (``|v_o - v_c|``), ``pen (B, N)``, ``code (B,)`` int8 (0 none, k:
        ``TERMINATION_REASONS[k - 1]``), ``terminated``/``truncated (B,)`` bool. Returns -1,
        or the first row with a non-finite action, in which case nothing was written.
        Arrays should be C-contiguous (other layouts work but compile another
        specialisation); inconsistent shapes raise ``ValueError``.

    ``scenario_step(<the 21 arguments of control_step>, contact_gain, speed_scale,
    action_delay, action_history, failure, force_amplitude, force_phase, noise_key, scenario)
    -> int``
        ``control_step`` in a scenario: the sim's hidden parameters (``contact_gain (B,)``,
        ``speed_scale (B, N)``, ``force_amplitude``/``force_phase (B, d)`` float64,
        ``action_delay (B,)`` and ``failure (B, 2)`` int64, ``noise_key (B,)`` uint64), its
        delay line ``action_history (B, D, N, d)`` (shifted in place; ``D`` is
        ``scenario[S_DELAY_LINE]``) and :func:`scenario_spec`. Arrays of stages, parameters
        or sensors the scenario leaves off are not read. The action stages act in
        ``task.ACTION_STAGES`` order on the clipped action times ``max_robot_speed`` (the
        action penalty reads the clipped action); the observation reads the sensed robot
        positions and object velocity, the info values the true ones. A delay outside
        ``[0, D]`` or a failing robot that is not one raises ``ValueError``, before anything
        moves.

    ``reset_rows(u, idx, start_kind, k_start, directions, start_consts, kind, consts,
    robot_pos, object_pos, object_vel, time, steps, lost_steps, command_params, command_vel,
    command_acc, obs, err, pen, noise_key, scenario) -> None``
        ``TransportSim.reset_many(idx, rngs)`` after its draws ``u[j] = rngs[j].random(k_start
        + k_cmd + k_params)`` (``u (m, k_start + k_cmd + k_params)`` float64,
        :func:`reset_uniforms`, ``k_params = scenario[S_PARAMETER_UNIFORMS]``, the hidden
        parameters' uniforms, which the caller maps to the parameters itself, before this
        call: the observation reads the episode's ``noise_key``): the command's
        parameters (``from_uniforms`` of ``u[:, k_start:]``) and ``v_c``, ``dv_c`` at ``t =
        0``, the start (``start_kind``, ``k_start``, ``start_consts`` of :func:`start_spec`,
        ``directions (N, d)`` the config's ``direction_matrix``), ``time``, ``steps``,
        ``lost_steps`` zeroed, in rows ``idx (m,)`` int64 of the state arrays (negative
        indices count from the end, as in numpy; out of range: ``IndexError``); ``kind``,
        ``consts`` of :func:`command_spec`. Outputs for the reset rows, read back from the
        state: ``obs (m, N*d + 4*d)`` (``sim.observation()[idx]``, with the scenario's sensor
        noise), ``err (m,)`` (``|v_o - v_c|``), ``pen (m, N)`` (``sim.penetration()[idx]``).
        Inconsistent shapes or counts raise ``ValueError`` before anything is written.

    ``observe(robot_pos, object_pos, object_vel, command_vel, command_acc, steps, noise_key,
    scenario, obs) -> None``
        The observations alone (``sim.observation()``, with the sensor noise of the copies'
        ``noise_key`` and ``steps``), into ``obs``.

    ``cached``: whether the compiled code is cached on disk. Raises ``ImportError`` if numba
    is not importable or disabled (:data:`AVAILABLE` is false).
    """
    global _kernels
    if os.environ.get(DISABLE_ENV_VAR, "").strip() == "1":
        raise ImportError(f"the compiled kernels are disabled ({DISABLE_ENV_VAR}=1)")
    if _kernels is not None:
        return _kernels
    with _lock:
        if _kernels is not None:
            return _kernels
        if _import_numba() is None:
            raise ImportError("the compiled kernels need numba, which cannot be imported")
        numba = _import_numba()
        options = {"nogil": True, "error_model": "numpy"}  # no fastmath: bitwise arithmetic
        cached = True

        def jit(func, **more):
            nonlocal cached
            if cached:
                try:
                    return numba.njit(cache=True, **options, **more)(func)
                except RuntimeError as exc:  # numba found no writable cache location
                    cached = False
                    warnings.warn(
                        f"cotransport_env.compiled: numba cannot cache the kernels ({exc}); "
                        "they are compiled again in every process (set NUMBA_CACHE_DIR to a "
                        "writable directory)",
                        RuntimeWarning,
                        stacklevel=4,
                    )
            return numba.njit(cache=False, **options, **more)(func)

        g = globals()
        for name in _HELPERS:
            if not hasattr(g[name], "py_func"):
                g[name] = jit(g[name])
        _kernels = types.SimpleNamespace(
            control_step=jit(_control_step),
            scenario_step=jit(_scenario_step),
            observe=jit(_observe),
            reset_rows=jit(_reset_rows),
            cached=cached,
        )
        return _kernels
