"""TransportSim: the one batched simulation core behind every environment.

It owns the state of ``B`` independent copies of the task, samples their starts and commands
from one ``numpy.random.Generator`` per copy, steps them with :func:`dynamics.step_zoh`, and
builds observations, reward terms and end-of-episode flags. The Gymnasium env is this with
``B = 1``, the vector env with ``B = K``; the PettingZoo env slices the same observation per
agent. Nothing here knows about an API.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NoReturn

import numpy as np

from cotransport_env.commands import COMMANDS, normals_from_uniforms
from cotransport_env.config import PAPER_OBJECT_START, PAPER_ROBOT_START, TransportConfig
from cotransport_env.dynamics import (
    min_over_axis1,
    penetrations,
    step_zoh,
)

__all__ = ["TERMINATION_REASONS", "ObsLayout", "StepResult", "TransportSim"]

#: The termination rules, in the order ``info["termination_reason"]`` reports them when
#: several fire on the same step (see ``CoTransportEnv``'s "Episode End").
TERMINATION_REASONS = ("separation", "object_speed", "lost_contact")
_REASON_NAMES = np.array(["", *TERMINATION_REASONS], dtype=object)
_BUILTIN_COMMANDS = tuple(COMMANDS.values())


@dataclass(frozen=True)
class ObsLayout:
    """Named slices of the flat observation vector (all in the world frame, SI units).

    ============== ============ ==========================================
    name           size         content
    ============== ============ ==========================================
    robot_rel_pos  N * n        ``p_i - p_o`` for i = 0..N-1, row-major (m)
    object_vel     n            ``v_o`` (m/s)
    command_vel    n            ``v_c(t)`` (m/s)
    command_acc    n            ``dv_c/dt(t)`` (m/s^2)
    tracking_error n            ``v_o - v_c`` (m/s)
    ============== ============ ==========================================
    """

    n_robots: int
    dim: int

    @property
    def robot_rel_pos(self) -> slice:
        return slice(0, self.n_robots * self.dim)

    def _after(self, k: int) -> slice:
        start = self.n_robots * self.dim + k * self.dim
        return slice(start, start + self.dim)

    @property
    def object_vel(self) -> slice:
        return self._after(0)

    @property
    def command_vel(self) -> slice:
        return self._after(1)

    @property
    def command_acc(self) -> slice:
        return self._after(2)

    @property
    def tracking_error(self) -> slice:
        return self._after(3)

    @property
    def size(self) -> int:
        return self.n_robots * self.dim + 4 * self.dim

    names = ("robot_rel_pos", "object_vel", "command_vel", "command_acc", "tracking_error")

    def unpack(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Split observations of shape ``(..., size)`` into named views.

        ``robot_rel_pos`` comes back as ``(..., N, n)``, the others as ``(..., n)``.
        Raises ``ValueError`` if the last axis is not ``size``.
        """
        obs = np.asarray(obs)
        if obs.ndim == 0 or obs.shape[-1] != self.size:
            raise ValueError(
                f"observation must have last axis of length {self.size} "
                f"(n_robots={self.n_robots}, dim={self.dim}), got shape {obs.shape}"
            )
        lead = obs.shape[:-1]
        out = {name: obs[..., getattr(self, name)] for name in self.names}
        out["robot_rel_pos"] = out["robot_rel_pos"].reshape(*lead, self.n_robots, self.dim)
        return out


@dataclass
class StepResult:
    """What one control step produced, batched (``B`` leading)."""

    reward: np.ndarray  # (B,)
    terminated: np.ndarray  # (B,) bool
    truncated: np.ndarray  # (B,) bool
    reward_tracking: np.ndarray
    reward_action: np.ndarray
    reward_penetration: np.ndarray
    reward_termination: np.ndarray
    tracking_error: np.ndarray  # (B,) |v_o - v_c|
    penetration: np.ndarray  # (B, N)
    termination_code: np.ndarray  # (B,) int: 0 none, k: TERMINATION_REASONS[k - 1]

    @property
    def termination_reason(self) -> np.ndarray:
        """``(B,)`` object array of str: the rule that ended each copy, ``""`` for none."""
        return _REASON_NAMES[self.termination_code]


class TransportSim:
    """``batch_size`` copies of the cooperative-transport task, stepped together.

    State (all numpy, batch first): ``robot_pos (B, N, n)``, ``object_pos (B, n)``,
    ``object_vel (B, n)``, ``time (B,)``, ``steps (B,)``, ``lost_steps (B,)`` (consecutive
    steps with no robot in contact and ``|v_o - v_c| >= tracking_tolerance``),
    ``command_params (B, P)``. Each copy draws its start and command from its own generator.

    A command family that is not one of the built-in ones is user code: its parameters and
    outputs are checked (shapes, finiteness, its own ``bounds()``) at every reset and step,
    before the state changes, and a violation raises ``ValueError`` naming the class.
    """

    def __init__(self, config: TransportConfig, batch_size: int = 1):
        if not isinstance(config, TransportConfig):
            raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer):
            raise TypeError(f"batch_size must be an int, got {type(batch_size).__name__}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.config = cfg = config
        self.batch_size = b = int(batch_size)
        self.layout = ObsLayout(cfg.n_robots, cfg.dim)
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
        self._lost_steps = cfg.lost_contact_steps
        self._tolerance = cfg.tracking_tolerance
        self._no_codes = np.zeros(b, dtype=np.int8)
        self._no_codes.flags.writeable = False
        # The reasons of a step where nothing ended (almost every step): built once, shared
        # read-only like the zero reward terms, instead of an object array per info.
        self._no_reasons = _REASON_NAMES[self._no_codes]
        self._no_reasons.flags.writeable = False
        self._bounds = cfg.command_bounds  # checked by the config (checked_bounds)
        self._term_scale = -cfg.termination_penalty * cfg.command_bounds.speed
        self._radius2 = cfg.contact_radius**2
        self._sep2 = cfg.max_separation**2
        self._speed2 = cfg.max_object_speed**2
        self._zeros = np.zeros(b)
        self._zeros.flags.writeable = False

    # ------------------------------------------------------------------ bounds
    def observation_bounds(self) -> np.ndarray:
        """Per-component bound ``B`` with every observation inside ``[-B, B]``.

        Non-terminal states have ``|p_i - p_o| <= max_separation`` and
        ``|v_o| <= max_object_speed``; one control step changes ``|v_o|`` by at most
        ``k_f N (D + D_o) dt`` and the separation by at most ``(max_robot_speed + |v_o|) dt``,
        so the state returned at termination is still inside these bounds.
        """
        cfg = self.config
        accel_max = cfg.contact_gain * cfg.n_robots * cfg.contact_radius
        vel = cfg.max_object_speed + accel_max * cfg.control_dt
        sep = cfg.max_separation + (cfg.max_robot_speed + vel) * cfg.control_dt
        cb = cfg.command_bounds
        bound = np.empty(self.layout.size)
        lay = self.layout
        bound[lay.robot_rel_pos] = sep
        bound[lay.object_vel] = vel
        bound[lay.command_vel] = cb.speed
        bound[lay.command_acc] = cb.accel
        bound[lay.tracking_error] = vel + cb.speed
        # Round up, with a margin against floating-point round-off at the boundary.
        return np.ceil(bound * 1.01 + 1e-6)

    # ------------------------------------------------------------------ reset
    def reset(self, index: int, rng: np.random.Generator) -> None:
        """Sample a fresh start and command for copy ``index`` from ``rng``."""
        self.reset_many([index], [rng])

    def reset_many(self, indices, rngs) -> None:
        """Reset copies ``indices``, copy ``indices[j]`` drawing from ``rngs[j]``.

        Only the random draws loop over the copies (each copy owns its generator, so that a
        copy of the vector env replays a single env seeded the same way); everything else is
        vectorised over the reset copies. Draw order per copy: start, then command.
        """
        cfg = self.config
        idx = np.asarray(indices, dtype=np.intp)
        m, n, d = idx.size, cfg.n_robots, cfg.dim
        if m == 0:
            return
        command = self.command
        k_cmd = command.n_uniforms(d)
        # Each copy makes one draw from its own generator: the start's uniforms, then the
        # command's; everything is mapped to states and parameters vectorised afterwards.
        k_start = 0 if cfg.start == "paper" else _even((n + 1) * d) + n + 1
        k_all = k_start + (k_cmd or 0)
        u = np.empty((m, k_all))
        p_size = self.command_params.shape[1]
        params = None if k_cmd is not None else np.empty((m, p_size))
        for j, rng in enumerate(rngs):
            u[j] = rng.random(k_all)
            if params is not None:  # a user family without from_uniforms
                params[j] = self._checked_sample(command.sample(rng, d), p_size)
        if params is None:
            params = command.from_uniforms(u[:, k_start:], d)
            if self._check_command:
                params = self._checked_params(params, m, p_size)
        # Before anything is written: a bad user command changes nothing.
        v, dv = self._evaluate(np.zeros(m), params)
        if cfg.start == "paper":
            self.robot_pos[idx] = PAPER_ROBOT_START
            self.object_pos[idx] = PAPER_OBJECT_START
            self.object_vel[idx] = 0.0
        else:
            # Uniform points in balls: a Gaussian direction and a radius u^(1/dim); rows 0..N-1
            # are the robots' offsets from the formation, row N the object velocity.
            k_dir = _even((n + 1) * d)
            normal = normals_from_uniforms(u[:, :k_dir])[:, : (n + 1) * d].reshape(m, n + 1, d)
            radius = u[:, k_dir:k_start] ** (1.0 / d)
            norm = np.sqrt(np.einsum("mkd,mkd->mk", normal, normal))[..., None]
            ball = normal / np.where(norm > 0.0, norm, 1.0) * radius[..., None]
            self.object_pos[idx] = 0.0
            self.robot_pos[idx] = (
                self.directions * cfg.contact_radius + cfg.start_position_noise * ball[:, :n]
            )
            self.object_vel[idx] = cfg.start_velocity_noise * ball[:, n]
        self.command_params[idx] = params
        self.time[idx] = 0.0
        self.steps[idx] = 0
        self.lost_steps[idx] = 0
        self.command_vel[idx] = v
        self.command_acc[idx] = dv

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
    def step(self, robot_vel: np.ndarray, action_sq: np.ndarray | None = None) -> StepResult:
        """Advance every copy by one control period with ``robot_vel`` ``(B, N, n)`` held.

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
            cfg.contact_gain,
        )
        self.steps, self.time = steps, time
        self.command_vel, self.command_acc = v, dv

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

        speed2 = np.einsum("bd,bd->b", self.object_vel, self.object_vel)
        # `not (x <= bound)` is also true for NaN.
        separated = ~(min_over_axis1(dist2, maximum=True) <= self._sep2)
        too_fast = ~(speed2 <= self._speed2)
        terminated = separated | too_fast
        lost = None
        if self._lost_steps is not None:
            lost = self.lost_steps >= self._lost_steps
            terminated |= lost
        truncated = (self.steps >= cfg.episode_steps) & ~terminated
        code = self._no_codes
        if terminated.any():  # the first rule of TERMINATION_REASONS that fired
            code = np.zeros(self.batch_size, dtype=np.int8)
            if lost is not None:
                code[lost] = 3
            code[too_fast] = 2
            code[separated] = 1

        r_track = -err_norm
        zeros = self._zeros
        r_action = zeros if action_sq is None else -cfg.action_penalty * action_sq
        r_pen = -cfg.penetration_penalty * pen.sum(axis=1) if cfg.penetration_penalty else zeros
        if terminated.any():
            remaining = cfg.episode_steps - self.steps
            r_term = np.where(terminated, self._term_scale * remaining, 0.0)
        else:
            r_term = zeros
        reward = r_track + r_action + r_pen + r_term
        return StepResult(
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            reward_tracking=r_track,
            reward_action=r_action,
            reward_penetration=r_pen,
            reward_termination=r_term,
            tracking_error=err_norm,
            penetration=pen,
            termination_code=code,
        )

    # ------------------------------------------------------------------ observation
    def observation(self) -> np.ndarray:
        """The flat observations ``(B, layout.size)`` (see :class:`ObsLayout`)."""
        lay = self.layout
        out = np.empty((self.batch_size, lay.size))
        out[:, lay.robot_rel_pos] = (self.robot_pos - self.object_pos[:, None, :]).reshape(
            self.batch_size, -1
        )
        out[:, lay.object_vel] = self.object_vel
        out[:, lay.command_vel] = self.command_vel
        out[:, lay.command_acc] = self.command_acc
        out[:, lay.tracking_error] = self.object_vel - self.command_vel
        return out

    def penetration(self) -> np.ndarray:
        """Per-robot overlap depths ``max(D + D_o - |p_i - p_o|, 0)`` now, ``(B, N)``."""
        return penetrations(
            self.robot_pos - self.object_pos[:, None, :], self.config.contact_radius
        )

    def info(self, res: StepResult | None = None) -> dict[str, np.ndarray]:
        """The batched info arrays every env reports (one builder for all of them).

        Without ``res`` (at reset) the reward terms are absent and ``tracking_error`` and
        ``penetration`` are computed from the state; with it they come from the step.
        """
        err = self.object_vel - self.command_vel
        info = {
            "tracking_error": np.sqrt(np.einsum("bd,bd->b", err, err))
            if res is None
            else res.tracking_error,
            "object_position": self.object_pos.copy(),
            "object_velocity": self.object_vel.copy(),
            "command_velocity": self.command_vel.copy(),
            "command_acceleration": self.command_acc.copy(),
            "penetration": self.penetration() if res is None else res.penetration,
            "time": self.time.copy(),
            "termination_reason": self._no_reasons
            if res is None or res.termination_code is self._no_codes
            else res.termination_reason,
        }
        if res is not None:
            info["reward_tracking"] = res.reward_tracking
            info["reward_action"] = res.reward_action
            info["reward_penetration"] = res.reward_penetration
            info["reward_termination"] = res.reward_termination
        return info

    # ------------------------------------------------------------------ state copy
    def get_state(self, index: int) -> dict[str, np.ndarray]:
        """A copy of copy ``index``'s state (for tests, rendering and checkpoints)."""
        return {
            "robot_pos": self.robot_pos[index].copy(),
            "object_pos": self.object_pos[index].copy(),
            "object_vel": self.object_vel[index].copy(),
            "time": float(self.time[index]),
            "steps": int(self.steps[index]),
            "command_params": self.command_params[index].copy(),
        }


def _even(k: int) -> int:
    return k + (k % 2)
