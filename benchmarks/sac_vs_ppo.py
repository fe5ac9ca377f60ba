"""SAC against PPO single on nominal (issue 22): wall time to quality, and SAC's throughput on
stable-baselines3 against SBX.

    python -m benchmarks.sac_vs_ppo quality --seeds 0 1 --ppo-budget 4000000 --sac-budget 500000
    python -m benchmarks.sac_vs_ppo throughput --seconds 20 --rounds 2

``quality`` trains each learner (``--learners``: ``ppo`` = ``train_ppo --mode single`` with the
shipped ``single.json``, ``sac`` = ``--mode sac`` on SB3, ``sac_sbx`` = ``--mode sac --backend
sbx``, both with ``sac.json``) one after the other in this process, seed by seed, to its
budget, and reads each run's wall time to quality off its training-time evaluations as the
study does (``training.evaluation.study.tables.time_to_quality``: the first evaluation whose
mean tracking error is at most 1.5x the tuned QP's on the same evaluation episodes). It
prints one row per learner: the seeds that reached the target, the median wall time and
env-steps to it, env-steps/s, and the wall-time ratio to PPO single of the same run (> 1: slower
than PPO). Learners that share the machine with other work get slower alike only if they run
interleaved: run it on a quiet machine, or compare the ratios only.

``throughput`` measures env-steps/s of SAC's ``learn`` (collection and updates, after a
warm-up past ``learning_starts`` that also compiles SBX's jitted functions) on SB3 and on SBX
with the same settings (default: 128 copies, 16 gradient steps of 256 per vector step,
[256, 256] networks), each for ``--seconds``, alternated ``--rounds`` times in this process,
and prints each measurement and the SBX/SB3 ratio of their medians. One torch thread and one
XLA thread.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

# One XLA thread, as torch gets one (train_ppo does the same for --backend sbx); before jax.
if "jax" not in sys.modules and "intra_op_parallelism_threads" not in os.environ.get(
    "XLA_FLAGS", ""
):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    ).strip()

import numpy as np

LEARNERS = {
    "ppo": {"mode": "single"},
    "sac": {"mode": "sac", "backend": "sb3"},
    "sac_sbx": {"mode": "sac", "backend": "sbx"},
}
LABELS = {"ppo": "PPO single", "sac": "SAC (SB3)", "sac_sbx": "SAC (SBX)"}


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


# ------------------------------------------------------------------------------ throughput
def _sac(backend: str, ns):
    import torch
    from stable_baselines3.common.vec_env import VecNormalize

    from cotransport_env.sb3 import CoTransportSB3VecEnv
    from training.trainers.sb3.sac import make_sac

    torch.set_num_threads(1)
    venv = VecNormalize(CoTransportSB3VecEnv(num_envs=ns.n_envs), gamma=0.98)
    venv.seed(0)
    hp = {"learning_rate": 3e-4, "buffer_size": 1_000_000, "learning_starts": ns.n_envs * 2,
          "batch_size": ns.batch_size, "tau": 0.005, "gamma": 0.98, "train_freq": 1,
          "gradient_steps": ns.gradient_steps, "ent_coef": "auto",
          "net_arch": list(ns.net_arch)}  # fmt: skip
    model = make_sac(backend, venv, hp, seed=0, verbose=0, tensorboard_log=None)
    model.learn(ns.n_envs * 6, progress_bar=False)  # past learning_starts; SBX compiles here
    return model


def _timed(model, seconds: float) -> float:
    from stable_baselines3.common.callbacks import BaseCallback

    class Stop(BaseCallback):
        def _on_step(self) -> bool:
            return time.perf_counter() - self.t0 < seconds

    stop = Stop()
    stop.t0 = time.perf_counter()
    before = model.num_timesteps
    model.learn(10**9, callback=stop, reset_num_timesteps=False, progress_bar=False)
    return (model.num_timesteps - before) / (time.perf_counter() - stop.t0)


def throughput(ns) -> dict[str, list[float]]:
    models = {b: _sac(b, ns) for b in ns.backends}
    rates: dict[str, list[float]] = {b: [] for b in ns.backends}
    for k in range(ns.rounds):
        for b in ns.backends:
            rates[b].append(_timed(models[b], ns.seconds))
            print(f"round {k}: {b} SAC {rates[b][-1]:,.0f} env-steps/s", flush=True)
    med = {b: float(np.median(r)) for b, r in rates.items()}
    print(f"settings: {ns.n_envs} copies, {ns.gradient_steps} gradient steps of "
          f"{ns.batch_size} per vector step, net {list(ns.net_arch)}, {ns.seconds} s each")  # fmt: skip
    for b, m in med.items():
        print(f"{b}: median {m:,.0f} env-steps/s")
    if {"sb3", "sbx"} <= set(med):
        print(f"SBX / SB3: {med['sbx'] / med['sb3']:.2f}x")
    return rates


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
    t = sub.add_parser("throughput", help="env-steps/s of SB3 SAC and SBX SAC, alternated")
    t.add_argument("--backends", nargs="+", choices=["sb3", "sbx"], default=["sb3", "sbx"])
    t.add_argument("--seconds", type=float, default=20.0)
    t.add_argument("--rounds", type=int, default=2)
    t.add_argument("--n-envs", type=int, default=128)
    t.add_argument("--gradient-steps", type=int, default=16)
    t.add_argument("--batch-size", type=int, default=256)
    t.add_argument("--net-arch", type=int, nargs="+", default=[256, 256])
    ns = p.parse_args(argv)
    return quality(ns) if ns.command == "quality" else throughput(ns)


if __name__ == "__main__":
    main()
