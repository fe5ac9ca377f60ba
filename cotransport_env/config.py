"""TransportConfig: every physical and task parameter of the environments, validated."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from cotransport_env.commands import CommandBounds, VelocityCommand, make_command
from cotransport_env.geometry import check_contact_directions, default_contact_directions

__all__ = ["START_MODES", "TransportConfig", "check_positive"]

START_MODES = ("random", "paper")

# Section V of the paper: p_1(0), p_2(0), p_3(0) and p_o(0); v_o(0) = 0.
PAPER_ROBOT_START = ((-7.0, 1.0), (-9.0, 1.0), (-9.0, -1.0))
PAPER_OBJECT_START = (-8.0, 0.0)

# Default physics substep: the largest step h dividing control_dt with h * omega_max <= this,
# where omega_max = sqrt(k_f N) bounds the contact springs' natural frequency. At 0.3 the RK4
# step's relative error on a harmonic oscillator is about (0.3)^5 / 120 = 2e-5.
DEFAULT_STEP_PHASE = 0.3
MAX_ROBOTS = 64


def check_positive(name: str, value) -> float:
    """``value`` as a float if it is a finite real number > 0; else ``TypeError``/``ValueError``
    naming ``name`` (booleans and strings are not numbers here)."""
    return _positive(name, value)


def _positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def _non_negative(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return value


@dataclass(frozen=True)
class TransportConfig:
    """All parameters of the cooperative-transport task (paper symbols in brackets).

    Physics: ``n_robots`` (N), ``dim`` (n), ``robot_radius`` (D), ``object_radius`` (D_o),
    ``contact_gain`` (k_f), ``contact_directions`` (l_i, used by controllers and the random
    start). Timing: ``control_dt`` (the action is held over it), ``physics_dt`` (RK4 substep;
    ``None`` picks the largest step ``h`` dividing ``control_dt`` with
    ``h sqrt(k_f N) <= 0.3``; 0.025 s at the defaults), ``episode_seconds``.
    Task: ``command`` (a name in :data:`cotransport_env.commands.COMMANDS` or a
    :class:`~cotransport_env.commands.VelocityCommand`), ``start`` (``"random"`` or
    ``"paper"``). See :class:`cotransport_env.gym_env.CoTransportEnv` for the full table.
    """

    n_robots: int = 3
    dim: int = 2
    robot_radius: float = 0.2
    object_radius: float = 0.6
    contact_gain: float = 30.0
    contact_directions: tuple | None = None
    control_dt: float = 0.05
    physics_dt: float | None = None
    max_robot_speed: float = 3.0
    episode_seconds: float = 20.0
    command: str | VelocityCommand = "circle"
    start: str = "random"
    start_position_noise: float = 0.1
    start_velocity_noise: float = 0.1
    max_separation: float = 3.0
    max_object_speed: float = 10.0
    lost_contact_seconds: float | None = 5.0
    action_penalty: float = 0.0
    penetration_penalty: float = 0.0
    termination_penalty: float = 1.0
    # Derived (not init arguments): resolved in __post_init__.
    n_substeps: int = field(init=False, repr=False)
    episode_steps: int = field(init=False, repr=False)

    def __post_init__(self):
        set_ = object.__setattr__.__get__(self)  # frozen: normalise fields in place
        for name in ("n_robots", "dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise TypeError(f"{name} must be an int, got {type(value).__name__}")
            set_(name, int(value))
        if self.dim not in (1, 2, 3):
            raise ValueError(f"dim must be 1, 2 or 3, got {self.dim}")
        if self.n_robots > MAX_ROBOTS:
            raise ValueError(
                f"n_robots must be <= {MAX_ROBOTS} (Theorem 1's checks enumerate every set of "
                f"dim directions), got {self.n_robots}"
            )
        if self.n_robots < self.dim + 1:
            raise ValueError(
                f"n_robots must be >= dim + 1 = {self.dim + 1} (fewer robots cannot positively "
                f"span R^{self.dim} and push the object in every direction), got {self.n_robots}"
            )
        for name in (
            "robot_radius",
            "object_radius",
            "contact_gain",
            "control_dt",
            "max_robot_speed",
            "episode_seconds",
            "max_separation",
            "max_object_speed",
        ):
            set_(name, _positive(name, getattr(self, name)))
        for name in (
            "start_position_noise",
            "start_velocity_noise",
            "action_penalty",
            "penetration_penalty",
            "termination_penalty",
        ):
            set_(name, _non_negative(name, getattr(self, name)))
        if self.lost_contact_seconds is not None:
            set_(
                "lost_contact_seconds", _positive("lost_contact_seconds", self.lost_contact_seconds)
            )

        # Contact directions: default or user-given, checked against Theorem 1.
        if self.contact_directions is None:
            dirs = default_contact_directions(self.n_robots, self.dim)
        else:
            dirs = np.asarray(self.contact_directions, dtype=float)
            if dirs.shape != (self.n_robots, self.dim):
                raise ValueError(
                    f"contact_directions must have shape (n_robots, dim) = "
                    f"({self.n_robots}, {self.dim}), got {dirs.shape}"
                )
            check_contact_directions(dirs)
        set_("contact_directions", tuple(tuple(float(x) for x in row) for row in dirs))

        # Timing.
        if self.physics_dt is None:
            omega_max = math.sqrt(self.contact_gain * self.n_robots)
            n_sub = max(1, math.ceil(self.control_dt * omega_max / DEFAULT_STEP_PHASE - 1e-9))
        else:
            pdt = _positive("physics_dt", self.physics_dt)
            ratio = self.control_dt / pdt
            n_sub = round(ratio)
            if n_sub < 1 or abs(ratio - n_sub) > 1e-9 * max(1.0, ratio):
                raise ValueError(
                    f"physics_dt={pdt} must divide control_dt={self.control_dt} into a whole "
                    f"number of substeps (control_dt / physics_dt = {ratio:.6g})"
                )
        set_("n_substeps", int(n_sub))
        steps = round(self.episode_seconds / self.control_dt)
        if steps < 1:
            raise ValueError(
                f"episode_seconds={self.episode_seconds} is shorter than one control_dt="
                f"{self.control_dt}"
            )
        set_("episode_steps", int(steps))

        set_("command", make_command(self.command))
        self.command.validate(self.dim)
        if self.start not in START_MODES:
            raise ValueError(f"start must be one of {START_MODES}, got {self.start!r}")
        if self.start == "paper" and (self.dim, self.n_robots) != (2, 3):
            raise ValueError(
                "start='paper' is the paper's Section V initial state, defined only for dim=2 and "
                f"n_robots=3; got dim={self.dim}, n_robots={self.n_robots}"
            )

        # The start must lie inside the non-terminal range, or episodes would end at reset.
        contact = self.contact_radius
        if self.start == "paper":
            rel = np.asarray(PAPER_ROBOT_START) - np.asarray(PAPER_OBJECT_START)
            start_sep, start_speed = float(np.linalg.norm(rel, axis=1).max()), 0.0
        else:
            start_sep = contact + self.start_position_noise
            start_speed = self.start_velocity_noise
        if start_sep >= self.max_separation:
            raise ValueError(
                f"max_separation={self.max_separation} must exceed the largest start separation "
                f"{start_sep:.4g} (robot_radius + object_radius + start_position_noise)"
            )
        if start_speed >= self.max_object_speed:
            raise ValueError(
                f"max_object_speed={self.max_object_speed} must exceed start_velocity_noise="
                f"{start_speed}"
            )

    # ------------------------------------------------------------------ derived quantities
    @property
    def substep_dt(self) -> float:
        """The RK4 step actually used: ``control_dt / n_substeps``."""
        return self.control_dt / self.n_substeps

    @property
    def contact_radius(self) -> float:
        """``D + D_o``: a robot touches the object when its centre is closer than this."""
        return self.robot_radius + self.object_radius

    @property
    def direction_matrix(self) -> np.ndarray:
        """The contact directions as a fresh ``(n_robots, dim)`` array (rows are ``l_i``)."""
        return np.array(self.contact_directions, dtype=float)

    @property
    def command_bounds(self) -> CommandBounds:
        return self.command.bounds()

    @property
    def lost_contact_steps(self) -> int | None:
        if self.lost_contact_seconds is None:
            return None
        return max(1, round(self.lost_contact_seconds / self.control_dt))

    def replace(self, **changes) -> TransportConfig:
        """A copy with some fields changed (validated again)."""
        return type(self).from_kwargs(**{**self.to_kwargs(), **changes})

    def to_kwargs(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls) if f.init)

    @classmethod
    def resolve(cls, config: TransportConfig | None, kwargs: dict) -> TransportConfig:
        """What every env constructor accepts: ``config=TransportConfig(...)`` or keywords."""
        if config is not None and kwargs:
            raise TypeError("pass either config=TransportConfig(...) or keywords, not both")
        if config is None:
            return cls.from_kwargs(**kwargs)
        if not isinstance(config, TransportConfig):
            raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
        return config

    @classmethod
    def from_kwargs(cls, **kwargs) -> TransportConfig:
        """Build a config, raising ``TypeError`` that lists valid names on an unknown keyword."""
        unknown = sorted(set(kwargs) - set(cls.field_names()))
        if unknown:
            raise TypeError(
                f"unknown config keyword(s) {unknown}; valid keywords: {list(cls.field_names())}"
            )
        return cls(**kwargs)
