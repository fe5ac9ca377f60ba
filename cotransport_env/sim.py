"""TransportSim: the one batched simulation core behind every environment.

It owns the state of ``B`` independent copies of the world (robots, object, time, command),
samples their starts and commands from one ``numpy.random.Generator`` per copy, and steps
them with :func:`dynamics.step_zoh`. What is observed, rewarded, reported and when an episode
ends is declared in :mod:`cotransport_env.task`; this module evaluates that declaration. The
Gymnasium env is this with ``B = 1``, the vector env with ``B = K``; the PettingZoo env slices
the same observation per agent. Nothing here knows about an API.

:meth:`TransportSim.act` is the step every env calls. It runs the compiled kernel of
:mod:`cotransport_env.compiled` when that covers the config (built-in command family and
task, numba installed) and the numpy reference otherwise; ``tests/test_compiled.py`` holds
the two equal.
"""

from __future__ import annotations

import operator
import os
from dataclasses import dataclass
from typing import Any, NoReturn

import numpy as np

from cotransport_env import _kernels, compiled, task
from cotransport_env.checks import is_int
from cotransport_env.commands import COMMANDS
from cotransport_env.config import TransportConfig
from cotransport_env.dynamics import min_over_axis1, penetrations, step_zoh
from cotransport_env.task import TERMINATION_REASONS, ObsLayout, StepContext

__all__ = [
    "TERMINATION_REASONS",
    "NonFiniteActionError",
    "ObsLayout",
    "StepBuffers",
    "StepResult",
    "TransportSim",
]

_BUILTIN_COMMANDS = tuple(COMMANDS.values())


class NonFiniteActionError(ValueError):
    """An action with NaN or inf entries; ``rows`` are the copies that have one. Raised by
    :meth:`TransportSim.act` before anything moves (the envs rephrase it for their API)."""

    def __init__(self, rows):
        self.rows = [int(k) for k in rows]
        super().__init__(f"actions must be finite; copies {self.rows[:10]} are not")


@dataclass
class StepResult:
    """What one control step produced, batched (``B`` leading).

    ``terms`` maps each :data:`~cotransport_env.task.REWARD_TERMS` name to its ``(B,)``
    values (they add up to ``reward``); ``observation`` is set by :meth:`TransportSim.act`.
    """

    reward: np.ndarray  # (B,)
    terminated: np.ndarray  # (B,) bool
    truncated: np.ndarray  # (B,) bool
    terms: dict[str, np.ndarray]
    tracking_error: np.ndarray  # (B,) |v_o - v_c|
    penetration: np.ndarray  # (B, N)
    termination_code: np.ndarray  # (B,) int: 0 none, k: TERMINATION_REASONS[k - 1]
    observation: np.ndarray | None = None  # (B, layout.size)
    reason_names: np.ndarray | None = None  # "" then the sim's termination rules' names

    @property
    def termination_reason(self) -> np.ndarray:
        """``(B,)`` object array of str: the rule that ended each copy, ``""`` for none."""
        return self.reason_names[self.termination_code]


@dataclass
class StepBuffers:
    """The compiled kernel's outputs for a batch (see :meth:`TransportSim.act_into`):
    ``terms`` holds the built-in reward terms in :data:`~cotransport_env.task.REWARD_TERMS`
    order, ``code`` the termination codes (0 none, k: ``TERMINATION_REASONS[k - 1]``); the
    fields are ``compiled.OUTPUT_ARRAYS``, in the kernel's order."""

    obs: np.ndarray
    reward: np.ndarray
    terms: np.ndarray
    err: np.ndarray
    pen: np.ndarray
    code: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray


class TransportSim:
    """``batch_size`` copies of the cooperative-transport task, stepped together.

    State (all numpy, batch first): ``robot_pos (B, N, n)``, ``object_pos (B, n)``,
    ``object_vel (B, n)``, ``time (B,)``, ``steps (B,)``, ``lost_steps (B,)`` (consecutive
    steps with no robot in contact and ``|v_o - v_c| >= tracking_tolerance``),
    ``command_params (B, P)``. Each copy draws its start and command from its own generator.

    ``backend``: ``"numba"`` (the compiled kernel of :mod:`cotransport_env.compiled`; a
    ``ValueError`` says why when it cannot run this config), ``"numpy"`` (the reference) or
    ``None``: numba where it covers the config, else numpy with a
    :class:`~cotransport_env.compiled.BackendFallbackWarning` saying why, once per reason (the
    default, also set per process with :func:`cotransport_env.compiled.set_default_backend`;
    ``COTRANSPORT_DISABLE_NUMBA=1`` runs numpy without a word). ``sim.backend`` says which
    runs.

    A command family that is not one of the built-in ones is user code: its parameters and
    outputs are checked (shapes, finiteness, its own ``bounds()``) at every reset and step,
    before the state changes, and a violation raises ``ValueError`` naming the class.
    """

    def __init__(self, config: TransportConfig, batch_size: int = 1, backend: str | None = None):
        if not isinstance(config, TransportConfig):
            raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer):
            raise TypeError(f"batch_size must be an int, got {type(batch_size).__name__}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.config = cfg = config
        self.batch_size = b = int(batch_size)
        # The config's task, read by this sim for its whole life (task.TaskSpec).
        self.declaration = decl = task.of(cfg)
        self._reason_names = np.array(["", *decl.reasons], dtype=object)
        # The fields this config observes (task.active_fields: the observation options'
        # fields where the config turns them on).
        self._observed = decl.observed(cfg)
        self.layout = ObsLayout(cfg.n_robots, cfg.dim, self._observed)
        self.directions = cfg.direction_matrix
        self.command = cfg.command
        n, d = cfg.n_robots, cfg.dim
        self.robot_pos = np.zeros((b, n, d))
        self.object_pos = np.zeros((b, d))
        self.object_vel = np.zeros((b, d))
        self.time = np.zeros(b)
        self.steps = np.zeros(b, dtype=np.int64)
        self.lost_steps = np.zeros(b, dtype=np.int64)
        # A subclass of a built-in family is user code too.
        self._check_command = type(self.command) not in _BUILTIN_COMMANDS
        if self._check_command:
            self._check_sizes(d)
        self.command_params = np.zeros((b, self.command.param_size(d)))
        self.command_vel = np.zeros((b, d))
        self.command_acc = np.zeros((b, d))
        if not np.all(np.isfinite(self.observation_bounds())):
            raise ValueError(
                "the observation bounds implied by max_object_speed, max_separation, "
                "max_robot_speed and the command are not finite; use smaller values"
            )
        self._tolerance = cfg.tracking_tolerance
        # The scenario (task.SCENARIOS): hidden per-episode parameters, action stages, noise.
        # Each drawn parameter is the array sim.episode_<name> (EpisodeParameter.array), named
        # apart from the config field it is drawn around (config.contact_gain, ...).
        for p in decl.episode_parameters:
            value = np.full((b, *p.shape(cfg)), p.neutral(cfg), dtype=p.dtype)
            setattr(self, p.array, value)
        self._episode_params = tuple(p for p in decl.episode_parameters if p.active(cfg))
        self._param_uniforms = tuple(p.n_uniforms(cfg) for p in self._episode_params)
        self._stages = tuple(st for st in decl.action_stages if st.active(cfg))
        self._sensors = tuple(
            (k, sensor) for k, sensor in enumerate(decl.sensors) if sensor.observed(cfg)
        )
        self.action_history = np.zeros((b, cfg.action_delay[1], n, d))
        # What the observation options read (task.OBSERVATION), kept only where observed:
        # the last actions as commanded (clipped), newest first, and the velocities the
        # robots held in the last step (zeros at a reset).
        self.last_actions = np.zeros((b, cfg.observe_last_actions, n, d))
        self.robot_vel = np.zeros((b, n, d))
        self._keep_robot_vel = cfg.observe_robot_velocity
        self._gain_varies = any(p.name == "contact_gain" for p in self._episode_params)
        self._force = cfg.disturbance_force > 0.0
        self._no_codes = np.zeros(b, dtype=np.int8)
        self._no_codes.flags.writeable = False
        # The reasons of a step where nothing ended (almost every step): built once, shared
        # read-only like the zero reward terms, instead of an object array per info.
        self._no_reasons = np.full(b, "", dtype=object)
        self._no_reasons.flags.writeable = False
        self._kernel = None
        self._reset_kernel = None
        self._scenario = None  # compiled.scenario_spec for the scenario kernel, else None
        self.backend = self._choose_backend(backend)
        self._bounds = cfg.command_bounds  # checked by the config (checked_bounds)
        self._radius2 = cfg.contact_radius**2
        self._zeros = np.zeros(b)
        self._zeros.flags.writeable = False
        self._robot_shape = (b, n, d)
        # Indices, not the fields: a sim must pickle, and the fields hold lambdas.
        self._obs_slices = tuple(
            (k, getattr(self.layout, f.name)) for k, f in enumerate(self._observed)
        )

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict:
        # The compiled dispatchers and the declaration (which holds lambdas) are not data: a
        # sim pickles with a marker and gets both back from the process that loads it.
        state = self.__dict__.copy()
        if not self.declaration.is_builtin():
            raise TypeError(
                "a TransportSim built with a changed task declaration cannot be pickled (its "
                "fields are code); only the built-in declaration is restored on loading"
            )
        state["declaration"] = state["_observed"] = None
        state["_kernel"] = state["_reset_kernel"] = None
        # The scenario's active entries of the declaration (code too), by their positions.
        decl = self.declaration
        state["_episode_params"] = tuple(
            decl.episode_parameters.index(p) for p in self._episode_params
        )
        state["_stages"] = tuple(decl.action_stages.index(st) for st in self._stages)
        state["_sensors"] = tuple(k for k, _ in self._sensors)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.declaration = decl = task.builtin()
        self._observed = decl.observed(self.config)
        self._episode_params = tuple(decl.episode_parameters[k] for k in self._episode_params)
        self._stages = tuple(decl.action_stages[k] for k in self._stages)
        self._sensors = tuple((k, decl.sensors[k]) for k in self._sensors)
        if self.backend == "numba":
            kernels = compiled.load_kernels()  # ImportError if numba is missing here
            nominal = getattr(self, "_scenario", None) is None
            self._kernel = kernels.control_step if nominal else kernels.scenario_step
            if hasattr(self, "_reset_consts"):
                self._reset_kernel = kernels.reset_rows

    # ------------------------------------------------------------------ bounds
    def observation_bounds(self) -> np.ndarray:
        """Per-component bound ``B`` with every observation inside ``[-B, B]``: each field's
        entry of :func:`~cotransport_env.task.observation_limits` (see there why the state
        returned at termination is still inside)."""
        limits = task.observation_limits(self.config, self.declaration)
        bound = np.empty(self.layout.size)
        for f in self._observed:
            bound[getattr(self.layout, f.name)] = limits[f.bound]
        # Round up, with a margin against floating-point round-off at the boundary.
        return np.ceil(bound * 1.01 + 1e-6)

    # ------------------------------------------------------------------ reset
    def reset(self, index: int, rng: np.random.Generator) -> WorldRows:
        """Sample a fresh start and command for copy ``index`` from ``rng``."""
        return self.reset_many([index], [rng])

    def reset_many(self, indices, rngs) -> WorldRows:
        """Reset copies ``indices``, copy ``indices[j]`` drawing from ``rngs[j]``; returns the
        reset copies' new world (:meth:`rows`), whose ``observation()`` and ``info()`` are
        what a reset reports.

        Only the random draws loop over the copies (each copy owns its generator, so that a
        copy of the vector env replays a single env seeded the same way); everything else is
        vectorised over the reset copies, or one compiled call. Draw order per copy: start,
        command, then the scenario's hidden parameters (in
        :data:`~cotransport_env.task.EPISODE_PARAMETERS` order), all from one
        ``rng.random`` call; the delay line of a reset copy is emptied. Both backends draw the
        hidden parameters with the same ``EpisodeParameter.draw`` (:meth:`_draw_parameters`).
        """
        cfg = self.config
        idx = np.asarray(indices, dtype=np.intp)
        m, d = idx.size, cfg.dim
        rngs = list(rngs)
        if len(rngs) != m:
            raise ValueError(
                f"reset_many needs one generator per index: {m} indices, {len(rngs)} generators"
            )
        # The observation options' memory (both backends; the reset kernel reads it), where
        # kept: a reset of a config without the options writes nothing more.
        if self.last_actions.shape[1]:
            self.last_actions[idx] = 0.0
        if self._keep_robot_vel:
            self.robot_vel[idx] = 0.0
        if self._reset_kernel is not None:
            return self._reset_compiled(idx, rngs)
        if m == 0:
            return self.rows(idx)
        command = self.command
        k_cmd = command.n_uniforms(d)
        # Each copy makes one draw from its own generator: the start's uniforms, the
        # command's, then the scenario's hidden parameters'; everything is mapped to states
        # and parameters vectorised afterwards.
        start = dict(self.declaration.starts)[cfg.start]
        k_start = start.n_uniforms(cfg)
        k_world = k_start + (k_cmd or 0)
        k_all = k_world + sum(self._param_uniforms)
        u = np.empty((m, k_all))
        p_size = self.command_params.shape[1]
        params = None if k_cmd is not None else np.empty((m, p_size))
        for j, rng in enumerate(rngs):
            u[j] = rng.random(k_all)
            if params is not None:  # a user family without from_uniforms
                params[j] = self._checked_sample(command.sample(rng, d), p_size)
        if params is None:
            params = command.from_uniforms(u[:, k_start:k_world], d)
            if self._check_command:
                params = self._checked_params(params, m, p_size)
        # Before anything is written: a bad user command changes nothing.
        v, dv = self._evaluate(np.zeros(m), params)
        start.apply(self, idx, u[:, :k_start])
        self.command_params[idx] = params
        self.time[idx] = 0.0
        self.steps[idx] = 0
        self.lost_steps[idx] = 0
        self.command_vel[idx] = v
        self.command_acc[idx] = dv
        self._draw_parameters(idx, u, k_world)
        return self.rows(idx)

    def _draw_parameters(self, idx: np.ndarray, u: np.ndarray, offset: int) -> None:
        """The scenario's hidden parameters of copies ``idx`` from their uniforms, the
        columns of ``u`` from ``offset`` on (each :class:`~cotransport_env.task.
        EpisodeParameter`'s ``draw``, vectorised), and an empty delay line; both backends."""
        cfg = self.config
        for p, k in zip(self._episode_params, self._param_uniforms, strict=True):
            getattr(self, p.array)[idx] = p.draw(cfg, u[:, offset : offset + k])
            offset += k
        self.action_history[idx] = 0.0

    def _reset_compiled(self, idx: np.ndarray, rngs) -> WorldRows:
        m, n = idx.size, self.config.n_robots
        start_kind, k_start, start_consts, k_world, k_all = self._reset_consts
        u = np.empty((m, k_all))
        for j, rng in enumerate(rngs):
            u[j] = rng.random(k_all)
        # The hidden parameters first: the kernel's observation reads the noise keys.
        if self._scenario is not None:
            self._draw_parameters(idx, u, k_world)
        obs, err, pen = np.empty((m, self._obs_size)), np.empty(m), np.empty((m, n))
        _, kind, consts = self._kernel_consts
        self._reset_kernel(
            u, idx.astype(np.int64), start_kind, k_start, self.directions, start_consts,
            kind, consts, *_STATE(self), obs, err, pen, self.episode_noise_key, self.last_actions,
            self.robot_vel, self._reset_scenario,
        )  # fmt: skip
        return ResetRows(self, idx, obs, err, pen)

    # ------------------------------------------------------------------ user commands
    def _fail(self, what: str) -> NoReturn:
        raise ValueError(f"{type(self.command).__name__} (the env's VelocityCommand) {what}")

    def _evaluate(self, t: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``v_c, dv_c`` at ``t``; for a user command checked (see :meth:`_checked_output`)."""
        out = self.command.evaluate(t, params, self.config.dim)
        if not self._check_command:
            return out[0], out[1]
        if not isinstance(out, tuple | list) or len(out) != 3:
            self._fail(f"evaluate() must return (v_c, dv_c, ddv_c), got {type(out).__name__}")
        return self._checked_output(*out, t)

    def _check_sizes(self, dim: int) -> None:
        for name, value, optional in (
            ("param_size", self.command.param_size(dim), False),
            ("n_uniforms", self.command.n_uniforms(dim), True),
        ):
            if optional and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
                self._fail(f"{name}({dim}) must be an int >= 0, got {value!r}")

    def _checked_sample(self, p, size: int) -> np.ndarray:
        try:
            p = np.asarray(p, dtype=float)
        except (TypeError, ValueError):
            self._fail(f"sample() returned non-numeric parameters {p!r}")
        if p.shape != (size,):
            self._fail(f"sample() returned parameters of shape {p.shape}, expected ({size},)")
        if not np.isfinite(p).all():
            self._fail(f"sample() returned non-finite parameters {p}")
        return p

    def _checked_params(self, params, m: int, size: int) -> np.ndarray:
        params = np.asarray(params, dtype=float)
        if params.shape != (m, size):
            self._fail(f"from_uniforms() returned shape {params.shape}, expected ({m}, {size})")
        if not np.isfinite(params).all():
            self._fail("from_uniforms() returned non-finite parameters")
        return params

    def _checked_output(self, v, dv, ddv, t) -> tuple[np.ndarray, np.ndarray]:
        """``v_c, dv_c`` as float arrays after checking shapes, finiteness and ``bounds()``."""
        shape = (t.shape[0], self.config.dim)
        out = []
        for name, x in (("v_c", v), ("dv_c", dv), ("ddv_c", ddv)):
            try:
                x = np.asarray(x, dtype=float)
            except (TypeError, ValueError):
                self._fail(f"evaluate() returned a non-numeric {name}")
            if x.shape != shape:
                self._fail(f"evaluate() returned {name} of shape {x.shape}, expected {shape}")
            bad = ~np.isfinite(x).all(axis=1)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                self._fail(f"evaluate() returned a non-finite {name} {x[k]} at t={t[k]:g}")
            out.append(x)
        b = self._bounds
        for name, x, bound, label in (
            ("|v_c|", out[0], b.speed, "speed"),
            ("|dv_c|", out[1], b.accel, "accel"),
            ("|ddv_c|", out[2], b.jerk, "jerk"),
        ):
            norm = np.sqrt(np.einsum("bd,bd->b", x, x))
            over = norm > bound * (1.0 + 1e-9) + 1e-12
            if over.any():
                k = int(np.flatnonzero(over)[0])
                self._fail(
                    f"evaluate() returned {name} = {norm[k]:.6g} at t={t[k]:g}, above its own "
                    f"bounds().{label} = {bound:g}"
                )
        return out[0], out[1]

    # ------------------------------------------------------------------ step
    def _choose_backend(self, backend: str | None) -> str:
        if backend not in (None, "numba", "numpy"):
            raise ValueError(f"backend must be 'numba', 'numpy' or None, got {backend!r}")
        if backend is None:
            backend = compiled.default_backend()
        if backend == "numpy":
            return "numpy"
        spec = compiled.command_spec(self.command, self.config.dim)
        why = None
        if spec is None:  # checked first: no numba import for a config numpy runs anyway
            why = f"the command {type(self.command).__name__} is not a built-in family"
        elif not self.declaration.is_builtin():
            why = "the task declaration (cotransport_env.task) is not the built-in one"
        elif os.environ.get(compiled.DISABLE_ENV_VAR, "").strip() == "1":
            if backend == "numba":
                raise ValueError(
                    f"backend='numba' cannot run this config: the compiled kernels are "
                    f"disabled ({compiled.DISABLE_ENV_VAR}=1)"
                )
            return "numpy"  # asked for: no warning
        elif not compiled.AVAILABLE:
            why = "numba is not installed (or cannot be imported)"
        else:
            why = compiled.kernel_mismatch()
        if why is not None:
            if backend == "numba":
                raise ValueError(f"backend='numba' cannot run this config: {why}")
            compiled.fallback_warning(why)
            return "numpy"
        kernels = compiled.load_kernels()
        cfg = self.config
        # The nominal task has a kernel of its own (fewer arguments, a cheaper call); a
        # scenario's (the built-in declaration's stages, parameters and sensors) passes the
        # sim's hidden parameters and delay line too.
        self._reset_scenario = compiled.scenario_spec(cfg)
        # The observation options run the scenario kernel (the nominal one observes none).
        nominal = cfg.is_nominal and not any(
            f.count(cfg) for f in self.declaration.observation if f.option is not None
        )
        self._scenario = None if nominal else self._reset_scenario
        self._kernel = kernels.control_step if nominal else kernels.scenario_step
        self._kernel_consts = (compiled.step_params(cfg), spec[0], spec[1])
        self._term_names = tuple(t.name for t in self.declaration.reward_terms)
        self._obs_size = self.layout.size
        start, counts = compiled.start_spec(cfg), compiled.reset_uniforms(cfg)
        # The kernel counts the uniforms by its own rules; use it only where they are the
        # numpy path's (tests/test_compiled.py holds them equal for every built-in case).
        k_params = sum(self._param_uniforms)
        numpy_counts = (
            dict(self.declaration.starts)[cfg.start].n_uniforms(cfg),
            self.command.n_uniforms(cfg.dim),
        )
        if (
            start is not None
            and counts == numpy_counts
            and self._reset_scenario[compiled.S_PARAMETER_UNIFORMS] == k_params
        ):
            self._reset_kernel = kernels.reset_rows
            self.directions = np.ascontiguousarray(self.directions, dtype=np.float64)
            k_world = sum(counts)
            self._reset_consts = (start[0], start[1], start[2], k_world, k_world + k_params)
        return "numba"

    def step_buffers(self) -> StepBuffers:
        """Output arrays for :meth:`act_into` (the compiled backend only), reused every step."""
        b, n = self.batch_size, self.config.n_robots
        return StepBuffers(
            obs=np.empty((b, self._obs_size)),
            reward=np.empty(b),
            terms=np.empty((b, len(self._term_names))),
            err=np.empty(b),
            pen=np.empty((b, n)),
            code=np.empty(b, dtype=np.int8),
            terminated=np.empty(b, dtype=bool),
            truncated=np.empty(b, dtype=bool),
        )

    #: :meth:`act` with the compiled kernel, writing into ``out`` (from :meth:`step_buffers`)
    #: instead of new arrays (the single env's step); the kernel's call is generated with
    #: the kernels from their argument tables (``cotransport_env/_kernels.py``).
    act_into = _kernels.act_into

    #: :meth:`info_row` after :meth:`act_into`, read from ``out`` (the same keys, in the same
    #: order, with the same values: ``tests/test_compiled_envs.py``); generated from the
    #: declaration's info fields with the kernels (``cotransport_env/_kernels.py``).
    info_row_from = _kernels.info_row_from

    def _act_compiled(self, actions: np.ndarray) -> StepResult:
        out = self.step_buffers()  # new arrays: the result is handed on as it is
        self.act_into(actions, out)
        t = out.terms
        return StepResult(
            reward=out.reward,
            terminated=out.terminated,
            truncated=out.truncated,
            terms={name: t[:, k] for k, name in enumerate(self._term_names)},
            tracking_error=out.err,
            penetration=out.pen,
            termination_code=out.code if out.terminated.any() else self._no_codes,
            observation=out.obs,
            reason_names=self._reason_names,
        )

    def act(self, actions: np.ndarray) -> StepResult:
        """One control step from normalised actions ``(B, N * dim)`` float64 (the caller
        checks the shape): clipped to ``[-1, 1]``, times ``max_robot_speed``, held for
        ``control_dt``. Returns the step with its observation. A NaN or inf entry raises
        :class:`NonFiniteActionError` before anything moves."""
        if self._kernel is not None:
            return self._act_compiled(actions)
        bad = ~np.isfinite(actions).all(axis=1)
        if bad.any():
            raise NonFiniteActionError(np.flatnonzero(bad))
        a = np.clip(actions, -1.0, 1.0)
        cfg = self.config
        sq = (a * a).mean(axis=1) if cfg.action_penalty else None
        if self.last_actions.shape[1]:  # observe_last_actions: newest first
            self.last_actions[:, 1:] = self.last_actions[:, :-1]
            self.last_actions[:, 0] = a.reshape(self._robot_shape)
        vel = a.reshape(self._robot_shape) * cfg.max_robot_speed
        for stage in self._stages:  # the scenario's speed limits, delay, failure
            vel = stage.apply(self, vel)
        res = self.step(vel, sq)
        res.observation = self.observation()
        return res

    def step(self, robot_vel: np.ndarray, action_sq: np.ndarray | None = None) -> StepResult:
        """Advance every copy by one control period with ``robot_vel`` ``(B, N, n)`` held
        (the numpy reference; :meth:`act` is the entry point of the envs).

        ``action_sq`` is the mean squared normalised action per copy, for the action
        penalty (``None`` when the penalty is off). The caller validates the input.
        """
        cfg = self.config
        steps = self.steps + 1
        time = steps * cfg.control_dt
        v, dv = self._evaluate(time, self.command_params)  # before the state moves
        self.robot_pos, self.object_pos, self.object_vel = step_zoh(
            self.robot_pos,
            self.object_pos,
            self.object_vel,
            robot_vel,
            cfg.control_dt,
            cfg.n_substeps,
            cfg.contact_radius,
            self.episode_contact_gain if self._gain_varies else cfg.contact_gain,
            cfg.object_drag,
            self._force_spec() if self._force else None,
        )
        self.steps, self.time = steps, time
        self.command_vel, self.command_acc = v, dv
        if self._keep_robot_vel:  # observe_robot_velocity: what the robots held
            self.robot_vel[...] = robot_vel

        rel = self.robot_pos - self.object_pos[:, None, :]
        # einsum: numpy's sum over a short last axis is several times slower at large batch.
        dist2 = np.einsum("bnd,bnd->bn", rel, rel)
        pen = np.maximum(cfg.contact_radius - np.sqrt(dist2), 0.0)
        err = self.object_vel - v
        err_norm = np.sqrt(np.einsum("bd,bd->b", err, err))
        # Lost contact: no robot in contact (every robot at or beyond the contact radius)
        # while the tracking error is at least tracking_tolerance. An object coasting at v_c
        # needs no contact, so a policy that tracks well is never "lost".
        self.lost_steps += 1
        self.lost_steps[(min_over_axis1(dist2) < self._radius2) | (err_norm < self._tolerance)] = 0
        ctx = StepContext(
            config=cfg,
            err_norm=err_norm,
            penetration=pen,
            dist2=dist2,
            team_dist2=self._team_dist2(dist2, steps),
            speed2=np.einsum("bd,bd->b", self.object_vel, self.object_vel),
            lost_steps=self.lost_steps,
            steps=steps,
            action_sq=action_sq,
        )
        decl = self.declaration
        fired = [rule.fires(ctx) for rule in decl.termination_rules]
        terminated = np.zeros(self.batch_size, dtype=bool)
        for f in fired:
            if f is not None:
                terminated |= f
        ctx.terminated = terminated
        code = self._no_codes
        if terminated.any():  # the first rule of the declaration that fired
            code = np.zeros(self.batch_size, dtype=np.int8)
            for k in range(len(fired) - 1, -1, -1):
                if fired[k] is not None:
                    code[fired[k]] = k + 1
        truncated = (steps >= cfg.episode_steps) & ~terminated

        terms = {}
        reward = None
        for term in decl.reward_terms:
            value = term.value(ctx)
            if value is None:
                value = self._zeros
            terms[term.name] = value
            reward = value if reward is None else reward + value
        return StepResult(
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            terms=terms,
            tracking_error=err_norm,
            penetration=pen,
            termination_code=code,
            reason_names=self._reason_names,
        )

    def _team_dist2(self, dist2: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """``dist2`` with 0 for the robot that failed before this step (the failure stage
        held it still from ``steps - 1 >= failure step`` on)."""
        if not self.config.robot_failure:
            return dist2
        rows, robots = task.failed_rows(self.episode_failure, steps - 1)
        if rows.size == 0:
            return dist2
        out = dist2.copy()
        out[rows, robots] = 0.0
        return out

    def _force_spec(self) -> tuple:
        cfg = self.config
        omega = 2.0 * np.pi / cfg.disturbance_period
        return (self.episode_force_amplitude, self.episode_force_phase, omega, self.time)

    # ------------------------------------------------------------------ observation
    def observation(self) -> np.ndarray:
        """The flat observations ``(B, layout.size)``, the fields of
        :data:`~cotransport_env.task.OBSERVATION` in :class:`ObsLayout` order. With a
        scenario's sensor noise (:data:`~cotransport_env.task.SENSORS`) the fields read the
        world as sensed: a pure function of the state (the same however often it is read)."""
        b = self.batch_size
        world = _Sensed(self) if self._sensors else self
        out = np.empty((b, self.layout.size))
        for k, sl in self._obs_slices:
            f = self._observed[k]
            out[:, sl] = f.value(world).reshape(b, -1) if f.per_robot else f.value(world)
        return out

    def penetration(self) -> np.ndarray:
        """Per-robot overlap depths ``max(D + D_o - |p_i - p_o|, 0)`` now, ``(B, N)``."""
        return penetrations(
            self.robot_pos - self.object_pos[:, None, :], self.config.contact_radius
        )

    def tracking_error(self) -> np.ndarray:
        """``|v_o - v_c|`` now, ``(B,)``."""
        err = self.object_vel - self.command_vel
        return np.sqrt(np.einsum("bd,bd->b", err, err))

    def termination_reasons(self, res: StepResult | None) -> np.ndarray:
        """``(B,)`` str (object) array: the rule that ended each copy in ``res``, ``""`` for
        none (and at reset)."""
        if res is None or res.termination_code is self._no_codes:
            return self._no_reasons
        return res.termination_reason

    def termination_codes(self, res: StepResult | None) -> np.ndarray:
        """``(B,)`` int64: 0 for none (and at reset), ``k`` for the ``k``-th termination rule
        of the declaration (``TERMINATION_REASONS[k - 1]`` for the built-in task)."""
        if res is None or res.termination_code is self._no_codes:
            return np.zeros(self.batch_size, dtype=np.int64)
        return res.termination_code.astype(np.int64)

    def info(self, res: StepResult | None = None, numeric: bool = False) -> dict[str, np.ndarray]:
        """The batched info arrays every env reports (one builder for all of them): the
        :data:`~cotransport_env.task.INFO_FIELDS`, and after a step the reward terms.

        Without ``res`` (at reset) the reward terms are absent and ``tracking_error`` and
        ``penetration`` are computed from the state; with it they come from the step.
        ``numeric=True`` gives the batched envs' keys
        (:func:`~cotransport_env.task.numeric_info_keys`): no string field, and the reward
        terms at reset too, as zeros.
        """
        fields = self.declaration.info_fields
        if numeric:
            fields = [f for f in fields if f.kind != "str"]
        info = {f.name: f.value(self, res) for f in fields}
        if res is not None:
            info.update(res.terms)
        elif numeric:
            for term in self.declaration.reward_terms:
                info[term.name] = np.zeros(self.batch_size)
        return info

    def info_row(self, index: int, res: StepResult | None = None) -> dict[str, Any]:
        """Copy ``index``'s entry of :meth:`info`, as the single env reports it: scalars as
        Python floats, the termination reason as ``str``, arrays of its own."""
        out = {}
        for f in self.declaration.info_fields:
            value = f.value(self, res)[index]
            if f.kind == "scalar":
                value = float(value)
            elif f.kind == "code":
                value = int(value)
            elif f.kind == "str":
                value = str(value)
            out[f.name] = value
        if res is not None:
            for name, value in res.terms.items():
                out[name] = float(value[index])
        return out

    def rows(self, indices) -> WorldRows:
        """A copy of the world of copies ``indices``, which :meth:`observation`, :meth:`info`
        and :meth:`penetration` read like the whole batch (what an autoreset needs for the
        copies it reset, without recomputing the others)."""
        return WorldRows(self, np.asarray(indices, dtype=np.intp))

    # ------------------------------------------------------------------ world state
    def world_state(self, index: int) -> dict[str, np.ndarray]:
        """A copy of copy ``index``'s world: absolute ``robot_pos``, ``object_pos``,
        ``object_vel``, ``time``, ``steps``, ``command_params`` (for tests, plots and
        rendering; an observation is what a policy sees, this is what the world is)."""
        if not is_int(index) or not 0 <= index < self.batch_size:
            raise ValueError(
                f"index must be an int in [0, {self.batch_size}) (the copies), got {index!r}"
            )
        state = {
            "robot_pos": self.robot_pos[index].copy(),
            "object_pos": self.object_pos[index].copy(),
            "object_vel": self.object_vel[index].copy(),
            "time": float(self.time[index]),
            "steps": int(self.steps[index]),
            "command_params": self.command_params[index].copy(),
        }
        # The scenario's hidden parameters of this episode (none in the nominal task).
        for p in self._episode_params:
            state[p.array] = getattr(self, p.array)[index].copy()
        return state


class _Sensed:
    """A world as its sensors read it: the sim's arrays, with each active sensor's array
    (``robot_pos``, ``object_vel``) plus its noise; what the observation fields read."""

    def __init__(self, world):
        self.__dict__.update(world.__dict__)
        cfg = world.config
        for stream, sensor in world._sensors:
            true = getattr(world, sensor.state)
            z = task.sensor_normals(world.episode_noise_key, world.steps, stream, true[0].size)
            setattr(self, sensor.state, true + getattr(cfg, sensor.knob) * z.reshape(true.shape))


#: The arrays of a sim's world (batch first), all copied by :class:`WorldRows`; in the order
#: the compiled kernels take them (``compiled.STATE_ARRAYS``).
STATE_ARRAYS = compiled.STATE_ARRAYS

#: The scenario's arrays (:data:`~cotransport_env.task.EPISODE_PARAMETERS`, with the delay
#: line ``action_history``), in the order the compiled ``scenario_step`` takes them after
#: the state, the step's inputs and its outputs (``compiled.SCENARIO_ARRAYS``).
SCENARIO_ARRAYS = compiled.SCENARIO_ARRAYS

# The state arrays in the kernels' order, read in one go (the reset kernel's call).
_STATE = operator.attrgetter(*STATE_ARRAYS)


class WorldRows:
    """Some copies of a :class:`TransportSim`'s world (copied), with the sim's readers of it:
    ``observation()``, ``info(None)``, ``penetration()``."""

    def __init__(self, sim: TransportSim, idx: np.ndarray):
        self.config, self.directions, self.layout = sim.config, sim.directions, sim.layout
        self.declaration, self.command = sim.declaration, sim.command
        self._obs_slices, self._observed = sim._obs_slices, sim._observed
        self._sensors, self._episode_params = sim._sensors, sim._episode_params
        self.batch_size = idx.size
        for name in (*STATE_ARRAYS, "last_actions", "robot_vel"):
            setattr(self, name, getattr(sim, name)[idx])
        for p in sim._episode_params:
            setattr(self, p.array, getattr(sim, p.array)[idx])
        self._no_reasons = np.full(idx.size, "", dtype=object)

    observation = TransportSim.observation
    penetration = TransportSim.penetration
    info = TransportSim.info
    info_row = TransportSim.info_row
    tracking_error = TransportSim.tracking_error

    def termination_reasons(self, res) -> np.ndarray:
        return self._no_reasons

    def termination_codes(self, res) -> np.ndarray:
        return np.zeros(self.batch_size, dtype=np.int64)


class ResetRows(WorldRows):
    """The rows the compiled reset wrote, with the observation, tracking error and
    penetration it computed for them."""

    def __init__(self, sim, idx, obs, err, pen):
        super().__init__(sim, idx)
        self._obs, self._err, self._pen = obs, err, pen

    def observation(self) -> np.ndarray:
        return self._obs

    def penetration(self) -> np.ndarray:
        return self._pen

    def tracking_error(self) -> np.ndarray:
        return self._err
