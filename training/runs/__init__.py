"""Run folders: the one package that reads and writes their files, for every trainer.

A run folder written by a trainer (``training.trainers``: SB3's modes, RLlib, BenchMARL) holds
two kinds of files.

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
``mode``             ``"single"``, ``"multi"``, ``"residual"``, ``"mappo"`` or ``"recurrent"``
                     (how the policy acts; a SAC run, ``train_ppo --mode sac``, is
                     ``"single"`` with ``"algorithm": "sac"``)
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

Modules: :mod:`~training.runs.record` (the record), :mod:`~training.runs.export` (the policy
files, their stamp, the numpy actor), :mod:`~training.runs.files` (atomic writes, the output
probe), :mod:`~training.runs.overwrite` (``--overwrite``'s rule), :mod:`~training.runs.history`
(the training-time evaluations), :mod:`~training.runs.stop_signals` (SIGINT/SIGTERM end a run
with its folder written). None of them imports a training library (torch, SB3, Ray, BenchMARL):
a trainer's adapter turns its model into arrays and writes them through :func:`write_export`.
"""

from training.runs.export import (
    NO_NORMALIZATION,
    LstmActor,
    MlpActor,
    ObsNormalization,
    actor_from_arrays,
    check_same_export,
    new_stamp,
    normalization_path,
    policy_path,
    read_normalization,
    read_policy,
    stamped_export,
    write_export,
)
from training.runs.files import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_npz,
    atomic_write_text,
    atomic_writer,
    check_output_folder,
    empty_folder,
)
from training.runs.history import History
from training.runs.overwrite import check_overwritable
from training.runs.record import (
    FORMAT_VERSION,
    LSTM_POLICY,
    MODES,
    OLD_FORMAT_ENV_ID,
    PER_AGENT_MODES,
    RECORD_NAME,
    RECURRENT_MODES,
    REQUIRED_RECORD_KEYS,
    SQUASHED_GAUSSIAN_POLICY,
    STAMP_KEY,
    SUPPORTED_ACTIVATIONS,
    TAGS,
    TANH_NORMAL_ACTIVATIONS,
    TANH_NORMAL_POLICY,
    current_env_id,
    expected_sizes,
    group_name,
    make_record,
    read_record,
    read_record_json,
    record_config,
    row_label,
    seeds_used,
    write_record,
)
from training.runs.stop_signals import EXIT_INTERRUPTED, EXIT_TERMINATED, Stopped, StopSignals

__all__ = [
    "EXIT_INTERRUPTED",
    "EXIT_TERMINATED",
    "FORMAT_VERSION",
    "LSTM_POLICY",
    "MODES",
    "NO_NORMALIZATION",
    "OLD_FORMAT_ENV_ID",
    "PER_AGENT_MODES",
    "RECORD_NAME",
    "RECURRENT_MODES",
    "REQUIRED_RECORD_KEYS",
    "SQUASHED_GAUSSIAN_POLICY",
    "STAMP_KEY",
    "SUPPORTED_ACTIVATIONS",
    "TAGS",
    "TANH_NORMAL_ACTIVATIONS",
    "TANH_NORMAL_POLICY",
    "History",
    "LstmActor",
    "MlpActor",
    "ObsNormalization",
    "StopSignals",
    "Stopped",
    "actor_from_arrays",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_npz",
    "atomic_write_text",
    "atomic_writer",
    "check_output_folder",
    "check_overwritable",
    "check_same_export",
    "current_env_id",
    "empty_folder",
    "expected_sizes",
    "group_name",
    "make_record",
    "new_stamp",
    "normalization_path",
    "policy_path",
    "read_normalization",
    "read_policy",
    "read_record",
    "read_record_json",
    "record_config",
    "row_label",
    "seeds_used",
    "stamped_export",
    "write_export",
    "write_record",
]

#: Names of earlier versions that moved to a trainer's adapter (SB3's model export needs torch and
#: SB3, which this package does not import): found there on first use.
_MOVED = {name: "training.trainers.sb3.export" for name in ("export_policy", "exported_policy",
                                                           "export_arrays")}  # fmt: skip


def __getattr__(name: str):
    if name in _MOVED:
        import importlib

        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module 'training.runs' has no attribute {name!r}")
