"""numba-compiled kernels for the built-in command families, starts and scenarios: a control
step (``TransportSim.act``: the action stages, ``TransportSim.step`` and
``TransportSim.observation`` in one call) and a reset (``TransportSim.reset_many`` after the
random draws and the scenario's hidden parameters, with the observation, tracking error and
penetration of the reset copies).

The nominal task steps with ``control_step``; a scenario (``cotransport_env.task.SCENARIOS``:
any knob off its neutral value) with ``scenario_step``, which also takes the sim's hidden
episode parameters and delay line (:data:`SCENARIO_ARRAYS`) and :func:`scenario_spec`:
per-robot speed limits, the action delay line, the failing robot, a contact gain per copy,
drag and the external force (then classical RK4 on ``(q, v)``, as ``dynamics._step_rk4``), and
the sensor noise of ``task.sensor_normals`` on the observation. The hidden parameters are drawn
on the host, by the declaration's own ``EpisodeParameter.draw``
(``TransportSim._draw_parameters``), before ``reset_rows``.

The kernels are generated (``cotransport_env/_kernels.py``, by ``python -m
cotransport_env.kernel_rules``) from one template, ``kernel_template.py.in``, and one kernel
rule per built-in observation field, reward term, termination rule, action stage, sensor and
info field (:mod:`cotransport_env.kernel_rules`): both step kernels are made from the same rules
and the same body (the nominal one without the scenario's lines, so that its first compile and
its step stay as cheap as before the scenarios), and the layout they write (observation offsets
and size, the columns of ``terms``, the termination codes, the info keys) is the declaration's
order. :func:`kernel_mismatch` compares the generated tables with ``task.builtin()`` (at
import) and each rule's fingerprint with the numpy rule's (on first use): a built-in rule of
``task.py`` edited without its kernel rule runs numpy, with a :class:`BackendFallbackWarning`
saying which rule, as does every other fallback of ``TransportSim(backend=None)`` (a user
command, a changed declaration, numba missing; once per reason).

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
  ``scenario_step``, ``reset_rows`` and ``observe``, see :func:`load_kernels`) and
  :func:`compile_kernels` (the same of another rendered module);
- the kernels' argument order :data:`STATE_ARRAYS`, :data:`OUTPUT_ARRAYS`,
  :data:`SCENARIO_ARRAYS`; the layout :data:`REWARD_TERMS`, :data:`TERMINATION_REASONS`;
- :func:`kernel_mismatch`, :class:`BackendFallbackWarning`, :func:`fallback_warning`;
- :func:`command_spec` ``(command, dim) -> (kind, consts) | None``;
- :func:`start_spec` ``(config) -> (start_kind, k_start, start_consts) | None`` and
  :func:`reset_uniforms` ``(config) -> (k_start, k_cmd) | None`` (the uniforms per copy that
  ``reset_rows`` maps to the world, counted by the kernel's own rules); the start codes
  ``START_RANDOM``, ``START_PAPER``;
- :func:`step_params` ``(config) -> ndarray`` with the entries ``P_*`` (:data:`PARAM_NAMES`);
- :func:`scenario_spec` ``(config) -> ndarray`` with the entries ``S_*``
  (:data:`SCENARIO_NAMES`, length :data:`N_SCENARIO`; ``S_HAS_*`` are 0/1 flags, the others
  values): what ``scenario_step``, ``reset_rows`` and ``observe`` evaluate of the scenario;
- the kind codes ``KIND_PAPER`` .. ``KIND_RANDOM_SMOOTH``;
- :func:`set_default_backend`, :func:`default_backend`: the per-process default of
  ``TransportSim(backend=None)``.
"""

from __future__ import annotations

import importlib
import os
import sys
import threading
import types
import warnings

import numpy as np

from cotransport_env import _kernels
from cotransport_env._kernels import (  # the entries of step_params and scenario_spec
    N_PARAMS,
    N_SCENARIO,
    P_ACTION_PENALTY,
    P_CONTACT_GAIN,
    P_CONTACT_RADIUS,
    P_CONTROL_DT,
    P_EPISODE_STEPS,
    P_LOST_CONTACT_STEPS,
    P_MAX_ROBOT_SPEED,
    P_N_SUBSTEPS,
    P_PENETRATION_PENALTY,
    P_RADIUS2,
    P_SEP2,
    P_SPEED2,
    P_TERM_SCALE,
    P_TRACKING_TOLERANCE,
    PARAM_NAMES,
    S_DELAY_LINE,
    S_HAS_CONTACT_GAIN,
    S_HAS_FAILURE,
    S_HAS_FORCE,
    S_HAS_SPEED_LIMITS,
    S_OBJECT_DRAG,
    S_OMEGA,
    S_PARAMETER_UNIFORMS,
    S_POSITION_NOISE,  # noqa: F401  (set by knob in scenario_spec)
    S_VELOCITY_NOISE,  # noqa: F401
    SCENARIO_NAMES,
)
from cotransport_env.commands import (
    CircleCommand,
    ConstantCommand,
    LissajousCommand,
    PaperCommand,
    RandomSmoothCommand,
)

__all__ = [
    "DISABLE_ENV_VAR",
    "KIND_CIRCLE",
    "KIND_CONSTANT",
    "KIND_LISSAJOUS",
    "KIND_PAPER",
    "KIND_RANDOM_SMOOTH",
    "N_SCENARIO",
    "OUTPUT_ARRAYS",
    "PARAM_NAMES",
    "REWARD_TERMS",
    "SCENARIO_ARRAYS",
    "SCENARIO_NAMES",
    "START_PAPER",
    "START_RANDOM",
    "STATE_ARRAYS",
    "TERMINATION_REASONS",
    "BackendFallbackWarning",
    "command_spec",
    "compile_kernels",
    "default_backend",
    "fallback_warning",
    "kernel_mismatch",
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

#: The layout the kernels write and the arrays they take, re-exported from the generated
#: module (its tables are checked against the declaration, see :func:`kernel_mismatch`):
#: termination code ``k`` is ``TERMINATION_REASONS[k - 1]`` (the built-in rules of
#: :mod:`cotransport_env.task`, in order; the first rule that fires wins), the columns of
#: ``terms`` are ``REWARD_TERMS``.
TERMINATION_REASONS = _kernels.TERMINATION_REASONS
REWARD_TERMS = _kernels.REWARD_TERMS
STATE_ARRAYS = _kernels.STATE_ARRAYS
OUTPUT_ARRAYS = _kernels.OUTPUT_ARRAYS
SCENARIO_ARRAYS = _kernels.SCENARIO_ARRAYS


class BackendFallbackWarning(UserWarning):
    """A ``TransportSim`` left to choose its backend (``backend=None``) runs the numpy
    reference where the compiled kernel would be expected (about 10x slower for one env):
    the message says why. Issued once per reason and process."""


# ---------------------------------------------------------------------------- availability
_numba_import: list = []  # [module or None], filled on first use
_loaded = None  # the namespace of load_kernels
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
    k_start = _py(_kernels._start_uniforms)(kind, config.n_robots, config.dim)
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
    return start[1], _py(_kernels._command_uniforms)(spec[0], spec[1], config.dim)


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
    out[S_HAS_SPEED_LIMITS] = "speed_limits" in stages
    out[S_DELAY_LINE] = config.action_delay[1] if "delay" in stages else 0
    out[S_HAS_FAILURE] = "failure" in stages
    out[S_HAS_CONTACT_GAIN] = any(p.name == "contact_gain" for p in active)
    # The same expressions as TransportSim.step and TransportSim._force_spec.
    out[S_OBJECT_DRAG] = config.object_drag
    out[S_HAS_FORCE] = config.disturbance_force > 0.0
    for sensor in decl.sensors:  # their standard deviations, by knob (0: off)
        out[SCENARIO_NAMES.index(sensor.knob)] = getattr(config, sensor.knob)
    out[S_OMEGA] = 2.0 * np.pi / config.disturbance_period
    out[S_PARAMETER_UNIFORMS] = sum(p.n_uniforms(config) for p in active)
    # The observation options: the blocks of each option field (task.ObsField.option).
    for f in decl.observation:
        if f.option is not None:
            out[SCENARIO_NAMES.index(f.option)] = f.count(config)
    return out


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
        ``consts`` of :func:`command_spec`. Outputs (written): ``obs (B, layout size)``
        (``N*d + 4*d`` for the built-in fields), ``reward (B,)``, ``terms (B, T)`` (the
        :data:`REWARD_TERMS` in order: tracking, action, penetration, termination),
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
        state: ``obs (m, layout size)`` (``sim.observation()[idx]``, with the scenario's sensor
        noise), ``err (m,)`` (``|v_o - v_c|``), ``pen (m, N)`` (``sim.penetration()[idx]``).
        Inconsistent shapes or counts raise ``ValueError`` before anything is written.

    ``observe(robot_pos, object_pos, object_vel, command_vel, command_acc, steps, noise_key,
    scenario, obs) -> None``
        The observations alone (``sim.observation()``, with the sensor noise of the copies'
        ``noise_key`` and ``steps``), into ``obs``.

    ``cached``: whether the compiled code is cached on disk. Raises ``ImportError`` if numba
    is not importable or disabled (:data:`AVAILABLE` is false).
    """
    global _loaded
    if os.environ.get(DISABLE_ENV_VAR, "").strip() == "1":
        raise ImportError(f"the compiled kernels are disabled ({DISABLE_ENV_VAR}=1)")
    if _loaded is not None:
        return _loaded
    with _lock:
        if _loaded is None:
            _loaded = compile_kernels(_kernels)
        return _loaded


def compile_kernels(module) -> types.SimpleNamespace:
    """:func:`load_kernels` of ``module``: ``cotransport_env._kernels`` or another module
    rendered by :func:`cotransport_env.kernel_rules.render` (a declaration with rules of its
    own); each kernel compiles on its first call. Its helpers are rebound to their compiled
    dispatchers in the module."""
    numba = _import_numba()
    if numba is None:
        raise ImportError("the compiled kernels need numba, which cannot be imported")
    options = {"nogil": True, "error_model": "numpy"}  # no fastmath: bitwise arithmetic
    cached = True

    def jit(func):
        nonlocal cached
        if cached:
            try:
                return numba.njit(cache=True, **options)(func)
            except RuntimeError as exc:  # numba found no writable cache location
                cached = False
                warnings.warn(
                    f"cotransport_env.compiled: numba cannot cache the kernels ({exc}); "
                    "they are compiled again in every process (set NUMBA_CACHE_DIR to a "
                    "writable directory)",
                    RuntimeWarning,
                    stacklevel=5,
                )
        return numba.njit(cache=False, **options)(func)

    g = vars(module)  # the kernels' calls resolve to the compiled helpers
    for name in module.HELPERS:
        if not hasattr(g[name], "py_func"):
            g[name] = jit(g[name])
    return types.SimpleNamespace(
        control_step=jit(module._control_step),
        scenario_step=jit(module._scenario_step),
        observe=jit(module._observe),
        reset_rows=jit(module._reset_rows),
        cached=cached,
    )


# ---------------------------------------------------------------------------- the rules
def _layout_mismatch() -> str | None:
    """What differs between the generated kernels' tables and ``task.builtin()``'s names
    and order (cheap: checked at import)."""
    from cotransport_env import task

    decl = task.builtin()
    for what, kernel, declared in (
        ("observation fields", _kernels.OBSERVATION, tuple((f.name, f.per_robot, f.option) for f in decl.observation)),
        ("reward terms", _kernels.REWARD_TERMS, tuple(t.name for t in decl.reward_terms)),
        ("termination rules", _kernels.TERMINATION_REASONS, decl.reasons),
        ("action stages", _kernels.ACTION_STAGES, tuple(s.name for s in decl.action_stages)),
        ("sensors", _kernels.SENSORS, tuple((s.state, s.knob, s.option) for s in decl.sensors)),
        ("info fields", _kernels.INFO_FIELDS, tuple(f.name for f in decl.info_fields)),
    ):  # fmt: skip
        if kernel != declared:
            return (
                f"the built-in task's {what} are {declared}, the compiled kernels' {kernel} "
                "(regenerate them: python -m cotransport_env.kernel_rules)"
            )
    return None


_LAYOUT_MISMATCH = _layout_mismatch()
_rules_checked: list = []  # [reason or None], filled on first use


def kernel_mismatch() -> str | None:
    """Why the compiled kernels do not implement ``task.builtin()`` (``None``: they do): the
    layout they write (checked at import) and each built-in rule's
    :func:`~cotransport_env.kernel_rules.fingerprint` against the one the kernels' rule table
    recorded (checked once per process, on first use: an edited rule of ``task.py`` whose
    kernel rule was not brought in line). ``TransportSim`` then runs the numpy reference."""
    if _LAYOUT_MISMATCH is not None:
        return _LAYOUT_MISMATCH
    if not _rules_checked:
        from cotransport_env import kernel_rules, task

        decl = task.builtin()
        recorded = {(kind, name): fp for kind, name, fp in _kernels.FINGERPRINTS}
        changed = []
        for kind, _ in kernel_rules._KINDS:
            for entry in getattr(decl, kind):
                name = kernel_rules._entry_name(entry)
                now = kernel_rules.fingerprint(entry)
                if now is not None and now != recorded.get((kind, name)):
                    changed.append(f"{kind} {name!r}")
        _rules_checked.append(
            None
            if not changed
            else "the built-in rules "
            + ", ".join(changed)
            + " of cotransport_env.task changed since the compiled kernels were generated "
            "(bring their kernel rules in cotransport_env.kernel_rules in line, then run "
            "python -m cotransport_env.kernel_rules)"
        )
    return _rules_checked[0]


_warned: set = set()


def fallback_warning(reason: str) -> None:
    """Warn (:class:`BackendFallbackWarning`) that a sim runs the numpy reference because of
    ``reason``, once per reason and process."""
    if reason in _warned:
        return
    _warned.add(reason)
    level, frame = 2, sys._getframe(1)
    while frame is not None and frame.f_globals.get("__name__", "").startswith("cotransport_env"):
        level, frame = level + 1, frame.f_back  # point at the code that built the env
    warnings.warn(
        f"cotransport_env: running the numpy reference (about 10x slower for one env), not "
        f"the compiled kernel: {reason}",
        BackendFallbackWarning,
        stacklevel=level,
    )
