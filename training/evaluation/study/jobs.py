"""The study as a list of jobs, each with the inputs that decide its result, so that a second
invocation does only what is missing or stale.

A job is one command of this package's own command line (``python -m training.<tool> ...``,
what a user can run by hand) with its output (a run folder, a gains file, a results folder),
the jobs it needs first, and how to tell whether its output is current:

- a training run is current when its folder is complete (record, both policy files, a
  ``train_summary.json`` that is not ``interrupted``, no code files) and its record holds what
  the job asks for: mode, seed, env config (so the env id, the code version that decides
  episodes), hyperparameters (the config file with the study's budget), gains (residual mode:
  the tuned gains it would be given now);
- a gain search is current when its file records the job's scenario, control period,
  episodes, seeds and env id;
- a comparison is current when the study's summary records it done with the same fingerprint:
  a hash of its command and of every file it reads (records, policy files, gains).

A run is trained into a staging folder beside its place (``.seed<k>.incomplete``), stripped of
its code files and moved into place only when complete: an interrupted run never replaces a
finished one, and is started again from scratch next time (the staging folder is emptied).
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from cotransport_env.config import TransportConfig
from cotransport_env.task import SCENARIO_NAMES
from training import CONFIG_DIR, MODELS_DIR
from training.evaluation.compare import COLUMNS as COMPARE_COLUMNS
from training.evaluation.compare import has_failover
from training.evaluation.episodes import GAIN_SEARCH_SEED
from training.evaluation.gains import DEFAULT_CONTROL_DT, read_gains, tuned_gains_path
from training.evaluation.study.tables import run_folder
from training.runs import current_env_id, read_record

#: The learners of the study, in the order of the tables.
MODES = ("single", "residual", "mappo")
#: The presets each learner is trained on (one row per pair): PPO single and residual on
#: every preset (the residual on that preset's tuned baseline), MAPPO on the nominal task and
#: on every failure at once.
MODE_PRESETS = {"single": SCENARIO_NAMES, "residual": SCENARIO_NAMES, "mappo": ("nominal", "hard")}
#: Every preset some learner is trained on (``--scenarios``' default).
TRAIN_SCENARIOS = SCENARIO_NAMES
#: What the learners of a preset observe beyond the built-in fields (the config's observation
#: options): under sensor noise the last actions (the commands sent, exact where the sensing is
#: not: a feed-forward policy can filter through them; PPO single seed 0's training-time error
#: at 3.9M env-steps 0.0312 m/s with them, 0.0337 without), under a delay the pending actions
#: (without them the observation is not Markov), under a failure the robots' velocities (what
#: tells which robot stopped). The ablation (:func:`ablation_jobs`) trains the same runs
#: without them.
PRESET_OBSERVATION = {
    "noisy": {"observe_last_actions": 2},
    "delayed": {"observe_last_actions": 2},
    "failure": {"observe_robot_velocity": True},
    "hard": {"observe_last_actions": 2, "observe_robot_velocity": True},
}
#: The presets whose residual runs on the QP + predictor (``train_ppo --predictor``; its own
#: gain search): the baseline that uses the pending actions, as the learner does.
PREDICTOR_PRESETS = ("delayed", "hard")
#: The presets whose residual runs on the QP + failover (``train_ppo --failover``; its own
#: gain search): the baseline that reads the robots' velocities, as the learner does, and
#: answers a stopped robot (on failure the tuned QP's error after the failing step is 0.30
#: m/s, the failover's 0.027: docs/guide/benchmark.md). Hard keeps the predictor's residual
#: (0.246 m/s; the QP + failover there 0.252).
FAILOVER_PRESETS = ("failure",)
#: The presets with a QP + failover row (a gain search of its own): every planar preset with
#: robot failures (``training.compare.has_failover``).
FAILOVER_ROWS = tuple(s for s in SCENARIO_NAMES
                      if has_failover(TransportConfig(scenario=s)))  # fmt: skip
#: Budgets (env-steps) of the (preset, mode) pairs that do not train for their config file's
#: ``total_timesteps``. PPO single on the nominal task was not at the plateau at 4M env-steps
#: (the last quarter still improved every seed's best evaluation return by 11-26%); seed 0 run
#: to 16M (``train_ppo --mode single --total-timesteps 16000000``) improved its best
#: training-time evaluation from 0.0084 m/s at 4M to 0.0060 at 8M, 0.0057 at 12M and 0.0052 at
#: 14M, in 774 s on a machine shared with another run. PPO single on disturbed was still
#: improving at 4M too (4 of 5 seeds not at the plateau, median last-quarter gain 11.5%). A
#: learning rate decayed linearly to 0 (``lr_schedule``) did not help on nominal: seed 0 at 16M
#: got worse as the rate fell (0.0072 m/s at 12M, 0.0081 at 15.5M; the constant rate 0.0058
#: and 0.0055), and on noisy at 4M 0.0351 against 0.0335. PPO single on mismatch, delayed and
#: failure was not at the plateau at 4M either (0/5, 0/5 and 1/5 seeds; median last-quarter
#: gains 27.7%, 18.6% and 9.3%), so they train for 16M too (then 3, 3 and 4 of 5 seeds at the
#: plateau: docs/guide/benchmark.md). PPO single on disturbed reached the plateau on 1 of 5 seeds
#: at 16M (median last-quarter gain 12.6%) and trains for 32M: its best models on the hidden
#: disturbed suite went from 0.0108, 0.0150, 0.0123, 0.0167 and 0.0139 m/s at 16M to 0.0108,
#: 0.0096, 0.0123, 0.0121 and 0.0117 at 32M (row mean 0.0137 to 0.0113), none lost. PPO single
#: on nominal from 20 s episodes alone (``single.json``) reached the plateau on 2 of 5 seeds at
#: 16M (median last-quarter gain 9.6%) and stayed at 16M: at 32M (the study's 12th invocation,
#: all 5 seeds) 4 of 5 reach it and the row's mean on the hidden suite's random episodes falls
#: from 0.0048 to 0.0042 m/s, but the runs fit the default start's narrow distribution and stop
#: carrying over to the paper's start: seed 2 loses that episode and the row goes from 1.89x
#: the tuned QP to 4.08x. With half its copies in 2 s episodes (``PRESET_CONFIG``) the 16M runs
#: are 1.25x (docs/guide/benchmark.md).
PRESET_BUDGET = {
    (scenario, "single"): 16_000_000 for scenario in ("nominal", "mismatch", "delayed", "failure")
} | {("disturbed", "single"): 32_000_000}
#: Where the learners of a preset start their training episodes, when not at the suite's start
#: (config fields given with ``--env-kwargs``; the suite plays every policy from its own starts,
#: and the row label names the difference). The paper's episode starts out of the default start's
#: distribution (robot 1 is 1.02 m from its place in the formation, the default draws within
#: 0.1 m): PPO single on disturbed trained from it lost the object there (seed 0 at 16M
#: env-steps; from the paper's start on circle commands 4 of 5 seeds lost it at least once in 8
#: episodes, while from random starts none did). The ``ring`` start with
#: ``start_position_noise`` 0.7 holds the paper's start and never starts a robot inside the
#: object (seed 0 at 4M env-steps: no loss from the paper's start in 8 episodes). The run's
#: training-time evaluations, and so its best model, are on episodes of its training config
#: (ring starts); the suite plays the random and paper starts.
PRESET_START = {"disturbed": {"start": "ring", "start_position_noise": 0.7}}
#: The hyperparameter file of the (preset, mode) pairs that do not train with
#: ``training/configs/<mode>.json`` (a file of that folder; its ``_comment`` says why): the
#: residual on delayed and on failure explores less (its base, the QP + predictor or the QP +
#: failover, is close to the best it can do); on failure it also averages over 4x the rollout,
#: at a lower rate, after a critic warm-up (episodes differ in whether and when a robot stops);
#: MAPPO trains for 8M env-steps with a floor on its log-std (without it, it collapses at
#: long budgets: on nominal, and on hard, where ``mappo.json``'s 1.5M env-steps reached the
#: plateau on 2 of 5 seeds and lost 28 of 125 episodes). PPO single on the nominal task plays
#: half its training copies in 2 s episodes (``single_short.json``), and MAPPO there too
#: (``mappo_floor_short.json``): the tuned QP's error is in the first few control steps, and a
#: 20 s episode has one start in 400 steps.
PRESET_CONFIG = {
    ("nominal", "single"): "single_short.json",
    ("delayed", "residual"): "residual_fine.json",
    ("failure", "residual"): "residual_large_batch.json",
    ("nominal", "mappo"): "mappo_floor_short.json",
    ("hard", "mappo"): "mappo_floor.json",
}
#: Step counts of a config file besides its budget that ``--budget-scale`` scales too: the
#: ones ``train_ppo`` takes as options (``training.trainers.sb3.checks.STEP_OVERRIDES``; the
#: evaluation room does not import the trainers, a test holds the two equal).
STEP_OVERRIDES = ("critic_warmup_steps", "normalization_freeze_steps")
#: The modes of the ablation (the presets of :data:`PRESET_OBSERVATION`).
ABLATION_MODES = ("single", "residual")
#: What a run keeps (the rest is code or scratch: docs/guide/training.md, "Files you can trust").
KEEP_SUFFIXES = (".json", ".csv", ".npz")
#: The gain search's episodes per gain pair (``training.gain_search --episodes``' default).
GAIN_EPISODES = 64
#: The files of a finished run (the study checks them before it keeps one).
RUN_DATA = ("args.json", "policy_best.npz", "normalization_best.npz", "train_summary.json")


@dataclass(frozen=True)
class Layout:
    """Where a study puts things: runs (``models``), tuned gains (``configs``), tables and logs
    (``results``) and the ablation's runs (``scratch / "ablation"``). Without a root, the
    shipped locations: ``training/models``, ``training/configs``, ``docs/results/study`` and
    ``training/models`` again, so the ablation's runs are ``training/models/ablation/<preset>/
    <mode>/seed<k>``, checked in like the study's own (they lived under the ignored
    ``outputs/study`` once, and a fresh clone had to train them again to resume the study);
    with one, ``ROOT/models``, ``ROOT/configs``, ``ROOT/results``, ``ROOT/scratch``."""

    models: Path
    configs: Path
    results: Path
    scratch: Path
    shipped: bool

    @classmethod
    def of(cls, root: Path | None) -> Layout:
        if root is None:
            return cls(MODELS_DIR, CONFIG_DIR, Path("docs/results/study"), MODELS_DIR, True)
        root = Path(root)
        return cls(root / "models", root / "configs", root / "results", root / "scratch", False)

    @property
    def logs(self) -> Path:
        return self.results / "logs"

    def gains_file(self, scenario: str, skip_gains: bool, predictor: bool = False,
                   failover: bool = False) -> Path:  # fmt: skip
        """The tuned gains of ``scenario`` the study's jobs read (``predictor``: the QP +
        predictor's; ``failover``: the QP + failover's): its own search's, or with
        ``skip_gains`` the checked-in ones."""
        name = tuned_gains_path(DEFAULT_CONTROL_DT, scenario, predictor, failover).name
        return (CONFIG_DIR if skip_gains else self.configs) / name


@dataclass
class Job:
    """One command of the study. ``argv`` follows ``python -m``; ``output`` is what it makes;
    ``deps`` the keys of the jobs it needs first; ``expect`` what a current output holds (see
    the module docstring); ``staging``: a training run's folder while it trains."""

    key: str
    label: str
    kind: str  # "gains", "train", "compare"
    argv: list[str]
    log: Path
    output: Path
    deps: tuple[str, ...] = ()
    expect: dict = field(default_factory=dict)
    staging: Path | None = None
    reads: tuple[Path, ...] = ()  # the files a comparison's fingerprint hashes (besides runs)

    def command_line(self) -> str:
        return "python -m " + " ".join(self.argv)


def shown(path: Path) -> str:
    """``path`` relative to the working folder where it lies inside it (commands are written
    into the result files: no machine's absolute paths there)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def staging_folder(folder: Path) -> Path:
    return folder.parent / f".{folder.name}.incomplete"


# ------------------------------------------------------------------------------ the jobs
def gain_searches() -> list[tuple[str, str]]:
    """The study's gain searches as ``(scenario, kind)``, kind ``""`` (the plain QP),
    ``"predictor"`` (each of :data:`PREDICTOR_PRESETS`) or ``"failover"`` (each of
    :data:`FAILOVER_ROWS`)."""
    return ([(s, "") for s in SCENARIO_NAMES] + [(s, "predictor") for s in PREDICTOR_PRESETS]
            + [(s, "failover") for s in FAILOVER_ROWS])  # fmt: skip


def gains_key(scenario: str, kind: str) -> str:
    """The key of the gain search job of ``scenario`` and ``kind`` (:func:`gain_searches`)."""
    return f"gains-{kind}/{scenario}" if kind else f"gains/{scenario}"


def gain_jobs(layout: Layout) -> list[Job]:
    """A gain search per scenario, the QP + predictor's on each of :data:`PREDICTOR_PRESETS`
    and the QP + failover's on each of :data:`FAILOVER_ROWS`."""
    jobs = []
    for s, kind in gain_searches():
        flags = {"predictor": kind == "predictor", "failover": kind == "failover"}
        out = layout.gains_file(s, skip_gains=False, **flags)
        where = ["--write-configs"] if layout.shipped else ["--out", shown(out)]
        expect = {"control_dt": DEFAULT_CONTROL_DT, "scenario": s, "episodes": GAIN_EPISODES,
                  "seed_base": GAIN_SEARCH_SEED, "env_id": current_env_id()}  # fmt: skip
        flag = [f"--{kind}"] if kind else []
        if kind:
            expect[kind] = True
        key = gains_key(s, kind)
        jobs.append(Job(key, key.replace("/", " "), "gains",
                        ["training.gain_search", "--scenario", s, *flag, "--episodes",
                         str(GAIN_EPISODES), *where],
                        layout.logs / f"gain_search_{s}{f'_{kind}' if kind else ''}.log",
                        out, expect=expect))  # fmt: skip
    return jobs


def preset_observation(scenario: str, ablation: bool = False) -> dict:
    """The observation options the study's learners of ``scenario`` train with (none in the
    ablation)."""
    return {} if ablation else dict(PRESET_OBSERVATION.get(scenario, {}))


def preset_env_kwargs(scenario: str, ablation: bool = False) -> dict:
    """Every config field the study's learners of ``scenario`` train with beyond the
    scenario: its start (:data:`PRESET_START`) and observation options (none in the
    ablation)."""
    return {**PRESET_START.get(scenario, {}), **preset_observation(scenario, ablation)}


def config_file(mode: str, scenario: str | None = None) -> Path:
    """The hyperparameter file the study trains ``mode`` on ``scenario`` with:
    :data:`PRESET_CONFIG`'s for the pair, else ``training/configs/<mode>.json``."""
    return CONFIG_DIR / PRESET_CONFIG.get((scenario, mode), f"{mode}.json")


def study_pairs(modes, scenarios) -> list[tuple[str, str]]:
    """The ``(preset, mode)`` rows of the study for ``modes`` and ``scenarios``, in table
    order: each preset's modes, where :data:`MODE_PRESETS` trains that mode on it."""
    return [(s, m) for s in scenarios for m in modes if s in MODE_PRESETS[m]]


def _hyperparameters(mode: str, budget_scale: float, scenario: str | None = None
                     ) -> tuple[dict, list[str]]:  # fmt: skip
    """What ``train_ppo`` records as the run's hyperparameters (its config file,
    :func:`config_file`, comments left out, with the study's budget: :data:`PRESET_BUDGET` for
    its pair, else the file's, times ``budget_scale``) and the options that give that file and
    budget."""
    path = config_file(mode, scenario)
    hp = {k: v for k, v in json.loads(path.read_text(encoding="utf-8")).items()
          if not k.startswith("_")}  # fmt: skip
    options = ["--config", shown(path)] if (scenario, mode) in PRESET_CONFIG else []
    preset_budget = PRESET_BUDGET.get((scenario, mode))
    if preset_budget is not None:
        hp["total_timesteps"] = preset_budget
    if budget_scale != 1.0:
        hp["total_timesteps"] = max(1, round(hp["total_timesteps"] * budget_scale))
        hp["eval_freq"] = max(1, round(hp["eval_freq"] * budget_scale))
    if preset_budget is not None or budget_scale != 1.0:
        options += ["--total-timesteps", str(hp["total_timesteps"])]
    if budget_scale != 1.0:
        options += ["--eval-freq", str(hp["eval_freq"])]
        # The file's other step counts scale with the budget, so they keep their share of it.
        for name in STEP_OVERRIDES:
            if name in hp:
                hp[name] = round(hp[name] * budget_scale)
                options += [f"--{name.replace('_', '-')}", str(hp[name])]
    return hp, options


def train_job(models: Path, layout: Layout, scenario: str, mode: str, seed: int,
              budget_scale: float, skip_gains: bool, key_prefix: str = "train",
              ablation: bool = False) -> Job:  # fmt: skip
    from cotransport_env import TransportConfig

    out = run_folder(models, scenario, mode, seed)
    staging = staging_folder(out)
    hp, budget = _hyperparameters(mode, budget_scale, scenario)
    argv = ["training.train_ppo", "--mode", mode, "--scenario", scenario, "--seed", str(seed),
            "--out", shown(staging), "--no-progress-bar", *budget]  # fmt: skip
    env_kwargs = preset_env_kwargs(scenario, ablation)
    if env_kwargs:
        argv += ["--env-kwargs", json.dumps(env_kwargs, sort_keys=True)]
    deps: tuple[str, ...] = ()
    gains_file, predictor, failover = None, False, False
    if mode == "residual":
        predictor = scenario in PREDICTOR_PRESETS and not ablation
        failover = scenario in FAILOVER_PRESETS and not ablation
        if predictor:
            argv.append("--predictor")
        if failover:
            argv.append("--failover")
        gains_file = layout.gains_file(scenario, skip_gains, predictor, failover)
        if not layout.shipped and not skip_gains:  # else the checked-in file, train_ppo's default
            argv += ["--gains", shown(gains_file)]
        if not skip_gains:
            kind = "predictor" if predictor else "failover" if failover else ""
            deps = (gains_key(scenario, kind),)
    config = TransportConfig(control_dt=DEFAULT_CONTROL_DT, scenario=scenario, **env_kwargs)
    expect = {
        "mode": mode,
        "seed": seed,
        "env_config": config.to_record(),
        "env_id": current_env_id(),
        "hyperparameters": hp,
        "gains_file": None if gains_file is None else str(gains_file),
        "predictor": predictor,
        "failover": failover,
    }
    name = f"{key_prefix}/{scenario}/{mode}/seed{seed}"
    return Job(name, f"{key_prefix} {mode} {scenario} seed {seed}", "train", argv,
               layout.logs / f"{key_prefix}_{scenario}_{mode}_seed{seed}.log", out, deps,
               expect, staging)  # fmt: skip


def train_jobs(layout: Layout, seeds: int, modes, scenarios, budget_scale: float,
               skip_gains: bool) -> list[Job]:  # fmt: skip
    # Seed-major order: with fewer lanes than runs, every (mode, preset) gets its first
    # seeds early.
    return [train_job(layout.models, layout, s, m, k, budget_scale, skip_gains)
            for k in range(seeds) for s, m in study_pairs(modes, scenarios)]  # fmt: skip


def _gains_options(layout: Layout, skip_gains: bool) -> list[str]:
    if layout.shipped or skip_gains:
        return []  # the checked-in tuned gains, compare's default
    return ["--gains-dir", shown(layout.configs)]


def compare_job(layout: Layout, seeds: int, modes, scenarios, episodes: int | None,
                skip_gains: bool, trains: list[Job]) -> Job:  # fmt: skip
    argv = ["training.compare", "--scenario", "all", "--out", shown(layout.results),
            *_gains_options(layout, skip_gains)]  # fmt: skip
    if episodes is not None:
        argv += ["--episodes", str(episodes)]
    # One row per (preset, mode): exactly its seeds 0..seeds-1 (never whatever seed<k>/
    # folders lie there), so a missing seed is an error naming it, not a smaller row.
    for s, m in study_pairs(modes, scenarios):
        argv += ["--group", *(shown(run_folder(layout.models, s, m, k)) for k in range(seeds))]
    gains = tuple(layout.gains_file(s, skip_gains, kind == "predictor", kind == "failover")
                  for s, kind in gain_searches())  # fmt: skip
    searches = [gains_key(s, kind) for s, kind in gain_searches()]
    deps = tuple(j.key for j in trains) + (() if skip_gains else tuple(searches))
    return Job("compare", "compare", "compare", argv, layout.logs / "compare.log",
               layout.results / "results.csv", deps, reads=gains)  # fmt: skip


def ablation_presets(scenarios) -> list[str]:
    """The presets of ``scenarios`` whose learners observe more (:data:`PRESET_OBSERVATION`)."""
    return [s for s in scenarios if s in PRESET_OBSERVATION]


def ablation_jobs(layout: Layout, seeds: int, modes, scenarios, base_seeds: int,
                  budget_scale: float, skip_gains: bool,
                  episodes: int | None) -> tuple[list[Job], list[Job]]:  # fmt: skip
    """What the observation options do: each mode of :data:`ABLATION_MODES` on each preset of
    :data:`PRESET_OBSERVATION`, trained without them (``seeds`` seeds into ``scratch``; the
    residual on the plain QP, as the predictor needs the pending actions and the failover the
    robots' velocities: on delayed, failure and hard the ablation's residual changes its base
    too), compared on that preset with the study's runs of the same seeds."""
    runs = layout.scratch / "ablation"
    modes = [m for m in ABLATION_MODES if m in modes]
    presets = ablation_presets(scenarios)
    trains = [train_job(runs, layout, p, m, k, budget_scale, skip_gains,
                        key_prefix="ablation", ablation=True)
              for k in range(seeds) for p in presets for m in modes]  # fmt: skip
    compares = []
    if seeds == 0 or not modes:
        return trains, compares
    used = min(seeds, base_seeds)
    for preset in presets:
        out = layout.results / "ablation" / preset
        argv = ["training.compare", "--scenario", preset, "--no-plots", "--out", shown(out),
                *_gains_options(layout, skip_gains)]  # fmt: skip
        if episodes is not None:
            argv += ["--episodes", str(episodes)]
        for m in modes:
            argv += ["--group", *(shown(run_folder(runs, preset, m, k)) for k in range(seeds))]
            argv += ["--group", *(shown(run_folder(layout.models, preset, m, k)) for k in range(used))]  # fmt: skip
        deps = tuple(j.key for j in trains if f"/{preset}/" in j.key)
        deps += tuple(f"train/{preset}/{m}/seed{k}" for m in modes for k in range(used))
        reads = (layout.gains_file(preset, skip_gains),)
        if not skip_gains:
            deps += (f"gains/{preset}",)
        if preset in PREDICTOR_PRESETS:
            reads += (layout.gains_file(preset, skip_gains, True),)
            if not skip_gains:
                deps += (gains_key(preset, "predictor"),)
        if preset in FAILOVER_ROWS:  # the comparison's QP + failover row
            reads += (layout.gains_file(preset, skip_gains, failover=True),)
            if not skip_gains:
                deps += (gains_key(preset, "failover"),)
        compares.append(Job(f"ablation/compare/{preset}", f"compare {preset} (ablation)",
                            "compare", argv, layout.logs / f"ablation_compare_{preset}.log",
                            out / "results.csv", deps, reads=reads))  # fmt: skip
    return trains, compares


# -------------------------------------------------------------------------- is it current?
def _json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None


def _same(a, b) -> bool:
    return json.loads(json.dumps(a)) == json.loads(json.dumps(b))


def run_staleness(job: Job) -> str | None:
    """Why a training job's run folder is not current (``None``: it is, keep it)."""
    from cotransport_env import TransportConfig

    folder = job.output
    if not folder.is_dir():
        return "no run yet"
    missing = [n for n in RUN_DATA if not (folder / n).is_file()]
    if missing:
        return f"incomplete run ({', '.join(missing)} missing)"
    summary = _json(folder / "train_summary.json")
    if not isinstance(summary, dict) or summary.get("interrupted"):
        return "the run was interrupted"
    try:
        record = read_record(folder)
    except ValueError as exc:
        return f"unreadable record ({exc})"
    e = job.expect
    found = {
        "mode": record.get("mode"),
        "seed": (record.get("args") or {}).get("seed"),
        "env_config": record.get("env_config"),
        "env_id": record.get("env_id"),
        "hyperparameters": record.get("hyperparameters"),
    }
    for key, value in found.items():
        if key == "env_config":  # as configs: records of older versions lack derived keys
            try:
                same = TransportConfig.from_record(value) == TransportConfig.from_record(e[key])
            except (TypeError, ValueError):
                same = False
        else:
            same = _same(value, e[key])
        if not same:
            return f"its record's {key} differs from the job's"
    if e["gains_file"] is not None:
        try:
            gains = read_gains(Path(e["gains_file"]), DEFAULT_CONTROL_DT,
                               scenario=e["env_config"]["scenario"],
                               predictor=e.get("predictor", False),
                               failover=e.get("failover", False))  # fmt: skip
        except ValueError:
            return "its gains file cannot be read"
        if not _same(record.get("gains"), gains):
            return "trained with other gains than the tuned gains now"
    return None


def gains_staleness(job: Job) -> str | None:
    data = _json(job.output)
    if not isinstance(data, dict):
        return "no gains file yet"
    for key, value in job.expect.items():
        if data.get(key) != value:
            return f"its {key} is {data.get(key)!r}, the job's {value!r}"
    return None


def _hash_file(h, path: Path) -> None:
    h.update(str(Path(path).resolve()).encode())
    try:
        h.update(path.read_bytes())
    except OSError:
        h.update(b"<missing>")


def fingerprint(job: Job) -> str:
    """A hash of what decides a job's result: its command, and for a comparison every file it
    reads (each run's record and policy files, the gains) and the columns of its table (a
    column added to ``training.compare`` redoes every comparison), the env id and the
    package."""
    import cotransport_env

    h = hashlib.sha256(
        json.dumps([job.argv, current_env_id(), cotransport_env.__version__]).encode()
    )
    if job.kind == "compare":
        h.update(json.dumps(COMPARE_COLUMNS).encode())
        folders = []
        argv = job.argv
        for k, a in enumerate(argv):
            if a == "--group":
                j = k + 1
                while j < len(argv) and not argv[j].startswith("--"):
                    folders.append(Path(argv[j]))
                    j += 1
        for folder in folders:
            for name in ("args.json", "policy_best.npz", "normalization_best.npz"):
                _hash_file(h, folder / name)
        for path in job.reads:
            _hash_file(h, path)
    return h.hexdigest()


# ------------------------------------------------------------------------ after a training
def strip_run(folder: Path) -> None:
    """Keep a run's data files only (no checkpoints, zips or pickles, no TensorBoard logs)."""
    for name in ("checkpoints", "tb"):
        shutil.rmtree(folder / name, ignore_errors=True)
    for path in folder.iterdir():
        if path.is_file() and path.suffix not in KEEP_SUFFIXES:
            path.unlink()


def install_run(job: Job) -> None:
    """Move a finished run from its staging folder into place (stripped first); a previous
    run there is replaced only now, when the new one is complete."""
    staging, out = job.staging, job.output
    strip_run(staging)
    old = out.parent / f".{out.name}.old"
    shutil.rmtree(old, ignore_errors=True)
    if out.exists():
        out.rename(old)
    try:
        staging.rename(out)
    except OSError:
        if old.exists():
            old.rename(out)  # the finished run back in place
        raise
    shutil.rmtree(old, ignore_errors=True)


def expected_seconds(job: Job, previous: dict, done: dict) -> float:
    """An estimate of a job's wall time: its own from the last study, else the mean of the
    jobs of its kind done so far (``nan`` when nothing is known)."""
    entry = previous.get(job.key) or {}
    wall = entry.get("wall_seconds")
    if isinstance(wall, int | float) and math.isfinite(wall) and wall > 0:
        return float(wall)
    same = [v["wall_seconds"] for v in done.values()
            if v.get("kind") == job.kind and isinstance(v.get("wall_seconds"), int | float)]  # fmt: skip
    return float(sum(same) / len(same)) if same else math.nan
