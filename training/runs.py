"""Run folders: the one module that reads and writes their files.

A run folder written by ``training.train_ppo`` holds two kinds of files.

**Data** (read by ``load_run``, and so by ``training.compare``, ``training.render`` and
``training.demo``; loading them executes nothing):

==========================  ===========================================================
``args.json``               the run record (below)
``policy_<tag>.npz``        the actor's weights as plain float arrays, and its architecture
``normalization_<tag>.npz`` ``VecNormalize``'s statistics saved with that policy
``evaluations.npz``         the training-time evaluations (plain arrays): ``timesteps``,
                            per episode ``results`` (returns), ``ep_lengths`` and
                            ``tracking_error`` (its mean), and ``wall_seconds`` (training
                            time at the evaluation); ``eval_log.csv`` their means per
                            evaluation, with ``env_steps``; ``timesteps`` count SB3 steps
                            (agent-steps in multi and mappo modes, ``N`` per env-step), the
                            options count env-steps
``train_summary.json``      env-steps and wall time
==========================  ===========================================================

``<tag>`` is ``best`` (the model ``EvalCallback`` chose, with the statistics of that moment;
what ``load_run`` uses by default) or ``final`` (the end of training). Every ``.npz`` is read
with ``np.load(..., allow_pickle=False)`` and every ``.json`` with ``json``.

Each file is replaced atomically, but a policy and its statistics are two files: a reader
running while training exports a new best could pair the new policy with the old statistics.
So both files of one export carry the same ``export_stamp`` (JSON: SB3's ``num_timesteps``
at the export and a random ``export_id``), and :func:`check_same_export` (which ``load_run``
calls) refuses a pair whose stamps differ, or a file without one.

**Code** (trusted input, written for ``--resume`` only): ``best_model.zip``,
``final_model.zip``, ``checkpoints/*.zip`` (stable-baselines3 zips, which hold cloudpickled
objects) and ``vecnormalize*.pkl`` (pickles). Unpickling runs whatever the file says, so
nothing that evaluates a run reads them; only ``train_ppo --resume`` (of your own run) and
``training.convert_run`` (which turns an old run into data files) do.

The run record, ``args.json`` (format 1; the writer is ``training.train_ppo`` through
:func:`make_record` and :func:`write_record`, the reader :func:`read_record`):

===================  ==================================================================
``format_version``   ``1`` (:data:`FORMAT_VERSION`); a record without it is an older run:
                     ``python -m training.convert_run RUN_DIR``
``env_id``           the Gymnasium id of the env the run was trained on (the package's
                     :data:`cotransport_env.ENV_ID` then)
``mode``             ``"single"``, ``"multi"``, ``"residual"`` or ``"mappo"``
``env_config``       ``TransportConfig.to_record()`` of the training env: every field,
                     the command as data (and whatever derived keys ``to_record`` adds,
                     e.g. ``n_substeps``, passed through as they are); ``load_run``
                     rebuilds the config from it with ``TransportConfig.from_record``,
                     never from today's defaults
``observe_others``   multi and mappo modes: whether agents see the other robots (else
                     ``false``)
``gains``            residual mode: ``{"velocity_gain", "position_gain"}`` of the base QP
                     controller (else ``null``)
``residual_scale``   residual mode: the scale of the learned residual (else ``null``)
``obs_size``         length of one policy input row (one agent's observation in multi and
                     mappo: the actor's input, without the critic's global state)
``action_size``      length of one policy output row (``dim`` in multi and mappo,
                     ``N * dim`` else)
``args``             the command-line arguments (paths as strings), for the reader
``hyperparameters``  the PPO hyperparameters used (the config file plus overrides)
``package_version``  ``cotransport_env.__version__`` at training time
``conversion``       only in converted runs: what ``training.convert_run`` did, and the
                     original record
===================  ==================================================================

Only the top-level keys other than ``args`` and ``hyperparameters`` drive loading;
``args`` and ``hyperparameters`` are for people. Writers go through the atomic helpers
(:func:`atomic_write_bytes`, :func:`atomic_write_text`, :func:`atomic_writer`): a reader never
sees half a file.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import secrets
import tempfile
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "FORMAT_VERSION",
    "OLD_FORMAT_ENV_ID",
    "PER_AGENT_MODES",
    "TAGS",
    "TANH_NORMAL_POLICY",
    "MlpActor",
    "ObsNormalization",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_npz",
    "atomic_write_text",
    "atomic_writer",
    "check_output_folder",
    "check_same_export",
    "current_env_id",
    "expected_sizes",
    "export_arrays",
    "export_policy",
    "exported_policy",
    "make_record",
    "normalization_path",
    "policy_path",
    "read_normalization",
    "read_policy",
    "read_record",
    "read_record_json",
    "record_config",
    "write_record",
]

FORMAT_VERSION = 1
TAGS = ("best", "final")
RECORD_NAME = "args.json"
# The key of the stamp that ties policy_<tag>.npz to its normalization_<tag>.npz.
STAMP_KEY = "export_stamp"
# Runs written before format 1 (no "format_version") were all trained on this env.
OLD_FORMAT_ENV_ID = "CoTransport-v0"
MODES = ("single", "multi", "residual", "mappo")
#: The modes whose policy acts per agent (one row per robot, on the PettingZoo observation).
PER_AGENT_MODES = ("multi", "mappo")
# The architecture this loader can run: what training/configs/*.json train.
SUPPORTED_ACTIVATIONS = {"Tanh": "tanh"}
#: The second architecture (``MlpActor``'s ``policy`` key): an MLP whose output is split into
#: a location and a scale (softplus), squashed by a tanh onto the action bounds; what
#: BenchMARL/TorchRL train (``NormalParamExtractor`` + ``TanhNormal``).
TANH_NORMAL_POLICY = "TanhNormalMlp"
#: Its hidden activations (numpy functions by name).
TANH_NORMAL_ACTIVATIONS = ("tanh", "relu")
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


# --------------------------------------------------------------------------- atomic writes
@contextlib.contextmanager
def atomic_writer(path: str | Path, mode: str = "wb", encoding: str | None = None) -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; on a clean exit it is flushed,
    synced and renamed over ``path`` (``os.replace``: readers see the old file or the new
    one, never a part). On an exception the temporary file is removed and ``path`` is left as
    it was. ``mode`` is ``"wb"`` or ``"w"`` (text, ``encoding`` default utf-8)."""
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    # os.open with 0o666 lets the umask decide the permissions, as open(path, "w") would.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        if mode == "wb":
            f = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding=encoding or "utf-8", newline="")
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    """Make the rename itself durable (POSIX; a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then
    ``os.replace``)."""
    with atomic_writer(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (utf-8) to ``path`` atomically."""
    with atomic_writer(path, "w") as f:
        f.write(text)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """``obj`` as indented JSON (strict: NaN and infinity are refused), atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def atomic_write_npz(path: str | Path, **arrays) -> None:
    """``np.savez`` of plain (non-object) arrays, atomically; object arrays are refused, so
    the file always loads with ``allow_pickle=False``."""
    clean = {}
    for key, value in arrays.items():
        a = np.asarray(value)
        if a.dtype.hasobject:
            raise ValueError(f"{Path(path).name}: {key!r} is an object array")
        clean[key] = a
    buf = io.BytesIO()
    np.savez(buf, **clean)
    atomic_write_bytes(path, buf.getvalue())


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
    from cotransport_env.pettingzoo_env import AgentObsLayout
    from cotransport_env.sim import ObsLayout

    if mode in PER_AGENT_MODES:
        return AgentObsLayout(config.n_robots, config.dim, bool(observe_others)).size, config.dim
    return ObsLayout(config.n_robots, config.dim).size, config.n_robots * config.dim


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
    **extra,
) -> dict:
    """The run record (module docstring) of a run trained in ``mode`` on ``config`` (a
    ``TransportConfig``). ``args`` may hold ``Path`` values (written as strings); ``env_id``
    defaults to the current env's. ``gains`` and ``residual_scale`` are required in residual
    mode and dropped (``null``) otherwise, ``observe_others`` counts only in multi mode.
    ``extra`` keys are added as they are (JSON data)."""
    import cotransport_env

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode == "residual":
        if gains is None or residual_scale is None:
            raise ValueError("a residual run's record needs its gains and residual_scale")
        gains = {k: float(gains[k]) for k in ("velocity_gain", "position_gain")}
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
        if not (
            isinstance(gains, dict)
            and set(gains) == {"velocity_gain", "position_gain"}
            and all(_finite_number(v) for v in gains.values())
        ):
            raise ValueError(
                f"{path}: a residual run needs gains {{velocity_gain, position_gain}}, got {gains!r}"
            )
        if not (_finite_number(record["residual_scale"]) and record["residual_scale"] > 0):
            raise ValueError(
                f"{path}: a residual run needs residual_scale > 0, got {record['residual_scale']!r}"
            )


def _finite_number(value) -> bool:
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


# --------------------------------------------------------------------------- policy files
def policy_path(run_dir: str | Path, tag: str) -> Path:
    return Path(run_dir) / f"policy_{_check_tag(tag)}.npz"


def normalization_path(run_dir: str | Path, tag: str) -> Path:
    return Path(run_dir) / f"normalization_{_check_tag(tag)}.npz"


def _check_tag(tag: str) -> str:
    if tag not in TAGS:
        raise ValueError(f"tag must be one of {TAGS}, got {tag!r}")
    return tag


def export_policy(model, vecnormalize, out_dir: str | Path, tag: str) -> tuple[Path, Path]:
    """Write ``policy_<tag>.npz`` and ``normalization_<tag>.npz`` (atomically) for an SB3
    ``PPO`` ``model`` and its ``VecNormalize`` (or ``None``: no normalisation).

    Both files get the same ``export_stamp`` (``model.num_timesteps`` and a random
    ``export_id``; see :func:`check_same_export`). Only what this package trains is
    supported: ``MlpPolicy`` (``ActorCriticPolicy`` with the flatten feature extractor) or
    ``training.mappo.MappoPolicy`` on a 1-D ``Box`` observation, ``Box`` actions with a
    diagonal Gaussian (no gSDE, no squashing), a policy network of ``Linear`` layers with
    ``Tanh`` activations (shared or separate ``net_arch``); anything else is a ``ValueError``
    naming it. Of a ``MappoPolicy`` only the actor is exported, with the statistics of the
    observation entries it reads (the agent observation, the first ``actor_obs_size`` of a
    row): the files are those of a multi-mode run. Returns the two paths. Imports torch and
    SB3 (the writer needs them; readers do not).
    """
    tag = _check_tag(tag)
    out_dir = Path(out_dir)
    arrays, norm = export_arrays(model, vecnormalize)
    p, n = policy_path(out_dir, tag), normalization_path(out_dir, tag)
    atomic_write_npz(p, **arrays)
    atomic_write_npz(n, **norm)
    return p, n


def export_arrays(model, vecnormalize) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The arrays :func:`export_policy` writes into ``policy_<tag>.npz`` and
    ``normalization_<tag>.npz`` (one new ``export_stamp`` in both), checked by reading the
    policy's back; ``ValueError`` as there."""
    arrays = _actor_arrays(model)
    norm = _normalization_arrays(vecnormalize, arrays.pop("_row_size"), arrays["_obs_size"])
    del arrays["_obs_size"]
    # One stamp in both files: a reader pairs them only if they come from this export.
    steps = getattr(model, "num_timesteps", 0)
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 0:
        raise ValueError(f"model.num_timesteps must be an int >= 0, got {steps!r}")
    stamp = np.array(json.dumps({"num_timesteps": int(steps), "export_id": secrets.token_hex(8)}))
    arrays[STAMP_KEY] = norm[STAMP_KEY] = stamp
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    # The arrays must describe the architecture exactly: check by reading them back.
    MlpActor.from_arrays(arrays, "export")
    return arrays, norm


def exported_policy(model, vecnormalize) -> tuple[MlpActor, ObsNormalization]:
    """The actor and normalisation that :func:`read_policy` and :func:`read_normalization`
    would return after :func:`export_policy`, built in memory (no file is written): what
    ``train_ppo`` evaluates during training, so that the evaluated policy is the one
    ``load_run`` loads."""
    arrays, norm = export_arrays(model, vecnormalize)
    return MlpActor.from_arrays(arrays, "export"), ObsNormalization.from_arrays(norm, "export")


def _actor_arrays(model) -> dict:
    import gymnasium as gym
    import torch
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor

    from training.mappo import MappoPolicy

    policy = getattr(model, "policy", None)
    if type(policy) not in (ActorCriticPolicy, MappoPolicy):
        raise ValueError(
            f"unsupported policy {type(policy).__name__}: only MlpPolicy (ActorCriticPolicy) "
            "and MappoPolicy can be exported"
        )
    obs_space, act_space = policy.observation_space, policy.action_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise ValueError(f"unsupported observation space {obs_space}: only a 1-D Box")
    if not isinstance(act_space, gym.spaces.Box) or len(act_space.shape) != 1:
        raise ValueError(f"unsupported action space {act_space}: only a 1-D Box")
    if policy.use_sde or policy.squash_output:
        raise ValueError("unsupported policy: gSDE and squashed outputs (only a plain Gaussian)")
    if not isinstance(policy.action_dist, DiagGaussianDistribution):
        raise ValueError(f"unsupported action distribution {type(policy.action_dist).__name__}")
    extractor = policy.pi_features_extractor
    if type(extractor) is not FlattenExtractor:
        raise ValueError(
            f"unsupported features extractor {type(extractor).__name__} (only FlattenExtractor)"
        )
    if not (np.all(np.isfinite(act_space.low)) and np.all(np.isfinite(act_space.high))):
        raise ValueError(f"unsupported action space {act_space}: unbounded")

    def tensor(t) -> np.ndarray:
        return t.detach().cpu().numpy().astype(np.float32, copy=True)

    arrays: dict[str, Any] = {}
    hidden, activation, prev = [], None, None
    for module in policy.mlp_extractor.policy_net:
        if isinstance(module, torch.nn.Linear):
            if prev == "linear":
                raise ValueError("unsupported policy network: two Linear layers in a row")
            arrays[f"hidden_{len(hidden)}_weight"] = tensor(module.weight)
            arrays[f"hidden_{len(hidden)}_bias"] = tensor(module.bias)
            hidden.append(int(module.out_features))
            prev = "linear"
            continue
        name = type(module).__name__
        if name not in SUPPORTED_ACTIVATIONS or prev != "linear":
            raise ValueError(
                f"unsupported layer {name} in the policy network (only Linear followed by "
                f"{sorted(SUPPORTED_ACTIVATIONS)})"
            )
        if activation not in (None, name):
            raise ValueError(f"unsupported policy network: mixed activations {activation}, {name}")
        activation, prev = name, "activation"
    if prev == "linear":
        raise ValueError("unsupported policy network: a Linear layer without activation")
    action_net = policy.action_net
    if not isinstance(action_net, torch.nn.Linear):
        raise ValueError(f"unsupported action net {type(action_net).__name__} (only Linear)")
    arrays["action_weight"] = tensor(action_net.weight)
    arrays["action_bias"] = tensor(action_net.bias)
    arrays["log_std"] = tensor(policy.log_std)
    arrays["action_low"] = np.asarray(act_space.low, np.float32)
    arrays["action_high"] = np.asarray(act_space.high, np.float32)
    import stable_baselines3

    row_size = int(obs_space.shape[0])
    # A MappoPolicy's actor reads the first actor_obs_size entries of a row (the rest is the
    # critic's global state).
    obs_size = policy.actor_obs_size if isinstance(policy, MappoPolicy) else row_size

    architecture = {
        "format_version": FORMAT_VERSION,
        "policy": "MlpPolicy",
        "net_arch_pi": hidden,
        "activation": SUPPORTED_ACTIVATIONS.get(activation or "Tanh"),
        "obs_size": obs_size,
        "action_size": int(act_space.shape[0]),
        "distribution": "diag_gaussian",
        # SB3's predict for a Box space without squashing: clip to [low, high].
        "output": "clip",
        "sb3_version": stable_baselines3.__version__,
    }
    if isinstance(policy, MappoPolicy):
        architecture["trained_as"] = "MappoPolicy (the actor only; the critic is not exported)"
    arrays["architecture"] = np.array(json.dumps(architecture))
    arrays["_obs_size"], arrays["_row_size"] = obs_size, row_size
    return arrays


def _normalization_arrays(vecnormalize, row_size: int, obs_size: int) -> dict:
    """The statistics of ``vecnormalize`` (rows of ``row_size``) for the first ``obs_size``
    entries of a row (the actor's input)."""
    if vecnormalize is None:
        return {"norm_obs": np.array(False), "norm_reward": np.array(False)}
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecNormalize

    if not isinstance(vecnormalize, VecNormalize):
        raise ValueError(
            f"vecnormalize must be a VecNormalize or None, got {type(vecnormalize).__name__}"
        )
    out = {
        "norm_obs": np.array(bool(vecnormalize.norm_obs)),
        "norm_reward": np.array(bool(vecnormalize.norm_reward)),
        "clip_obs": np.array(float(vecnormalize.clip_obs)),
        "clip_reward": np.array(float(vecnormalize.clip_reward)),
        "epsilon": np.array(float(vecnormalize.epsilon)),
        "gamma": np.array(float(vecnormalize.gamma)),
    }
    rms = vecnormalize.obs_rms
    if not isinstance(rms, RunningMeanStd):
        raise ValueError("unsupported VecNormalize: dict observations")
    if np.shape(rms.mean) != (row_size,):
        raise ValueError(
            f"VecNormalize statistics of shape {np.shape(rms.mean)} for observations of size "
            f"{row_size}"
        )
    out.update(obs_mean=rms.mean[:obs_size], obs_var=rms.var[:obs_size],
               obs_count=np.array(float(rms.count)))  # fmt: skip
    ret = vecnormalize.ret_rms
    out.update(ret_mean=ret.mean, ret_var=ret.var, ret_count=np.array(float(ret.count)))
    # copies: the statistics of this moment, not views of VecNormalize's running arrays
    return {k: np.array(v, dtype=bool if v.dtype == bool else np.float64) for k, v in out.items()}


def _load_npz(path: Path, what: str) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise ValueError(f"{path} is missing ({what})")
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise ValueError("not an .npz archive")
            return {k: data[k] for k in data.files}
    except Exception as exc:  # zipfile, OSError, ValueError (object arrays), EOFError...
        raise ValueError(f"{path} cannot be read as plain .npz data ({what}): {exc}") from None


def _read_stamp(data: dict[str, np.ndarray], source) -> dict:
    """The ``export_stamp`` of one file's arrays; ``ValueError`` naming ``source``."""
    a = data.get(STAMP_KEY)
    if a is None:
        raise ValueError(
            f"{source}: no {STAMP_KEY} (written before a policy and its statistics were "
            "stamped as one export): export the run again (training.runs.export_policy, from "
            "its own SB3 zip and VecNormalize) or retrain it"
        )
    try:
        if a.dtype.kind != "U" or a.shape != ():
            raise ValueError("not a string")
        stamp = json.loads(str(a))
        steps, export_id = stamp["num_timesteps"], stamp["export_id"]
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(
            f"{source}: {STAMP_KEY} must be a JSON object with num_timesteps and export_id ({exc})"
        ) from None
    if set(stamp) != {"num_timesteps", "export_id"} or not (
        isinstance(steps, int) and not isinstance(steps, bool) and steps >= 0
        and isinstance(export_id, str) and export_id
    ):  # fmt: skip
        raise ValueError(f"{source}: bad {STAMP_KEY} {stamp!r}")
    return stamp


class MlpActor:
    """A policy network of a run in numpy, float32 like the torch original. Two
    architectures (the ``policy`` key of the file's ``architecture`` JSON):

    - ``"MlpPolicy"`` (SB3's, and RLlib's PPO export): ``tanh`` hidden layers, a linear mean,
      a state-independent ``log_std``; actions are the mean (or a Gaussian sample) clipped
      to the action bounds.
    - ``"TanhNormalMlp"`` (:data:`TANH_NORMAL_POLICY`; BenchMARL's and TorchRL's continuous
      actors): hidden layers (``tanh`` or ``relu``), then a linear layer to ``2 * m`` outputs
      split into ``loc`` and ``s``; ``scale = max(softplus(s + scale_shift) + scale_min,
      scale_lb)`` (tensordict's ``NormalParamExtractor`` with ``biased_softplus``); the action
      is ``mid + half * clip(tanh(u), -(1 - eps), 1 - eps)`` with ``u = loc`` (deterministic:
      TorchRL's ``TanhNormal.deterministic_sample``) or ``u = loc + scale * N(0, 1)`` (a
      sample), ``mid``/``half`` the centre and half-width of ``[action_low, action_high]``.
      Arrays: ``hidden_<k>_weight``/``_bias``, ``output_weight`` ``(2m, h)``, ``output_bias``,
      ``action_low``, ``action_high``.
    """

    def __init__(self, hidden, action, log_std, low, high, architecture: dict,
                 stamp: dict | None = None, scale=None):  # fmt: skip
        self.stamp = stamp  # the export_stamp of its file (check_same_export)
        self.hidden = hidden  # [(W, b)], W of shape (out, in) as in torch.nn.Linear
        self.action = action  # (W, b) of the output layer
        self.log_std = log_std  # MlpPolicy only (None for TanhNormalMlp)
        self.std = None if log_std is None else np.exp(log_std)
        self.low, self.high = low, high
        self.architecture = architecture
        self.policy = architecture.get("policy", "MlpPolicy")
        self.obs_size = int(architecture["obs_size"])
        self.action_size = int(architecture["action_size"])
        self._activation = np.tanh
        if architecture.get("activation") == "relu":
            self._activation = _relu
        # TanhNormalMlp: (shift, min, lower bound) of the scale, the tanh's clamp, the bounds
        self._scale = scale
        if self.policy == TANH_NORMAL_POLICY:
            self._lim = np.float32(1.0 - architecture["tanh_eps"])
            self._mid = ((high + low) / 2).astype(np.float32)
            self._half = ((high - low) / 2).astype(np.float32)

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray], source) -> MlpActor:
        """Check ``data`` (the arrays of a ``policy_<tag>.npz``) and build the actor;
        ``ValueError`` naming ``source`` on anything inconsistent."""

        def fail(msg):
            raise ValueError(f"{source}: {msg}")

        if "architecture" not in data:
            fail("no architecture")
        try:
            arch = json.loads(str(data["architecture"]))
        except json.JSONDecodeError as exc:
            fail(f"architecture is not JSON: {exc}")
        if not isinstance(arch, dict):
            fail("architecture is not a JSON object")
        tanh_normal = arch.get("policy") == TANH_NORMAL_POLICY
        if tanh_normal:
            checks = {
                "format_version": FORMAT_VERSION,
                "distribution": "tanh_normal",
                "output": "tanh_affine",
            }
            if arch.get("activation") not in TANH_NORMAL_ACTIVATIONS:
                fail(
                    f"unsupported architecture: activation = {arch.get('activation')!r} "
                    f"(supported: {list(TANH_NORMAL_ACTIVATIONS)})"
                )
        else:
            checks = {
                "format_version": FORMAT_VERSION,
                "policy": "MlpPolicy",
                "activation": "tanh",
                "distribution": "diag_gaussian",
                "output": "clip",
            }
        for key, want in checks.items():
            if arch.get(key) != want:
                fail(f"unsupported architecture: {key} = {arch.get(key)!r} (supported: {want!r})")
        net = arch.get("net_arch_pi")
        sizes = [arch.get("obs_size"), *(net if isinstance(net, list) else [None])]
        sizes.append(arch.get("action_size"))
        if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 1 for s in sizes):
            fail(f"bad sizes in architecture: net_arch_pi {net!r}, obs/action sizes")
        expected = {f"hidden_{k}_{p}" for k in range(len(net)) for p in ("weight", "bias")}
        if tanh_normal:
            expected |= {"output_weight", "output_bias", "action_low", "action_high"}
        else:
            expected |= {"action_weight", "action_bias", "log_std", "action_low", "action_high"}
        expected.add("architecture")
        stamp = _read_stamp(data, source)
        expected.add(STAMP_KEY)
        if set(data) != expected:
            fail(
                f"arrays {sorted(set(data) - expected)} unexpected, {sorted(expected - set(data))} "
                "missing"
            )

        def arr(key, shape):
            a = data[key]
            if a.dtype.kind != "f" or a.shape != shape:
                fail(f"{key} must be a float array of shape {shape}, got {a.dtype} {a.shape}")
            if not np.all(np.isfinite(a)):
                fail(f"{key} holds NaN or infinity")
            return a.astype(np.float32)

        layers = []
        for k in range(len(net)):
            layers.append(
                (
                    arr(f"hidden_{k}_weight", (sizes[k + 1], sizes[k])),
                    arr(f"hidden_{k}_bias", (sizes[k + 1],)),
                )
            )
        m = sizes[-1]
        low, high = arr("action_low", (m,)), arr("action_high", (m,))
        if not np.all(low < high):
            fail("action_low must be below action_high")
        if not tanh_normal:
            action = (arr("action_weight", (m, sizes[-2])), arr("action_bias", (m,)))
            return cls(layers, action, arr("log_std", (m,)), low, high, arch, stamp)
        output = (arr("output_weight", (2 * m, sizes[-2])), arr("output_bias", (2 * m,)))
        scale = []
        for key, lowest in (("scale_shift", -math.inf), ("scale_min", 0.0), ("scale_lb", 0.0)):
            v = arch.get(key)
            if not (_finite_number(v) and v >= lowest):
                fail(f"architecture: {key} must be a finite number >= {lowest}, got {v!r}")
            scale.append(np.float32(v))
        eps = arch.get("tanh_eps")
        if not (_finite_number(eps) and 0.0 <= eps < 1.0):
            fail(f"architecture: tanh_eps must be a number in [0, 1), got {eps!r}")
        return cls(layers, output, None, low, high, arch, stamp, scale=tuple(scale))

    def _features(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        for w, b in self.hidden:
            x = self._activation(x @ w.T + b)
        w, b = self.action
        return x @ w.T + b

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """For ``(B, obs_size)`` inputs: the Gaussian's mean (the network output, unclipped;
        for ``TanhNormalMlp`` the location ``loc`` before the tanh)."""
        out = self._features(obs)
        return out[..., : self.action_size] if self._scale is not None else out

    def loc_scale(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``TanhNormalMlp``: the Normal's ``loc`` and ``scale`` before the tanh."""
        if self._scale is None:
            raise ValueError(f"loc_scale is defined for {TANH_NORMAL_POLICY} only")
        out = self._features(obs)
        loc, s = out[..., : self.action_size], out[..., self.action_size :]
        shift, smin, lb = self._scale
        scale = np.logaddexp(np.float32(0), s + shift).astype(np.float32) + smin
        return loc, np.maximum(scale, lb)

    def act(self, obs: np.ndarray, deterministic: bool = True, rng=None) -> np.ndarray:
        """The policy's action for ``(B, obs_size)`` inputs. ``MlpPolicy``: SB3's ``predict``
        for a Box action space, the mean (or a sample, mean + ``exp(log_std)`` times standard
        normals from ``rng``) clipped to the action bounds. ``TanhNormalMlp``: the tanh of the
        location (or of a sample of the Normal) mapped onto the bounds (class docstring)."""
        if not deterministic and rng is None:
            raise ValueError("stochastic actions need a generator (rng)")
        if self._scale is not None:
            loc, scale = self.loc_scale(obs)
            if not deterministic:
                loc = loc + scale * rng.standard_normal(loc.shape).astype(np.float32)
            t = np.clip(np.tanh(loc), -self._lim, self._lim)
            return self._mid + self._half * t
        mu = self.mean(obs)
        if not deterministic:
            mu = mu + self.std * rng.standard_normal(mu.shape).astype(np.float32)
        return np.clip(mu, self.low, self.high)


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, np.float32(0))


class ObsNormalization:
    """``VecNormalize``'s observation normalisation: ``clip((obs - mean) / sqrt(var + eps),
    -clip_obs, clip_obs)`` in float64, returned as float32 (as SB3 does)."""

    def __init__(self, mean=None, var=None, clip_obs: float = 10.0, epsilon: float = 1e-8,
                 stamp: dict | None = None):  # fmt: skip
        self.stamp = stamp  # the export_stamp of its file (check_same_export)
        self.mean, self.var = mean, var
        self.clip_obs, self.epsilon = clip_obs, epsilon
        self.scale = None if var is None else np.sqrt(var + epsilon)

    @property
    def size(self) -> int | None:
        return None if self.mean is None else self.mean.shape[0]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if self.mean is None:
            return obs.astype(np.float32)
        return np.clip((obs - self.mean) / self.scale, -self.clip_obs, self.clip_obs).astype(
            np.float32
        )

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray], source) -> ObsNormalization:
        def fail(msg):
            raise ValueError(f"{source}: {msg}")

        stamp = _read_stamp(data, source)
        norm = data.get("norm_obs")
        if norm is None or norm.shape != () or norm.dtype != bool:
            fail("norm_obs must be a boolean")
        if not bool(norm):
            return cls(stamp=stamp)

        def scalar(key):
            a = data.get(key)
            if a is None or a.shape != () or a.dtype.kind != "f":
                fail(f"{key} must be a float scalar")
            v = float(a)
            if not (math.isfinite(v) and v > 0):
                fail(f"{key} must be finite and > 0, got {v}")
            return v

        mean, var = data.get("obs_mean"), data.get("obs_var")
        for key, a in (("obs_mean", mean), ("obs_var", var)):
            if a is None or a.ndim != 1 or a.dtype.kind != "f" or not np.all(np.isfinite(a)):
                fail(f"{key} must be a finite 1-D float array")
        if mean.shape != var.shape or np.any(var < 0):
            fail("obs_mean and obs_var must have one shape, obs_var >= 0")
        return cls(mean.astype(np.float64), var.astype(np.float64), scalar("clip_obs"),
                   scalar("epsilon"), stamp)  # fmt: skip


def read_policy(run_dir: str | Path, tag: str = "best") -> MlpActor:
    """The actor of ``policy_<tag>.npz`` (plain arrays only; ``ValueError`` naming the file
    if it is missing, unreadable or not an architecture this loader runs)."""
    path = policy_path(run_dir, tag)
    return MlpActor.from_arrays(_load_npz(path, f"the run's {tag} policy"), path)


def read_normalization(run_dir: str | Path, tag: str = "best") -> ObsNormalization:
    """The observation normalisation of ``normalization_<tag>.npz``."""
    path = normalization_path(run_dir, tag)
    return ObsNormalization.from_arrays(_load_npz(path, f"the {tag} policy's statistics"), path)


def check_same_export(
    run_dir: str | Path, tag: str, actor: MlpActor, normalize: ObsNormalization
) -> None:
    """``ValueError`` naming both files unless ``actor`` (read from ``policy_<tag>.npz``) and
    ``normalize`` (from ``normalization_<tag>.npz``) carry the same ``export_stamp``, i.e.
    were written by one :func:`export_policy` call (not a new policy with the statistics of
    an older export, as a read during training can see)."""
    p, n = policy_path(run_dir, tag), normalization_path(run_dir, tag)
    for path, stamp in ((p, actor.stamp), (n, normalize.stamp)):
        if stamp is None:
            raise ValueError(f"{path}: no {STAMP_KEY}, so it cannot be paired with {p} / {n}")
    if actor.stamp != normalize.stamp:
        raise ValueError(
            f"{p} (export {actor.stamp}) and {n} (export {normalize.stamp}) are not from the same "
            "export: the policy and its statistics do not belong together (was the run being "
            "written, e.g. by a training still running? load it again once it is done)"
        )


def check_output_folder(out: Path, what: str) -> None:
    """``out`` is a folder files can be written into, or one that can be created: tried, not
    guessed (permissions, read-only or virtual file systems such as ``/proc``), by creating
    and removing a temporary file in ``out`` or a temporary folder in its nearest existing
    parent. ``ValueError`` naming ``what`` otherwise; nothing is left behind."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{what} {out} exists and is not a folder")
    parent = out
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{what} {out}: {parent} is not a folder")
    try:
        if parent == out:
            fd, probe = tempfile.mkstemp(prefix=".cotransport-probe-", dir=out)
            os.close(fd)
            os.unlink(probe)
        else:
            os.rmdir(tempfile.mkdtemp(prefix=".cotransport-probe-", dir=parent))
    except OSError as exc:
        doing = "write files in" if parent == out else f"create a folder in {parent} for"
        raise ValueError(f"{what} {out}: cannot {doing} it ({exc.strerror or exc})") from None
