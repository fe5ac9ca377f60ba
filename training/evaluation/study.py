"""The whole benchmark in one command: gain searches, every seed of every run, the tables.

    python -m training.study [--jobs 2] [--seeds 5] [--out docs/results/study]
    make study                                   # the same, from a fresh clone

Steps, each a subprocess of this package's own command-line tools (so that what the study
runs is exactly what a user can run by hand; every command is printed and logged):

1. ``training.gain_search --scenario S --write-configs`` for every scenario ``S`` of
   :data:`cotransport_env.task.SCENARIO_NAMES`: the tuned QP gets the same tuning budget on
   every preset, on that preset's training seeds.
2. ``training.train_ppo --mode M --scenario P --seed k`` for every mode ``M`` of
   :data:`MODES`, training preset ``P`` of :data:`TRAIN_SCENARIOS` and seed ``k <
   --seeds``, into ``<models>/<P>/<M>/seed<k>`` (``--models``, default ``training/models``),
   keeping only each run's data files (the zips and pickles are code, see the README).
3. ``training.compare --scenario all`` with every group of seeds as one policy row, into
   ``--out``: ``results.md``, ``results.csv`` and the plots.
4. :func:`time_to_quality`: per mode and training preset, the wall time until the
   training-time evaluation's mean tracking error first reaches :data:`QUALITY_FACTOR` times
   the tuned QP's on the same episodes; ``time_to_quality.md``/``.csv`` in ``--out``.
   :func:`goal_rows` reads the issue's goals off ``results.csv``: ``goals.md``/``.csv``.
5. One policy for every preset or one per preset? ``--per-preset-seeds`` seeds of
   :data:`PER_PRESET_MODE` trained on each other scenario (into ``--scratch``, not shipped),
   each compared on its own scenario with the same mode trained on the nominal and the hard
   preset (``training.compare --scenario P``); ``per_preset.md``/``.csv`` in ``--out``.

``--jobs`` processes run side by side (default 2, the cores of the machine this was measured
on; each training process uses one torch thread). The study's wall time per step is written to
``study_summary.json`` in ``--out``. A step that fails stops the study with its exit status and
the log's last lines; nothing is skipped or quietly reused: a run folder that exists is
overwritten only because the study says ``--overwrite`` to ``train_ppo``, which refuses to
empty anything that is not a run folder.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cotransport_env.task import SCENARIO_NAMES
from training import MODELS_DIR
from training.cli import positive_int
from training.evaluation.compare import is_learned
from training.runs import atomic_write_text

__all__ = ["MODES", "QUALITY_FACTOR", "TRAIN_SCENARIOS", "Job", "main", "time_to_quality"]

#: The learners of the study, in the order of the tables.
MODES = ("single", "residual", "mappo")
#: The training presets: the nominal task, and every failure at once (one policy for all).
TRAIN_SCENARIOS = ("nominal", "hard")
#: "Quality" for the wall-time criterion: this many times the tuned QP's error.
QUALITY_FACTOR = 1.5
#: The mode of the per-preset experiment (step 5).
PER_PRESET_MODE = "single"
DEFAULT_SCRATCH = Path("outputs/study")

DEFAULT_OUT = Path("docs/results/study")
#: What a run keeps in the repository (the rest is code or scratch: see the README).
KEEP_SUFFIXES = (".json", ".csv", ".npz")


@dataclass
class Job:
    """One subprocess of the study: its command, where its log goes, a label."""

    label: str
    argv: list[str]
    log: Path

    def command_line(self) -> str:
        return " ".join(self.argv)


def _python() -> list[str]:
    return [sys.executable, "-m"]


def _shown(path: Path) -> str:
    """``path`` relative to the working folder where it lies inside it (the commands are
    written into the result files: no machine's absolute paths there)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def gain_jobs(logs: Path) -> list[Job]:
    return [
        Job(
            f"gains {s}",
            [*_python(), "training.gain_search", "--scenario", s, "--write-configs"],
            logs / f"gain_search_{s}.log",
        )
        for s in SCENARIO_NAMES
    ]


def run_folder(models: Path, scenario: str, mode: str, seed: int) -> Path:
    return models / scenario / mode / f"seed{seed}"


def train_jobs(models: Path, seeds: int, modes, scenarios, logs: Path,
               total_timesteps: int | None = None) -> list[Job]:  # fmt: skip
    jobs = []
    # Seed-major order: with fewer lanes than runs, every (mode, preset) gets its first
    # seeds early, so an interrupted study still has a full table at fewer seeds.
    for seed in range(seeds):
        for scenario in scenarios:
            for mode in modes:
                out = run_folder(models, scenario, mode, seed)
                argv = [*_python(), "training.train_ppo", "--mode", mode, "--scenario",
                        scenario, "--seed", str(seed), "--out", _shown(out), "--overwrite",
                        "--no-progress-bar"]  # fmt: skip
                if total_timesteps is not None:
                    argv += ["--total-timesteps", str(total_timesteps)]
                jobs.append(Job(f"train {mode} {scenario} seed {seed}", argv,
                                logs / f"train_{scenario}_{mode}_seed{seed}.log"))  # fmt: skip
    return jobs


def strip_run(folder: Path) -> None:
    """Keep a run's data files only (no checkpoints, zips or pickles)."""
    shutil.rmtree(folder / "checkpoints", ignore_errors=True)
    for path in folder.iterdir():
        if path.is_file() and path.suffix not in KEEP_SUFFIXES:
            path.unlink()


def run_jobs(jobs: Sequence[Job], lanes: int, env: dict) -> dict[str, float]:
    """Run ``jobs`` with at most ``lanes`` at a time; stop at the first failure
    (``RuntimeError`` naming the job, its command and its log's tail). Returns the wall
    seconds of each job."""
    pending, running, seconds = list(jobs), {}, {}
    try:
        while pending or running:
            while pending and len(running) < lanes:
                job = pending.pop(0)
                job.log.parent.mkdir(parents=True, exist_ok=True)
                print(f"[study] start {job.label}: {job.command_line()}", flush=True)
                handle = job.log.open("w")
                proc = subprocess.Popen(job.argv, stdout=handle, stderr=subprocess.STDOUT, env=env)
                running[proc] = (job, handle, time.perf_counter())
            time.sleep(0.5)
            for proc in [p for p in running if p.poll() is not None]:
                job, handle, start = running.pop(proc)
                handle.close()
                seconds[job.label] = time.perf_counter() - start
                if proc.returncode != 0:
                    tail = job.log.read_text(errors="replace").splitlines()[-15:]
                    raise RuntimeError(
                        f"{job.label} failed with exit status {proc.returncode}: "
                        f"{job.command_line()}\nlast lines of {job.log}:\n" + "\n".join(tail)
                    )
                print(f"[study] done  {job.label} in {seconds[job.label]:.0f} s", flush=True)
    finally:
        for proc, (_job, handle, _) in running.items():
            proc.terminate()
            proc.wait()
            handle.close()
    return seconds


# ---------------------------------------------------------------------------- time to quality
def _eval_log(folder: Path) -> dict[str, np.ndarray]:
    path = folder / "eval_log.csv"
    if not path.is_file():
        raise ValueError(f"{path} is missing: {folder} is not a finished train_ppo run")
    lines = path.read_text().strip().splitlines()
    header = lines[0].split(",")
    need = ("env_steps", "wall_seconds", "mean_tracking_error")
    missing = [c for c in need if c not in header]
    if missing:
        raise ValueError(f"{path} has no column(s) {missing} (written by an older train_ppo)")
    rows = np.array([[float(x) for x in line.split(",")] for line in lines[1:]])
    return {c: rows[:, header.index(c)] for c in need}


def time_to_quality(folder: Path, target: float) -> tuple[float, float]:
    """``(wall seconds, env-steps)`` until the run's training-time evaluation error first
    reached ``target`` (``inf`` if it never did), from its ``eval_log.csv``."""
    log = _eval_log(folder)
    hit = np.flatnonzero(log["mean_tracking_error"] <= target)
    if hit.size == 0:
        return math.inf, math.inf
    k = int(hit[0])
    return float(log["wall_seconds"][k]), float(log["env_steps"][k])


def qp_reference_error(folder: Path) -> float:
    """The tuned QP's mean tracking error on the episodes the run's training-time evaluation
    plays (its recorded config, its evaluation seeds), with that scenario's tuned gains."""
    from baselines.qp_controller import QPController
    from cotransport_env import TransportConfig
    from training.evaluation import evaluate_policy_on
    from training.evaluation.episodes import EVAL_ENV_SEED
    from training.evaluation.gains import read_gains

    record = json.loads((folder / "args.json").read_text())
    config = TransportConfig.from_record(record["env_config"])
    n = int(record["hyperparameters"]["n_eval_episodes"])
    seeds = [EVAL_ENV_SEED + int(record["args"]["seed"]) + k for k in range(n)]
    gains = read_gains(None, config.control_dt, scenario=config.scenario)
    res = evaluate_policy_on(QPController(config, **gains), config, seeds)
    return float(np.nanmean(res.tracking_error, axis=1).mean())


def quality_table(models: Path, seeds: int, modes, scenarios) -> list[dict]:
    rows = []
    for scenario in scenarios:
        for mode in modes:
            folders = [run_folder(models, scenario, mode, k) for k in range(seeds)]
            # Each seed's evaluation plays its own episodes (EVAL_ENV_SEED + seed + k): each
            # is held to the tuned QP on those.
            targets = [QUALITY_FACTOR * qp_reference_error(f) for f in folders]
            target = float(np.mean(targets))
            times = [time_to_quality(f, t) for f, t in zip(folders, targets, strict=True)]
            walls = np.array([t[0] for t in times])
            reached = np.isfinite(walls)
            summaries = [json.loads((f / "train_summary.json").read_text()) for f in folders]
            rate = np.mean([s["env_steps"] / s["wall_seconds"] for s in summaries])
            rows.append({
                "train_scenario": scenario,
                "mode": mode,
                "mean_target_error": target,
                "seeds_reached": f"{int(reached.sum())}/{seeds}",
                "median_seconds_to_target": float(np.median(walls)) if reached.all() else math.inf,
                "median_env_steps_to_target": float(np.median([t[1] for t in times]))
                if reached.all() else math.inf,
                "env_steps_per_second": float(rate),
                "train_seconds_per_run": float(np.mean([s["wall_seconds"] for s in summaries])),
            })  # fmt: skip
    return rows


def write_quality(rows: list[dict], out: Path) -> None:
    """``time_to_quality.csv`` and ``.md`` in ``out``."""
    from baselines.tables import write_table

    write_table(rows, out / "time_to_quality", "written by python -m training.study")


# ---------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m training.study",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--jobs", type=positive_int, default=2, help="processes side by side")
    p.add_argument("--seeds", type=positive_int, default=5, help="training seeds per run")
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    p.add_argument("--train-scenarios", nargs="+", choices=SCENARIO_NAMES,
                   default=list(TRAIN_SCENARIOS))  # fmt: skip
    p.add_argument("--models", type=Path, default=MODELS_DIR, help="where the runs go")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="tables and plots")
    p.add_argument("--episodes", type=positive_int, default=None,
                   help="comparison episodes per scenario (default: the suite's)")  # fmt: skip
    p.add_argument(
        "--skip-gains",
        action="store_true",
        help="use the checked-in tuned gains instead of searching them again",
    )
    p.add_argument("--total-timesteps", type=positive_int, default=None,
                   help="override every run's budget (a smoke test; the shipped study uses "
                   "the budgets of training/configs/<mode>.json)")  # fmt: skip
    p.add_argument("--per-preset-seeds", type=int, default=2,
                   help="step 5: seeds per preset (0: skip the step)")  # fmt: skip
    p.add_argument("--scratch", type=Path, default=DEFAULT_SCRATCH,
                   help="where step 5's runs go (not shipped)")  # fmt: skip
    p.add_argument(
        "--steps",
        nargs="+",
        choices=STEPS,
        default=list(STEPS),
        help="which steps to run (a later step reads what the earlier ones wrote)",
    )
    p.add_argument("--dry-run", action="store_true", help="print the commands only")
    return p


STEPS = ("gains", "train", "compare", "quality", "per-preset")


def compare_job(models: Path, seeds: int, modes, scenarios, out: Path, logs: Path,
                episodes: int | None) -> Job:  # fmt: skip
    argv = [*_python(), "training.compare", "--scenario", "all", "--out", str(out)]
    if episodes is not None:
        argv += ["--episodes", str(episodes)]
    # One row per (preset, mode): its folder of seed<k>/ runs.
    argv += ["--runs", *(_shown(models / s / m) for s in scenarios for m in modes)]
    return Job("compare", argv, logs / "compare.log")


def per_preset_scenarios(train_scenarios) -> list[str]:
    return [s for s in SCENARIO_NAMES if s not in train_scenarios]


def per_preset_jobs(args, logs: Path) -> tuple[list[Job], list[Job]]:
    """Step 5's training runs and comparisons."""
    trains, compares = [], []
    runs = args.scratch / "per_preset"
    presets = per_preset_scenarios(args.train_scenarios)
    for seed in range(args.per_preset_seeds):
        for preset in presets:
            out = run_folder(runs, preset, PER_PRESET_MODE, seed)
            argv = [*_python(), "training.train_ppo", "--mode", PER_PRESET_MODE, "--scenario",
                    preset, "--seed", str(seed), "--out", _shown(out), "--overwrite",
                    "--no-progress-bar"]  # fmt: skip
            if args.total_timesteps is not None:
                argv += ["--total-timesteps", str(args.total_timesteps)]
            trains.append(Job(f"train {PER_PRESET_MODE} {preset} seed {seed} (per preset)",
                              argv, logs / f"per_preset_{preset}_seed{seed}.log"))  # fmt: skip
    if args.per_preset_seeds == 0:
        return trains, compares
    for preset in presets:
        groups = [runs / preset / PER_PRESET_MODE]
        groups += [args.models / t / PER_PRESET_MODE for t in args.train_scenarios]
        argv = [*_python(), "training.compare", "--scenario", preset, "--no-plots", "--out",
                _shown(args.out / "per_preset" / preset), "--runs", *map(_shown, groups)]  # fmt: skip
        if args.episodes is not None:
            argv += ["--episodes", str(args.episodes)]
        compares.append(Job(f"compare {preset} (per preset)", argv,
                            logs / f"per_preset_compare_{preset}.log"))  # fmt: skip
    return trains, compares


#: The scenarios where the best learned policy should be 30% below the tuned QP.
GOAL_SCENARIOS = ("mismatch", "delayed", "disturbed", "hard")
GOAL_MARGIN = 0.30


def _results(out: Path) -> list[dict]:
    import csv

    path = out / "results.csv"
    if not path.is_file():
        raise ValueError(f"{path} is missing: run the study's compare step first")
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def goal_rows(out: Path) -> list[dict]:
    """The goals of the benchmark, read off the comparison's ``results.csv`` in ``out``.

    - On each of :data:`GOAL_SCENARIOS`: the learned row with the lowest mean tracking error
      (any mode, any training preset; picking the best of several rows favours it a little)
      at least :data:`GOAL_MARGIN` below the tuned QP's mean, and the 95% CI of the paired
      difference below zero.
    - On ``nominal``: PPO single (trained on nominal) within 1.5x the tuned QP's mean error,
      and MAPPO (trained on nominal) within 1.5x PPO single's.
    """
    rows = _results(out)
    goals = []
    for scenario in GOAL_SCENARIOS:
        mine = [r for r in rows if r["scenario"] == scenario]
        qp = next(r for r in mine if r["policy"].startswith("QP, tuned"))
        best = min((r for r in mine if is_learned(r["policy"])),
                   key=lambda r: float(r["mean_tracking_error"]))  # fmt: skip
        rel = float(best["rel_diff_to_tuned_qp"])
        met = rel <= -GOAL_MARGIN and float(best["diff_to_tuned_qp_ci_high"]) < 0
        goals.append({
            "goal": f"{scenario}: best learned >= {GOAL_MARGIN:.0%} below the tuned QP, CI < 0",
            "policy": best["policy"],
            "value": f"{float(best['mean_tracking_error']):.4g} vs {float(qp['mean_tracking_error']):.4g} m/s: "
                     f"{rel:+.1%} [{float(best['rel_diff_to_tuned_qp_ci_low']):+.1%}, "
                     f"{float(best['rel_diff_to_tuned_qp_ci_high']):+.1%}]",
            "met": "yes" if met else "no",
        })  # fmt: skip
    nominal = {r["policy"]: r for r in rows if r["scenario"] == "nominal"}
    qp = next(r for k, r in nominal.items() if k.startswith("QP, tuned"))
    for label, ref_label, what in (("PPO single", None, "the tuned QP"),
                                   ("MAPPO", "PPO single", "PPO single")):  # fmt: skip
        if label not in nominal:
            continue
        ref = qp if ref_label is None else nominal[ref_label]
        ratio = float(nominal[label]["mean_tracking_error"]) / float(ref["mean_tracking_error"])
        goals.append({
            "goal": f"nominal: {label} within 1.5x {what}",
            "policy": label,
            "value": f"{ratio:.2f}x ({float(nominal[label]['mean_tracking_error']):.4g} vs "
                     f"{float(ref['mean_tracking_error']):.4g} m/s)",
            "met": "yes" if ratio <= 1.5 else "no",
        })  # fmt: skip
    return goals


def overview_rows(out: Path) -> list[dict]:
    """One row per policy, one column per scenario: the mean tracking error (m/s) and, for
    the learned and QP rows, the paired difference to that scenario's tuned QP in percent,
    with the episodes lost; from ``results.csv``."""
    rows = _results(out)
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    table: dict[str, dict] = {}
    for r in rows:
        label = r["policy"]
        if label.startswith("QP, tuned"):
            label = "QP, tuned gains (per scenario)"
        elif is_learned(label):
            # "PPO single" on its own training preset, "PPO single, trained on scenario=X"
            # elsewhere: one row per (mode, training preset).
            base, _, trained = label.partition(", trained on scenario=")
            label = f"{base}, trained on {trained or r['scenario']}"
        cell = f"{float(r['mean_tracking_error']):.4f}"
        rel = r.get("rel_diff_to_tuned_qp", "")
        if rel not in ("", "nan") and not r["policy"].startswith("QP, tuned"):
            cell += f" ({float(rel):+.0%})"
        cell += f", {r['episodes_lost']}/{r['episodes']} lost" if r["episodes_lost"] != "0" else ""
        table.setdefault(label, {"policy": label})[r["scenario"]] = cell
    return [{"policy": v["policy"], **{s: v.get(s, "") for s in scenarios}} for v in table.values()]


def _with_ci(row: dict, key: str, pct: bool = False) -> str:
    v = [float(row[key + s]) for s in ("", "_ci_low", "_ci_high")]
    if pct:
        return f"{v[0]:+.1%} [{v[1]:+.1%}, {v[2]:+.1%}]"
    return f"{v[0]:.4f} [{v[1]:.4f}, {v[2]:.4f}]"


def per_preset_table(out: Path, presets) -> list[dict]:
    """The tuned QP's and the learned rows of each per-preset comparison (its results.csv),
    formatted: mean, IQM with its 95% CI, the paired difference to the tuned QP with its CI."""
    import csv

    rows = []
    for preset in presets:
        path = out / "per_preset" / preset / "results.csv"
        if not path.is_file():
            raise ValueError(f"{path} is missing: the per-preset comparison did not run")
        with open(path, newline="") as f:
            for r in csv.DictReader(f):
                label = r["policy"]
                if not (label.startswith("QP, tuned") or is_learned(label)):
                    continue
                if is_learned(label):
                    base, _, trained = label.partition(", trained on scenario=")
                    label = f"{base}, trained on {trained or preset}"

                qp = label.startswith("QP, tuned")
                rows.append({
                    "scenario": preset,
                    "policy": label,
                    "seeds": r["seeds"],
                    "mean (m/s)": f"{float(r['mean_tracking_error']):.4f}",
                    "IQM [95% CI]": _with_ci(r, "iqm_tracking_error"),
                    "vs tuned QP [95% CI]": "reference" if qp
                    else _with_ci(r, "rel_diff_to_tuned_qp", pct=True),
                    "lost": f"{r['episodes_lost']}/{r['episodes']}",
                })  # fmt: skip
    return rows


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    logs = args.out / "logs"
    if args.per_preset_seeds < 0:
        raise ValueError(f"--per-preset-seeds must be >= 0, got {args.per_preset_seeds}")
    steps = set(args.steps)
    gains = [] if args.skip_gains or "gains" not in steps else gain_jobs(logs)
    trains = train_jobs(args.models, args.seeds, args.modes, args.train_scenarios, logs,
                        args.total_timesteps) if "train" in steps else []  # fmt: skip
    compare = compare_job(args.models, args.seeds, args.modes, args.train_scenarios, args.out,
                          logs, args.episodes)  # fmt: skip
    compares = [compare] if "compare" in steps else []
    pp_trains, pp_compares = per_preset_jobs(args, logs) if "per-preset" in steps else ([], [])
    if args.dry_run:
        for job in [*gains, *trains, *compares, *pp_trains, *pp_compares]:
            print(job.command_line())
        return {}
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    args.out.mkdir(parents=True, exist_ok=True)
    summary, start = {"jobs": args.jobs, "seeds": args.seeds}, time.perf_counter()
    if gains:
        t = time.perf_counter()
        summary["gain_search_seconds"] = run_jobs(gains, args.jobs, env)
        summary["gain_search_wall"] = time.perf_counter() - t
    if trains:
        t = time.perf_counter()
        summary["train_seconds"] = run_jobs(trains, args.jobs, env)
        summary["train_wall"] = time.perf_counter() - t
        for scenario in args.train_scenarios:
            for mode in args.modes:
                for k in range(args.seeds):
                    strip_run(run_folder(args.models, scenario, mode, k))
    if compares:
        t = time.perf_counter()
        run_jobs(compares, 1, env)
        summary["compare_wall"] = time.perf_counter() - t
    if "quality" in steps:
        rows = quality_table(args.models, args.seeds, args.modes, args.train_scenarios)
        write_quality(rows, args.out)
        from baselines.tables import write_table

        write_table(goal_rows(args.out), args.out / "goals", "written by python -m training.study")
        write_table(overview_rows(args.out), args.out / "overview",
                    "written by python -m training.study")  # fmt: skip
    if pp_trains or pp_compares:
        t = time.perf_counter()
        summary["per_preset_train_seconds"] = run_jobs(pp_trains, args.jobs, env)
        summary["per_preset_compare_seconds"] = run_jobs(pp_compares, args.jobs, env)
        summary["per_preset_wall"] = time.perf_counter() - t
        from baselines.tables import write_table

        rows = per_preset_table(args.out, per_preset_scenarios(args.train_scenarios))
        write_table(rows, args.out / "per_preset", "written by python -m training.study")
    summary["total_wall"] = time.perf_counter() - start
    # A partial rerun (--steps) adds to the summary of the whole study.
    path = args.out / "study_summary.json"
    if path.is_file() and set(steps) != set(STEPS):
        summary[f"wall_of_steps_{'+'.join(args.steps)}"] = summary.pop("total_wall")
        summary = {
            **json.loads(path.read_text()),
            **{k: v for k, v in summary.items() if k not in ("jobs", "seeds")},
        }
    atomic_write_text(path, json.dumps(summary, indent=2) + "\n")
    print(f"[study] done in {summary['total_wall'] / 60:.1f} min; tables in {args.out}/")
    return summary


def cli(argv=None) -> None:
    try:
        main(argv)
    except (RuntimeError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    cli()
