"""TransportConfig: every physical and task parameter of the environments, validated."""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import InitVar, dataclass, field
from typing import Any

import numpy as np

from cotransport_env.commands import CommandBounds, VelocityCommand, make_command
from cotransport_env.geometry import check_contact_directions, default_contact_directions

# The knobs carry their own validators; the config does not import the task (which imports
# the config): tests/test_config_geometry.py checks that it does not.
from cotransport_env.knobs import (
    KNOBS,
    MAX_ACTION_DELAY,
    MAX_MAGNITUDE,
    SCENARIOS,
    ScenarioKnobs,
    knob_values,
)
from cotransport_env.knobs import bounded as _bounded
from cotransport_env.knobs import non_negative as _non_negative
from cotransport_env.knobs import positive as _positive

__all__ = [
    "ENV_ID",
    "MAX_ACTION_DELAY",
    "MAX_MAGNITUDE",
    "OBSERVATION_OPTIONS",
    "START_MODES",
    "V0_OVERRIDES",
    "TransportConfig",
    "check_positive",
]

#: The current Gymnasium id; run records carry it (see the Version History of CoTransportEnv).
ENV_ID = "CoTransport-v1"
#: The keywords that turn v1 into v0 exactly (v0 counted every step without contact as lost).
V0_OVERRIDES = {"tracking_tolerance": 0.0}

START_MODES = ("random", "paper", "ring")

# Section V of the paper: p_1(0), p_2(0), p_3(0) and p_o(0); v_o(0) = 0.
PAPER_ROBOT_START = ((-7.0, 1.0), (-9.0, 1.0), (-9.0, -1.0))
PAPER_OBJECT_START = (-8.0, 0.0)

# Default physics substep: the largest step h dividing control_dt with h * omega_max <= this,
# where omega_max = sqrt(k_f N) bounds the contact springs' natural frequency. At 0.3 the RK4
# step's relative error on a harmonic oscillator is about (0.3)^5 / 120 = 2e-5.
DEFAULT_STEP_PHASE = 0.3
# An explicit physics_dt whose phase h * omega_max exceeds this is refused: RK4 on the
# one-sided contact springs no longer conserves energy (at h * omega_max = 4.7 the energy of a
# bouncing contact grew 8.9x in one episode). Between DEFAULT_STEP_PHASE and this it warns.
MAX_STEP_PHASE = 1.0
MAX_ROBOTS = 64
# MAX_MAGNITUDE (lengths, speeds, gains and times) and MAX_ACTION_DELAY: see cotransport_env.knobs.
MAX_EPISODE_STEPS = 10**9
# observe_last_actions: each past action adds N * dim entries; the presets delay at most 2 steps.
MAX_OBSERVED_ACTIONS = 16
#: The observation options: config fields that change what is observed, never an episode.
OBSERVATION_OPTIONS = ("observe_last_actions", "observe_robot_velocity")
# RK4 substeps per control step: more means a control_dt or contact_gain far outside the
# model's range (one step would take seconds).
MAX_SUBSTEPS = 10_000


def check_positive(name: str, value) -> float:
    """``value`` as a float if it is a finite real number > 0; else ``TypeError``/``ValueError``
    naming ``name`` (booleans and strings are not numbers here)."""
    return _positive(name, value)


@dataclass(frozen=True)
class TransportConfig:
    """All parameters of the cooperative-transport task (paper symbols in brackets).

    Physics: ``n_robots`` (N), ``dim`` (n), ``robot_radius`` (D), ``object_radius`` (D_o),
    ``contact_gain`` (k_f), ``contact_directions`` (l_i, used by controllers and the random
    start). Timing: ``control_dt`` (the action is held over it), ``physics_dt`` (RK4 substep;
    ``None`` picks the largest step ``h`` dividing ``control_dt`` with
    ``h sqrt(k_f N) <= 0.3``; 0.025 s at the defaults), ``episode_seconds``.
    Task: ``command`` (a name in :data:`cotransport_env.commands.COMMANDS` or a
    :class:`~cotransport_env.commands.VelocityCommand`), ``start`` (``"random"``,
    ``"paper"`` or ``"ring"``, or a start of the task). Observation options (off by default):
    ``observe_last_actions`` (the last k actions as commanded, normalised, newest first) and
    ``observe_robot_velocity`` (each robot's velocity in the last step, as sensed), fields
    after the built-in ones (:data:`cotransport_env.task.OBSERVATION`). Scenario: ``scenario`` (a name in
    :data:`cotransport_env.task.SCENARIOS`, or a scenario of the task) and its knobs
    (:data:`cotransport_env.knobs.KNOBS`), each ``None`` for the scenario's value; ``knobs``
    holds them resolved, grouped (:class:`~cotransport_env.knobs.ScenarioKnobs`).
    ``task``: a :class:`cotransport_env.task.TaskSpec` (what is observed, rewarded, reported,
    when an episode ends), ``None`` for the built-in one (a config given ``task.BUILTIN``
    equals one without a task). See :class:`cotransport_env.gym_env.CoTransportEnv` for the full table.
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
    tracking_tolerance: float = 0.1
    action_penalty: float = 0.0
    penetration_penalty: float = 0.0
    termination_penalty: float = 1.0
    # Observation options (task.ObsField.option): off by default, so the observation of
    # CoTransport-v1 is unchanged; each adds fields after the built-in ones.
    observe_last_actions: int = 0
    observe_robot_velocity: bool = False
    # Scenario (cotransport_env.knobs.SCENARIOS) and its knobs: None takes the scenario's
    # value. The same fields as cotransport_env.knobs.ScenarioKnobs, in its order.
    scenario: str = "nominal"
    contact_gain_scale: tuple | None = None
    speed_limit_scale: tuple | None = None
    position_noise: float | None = None
    velocity_noise: float | None = None
    action_delay: tuple | None = None
    object_drag: float | None = None
    disturbance_force: float | None = None
    disturbance_period: float | None = None
    robot_failure: bool | None = None
    failure_window: tuple | None = None
    # The task (a cotransport_env.task.TaskSpec; None: the built-in one). An init-only
    # keyword, not a field: a task is code, not data, so it is neither a record's field nor
    # a command-line option (field_names); config.task reads it back.
    task: InitVar[Any] = None
    # Derived (not init arguments): resolved in __post_init__.
    n_substeps: int = field(init=False, repr=False)
    episode_steps: int = field(init=False, repr=False)
    #: The knobs resolved, grouped (the same values as the flat knob fields).
    knobs: ScenarioKnobs = field(init=False, repr=False, compare=False)
    # The task, None where it is the built-in one: compared, so that configs of two tasks
    # differ (config.task is the task as given).
    _task: Any = field(init=False, repr=False, default=None)
    # Whether contact_directions was given (replace() re-derives the default otherwise).
    _directions_given: bool = field(init=False, repr=False, compare=False)
    # The scenario knobs given explicitly (replace() re-derives the others from the scenario).
    _knobs_given: frozenset = field(init=False, repr=False, compare=False)

    def __post_init__(self, task):
        set_ = object.__setattr__.__get__(self)  # frozen: normalise fields in place
        self._resolve_task(set_, task)
        self._check_numbers(set_)
        self._check_observation_options(set_)
        self._resolve_scenario(set_)
        self._resolve_directions(set_)
        self._resolve_timing(set_)
        self._check_command_and_start(set_)

    def _resolve_task(self, set_, task) -> None:
        # Duck-typed: the config does not import cotransport_env.task (which imports it).
        if task is not None:
            if not all(hasattr(task, a) for a in ("is_default", "scenario_presets", "starts")):
                raise TypeError(
                    "task must be a cotransport_env.task.TaskSpec (or None for the built-in "
                    f"task), got {type(task).__name__}"
                )
        set_("task", task)
        # The built-in task given explicitly compares (and records) as no task at all; the
        # sim still runs exactly the task given (the module's tuples apply to None only).
        set_("_task", None if task is None or task.is_default() else task)

    def _check_numbers(self, set_) -> None:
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
            set_(name, _bounded(name, _positive(name, getattr(self, name))))
        for name in (
            "start_position_noise",
            "start_velocity_noise",
            "tracking_tolerance",
            "action_penalty",
            "penetration_penalty",
            "termination_penalty",
        ):
            set_(name, _bounded(name, _non_negative(name, getattr(self, name))))
        if self.lost_contact_seconds is not None:
            value = _positive("lost_contact_seconds", self.lost_contact_seconds)
            set_("lost_contact_seconds", _bounded("lost_contact_seconds", value))

    def _check_observation_options(self, set_) -> None:
        k = self.observe_last_actions
        if isinstance(k, bool) or not isinstance(k, int | np.integer):
            raise TypeError(f"observe_last_actions must be an int, got {type(k).__name__}")
        if not 0 <= k <= MAX_OBSERVED_ACTIONS:
            raise ValueError(
                f"observe_last_actions must be in [0, {MAX_OBSERVED_ACTIONS}] (the number of "
                f"past actions observed), got {k}"
            )
        set_("observe_last_actions", int(k))
        flag = self.observe_robot_velocity
        if not isinstance(flag, bool | np.bool_):
            raise TypeError(f"observe_robot_velocity must be a bool, got {type(flag).__name__}")
        set_("observe_robot_velocity", bool(flag))

    def _scenarios(self) -> dict:
        return SCENARIOS if self._task is None else self._task.scenario_presets()

    def _resolve_scenario(self, set_) -> None:
        """Check ``scenario`` and fill every knob left ``None`` from it; each knob is checked
        by its own validator (:class:`~cotransport_env.knobs.ScenarioKnobs`)."""
        given = {k.name: getattr(self, k.name) for k in KNOBS}
        knobs = ScenarioKnobs.of_scenario(self.scenario, self._scenarios(), **given)
        set_("_knobs_given", frozenset(k for k, v in given.items() if v is not None))
        set_("knobs", knobs)
        for name, value in knobs.to_dict().items():
            set_(name, value)
        if self.contact_gain * self.contact_gain_scale[1] > MAX_MAGNITUDE:
            raise ValueError(
                f"contact_gain * contact_gain_scale[1] must be <= {MAX_MAGNITUDE:g}, got "
                f"{self.contact_gain * self.contact_gain_scale[1]!r}"
            )

    def _resolve_directions(self, set_) -> None:
        """Contact directions: default or user-given, checked against Theorem 1."""
        set_("_directions_given", self.contact_directions is not None)
        if self.contact_directions is None:
            dirs = default_contact_directions(self.n_robots, self.dim)
        else:
            try:
                dirs = np.asarray(self.contact_directions, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(
                    f"contact_directions must be an (n_robots, dim) = ({self.n_robots}, "
                    f"{self.dim}) array of numbers, got {self.contact_directions!r}"
                ) from None
            if dirs.shape != (self.n_robots, self.dim):
                raise ValueError(
                    f"contact_directions must have shape (n_robots, dim) = "
                    f"({self.n_robots}, {self.dim}), got {dirs.shape}"
                )
            check_contact_directions(dirs)
        set_("contact_directions", tuple(tuple(float(x) for x in row) for row in dirs))

    def _resolve_timing(self, set_) -> None:
        """The RK4 substeps (for the stiffest contact a scenario can draw) and the episode's
        steps, and the knobs bounded by them (the disturbance's period, the delay)."""
        omega_max = math.sqrt(self.contact_gain * self.contact_gain_scale[1] * self.n_robots)
        if self.physics_dt is None:
            n_sub = max(1, math.ceil(self.control_dt * omega_max / DEFAULT_STEP_PHASE - 1e-9))
            # The drag's own rate too (h * object_drag <= the same phase; RK4 on -c v is
            # unstable from h c = 2.785 on). The scenarios' drag (0.5 1/s) never binds.
            n_sub = max(
                n_sub, math.ceil(self.control_dt * self.object_drag / DEFAULT_STEP_PHASE - 1e-9)
            )
        else:
            n_sub = self._explicit_substeps(omega_max)
        if n_sub > MAX_SUBSTEPS:
            raise ValueError(
                f"control_dt={self.control_dt} needs {n_sub} RK4 substeps for contact_gain="
                f"{self.contact_gain} and n_robots={self.n_robots}; at most {MAX_SUBSTEPS} are "
                "supported (use a smaller control_dt or contact_gain)"
            )
        set_("n_substeps", int(n_sub))
        # The external force must be resolved by the RK4 substeps.
        if self.disturbance_force > 0 and self.disturbance_period < 4 * self.substep_dt:
            raise ValueError(
                f"disturbance_period={self.disturbance_period!r} must be at least 4 physics "
                f"substeps ({4 * self.substep_dt:.3g} s), or the force is not integrated"
            )
        steps = round(self.episode_seconds / self.control_dt)
        if steps < 1:
            raise ValueError(
                f"episode_seconds={self.episode_seconds} is shorter than one control_dt="
                f"{self.control_dt}"
            )
        if steps > MAX_EPISODE_STEPS:
            raise ValueError(
                f"episode_seconds / control_dt = {steps} steps; at most {MAX_EPISODE_STEPS} "
                f"are supported (episode_seconds={self.episode_seconds}, "
                f"control_dt={self.control_dt})"
            )
        set_("episode_steps", int(steps))
        if self.action_delay[1] >= self.episode_steps:
            raise ValueError(
                f"action_delay={self.action_delay} must stay below the episode's "
                f"{self.episode_steps} steps"
            )

    def _explicit_substeps(self, omega_max: float) -> int:
        pdt = _positive("physics_dt", self.physics_dt)
        ratio = self.control_dt / pdt
        n_sub = round(ratio)
        # 1e-6 relative: a float32 physics_dt (7 digits) still names its whole ratio.
        if n_sub < 1 or abs(ratio - n_sub) > 1e-6 * max(1.0, ratio):
            raise ValueError(
                f"physics_dt={pdt!r} must divide control_dt={self.control_dt!r} into a whole "
                f"number of substeps (control_dt / physics_dt = {ratio!r})"
            )
        phase = self.control_dt / n_sub * omega_max
        if self.control_dt / n_sub * self.object_drag > MAX_STEP_PHASE:
            raise ValueError(
                f"physics_dt={pdt!r} is too coarse for object_drag={self.object_drag}: "
                f"physics_dt * object_drag = {self.control_dt / n_sub * self.object_drag:.3g} "
                f"must be <= {MAX_STEP_PHASE} (physics_dt=None chooses it for you)"
            )
        if phase > MAX_STEP_PHASE:
            raise ValueError(
                f"physics_dt={pdt!r} is too coarse for contact_gain={self.contact_gain} and "
                f"n_robots={self.n_robots}: physics_dt * sqrt(contact_gain * n_robots) = "
                f"{phase:.3g} must be <= {MAX_STEP_PHASE} (the default picks <= "
                f"{DEFAULT_STEP_PHASE}; physics_dt=None chooses it for you)"
            )
        if phase > DEFAULT_STEP_PHASE:
            warnings.warn(
                f"physics_dt={pdt!r} gives physics_dt * sqrt(contact_gain * n_robots) = "
                f"{phase:.3g} > {DEFAULT_STEP_PHASE}: contacts are integrated less "
                "accurately than with the default substep (physics_dt=None)",
                UserWarning,
                stacklevel=5,
            )
        return n_sub

    def _check_command_and_start(self, set_) -> None:
        set_("command", make_command(self.command))
        self.command.validate(self.dim)
        v_max = self.command.checked_bounds().speed
        slowest = self.max_robot_speed * self.speed_limit_scale[0]
        if not v_max < slowest:
            limit = f"max_robot_speed={self.max_robot_speed:g}"
            if self.speed_limit_scale[0] < 1.0:
                limit += f" times speed_limit_scale[0]={self.speed_limit_scale[0]:g}"
            raise ValueError(
                f"the command's speed bound {v_max:g} ({type(self.command).__name__}.bounds()."
                f"speed) must be below {limit}: robots slower than the command cannot keep "
                "pushing the object"
            )
        starts = START_MODES if self._task is None else tuple(self._task.start_names)
        if self.start not in starts:
            raise ValueError(f"start must be one of {starts}, got {self.start!r}")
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
        # No rule may end an episode that tracks well: an object within tracking_tolerance of
        # the command moves at most at the command's speed bound plus the tolerance.
        if not self.max_object_speed > v_max + self.tracking_tolerance:
            raise ValueError(
                f"max_object_speed={self.max_object_speed} must exceed the command's speed bound "
                f"{v_max:g} ({type(self.command).__name__}.bounds().speed) plus "
                f"tracking_tolerance={self.tracking_tolerance:g}, or episodes that track the "
                "command well would be terminated"
            )

    @property
    def is_nominal(self) -> bool:
        """Whether every scenario knob is neutral: the paper's model exactly, whatever the
        ``scenario`` name says (the compiled backend then runs its nominal kernel)."""
        return self.knobs.is_nominal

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
        """A copy with some fields changed (validated again). Default contact directions are
        derived again for the new ``n_robots``/``dim``; given ones are kept."""
        kwargs = self.to_kwargs()
        if not self._directions_given:
            kwargs["contact_directions"] = None
        for knob in KNOBS:
            if knob.name not in self._knobs_given:
                kwargs[knob.name] = None
        return type(self).from_kwargs(**{**kwargs, **changes})

    def to_record(self) -> dict:
        """Every field as plain JSON data (the command as its
        :meth:`~cotransport_env.commands.VelocityCommand.to_record`), resolved: the contact
        directions and the command are written out, so the record rebuilds this exact config
        whatever a later version's defaults are. ``ValueError`` for a user command class (code
        cannot be recorded as data), and for a config with a ``task`` other than the built-in
        one (a task's entries are functions: a record holds data, and loading a record must not
        run code from it; rebuild the task where the run is loaded and pass it again)."""
        if self._task is not None:
            raise ValueError(
                f"a config with task={self._task!r} cannot be recorded: a task other than the "
                "built-in one is code (its observation fields, reward terms and rules are "
                "functions), and a record holds data only; record runs of the built-in task, or "
                "rebuild your task where the run is loaded and pass it as task="
            )
        record = {}
        for name in self.field_names():
            value = getattr(self, name)
            if name == "command":
                value = value.to_record()
            elif name == "contact_directions":
                value = [list(row) for row in value]
            elif isinstance(value, tuple):
                value = list(value)
            record[name] = value
        # Derived, recorded so that a later change of the default substep rule is caught.
        record["n_substeps"] = self.n_substeps
        # Which knobs were given (the others follow the scenario): from_record restores it, so
        # replace(scenario=...) of a loaded config does what it does of the original.
        record["knobs_given"] = sorted(self._knobs_given)
        return record

    @classmethod
    def from_record(cls, record: dict) -> TransportConfig:
        """The config :meth:`to_record` wrote. ``ValueError`` names an unknown or missing
        field (a record from another version of the package) or a bad value."""
        if not isinstance(record, dict):
            raise ValueError(f"a config record must be a dict, got {type(record).__name__}")
        names = set(cls.field_names())
        record = dict(record)
        n_substeps = record.pop("n_substeps", None)  # optional: older records lack it
        knobs_given = record.pop("knobs_given", None)  # optional: older records lack it
        knob_names = [k.name for k in KNOBS]
        if knobs_given is not None and (
            not isinstance(knobs_given, list)
            or not all(isinstance(k, str) and k in knob_names for k in knobs_given)
            or len(set(knobs_given)) != len(knobs_given)
        ):
            raise ValueError(
                f"config record knobs_given must be a list of knob names ({knob_names}), got "
                f"{knobs_given!r}"
            )
        # Fields added after a record could be written: their absence means the value that
        # reproduces that record's (older) task, which is the default.
        missing_ok = {
            "scenario",
            "observe_last_actions",
            "observe_robot_velocity",
            *(k.name for k in KNOBS),
        }
        unknown = sorted(set(record) - names)
        missing = sorted(names - set(record) - missing_ok)
        if unknown or missing:
            raise ValueError(
                f"config record does not match this version's TransportConfig: unknown fields "
                f"{unknown}, missing fields {missing}"
            )
        if record["contact_directions"] is None:  # to_record always writes them out
            raise ValueError(
                "config record has contact_directions=None: a record names its directions, "
                "or today's defaults would silently stand in for them"
            )
        kwargs = dict(record)
        kwargs["command"] = VelocityCommand.from_record(record["command"])
        # The knobs not given follow the scenario (replace(scenario=...) derives them again).
        # An older record does not say which were given: a knob it holds at its scenario's
        # value is taken as not given.
        scenario = kwargs.get("scenario", "nominal")
        if knobs_given is not None:
            for name in knob_names:
                if name not in knobs_given:
                    kwargs[name] = None
        elif isinstance(scenario, str) and scenario in SCENARIOS:
            preset = knob_values(scenario)
            for knob in KNOBS:
                if knob.name in kwargs:
                    try:
                        same = knob.validate(kwargs[knob.name]) == preset[knob.name]
                    except (TypeError, ValueError):
                        same = False  # the constructor names the bad value
                    if same:
                        kwargs[knob.name] = None
        try:
            config = cls(**kwargs)
        except TypeError as exc:
            raise ValueError(f"bad value in config record: {exc}") from exc
        if n_substeps is not None and n_substeps != config.n_substeps:
            raise ValueError(
                f"config record says n_substeps={n_substeps!r}, but this version derives "
                f"{config.n_substeps} from it (the default physics_dt rule changed): the "
                "recorded physics cannot be reproduced"
            )
        return config

    def to_kwargs(self) -> dict:
        """The keywords that build this config again: every field, and ``task`` where it is
        not the built-in one."""
        kwargs = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        if self.task is not None:
            kwargs["task"] = self.task
        return kwargs

    def observation_options(self) -> dict:
        """The observation options (:data:`OBSERVATION_OPTIONS`) as ``{field: value}``: what a
        policy trained on this config needs observed; they change no episode, so an
        evaluation gives a policy its own (``training.evaluation.episodes``)."""
        return {name: getattr(self, name) for name in OBSERVATION_OPTIONS}

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The data fields (a record's, the command line's): every keyword but ``task``."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.init)

    @classmethod
    def resolve(cls, config: TransportConfig | None, kwargs: dict) -> TransportConfig:
        """What every env constructor accepts: ``config=TransportConfig(...)`` or keywords."""
        if config is not None and kwargs:
            hint = ""
            if set(kwargs) == set(V0_OVERRIDES):
                hint = (
                    " (CoTransport-v0 sets tracking_tolerance=0.0 itself: for a config object "
                    "use CoTransport-v1 with config=TransportConfig(..., tracking_tolerance=0.0))"
                )
            raise TypeError(
                "pass either config=TransportConfig(...) or keywords, not both; got keywords "
                f"{sorted(kwargs)}{hint}"
            )
        if config is None:
            return cls.from_kwargs(**kwargs)
        if not isinstance(config, TransportConfig):
            raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
        return config

    @classmethod
    def from_kwargs(cls, **kwargs) -> TransportConfig:
        """Build a config, raising ``TypeError`` that lists valid names on an unknown keyword."""
        valid = (*cls.field_names(), "task")
        unknown = sorted(set(kwargs) - set(valid))
        if unknown:
            raise TypeError(f"unknown config keyword(s) {unknown}; valid keywords: {list(valid)}")
        return cls(**kwargs)
