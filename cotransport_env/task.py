"""The task, declared once: what each env observes, rewards, reports and when an episode ends.

The simulation core (:mod:`cotransport_env.sim`) moves the world: robots, object, time, the
command. This module says what the *task* is, as a value: a :class:`TaskSpec`, whose built-in
instance :data:`BUILTIN` is made of these tuples:

- :data:`OBSERVATION`: the fields of the single-agent observation, in layout order, each with
  its shape, unit, meaning, bound and how it is read from the state;
- :data:`AGENT_CONSTANTS` and :func:`agent_fields`: the per-agent observation of the
  PettingZoo env, derived from the same fields;
- :data:`REWARD_TERMS`: the terms that add up to the reward (each an ``info`` key);
- :data:`TERMINATION_RULES`: the rules that end an episode, in the order
  ``info["termination_reason"]`` reports them;
- :data:`INFO_FIELDS`: the other ``info`` keys;
- :data:`STARTS`: the start distributions (``start=`` of the config);
- :data:`SCENARIOS` and :data:`KNOBS` (from :mod:`cotransport_env.knobs`, with the knobs'
  validators): where the model-based baseline's assumptions fail (``scenario=`` of the
  config), evaluated through :data:`EPISODE_PARAMETERS` (hidden per-episode parameters of the
  world, held by the sim as ``sim.episode_<name>``), :data:`ACTION_STAGES` (what happens to
  an action on its way to the robots) and :data:`SENSORS` (noise on what the observation reads).

:class:`Layout` (``ObsLayout``, ``AgentObsLayout``), the observation bounds, the info keys and
the reference tables in the env docstrings are all derived from a task, so adding an
observation field or a reward term is one entry in a task value:
``TransportConfig(task=BUILTIN.extend(observation=(field,)))`` (the site's page "The task,
declared once", ``docs/guide/task.md``, says how, and ``tests/test_task.py`` checks that the derived pieces agree). A config without a
``task`` runs the built-in one (:func:`of`).

The compiled fast path (:mod:`cotransport_env.compiled`) implements the built-in task;
:meth:`TaskSpec.is_builtin` tells the core whether a task is still that one (if not, the numpy
reference runs).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import textwrap
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from cotransport_env.dynamics import min_over_axis1
from cotransport_env.knobs import (
    BUILTIN_SCENARIOS,
    KNOBS,
    SCENARIO_NAMES,
    SCENARIOS,
    Knob,
    Scenario,
    ScenarioKnobs,
    knob_values,
)
from cotransport_env.knobs import SCENARIO_TEXT as _SCENARIO_TEXT

if TYPE_CHECKING:
    from cotransport_env.config import TransportConfig

__all__ = [
    "ACTION_STAGES",
    "AGENT_CONSTANTS",
    "BUILTIN",
    "EPISODE_PARAMETERS",
    "INFO_FIELDS",
    "KNOBS",
    "OBSERVATION",
    "REWARD_TERMS",
    "SCENARIOS",
    "SCENARIO_NAMES",
    "SENSORS",
    "STARTS",
    "TERMINATION_REASONS",
    "TERMINATION_RULES",
    "ActionStage",
    "AgentObsLayout",
    "Declaration",
    "EpisodeParameter",
    "InfoField",
    "Knob",
    "Layout",
    "ObsField",
    "ObsLayout",
    "RewardTerm",
    "Scenario",
    "ScenarioKnobs",
    "SensorNoise",
    "StartRule",
    "StepContext",
    "TaskSpec",
    "TerminationRule",
    "active_fields",
    "agent_fields",
    "builtin",
    "current",
    "failed_rows",
    "info_keys",
    "knob_values",
    "numeric_info_keys",
    "observation_limits",
    "of",
    "sensor_normals",
]


# ---------------------------------------------------------------------------- observation
@dataclass(frozen=True)
class ObsField:
    """One named block of an observation vector.

    ``per_robot``: the block is ``(N, dim)``, robot by robot (row-major in the flat vector);
    otherwise ``(dim,)``. ``bound`` names an entry of :func:`observation_limits` (every
    component lies in ``[-bound, bound]``). ``value(sim)`` reads the block from a
    :class:`~cotransport_env.sim.TransportSim`, batched: ``(B, N, dim)`` or ``(B, dim)``.
    ``others_name``: for a per-robot field, the name of the block of the *other* robots in
    the per-agent observation (``observe_others=True``).
    ``option``: a config field that turns the field on (an observation option, off by
    default): a bool field observes the block when it is true; an int field ``k`` observes
    ``k`` blocks, named ``<name>_1`` ... ``<name>_k``, the ``j``-th reading ``value(sim)[:, j-1]``
    (``(B, k, N, dim)`` or ``(B, k, dim)``). :func:`active_fields` gives the fields a config
    observes, in order.
    """

    name: str
    per_robot: bool
    unit: str
    meaning: str
    bound: str
    value: Callable[[Any], np.ndarray] | None = None
    others_name: str | None = None
    option: str | None = None

    def size(self, n_robots: int, dim: int) -> int:
        return n_robots * dim if self.per_robot else dim

    def count(self, cfg) -> int:
        """How many blocks of this field ``cfg`` observes (1 without an option; ``None`` for
        ``cfg``: the options' defaults, off)."""
        if self.option is None:
            return 1
        if cfg is None:
            return 0
        value = getattr(cfg, self.option)
        return int(value) if not isinstance(value, bool | np.bool_) else int(bool(value))


OBSERVATION: tuple[ObsField, ...] = (
    ObsField(
        "robot_rel_pos",
        True,
        "m",
        "``p_i - p_o``, robot by robot",
        "separation",
        lambda s: s.robot_pos - s.object_pos[:, None, :],
        others_name="others_rel_pos",
    ),
    ObsField("object_vel", False, "m/s", "object velocity ``v_o``", "object_speed", lambda s: s.object_vel),
    ObsField("command_vel", False, "m/s", "command ``v_c(t)``", "command_speed", lambda s: s.command_vel),
    ObsField("command_acc", False, "m/s^2", "command derivative ``dv_c/dt(t)``", "command_accel", lambda s: s.command_acc),
    ObsField(
        "tracking_error",
        False,
        "m/s",
        "``v_o - v_c``",
        "tracking_error",
        lambda s: s.object_vel - s.command_vel,
    ),
    # The observation options (off by default), after the fields every config observes.
    ObsField(
        "last_action",
        True,
        "-",
        "the action of ``j`` steps ago as commanded (clipped), robot by robot; ``j = 1..k``, "
        "newest first (``observe_last_actions=k``)",
        "action",
        lambda s: s.last_actions,
        others_name="others_last_action",
        option="observe_last_actions",
    ),
    ObsField(
        "robot_vel",
        True,
        "m/s",
        "each robot's velocity in the last step as it moved (after speed limits, delay and "
        "failure; sensed), robot by robot (``observe_robot_velocity``)",
        "robot_speed",
        lambda s: s.robot_vel,
        others_name="others_robot_vel",
        option="observe_robot_velocity",
    ),
)  # fmt: skip


class _Block:
    """The ``j``-th block of a field with an int option (a picklable ``value``)."""

    def __init__(self, value, j: int):
        self.value, self.j = value, j

    def __call__(self, sim) -> np.ndarray:
        return self.value(sim)[:, self.j]

    def __eq__(self, other) -> bool:
        return isinstance(other, _Block) and (self.value, self.j) == (other.value, other.j)

    def __hash__(self) -> int:
        return hash((_Block, self.j))


def active_fields(fields: tuple[ObsField, ...], cfg=None) -> tuple[ObsField, ...]:
    """The fields ``cfg`` observes, in layout order: every field without an option, in
    order, then each option's blocks (:attr:`ObsField.option`; after all the others, wherever
    they are declared, so that a field added to a task keeps its place before them);
    ``cfg=None``: the options off."""
    out = [f for f in fields if f.option is None]
    for f in fields:
        if f.option is None:
            continue
        count = f.count(cfg)
        if isinstance(getattr(cfg, f.option, False), bool | np.bool_):
            if count:
                out.append(dataclasses.replace(f, option=None))
        else:
            for j in range(count):
                out.append(
                    dataclasses.replace(
                        f,
                        name=f"{f.name}_{j + 1}",
                        others_name=f.others_name and f"{f.others_name}_{j + 1}",
                        value=_Block(f.value, j),
                        option=None,
                    )
                )
    return tuple(out)


#: Per-agent constants of the PettingZoo observation, placed after the agent's own blocks.
AGENT_CONSTANTS: tuple[ObsField, ...] = (
    ObsField("contact_direction", False, "-", "``l_i``, its contact direction (constant)", "direction"),
)  # fmt: skip


def agent_fields(
    observe_others: bool,
    observation: tuple[ObsField, ...] | None = None,
    constants: tuple[ObsField, ...] | None = None,
) -> tuple[tuple[str, ObsField, str], ...]:
    """The per-agent observation of robot ``i``, in order: ``(name, field, role)`` with role
    ``"own"`` (row ``i`` of a per-robot field), ``"constant"`` (:data:`AGENT_CONSTANTS`),
    ``"shared"`` (a team-wide field) or ``"others"`` (rows ``i+1, ..., i+N-1 mod N`` of a
    per-robot field, only with ``observe_others``)."""
    observation = active_fields(OBSERVATION if observation is None else observation)
    constants = AGENT_CONSTANTS if constants is None else constants
    out = [(f.name, f, "own") for f in observation if f.per_robot]
    out += [(f.name, f, "constant") for f in constants]
    out += [(f.name, f, "shared") for f in observation if not f.per_robot]
    if observe_others:
        out += [(f.others_name, f, "others") for f in observation if f.per_robot]
    return tuple(out)


def observation_limits(cfg: TransportConfig, spec: TaskSpec | None = None) -> dict[str, float]:
    """The bound of each kind of observed quantity, so that every observation the env
    returns lies inside its space (``spec``: the task, default the config's, :func:`of`).

    Non-terminal states have ``|p_i - p_o| <= max_separation`` and
    ``|v_o| <= max_object_speed``; one control step changes ``|v_o|`` by at most
    ``k_f N (D + D_o) dt`` and the separation by at most ``(max_robot_speed + |v_o|) dt``,
    so the state returned at termination is still inside these bounds.
    """
    accel_max = cfg.contact_gain * cfg.contact_gain_scale[1] * cfg.n_robots * cfg.contact_radius
    # A scenario's drag and external force (the drag only slows the object down).
    accel_max += cfg.disturbance_force * math.sqrt(cfg.dim)
    vel = cfg.max_object_speed + accel_max * cfg.control_dt
    cb = cfg.command_bounds
    separation = cfg.max_separation + (cfg.max_robot_speed + vel) * cfg.control_dt
    if cfg.robot_failure:
        # A failed robot holds still and is not watched by the workspace rule: the object
        # moves away from it at most at max_object_speed for the whole episode.
        separation = max(separation, cfg.max_separation + vel * cfg.episode_seconds)
    limits = {
        "separation": separation,
        "object_speed": vel,
        "command_speed": cb.speed,
        "command_accel": cb.accel,
        "tracking_error": vel + cb.speed,
        "direction": 1.0,
        "action": 1.0,
        # The speed limits scale the commanded speed (at most by their upper bound).
        "robot_speed": cfg.max_robot_speed * max(1.0, cfg.speed_limit_scale[1]),
    }
    # Sensor noise is truncated at 3 sigma (sensor_normals).
    for sensor in (of(cfg) if spec is None else spec).sensors:
        if not sensor.observed(cfg):
            continue
        for key in sensor.bounds:
            limits[key] += 3.0 * getattr(cfg, sensor.knob)
    return limits


class Layout:
    """Named slices of a flat observation vector, derived from a tuple of fields.

    ``layout.<name>`` is the slice of field ``name``; ``layout.names`` the names in order;
    ``layout.size`` the length. :meth:`unpack` splits batched observations into named views.
    """

    def __init__(self, n_robots: int, dim: int, blocks: tuple[tuple[str, int, int], ...]):
        # blocks: (name, size, rows) with rows > 1 for blocks unpacked as (rows, dim).
        self.n_robots, self.dim = int(n_robots), int(dim)
        slices, rows, start = {}, {}, 0
        for name, size, nrows in blocks:
            reserved = {"size", "names", "dim", "n_robots", "observe_others"}
            if (
                name in slices
                or name in reserved
                or name.startswith("_")
                or hasattr(type(self), name)
            ):
                raise ValueError(
                    f"observation field name {name!r} is used twice or names an attribute of "
                    f"{type(self).__name__}; field names must be unique and not "
                    "size/names/dim/n_robots/unpack"
                )
            slices[name] = slice(start, start + size)
            rows[name] = nrows
            start += size
        self._slices, self._rows, self.size = slices, rows, start
        self.names = tuple(slices)

    def __getattr__(self, name: str) -> slice:
        slices = self.__dict__.get("_slices")
        if slices is None or name not in slices:
            raise AttributeError(f"{type(self).__name__} has no field {name!r}")
        return slices[name]

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash((type(self), self._key()))

    def _key(self):
        return (self.n_robots, self.dim, tuple(self._slices.items()), tuple(self._rows.items()))

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={s.start}:{s.stop}" for k, s in self._slices.items())
        return f"{type(self).__name__}(n_robots={self.n_robots}, dim={self.dim}: {fields})"

    def unpack(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Split observations of shape ``(..., size)`` into named views; blocks of several
        robots come back as ``(..., rows, dim)``. ``ValueError`` if the last axis is not
        ``size``."""
        obs = np.asarray(obs)
        if obs.ndim == 0 or obs.shape[-1] != self.size:
            raise ValueError(
                f"observation must have last axis of length {self.size} ({self!r}), "
                f"got shape {obs.shape}"
            )
        lead = obs.shape[:-1]
        out = {}
        for name, sl in self._slices.items():
            view = obs[..., sl]
            if self._rows[name] > 1:
                view = view.reshape(*lead, self._rows[name], self.dim)
            out[name] = view
        return out


# ---------------------------------------------------------------------------- rewards
@dataclass
class StepContext:
    """What one control step computed, shared by the reward terms and termination rules
    (all batched, ``B`` leading)."""

    config: TransportConfig
    err_norm: np.ndarray  # |v_o - v_c| after the step
    penetration: np.ndarray  # (B, N)
    dist2: np.ndarray  # (B, N) |p_i - p_o|^2
    speed2: np.ndarray  # |v_o|^2
    lost_steps: np.ndarray  # consecutive steps lost (see TransportSim)
    steps: np.ndarray  # steps taken in the episode
    action_sq: np.ndarray | None  # mean squared normalised action (None: penalty off)
    terminated: np.ndarray | None = None  # set once the rules have run
    # (B, N) |p_i - p_o|^2 of the robots the workspace rule watches: a failed robot (the
    # "failure" scenario) is out of the team and left behind, so it is 0 there.
    team_dist2: np.ndarray | None = None


@dataclass(frozen=True)
class RewardTerm:
    """One term of the reward; ``name`` is its ``info`` key. ``value(ctx)`` returns the
    batched term, or ``None`` where it is identically zero (its weight is 0, or nothing
    terminated), which keeps the common step cheap."""

    name: str
    formula: str
    value: Callable[[StepContext], np.ndarray | None]


def _termination_term(ctx: StepContext) -> np.ndarray | None:
    if not ctx.terminated.any():
        return None
    cfg = ctx.config
    scale = -cfg.termination_penalty * cfg.command_bounds.speed
    return np.where(ctx.terminated, scale * (cfg.episode_steps - ctx.steps), 0.0)


REWARD_TERMS: tuple[RewardTerm, ...] = (
    RewardTerm("reward_tracking", "``-|v_o - v_c|`` (Euclidean norm, m/s)", lambda c: -c.err_norm),
    RewardTerm(
        "reward_action",
        "``-action_penalty * mean(a^2)`` (normalised action, default weight 0)",
        lambda c: None if c.action_sq is None else -c.config.action_penalty * c.action_sq,
    ),
    RewardTerm(
        "reward_penetration",
        "``-penetration_penalty * sum_i pen_i`` (m, default weight 0)",
        lambda c: (
            -c.config.penetration_penalty * c.penetration.sum(axis=1)
            if c.config.penetration_penalty
            else None
        ),
    ),
    RewardTerm(
        "reward_termination",
        "``-termination_penalty * v_max * (steps left)`` on termination only, where ``v_max`` "
        "is the command family's speed bound: losing the object costs what a standing object "
        "would pay for the rest of the episode. Without it a negative per-step reward would "
        "make losing the object early the best policy",
        _termination_term,
    ),
)


# ---------------------------------------------------------------------------- episode end
@dataclass(frozen=True)
class TerminationRule:
    """One rule that ends an episode; ``name`` is what ``info["termination_reason"]`` says.
    ``fires(ctx)`` returns a bool array, or ``None`` when the rule is switched off by the
    config. Comparisons are written ``~(x <= bound)`` so that NaN also fires."""

    name: str
    rule: str
    fires: Callable[[StepContext], np.ndarray | None]


def _lost(ctx: StepContext) -> np.ndarray | None:
    limit = ctx.config.lost_contact_steps
    return None if limit is None else ctx.lost_steps >= limit


TERMINATION_RULES: tuple[TerminationRule, ...] = (
    TerminationRule(
        "separation",
        "a robot farther than ``max_separation`` from the object centre: the workspace "
        "around the object, which also bounds the observation space (a failed robot of the "
        "``robot_failure`` scenario knob is not watched)",
        lambda c: ~(min_over_axis1(c.team_dist2, maximum=True) <= c.config.max_separation**2),
    ),
    TerminationRule(
        "object_speed",
        "``|v_o| > max_object_speed`` (the object ran away)",
        lambda c: ~(c.speed2 <= c.config.max_object_speed**2),
    ),
    TerminationRule(
        "lost_contact",
        "for ``lost_contact_seconds`` in a row, no robot in contact *and* "
        "``|v_o - v_c| >= tracking_tolerance`` (``None`` disables the rule)",
        _lost,
    ),
)

#: The termination rules' names, in the order ``info["termination_reason"]`` reports them when
#: several fire on the same step.
TERMINATION_REASONS: tuple[str, ...] = tuple(r.name for r in TERMINATION_RULES)


# ---------------------------------------------------------------------------- info
@dataclass(frozen=True)
class InfoField:
    """One ``info`` key besides the reward terms. ``per_robot``/``vector``/scalar as the
    shape, ``"code"`` an int, ``"str"`` a string (only the single env reports those: the
    batched envs' infos are numeric, see :func:`numeric_info_keys`). ``value(sim, ctx)``:
    batched, from the state after a reset (``ctx is None``) or a step."""

    name: str
    kind: str  # "scalar", "vector", "per_robot", "code" or "str"
    unit: str
    meaning: str
    value: Callable[[Any, Any], np.ndarray]
    #: read from the step's result (else from the world): after an autoreset these entries
    #: of the reset copies are recomputed from the new start
    from_step: bool = False


def _tracking_error(sim, res) -> np.ndarray:
    return sim.tracking_error() if res is None else res.tracking_error


INFO_FIELDS: tuple[InfoField, ...] = (
    InfoField("tracking_error", "scalar", "m/s", "``|v_o - v_c|``", _tracking_error, True),
    InfoField("object_position", "vector", "m", "``p_o``", lambda s, r: s.object_pos.copy()),
    InfoField("object_velocity", "vector", "m/s", "``v_o``", lambda s, r: s.object_vel.copy()),
    InfoField("command_velocity", "vector", "m/s", "``v_c(t)``", lambda s, r: s.command_vel.copy()),
    InfoField("command_acceleration", "vector", "m/s^2", "``dv_c/dt(t)``", lambda s, r: s.command_acc.copy()),
    InfoField(
        "penetration", "per_robot", "m", "overlap ``max(D + D_o - |p_i - p_o|, 0)`` per robot",
        lambda s, r: s.penetration() if r is None else r.penetration, True,
    ),
    InfoField("time", "scalar", "s", "time since the episode started", lambda s, r: s.time.copy()),
    InfoField(
        "termination_reason", "str", "-",
        "the rule that ended the episode (see Episode End), ``\"\"`` on every other step",
        lambda s, r: s.termination_reasons(r), True,
    ),
    InfoField(
        "termination_code", "code", "-",
        "the same as an int: 0 on every other step, ``k`` for ``TERMINATION_REASONS[k - 1]``",
        lambda s, r: s.termination_codes(r), True,
    ),
)  # fmt: skip


def info_keys(step: bool = True, spec: TaskSpec | None = None) -> tuple[str, ...]:
    """The single env's ``info`` keys of a step (``step=True``) or of a reset (no reward
    terms), for the task ``spec`` (default this module's, :func:`current`)."""
    spec = current() if spec is None else spec
    keys = tuple(f.name for f in spec.info_fields)
    return keys + tuple(t.name for t in spec.reward_terms) if step else keys


def numeric_info_keys(spec: TaskSpec | None = None) -> tuple[str, ...]:
    """The ``info`` keys of the vector and PettingZoo envs, the same at reset and at step
    (the reward terms are 0.0 at reset): every value a number or a numeric array, which is
    what TorchRL's ``GymWrapper`` and ``PettingZooWrapper`` can hold. The termination reason
    is reported as ``termination_code`` (0 none, ``k``: ``TERMINATION_REASONS[k - 1]``)."""
    spec = current() if spec is None else spec
    keys = tuple(f.name for f in spec.info_fields if f.kind != "str")
    return keys + tuple(t.name for t in spec.reward_terms)


# ---------------------------------------------------------------------------- reset
@dataclass(frozen=True)
class StartRule:
    """A start distribution (the config's ``start``). ``n_uniforms(cfg)`` uniforms per
    episode are drawn from the episode's generator (before the command's); ``apply(sim,
    idx, u)`` writes the start of copies ``idx`` from them, vectorised."""

    name: str
    description: str
    n_uniforms: Callable[[TransportConfig], int]
    apply: Callable[[Any, np.ndarray, np.ndarray], None]


def _even(k: int) -> int:
    return k + (k % 2)


def _random_start_uniforms(cfg) -> int:
    return _even((cfg.n_robots + 1) * cfg.dim) + cfg.n_robots + 1


def _unit_balls(u: np.ndarray, n: int, d: int) -> np.ndarray:
    """``(m, n + 1, d)`` points uniform in the unit ball of ``R^d`` from the first
    :func:`_random_start_uniforms` uniforms of each row of ``u``: a Gaussian direction and a
    radius ``u^(1/d)``."""
    from cotransport_env.commands import normals_from_uniforms

    m, k_dir = u.shape[0], _even((n + 1) * d)
    normal = normals_from_uniforms(u[:, :k_dir])[:, : (n + 1) * d].reshape(m, n + 1, d)
    radius = u[:, k_dir : k_dir + n + 1] ** (1.0 / d)
    norm = np.sqrt(np.einsum("mkd,mkd->mk", normal, normal))[..., None]
    return normal / np.where(norm > 0.0, norm, 1.0) * radius[..., None]


def _random_start(sim, idx: np.ndarray, u: np.ndarray) -> None:
    # Rows 0..N-1 of the balls are the robots' offsets from the formation, row N the object
    # velocity.
    cfg = sim.config
    ball = _unit_balls(u, cfg.n_robots, cfg.dim)
    sim.object_pos[idx] = 0.0
    sim.robot_pos[idx] = (
        sim.directions * cfg.contact_radius + cfg.start_position_noise * ball[:, : cfg.n_robots]
    )
    sim.object_vel[idx] = cfg.start_velocity_noise * ball[:, cfg.n_robots]


#: The ring start's spread of directions: robot ``i`` starts in the direction ``l_i + b_i``, ``b_i``
#: uniform in the ball of this radius (so within ``asin(0.75)``, 48.6 degrees, of ``l_i``: the
#: paper's Section V start is 45 degrees off for robot 1 and 15 for the others).
RING_DIRECTION_SPREAD = 0.75


def _ring_start_uniforms(cfg) -> int:
    return _random_start_uniforms(cfg) + cfg.n_robots


def _ring_start(sim, idx: np.ndarray, u: np.ndarray) -> None:
    # Robot i in the direction l_i + b_i (b_i uniform in the ball of radius
    # RING_DIRECTION_SPREAD < 1 = |l_i|, so never opposite l_i) at a distance uniform in
    # [D + D_o, D + D_o + noise] from the object (the last N uniforms), so never inside it;
    # the object's velocity as in the random start.
    cfg = sim.config
    n = cfg.n_robots
    ball = _unit_balls(u, n, cfg.dim)
    heading = sim.directions + RING_DIRECTION_SPREAD * ball[:, :n]
    heading /= np.sqrt(np.einsum("mkd,mkd->mk", heading, heading))[..., None]
    distance = cfg.contact_radius + cfg.start_position_noise * u[:, -n:]
    sim.object_pos[idx] = 0.0
    sim.robot_pos[idx] = heading * distance[..., None]
    sim.object_vel[idx] = cfg.start_velocity_noise * ball[:, n]


def _paper_start(sim, idx: np.ndarray, u: np.ndarray) -> None:
    from cotransport_env.config import PAPER_OBJECT_START, PAPER_ROBOT_START

    sim.robot_pos[idx] = PAPER_ROBOT_START
    sim.object_pos[idx] = PAPER_OBJECT_START
    sim.object_vel[idx] = 0.0


STARTS: dict[str, StartRule] = {
    "random": StartRule(
        "random",
        "``p_o = 0``, ``p_i = l_i (D + D_o) + u_i`` with ``u_i`` uniform in the ball of radius "
        "``start_position_noise``, ``v_o`` uniform in the ball of radius "
        "``start_velocity_noise``",
        _random_start_uniforms,
        _random_start,
    ),
    "paper": StartRule(
        "paper",
        "Section V's state ``p_1 = [-7, 1]``, ``p_2 = [-9, 1]``, ``p_3 = [-9, -1]``, "
        "``p_o = [-8, 0]``, ``v_o = 0`` (dim 2, N 3 only)",
        lambda cfg: 0,
        _paper_start,
    ),
    "ring": StartRule(
        "ring",
        "``p_o = 0``, robot ``i`` in the direction ``l_i + b_i`` (``b_i`` uniform in the ball "
        "of radius ``RING_DIRECTION_SPREAD`` 0.75: within 48.6 degrees of ``l_i``) at a "
        "distance uniform in ``[D + D_o, D + D_o + start_position_noise]`` from the object "
        "(never inside it), ``v_o`` as in ``random``; "
        "a wider start for training (with ``start_position_noise`` 0.7 it holds the paper's "
        "Section V start)",
        _ring_start_uniforms,
        _ring_start,
    ),
}


# ---------------------------------------------------------------------------- scenarios
# Where the model-based baseline's assumptions fail: each knob is a TransportConfig field
# (cotransport_env.knobs: the knobs with their validators, grouped in ScenarioKnobs, and the
# named scenarios), drawn and applied by the entries below. The compiled kernel implements
# these entries as they are declared here (its scenario_step mirrors them; tests/test_compiled.py
# holds the two equal); a changed entry runs the numpy reference (TransportSim chooses).


@dataclass(frozen=True)
class EpisodeParameter:
    """A hidden per-episode parameter of the world (not observed): the sim holds it as the
    array ``sim.episode_<name>`` (:attr:`array`) of shape ``(B, *shape(cfg))``, filled with
    ``neutral(cfg)`` and, where ``active(cfg)``, drawn at every reset from ``n_uniforms(cfg)``
    uniforms of the episode's generator (after the start's and the command's) by
    ``draw(cfg, u)`` -> ``(m, *shape)``."""

    name: str
    meaning: str
    shape: Callable[[TransportConfig], tuple]
    dtype: type
    neutral: Callable[[TransportConfig], Any]
    active: Callable[[TransportConfig], bool]
    n_uniforms: Callable[[TransportConfig], int]
    draw: Callable[[TransportConfig, np.ndarray], np.ndarray]

    @property
    def array(self) -> str:
        """The name of the sim's array of the drawn values, ``episode_<name>``: named apart
        from the config field of the same quantity (``sim.episode_contact_gain`` is the
        episode's draw, ``config.contact_gain`` the nominal value it scales)."""
        return "episode_" + self.name


def _log_uniform(lo: float, hi: float, u: np.ndarray) -> np.ndarray:
    return lo * (hi / lo) ** u


def _draw_delay(cfg, u: np.ndarray) -> np.ndarray:
    lo, hi = cfg.action_delay
    return np.minimum(lo + np.floor(u[:, 0] * (hi - lo + 1)), hi).astype(np.int64)


def _draw_failure(cfg, u: np.ndarray) -> np.ndarray:
    # Column 0: the robot; column 1: the step from which it holds still.
    lo, hi = cfg.failure_window
    robot = np.minimum(np.floor(u[:, 0] * cfg.n_robots), cfg.n_robots - 1)
    step = np.round((lo + u[:, 1] * (hi - lo)) * cfg.episode_steps)
    return np.stack([robot, step], axis=1).astype(np.int64)


# Noise keys: 53 random bits per episode (one uniform), hashed with the step and component.
_KEY_BITS = 2.0**53

EPISODE_PARAMETERS: tuple[EpisodeParameter, ...] = (
    EpisodeParameter(
        "contact_gain", "the episode's contact gain (1/s^2)", lambda c: (), float,
        lambda c: c.contact_gain, lambda c: c.contact_gain_scale != (1.0, 1.0), lambda c: 1,
        lambda c, u: c.contact_gain * _log_uniform(*c.contact_gain_scale, u[:, 0]),
    ),
    EpisodeParameter(
        "speed_scale", "each robot's speed limit as a fraction of max_robot_speed",
        lambda c: (c.n_robots,), float, lambda c: 1.0,
        lambda c: c.speed_limit_scale != (1.0, 1.0), lambda c: c.n_robots,
        lambda c, u: c.speed_limit_scale[0] + u * (c.speed_limit_scale[1] - c.speed_limit_scale[0]),
    ),
    EpisodeParameter(
        "action_delay", "control steps between an action and its effect", lambda c: (),
        np.int64, lambda c: 0, lambda c: c.action_delay != (0, 0), lambda c: 1, _draw_delay,
    ),
    EpisodeParameter(
        "force_amplitude", "amplitude per axis of the external force (m/s^2)",
        lambda c: (c.dim,), float, lambda c: 0.0, lambda c: c.disturbance_force > 0.0,
        lambda c: c.dim, lambda c, u: c.disturbance_force * (2.0 * u - 1.0),
    ),
    EpisodeParameter(
        "force_phase", "phase per axis of the external force (rad)", lambda c: (c.dim,),
        float, lambda c: 0.0, lambda c: c.disturbance_force > 0.0, lambda c: c.dim,
        lambda c, u: 2.0 * np.pi * u,
    ),
    EpisodeParameter(
        "failure", "the failing robot and the step from which it holds still (-1, 0: none)",
        lambda c: (2,), np.int64, lambda c: (-1, 0), lambda c: c.robot_failure, lambda c: 2,
        _draw_failure,
    ),
    EpisodeParameter(
        "noise_key", "the key of the episode's sensor noise", lambda c: (), np.uint64,
        lambda c: 0, lambda c: c.position_noise > 0.0 or c.velocity_noise > 0.0, lambda c: 1,
        lambda c, u: (u[:, 0] * _KEY_BITS).astype(np.uint64),
    ),
)  # fmt: skip


@dataclass(frozen=True)
class ActionStage:
    """What happens to the robots' commanded velocities ``(B, N, dim)`` (m/s) on their way to
    the robots, in order; ``apply(sim, vel)`` returns the velocities the robots hold (it may
    keep state in the sim, like the delay line)."""

    name: str
    meaning: str
    active: Callable[[TransportConfig], bool]
    apply: Callable[[Any, np.ndarray], np.ndarray]


def _delay_stage(sim, vel: np.ndarray) -> np.ndarray:
    # sim.action_history[:, j] is the command of j + 1 steps ago (zeros before the episode).
    hist = sim.action_history
    delay = sim.episode_action_delay
    rows = np.flatnonzero(delay > 0)
    out = vel.copy()
    out[rows] = hist[rows, delay[rows] - 1]
    hist[:, 1:] = hist[:, :-1]
    hist[:, 0] = vel
    return out


def failed_rows(failure: np.ndarray, steps_before: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, robots)``: the copies whose robot has failed for a control step that starts
    after ``steps_before`` steps (``failure`` is the :data:`EPISODE_PARAMETERS` entry: the
    robot, -1 for none, and the step it holds still from), and that robot of each. The
    failure stage and the workspace rule (``StepContext.team_dist2``) both ask this."""
    robot, step = failure[:, 0], failure[:, 1]
    rows = np.flatnonzero((robot >= 0) & (steps_before >= step))
    return rows, robot[rows]


def _failure_stage(sim, vel: np.ndarray) -> np.ndarray:
    rows, robots = failed_rows(sim.episode_failure, sim.steps)
    if rows.size:
        vel = vel.copy()
        vel[rows, robots] = 0.0
    return vel


ACTION_STAGES: tuple[ActionStage, ...] = (
    ActionStage("speed_limits", "times the episode's per-robot speed scale",
                lambda c: c.speed_limit_scale != (1.0, 1.0),
                lambda s, v: v * s.episode_speed_scale[:, :, None]),
    ActionStage("delay", "delayed by the episode's action_delay steps",
                lambda c: c.action_delay != (0, 0), _delay_stage),
    ActionStage("failure", "zero for the failed robot from its failure step on",
                lambda c: c.robot_failure, _failure_stage),
)  # fmt: skip


@dataclass(frozen=True)
class SensorNoise:
    """Gaussian noise on a world array as the observation sees it: every observation field
    reads ``state`` with the noise added (so fields derived from it agree); ``knob`` is the
    config field of its standard deviation, ``bounds`` the :func:`observation_limits` entries
    it widens by 3 sigma (the noise is truncated there). ``option``: a config field (an
    observation option) without which nothing reads ``state`` (then no noise is drawn)."""

    state: str
    knob: str
    bounds: tuple[str, ...]
    option: str | None = None

    def observed(self, cfg) -> bool:
        """Whether ``cfg`` draws this sensor's noise: its knob above 0 (and its option on)."""
        on = self.option is None or bool(getattr(cfg, self.option))
        return on and getattr(cfg, self.knob) > 0


SENSORS: tuple[SensorNoise, ...] = (
    SensorNoise("robot_pos", "position_noise", ("separation",)),
    SensorNoise("object_vel", "velocity_noise", ("object_speed", "tracking_error")),
    SensorNoise("robot_vel", "velocity_noise", ("robot_speed",), "observe_robot_velocity"),
)

_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _mix(x: np.ndarray) -> np.ndarray:
    # SplitMix64's finaliser (Steele, Lea, Flood 2014), wrapping uint64 arithmetic.
    x = x + _GOLDEN
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


def sensor_normals(keys: np.ndarray, steps: np.ndarray, stream: int, size: int) -> np.ndarray:
    """Standard normals ``(B, size)``, truncated to ``[-3, 3]``, as a pure function of each
    copy's noise key, its step count and ``stream`` (one per sensor): a counter-based
    generator, so that an observation is the same however often it is computed, and a copy
    of the vector env sees the noise of a single env seeded alike. Hand-written because
    numpy's generators are sequential (one per copy, a Python loop per step); the mixer is
    SplitMix64's, the normals Box-Muller's. ``tests/test_scenarios.py`` checks the moments,
    the independence across steps, copies and streams, and a KS test against the normal."""
    pairs = (size + 1) // 2
    keys = np.asarray(keys, dtype=np.uint64)[:, None]
    steps = np.asarray(steps).astype(np.uint64)[:, None]
    j = np.arange(2 * pairs, dtype=np.uint64)[None, :]
    # An array, not a scalar: numpy warns of a scalar's (intended) wrap-around, not an array's.
    salt = np.array([stream], dtype=np.uint64) * _GOLDEN
    counter = _mix(_mix(keys ^ salt) + steps) + j * _M1
    bits = _mix(counter) >> np.uint64(11)
    u = (bits.astype(np.float64) + 0.5) * (1.0 / _KEY_BITS)  # (0, 1), 53 bits
    r = np.sqrt(-2.0 * np.log(u[:, :pairs]))
    angle = 2.0 * np.pi * u[:, pairs:]
    z = np.concatenate([r * np.cos(angle), r * np.sin(angle)], axis=1)[:, :size]
    return np.clip(z, -3.0, 3.0)


def scenario_table(indent: str = "") -> str:
    rows = []
    for name, knobs in SCENARIOS.items():
        values = ", ".join(f"``{k}={v!r}``" for k, v in knobs.items()) or "every knob neutral"
        if name == "hard":  # too long a cell to read: it is the union of the others
            values = "every knob of the five above"
        rows.append((f'``"{name}"``', _SCENARIO_TEXT[name], values))
    return docstring_table(("Scenario", "What fails", "Knobs"), rows, indent)


def knob_table(indent: str = "") -> str:
    rows = [(f"``{k.name}``", k.type, f"``{k.neutral!r}``", k.unit, k.meaning) for k in KNOBS]
    return docstring_table(("Knob", "Type", "Neutral", "Unit", "Meaning"), rows, indent)


# ---------------------------------------------------------------------------- docs
def _row(cells, widths) -> str:
    return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"


def docstring_table(header: tuple[str, ...], rows: list[tuple[str, ...]], indent: str = "") -> str:
    """A markdown table with padded columns, for the env docstrings (the result files have
    their writer in ``baselines.tables``, which the core cannot import). A ``|`` inside a
    cell is escaped, so that ``|v_o|`` cannot split the row."""
    header = tuple(c.replace("|", "\\|") for c in header)
    rows = [tuple(c.replace("|", "\\|") for c in r) for r in rows]
    widths = [max(len(header[k]), *(len(r[k]) for r in rows)) for k in range(len(header))]
    lines = [_row(header, widths), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    lines += [_row(r, widths) for r in rows]
    return "\n".join(indent + line for line in lines)


def _size_text(f: ObsField, role: str = "team") -> str:
    if role == "others":
        size = "``(N-1)*dim``"
    else:
        size = "``N*dim``" if f.per_robot and role == "team" else "``dim``"
    return size + (" each" if f.option and _int_option(f) else "")


def _int_option(f: ObsField) -> bool:
    from cotransport_env.config import TransportConfig

    default = {x.name: x.default for x in dataclasses.fields(TransportConfig)}[f.option]
    return not isinstance(default, bool)


def _layout_name(f: ObsField, name: str | None = None) -> str:
    name = f.name if name is None else name
    return f"``{name}_<j>``" if f.option and _int_option(f) else f"``{name}``"


def _with_options(observe_others: bool):
    """:func:`agent_fields` of :data:`OBSERVATION` with every option on (one block each)."""
    fields = tuple(dataclasses.replace(f, option=None) for f in OBSERVATION)
    return agent_fields(observe_others, fields)


def observation_table(indent: str = "") -> str:
    rows = [(_layout_name(f), _size_text(f), f.meaning, f.unit) for f in OBSERVATION]
    return docstring_table(("Slice (layout name)", "Size", "Observation", "Unit"), rows, indent)


def agent_observation_table(indent: str = "") -> str:
    rows = []
    options = {f.name: f for f in OBSERVATION if f.option}
    for name, f, role in _with_options(observe_others=True):
        if f.name in options:  # its name and size as declared (an int option: blocks)
            f = options[f.name]
            name = _layout_name(f, name)
        else:
            name = f"``{name}``"
        meaning = f.meaning
        if role == "own":
            meaning = meaning.replace(", robot by robot", "") + ", its own"
        elif role == "others":
            meaning = (
                meaning.replace("p_i", "p_j").replace(", robot by robot", "")
                + ", ``j = i+1, ..., i+N-1 mod N`` (only with ``observe_others=True``)"
            )
        rows.append((name, _size_text(f, role), meaning, f.unit))
    return docstring_table(("Slice (layout name)", "Size", "Observation", "Unit"), rows, indent)


def _wrap(text: str, indent: str, bullet: str = "") -> str:
    return textwrap.fill(
        text, 96, initial_indent=indent + bullet, subsequent_indent=indent + " " * len(bullet)
    )


def reward_list(indent: str = "") -> str:
    return "\n".join(_wrap(f"``{t.name}``: {t.formula};", indent, "- ") for t in REWARD_TERMS)


def info_list(indent: str = "") -> str:
    items = [f"``{f.name}`` ({f.meaning}; {f.unit})" for f in INFO_FIELDS]
    return _wrap(", ".join(items), indent)


def termination_table(indent: str = "") -> str:
    rows = [(f'``"{r.name}"``', r.rule) for r in TERMINATION_RULES]
    return docstring_table(("Reason", "Rule"), rows, indent)


def start_list(indent: str = "") -> str:
    return "\n".join(
        _wrap(f'``start="{s.name}"``: {s.description}.', indent, "- ") for s in STARTS.values()
    )


def fill_docstring(doc: str, indent: str = "    ") -> str:
    """Replace the markers ``{{OBSERVATION_TABLE}}``, ``{{AGENT_OBSERVATION_TABLE}}``,
    ``{{REWARD_TERMS}}``, ``{{INFO_KEYS}}``, ``{{TERMINATION_TABLE}}``, ``{{STARTS}}``,
    ``{{SCENARIO_TABLE}}`` and ``{{KNOB_TABLE}}`` in a
    docstring by the tables derived from this declaration (markers on their own line)."""
    makers = {
        "{{OBSERVATION_TABLE}}": observation_table,
        "{{AGENT_OBSERVATION_TABLE}}": agent_observation_table,
        "{{REWARD_TERMS}}": reward_list,
        "{{INFO_KEYS}}": info_list,
        "{{TERMINATION_TABLE}}": termination_table,
        "{{STARTS}}": start_list,
        "{{SCENARIO_TABLE}}": scenario_table,
        "{{KNOB_TABLE}}": knob_table,
    }
    for marker, make in makers.items():
        doc = doc.replace(indent + marker, make(indent))
    # Sizes inline (markers inside a line).
    for marker, text in (
        ("{{OBS_SIZE}}", _size_formula(agent=None)),
        ("{{AGENT_OBS_SIZE}}", _size_formula(agent=False)),
        ("{{AGENT_OBS_SIZE_OTHERS}}", _size_formula(agent=True)),
    ):
        doc = doc.replace(marker, text)
    return doc


def _size_formula(agent: bool | None) -> str:
    """The observation's length as a formula in ``N`` and ``dim``: the single-agent one
    (``agent=None``) or an agent's, without or with the other robots."""
    if agent is None:
        fields = active_fields(OBSERVATION)  # the options off
        robots = sum(f.per_robot for f in fields)
        vectors = sum(not f.per_robot for f in fields)
    else:
        fields = agent_fields(agent)
        robots = sum(role == "others" for _, _, role in fields)
        vectors = len(fields) - 2 * robots  # each block of others is N - 1 rows: N - 1 = N, -1
    n = f"{robots}*N" if robots > 1 else ("N" if robots else "")
    if agent:
        return f"({n}+{vectors})*dim" if n else f"{vectors}*dim"
    if not n:
        return f"{vectors}*dim"
    return f"{n}*dim + {vectors}*dim"


# ---------------------------------------------------------------------------- layouts
class ObsLayout(Layout):
    """Named slices of the single-agent observation (world frame, SI units), derived from
    :data:`OBSERVATION`: ``layout.robot_rel_pos``, ``layout.object_vel``, ... Per-robot
    blocks unpack as ``(..., N, dim)``.

    >>> lay = ObsLayout(n_robots=3, dim=2)
    >>> lay.names
    ('robot_rel_pos', 'object_vel', 'command_vel', 'command_acc', 'tracking_error')
    >>> lay.size, lay.object_vel
    (14, slice(6, 8, None))
    """

    def __init__(self, n_robots: int, dim: int, fields: tuple[ObsField, ...] | None = None):
        # The fields observed with the options off; a config's own: active_fields(.., cfg).
        fields = active_fields(OBSERVATION if fields is None else fields)
        super().__init__(
            n_robots,
            dim,
            tuple((f.name, f.size(n_robots, dim), n_robots if f.per_robot else 1) for f in fields),
        )


class AgentObsLayout(Layout):
    """Named slices of one agent's observation (robot ``i``) in the PettingZoo env, derived
    from :data:`OBSERVATION` by :func:`agent_fields`: its own row of each per-robot field,
    the per-agent constants, the team-wide fields, and with ``observe_others`` the other
    robots' rows (``others_rel_pos``, unpacked as ``(..., N - 1, dim)``).

    >>> AgentObsLayout(3, 2, observe_others=True).names[-2:]
    ('tracking_error', 'others_rel_pos')
    """

    def __init__(
        self,
        n_robots: int,
        dim: int,
        observe_others: bool = False,
        observation: tuple[ObsField, ...] | None = None,
        constants: tuple[ObsField, ...] | None = None,
    ):
        self.observe_others = bool(observe_others)
        self._observation = active_fields(OBSERVATION if observation is None else observation)
        self._constants = AGENT_CONSTANTS if constants is None else constants
        blocks = []
        for name, _, role in agent_fields(self.observe_others, self._observation, self._constants):
            rows = n_robots - 1 if role == "others" else 1
            blocks.append((name, rows * dim, rows if role == "others" else 1))
        super().__init__(n_robots, dim, tuple(blocks))

    def _key(self):
        return (*super()._key(), self.observe_others)

    @property
    def gather_index(self) -> np.ndarray:
        """``(N, size)`` read-only column indices into the global observation (row ``i`` for
        robot ``i``; the columns of the per-agent constants hold 0 and are overwritten)."""
        return _gather_index(
            self.n_robots, self.dim, self.observe_others, self._observation, self._constants
        )


# Keyed by the declaration too: a changed declaration gets layouts of its own.
@functools.lru_cache(maxsize=64)
def _gather_index(n_robots, dim, observe_others, observation, constants) -> np.ndarray:
    glob = ObsLayout(n_robots, dim, observation)
    lay = AgentObsLayout(n_robots, dim, observe_others, observation, constants)
    rows = np.arange(n_robots)[:, None]
    comp = np.arange(dim)
    # Robot i sees i+1, i+2, ... cyclically: "the k-th other" means the same relative
    # neighbour for every agent, which a shared policy needs.
    others = (rows + np.arange(1, n_robots)) % n_robots  # (N, N-1)
    idx = np.zeros((n_robots, lay.size), dtype=np.intp)
    for name, f, role in agent_fields(observe_others, observation, constants):
        if role == "constant":
            continue
        src, dst = getattr(glob, f.name), getattr(lay, name)
        if role == "own":
            idx[:, dst] = src.start + rows * dim + comp
        elif role == "shared":
            idx[:, dst] = np.arange(src.start, src.stop)
        elif role == "others":
            idx[:, dst] = (src.start + others[:, :, None] * dim + comp).reshape(n_robots, -1)
    idx.flags.writeable = False
    return idx


_SPEC_ENTRIES = {
    "observation": ObsField,
    "agent_constants": ObsField,
    "reward_terms": RewardTerm,
    "termination_rules": TerminationRule,
    "info_fields": InfoField,
    "episode_parameters": EpisodeParameter,
    "action_stages": ActionStage,
    "sensors": SensorNoise,
}


@dataclass(frozen=True, repr=False)
class TaskSpec:
    """The task as a value: what a sim observes, rewards, reports and when an episode ends,
    how it starts, and its scenarios. :data:`BUILTIN` is the package's; derive your own with
    :meth:`replace` (any entry) or :meth:`extend` (entries appended), and give it to a config
    or an env (``TransportConfig(task=spec)``, ``gymnasium.make("CoTransport-v1",
    task=spec)``). A sim reads its config's task once, when it is built, so a sim never mixes
    two and both backends of one sim agree; the compiled kernel implements the built-in task
    (:meth:`is_builtin`), any other runs the numpy reference.

    Each entry is a tuple in order (a layout's, a reward's sum, the reporting order of the
    rules); ``starts`` are ``(name, StartRule)`` pairs (a dict is taken too), ``scenarios``
    :class:`~cotransport_env.knobs.Scenario` values (or a dict of name to knob values). The
    knobs themselves (:attr:`knobs`) are config fields, the same for every task.

    >>> spec = BUILTIN.extend(reward_terms=(RewardTerm("reward_alive", "0.1", lambda c: None),))
    >>> [t.name for t in spec.reward_terms][-2:], spec.is_builtin(), BUILTIN.is_builtin()
    (['reward_termination', 'reward_alive'], False, True)
    """

    observation: tuple[ObsField, ...]
    agent_constants: tuple[ObsField, ...]
    reward_terms: tuple[RewardTerm, ...]
    termination_rules: tuple[TerminationRule, ...]
    info_fields: tuple[InfoField, ...]
    starts: tuple[tuple[str, StartRule], ...]
    episode_parameters: tuple[EpisodeParameter, ...]
    action_stages: tuple[ActionStage, ...]
    sensors: tuple[SensorNoise, ...]
    scenarios: tuple[Scenario, ...] = BUILTIN_SCENARIOS

    def __post_init__(self):
        set_ = object.__setattr__.__get__(self)
        for name, kind in _SPEC_ENTRIES.items():
            entries = getattr(self, name)
            if isinstance(entries, str | bytes) or not hasattr(entries, "__iter__"):
                raise TypeError(
                    f"TaskSpec.{name} must be a tuple of {kind.__name__}, got {entries!r}"
                )
            entries = tuple(entries)
            for e in entries:
                if not isinstance(e, kind):
                    raise TypeError(f"TaskSpec.{name} must hold {kind.__name__} entries, got {e!r}")
            _unique(name, [getattr(e, "name", getattr(e, "state", None)) for e in entries])
            set_(name, entries)
        starts = self.starts
        starts = tuple(starts.items() if isinstance(starts, dict) else starts)
        for pair in starts:
            if not (isinstance(pair, tuple) and len(pair) == 2 and isinstance(pair[1], StartRule)):
                raise TypeError(f"TaskSpec.starts must hold (name, StartRule) pairs, got {pair!r}")
        _unique("starts", [name for name, _ in starts])
        set_("starts", starts)
        scenarios = _as_scenarios(self.scenarios)
        for sc in scenarios:
            if not isinstance(sc, Scenario):
                raise TypeError(f"TaskSpec.scenarios must hold Scenario entries, got {sc!r}")
        _unique("scenarios", [sc.name for sc in scenarios])
        set_("scenarios", scenarios)
        names = [f.name for f in self.info_fields] + [t.name for t in self.reward_terms]
        _unique("info keys (info_fields and reward_terms)", names)

    def observed(self, cfg) -> tuple[ObsField, ...]:
        """The observation fields ``cfg`` observes, in layout order (:func:`active_fields`:
        the observation options' fields, expanded, where the config turns them on)."""
        return active_fields(self.observation, cfg)

    @property
    def reasons(self) -> tuple[str, ...]:
        """The termination rules' names, in reporting order."""
        return tuple(r.name for r in self.termination_rules)

    @property
    def knobs(self) -> tuple[Knob, ...]:
        """The scenario knobs (:data:`cotransport_env.knobs.KNOBS`): config fields, which a
        task's scenarios set."""
        return KNOBS

    @property
    def start_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.starts)

    def scenario_presets(self) -> dict[str, dict[str, Any]]:
        """The scenarios as ``{name: {knob: value}}`` (what the config resolves from)."""
        return {sc.name: sc.knobs for sc in self.scenarios}

    def replace(self, **changes) -> TaskSpec:
        """A copy with some entries replaced (``TypeError`` for an unknown name)."""
        unknown = sorted(set(changes) - set(_FIELDS))
        if unknown:
            raise TypeError(f"unknown TaskSpec entries {unknown}; the entries: {list(_FIELDS)}")
        return dataclasses.replace(self, **changes)

    def extend(self, **more) -> TaskSpec:
        """A copy with entries appended: ``extend(observation=(field,), reward_terms=(term,))``
        adds them at the end of each tuple; ``starts`` and ``scenarios`` take new names only
        (:meth:`replace` changes an existing one)."""
        unknown = sorted(set(more) - set(_FIELDS))
        if unknown:
            raise TypeError(f"unknown TaskSpec entries {unknown}; the entries: {list(_FIELDS)}")
        changes = {}
        for name, added in more.items():
            if name == "starts" and isinstance(added, dict):
                added = tuple(added.items())
            elif name == "scenarios":
                added = _as_scenarios(added)
            changes[name] = (*getattr(self, name), *added)
        return self.replace(**changes)

    def is_builtin(self) -> bool:
        """Whether the entries the compiled kernel implements are the built-in task's (every
        entry but the named scenarios, which only resolve config values)."""
        return self is _BUILTIN or (
            _BUILTIN is not None and self._kernel_key() == _BUILTIN._kernel_key()
        )

    def is_default(self) -> bool:
        """Whether this is :data:`BUILTIN`, scenarios included (a config given it compares
        and records as a config without a task)."""
        return self is _BUILTIN or self == _BUILTIN

    def _kernel_key(self) -> tuple:
        return tuple(getattr(self, f) for f in _FIELDS if f != "scenarios")

    def __repr__(self) -> str:
        if self.is_default():
            return "TaskSpec(<built-in>)"
        parts = []
        for name in _FIELDS:
            value = getattr(self, name)
            if _BUILTIN is not None and value == getattr(_BUILTIN, name):
                continue
            if name == "starts":
                names = [n for n, _ in value]
            else:
                names = [getattr(e, "name", getattr(e, "state", "?")) for e in value]
            parts.append(f"{name}={names}")
        return f"TaskSpec({', '.join(parts) or 'built-in entries'})"

    # A task's entries are code: only the built-in task pickles (as a reference to it).
    def __reduce__(self):
        if self.is_default():
            return (builtin, ())
        raise TypeError(
            "a TaskSpec other than the built-in one cannot be pickled: its entries are code "
            "(functions); build it again in the process that needs it"
        )

    def __copy__(self) -> TaskSpec:
        return self

    def __deepcopy__(self, memo) -> TaskSpec:
        return self  # frozen, and its entries are functions: a copy would be the same


def _as_scenarios(scenarios) -> tuple:
    """Scenarios as a tuple of :class:`Scenario`; a dict maps a name to a Scenario or to its
    knob values."""
    if isinstance(scenarios, dict):
        return tuple(
            v
            if isinstance(v, Scenario)
            else Scenario(k, _SCENARIO_TEXT.get(k, ""), tuple(v.items()))
            for k, v in scenarios.items()
        )
    return tuple(scenarios)


def _unique(what: str, names) -> None:
    seen, twice = set(), []
    for n in names:
        if n in seen:
            twice.append(n)
        seen.add(n)
    if twice:
        raise ValueError(f"TaskSpec {what}: names must be unique, got {sorted(set(twice))} twice")


_FIELDS = tuple(f.name for f in dataclasses.fields(TaskSpec))

#: The name it had before the task was a value (``task.Declaration``).
Declaration = TaskSpec

_BUILTIN = None


def current() -> TaskSpec:
    """The task as this module's tuples say now (:data:`BUILTIN` unless they were changed;
    what a sim uses when its config has no ``task``: the module-global path, kept for code
    that changes the tuples, see :func:`of`)."""
    b = _BUILTIN
    if b is not None and (
        OBSERVATION is b.observation
        and AGENT_CONSTANTS is b.agent_constants
        and REWARD_TERMS is b.reward_terms
        and TERMINATION_RULES is b.termination_rules
        and INFO_FIELDS is b.info_fields
        and EPISODE_PARAMETERS is b.episode_parameters
        and ACTION_STAGES is b.action_stages
        and SENSORS is b.sensors
        and tuple(STARTS.items()) == b.starts
    ):
        return b  # unchanged (the common case: no TaskSpec to build and check)
    return TaskSpec(
        OBSERVATION,
        AGENT_CONSTANTS,
        REWARD_TERMS,
        TERMINATION_RULES,
        INFO_FIELDS,
        tuple(STARTS.items()),
        EPISODE_PARAMETERS,
        ACTION_STAGES,
        SENSORS,
    )


_BUILTIN = current()
#: The built-in task: what every env runs unless it is given another ``task``.
BUILTIN: TaskSpec = _BUILTIN


def builtin() -> TaskSpec:
    """The task this module defines (:data:`BUILTIN`)."""
    return _BUILTIN


def is_builtin() -> bool:
    """Whether the module's tuples still declare the built-in task (the compiled kernel
    implements exactly that one; any change runs the numpy reference)."""
    return current().is_builtin()


def of(config) -> TaskSpec:
    """The task of ``config``: its ``task``, or with ``task=None`` the built-in task, read
    from this module's tuples (:func:`current`). Changing those tuples (the old way to extend
    the task, with ``monkeypatch.setattr``) still reaches every sim built afterwards from a
    config without a task, with a ``PendingDeprecationWarning``: give a task value instead."""
    spec = getattr(config, "task", None)
    if spec is not None:
        return spec
    spec = current()
    if not spec.is_default():
        warnings.warn(
            "the module-global tuples of cotransport_env.task were changed: give the task as "
            "a value instead, TransportConfig(task=task.BUILTIN.extend(...)) or "
            "gymnasium.make('CoTransport-v1', task=...)",
            PendingDeprecationWarning,
            stacklevel=3,
        )
    return spec
