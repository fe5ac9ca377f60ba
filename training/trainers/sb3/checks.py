"""The checks SB3's trainer (:mod:`training.trainers.sb3.train`, ``training.train_ppo``) runs before anything is written: the hyperparameters
(config file plus command-line overrides), the env config, the residual mode's gains, the
optional packages, ``--out`` and ``--overwrite`` (only a folder a run wrote is emptied), and
``--resume`` (the invocation against the run record, the checkpoint's JSON data against the
run). :func:`prepare` runs them all and returns a :class:`Plan`; ``ValueError`` says what is
wrong. Nothing here leaves a file behind (``--out`` is tried with a temporary one) or
unpickles one."""

from __future__ import annotations

import json
import re
import secrets
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from training import CONFIG_DIR, runs
from training.cli import finite_number, read_json_object
from training.evaluation.episodes import EVAL_ENV_SEED
from training.evaluation.gains import read_gains, tuned_gains_path
from training.runs import check_output_folder, overwrite
from training.runs.export import MAX_LSTM_HIDDEN, MAX_LSTM_LAYERS
from training.trainers.common import MAX_SEED, env_config, have_module
from training.trainers.sb3.args import MODES as _ARG_MODES

if TYPE_CHECKING:
    from training.trainers.sb3.args import Args


MODES = _ARG_MODES  # single, multi, residual, mappo, recurrent (PPO) and sac
MAX_ROLLOUT_ROWS = 2**22
# Names of earlier versions of this module (the run-folder rules now live in training.runs).
CHECKPOINT_FILE_RE = overwrite.CHECKPOINT_FILE_RE
RUN_FILES = overwrite.RUN_FILES
TEMP_FILE_RE = overwrite.TEMP_FILE_RE
TENSORBOARD_DIR_RE = overwrite.TENSORBOARD_DIR_RE
TENSORBOARD_FILE_RE = overwrite.TENSORBOARD_FILE_RE
OLD_RECORD_KEYS = overwrite.OLD_RECORD_KEYS
OLD_RECORD_OPTIONAL_KEYS = overwrite.OLD_RECORD_OPTIONAL_KEYS
#: The row label of each mode's runs in a comparison (the record's ``label``).
LABELS = {"single": "PPO single", "multi": "PPO multi", "residual": "PPO residual",
          "mappo": "MAPPO", "recurrent": "PPO recurrent", "sac": "SAC single"}  # fmt: skip
#: A residual run on the QP + predictor (``--predictor``): its label's end.
PREDICTOR_SUFFIX = " on QP + predictor"
#: A residual run on the QP + failover (``--failover``): its label's end.
FAILOVER_SUFFIX = " on QP + failover"

# Hyperparameters a config file may set (keys starting with "_" are comments).
REQUIRED_HP = (
    "n_envs", "n_steps", "batch_size", "n_epochs", "learning_rate", "gamma", "gae_lambda",
    "clip_range", "ent_coef", "max_grad_norm", "net_arch", "log_std_init", "total_timesteps",
    "eval_freq", "n_eval_episodes",
)  # fmt: skip
OPTIONAL_HP = ("residual_scale", "lr_schedule", "critic_input", "lstm_hidden_size",
               "n_lstm_layers", "shared_lstm", "critic_warmup_steps", "target_kl",
               "log_std_min", "normalization_freeze_steps", "action_rate_penalty",
               "short_episode_copies", "short_episode_seconds")  # fmt: skip
#: Optional step counts (env-steps) that a ``train_ppo`` option of the same name overrides, only
#: in a file that sets them (what the study passes, scaled, under ``--budget-scale``).
STEP_OVERRIDES = ("critic_warmup_steps", "normalization_freeze_steps")
#: Mode sac's hyperparameters (``training/configs/sac.json``): all required, none optional.
#: ``train_freq`` counts vector steps (each ``n_envs`` env-steps, SB3's rule for a VecEnv),
#: ``learning_starts``, ``total_timesteps`` and ``eval_freq`` env-steps.
SAC_REQUIRED_HP = (
    "n_envs", "buffer_size", "batch_size", "learning_rate", "gamma", "tau", "train_freq",
    "gradient_steps", "learning_starts", "net_arch", "ent_coef", "total_timesteps",
    "eval_freq", "n_eval_episodes",
)  # fmt: skip
SAC_OPTIONAL_HP: tuple[str, ...] = ()
#: The largest replay buffer (rows) mode sac accepts: 2**24 rows of this env's transitions are
#: about 2.5 GB.
MAX_BUFFER_ROWS = 2**24


def hyperparameter_names(mode: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(required, optional)`` hyperparameters of ``mode``'s config file."""
    if mode == "sac":
        return SAC_REQUIRED_HP, SAC_OPTIONAL_HP
    return REQUIRED_HP, OPTIONAL_HP


#: The modes a hyperparameter applies to (any mode when not named here).
HP_MODES = {"critic_input": ("mappo",), "lstm_hidden_size": ("recurrent",),
            "n_lstm_layers": ("recurrent",), "shared_lstm": ("recurrent",),
            "critic_warmup_steps": ("single", "multi", "residual"),
            "action_rate_penalty": ("single", "residual", "recurrent"),
            "short_episode_copies": ("single", "residual", "multi", "mappo"),
            "short_episode_seconds": ("single", "residual", "multi", "mappo")}  # fmt: skip
# The recurrent mode's LSTM (sb3-contrib's MlpLstmPolicy) has at most MAX_LSTM_LAYERS layers
# of MAX_LSTM_HIDDEN units: what training.runs.LstmActor reads back.
# What may change when a run is resumed; every other hyperparameter must match the record.
RESUME_MAY_CHANGE = ("total_timesteps", "eval_freq")
# The options a resumed invocation may change (the rest is compared with the run record).
RESUME_MAY_CHANGE_OPTIONS = (
    "--total-timesteps", "--eval-freq", "--checkpoint-freq", "--progress-bar", "--tensorboard",
    "--verbose",
)  # fmt: skip
CHECKPOINT_RE = re.compile(r"rl_model_(\d+)_steps\.zip")
# Every model zip of a run carries the run's id (``args.json`` ``run_id``) in its JSON data, as
# this attribute of the PPO model: ``--resume`` checks that a checkpoint is one of the run's.
RUN_ID_ATTRIBUTE = "cotransport_run_id"


def _json_roundtrip(value):
    return json.loads(json.dumps(value))


# ------------------------------------------------------------------------------- validation


@dataclass
class Resume:
    checkpoint: Path
    stats: Path
    run_dir: Path
    record: dict
    sb3_steps: int  # the checkpoint's num_timesteps (rows for multi)
    data: dict  # the checkpoint's JSON data member (nothing unpickled)


@dataclass
class Plan:
    """Everything a run needs, checked; nothing has been written yet."""

    args: Args
    hp: dict[str, Any]
    config: Any  # TransportConfig
    record: dict  # args.json (training.runs.make_record)
    gains: dict[str, float] | None
    out: Path
    rows_per_step: int
    resume: Resume | None
    empty_out: bool  # --overwrite of a non-empty run folder


def _int_at_least(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")
    return value


def load_hyperparameters(args: Args) -> dict[str, Any]:
    """The config file's hyperparameters with the command-line overrides, checked."""
    path = Path(args.config) if args.config is not None else CONFIG_DIR / f"{args.mode}.json"
    what = "--config" if args.config is not None else f"hyperparameters of mode {args.mode!r}"
    raw = read_json_object(path, what)
    hp = {k: v for k, v in raw.items() if not k.startswith("_")}
    required, optional = hyperparameter_names(args.mode)
    learner = "SAC (mode sac)" if args.mode == "sac" else "PPO"
    unknown = sorted(set(hp) - set(required) - set(optional))
    if unknown:
        raise ValueError(
            f"{path}: unknown hyperparameter(s) {unknown} for {learner}; known: "
            f"{sorted(required + optional)} (keys starting with '_' are comments)"
        )
    for name in ("total_timesteps", "n_envs", "eval_freq", "n_eval_episodes"):
        value = getattr(args, name)
        if value is not None:
            hp[name] = _int_at_least(f"--{name.replace('_', '-')}", value, 1)
    # Step counts of optional hyperparameters: overridden only where the file sets them (what
    # a study scaled with --budget-scale passes), so an option never switches one on.
    for name in STEP_OVERRIDES:
        value = getattr(args, name)
        if value is not None:
            option = f"--{name.replace('_', '-')}"
            if name not in hp:
                raise ValueError(f"{option} overrides {name} of {path}, which does not set it")
            hp[name] = _int_at_least(option, value, 0)
    missing = [k for k in required if k not in hp]
    if args.mode == "residual" and "residual_scale" not in hp:
        missing.append("residual_scale")
    if args.mode == "recurrent" and "lstm_hidden_size" not in hp:
        missing.append("lstm_hidden_size")
    if missing:
        raise ValueError(f"{path}: missing hyperparameter(s) {missing} for {learner}")
    for name, modes in HP_MODES.items():
        if name in hp and args.mode not in modes:
            raise ValueError(f"{path}: {name} applies to mode(s) {list(modes)} only, not {args.mode!r}")  # fmt: skip
    if args.mode == "mappo":
        from training.trainers.sb3.mappo import CRITIC_INPUTS

        # Recorded in args.json (and compared on --resume) even where the file omits it.
        hp.setdefault("critic_input", CRITIC_INPUTS[0])
        if hp["critic_input"] not in CRITIC_INPUTS:
            raise ValueError(
                f"critic_input (from {path}) must be one of {CRITIC_INPUTS}, got "
                f"{hp['critic_input']!r}"
            )
    if args.mode == "sac":
        _check_sac_hyperparameters(hp, path)
    else:
        if args.mode == "recurrent":
            # Recorded in args.json (and compared on --resume) even where the file omits them.
            hp.setdefault("n_lstm_layers", 1)
            hp.setdefault("shared_lstm", False)
        _check_hyperparameters(hp, path)
    return hp


def policy_kwargs(mode: str, hp: dict, config, observe_others: bool = False) -> dict:
    """The ``policy_kwargs`` of the run's SB3 ``PPO`` (what its model zips record):
    ``net_arch`` and ``log_std_init``, for mappo :func:`training.mappo.policy_kwargs`, for
    recurrent sb3-contrib's LSTM options (one LSTM shared by actor and critic, or one each);
    mode sac's SAC: ``net_arch``."""
    if mode == "sac":
        from training.trainers.sb3.sac import sac_policy_kwargs

        return sac_policy_kwargs(hp)
    kwargs = {"net_arch": hp["net_arch"], "log_std_init": hp["log_std_init"]}
    if mode == "recurrent":
        shared = bool(hp["shared_lstm"])
        kwargs.update(lstm_hidden_size=hp["lstm_hidden_size"], n_lstm_layers=hp["n_lstm_layers"],
                      shared_lstm=shared, enable_critic_lstm=not shared)  # fmt: skip
    if mode == "mappo":
        from training.trainers.sb3.mappo import policy_kwargs as mappo_kwargs

        kwargs.update(mappo_kwargs(config, observe_others, hp["critic_input"]))
    return kwargs


def sb3_obs_size(mode: str, config, observe_others: bool = False) -> int:
    """The length of one SB3 observation row: the policy's input (``expected_sizes``), plus
    the global state for mappo's critic."""
    size = runs.expected_sizes(config, mode, observe_others)[0]
    if mode == "mappo":
        size += runs.expected_sizes(config, "single")[0]
    return size


def _check_hyperparameters(hp: dict, path: Path) -> None:
    def where(name):
        return f"{name} (from {path} or its option)"

    for name in ("n_envs", "n_steps", "n_epochs", "total_timesteps", "eval_freq"):
        _int_at_least(where(name), hp[name], 1)
    _int_at_least(where("n_eval_episodes"), hp["n_eval_episodes"], 1)
    _int_at_least(where("batch_size"), hp["batch_size"], 2)  # SB3 needs > 1
    # The rollout buffer holds n_envs * n_steps rows (times N robots in multi mode) of
    # observations, actions and values: past this it no longer fits a workstation's memory
    # (and numpy fails mid-setup with a MemoryError traceback).
    if hp["n_envs"] * hp["n_steps"] > MAX_ROLLOUT_ROWS:
        raise ValueError(
            f"{where('n_envs')} x {where('n_steps')} = {hp['n_envs'] * hp['n_steps']} rollout "
            f"rows; at most {MAX_ROLLOUT_ROWS} are supported"
        )
    finite_number(where("learning_rate"), hp["learning_rate"], 0, low_open=True)
    finite_number(where("gamma"), hp["gamma"], 0, 1, low_open=True)
    finite_number(where("gae_lambda"), hp["gae_lambda"], 0, 1)
    finite_number(where("clip_range"), hp["clip_range"], 0, low_open=True)
    finite_number(where("ent_coef"), hp["ent_coef"], 0)
    finite_number(where("max_grad_norm"), hp["max_grad_norm"], 0, low_open=True)
    finite_number(where("log_std_init"), hp["log_std_init"])
    if "residual_scale" in hp:
        finite_number(where("residual_scale"), hp["residual_scale"], 0, low_open=True)
    if "target_kl" in hp:  # SB3's early stop of an update's epochs (left out: off)
        finite_number(where("target_kl"), hp["target_kl"], 0, low_open=True)
    if "action_rate_penalty" in hp:  # a training-reward term (training.trainers.sb3.action_rate)
        finite_number(where("action_rate_penalty"), hp["action_rate_penalty"], 0, low_open=True)
    if ("short_episode_copies" in hp) != ("short_episode_seconds" in hp):
        given, other = (
            ("short_episode_copies", "short_episode_seconds")
            if "short_episode_copies" in hp
            else ("short_episode_seconds", "short_episode_copies")
        )
        raise ValueError(f"{where(given)} needs {other} too: how many copies, and how long")
    if "short_episode_copies" in hp:  # training.trainers.sb3.short_episodes
        copies = _int_at_least(where("short_episode_copies"), hp["short_episode_copies"], 1)
        if copies >= hp["n_envs"]:
            raise ValueError(
                f"{where('short_episode_copies')} = {copies} must be below n_envs "
                f"({hp['n_envs']}): some copies must play the config's own episodes"
            )
        finite_number(where("short_episode_seconds"), hp["short_episode_seconds"], 0,
                      low_open=True)  # fmt: skip
    if "log_std_min" in hp:  # a floor on the policy's log-std, kept after every update
        finite_number(where("log_std_min"), hp["log_std_min"])
        if hp["log_std_min"] > hp["log_std_init"]:
            raise ValueError(
                f"{where('log_std_min')} = {hp['log_std_min']} must be <= log_std_init "
                f"({hp['log_std_init']}): the floor would raise the initial exploration noise"
            )
    if "critic_warmup_steps" in hp:
        warmup = _int_at_least(where("critic_warmup_steps"), hp["critic_warmup_steps"], 0)
        if warmup >= hp["total_timesteps"]:
            raise ValueError(
                f"{where('critic_warmup_steps')} = {warmup} must be below total_timesteps "
                f"({hp['total_timesteps']}): the actor would never be trained"
            )
    if "normalization_freeze_steps" in hp:  # VecNormalize's statistics fixed from then on
        freeze = _int_at_least(
            where("normalization_freeze_steps"), hp["normalization_freeze_steps"], 0
        )
        if freeze <= hp["n_envs"]:
            raise ValueError(
                f"{where('normalization_freeze_steps')} = {freeze} must be above n_envs "
                f"({hp['n_envs']}): the statistics would hold the first reset's observations only"
            )
        if freeze >= hp["total_timesteps"]:
            raise ValueError(
                f"{where('normalization_freeze_steps')} = {freeze} must be below total_timesteps "
                f"({hp['total_timesteps']}): the statistics would never be frozen"
            )
    if "lstm_hidden_size" in hp:
        size = _int_at_least(where("lstm_hidden_size"), hp["lstm_hidden_size"], 1)
        if size > MAX_LSTM_HIDDEN:
            raise ValueError(
                f"{where('lstm_hidden_size')} must be <= {MAX_LSTM_HIDDEN}, got {size}"
            )
    if "n_lstm_layers" in hp:
        layers = _int_at_least(where("n_lstm_layers"), hp["n_lstm_layers"], 1)
        if layers > MAX_LSTM_LAYERS:
            raise ValueError(f"{where('n_lstm_layers')} must be <= {MAX_LSTM_LAYERS}, got {layers}")
    if "shared_lstm" in hp and not isinstance(hp["shared_lstm"], bool):
        raise ValueError(f"{where('shared_lstm')} must be true or false, got {hp['shared_lstm']!r}")
    schedule = hp.get("lr_schedule", "constant")
    if schedule not in ("constant", "linear"):
        raise ValueError(f"{where('lr_schedule')} must be 'constant' or 'linear', got {schedule!r}")

    def layers(value):
        return isinstance(value, list) and all(
            isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in value
        )

    arch = hp["net_arch"]
    if not (layers(arch) or (isinstance(arch, dict) and set(arch) == {"pi", "vf"}
                             and all(layers(v) for v in arch.values()))):  # fmt: skip
        raise ValueError(
            f"{where('net_arch')} must be a list of layer sizes >= 1 or "
            f'{{"pi": [...], "vf": [...]}}, got {arch!r}'
        )


def _layers(value) -> bool:
    return isinstance(value, list) and all(
        isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in value
    )


def _check_sac_hyperparameters(hp: dict, path: Path) -> None:
    """Mode sac's values; ``ValueError`` naming the key, its file and what is expected."""

    def where(name):
        return f"{name} (from {path} or its option)"

    for name in ("n_envs", "total_timesteps", "eval_freq", "n_eval_episodes", "train_freq",
                 "gradient_steps"):  # fmt: skip
        _int_at_least(where(name), hp[name], 1)
    _int_at_least(where("learning_starts"), hp["learning_starts"], 0)
    _int_at_least(where("batch_size"), hp["batch_size"], 2)
    _int_at_least(where("buffer_size"), hp["buffer_size"], 1)
    if hp["buffer_size"] > MAX_BUFFER_ROWS:
        raise ValueError(f"{where('buffer_size')} must be <= {MAX_BUFFER_ROWS}, got {hp['buffer_size']}")  # fmt: skip
    # SB3 keeps buffer_size // n_envs transitions per copy: at least one step of every copy.
    if hp["buffer_size"] < max(hp["n_envs"], hp["batch_size"]):
        raise ValueError(
            f"{where('buffer_size')} = {hp['buffer_size']} must be >= n_envs ({hp['n_envs']}) "
            f"and >= batch_size ({hp['batch_size']})"
        )
    finite_number(where("learning_rate"), hp["learning_rate"], 0, low_open=True)
    finite_number(where("gamma"), hp["gamma"], 0, 1, low_open=True)
    finite_number(where("tau"), hp["tau"], 0, 1, low_open=True)
    coef = hp["ent_coef"]
    ok = isinstance(coef, str) and (
        coef == "auto" or re.fullmatch(r"auto_\d+(\.\d*)?(e-?\d+)?", coef)
    )
    if isinstance(coef, str):
        if not ok or (coef != "auto" and float(coef[5:]) <= 0):
            raise ValueError(
                f'{where("ent_coef")} must be "auto", "auto_<initial value > 0>" or a number '
                f">= 0, got {coef!r}"
            )
    else:
        finite_number(where("ent_coef"), coef, 0)
    if not _layers(hp["net_arch"]):
        raise ValueError(
            f"{where('net_arch')} must be a list of layer sizes >= 1 (actor and critics), got "
            f"{hp['net_arch']!r}"
        )


def _check_imports(args: Args) -> None:
    needs = [("stable_baselines3", "stable-baselines3"), ("torch", "torch")]
    if args.mode == "recurrent":
        needs.append(("sb3_contrib", "sb3-contrib (for --mode recurrent)"))
    if args.progress_bar:
        needs += [("tqdm", "tqdm (for --progress-bar)"), ("rich", "rich (for --progress-bar)")]
    if args.tensorboard:
        needs.append(("tensorboard", "tensorboard (for --tensorboard)"))
    missing = [what for module, what in needs if not have_module(module)]
    if missing:
        hint = " (or pass --no-progress-bar)" if any("progress" in m for m in missing) else ""
        raise ValueError(
            f"missing package(s): {', '.join(missing)}; install the train extra: "
            f"pip install 'cotransport-env[train]'{hint}"
        )


def _stats_beside(checkpoint: Path) -> Path:
    """The normalisation statistics saved with a model: ``rl_model_<n>_steps.zip`` next to
    ``rl_model_vecnormalize_<n>_steps.pkl``, ``final_model.zip`` with ``vecnormalize.pkl``,
    ``best_model.zip`` with ``vecnormalize_best.pkl``."""
    m = CHECKPOINT_RE.fullmatch(checkpoint.name)
    if m:
        name = f"rl_model_vecnormalize_{m.group(1)}_steps.pkl"
    elif checkpoint.name == "final_model.zip":
        name = "vecnormalize.pkl"
    elif checkpoint.name == "best_model.zip":
        name = "vecnormalize_best.pkl"
    else:
        raise ValueError(
            f"--resume: {checkpoint} is not a model this script saves (rl_model_<n>_steps.zip, "
            "final_model.zip or best_model.zip)"
        )
    stats = checkpoint.with_name(name)
    if not stats.is_file():
        raise ValueError(f"--resume: normalisation statistics {stats} not found")
    return stats


def _zip_data(path: Path) -> dict:
    """The JSON ``data`` member of an SB3 model zip, as JSON (cloudpickled values stay
    base64 text: nothing is unpickled)."""
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(f"--resume: {path} is not a stable-baselines3 model zip ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--resume: {path} is not a stable-baselines3 model zip (bad data)")
    return data


def _zip_num_timesteps(path: Path, data: dict | None = None) -> int:
    """The step count stored in an SB3 model zip (its JSON ``data`` member; nothing is
    unpickled)."""
    steps = (_zip_data(path) if data is None else data).get("num_timesteps")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"--resume: {path} records no step count")
    return steps


_MISSING = object()


def _serialized(value) -> bool:
    """Whether a ``data`` value is one SB3 cloudpickled (a function, a space, ...)."""
    return isinstance(value, dict) and ":serialized:" in value


def _space_shape(value):
    shape = value.get("_shape", _MISSING) if isinstance(value, dict) else _MISSING
    return shape


def _schedule_constant(value):
    """The value of a ``ConstantSchedule(val=...)`` as SB3 writes it in ``data`` (readable
    text beside the pickle), or ``_MISSING`` when the text says nothing readable."""
    text = value.get("value_schedule") if isinstance(value, dict) else None
    m = re.fullmatch(r"ConstantSchedule\(val=([^)]*)\)", text) if isinstance(text, str) else None
    if m is None:
        return _MISSING
    try:
        return float(m.group(1))
    except ValueError:
        return _MISSING


def _compare_with_checkpoint(plan: Plan) -> None:
    """Refuse a checkpoint that is not one of the resumed run's: its JSON data (what
    ``PPO.load`` restores: hyperparameters, seed, network, spaces) must be the run's, and it
    must carry the run's id. Nothing is unpickled."""
    res, hp, record = plan.resume, plan.hp, plan.record
    data = res.data
    diffs = []

    def check(name, in_zip, run):
        if in_zip is _MISSING:
            diffs.append(f"{name}: the checkpoint records none, the run has {run!r}")
        elif _json_roundtrip(in_zip) != _json_roundtrip(run):
            diffs.append(f"{name}: checkpoint {in_zip!r}, run {run!r}")

    mode, observe_others = record["mode"], record["observe_others"]
    sac = plan.args.mode == "sac"
    names = (("buffer_size", "batch_size", "gamma", "tau", "gradient_steps", "learning_starts")
             if sac else ("n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda",
                          "ent_coef", "max_grad_norm"))  # fmt: skip
    for name in names:
        check(name, data.get(name, _MISSING), hp[name])
    if sac:
        mode = "sac"  # its policy_kwargs (the record says single)
        coef = data.get("ent_coef", _MISSING)
        if not _serialized(coef):
            check("ent_coef", coef, hp["ent_coef"])
    else:  # SB3 saves target_kl (None when off) with every PPO model
        check("target_kl", data.get("target_kl", _MISSING), hp.get("target_kl"))
    # SB3 counts one env per batch row: copies x robots in multi mode.
    check("n_envs (batch rows)", data.get("n_envs", _MISSING), hp["n_envs"] * plan.rows_per_step)
    check("seed", data.get("seed", _MISSING), plan.args.seed)
    kwargs = data.get("policy_kwargs", _MISSING)
    expected = policy_kwargs(mode, hp, plan.config, observe_others)
    if isinstance(kwargs, dict) and not _serialized(kwargs):
        for name, value in expected.items():
            check(name, kwargs.get(name, _MISSING), value)
        # SB3's SAC records use_sde=False in its policy_kwargs by itself
        added = {"use_sde": False} if sac else {}
        extra = sorted(k for k in set(kwargs) - set(expected)
                       if k not in added or kwargs[k] != added[k])  # fmt: skip
        if extra:
            diffs.append(f"policy_kwargs: the checkpoint has {extra}, this script sets none")
    else:
        check("policy_kwargs", _MISSING, expected)
    lr = data.get("learning_rate", _MISSING)
    if sac:
        check("learning_rate", "a schedule" if _serialized(lr) else lr, hp["learning_rate"])
    elif hp.get("lr_schedule", "constant") == "constant":
        check("learning_rate", "a schedule" if _serialized(lr) else lr, hp["learning_rate"])
    elif not _serialized(lr):
        diffs.append(f"lr_schedule: checkpoint a constant learning_rate {lr!r}, run 'linear'")
    clip = _schedule_constant(data.get("clip_range"))
    if clip is not _MISSING:  # readable in the SB3 versions that write ConstantSchedule
        check("clip_range", clip, hp["clip_range"])
    row = sb3_obs_size(record["mode"], plan.config, observe_others)  # mappo: + the critic's state
    check("observation size", _space_shape(data.get("observation_space")), [row])
    check("action size", _space_shape(data.get("action_space")), [record["action_size"]])
    run_id, zip_id = record.get("run_id"), data.get(RUN_ID_ATTRIBUTE)
    if run_id != zip_id:
        diffs.append(
            f"run_id: checkpoint {zip_id!r}, run {run_id!r} (every model zip of a run carries "
            "its run_id: this one was saved by another run)"
        )
    if diffs:
        raise ValueError(
            f"--resume: {res.checkpoint} is not a checkpoint of the run being resumed "
            f"({res.run_dir / 'args.json'}); its JSON data differs:\n  " + "\n  ".join(diffs)
        )


def _find_resume(args: Args) -> Resume:
    ckpt = Path(args.resume)
    if not ckpt.is_file():
        raise ValueError(f"--resume: no such checkpoint {ckpt}")
    stats = _stats_beside(ckpt)
    parent = ckpt.resolve().parent
    candidates = [parent.parent] if parent.name == "checkpoints" else []
    candidates.append(parent)
    run_dir = next((d for d in candidates if (d / "args.json").is_file()), None)
    if run_dir is not None:
        if args.out is not None and Path(args.out).resolve() != run_dir:
            raise ValueError(
                f"--resume continues in the checkpoint's own run folder {run_dir}; "
                f"omit --out or pass that folder (got --out {args.out})"
            )
    elif args.out is not None and (Path(args.out) / "args.json").is_file():
        run_dir = Path(args.out).resolve()  # a loose checkpoint resumed into its run folder
    else:
        raise ValueError(
            f"--resume: {ckpt} is not inside a run folder (no args.json beside it or above "
            "checkpoints/), and --out is not one; the run record is needed to check the "
            "resumed run matches"
        )
    try:
        record = runs.read_record(run_dir)
    except ValueError as exc:
        raise ValueError(f"--resume: {exc}") from None
    data = _zip_data(ckpt)
    return Resume(ckpt, stats, run_dir, record, _zip_num_timesteps(ckpt, data), data)


def _compare_with_record(plan: Plan) -> None:
    """Refuse a resumed invocation that differs from the run record (only the budget and
    the evaluation frequency may change)."""
    res = plan.resume
    old = res.record
    where = res.run_dir / "args.json"
    old_args = old.get("args", {})
    diffs = []

    def check(name, recorded, now):
        if _json_roundtrip(recorded) != _json_roundtrip(now):
            diffs.append(f"{name}: recorded {recorded!r}, now {now!r}")

    new = plan.record
    for name in ("env_id", "mode", "observe_others", "gains", "residual_scale"):
        check(name, old.get(name), new[name])
    check("algorithm", old.get("algorithm"), new.get("algorithm"))  # mode sac's (PPO: none)
    check("seed", old_args.get("seed"), plan.args.seed)
    recorded_env = old.get("env_config")
    recorded_env = recorded_env if isinstance(recorded_env, dict) else {}
    for name in sorted(set(recorded_env) | set(new["env_config"])):
        if name == "knobs_given" and name not in recorded_env:
            continue  # a record of an older version: the knobs' values are compared
        check(f"env config {name}", recorded_env.get(name), new["env_config"].get(name))
    old_hp = dict(old.get("hyperparameters") or {})
    new_hp = dict(plan.hp)
    for hp in (old_hp, new_hp):
        hp.setdefault("lr_schedule", "constant")
    for name in sorted(set(old_hp) | set(new_hp)):
        if name not in RESUME_MAY_CHANGE:
            check(f"hyperparameter {name}", old_hp.get(name), new_hp.get(name))
    if diffs:
        raise ValueError(
            f"--resume: the invocation differs from the run being resumed ({where}); only "
            f"{', '.join(RESUME_MAY_CHANGE_OPTIONS)} may change:\n  " + "\n  ".join(diffs)
        )
    done = res.sb3_steps // plan.rows_per_step
    if plan.hp["total_timesteps"] <= done:
        raise ValueError(
            f"--resume: {res.checkpoint} is at {done} env-steps and total_timesteps="
            f"{plan.hp['total_timesteps']} is the run's total budget, so nothing is left to "
            "train; pass a larger --total-timesteps"
        )


def prepare(args: Args) -> Plan:
    """Check every argument, read every input file; write nothing. ``ValueError`` says what
    is wrong."""
    if args.mode not in MODES:
        raise ValueError(f"--mode must be one of {MODES}, got {args.mode!r}")
    _int_at_least("--seed", args.seed, 0)
    if args.seed > MAX_SEED:
        raise ValueError(f"--seed must be <= {MAX_SEED}, got {args.seed}")
    _int_at_least("--checkpoint-freq", args.checkpoint_freq, 1)
    if args.verbose not in (0, 1, 2):
        raise ValueError(f"--verbose must be 0, 1 or 2, got {args.verbose!r}")
    if args.observe_others and args.mode not in runs.PER_AGENT_MODES:
        raise ValueError("--observe-others applies to --mode multi and mappo only")
    if args.gains is not None and args.mode != "residual":
        raise ValueError("--gains applies to --mode residual only")
    if args.predictor and args.mode != "residual":
        raise ValueError("--predictor applies to --mode residual only")
    if args.failover and args.mode != "residual":
        raise ValueError("--failover applies to --mode residual only")
    if args.predictor and args.failover:
        raise ValueError("--predictor and --failover: a residual run has one base controller")
    _check_imports(args)
    hp = load_hyperparameters(args)
    config = env_config(args)
    if "action_rate_penalty" in hp and config.observe_last_actions < 1:
        raise ValueError(
            "action_rate_penalty penalises the change from the previous action, which the "
            "policy must observe: give --env-kwargs '{\"observe_last_actions\": 1}' (or more), "
            f"got observe_last_actions={config.observe_last_actions}"
        )
    if "short_episode_seconds" in hp:
        seconds = hp["short_episode_seconds"]
        if config.robot_failure:
            raise ValueError(
                "short_episode_seconds is not available where robots fail (the env config's "
                "robot_failure is on, scenario "
                f"{config.scenario!r}): the failing step is drawn over the episode's length and "
                "the observation bounds grow with it, so the short copies would be another task"
            )
        if not seconds < config.episode_seconds:
            raise ValueError(
                f"short_episode_seconds = {seconds} must be below the env config's "
                f"episode_seconds ({config.episode_seconds})"
            )
        try:
            config.replace(episode_seconds=float(seconds))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"short_episode_seconds = {seconds}: {exc}") from None
    gains, gains_source = None, None
    if args.mode == "residual":
        try:
            gains = read_gains(
                args.gains, config.control_dt, scenario=config.scenario,
                predictor=args.predictor, failover=args.failover,
            )  # fmt: skip
        except ValueError as exc:
            raise ValueError(f"residual mode: {exc}") from None
        gains_source = str(args.gains) if args.gains is not None else "tuned"
        from training.policies import residual_base

        try:
            residual_base(config, gains)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"gains: {exc}") from None
    sac = args.mode == "sac"
    label, group = LABELS[args.mode], args.mode
    # SAC's policy acts on the single-agent observation: its record's mode is single, its
    # learner the record's algorithm.
    learner = {"algorithm": "sac"} if sac else {}
    try:
        record = runs.make_record(
            mode="single" if sac else args.mode,
            config=config,
            args=vars(args),
            hyperparameters=hp,
            gains=gains,
            observe_others=args.observe_others,
            residual_scale=hp.get("residual_scale"),
            label=label
            + (PREDICTOR_SUFFIX if args.predictor else "")
            + (FAILOVER_SUFFIX if args.failover else "")
            + (
                f" with action-rate penalty {hp['action_rate_penalty']:g}"
                if "action_rate_penalty" in hp
                else ""
            )
            + (
                f", {hp['short_episode_copies']} of {hp['n_envs']} copies in "
                f"{hp['short_episode_seconds']:g} s episodes"
                if "short_episode_copies" in hp
                else ""
            ),
            group_name=group,
            seeds_used=[
                [args.seed, args.seed + hp["n_envs"]],
                [EVAL_ENV_SEED + args.seed, EVAL_ENV_SEED + args.seed + hp["n_eval_episodes"]],
            ],
            gains_source=gains_source,
            **learner,
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"the run cannot be recorded: {exc}") from None
    rows = config.n_robots if args.mode in runs.PER_AGENT_MODES else 1
    if not sac and hp["n_steps"] * hp["n_envs"] * rows < 2:
        raise ValueError("n_steps * n_envs must be >= 2 (PPO normalises advantages over it)")

    resume = None
    if args.resume is not None:
        if args.overwrite:
            raise ValueError(
                "--overwrite cannot be combined with --resume (a resumed run continues in its "
                "own folder)"
            )
        resume = _find_resume(args)
        out = resume.run_dir
    else:
        out = Path(args.out) if args.out is not None else Path(f"runs/{args.mode}-{args.seed}")
    check_output_folder(out, "--out")
    if resume is None:
        record["run_id"] = secrets.token_hex(8)
    elif "run_id" in resume.record:  # a run started before run ids has none
        record["run_id"] = resume.record["run_id"]
    empty_out = False
    if resume is None and out.is_dir() and any(out.iterdir()):
        if not args.overwrite:
            raise ValueError(
                f"--out {out} is not empty; a run folder holds one run: pick another folder, "
                "pass --overwrite to replace the run in it, or --resume one of its checkpoints"
            )
        inputs = [("--config" if args.config is not None else "the hyperparameter file",
                   Path(args.config) if args.config is not None
                   else CONFIG_DIR / f"{args.mode}.json")]  # fmt: skip
        if args.mode == "residual":
            inputs.append(("--gains", Path(args.gains)) if args.gains is not None
                          else ("the tuned gains",
                                tuned_gains_path(config.control_dt, config.scenario,
                                                 args.predictor, args.failover)))  # fmt: skip
        runs.check_overwritable(out, inputs)
        empty_out = True
    plan = Plan(args, hp, config, record, gains, out, rows, resume, empty_out)
    if resume is not None:
        _compare_with_record(plan)
        _compare_with_checkpoint(plan)
    return plan
