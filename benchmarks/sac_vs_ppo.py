"""SAC against PPO single on nominal (issue 22): wall time to quality.

    python -m benchmarks.sac_vs_ppo quality --seeds 0 1 --ppo-budget 4000000 --sac-budget 500000

``quality`` trains each learner (``--learners``: ``ppo`` = ``train_ppo --mode single`` with the
shipped ``single.json``, ``sac`` = ``--mode sac``, stable-baselines3's SAC with ``sac.json``)
one after the other in this process, seed by seed, to its budget, and reads each run's wall
time to quality off its training-time evaluations as the study does
(``training.evaluation.study.tables.time_to_quality``: the first evaluation whose mean tracking
error is at most 1.5x the tuned QP's on the same evaluation episodes). It prints one row per
learner: the seeds that reached the target, the median wall time and env-steps to it,
env-steps/s, and the wall-time ratio to PPO single of the same run (> 1: slower than PPO).
Learners that share the machine with other work get slower alike only if they run
interleaved: run it on a quiet machine, or compare the ratios only.

SBX (stable-baselines3's JAX sibling) was measured against SB3 SAC before it was dropped from
the trainer (docs/guide/training.md, "SAC and SBX"): on a busy 2-core machine, 128 copies, 16
gradient steps of 256 per vector step, [256, 256] networks, one torch and one XLA thread,
medians of 2 alternated rounds, SBX SAC ran 286 env-steps/s against SB3 SAC's 171, 1.68x
(read the ratio, not the rates); its wall time to quality was not measured. Revisit SBX if SAC
proves worth shipping.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

LEARNERS = {"ppo": {"mode": "single"}, "sac": {"mode": "sac"}}
LABELS = {"ppo": "PPO single", "sac": "SAC single"}


# ------------------------------------------------------------------------------ quality
def train_one(learner: str, seed: int, budget: int, out: Path, eval_freq: int | None,
              scenario: str) -> Path:  # fmt: skip
    from training.train_ppo import Args, main

    args = Args(**LEARNERS[learner], seed=seed, out=out, total_timesteps=budget,
                eval_freq=eval_freq, scenario=scenario, progress_bar=False,
                checkpoint_freq=10**9)  # fmt: skip
    return main(args)


def quality_rows(folders: dict[str, list[Path]]) -> list[dict]:
    """One row per learner from its run folders (seeds)."""
    from training.evaluation.study.tables import (
        QUALITY_FACTOR,
        qp_reference_error,
        time_to_quality,
    )

    rows = []
    for learner, runs in folders.items():
        targets = [QUALITY_FACTOR * qp_reference_error(f) for f in runs]
        times = [time_to_quality(f, t) for f, t in zip(runs, targets, strict=True)]
        walls = np.array([t[0] for t in times])
        summaries = [json.loads((f / "train_summary.json").read_text()) for f in runs]
        reached = np.isfinite(walls)
        rows.append({
            "learner": LABELS[learner],
            "target_error": float(np.mean(targets)),
            "seeds_reached": f"{int(reached.sum())}/{len(runs)}",
            "median_seconds_to_target": float(np.median(walls)) if reached.all() else math.inf,
            "median_env_steps_to_target": float(np.median([t[1] for t in times]))
            if reached.all() else math.inf,
            "env_steps_per_second": float(np.mean([s["env_steps"] / s["wall_seconds"]
                                                   for s in summaries])),
            "best_eval_error": float(min(_best_error(f) for f in runs)),
        })  # fmt: skip
    ppo = next((r for r in rows if r["learner"] == LABELS["ppo"]), None)
    for r in rows:
        base = ppo["median_seconds_to_target"] if ppo else math.nan
        t = r["median_seconds_to_target"]
        r["time_ratio_to_ppo"] = t / base if math.isfinite(t) and math.isfinite(base) else math.nan
    return rows


def _best_error(folder: Path) -> float:
    lines = (folder / "eval_log.csv").read_text().strip().splitlines()
    col = lines[0].split(",").index("mean_tracking_error")
    return min(float(line.split(",")[col]) for line in lines[1:])


def print_table(rows: list[dict]) -> None:
    cols = list(rows[0])
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values()]
        print("| " + " | ".join(cells) + " |")


def quality(ns) -> list[dict]:
    out = Path(ns.out) if ns.out else Path(tempfile.mkdtemp(prefix="sac_vs_ppo_"))
    folders: dict[str, list[Path]] = {name: [] for name in ns.learners}
    for seed in ns.seeds:
        for learner in ns.learners:
            budget = ns.ppo_budget if learner == "ppo" else ns.sac_budget
            folder = out / f"{learner}-seed{seed}"
            t0 = time.perf_counter()
            train_one(learner, seed, budget, folder, ns.eval_freq, ns.scenario)
            print(f"{learner} seed {seed}: {budget} env-steps in "
                  f"{time.perf_counter() - t0:.1f} s -> {folder}", flush=True)  # fmt: skip
            folders[learner].append(folder)
    rows = quality_rows(folders)
    print_table(rows)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    q = sub.add_parser("quality", help="wall time to 1.5x the tuned QP, against PPO single")
    q.add_argument("--learners", nargs="+", choices=list(LEARNERS), default=list(LEARNERS))
    q.add_argument("--seeds", nargs="+", type=int, default=[0])
    q.add_argument("--ppo-budget", type=int, default=4_000_000)
    q.add_argument("--sac-budget", type=int, default=500_000)
    q.add_argument("--eval-freq", type=int, default=None, help="default: each config's")
    q.add_argument("--scenario", default="nominal")
    q.add_argument("--out", default=None, help="folder of the runs (default: a temporary one)")
    ns = p.parse_args(argv)
    return quality(ns)


if __name__ == "__main__":
    main()
