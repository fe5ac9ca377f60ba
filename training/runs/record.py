"""The run record, ``args.json``: written through :func:`make_record` and :func:`write_record`,
read through :func:`read_record` and :func:`record_config` (the format is described in
:mod:`training.runs`)."""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Iterable
from pathlib import Path

from training.runs.files import atomic_write_json

FORMAT_VERSION = 1
TAGS = ("best", "final")
RECORD_NAME = "args.json"
# The key of the stamp that ties policy_<tag>.npz to its normalization_<tag>.npz.
STAMP_KEY = "export_stamp"
# Runs written before format 1 (no "format_version") were all trained on this env.
OLD_FORMAT_ENV_ID = "CoTransport-v0"
MODES = ("single", "multi", "residual", "mappo", "recurrent")
#: The modes whose policy acts per agent (one row per robot, on the PettingZoo observation).
PER_AGENT_MODES = ("multi", "mappo")
#: The modes whose policy carries a hidden state from step to step (an LSTM: the
#: :data:`LSTM_POLICY` architecture); every other mode's policy is feed-forward.
RECURRENT_MODES = ("recurrent",)
# The architecture this loader can run: what training/configs/*.json train.
SUPPORTED_ACTIVATIONS = {"Tanh": "tanh"}
#: The second architecture (``MlpActor``'s ``policy`` key): an MLP whose output is split into
#: a location and a scale (softplus), squashed by a tanh onto the action bounds; what
#: BenchMARL/TorchRL train (``NormalParamExtractor`` + ``TanhNormal``).
TANH_NORMAL_POLICY = "TanhNormalMlp"
#: Its hidden activations (numpy functions by name).
TANH_NORMAL_ACTIVATIONS = ("tanh", "relu")
#: The third architecture: SAC's actor (stable-baselines3's): an MLP whose last hidden layer
#: feeds two linear heads, the mean ``mu`` and ``log_std`` (stored stacked as one ``(2m, h)``
#: output layer), ``std = exp(clip(log_std, log_std_min, log_std_max))``, the action
#: ``mid + half * tanh(u)`` on the bounds.
SQUASHED_GAUSSIAN_POLICY = "SquashedGaussianMlp"
#: The fourth: sb3-contrib's ``MlpLstmPolicy`` (``RecurrentPPO``): LSTM layers on
#: the normalised observation, then an ``MlpPolicy`` head on the last layer's hidden state.
#: Its files hold ``lstm_<k>_*`` arrays, which readers before it refuse (unknown members, and
#: an architecture ``policy`` they do not run).
LSTM_POLICY = "MlpLstmPolicy"
REQUIRED_RECORD_KEYS = (
    "format_version",
    "env_id",
    "mode",
    "env_config",
    "observe_others",
    "gains",
    "residual_scale",
    "obs_size",
    "action_size",
)


# --------------------------------------------------------------------------- record
def current_env_id() -> str:
    """The id of the env this version of the package registers (``cotransport_env.ENV_ID``)."""
    import cotransport_env

    return getattr(cotransport_env, "ENV_ID", "CoTransport-v1")


def expected_sizes(config, mode: str, observe_others: bool = False) -> tuple[int, int]:
    """``(obs_size, action_size)`` of one policy row for ``mode`` on ``config``: the
    single-agent observation and action, or one agent's in multi and mappo modes (for mappo
    the actor's input; the critic's rows also hold the global state).

    >>> from cotransport_env import TransportConfig
    >>> expected_sizes(TransportConfig(), "single"), expected_sizes(TransportConfig(), "multi")
    ((14, 6), (12, 2))
    """
    from cotransport_env import task
    from cotransport_env.pettingzoo_env import AgentObsLayout
    from cotransport_env.sim import ObsLayout

    fields = task.of(config).observed(config)  # with the config's observation options
    if mode in PER_AGENT_MODES:
        lay = AgentObsLayout(config.n_robots, config.dim, bool(observe_others), fields)
        return lay.size, config.dim
    return ObsLayout(config.n_robots, config.dim, fields).size, config.n_robots * config.dim


def make_record(
    *,
    mode: str,
    config,
    args: dict | None = None,
    hyperparameters: dict | None = None,
    gains: dict | None = None,
    observe_others: bool = False,
    residual_scale: float | None = None,
    env_id: str | None = None,
    label: str,
    group_name: str,
    seeds_used: list,
    **extra,
) -> dict:
    """The run record (module docstring) of a run trained in ``mode`` on ``config`` (a
    ``TransportConfig``). ``args`` may hold ``Path`` values (written as strings); ``env_id``
    defaults to the current env's. ``gains`` and ``residual_scale`` are required in residual
    mode and dropped (``null``) otherwise, ``observe_others`` counts only in multi mode.
    ``label`` is the run's row label in a comparison (``compare`` shows it as it is, with what
    differs from the suite) and ``group_name`` the folder name of its seed group in the
    shipped layout (``training/models/<preset>/<group_name>/seed<k>``). ``seeds_used``: the
    episode seeds the run trained, evaluated or selected its policy on, as ``[start, stop)``
    ranges (a comparison refuses a suite that reaches into them). ``extra`` keys are added as
    they are (JSON data)."""
    import cotransport_env

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode == "residual":
        if gains is None or residual_scale is None:
            raise ValueError("a residual run's record needs its gains and residual_scale")
        delay = gains.get("delay")  # the QP + predictor's base (training.policies.residual_base)
        failover = gains.get("failover", False)  # the QP + failover's base
        gains = {k: float(gains[k]) for k in ("velocity_gain", "position_gain")}
        if delay is not None:
            gains["delay"] = int(delay)
        if failover:
            gains["failover"] = True
        residual_scale = float(residual_scale)
    else:
        gains, residual_scale = None, None
    observe_others = bool(observe_others) and mode in PER_AGENT_MODES
    obs_size, action_size = expected_sizes(config, mode, observe_others)
    record = {
        "format_version": FORMAT_VERSION,
        "env_id": env_id or current_env_id(),
        "mode": mode,
        "env_config": config.to_record(),
        "observe_others": observe_others,
        "gains": gains,
        "residual_scale": residual_scale,
        "obs_size": obs_size,
        "action_size": action_size,
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in (args or {}).items()},
        "hyperparameters": dict(hyperparameters or {}),
        "package_version": cotransport_env.__version__,
        "label": _check_text(label, "label"),
        "group_name": _check_text(group_name, "group_name"),
        "seeds_used": _check_ranges(seeds_used, "seeds_used"),
        **extra,
    }
    json.dumps(record, allow_nan=False)  # JSON data only, or TypeError/ValueError here
    return record


def write_record(out_dir: str | Path, record: dict) -> Path:
    """Write ``record`` (from :func:`make_record`) as ``out_dir/args.json``, atomically.
    The record is checked first: a record :func:`read_record` would refuse is not written."""
    path = Path(out_dir) / RECORD_NAME
    _check_record(record, path)
    atomic_write_json(path, record)
    return path


def read_record(run_dir: str | Path) -> dict:
    """The run record of ``run_dir``; ``ValueError`` naming the file if it is missing, not
    JSON, an older format or incomplete."""
    record, path = read_record_json(run_dir)
    _check_record(record, path)
    return record


def read_record_json(run_dir: str | Path) -> tuple[dict, Path]:
    """The JSON object in ``run_dir/args.json`` and that file's path, of any format (an old
    one included: ``training.convert_run`` reads those); ``ValueError`` naming the folder or
    the file if either is missing, or the file is not JSON or not a JSON object."""
    run_dir = Path(run_dir)
    path = run_dir / RECORD_NAME
    if not run_dir.is_dir():
        raise ValueError(f"{run_dir} is not a training run folder (no such folder)")
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a training run folder ({path} is missing)")
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON (corrupted run record?): {exc}") from None
    if not isinstance(record, dict):
        raise ValueError(f"{path}: a run record must be a JSON object, got {type(record).__name__}")
    return record, path


def _check_record(record, path: Path) -> None:
    if not isinstance(record, dict):
        raise ValueError(f"{path}: a run record must be a JSON object, got {type(record).__name__}")
    if "format_version" not in record:
        raise ValueError(
            f"{path} is a run record of the old format (no format_version; its model is a "
            f"stable-baselines3 zip and pickles, which are code). Convert the run, if you trust "
            f"its files, with: python -m training.convert_run {path.parent}"
        )
    if record["format_version"] != FORMAT_VERSION:
        raise ValueError(
            f"{path}: run record format_version {record['format_version']!r}; this version of "
            f"the package reads format {FORMAT_VERSION}"
        )
    missing = [k for k in REQUIRED_RECORD_KEYS if k not in record]
    if missing:
        raise ValueError(f"{path}: run record lacks {missing}")
    if record["mode"] not in MODES:
        raise ValueError(f"{path}: mode must be one of {MODES}, got {record['mode']!r}")
    if not isinstance(record["env_id"], str):
        raise ValueError(f"{path}: env_id must be a string, got {record['env_id']!r}")
    for key in ("obs_size", "action_size"):
        value = record[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{path}: {key} must be an int >= 1, got {value!r}")
    if not isinstance(record["observe_others"], bool):
        raise ValueError(f"{path}: observe_others must be true or false")
    if record["mode"] == "residual":
        gains = record["gains"]
        plain = {"velocity_gain", "position_gain"}
        if not (
            isinstance(gains, dict)
            and set(gains) in (plain, plain | {"delay"}, plain | {"failover"})
            and all(is_finite_number(gains[k]) for k in plain)
            and (
                "delay" not in gains
                or (
                    isinstance(gains["delay"], int)
                    and not isinstance(gains["delay"], bool)
                    and 0 <= gains["delay"] <= record["env_config"].get("observe_last_actions", 0)
                )
            )
            and (
                "failover" not in gains
                or (
                    gains["failover"] is True
                    and record["env_config"].get("observe_robot_velocity") is True
                    and record["env_config"].get("dim") == 2
                )
            )
        ):
            raise ValueError(
                f"{path}: a residual run needs gains {{velocity_gain, position_gain}} (and for "
                "the QP + predictor base a delay, an int up to the env's observe_last_actions; "
                f"for the QP + failover base failover: true, on a planar env_config with "
                f"observe_robot_velocity true), got {gains!r}"
            )
        if not (is_finite_number(record["residual_scale"]) and record["residual_scale"] > 0):
            raise ValueError(
                f"{path}: a residual run needs residual_scale > 0, got {record['residual_scale']!r}"
            )
    try:
        row_label(record), group_name(record), seeds_used(record)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def is_finite_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def record_config(record: dict, run_dir: str | Path, allow_env_id: str | Iterable[str] = ()):
    """The ``TransportConfig`` a run was trained with, rebuilt from its record (never from
    today's defaults), checked against what this version of the package can reproduce.

    ``ValueError`` (naming the run's ``args.json``) when the env id differs from
    :func:`current_env_id` and is not in ``allow_env_id``, when ``from_record`` refuses the
    config (an unknown or missing field: a record of another version), or when the record's
    ``obs_size``/``action_size`` are not what today's env and agent layout give for that
    config. An env id accepted through ``allow_env_id`` warns (``UserWarning``): the policy
    then runs on today's env, whose rules may differ from those it was trained on.
    """
    from cotransport_env import TransportConfig

    path = Path(run_dir) / RECORD_NAME
    allowed = {allow_env_id} if isinstance(allow_env_id, str) else set(allow_env_id)
    env_id, current = record["env_id"], current_env_id()
    if env_id != current:
        if env_id not in allowed:
            raise ValueError(
                f"{path}: the run was trained on {env_id}, this package is {current}; its "
                f"numbers on {current} would not be the ones it was trained for. Retrain it, or "
                f"accept it explicitly (load_run(..., allow_env_id={env_id!r}), "
                f"render --allow-env-id {env_id})"
            )
        warnings.warn(
            f"{path}: a run trained on {env_id} is loaded by the {current} package (accepted "
            f"by allow_env_id); on {current} its numbers are not those of the env it was "
            "trained on",
            UserWarning,
            stacklevel=3,
        )
    try:
        config = TransportConfig.from_record(record["env_config"])
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"{path}: env_config cannot be rebuilt by this version of cotransport_env: {exc}"
        ) from None
    obs_size, action_size = expected_sizes(config, record["mode"], record["observe_others"])
    if (record["obs_size"], record["action_size"]) != (obs_size, action_size):
        raise ValueError(
            f"{path}: the record's observation/action sizes ({record['obs_size']}, "
            f"{record['action_size']}) are not what this version gives for its config and mode "
            f"{record['mode']!r} ({obs_size}, {action_size})"
        )
    return config


# ------------------------------------------------------------------------------ row labels
#: The row label and group folder name of records written before they carried them
#: (``label``, ``group_name``): what the trainers of package 0.5 wrote, by ``trainer`` and
#: ``mode``. A record that carries its own is read as it is; new trainers write theirs.
LEGACY_SB3_LABELS = {"single": "PPO single", "multi": "PPO multi", "residual": "PPO residual",
                      "mappo": "MAPPO"}  # fmt: skip
_LEGACY_TRAINERS = ("sb3", "rllib", "benchmarl")


def _legacy_label(record: dict) -> tuple[str, str]:
    trainer = record.get("trainer") or "sb3"
    mode = record.get("mode")
    if trainer == "sb3":
        return LEGACY_SB3_LABELS.get(mode, f"PPO {mode}"), str(mode)
    if trainer not in _LEGACY_TRAINERS:
        raise ValueError(
            f"run record trainer {trainer!r} carries no row label (label) and is not one whose "
            f"label is known ({list(_LEGACY_TRAINERS)})"
        )
    algorithm = str(record.get("algorithm") or "ppo")
    if trainer == "rllib":
        return f"RLlib {algorithm.upper()} {mode}", f"rllib_{mode}"
    return f"BenchMARL {algorithm.upper()}", f"benchmarl_{algorithm}"


def _check_text(value, key: str) -> str:
    if not isinstance(value, str) or not value or not value.isprintable():
        raise ValueError(f"run record {key} must be a non-empty one-line string, got {value!r}")
    return value


def row_label(record: dict) -> str:
    """The start of a run's row label in a comparison (``PPO single``, ``RLlib PPO single``,
    ``BenchMARL MAPPO``): the record's ``label``, written by its trainer (older records: what
    their trainer wrote then)."""
    if "label" in record:
        return _check_text(record["label"], "label")
    return _check_text(_legacy_label(record)[0], "label (derived from trainer and algorithm)")


def group_name(record: dict) -> str:
    """The folder name of a run's seed group that its row label need not repeat
    (``training/models/<preset>/<group_name>/seed<k>``): the record's ``group_name``
    (older records: what their trainer's layout was)."""
    if "group_name" in record:
        return _check_text(record["group_name"], "group_name")
    return _check_text(_legacy_label(record)[1], "group_name (derived from trainer and algorithm)")


def _check_ranges(ranges, key: str) -> list[list[int]]:
    def whole(x):
        return isinstance(x, int) and not isinstance(x, bool) and x >= 0

    if not isinstance(ranges, list | tuple) or not all(
        isinstance(r, list | tuple) and len(r) == 2 and whole(r[0]) and whole(r[1]) and r[0] <= r[1]
        for r in ranges
    ):
        raise ValueError(
            f"run record {key} must be a list of [start, stop) seed ranges, got {ranges!r}"
        )
    return [[int(a), int(b)] for a, b in ranges]


#: The first seed of the training-time evaluations of every trainer (``EVAL_ENV_SEED + seed +
#: k``; :data:`training.evaluation.EVAL_ENV_SEED`), for records written before ``seeds_used``.
_LEGACY_EVAL_SEED = 10_000


def seeds_used(record: dict) -> list[list[int]]:
    """The episode seeds a run trained, evaluated and selected its policy on, as ``[start,
    stop)`` ranges: the record's ``seeds_used`` (older records: the training envs' first
    episodes ``seed + k`` and the evaluations' ``EVAL_ENV_SEED + seed + k``, from the recorded
    seed and hyperparameters; a record without a seed has none to name)."""
    if "seeds_used" in record:
        return _check_ranges(record["seeds_used"], "seeds_used")
    seed = (record.get("args") or {}).get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        return []
    hp = record.get("hyperparameters") or {}
    found = []
    n_envs = hp.get("n_envs")
    if isinstance(n_envs, int) and n_envs > 0:
        found.append([seed, seed + n_envs])
    n_eval = hp.get("n_eval_episodes", hp.get("eval_episodes"))
    if isinstance(n_eval, int) and n_eval > 0:
        found.append([_LEGACY_EVAL_SEED + seed, _LEGACY_EVAL_SEED + seed + n_eval])
    return found
