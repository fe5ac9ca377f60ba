"""The scenario knobs: where the model-based baseline's assumptions fail, as values.

A knob is a :class:`~cotransport_env.config.TransportConfig` field whose neutral value is the
nominal task (the paper's model). The knobs are grouped in :class:`ScenarioKnobs`, one field
each, and every field carries its :class:`Knob`: the neutral value, the documentation, and the
validator that checks and normalises a value (:class:`Flag`, :class:`Amount`, :class:`Span`,
:class:`IntSpan`). A scenario (:data:`SCENARIOS`) is a named set of knob values on top of the
neutral ones. What a knob *does* (the hidden episode parameters it draws, the action stages,
the sensors) is the task's (:mod:`cotransport_env.task`); this module is pure data and imports
nothing of the package, so that the config can use it without importing the task.

>>> ScenarioKnobs.of_scenario("delayed").action_delay
(1, 2)
>>> ScenarioKnobs(action_delay=(1, 1)).is_nominal
False
>>> ScenarioKnobs(position_noise=-1.0)
Traceback (most recent call last):
...
ValueError: position_noise must be a finite number >= 0, got -1.0
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "BUILTIN_SCENARIOS",
    "KNOBS",
    "MAX_ACTION_DELAY",
    "MAX_MAGNITUDE",
    "SCENARIOS",
    "SCENARIO_NAMES",
    "SCENARIO_TEXT",
    "Amount",
    "Flag",
    "IntSpan",
    "Knob",
    "Scenario",
    "ScenarioKnobs",
    "Span",
    "knob_values",
    "non_negative",
    "positive",
]

# Lengths, speeds, gains and times above this are refused: their squares and products with
# the episode length must stay finite floats (1e200 m/s overflowed mid-episode).
MAX_MAGNITUDE = 1e9
# The action delay line holds this many past actions per copy at most.
MAX_ACTION_DELAY = 1000


# ---------------------------------------------------------------------------- numbers
def _number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    return float(value)


def positive(name: str, value) -> float:
    """``value`` as a float if it is a finite real number > 0; else ``TypeError``/``ValueError``
    naming ``name`` (booleans and strings are not numbers here)."""
    value = _number(name, value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def non_negative(name: str, value) -> float:
    """``value`` as a float if it is a finite real number >= 0; else ``TypeError``/``ValueError``
    naming ``name``."""
    value = _number(name, value)
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return value


def bounded(name: str, value: float) -> float:
    """``value`` if it is at most :data:`MAX_MAGNITUDE`, else ``ValueError`` naming ``name``."""
    if value > MAX_MAGNITUDE:
        raise ValueError(f"{name} must be <= {MAX_MAGNITUDE:g}, got {value!r}")
    return value


# ---------------------------------------------------------------------------- validators
# Each validator is called as ``check(name, value)`` and returns the value normalised (a bool,
# a float, a pair of floats or ints), or raises TypeError (wrong kind) or ValueError (bad
# value) naming the knob and what it must be. Frozen dataclasses, not closures: a knob
# compares, prints and pickles as data.
@dataclass(frozen=True)
class Flag:
    """A bool (numpy's too)."""

    def __call__(self, name: str, value) -> bool:
        if not isinstance(value, bool | np.bool_):
            raise TypeError(f"{name} must be a bool, got {type(value).__name__}")
        return bool(value)


@dataclass(frozen=True)
class Amount:
    """A finite float ``>= 0`` (``> 0`` with ``positive``), at most :data:`MAX_MAGNITUDE`."""

    positive: bool = False

    def __call__(self, name: str, value) -> float:
        value = bounded(name, non_negative(name, value))
        if self.positive and value == 0.0:
            raise ValueError(f"{name} must be > 0, got 0.0")
        return value


def _pair(name: str, value) -> tuple:
    # An ordered pair only: a set's order is arbitrary, a dict unpacks its keys, a string its
    # characters.
    if not isinstance(value, tuple | list | np.ndarray):
        raise ValueError(f"{name} must be a pair (lo, hi) as a tuple or list, got {value!r}")
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (lo, hi), got {value!r}") from None
    return lo, hi


@dataclass(frozen=True)
class Span:
    """A pair of floats ``(lo, hi)`` with ``0 < lo <= hi`` (``0 <= lo`` with ``zero_ok``),
    ``hi <= at_most`` where given (``why`` says why in the message), ``hi <= max_ratio * lo``
    where given."""

    zero_ok: bool = False
    at_most: float | None = None
    why: str = ""
    max_ratio: float | None = None

    def __call__(self, name: str, value) -> tuple[float, float]:
        lo, hi = _pair(name, value)
        lo, hi = non_negative(name, lo), non_negative(name, hi)
        if not lo <= hi:
            raise ValueError(f"{name} must be (lo, hi) with lo <= hi, got {value!r}")
        if not self.zero_ok and lo == 0.0:
            raise ValueError(f"{name} must be (lo, hi) with 0 < lo <= hi, got {value!r}")
        if self.at_most is not None and hi > self.at_most:
            low = "0 <= lo" if self.zero_ok else "0 < lo"
            raise ValueError(
                f"{name} must be (lo, hi) with {low} <= hi <= {self.at_most:g} ({self.why}), "
                f"got {value!r}"
            )
        if self.max_ratio is not None and hi > self.max_ratio * lo:
            decades = round(math.log10(self.max_ratio))
            raise ValueError(
                f"{name} must span at most {_DECADES.get(decades, decades)} decades "
                f"(hi <= {self.max_ratio:g} lo), got {value!r}"
            )
        return bounded(name, lo), bounded(name, hi)


_DECADES = {6: "six"}


@dataclass(frozen=True)
class IntSpan:
    """A pair of ints ``(lo, hi)`` with ``0 <= lo <= hi`` (``hi <= at_most`` where given)."""

    at_most: int | None = None
    unit: str = ""

    def __call__(self, name: str, value) -> tuple[int, int]:
        lo, hi = _pair(name, value)
        for x in (lo, hi):
            if isinstance(x, bool) or not isinstance(x, int | np.integer):
                raise TypeError(f"{name} must be a pair of ints, got {value!r}")
        lo, hi = int(lo), int(hi)
        if not 0 <= lo <= hi:
            raise ValueError(f"{name} must be (lo, hi) with 0 <= lo <= hi, got {value!r}")
        if self.at_most is not None and hi > self.at_most:
            raise ValueError(f"{name} must be <= {self.at_most} {self.unit}, got {value!r}")
        return lo, hi


# ---------------------------------------------------------------------------- knobs
@dataclass(frozen=True)
class Knob:
    """One scenario knob: a :class:`~cotransport_env.config.TransportConfig` field (and a
    field of :class:`ScenarioKnobs`) whose ``neutral`` value is the nominal task; ``check``
    validates and normalises a value (``check(name, value)``), ``type``/``unit``/``meaning``
    document it (the env docstrings' Knobs table)."""

    name: str
    neutral: Any
    type: str
    unit: str
    meaning: str
    check: Any = None

    def validate(self, value):
        """``value`` normalised, or ``TypeError``/``ValueError`` naming this knob (a knob
        without a ``check`` takes any value as it is)."""
        return value if self.check is None else self.check(self.name, value)


def _knob(neutral, check, type_: str, unit: str, meaning: str):
    # The Knob's name is the field's: filled in below, when the class exists.
    return dataclasses.field(
        default=neutral, metadata={"knob": Knob("", neutral, type_, unit, meaning, check)}
    )


@dataclass(frozen=True)
class ScenarioKnobs:
    """Every scenario knob, validated by its own :class:`Knob` (the field's metadata); the
    defaults are the neutral values (the nominal task). :attr:`TransportConfig.knobs
    <cotransport_env.config.TransportConfig>` is the config's, and every field is also a
    keyword of the config. A new knob is one field here and one keyword of the config
    (``tests/test_scenarios.py`` holds the two lists equal)."""

    # fmt: off
    contact_gain_scale: tuple = _knob(
        (1.0, 1.0), Span(max_ratio=1e6), "(lo, hi)", "-",
        "per episode, the contact gain is ``contact_gain`` times a log-uniform draw from "
        "``[lo, hi]`` (hidden; controllers are given ``contact_gain``)",
    )
    speed_limit_scale: tuple = _knob(
        (1.0, 1.0), Span(at_most=1.0, why="a fraction of max_robot_speed, which scales the action"),
        "(lo, hi)", "-",
        "per episode and robot, the robot's speed is its action times ``max_robot_speed`` "
        "times a uniform draw from ``[lo, hi]`` (``hi <= 1``; hidden)",
    )
    position_noise: float = _knob(
        0.0, Amount(), "float", "m",
        "standard deviation of the Gaussian noise (truncated at 3 sigma) on each observed "
        "robot position, independent per step and component",
    )
    velocity_noise: float = _knob(
        0.0, Amount(), "float", "m/s",
        "the same on the observed object velocity (also in ``tracking_error``)",
    )
    action_delay: tuple = _knob(
        (0, 0), IntSpan(at_most=MAX_ACTION_DELAY, unit="steps"), "(lo, hi) int", "steps",
        "per episode, actions take effect this many control steps late (uniform integer "
        "draw; robots hold still until the first action arrives)",
    )
    object_drag: float = _knob(
        0.0, Amount(), "float", "1/s", "linear drag on the object, ``dv_o/dt += -object_drag v_o``",
    )
    disturbance_force: float = _knob(
        0.0, Amount(), "float", "m/s^2",
        "external force on the object (per unit mass): per axis ``A_k sin(2 pi t / "
        "disturbance_period + phi_k)`` with ``A_k`` uniform in ``[-F, F]`` and ``phi_k`` "
        "uniform per episode (hidden)",
    )
    disturbance_period: float = _knob(
        10.0, Amount(positive=True), "float", "s", "period of the external force",
    )
    robot_failure: bool = _knob(
        False, Flag(), "bool", "-",
        "per episode one robot (uniform) stops responding and holds zero velocity from a "
        "time drawn uniformly from ``failure_window`` on (hidden)",
    )
    failure_window: tuple = _knob(
        (0.25, 0.75), Span(zero_ok=True, at_most=1.0, why="fractions of the episode"),
        "(lo, hi)", "episode",
        "when the robot fails, as fractions of the episode (``0 <= lo <= hi <= 1``)",
    )
    # fmt: on

    def __post_init__(self):
        for knob in KNOBS:
            object.__setattr__(self, knob.name, knob.validate(getattr(self, knob.name)))

    @property
    def is_nominal(self) -> bool:
        """Whether every knob is neutral: the paper's model exactly."""
        return all(getattr(self, k.name) == k.neutral for k in KNOBS)

    def to_dict(self) -> dict[str, Any]:
        return {k.name: getattr(self, k.name) for k in KNOBS}

    @classmethod
    def of_scenario(
        cls, scenario: str, scenarios: Mapping[str, Mapping[str, Any]] | None = None, **given
    ) -> ScenarioKnobs:
        """The knobs of ``scenario`` (a name of ``scenarios``, default :data:`SCENARIOS`),
        with the ``given`` ones (not ``None``) on top."""
        values = knob_values(scenario, scenarios)
        values.update({k: v for k, v in given.items() if v is not None})
        return cls(**values)


KNOBS: tuple[Knob, ...] = tuple(
    dataclasses.replace(f.metadata["knob"], name=f.name) for f in dataclasses.fields(ScenarioKnobs)
)

_HARD = {
    "contact_gain_scale": (0.5, 2.0),
    "speed_limit_scale": (0.6, 1.0),
    "position_noise": 0.02,
    "velocity_noise": 0.03,
    "action_delay": (1, 2),
    "object_drag": 0.5,
    "disturbance_force": 0.5,
    "robot_failure": True,
}

#: The named scenarios (``scenario=`` of the config): knob values on top of the neutral ones.
#: Noise: 0.02 m is 2.5% of the contact distance ``D + D_o`` = 0.8 m; 0.03 m/s is 3% of the
#: command speeds of the default circle family (about 1 m/s).
SCENARIOS: dict[str, dict[str, Any]] = {
    "nominal": {},
    "mismatch": {k: _HARD[k] for k in ("contact_gain_scale", "speed_limit_scale")},
    "noisy": {k: _HARD[k] for k in ("position_noise", "velocity_noise")},
    "delayed": {"action_delay": _HARD["action_delay"]},
    "disturbed": {k: _HARD[k] for k in ("object_drag", "disturbance_force")},
    "failure": {"robot_failure": True},
    "hard": dict(_HARD),
}
SCENARIO_NAMES: tuple[str, ...] = tuple(SCENARIOS)
#: What fails in each scenario (the env docstrings' Scenarios table).
SCENARIO_TEXT: dict[str, str] = {
    "nominal": "the paper's model exactly (every knob neutral)",
    "mismatch": "unknown contact stiffness and robot speed limits",
    "noisy": "noisy position and velocity sensing",
    "delayed": "actions act 1-2 control steps late",
    "disturbed": "drag and a slowly varying external force on the object",
    "failure": "one robot stops responding mid-episode",
    "hard": "all of the above at once",
}


def knob_values(
    scenario: str, scenarios: Mapping[str, Mapping[str, Any]] | None = None
) -> dict[str, Any]:
    """Every knob's value in ``scenario`` (neutral unless the scenario sets it), from
    ``scenarios`` (default :data:`SCENARIOS`).

    >>> knob_values("delayed")["action_delay"], knob_values("delayed")["object_drag"]
    ((1, 2), 0.0)
    """
    scenarios = SCENARIOS if scenarios is None else scenarios
    if not isinstance(scenario, str) or scenario not in scenarios:
        raise ValueError(f"scenario must be one of {tuple(scenarios)}, got {scenario!r}")
    return {k.name: scenarios[scenario].get(k.name, k.neutral) for k in KNOBS}


@dataclass(frozen=True)
class Scenario:
    """A named scenario of a task (:attr:`cotransport_env.task.TaskSpec.scenarios`): knob
    values on top of the neutral ones (``values``: ``(knob, value)`` pairs, checked by the
    knobs' validators), and what fails in it."""

    name: str
    description: str
    values: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a scenario's name must be a non-empty str, got {self.name!r}")
        values = dict(self.values.items() if isinstance(self.values, Mapping) else self.values)
        known = {k.name: k for k in KNOBS}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(
                f"scenario {self.name!r} sets unknown knob(s) {unknown}; the knobs: {list(known)}"
            )
        checked = tuple((k, known[k].validate(v)) for k, v in values.items())
        object.__setattr__(self, "values", checked)

    @property
    def knobs(self) -> dict[str, Any]:
        """The knob values this scenario sets (the others are neutral)."""
        return dict(self.values)


#: The built-in scenarios as :class:`Scenario` values, in :data:`SCENARIOS` order.
BUILTIN_SCENARIOS: tuple[Scenario, ...] = tuple(
    Scenario(name, SCENARIO_TEXT[name], tuple(knobs.items())) for name, knobs in SCENARIOS.items()
)
