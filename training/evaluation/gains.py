"""The tuned QP gains files: where the checked-in ones live and the one reader.

``training.gain_search`` writes them (its whole result: ``control_dt``, ``scenario``,
``velocity_gain``, ``position_gain``, the search table); ``training.compare`` (the tuned
baseline's row) and ``training.train_ppo`` (the residual mode's base controller) read them with
:func:`read_gains`, the checked-in ``training/configs/tuned_gains*.json``
(:func:`tuned_gains_path`, one file per control period and scenario) unless a file is given.
"""

from __future__ import annotations

from pathlib import Path

from training import CONFIG_DIR
from training.cli import finite_number, read_json_object

__all__ = ["DEFAULT_CONTROL_DT", "DEFAULT_SCENARIO", "GAIN_KEYS", "read_gains", "tuned_gains_path"]

#: The gains a file must hold (``QPController`` keywords).
GAIN_KEYS = ("velocity_gain", "position_gain")
#: The control period of ``tuned_gains.json`` (other periods: ``tuned_gains_dt<dt>.json``),
#: and the one :func:`read_gains` assumes when given none.
DEFAULT_CONTROL_DT = 0.05
#: The scenario of the files without a scenario in their name (the nominal task).
DEFAULT_SCENARIO = "nominal"


def _check_scenario(scenario: str) -> str:
    from cotransport_env.task import SCENARIO_NAMES

    if scenario not in SCENARIO_NAMES:
        raise ValueError(f"scenario must be one of {SCENARIO_NAMES}, got {scenario!r}")
    return scenario


def _kind(predictor: bool, failover: bool) -> tuple[str, str, str]:
    """The file-name part, the ``gain_search`` flag and the words of a gains kind."""
    if predictor and failover:
        raise ValueError("gains are of one kind: predictor or failover, not both")
    if predictor:
        return "_predictor", " --predictor", "the predictor QP's"
    if failover:
        return "_failover", " --failover", "the failover QP's"
    return "", "", "the plain QP's"


def tuned_gains_path(
    control_dt: float, scenario: str = DEFAULT_SCENARIO, predictor: bool = False,
    failover: bool = False,
) -> Path:  # fmt: skip
    """Where the checked-in tuned gains for ``control_dt`` and ``scenario`` live
    (``training/configs/``): ``tuned_gains[_<scenario>][_dt<dt>].json``, the scenario part
    left out for the nominal task and the period part for :data:`DEFAULT_CONTROL_DT`;
    ``predictor=True``: the predictor QP's (``tuned_gains_predictor_<scenario>...``, a
    scenario with an action delay); ``failover=True``: the failover QP's
    (``tuned_gains_failover_<scenario>...``, a scenario with robot failures). ``ValueError``
    for an unknown scenario, and for both kinds at once.

    >>> tuned_gains_path(0.05).name, tuned_gains_path(0.01).name
    ('tuned_gains.json', 'tuned_gains_dt0.01.json')
    >>> tuned_gains_path(0.05, "noisy").name, tuned_gains_path(0.01, "noisy").name
    ('tuned_gains_noisy.json', 'tuned_gains_noisy_dt0.01.json')
    >>> tuned_gains_path(0.05, "delayed", predictor=True).name
    'tuned_gains_predictor_delayed.json'
    >>> tuned_gains_path(0.05, "failure", failover=True).name
    'tuned_gains_failover_failure.json'
    """
    name = f"tuned_gains{_kind(predictor, failover)[0]}"
    if _check_scenario(scenario) != DEFAULT_SCENARIO:
        name += f"_{scenario}"
    if control_dt != DEFAULT_CONTROL_DT:
        name += f"_dt{control_dt:g}"
    return CONFIG_DIR / f"{name}.json"


def read_gains(
    path: Path | None,
    control_dt: float | None = None,
    scenario: str = DEFAULT_SCENARIO,
    predictor: bool = False,
    failover: bool = False,
) -> dict[str, float]:
    """``velocity_gain``/``position_gain`` from a gains JSON ``path`` (``None``: the checked-in
    tuned gains for ``control_dt``, default :data:`DEFAULT_CONTROL_DT`, and ``scenario``), as
    floats.

    ``ValueError`` naming the file for a missing file (for the checked-in one: the command
    that makes it), a file that is not a JSON object, a missing key or one that is not a
    number > 0, when ``control_dt`` is given, a file that records another ``control_dt``, and
    a file tuned for another ``scenario`` than the one given: the ``scenario`` it records,
    or, without one, ``"nominal"`` if it is a result of ``gain_search`` (it records a
    ``control_dt``: written before there were scenarios). A file of bare gains (neither key)
    is taken as it is, for any period and scenario. ``predictor=True``: the gains of the
    predictor QP (:class:`baselines.predictor.PredictorQPController`, written by
    ``gain_search --predictor``), with its assumed ``delay`` (an int); a file of one kind
    read as another is refused. ``failover=True``: the gains of the failover QP
    (:class:`baselines.failover.FailoverQPController`, ``gain_search --failover``), returned
    with ``"failover": True`` (what tells a residual run's base, like the predictor's
    ``delay``).

    >>> sorted(read_gains(None, 0.05))  # the checked-in training/configs/tuned_gains.json
    ['position_gain', 'velocity_gain']
    >>> read_gains(None, 0.03)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ValueError: no tuned gains for control_dt=0.03, scenario nominal (.../tuned_gains_dt0.03.json is missing); ...
    """
    dt = DEFAULT_CONTROL_DT if control_dt is None else control_dt
    _check_scenario(scenario)
    part, flag, _ = _kind(predictor, failover)
    if path is None:
        path = tuned_gains_path(dt, scenario, predictor, failover)
        if not path.is_file():
            raise ValueError(
                f"no tuned{part.replace('_', ' ')} gains for control_dt={dt:g}, "
                f"scenario {scenario} ({path} is missing); make them with `python -m "
                f"training.gain_search --scenario {scenario} --control-dt {dt:g}{flag} "
                "--write-configs` or pass --gains FILE"
            )
        what = "tuned gains"
    else:
        what = "--gains"
    data = read_json_object(Path(path), what)
    gains = {}
    for key in GAIN_KEYS:
        if key not in data:
            raise ValueError(f"{what}: {path} has no {key!r}")
        gains[key] = finite_number(f"{what} {key} in {path}", data[key], 0, low_open=True)
    if control_dt is not None and "control_dt" in data:
        tuned = finite_number(f"{what} control_dt in {path}", data["control_dt"], 0, low_open=True)
        if abs(tuned - control_dt) > 1e-12 * max(1.0, control_dt):
            raise ValueError(
                f"{what}: {path} holds gains tuned for control_dt={tuned:g}, this run uses "
                f"control_dt={control_dt:g}"
            )
    for key in ("predictor", "failover"):
        if not isinstance(data.get(key, False), bool):
            raise ValueError(f"{what}: {path} has {key}={data[key]!r}; expected true or false")
    held = (data.get("predictor", False), data.get("failover", False))
    if held != (predictor, failover):
        try:
            holds = _kind(*held)[2]
        except ValueError:
            holds = "both the predictor QP's and the failover QP's"
        raise ValueError(
            f"{what}: {path} holds {holds} gains, {_kind(predictor, failover)[2]} were asked for"
        )
    if failover:
        gains["failover"] = True
    if predictor:
        delay = data.get("delay")
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
            raise ValueError(f"{what}: {path} has no 'delay' (an int >= 0, control steps)")
        gains["delay"] = delay
    tuned_for = data.get("scenario", DEFAULT_SCENARIO if "control_dt" in data else None)
    if tuned_for is not None and tuned_for != scenario:
        raise ValueError(
            f"{what}: {path} holds gains tuned for scenario {tuned_for!r}, this run uses "
            f"scenario {scenario!r} (tune them with `python -m training.gain_search --scenario "
            f"{scenario} --control-dt {dt:g}`)"
        )
    return gains
