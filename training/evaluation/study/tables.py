"""The study's tables read off its runs and comparisons: time to quality (per mode and
training preset, the wall time until the training-time evaluation reaches the tuned QP's error
times :data:`QUALITY_FACTOR`, and whether the budget reached the plateau), the goals, the
overview and the ablation table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from training.evaluation.compare import TRAINED_ON, is_learned

#: "Quality" for the wall-time criterion: this many times the tuned QP's error.
QUALITY_FACTOR = 1.5
#: A run's budget reached the plateau when the best training-time evaluation of its last
#: :data:`PLATEAU_TAIL` of the budget improves on the best before by less than this.
PLATEAU_GAIN = 0.05
PLATEAU_TAIL = 0.25


def run_folder(models: Path, scenario: str, mode: str, seed: int) -> Path:
    """Where the study keeps seed ``seed`` of ``mode`` trained on ``scenario``."""
    return models / scenario / mode / f"seed{seed}"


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


def last_quarter_gain(folder: Path) -> float:
    """How much the best training-time evaluation error of the last :data:`PLATEAU_TAIL` of
    the run's budget improves on the best before it (relative; <= 0: no improvement); NaN
    with fewer than two evaluations on either side."""
    log = _eval_log(folder)
    steps, err = log["env_steps"], log["mean_tracking_error"]
    if steps.size == 0:
        return math.nan
    tail = steps > (1.0 - PLATEAU_TAIL) * steps.max()
    if tail.sum() < 2 or (~tail).sum() < 2:
        return math.nan
    before, last = float(err[~tail].min()), float(err[tail].min())
    return (before - last) / before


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


def quality_table(models: Path, seeds: int, pairs) -> list[dict]:
    """One row per ``(training preset, mode)`` of ``pairs``: the target (the tuned QP's error
    on each seed's evaluation episodes times :data:`QUALITY_FACTOR`), the seeds that reached
    it, the median wall time and env-steps to it, the speed, and the plateau: the seeds whose
    last quarter of the budget improved the best evaluation by less than
    :data:`PLATEAU_GAIN`, and the median of that improvement."""
    rows = []
    for scenario, mode in pairs:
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
        gains = np.array([last_quarter_gain(f) for f in folders])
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
            "env_steps_per_run": float(np.mean([s["env_steps"] for s in summaries])),
            "seeds_at_plateau": f"{int(np.sum(gains < PLATEAU_GAIN))}/{seeds}",
            "median_last_quarter_gain": float(np.nanmedian(gains))
            if np.isfinite(gains).any() else math.nan,
        })  # fmt: skip
    return rows


def write_quality(rows: list[dict], out: Path) -> None:
    """``time_to_quality.csv`` and ``.md`` in ``out``."""
    from baselines.tables import write_table

    write_table(rows, out / "time_to_quality", "written by python -m training.study")


GOAL_SCENARIOS = ("mismatch", "noisy", "delayed", "disturbed", "failure", "hard")
GOAL_MARGIN = 0.30
#: Episodes the best learned row may lose beyond the tuned QP's: this share of the episodes.
GOAL_LOST_SHARE = 0.02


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
      at least :data:`GOAL_MARGIN` below the tuned QP's mean, the 95% CI of the paired
      difference below zero, below the QP + predictor's and the QP + failover's means where
      the scenario has those rows, and no more episodes lost than the tuned QP plus :data:`GOAL_LOST_SHARE` of the
      episodes.
    - On ``nominal``: PPO single (trained on nominal) within 1.5x the tuned QP's mean error
      with no episode lost, and MAPPO (trained on nominal) within 1.5x PPO single's.
    """
    rows = _results(out)
    goals = []
    for scenario in GOAL_SCENARIOS:
        mine = [r for r in rows if r["scenario"] == scenario]
        if not mine:
            continue
        qp = next(r for r in mine if r["policy"].startswith("QP, tuned"))
        stronger = [(name, next((r for r in mine if r["policy"].startswith(name)), None))
                    for name in ("QP + predictor", "QP + failover")]  # fmt: skip
        learned = [r for r in mine if is_learned(r["policy"])]
        if not learned:
            continue
        best = min(learned, key=lambda r: float(r["mean_tracking_error"]))
        rel = float(best["rel_diff_to_tuned_qp"])
        error = float(best["mean_tracking_error"])
        lost, qp_lost = int(best["episodes_lost"]), int(qp["episodes_lost"])
        allowed = qp_lost + math.floor(GOAL_LOST_SHARE * int(best["episodes"]))
        met = rel <= -GOAL_MARGIN and float(best["diff_to_tuned_qp_ci_high"]) < 0
        met = met and lost <= allowed
        value = (f"{error:.4g} vs {float(qp['mean_tracking_error']):.4g} m/s: {rel:+.1%} "
                 f"[{float(best['rel_diff_to_tuned_qp_ci_low']):+.1%}, "
                 f"{float(best['rel_diff_to_tuned_qp_ci_high']):+.1%}]; lost {lost} (QP {qp_lost})")  # fmt: skip
        goal = f"{scenario}: best learned >= {GOAL_MARGIN:.0%} below the tuned QP, CI < 0"
        for name, row in stronger:
            if row is not None:
                met = met and error < float(row["mean_tracking_error"])
                value += f"; {name} {float(row['mean_tracking_error']):.4g}"
                goal += f", below the {name}"
        goals.append({
            "goal": goal + ", lost <= QP's + 2%",
            "policy": best["policy"],
            "value": value,
            "met": "yes" if met else "no",
        })  # fmt: skip
    nominal = [r for r in rows if r["scenario"] == "nominal"]
    qp = next(r for r in nominal if r["policy"].startswith("QP, tuned"))
    own = {label: _trained_on_nominal(nominal, label) for label in ("PPO single", "MAPPO")}
    for label, ref_label, what in (("PPO single", None, "the tuned QP"),
                                   ("MAPPO", "PPO single", "PPO single")):  # fmt: skip
        row = own[label]
        if row is None or (ref_label is not None and own[ref_label] is None):
            continue  # a study without that mode (--modes)
        ref = qp if ref_label is None else own[ref_label]
        ratio = float(row["mean_tracking_error"]) / float(ref["mean_tracking_error"])
        lost = int(row["episodes_lost"])
        met = ratio <= 1.5 and (ref_label is not None or lost == 0)
        goals.append({
            "goal": f"nominal: {label} within 1.5x {what}"
                    + (", no episode lost" if ref_label is None else ""),
            "policy": row["policy"],
            "value": f"{ratio:.2f}x ({float(row['mean_tracking_error']):.4g} vs "
                     f"{float(ref['mean_tracking_error']):.4g} m/s); lost {lost}",
            "met": "yes" if met else "no",
        })  # fmt: skip
    return goals


def _trained_on_nominal(rows: list[dict], label: str) -> dict | None:
    """The nominal suite's row of mode ``label`` trained on nominal: ``label`` itself or
    ``label`` with what its run changed (``"PPO single, 64 of 128 copies in 2 s episodes"``),
    not a row trained on another preset (``", trained on scenario=..."``); ``None`` if the
    study has none, ``ValueError`` naming them if it has several."""
    mine = [r for r in rows
            if (r["policy"] == label or r["policy"].startswith(label + ", "))
            and TRAINED_ON not in r["policy"]]  # fmt: skip
    if len(mine) > 1:
        raise ValueError(
            f"results.csv has {len(mine)} nominal rows of {label} trained on nominal, expected "
            f"one: {[r['policy'] for r in mine]}"
        )
    return mine[0] if mine else None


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
        elif label.startswith("QP + predictor"):
            label = "QP + predictor, tuned (per scenario with a delay)"
        elif label.startswith("QP + failover"):
            label = "QP + failover, tuned (per scenario with robot failures)"
        elif is_learned(label):
            # "PPO single" on its own training preset, "PPO single, trained on scenario=X"
            # elsewhere: one row per (mode, training preset). A training field the suite sets
            # for everyone follows the preset in both ("..., trained with start=ring ...").
            base, _, trained = label.partition(TRAINED_ON)
            if not trained:
                base, sep, rest = base.partition(", trained with ")
                trained = r["scenario"] + (sep + rest if sep else "")
            label = f"{base}, trained on {trained}"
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


def ablation_table(out: Path, presets) -> list[dict]:
    """The tuned QPs' and the learned rows of each ablation comparison (its results.csv: the
    learners with and without the observation options, the same seeds), formatted: mean,
    IQM with its 95% CI, the paired difference to the tuned QP with its CI."""
    import csv

    rows = []
    for preset in presets:
        path = out / "ablation" / preset / "results.csv"
        if not path.is_file():
            raise ValueError(f"{path} is missing: the ablation's comparison did not run")
        with open(path, newline="") as f:
            for r in csv.DictReader(f):
                label = r["policy"]
                if not (label.startswith(("QP, tuned", "QP + predictor", "QP + failover"))
                        or is_learned(label)):  # fmt: skip
                    continue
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
