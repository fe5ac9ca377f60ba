"""The whole benchmark in one command: gain searches, every seed of every run, the tables;
resumable, on this machine or a Ray cluster.

    python -m training.study [--jobs 2] [--seeds 5]       # the shipped study (make study)
    python -m training.study --backend ray [--address auto|HOST:PORT]
    python -m training.study --scenarios nominal --modes single --seeds 2 \\
        --budget-scale 0.01 --out /tmp/small                 # a small study of one's own

The study is a list of jobs (:mod:`~training.evaluation.study.jobs`), each a command of this
package's own command line that a user can run by hand (printed with ``--dry-run``):

1. ``training.gain_search --scenario S`` for every scenario ``S``: the tuned QP gets the same
   tuning budget on every preset, on that preset's training seeds;
2. ``training.train_ppo --mode M --scenario P --seed k`` for every mode of ``--modes``,
   training preset of ``--scenarios`` and seed ``k < --seeds``, into
   ``<models>/<P>/<M>/seed<k>``, keeping only the run's data files;
3. ``training.compare --scenario all`` with every (preset, mode) as one row of exactly its
   seeds ``0..--seeds-1``;
4. the tables (:mod:`~training.evaluation.study.tables`): time to quality, the goals, the
   overview;
5. the ablation: ``--ablation-seeds`` seeds of PPO single and residual trained without the
   observation options on each preset that has them (into ``<scratch>/ablation``; shipped in
   ``training/models/ablation``),
   each compared on its preset with the study's runs of the same seeds.

Which learner is trained on which preset, what it observes and which baseline a residual
runs on are :data:`~training.evaluation.study.jobs.MODE_PRESETS`,
:data:`~training.evaluation.study.jobs.PRESET_OBSERVATION` and
:data:`~training.evaluation.study.jobs.PREDICTOR_PRESETS` and
:data:`~training.evaluation.study.jobs.FAILOVER_PRESETS` (with the QP + predictor's and the QP +
failover's gain searches in step 1, the failover's on every preset with robot failures,
:data:`~training.evaluation.study.jobs.FAILOVER_ROWS`).

Running the same command again does only what is missing or stale: a finished run whose
record matches its job is kept (its wall time too), a gains file that records the job's
search is kept, a comparison is redone when anything it reads changed; an interrupted run is
started again from scratch (it trains in a staging folder and replaces the previous run only
when complete). ``study_summary.json`` in the results folder records every job: its status,
wall time, where it ran, its attempts, its log, and the package version. A failed job is
retried once, then reported with its log's last lines; the jobs that need it are not run, and
the study exits with status 1. Ctrl-C (or SIGTERM) stops the study cleanly: the running jobs
end as ``train_ppo`` does on its own (the signal is forwarded), and the next invocation
continues.

``--out DIR`` is the study's root (``DIR/models``, ``DIR/configs``, ``DIR/results``,
``DIR/scratch``); without it the shipped locations (``training/models``, ``training/configs``,
``docs/results/study``, and ``training/models`` for the ablation's runs). ``--backend ray`` runs every job as a Ray task
with one CPU (:mod:`~training.evaluation.study.runner` says what a cluster needs).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

from cotransport_env.task import SCENARIO_NAMES
from training.cli import positive_int
from training.evaluation.study import runner
from training.evaluation.study.jobs import (
    ABLATION_MODES,
    FAILOVER_PRESETS,
    FAILOVER_ROWS,
    MODE_PRESETS,
    MODES,
    PREDICTOR_PRESETS,
    PRESET_OBSERVATION,
    TRAIN_SCENARIOS,
    Job,
    Layout,
    ablation_jobs,
    ablation_presets,
    compare_job,
    expected_seconds,
    fingerprint,
    gain_jobs,
    gains_staleness,
    install_run,
    run_staleness,
    strip_run,
    study_pairs,
    train_jobs,
)
from training.evaluation.study.tables import (
    GOAL_MARGIN,
    GOAL_SCENARIOS,
    PLATEAU_GAIN,
    QUALITY_FACTOR,
    ablation_table,
    goal_rows,
    last_quarter_gain,
    overview_rows,
    quality_table,
    run_folder,
    time_to_quality,
    write_quality,
)
from training.runs import atomic_write_json, check_output_folder

__all__ = [
    "ABLATION_MODES",
    "FAILOVER_PRESETS",
    "FAILOVER_ROWS",
    "GOAL_MARGIN",
    "GOAL_SCENARIOS",
    "MODES",
    "MODE_PRESETS",
    "PLATEAU_GAIN",
    "PREDICTOR_PRESETS",
    "PRESET_OBSERVATION",
    "QUALITY_FACTOR",
    "TRAIN_SCENARIOS",
    "Job",
    "Layout",
    "ablation_presets",
    "ablation_table",
    "build_parser",
    "cli",
    "goal_rows",
    "last_quarter_gain",
    "main",
    "overview_rows",
    "quality_table",
    "run_folder",
    "strip_run",
    "study_pairs",
    "time_to_quality",
]

SUMMARY = "study_summary.json"


def _names(choices):
    def parse(text: str) -> list[str]:
        names = [n.strip() for n in text.split(",") if n.strip()]
        unknown = [n for n in names if n not in choices]
        if not names or unknown:
            raise argparse.ArgumentTypeError(
                f"{text!r}: give a comma-separated list of {', '.join(choices)}"
            )
        if len(set(names)) != len(names):
            raise argparse.ArgumentTypeError(f"{text!r} names one twice")
        return names

    parse.__name__ = "list"
    return parse


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {value}")
    return value


def _scale(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}") from None
    if not (math.isfinite(value) and 0 < value <= 100):
        raise argparse.ArgumentTypeError(f"must be a number in (0, 100], got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m training.study",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: a pool of processes; ray: every job a Ray task with one CPU")  # fmt: skip
    p.add_argument("--jobs", type=positive_int, default=2,
                   help="local backend: jobs side by side (at most the machine's CPUs)")  # fmt: skip
    p.add_argument("--address", default=None,
                   help="ray backend: the cluster (auto, host:port; default $RAY_ADDRESS, "
                   "else a local Ray)")  # fmt: skip
    p.add_argument("--num-cpus", type=positive_int, default=None,
                   help="ray backend, local Ray: its CPUs (default the machine's)")  # fmt: skip
    p.add_argument("--seeds", type=positive_int, default=5, help="training seeds per run")
    p.add_argument("--modes", type=_names(MODES), default=list(MODES),
                   help=f"learners, comma-separated ({','.join(MODES)})")  # fmt: skip
    p.add_argument("--scenarios", "--train-scenarios", dest="scenarios",
                   type=_names(SCENARIO_NAMES), default=list(TRAIN_SCENARIOS),
                   help="training presets, comma-separated")  # fmt: skip
    p.add_argument("--budget-scale", type=_scale, default=1.0,
                   help="multiplies every run's budget and evaluation period")  # fmt: skip
    p.add_argument("--out", type=Path, default=None,
                   help="the study's root (models/, configs/, results/, scratch/; default the "
                   "shipped locations)")  # fmt: skip
    p.add_argument("--episodes", type=positive_int, default=None,
                   help="comparison episodes per scenario (default: the suite's)")  # fmt: skip
    p.add_argument("--no-plots", action="store_true",
                   help="the comparisons write tables only (no figures)")  # fmt: skip
    p.add_argument("--skip-gains", action="store_true",
                   help="use the checked-in tuned gains instead of searching them")  # fmt: skip
    p.add_argument("--ablation-seeds", type=_non_negative_int, default=2,
                   help="seeds of the ablation without the observation options (0: leave it "
                   "out)")  # fmt: skip
    p.add_argument("--redo", action="store_true",
                   help="run every job again, current or not")  # fmt: skip
    p.add_argument("--dry-run", action="store_true",
                   help="print each job's command and whether it would run, and why")  # fmt: skip
    return p


class Study:
    """The jobs of one invocation, their states and the summary (the driver's side)."""

    def __init__(self, args, layout: Layout):
        self.args, self.layout = args, layout
        gains = [] if args.skip_gains else gain_jobs(layout)
        trains = train_jobs(layout, args.seeds, args.modes, args.scenarios, args.budget_scale,
                            args.skip_gains)  # fmt: skip
        compare = compare_job(layout, args.seeds, args.modes, args.scenarios, args.episodes,
                              args.skip_gains, trains)  # fmt: skip
        if args.no_plots:
            compare.argv.append("--no-plots")
        pp_trains, pp_compares = ablation_jobs(layout, args.ablation_seeds, args.modes,
                                               args.scenarios, args.seeds, args.budget_scale,
                                               args.skip_gains, args.episodes)  # fmt: skip
        self.jobs = {j.key: j for j in [*gains, *trains, compare, *pp_trains, *pp_compares]}
        path = layout.results / SUMMARY
        old = _read_json(path)
        self.previous = old.get("jobs", {}) if isinstance(old.get("jobs"), dict) else {}
        self.state: dict[str, dict] = {}
        self.status: dict[
            str, str
        ] = {}  # pending, running, done, kept, failed, blocked, interrupted
        self.attempts: dict[str, int] = {}
        self.decided: dict[str, str | None] = {}  # decided once its inputs are done

    # -------------------------------------------------------------------- what is current
    def staleness(self, job: Job) -> str | None:
        if self.args.redo:
            return "--redo"
        if job.kind == "train":
            return run_staleness(job)
        if job.kind == "gains":
            return gains_staleness(job)
        entry = self.previous.get(job.key) or {}
        if not job.output.is_file():
            return "not compared yet"
        if entry.get("status") not in ("done", "kept") or entry.get("fingerprint") != fingerprint(
            job
        ):
            return "what it reads changed (or no record of the comparison)"
        return None

    def _kept_entry(self, job: Job) -> dict:
        entry = dict(self.previous.get(job.key) or {})
        if job.kind == "train":
            run = _run_seconds(job.output)
            wall = entry.get("wall_seconds")
            if not isinstance(wall, int | float):
                entry["wall_seconds"] = run
                entry.setdefault("where", "unknown (before the study recorded it)")
            elif run is not None and (
                entry["run_seconds"] != run if "run_seconds" in entry else run > wall
            ):
                # Not the run this job trained: its training time differs from the one recorded
                # with the job (or, in a summary from before that record, exceeds the job's
                # whole time). The run was replaced outside the study; its own time stands.
                entry["wall_seconds"] = run
                entry["where"] = "outside the study (the run's train_summary.json)"
            entry["run_seconds"] = run
        entry.update(status="kept", kind=job.kind, label=job.label, command=job.command_line())
        return entry

    def decide(self) -> dict[str, str | None]:
        """Each job's reason to run (``None``: kept). A job that needs a job which runs is
        stale too, once that one has run: decided again then (see :meth:`ready`)."""
        reasons = {}
        for key, job in self.jobs.items():  # in order: a job's inputs come before it
            upstream = any(reasons.get(d) is not None for d in job.deps)
            reasons[key] = self.staleness(job)
            if reasons[key] is None and upstream:
                reasons[key] = "maybe: decided once its inputs are redone"
        return reasons

    # -------------------------------------------------------------------------- running
    def ready(self) -> list[Job]:
        out = []
        for key, job in self.jobs.items():
            if self.status[key] != "pending":
                continue
            deps = [self.status[d] for d in job.deps if d in self.status]
            if any(s in ("failed", "blocked", "interrupted") for s in deps):
                self.status[key] = "blocked"
                self.state[key] = {"status": "blocked", "kind": job.kind, "label": job.label,
                                   "command": job.command_line(),
                                   "blocked_by": [d for d in job.deps if self.status.get(d) in ("failed", "blocked", "interrupted")]}  # fmt: skip
                continue
            if all(s in ("done", "kept") for s in deps):
                # decided once its inputs are final (a gain search before it may have run)
                if key not in self.decided:
                    self.decided[key] = self.staleness(job)
                reason = self.decided[key]
                if reason is None:
                    self.status[key] = "kept"
                    self.state[key] = self._kept_entry(job)
                    if job.staging is not None:  # what an earlier, killed study left there
                        shutil.rmtree(job.staging, ignore_errors=True)
                    continue
                out.append(job)
        return out

    def start(self, job: Job) -> tuple[list[str], Path]:
        self.status[job.key] = "running"
        self.attempts[job.key] = self.attempts.get(job.key, 0) + 1
        if job.staging is not None:
            shutil.rmtree(job.staging, ignore_errors=True)  # an interrupted run: from scratch
            job.staging.parent.mkdir(parents=True, exist_ok=True)
        if job.kind == "gains":
            job.output.parent.mkdir(parents=True, exist_ok=True)
        return job.argv, job.log

    def finish(self, key: str, code: int, wall: float, where: str) -> None:
        job = self.jobs[key]
        entry = {"kind": job.kind, "label": job.label, "command": job.command_line(),
                 "log": str(job.log), "wall_seconds": round(wall, 1), "where": where,
                 "attempts": self.attempts[key]}  # fmt: skip
        if code == 0:
            try:
                if job.staging is not None:
                    install_run(job)
                    entry["staleness_after"] = run_staleness(job)
                    entry["run_seconds"] = _run_seconds(job.output)
                if job.kind == "compare":
                    entry["fingerprint"] = fingerprint(job)
            except OSError as exc:
                code, entry["error"] = 1, f"installing the run failed: {exc}"
        if code == 0:
            self.status[key] = "done"
            entry["status"] = "done"
        elif self.stopping:  # the stop's signal ended it (130, 143, or however it ended)
            self.status[key] = "interrupted"
            entry["status"] = "interrupted"
        elif self.attempts[key] < runner.ATTEMPTS and not self.stopping:
            self.status[key] = "pending"  # retried once
            self.decided[key] = "retry"
            entry["status"] = "retrying"
            print(f"[study] {job.label} failed (exit {code}); trying once more", file=sys.stderr)
        else:
            self.status[key] = "failed"
            entry.update(status="failed", exit_status=code, log_tail=_tail(job.log))
        self.state[key] = entry
        self.write_summary()

    stopping = False

    # ----------------------------------------------------------------------- bookkeeping
    def remaining_seconds(self, lanes: int) -> tuple[float, bool]:
        """The estimated wall time left, and whether it is a lower bound (some job of a kind
        not timed yet: it counts as zero)."""
        done = {k: v for k, v in self.state.items() if v.get("status") in ("done", "kept")}
        todo = [j for k, j in self.jobs.items() if self.status[k] in ("pending", "running")]
        walls = [expected_seconds(j, self.previous, done) for j in todo]
        known = [w for w in walls if math.isfinite(w)]
        if todo and not known:
            return math.nan, True
        return sum(known) / max(1, lanes), len(known) < len(walls)

    def write_summary(self, extra: dict | None = None) -> dict:
        import cotransport_env

        jobs = {}
        for key, job in self.jobs.items():
            entry = self.state.get(key) or {"status": self.status.get(key, "pending"),
                                            "kind": job.kind, "label": job.label,
                                            "command": job.command_line()}  # fmt: skip
            jobs[key] = entry
        counts: dict[str, int] = {}
        for e in jobs.values():
            counts[e["status"]] = counts.get(e["status"], 0) + 1
        summary = {"package_version": cotransport_env.__version__, "counts": counts,
                   "job_seconds": job_seconds(jobs), **(extra or {}), "jobs": jobs}  # fmt: skip
        self.layout.results.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.layout.results / SUMMARY, summary)
        return summary


def job_seconds(jobs: dict) -> dict:
    """What the study's jobs took, from each job's recorded ``wall_seconds`` (a kept job keeps
    the time of the invocation that ran it, or its run's own ``train_summary.json``): the
    total and per kind, in seconds, and the jobs with no recorded time (``untimed``: e.g. gain
    searches kept from before the study timed them). The whole study's time on ``L`` lanes is
    about ``total / L`` (README, benchmark page); this invocation's own time is
    ``wall_seconds``.

    >>> job_seconds({"a": {"kind": "train", "wall_seconds": 10.0},
    ...              "b": {"kind": "train", "wall_seconds": 5.5}, "c": {"kind": "gains"}})
    {'total': 15.5, 'by_kind': {'train': 15.5}, 'untimed': ['c']}
    """
    by_kind: dict[str, float] = {}
    untimed = []
    for key, e in jobs.items():
        wall = e.get("wall_seconds")
        if isinstance(wall, int | float) and not isinstance(wall, bool) and math.isfinite(wall):
            by_kind[e.get("kind", "?")] = by_kind.get(e.get("kind", "?"), 0.0) + float(wall)
        else:
            untimed.append(key)
    total = round(sum(by_kind.values()), 1)
    return {"total": total, "by_kind": {k: round(v, 1) for k, v in by_kind.items()},
            "untimed": untimed}  # fmt: skip


def _run_seconds(run: Path) -> float | None:
    """The training time a run recorded (``train_summary.json``), ``None`` without one."""
    wall = _read_json(run / "train_summary.json").get("wall_seconds")
    return float(wall) if isinstance(wall, int | float) and math.isfinite(wall) else None


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def _tail(log: Path, lines: int = 15) -> list[str]:
    try:
        return log.read_text(errors="replace").splitlines()[-lines:]
    except OSError:
        return ["(no log)"]


def _backend(parser, args):
    if args.backend == "local":
        cpus = os.cpu_count() or 1
        if args.jobs > cpus:
            parser.error(f"--jobs {args.jobs}: this machine has {cpus} CPUs and each job uses "
                         "one (more would oversubscribe them); pass at most that")  # fmt: skip
        return runner.LocalBackend(args.jobs)
    import importlib.util

    from training.cluster import ClusterError, init_ray, ray_address

    if importlib.util.find_spec("ray") is None:
        parser.error("--backend ray needs ray: pip install 'cotransport-env[rllib]'")
    try:
        address = ray_address(args.address)
        cpus = init_ray(address, 1, "the study (one CPU a job)", num_cpus=args.num_cpus)
    except (ClusterError, ValueError) as exc:
        parser.error(str(exc))
    return runner.RayBackend(cpus)


def _lock(parser, results: Path):
    """Hold ``results/.study.lock`` while the study runs: a second study on the same root would
    empty the first one's staging folders."""
    import fcntl

    handle = open(results / ".study.lock", "a")  # "a": an existing lock file is not rewritten
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        parser.error(f"another study is running on {results.parent if results.name == 'results' else results} "
                     f"(it holds {results / '.study.lock'}); wait for it or stop it first")  # fmt: skip
    return handle


def _tables(study: Study) -> list[str]:
    """The driver's own step: the tables from what the jobs wrote (rebuilt when a comparison
    ran in this invocation or a table is missing). Returns what it wrote."""
    from baselines.tables import write_table

    args, layout = study.args, study.layout
    out = layout.results
    compares = [k for k, j in study.jobs.items() if j.kind == "compare"]
    ran = any(study.status[k] == "done" for k in compares)
    if not all(study.status[k] in ("done", "kept") for k in compares):
        return []
    written = []
    names = ("time_to_quality", "goals", "overview")
    if ran or not all((out / f"{n}.md").is_file() for n in names):
        rows = quality_table(layout.models, args.seeds, study_pairs(args.modes, args.scenarios))
        write_quality(rows, out)
        write_table(goal_rows(out), out / "goals", "written by python -m training.study")
        write_table(overview_rows(out), out / "overview", "written by python -m training.study")
        written += list(names)
    presets = [k.split("/")[-1] for k in compares if k.startswith("ablation/")]
    if presets and (ran or not (out / "ablation.md").is_file()):
        write_table(ablation_table(out, presets), out / "ablation",
                    "written by python -m training.study")  # fmt: skip
        written.append("ablation")
    return written


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.out is not None:
        try:
            check_output_folder(args.out, "--out")
        except ValueError as exc:
            parser.error(str(exc))
    if args.backend == "local" and (args.address is not None or args.num_cpus is not None):
        parser.error("--address and --num-cpus apply to --backend ray")
    if args.address is not None and args.num_cpus is not None:
        parser.error("--num-cpus sets a local Ray's CPUs; a cluster (--address) has its own")
    layout = Layout.of(args.out)
    study = Study(args, layout)
    reasons = study.decide()
    if args.dry_run:
        for key, job in study.jobs.items():
            why = reasons[key]
            print(
                f"{'run ' if why else 'keep'} {job.command_line()}" + (f"  # {why}" if why else "")
            )
        return {"reasons": reasons}
    backend = _backend(parser, args)
    layout.results.mkdir(parents=True, exist_ok=True)
    lock = _lock(parser, layout.results)
    for key in study.jobs:
        study.status[key] = "pending"
    started = time.perf_counter()
    progress = runner.Progress(len(study.jobs), 0)

    def show():
        done = sum(s in ("done", "kept", "failed", "blocked") for s in study.status.values())
        running = [study.jobs[k].label for k, s in study.status.items() if s == "running"]
        progress.update(done, running, *study.remaining_seconds(backend.lanes))

    def finish(*result):
        study.finish(*result)
        show()

    def ready():
        jobs = study.ready()
        show()
        return jobs

    def on_stop(signum):
        study.stopping = True

    try:
        signum = runner.run(backend, ready, study.start, finish, show, on_stop)
    finally:
        progress.close()
        lock.close()  # the tables are the driver's own step: no job runs past here
        if args.backend == "ray":
            import ray

            ray.shutdown()
    extra = {"backend": args.backend, "lanes": backend.lanes,
             "wall_seconds": round(time.perf_counter() - started, 1)}  # fmt: skip
    if signum is not None:
        study.stopping = True
        for key, s in study.status.items():
            if s == "pending":
                study.state.setdefault(key, {"status": "pending", "kind": study.jobs[key].kind,
                                             "label": study.jobs[key].label,
                                             "command": study.jobs[key].command_line()})  # fmt: skip
        study.write_summary(extra={**extra, "stopped_by": signum})
        print(f"[study] stopped by signal {signum}; run the same command again to continue",
              file=sys.stderr)  # fmt: skip
        raise SystemExit(128 + signum)
    failed = [k for k, s in study.status.items() if s == "failed"]
    if not failed:
        extra["tables_written"] = _tables(study)
    summary = study.write_summary(extra=extra)
    if failed:
        report = "\n".join(
            f"- {study.jobs[k].label} (exit {study.state[k].get('exit_status')}), log "
            f"{study.jobs[k].log}:\n    " + "\n    ".join(study.state[k].get("log_tail", []))
            for k in failed
        )
        blocked = [study.jobs[k].label for k, s in study.status.items() if s == "blocked"]
        raise RuntimeError(f"{len(failed)} job(s) failed twice:\n{report}\nnot run, they need "
                           f"those: {', '.join(blocked) or 'none'}")  # fmt: skip
    counts = summary["counts"]
    print(f"[study] done in {extra['wall_seconds'] / 60:.1f} min: "
          + ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
          + f"; tables in {layout.results}/")  # fmt: skip
    return summary


def cli(argv=None) -> None:
    try:
        main(argv)
    except (RuntimeError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(1) from None
