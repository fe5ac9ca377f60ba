"""Compare policies on seeded evaluation suites, one per scenario, under the same reward.

    python -m training.compare [--scenario NAME|all] [--episodes 24] [--seed-base 1000000]
        [--runs RUN ...] [--group RUN RUN ... [--group ...]] [--control-dt 0.05]
        [--out outputs/compare] [--no-plots]
    python -m training.compare --scenario all --no-plots   # every scenario, the shipped runs
    cotransport-compare --episodes 8 --no-plots            # a quicker look

**Policies.** The QP baseline with the paper's gains, the QP baseline with gains tuned for the
control period and the scenario (``training/configs/tuned_gains*.json``, from
``training.gain_search``), every trained policy given with ``--runs`` or ``--group`` (folders
written by ``training.train_ppo``), the zero policy and (with ``--random``) a random policy.
Row labels start with ``QP, paper gains``, ``QP, tuned gains``, ``PPO single``, ``PPO multi``,
``PPO residual``, ``MAPPO``, ``zero``, ``random``.

**Scenarios.** ``--scenario NAME`` (one of :data:`cotransport_env.task.SCENARIO_NAMES`,
default ``nominal``, the paper's task) or ``all`` (each of them, in that order). A scenario's
suite (:func:`training.evaluation.evaluation_suite`) is the paper's scenario (seed
``--seed-base``, default :data:`training.evaluation.EVAL_SEED`) plus ``--episodes`` seeded
random episodes (seeds ``--seed-base + 1`` on), with ``scenario=NAME`` in the config of every
episode: every scenario plays the same starts and commands, and every policy the same
episodes. The tuned baseline on scenario ``S`` uses the checked-in gains tuned on ``S``
(:func:`training.gains.tuned_gains_path`); a scenario without them is an error naming the
missing file and the command that writes it, never the paper's gains in their place.
``--gains FILE`` plays the gains of FILE on every scenario of the run (a result of
``gain_search`` only on the scenario it was tuned on; a file of bare gains on any),
``--no-tuned`` leaves the tuned baseline (and the statistics against it) out.

**Many seeds per policy.** One row of the table is one policy; its numbers pool all of its
training seeds and episodes. Two ways to give one:

- ``--runs PATH ...``: each PATH is one row, either a run folder (one seed) or a folder of
  seed runs: subfolders ``seed*/`` holding one run each, the layout of
  ``training/models/<mode>/seed<k>/``. Without ``--runs`` and ``--group`` the table has
  exactly the shipped policies, :data:`SHIPPED_RUNS` in ``training/models/``, each a run
  folder or a folder of seed runs (:func:`shipped_runs`).
- ``--group RUN RUN ...`` (repeatable): run folders anywhere (``train_ppo``'s default
  ``runs/<mode>-<seed>`` included: ``--group runs/single-*``) as one row.

A group is declared, never guessed from the records: grouping every run whose record matches
another's would make one mistyped hyperparameter an extra row, or, with a looser match, merge
two trainings silently; a declared group is checked instead. Its runs must have records
(``args.json``) that are equal except for the training seed and bookkeeping
(:data:`GROUP_MAY_DIFFER`: the command line, which holds paths and the seed, and every option
that shapes training is recorded again as what it gave: env config, hyperparameters, gains,
mode, env id, package version), each must record its seed (``args.seed``), the seeds must be
distinct, runs stopped early (``train_summary.json``: ``interrupted`` or ``diverged``) are not
mixed with finished ones (their row's label says ``, interrupted`` or ``, diverged``), and a
run folder may be in one row only; anything else is an error naming the
runs and the first field that differs (to compare runs that differ, give them as separate
rows). ``--runs`` may be given more than once: its rows add up.

**Statistics** (:mod:`training.statistics`; the score matrix of a policy on a scenario is its
per-episode mean tracking error, ``(seeds, episodes)``, one row for a deterministic policy; the
episodes are rliable's tasks). Per scenario and policy: the interquartile mean (IQM) with a 95%
stratified bootstrap CI that resamples episodes and, within each, seeds (so a deterministic
policy's CI is over episodes too, not zero); against the tuned QP of the same scenario, paired
by episode seed: the difference of the mean errors (m/s, negative is better) and the same
relative to the tuned QP's mean (``-0.3``: 30% below it), and the probability of improvement
``P(error < tuned QP's error on the same episode)``, each with its 95% CI from one paired
bootstrap. "30% below the tuned QP with a CI of the difference excluding zero" reads
``rel_diff_to_tuned_qp <= -0.3`` and ``diff_to_tuned_qp_ci_high < 0`` (the markdown table
shows the relative difference: every bootstrap replicate has the same sign in both, so their
CIs exclude zero together, up to the interpolation between two replicates at a bound).
``--bootstrap-reps`` replicates (default 2000), a fixed bootstrap seed: the same inputs give
the same table. The normal-approximation columns of earlier versions stay: mean return, mean
/ steady-state (t >= 5 s) / 95th-percentile tracking error with 95% CIs (over all
seed-episodes), episodes lost; ``seeds`` and ``training_seeds`` say what a row pools. An
episode that ended early (``lost``) scores the mean error of the steps it ran: read the
error columns beside ``lost``.

**Outputs** in ``--out``: ``results.csv``, one row per (scenario, policy) with the columns
:data:`COLUMNS`; ``results.md``, one table per scenario; per scenario (file suffix
``_<scenario>``, none for ``nominal``) ``tracking_error_paper.png`` (error over time on the
paper's scenario, first seed of each policy), ``trajectories_paper.png`` (object paths side
by side) and ``performance_profile.png`` (fraction of seed-episodes whose mean error is at
most tau, with 95% CI bands).

**What is refused.** Every policy is played on the suite's env config and scored with the
suite's reward, whatever a run was trained with. A run's recorded config (``args.json``) is
compared with the suite's field by field (:func:`config_differences`): a field that gives an
action, an observation or the physics its meaning (:data:`MUST_MATCH`, and the physics
substep) must be the same, or the run is refused naming the field and both values; a field of
the training task that the suite sets for everyone (:data:`SUITE_SETS`: control period,
command, start, noise, episode length, termination and penalty settings; and
:data:`SCENARIO_SETS`: the scenario and its knobs) may differ, and then the row label says so
(``PPO single, trained at dt=0.05, trained on scenario=hard, trained with
tracking_tolerance=0 (here 0.1)``). Two rows whose labels would be the same are told apart by
the paths given; one folder given twice is refused.

Every argument is checked and every run loaded, for every scenario, before anything is
evaluated or written: a bad option (an unknown ``--scenario``, listing the valid ones;
``--episodes`` below 1), a run folder that cannot be loaded (missing, corrupted or old-format
files), a group of runs that differ in more than the seed, or missing tuned gains is an error
naming it (exit status 2), never a silently smaller table. A missing or incomplete shipped
run is an error naming the missing file.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shlex
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from baselines.qp_controller import PAPER_GAINS, QPController
from baselines.tables import markdown_table, write_csv
from cotransport_env import task
from cotransport_env.config import OBSERVATION_OPTIONS
from training import MODELS_DIR
from training import runs as runs_module
from training.cli import positive_int, read_json_object
from training.evaluation import (
    EVAL_SEED,
    GAIN_SEARCH_SEED,
    STEADY_FROM_SECONDS,
    EpisodeResults,
    Suite,
    evaluate_policy_on,
    evaluation_suite,
    statistics,
    summarize_episodes,
)
from training.evaluation.gains import read_gains, tuned_gains_path
from training.policies import RandomPolicy, ZeroPolicy, load_run
from training.runs import check_output_folder, current_env_id, group_name, row_label
from training.runs.stop_signals import Stopped, StopSignals

#: ``results.csv``: the scenario and the policy, the normal-approximation metrics of earlier
#: versions, then the statistics (:mod:`training.statistics`; ``*_tuned_qp``: against the
#: tuned QP of the same scenario, empty without one), then the training seeds pooled in the row.
COLUMNS = [
    "scenario",
    "policy",
    "seeds",
    "mean_tracking_error",
    "mean_tracking_error_ci95",
    "steady_tracking_error",
    "steady_tracking_error_ci95",
    "p95_tracking_error",
    "steady_command_change",
    "steady_command_change_ci95",
    "mean_return",
    "mean_return_ci95",
    "episodes_lost",
    "episodes",
    "iqm_tracking_error",
    "iqm_tracking_error_ci_low",
    "iqm_tracking_error_ci_high",
    "diff_to_tuned_qp",
    "diff_to_tuned_qp_ci_low",
    "diff_to_tuned_qp_ci_high",
    "rel_diff_to_tuned_qp",
    "rel_diff_to_tuned_qp_ci_low",
    "rel_diff_to_tuned_qp_ci_high",
    "prob_improvement_over_tuned_qp",
    "prob_improvement_over_tuned_qp_ci_low",
    "prob_improvement_over_tuned_qp_ci_high",
    "training_seeds",
]
#: How the tuned baseline's row label starts (the reference of the statistics).
TUNED_LABEL = "QP, tuned gains"
#: What a learned row's label says of a run trained on another preset (``TRAINED_ON + "hard"``).
TRAINED_ON = ", trained on scenario="
#: The delay-compensating baseline's row (baselines.predictor), on scenarios with a delay.
PREDICTOR_LABEL = "QP + predictor, tuned"
#: The failover baseline's row (baselines.failover), on planar scenarios with robot failures.
FAILOVER_LABEL = "QP + failover, tuned"
#: The row labels SB3's modes record (kept for code of earlier versions; compare reads the
#: record's ``label``).
MODE_LABELS = dict(runs_module.record.LEGACY_SB3_LABELS)
#: How the baselines' row labels start (every other row is a trained policy's).
BASELINE_LABELS = ("QP, ", "QP + predictor", "QP + failover", "zero", "random")
#: The seed of every bootstrap (the same inputs give the same table).
BOOTSTRAP_SEED = 0


def _tuned_gains(
    control_dt: float, path: Path | None = None, scenario: str = "nominal", predictor: bool = False,
    failover: bool = False,
) -> dict:  # fmt: skip
    """:func:`training.gains.read_gains` of ``path`` (or of the checked-in gains for
    ``control_dt`` and ``scenario``, then its error also says how to leave the tuned baseline
    out); ``predictor``: the predictor QP's gains and delay; ``failover``: the failover QP's."""
    try:
        return read_gains(path, control_dt, scenario=scenario, predictor=predictor,
                          failover=failover)  # fmt: skip
    except ValueError as exc:
        if path is not None:
            raise
        raise ValueError(f"{exc}; or leave the tuned baseline out with --no-tuned") from None


_UNSET = object()


def _predictor_label(gains: dict) -> str:
    return (
        f"{PREDICTOR_LABEL} (delay={gains['delay']}, k_v={gains['velocity_gain']:g}, "
        f"k_p={gains['position_gain']:g})"
    )


def predictor_policy(config, gains: dict):
    """The predictor QP on ``config`` (observing the pending actions of its longest delay;
    an evaluation gives it that option: the episodes are the same)."""
    from baselines.predictor import PredictorQPController, predictor_config

    kw = {k: gains[k] for k in ("velocity_gain", "position_gain")}
    return PredictorQPController(predictor_config(config), gains["delay"], **kw)


def has_failover(config) -> bool:
    """Whether ``config``'s suite has the failover QP's row: robot failures, planar."""
    return bool(config.robot_failure) and config.dim == 2


def _failover_label(gains: dict) -> str:
    return f"{FAILOVER_LABEL} (k_v={gains['velocity_gain']:g}, k_p={gains['position_gain']:g})"


def failover_policy(config, gains: dict):
    """The failover QP on ``config`` (observing the robots' velocities; an evaluation gives it
    that option: the episodes are the same)."""
    from baselines.failover import FailoverQPController, failover_config

    kw = {k: gains[k] for k in ("velocity_gain", "position_gain")}
    return FailoverQPController(failover_config(config), **kw)


#: ``TransportConfig.to_record()`` fields that give an action (``max_robot_speed`` scales it),
#: an observation (its layout) or the physics (contact geometry and stiffness, the directions
#: ``l_i`` that multi-agent observations and the residual's QP base use) their meaning: a run
#: is evaluated only on a suite with the same values. Any field in none of the tuples (a field
#: a later version adds) must match too. ``physics_dt``/``n_substeps``: see
#: :func:`config_differences`.
MUST_MATCH = ("n_robots", "dim", "robot_radius", "object_radius", "contact_gain",
              "contact_directions", "max_robot_speed")  # fmt: skip
#: Fields of the training task that the suite sets for every policy: a run trained with other
#: values is played with the suite's (e.g. the 0.01 s table plays the 0.05 s runs at 0.01 s)
#: and its row label names each difference.
SUITE_SETS = ("control_dt", "episode_seconds", "command", "start", "start_position_noise",
              "start_velocity_noise", "max_separation", "max_object_speed",
              "lost_contact_seconds", "tracking_tolerance", "action_penalty",
              "penetration_penalty", "termination_penalty")  # fmt: skip
#: The scenario and its knobs (:data:`cotransport_env.task.KNOBS`), which the suite sets for
#: every policy too: a run trained on ``hard`` is played on ``nominal`` (and the reverse), its
#: label says ``trained on scenario=hard``, and a knob only where it differs from what the two
#: scenarios give it.
SCENARIO_SETS = ("scenario", *(knob.name for knob in task.KNOBS))
_PHYSICS_STEP = ("physics_dt", "n_substeps")
#: Derived keys of a config record that say how it was built, not what it simulates.
BOOKKEEPING = ("knobs_given",)
#: What a policy observes beyond the built-in fields (the config's observation options): a run
#: keeps its own in every suite (they change no episode: ``evaluate_policy_on``), and its row
#: label names them (``, observing last 2 actions``).
OWN_OBSERVATION = OBSERVATION_OPTIONS
#: The policies of the default table, in this order, in ``training/models/``
#: (:func:`shipped_runs`): each a run folder or a folder of seed runs ``seed*/``.
SHIPPED_RUNS = ("nominal/single", "nominal/residual", "nominal/mappo", "hard/single",
                "hard/residual", "hard/mappo")  # fmt: skip
#: What a shipped run folder must hold (what ``load_run`` reads).
SHIPPED_FILES = ("args.json", "policy_best.npz", "normalization_best.npz")

#: Top-level keys of a run record (``args.json``) in which the seeds of one group may differ:
#: ``args`` is the command line (the seed, paths, progress bar, verbosity; every option of it
#: that shapes training is recorded again as what it gave: ``env_config``,
#: ``hyperparameters``, ``gains``, ``mode``, ``observe_others``, ...), ``gains_source`` where
#: the gains came from (their values are compared), ``resumed_from`` a resumption's history
#: (the budget is in ``hyperparameters``), ``conversion`` an old-format run's original,
#: ``run_id`` the random id every run stamps into its record and model zips.
GROUP_MAY_DIFFER = ("args", "gains_source", "resumed_from", "conversion", "run_id", "seeds_used")
# Subfolders of a folder of seed runs.
_SEED_FOLDER = re.compile(r"seed(\d*)")


def _same(a, b) -> bool:
    """Record values equal (numbers to 1e-9 relative: a recomputed default may differ in the
    last bit)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if _number(a) and _number(b):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    return type(a) is type(b) and a == b


def _number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _fmt(value) -> str:
    """A record value, short: ``0.05``, ``circle(speed=[0.5, 1], radius=[1.5, 5])``."""
    if isinstance(value, dict):
        args = ", ".join(f"{k}={_fmt(v)}" for k, v in value.items() if k != "name")
        name = str(value.get("name", ""))
        return f"{name}({args})" if args else name
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:.10g}"
    return str(value)


def config_differences(trained, suite) -> dict[str, tuple]:
    """How a run's recorded config ``trained`` differs from the suite's ``suite`` (both
    ``TransportConfig``), compared field by field on their ``to_record()`` dicts:
    ``{field: (trained value, suite value)}`` for the fields the suite sets for everyone
    (:data:`SUITE_SETS`, :data:`SCENARIO_SETS`), in record order.

    ``ValueError`` naming the field and both values for any other difference
    (:data:`MUST_MATCH`, unknown fields, a key one record lacks) and for another physics
    substep: at the same ``control_dt`` and ``contact_gain_scale`` both must integrate with
    the same ``n_substeps``; at another ``control_dt`` or ``contact_gain_scale`` (the default
    substep follows the period and the stiffest contact a scenario can draw) ``physics_dt``
    must be the same (``None`` in both: each config's default substep, chosen by the same
    accuracy rule).

    >>> from cotransport_env import TransportConfig
    >>> config_differences(TransportConfig(tracking_tolerance=0.0), TransportConfig())
    {'tracking_tolerance': (0.0, 0.1)}
    >>> config_differences(TransportConfig(n_robots=4), TransportConfig())  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ValueError: trained with n_robots=4, the suite has n_robots=3: n_robots changes what ...
    """
    a, b = trained.to_record(), suite.to_record()
    differences = {}
    for name in dict.fromkeys([*a, *b]):
        if name in _PHYSICS_STEP or name in BOOKKEEPING or name in OWN_OBSERVATION:
            continue
        if name not in a or name not in b:
            raise ValueError(
                f"the run's config record {'lacks' if name not in a else 'has'} the field "
                f"{name!r} (the suite's {'has' if name in b else 'lacks'} it)"
            )
        if _same(a[name], b[name]):
            continue
        if name not in SUITE_SETS and name not in SCENARIO_SETS:
            raise ValueError(
                f"trained with {name}={_fmt(a[name])}, the suite has {name}={_fmt(b[name])}: "
                f"{name} changes what the policy's actions, observations or physics mean, so "
                "its numbers on this suite would be wrong (evaluate it on a suite with its "
                f"{name})"
            )
        differences[name] = (a[name], b[name])
    if "control_dt" not in differences and "contact_gain_scale" not in differences:
        if trained.n_substeps != suite.n_substeps:
            raise ValueError(
                f"trained with n_substeps={trained.n_substeps} (physics_dt="
                f"{_fmt(trained.physics_dt)}), the suite has n_substeps={suite.n_substeps} "
                f"(physics_dt={_fmt(suite.physics_dt)}) at control_dt={_fmt(suite.control_dt)}: "
                "another physics substep is other physics"
            )
    elif not _same(a.get("physics_dt"), b.get("physics_dt")):
        raise ValueError(
            f"trained with physics_dt={_fmt(a.get('physics_dt'))}, the suite has physics_dt="
            f"{_fmt(b.get('physics_dt'))}: another physics substep is other physics"
        )
    return differences


@dataclass
class RunGroup:
    """The run folders of one row: one per training seed (a single run: one folder).
    ``name`` and ``path`` are what its label says (the folder's name, or the members'; the
    path given, or the members'), ``given`` how the command line named it."""

    runs: list[Path]
    name: str
    path: str
    given: str


def _seed_key(folder: Path):
    digits = _SEED_FOLDER.fullmatch(folder.name).group(1)
    return (int(digits) if digits else -1, folder.name)


def seed_folders(folder: Path) -> list[Path]:
    """The ``seed*/`` subfolders of ``folder`` (a folder of seed runs), by seed number; ``[]``
    for a run folder or any other."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = [d for d in folder.iterdir() if d.is_dir() and _SEED_FOLDER.fullmatch(d.name)]
    return sorted(found, key=_seed_key)


def run_group(path: Path) -> RunGroup:
    """What ``--runs PATH`` names: a folder of seed runs (``seed*/`` subfolders) as one group,
    anything else as one run (``load_run`` says what is wrong with it). ``ValueError`` for a
    folder that is both a run (``args.json``) and a folder of seed runs."""
    path = Path(path)
    seeds = seed_folders(path)
    if seeds and (path / "args.json").exists():
        raise ValueError(
            f"run {path}: holds both a run (args.json) and seed runs ({seeds[0].name}/...); "
            "give the run or the seed runs (--group)"
        )
    return RunGroup(seeds or [path], path.name, str(path), str(path))


def explicit_group(paths) -> RunGroup:
    """What ``--group RUN RUN ...`` names: these run folders as one group. Seed folders of one
    folder (``a/single/seed0 a/single/seed1``) are labelled as that folder is with ``--runs``
    (the study names exactly the seeds it trained this way)."""
    paths = [Path(p) for p in paths]
    parents = {p.parent for p in paths}
    if len(parents) == 1 and all(_SEED_FOLDER.fullmatch(p.name) for p in paths):
        (parent,) = parents
        return RunGroup(paths, parent.name, str(parent),
                        "--group " + " ".join(str(p) for p in paths))  # fmt: skip
    return RunGroup(
        paths,
        ", ".join(p.name for p in paths),
        ", ".join(str(p) for p in paths),
        "--group " + " ".join(str(p) for p in paths),
    )


def _first_difference(a, b, where: str = ""):
    """``(field, value in a, value in b)`` of the first difference of two record values
    (dotted path; numbers equal to 1e-9 relative), or ``None``."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in dict.fromkeys([*a, *b]):
            field = f"{where}.{key}" if where else str(key)
            if key not in a or key not in b:
                return field, a.get(key, "(missing)"), b.get(key, "(missing)")
            found = _first_difference(a[key], b[key], field)
            if found:
                return found
        return None
    return None if _same(a, b) else (where, a, b)


def _summary(run: Path) -> dict:
    """A run's ``train_summary.json`` (``{}`` without a readable one)."""
    try:
        return read_json_object(run / "train_summary.json", "train_summary")
    except ValueError:
        return {}


def _stopped_early(run: Path) -> dict:
    """How a run's training ended early, as the group check compares it: ``interrupted``
    (a signal stopped it) and ``diverged`` (its weights went non-finite)."""
    summary = _summary(run)
    return {"interrupted": summary.get("interrupted"), "diverged": bool(summary.get("diverged"))}


def _early_stop_label(run: Path) -> str:
    """``", interrupted"`` or ``", diverged"`` for a run that did not finish its training
    (``train_summary.json``), ``""`` otherwise: its row is not a finished training's result."""
    summary = _summary(run)
    if summary.get("diverged"):
        return ", diverged"
    return ", interrupted" if summary.get("interrupted") else ""


def check_seed_group(group: RunGroup, records: list[dict]) -> list[int | None]:
    """The training seeds of ``group``'s runs (``records``: their ``args.json``); ``None`` for a
    single run without one. ``ValueError`` naming the runs and the field for a group whose
    records differ in more than :data:`GROUP_MAY_DIFFER` or that mixes runs stopped early
    (``train_summary.json`` says ``interrupted`` or ``diverged``) with finished ones, a run
    without a seed and a seed given twice."""
    seeds = [(r.get("args") or {}).get("seed") for r in records]
    if len(records) == 1:
        return seeds
    what = f"run group {group.given}"
    first = {k: v for k, v in records[0].items() if k not in GROUP_MAY_DIFFER}
    first["train_summary.json"] = _stopped_early(group.runs[0])
    for run, record, seed in zip(group.runs, records, seeds, strict=True):
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValueError(
                f"{what}: {run} records no training seed (args.seed in its args.json is "
                f"{seed!r}); the runs of one row are seeds of one training"
            )
        other = {k: v for k, v in record.items() if k not in GROUP_MAY_DIFFER}
        other["train_summary.json"] = _stopped_early(run)
        found = _first_difference(first, other)
        if found:
            field, x, y = found
            raise ValueError(
                f"{what}: {group.runs[0]} and {run} differ in {field} ({_fmt(x)} vs "
                f"{_fmt(y)}), not only in the seed; runs that differ are separate rows "
                "(--runs)"
            )
    twice = sorted({s for s in seeds if seeds.count(s) > 1})
    if twice:
        runs = [str(r) for r, s in zip(group.runs, seeds, strict=True) if s == twice[0]]
        raise ValueError(f"{what}: seed {twice[0]} twice ({', '.join(runs)})")
    return seeds


def is_learned(label: str) -> bool:
    """Whether a row of the table is a trained policy's (not a baseline's)."""
    return not label.startswith(BASELINE_LABELS)


def observing_label(config) -> str:
    """What a run observes beyond the built-in fields, for its row label."""
    parts = []
    if config.observe_last_actions:
        k = config.observe_last_actions
        parts.append(f"last {k} action{'s' if k > 1 else ''}")
    if config.observe_robot_velocity:
        parts.append("robot velocities")
    return f", observing {' and '.join(parts)}" if parts else ""


def _run_label(group: RunGroup, policy, differences: dict, by_path: bool) -> str:
    # The record carries the label (training.runs.row_label): compare names no trainer.
    record = getattr(policy, "record", None) or {}
    mode = row_label(record)
    if by_path:
        label = f"{mode} ({group.path})"
    else:
        label = mode + ("" if group.name == group_name(record) else f" ({group.name})")
    # the group check keeps a row's runs alike in this: its first run speaks for the row
    label += _early_stop_label(group.runs[0])
    label += observing_label(policy.config)
    if "control_dt" in differences:
        label += f", trained at dt={_fmt(differences['control_dt'][0])}"
    if policy.env_id != current_env_id():
        label += f", trained on {policy.env_id}"
    shown = dict(differences)
    shown.pop("control_dt", None)
    if "scenario" in differences:
        trained, here = shown.pop("scenario")
        label += TRAINED_ON + trained
        for name in [k for k in shown if k in SCENARIO_SETS]:  # knobs: what the scenarios give?
            a, b = shown[name]
            if _same(a, task.knob_values(trained)[name]) and _same(b, task.knob_values(here)[name]):
                del shown[name]
    others = [f"{k}={_fmt(a)} (here {_fmt(b)})" for k, (a, b) in shown.items()]
    if others:
        label += ", trained with " + ", ".join(others)
    # Knobs the run set off its own scenario's values: "trained on scenario=hard" alone would
    # hide a hard run without failures (the suite may have the same value, so no difference).
    trained = getattr(policy, "config", None)
    if trained is not None:
        preset = task.knob_values(trained.scenario)
        off = [f"{k.name}={_fmt(getattr(trained, k.name))}" for k in task.KNOBS
               if k.name not in shown and not _same(getattr(trained, k.name), preset[k.name])]  # fmt: skip
        if off:
            label += f", its scenario {trained.scenario} trained with " + ", ".join(off)
    return label


def build_policies(config, runs, control_dt: float, include_random: bool, gains=_UNSET,
                   allow_env_id=(), groups=(), predictor_gains=_UNSET,
                   failover_gains=_UNSET) -> dict[str, list]:  # fmt: skip
    """The rows of the table, in order, ``{label: [policy, ...]}`` (one policy per training
    seed; one for the baselines), all to be played on ``config`` (the suite's) and scored with
    its reward. ``runs``: paths, each one row (:func:`run_group`: a run or a folder of seed
    runs); ``groups``: lists of run folders, each one row (:func:`explicit_group`).
    ``gains``: the tuned QP gains, ``None`` to leave the tuned baseline out (default: the
    checked-in tuned gains for ``control_dt`` and ``config.scenario``,
    :func:`training.gains.read_gains`). ``allow_env_id`` as in
    :func:`training.policies.load_run`. ``predictor_gains``: on a scenario with an action
    delay, the gains and delay of the predictor QP's row (:data:`PREDICTOR_LABEL`,
    :class:`baselines.predictor.PredictorQPController`; default the checked-in
    ``tuned_gains_predictor_<scenario>``; ``None`` leaves it out); ``failover_gains``: on a
    planar scenario with robot failures (:func:`has_failover`), the gains of the failover
    QP's row (:data:`FAILOVER_LABEL`, :class:`baselines.failover.FailoverQPController`;
    default the checked-in ``tuned_gains_failover_<scenario>``; ``None`` leaves it out); both
    are left out with the tuned baseline.

    A row's runs are checked by :func:`check_seed_group` and compared with ``config`` by
    :func:`config_differences`; its label says how it was trained where that differs (``,
    trained at dt=0.05``, ``, trained on scenario=hard``, ``, trained with
    tracking_tolerance=0 (here 0.1)``, ``, trained on CoTransport-v0``). Rows whose labels
    would be the same get the paths given instead of the folder names (``PPO single
    (a/single)``, ``PPO single (b/single)``). ``ValueError`` naming the run for a run that
    cannot be loaded, one whose config must match and does not, a group whose runs differ in
    more than the seed, and one folder given twice."""
    policies = {"QP, paper gains (set 1)": [QPController(config, **PAPER_GAINS[1])]}
    if gains is _UNSET:
        gains = _tuned_gains(control_dt, scenario=config.scenario)
    if gains is not None:
        label = f"{TUNED_LABEL} (k_v={gains['velocity_gain']:g}, k_p={gains['position_gain']:g})"
        policies[label] = [QPController(config, **gains)]
        if config.action_delay[1] > 0:
            if predictor_gains is _UNSET:
                predictor_gains = _tuned_gains(control_dt, scenario=config.scenario, predictor=True)
            if predictor_gains is not None:
                policies[_predictor_label(predictor_gains)] = [
                    predictor_policy(config, predictor_gains)
                ]
        if has_failover(config):
            if failover_gains is _UNSET:
                failover_gains = _tuned_gains(control_dt, scenario=config.scenario, failover=True)
            if failover_gains is not None:
                policies[_failover_label(failover_gains)] = [
                    failover_policy(config, failover_gains)
                ]
    rows = [run_group(Path(run)) for run in runs] + [explicit_group(g) for g in groups]
    loaded, seen = [], {}
    for group in rows:
        members = []
        for run in group.runs:
            key = run.resolve()
            if key in seen:
                raise ValueError(f"run {run}: the same folder as run {seen[key]}, given twice")
            seen[key] = run
            try:
                members.append(load_run(run, allow_env_id=allow_env_id))
            except (OSError, KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"run {run}: {exc}") from None
        check_seed_group(group, [p.record for p in members])
        try:
            differences = config_differences(members[0].config, config)
        except ValueError as exc:
            raise ValueError(f"run {group.runs[0]}: {exc}") from None
        loaded.append((group, members, differences))
    labels = [_run_label(g, ps[0], d, by_path=False) for g, ps, d in loaded]
    clash = {label for label in labels if labels.count(label) > 1}
    labels = [
        _run_label(g, ps[0], d, by_path=True) if label in clash else label
        for (g, ps, d), label in zip(loaded, labels, strict=True)
    ]
    for (group, members, _), label in zip(loaded, labels, strict=True):
        if label in policies:  # not reached by paths that differ; never overwrite a row
            raise ValueError(f"run {group.given}: two rows would be labelled {label!r}")
        policies[label] = members
    policies["zero"] = [ZeroPolicy(config)]
    if include_random:
        policies["random"] = [RandomPolicy(config, seed=0)]
    return policies


def _training_seeds(members) -> str:
    seeds = [(getattr(p, "record", None) or {}).get("args", {}).get("seed") for p in members]
    return " ".join(str(s) for s in seeds if s is not None)


def run_comparison(suite: Suite, policies: dict, reps: int = statistics.DEFAULT_REPS):
    """Play every policy (every seed of every row) on every episode of ``suite``; return
    ``(rows, paper_runs, scores)``: one dict per row (:data:`COLUMNS`), the paper episode of
    each row's first seed (for the plots) and each row's score matrix (per-episode mean
    tracking error, ``(seeds, episodes)``)."""
    scenario = suite.groups["random"][0].scenario
    episodes = [seed for _, seeds in suite.groups.values() for seed in seeds]
    rows, paper_runs, scores = [], {}, {}
    for name, members in policies.items():
        per_seed = []
        for policy in members:
            results = [evaluate_policy_on(policy, cfg, seeds) for cfg, seeds in suite.groups.values()]  # fmt: skip
            paper_runs.setdefault(name, results[0])
            per_seed.append(_concat(results))
        scores[name] = np.stack([np.nanmean(r.tracking_error, axis=1) for r in per_seed])
        rows.append({"scenario": scenario, "policy": name, "seeds": len(members),
                     **summarize_episodes(_concat(per_seed)),
                     "training_seeds": _training_seeds(members)})  # fmt: skip
    add_statistics(rows, scores, episodes, reps)
    return rows, paper_runs, scores


def add_statistics(rows, scores: dict, episodes, reps: int = statistics.DEFAULT_REPS) -> None:
    """Add the :mod:`training.statistics` columns to each row (``scores[row["policy"]]``: its
    score matrix, columns the ``episodes`` given): the IQM with its CI, and against the row
    whose label starts with :data:`TUNED_LABEL` (NaN without one) the difference, the relative
    difference and the probability of improvement with their CIs."""
    reference = next((k for k in scores if k.startswith(TUNED_LABEL)), None)
    for row in rows:
        x = scores[row["policy"]]
        i = statistics.iqm_interval(x, reps=reps, seed=BOOTSTRAP_SEED)
        row.update(iqm_tracking_error=i.estimate, iqm_tracking_error_ci_low=i.low,
                   iqm_tracking_error_ci_high=i.high)  # fmt: skip
        if reference is None:
            versus = (statistics.Interval(math.nan, math.nan, math.nan),) * 3
        else:
            versus = statistics.compare_with_reference(
                x, scores[reference], reps=reps, seed=BOOTSTRAP_SEED,
                x_episodes=episodes, y_episodes=episodes,
            )  # fmt: skip
        for column, interval in zip(
            ("diff_to_tuned_qp", "rel_diff_to_tuned_qp", "prob_improvement_over_tuned_qp"),
            versus,
            strict=True,
        ):
            row.update({column: interval.estimate, f"{column}_ci_low": interval.low,
                        f"{column}_ci_high": interval.high})  # fmt: skip


def _concat(results):
    steps = max(r.tracking_error.shape[1] for r in results)

    def pad(a, width):
        out = np.full((a.shape[0], width, *a.shape[2:]), np.nan)
        out[:, : a.shape[1]] = a
        return out

    return EpisodeResults(
        tracking_error=np.concatenate([pad(r.tracking_error, steps) for r in results]),
        returns=np.concatenate([r.returns for r in results]),
        lost=np.concatenate([r.lost for r in results]),
        object_pos=np.concatenate([pad(r.object_pos, steps + 1) for r in results]),
        control_dt=results[0].control_dt,
        command_change=None
        if any(r.command_change is None for r in results)
        else np.concatenate([pad(r.command_change, steps) for r in results]),
    )


#: The markdown table's columns: the policy, then the metrics with their 95% CIs.
MARKDOWN_HEADER = (
    "policy",
    "seeds",
    "mean \\|v_o - v_c\\| (m/s)",  # \| : a bare | would split the markdown cell
    "IQM [95% CI]",
    "vs tuned QP [95% CI]",
    "P(better than tuned QP) [95% CI]",
    f"steady (t >= {STEADY_FROM_SECONDS:g} s)",
    "95th pct",
    "steady \\|Δv_i\\| per step (m/s)",
    "mean return",
    "lost",
)


def _markdown_cells(r: dict) -> list[str]:
    def pm(mean, ci, fmt):
        if not np.isfinite(mean):
            return "n/a"  # e.g. no episode reached the steady-state window
        return f"{mean:{fmt}} ± {ci:{fmt}}" if np.isfinite(ci) else f"{mean:{fmt}}"

    def interval(column, fmt, scale=1.0, unit=""):
        est, lo, hi = (r[column + s] * scale for s in ("", "_ci_low", "_ci_high"))
        if not np.isfinite(est):
            return "n/a"  # no tuned baseline in this table
        return f"{est:{fmt}}{unit} [{lo:{fmt}}, {hi:{fmt}}]"

    reference = r["policy"].startswith(TUNED_LABEL)
    return [
        r["policy"],
        str(r["seeds"]),
        pm(r["mean_tracking_error"], r["mean_tracking_error_ci95"], ".4f"),
        interval("iqm_tracking_error", ".4f"),
        "reference" if reference else interval("rel_diff_to_tuned_qp", "+.1f", 100, "%"),
        "reference" if reference else interval("prob_improvement_over_tuned_qp", ".2f"),
        pm(r["steady_tracking_error"], r["steady_tracking_error_ci95"], ".4f"),
        f"{r['p95_tracking_error']:.4f}",
        pm(r["steady_command_change"], r["steady_command_change_ci95"], ".3f"),
        pm(r["mean_return"], r["mean_return_ci95"], ".1f"),
        f"{r['episodes_lost']}/{r['episodes']}",
    ]


def write_tables(rows, out: Path, titles: dict[str, str]) -> None:
    """``out/results.csv`` (:data:`COLUMNS` of each row) and ``out/results.md``: per scenario
    of ``titles`` (in its order) a heading and a table (means with their 95% CIs, under
    ``<!-- title -->``), with :mod:`baselines.tables`."""
    write_csv(rows, out / "results.csv", COLUMNS)
    parts = []
    for scenario, title in titles.items():
        cells = [_markdown_cells(r) for r in rows if r["scenario"] == scenario]
        table = markdown_table(
            title, MARKDOWN_HEADER, cells, align="l" + "r" * (len(MARKDOWN_HEADER) - 1)
        )
        parts.append(f"### Scenario `{scenario}`\n\n{table}")
    (out / "results.md").write_text("\n".join(parts))


def plot_suffix(scenario: str) -> str:
    """The plot files' suffix for ``scenario``: none for ``nominal``, else ``_<scenario>``."""
    return "" if scenario == "nominal" else f"_{scenario}"


def write_plots(paper_runs, out: Path, scenario: str = "nominal") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suffix, where = plot_suffix(scenario), f" (scenario {scenario})"
    fig, ax = plt.subplots(figsize=(10.5, 4.5))
    for name, res in paper_runs.items():
        t = np.arange(1, res.tracking_error.shape[1] + 1) * res.control_dt
        ax.semilogy(t, res.tracking_error[0], label=name, lw=1.2)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|v_o - v_c| (m/s)")
    ax.set_title("Tracking error on the paper's scenario" + where)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, bbox_to_anchor=(1.01, 1.0), loc="upper left")
    fig.tight_layout()
    fig.savefig(out / f"tracking_error_paper{suffix}.png", dpi=110)
    plt.close(fig)

    n = len(paper_runs)
    cols = min(n, 3)
    fig, axes = plt.subplots(
        (n + cols - 1) // cols,
        cols,
        figsize=(4 * cols, 4 * ((n + cols - 1) // cols)),
        sharex=True,
        sharey=True,  # one scale for all, so paths compare at a glance
    )
    axes = np.atleast_1d(axes).ravel()
    for ax, (name, res) in zip(axes, paper_runs.items(), strict=False):
        p = res.object_pos[0]
        ax.plot(p[:, 0], p[:, 1], lw=1.2)
        ax.set_title(name, fontsize=8)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    for ax in axes[n:]:
        ax.axis("off")
    fig.suptitle("Object paths on the paper's scenario" + where)
    fig.tight_layout()
    fig.savefig(out / f"trajectories_paper{suffix}.png", dpi=100)
    plt.close(fig)


def write_profile(scores: dict, out: Path, scenario: str = "nominal",
                  reps: int = statistics.DEFAULT_REPS) -> None:  # fmt: skip
    """``performance_profile[_<scenario>].png``: per policy the fraction of seed-episodes whose
    mean tracking error is at most tau, over a log range of tau, with 95% CI bands
    (:func:`training.statistics.performance_profile`, drawn by rliable's
    ``plot_performance_profiles``; the x axis is made logarithmic, errors span decades)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    values = np.concatenate([s.ravel() for s in scores.values()])
    low = max(float(values.min()), 1e-6)
    taus = np.geomspace(low / 1.5, max(float(values.max()), low) * 1.5, 100)
    profiles, cis = statistics.performance_profile(scores, taus, reps=reps, seed=BOOTSTRAP_SEED)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    plot_utils.plot_performance_profiles(
        profiles, taus, performance_profile_cis=cis, ax=ax,
        xlabel=r"mean $|v_o - v_c|$ of an episode, $\tau$ (m/s)",
        ylabel=r"fraction of episodes with error $\leq \tau$",
        labelsize="medium", ticklabelsize="small",
    )  # fmt: skip
    ax.set_xscale("log")
    ax.set_title(f"Performance profiles (scenario {scenario})")
    ax.legend(fontsize=8, bbox_to_anchor=(1.01, 1.0), loc="upper left")
    fig.tight_layout()
    fig.savefig(out / f"performance_profile{plot_suffix(scenario)}.png", dpi=110)
    plt.close(fig)


def shipped_runs(models: Path | None = None) -> list[Path]:
    """The policies of the default table: exactly :data:`SHIPPED_RUNS` in ``models`` (default
    :data:`MODELS_DIR`, ``training/models/``), in that order, each a run folder or a folder of
    seed runs (``<mode>/seed<k>/``, one row). ``ValueError`` naming the first missing file
    (:data:`SHIPPED_FILES`) of a missing or incomplete run: the table never shrinks
    silently."""
    models = MODELS_DIR if models is None else Path(models)
    found = [models / name for name in SHIPPED_RUNS]
    for folder in found:
        for run in seed_folders(folder) or [folder]:
            for name in SHIPPED_FILES:
                if not (run / name).is_file():
                    raise ValueError(
                        f"the shipped run {run} is incomplete: {run / name} is missing (the "
                        f"default table has exactly the runs {list(SHIPPED_RUNS)} of {models}, "
                        "each a run or seed runs seed*/); reinstall the package or restore the "
                        "file, or name runs with --runs (--runs alone for none)"
                    )
    return found


def _scenario_gains(args, scenario: str, **kind) -> dict:
    """The tuned gains of the plain QP on ``scenario`` (``--gains``, ``--gains-dir`` or the
    checked-in file) or, with ``predictor=True`` or ``failover=True``, of that baseline (its own
    gain search: beside the plain ones in ``--gains-dir``, else the checked-in file; a
    ``--gains`` file holds the plain QP's only)."""
    path = None if kind else args.gains
    if args.gains_dir is not None:
        path = args.gains_dir / tuned_gains_path(args.control_dt, scenario, **kind).name
    try:
        return _tuned_gains(args.control_dt, path, scenario, **kind)
    except ValueError as exc:
        if args.gains_dir is None:
            raise
        raise ValueError(f"--gains-dir {args.gains_dir}, scenario {scenario}: "
                         + str(exc).removeprefix("--gains: ")) from None  # fmt: skip


def _seed_base(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {value}")
    return value


_seed_base.__name__ = "integer >= 0"  # argparse's "invalid <name> value" message


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="nominal", choices=(*task.SCENARIO_NAMES, "all"),
                        metavar="NAME|all",
                        help=f"scenario of the suite: one of {', '.join(task.SCENARIO_NAMES)}, "
                        "or all (each in turn; default nominal)")  # fmt: skip
    parser.add_argument("--runs", type=Path, nargs="*", action="extend", default=None,
                        help="run folders or folders of seed runs (seed*/), one row each; "
                        "repeatable (default without --runs and --group: the shipped "
                        f"training/models/{{{','.join(SHIPPED_RUNS)}}}; none after --runs: "
                        "no trained policy)")  # fmt: skip
    parser.add_argument("--group", type=Path, nargs="+", action="append", default=[],
                        metavar="RUN", help="run folders of one policy trained with different "
                        "seeds, one row (repeatable)")  # fmt: skip
    parser.add_argument("--control-dt", type=float, default=0.05, help="control period (s)")
    parser.add_argument("--episodes", type=positive_int, default=24,
                        help="random episodes in the suite (besides the paper's)")  # fmt: skip
    parser.add_argument("--seed-base", type=_seed_base, default=EVAL_SEED,
                        help=f"seed of the paper episode; the random ones follow (default "
                        f"{EVAL_SEED}; not in the gain search's {GAIN_SEARCH_SEED}.."
                        f"{GAIN_SEARCH_SEED + 999_999})")  # fmt: skip
    tuned = parser.add_mutually_exclusive_group()
    tuned.add_argument("--gains", type=Path, default=None,
                       help="tuned QP gains JSON for every scenario evaluated (default: the "
                       "checked-in training/configs/tuned_gains*.json for --control-dt and "
                       "each scenario)")  # fmt: skip
    tuned.add_argument("--gains-dir", type=Path, default=None, metavar="DIR",
                       help="the tuned QP gains of each scenario from DIR (the file names of "
                       "training/configs/tuned_gains*.json; a study of one's own writes them)")  # fmt: skip
    tuned.add_argument("--no-tuned", action="store_true", help="leave the tuned QP baseline out")
    parser.add_argument("--random", action="store_true", help="also evaluate a random policy")
    parser.add_argument("--allow-env-id", action="append", default=[], metavar="ENV_ID",
                        help="also evaluate runs trained on this older env id (their rows say "
                        "so; repeatable)")  # fmt: skip
    parser.add_argument("--bootstrap-reps", type=positive_int, default=statistics.DEFAULT_REPS,
                        help="bootstrap replicates of every CI (default "
                        f"{statistics.DEFAULT_REPS})")  # fmt: skip
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("outputs/compare"),
                        help="folder for the tables and plots (default: outputs/compare)")  # fmt: skip
    args = parser.parse_args(argv)

    # Everything is checked and loaded before the first episode runs or a file is written.
    scenarios = task.SCENARIO_NAMES if args.scenario == "all" else (args.scenario,)
    last = args.seed_base + args.episodes
    if args.seed_base < GAIN_SEARCH_SEED + 1_000_000 and last >= GAIN_SEARCH_SEED:
        parser.error(
            f"--seed-base {args.seed_base}: the suite's seeds {args.seed_base}..{last} reach "
            f"into the gain search's ({GAIN_SEARCH_SEED} + k), on which the tuned gains were "
            "chosen"
        )
    suites = {}
    for scenario in scenarios:
        try:
            suites[scenario] = evaluation_suite(control_dt=args.control_dt, n_random=args.episodes,
                                                scenario=scenario, seed_base=args.seed_base)  # fmt: skip
        except (TypeError, ValueError) as exc:
            parser.error(f"--control-dt {args.control_dt}, --scenario {scenario}: {exc}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a folder")
    runs = args.runs
    if runs is None:
        runs = []
        if not args.group:
            try:
                runs = shipped_runs()
            except ValueError as exc:
                parser.error(str(exc))
    for run in runs:
        if not run.is_dir():
            parser.error(f"--runs {run}: no such folder")
    for group in args.group:
        for run in group:
            if not run.is_dir():
                parser.error(f"--group {run}: no such folder")
    if not args.no_plots:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            parser.error(
                "the plots need matplotlib: pip install 'cotransport-env[plot]', or pass --no-plots"
            )
    try:
        statistics._rliable()
    except ImportError as exc:
        parser.error(str(exc))
    policies = {}
    for scenario, suite in suites.items():
        config = suite.groups["random"][0]
        try:
            gains = None if args.no_tuned else _scenario_gains(args, scenario)
            predictor = failover = None
            if gains is not None and config.action_delay[1] > 0:
                predictor = _scenario_gains(args, scenario, predictor=True)
            if gains is not None and has_failover(config):
                failover = _scenario_gains(args, scenario, failover=True)
            policies[scenario] = build_policies(config, runs, args.control_dt, args.random,
                                                gains=gains, allow_env_id=args.allow_env_id,
                                                groups=args.group, predictor_gains=predictor,
                                                failover_gains=failover)  # fmt: skip
        except ValueError as exc:
            parser.error(str(exc))
    # A suite on the episodes a run was trained, evaluated or selected on scores it on them.
    for scenario_policies in policies.values():
        for label, members in scenario_policies.items():
            for policy in members:
                record = getattr(policy, "record", None)
                for lo, hi in runs_module.seeds_used(record) if record else ():
                    # the suite's seeds: seed_base (the paper's) .. seed_base + episodes
                    if args.seed_base < hi and lo <= last:
                        parser.error(
                            f"--seed-base {args.seed_base}: the suite's seeds {args.seed_base}.."
                            f"{last} reach into seeds {lo}..{hi - 1}, which the run of row "
                            f"{label!r} (seed {record['args'].get('seed')}) trained, evaluated or "
                            "selected its policy on"
                        )
    out = args.out.resolve()
    for folder in (out, *out.parents):
        if (folder / runs_module.RECORD_NAME).is_file():
            parser.error(f"--out {args.out} lies inside the run folder {folder} (it holds "
                         f"{runs_module.RECORD_NAME}): a run folder holds one run's files only")  # fmt: skip
    try:  # tried, not guessed: a folder that cannot be written fails now, not after the suite
        check_output_folder(args.out, "--out")
        args.out.mkdir(parents=True, exist_ok=True)
    except (OSError, ValueError) as exc:
        parser.error(str(exc) if isinstance(exc, ValueError) else f"--out {args.out}: {exc}")

    given = sys.argv[1:] if argv is None else list(argv)
    command = f"python -m training.compare {shlex.join(str(a) for a in given)}".rstrip()
    rows, titles = [], {}
    # Everything goes to a staging folder beside --out and into --out at the end: an
    # interrupted comparison leaves the previous tables and plots as they were, not a mix.
    stops = StopSignals()
    stops.__enter__()  # SIGTERM (the study's stop, a kill) as Ctrl-C: the staging folder goes
    stops.raising = True
    stage = None
    try:
        stage = Path(tempfile.mkdtemp(prefix=f".{args.out.name}.compare-", dir=args.out.parent))
        for scenario, suite in suites.items():
            found, paper_runs, scores = run_comparison(suite, policies[scenario],
                                                       args.bootstrap_reps)  # fmt: skip
            rows += found
            titles[scenario] = (
                f"{command} (control_dt {args.control_dt:g}, scenario {scenario}): paper "
                f"scenario + {args.episodes} seeded random episodes (seeds {args.seed_base}.."
                f"{last})"
            )
            if not args.no_plots:
                write_plots(paper_runs, stage, scenario)
                write_profile(scores, stage, scenario, args.bootstrap_reps)
        write_tables(rows, stage, titles)
        with stops.held():  # the new files all go in, or none
            for path in sorted(stage.iterdir()):
                os.replace(path, args.out / path.name)
    except Stopped as exc:
        print(f"compare stopped by {exc}; {args.out} keeps its previous tables and plots",
              file=sys.stderr)  # fmt: skip
        raise SystemExit(128 + exc.signum) from None
    finally:
        stops.__exit__(None, None, None)
        if stage is not None:
            shutil.rmtree(stage, ignore_errors=True)
    print((args.out / "results.md").read_text())
    return rows


def cli() -> None:
    """Console-script entry point (``cotransport-compare``)."""
    main()


if __name__ == "__main__":
    cli()
