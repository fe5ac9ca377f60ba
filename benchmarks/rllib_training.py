"""Training throughput of RLlib PPO (``training.train_rllib``) against SB3 PPO, in one run.

    python -m benchmarks.rllib_training [--iterations 3] [--runners 0 1 2] [--out FILE]

Env-steps/s of whole PPO iterations (sampling and the update, at the hyperparameters of
``training/configs/rllib_<mode>.json``) for each mode (``single``: the vector env through
``vector_entry_point``; ``multi``: the PettingZoo env in RLlib's Python copies) and each
number of env-runner processes (0: sampling in the driver), on a local Ray with logical CPUs
for the runners and the driver (on 2 cores, 2 runners and the driver share them). Next to
them, SB3 PPO at the same rollout and update (``n_envs`` x ``n_steps`` = RLlib's batch, the
same minibatch and epochs; one process): ``training.train_ppo``'s env adapters. Each figure
is env-steps over the wall time of ``--iterations`` iterations after one warm-up iteration,
with one torch thread per process; the ratio column is to SB3 of the same mode, measured in
the same run (quote the ratios: this machine is noisy).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.report import add_out_argument, publish
from cotransport_env import TransportConfig
from training import train_rllib


def rllib_rate(mode: str, runners: int, iterations: int) -> float:
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME

    with tempfile.TemporaryDirectory() as tmp:  # prepare checks a run folder; none is written
        plan = train_rllib.prepare(
            train_rllib.Args(mode=mode, num_env_runners=runners, out=Path(tmp) / "run")
        )
    algo = train_rllib.algorithm_config(plan).build_algo()
    try:
        algo.train()  # warm-up: the first iteration pays for compilation and spin-up
        steps0 = algo.metrics.peek((ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME))
        t0 = time.perf_counter()
        for _ in range(iterations):
            result = algo.train()
        wall = time.perf_counter() - t0
        steps = result[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME] - steps0
    finally:
        algo.stop()
    return steps / wall


def sb3_rate(mode: str, iterations: int) -> float:
    from stable_baselines3 import PPO

    from cotransport_env.sb3 import CoTransportMultiAgentSB3VecEnv, CoTransportSB3VecEnv

    hp = json.loads((train_rllib.CONFIG_DIR / f"rllib_{mode}.json").read_text())
    config = TransportConfig()
    rows = config.n_robots if mode == "multi" else 1
    # RLlib's batch counts env-steps (count_steps_by="env_steps"), in multi mode too
    env_steps = hp["train_batch_size_per_learner"]
    n_envs = hp["num_envs_per_env_runner"]
    n_steps = max(1, env_steps // n_envs)
    if mode == "multi":
        venv = CoTransportMultiAgentSB3VecEnv(num_copies=n_envs, config=config)
    else:
        venv = CoTransportSB3VecEnv(num_envs=n_envs, config=config)
    model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=hp["minibatch_size"],
                n_epochs=hp["num_epochs"], learning_rate=hp["lr"], gamma=hp["gamma"],
                policy_kwargs={"net_arch": hp["net_arch"]}, device="cpu", seed=0)  # fmt: skip
    per_iteration = n_steps * venv.num_envs  # SB3 rows
    model.learn(per_iteration)  # warm-up
    t0 = time.perf_counter()
    model.learn(per_iteration * iterations, reset_num_timesteps=False)
    wall = time.perf_counter() - t0
    return per_iteration * iterations / rows / wall


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--runners", type=int, nargs="+", default=[0, 1, 2])
    add_out_argument(p, "rllib_training")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    import ray

    ray.init(num_cpus=max(max(args.runners) + 1, 2), include_dashboard=False,
             log_to_driver=False, configure_logging=False)  # fmt: skip
    train_rllib.register_envs()
    rows = []
    try:
        for mode in train_rllib.MODES:
            ref = sb3_rate(mode, args.iterations)
            rows.append((mode, "SB3 PPO (1 process)", ref, 1.0))
            for r in args.runners:
                rate = rllib_rate(mode, r, args.iterations)
                rows.append((mode, f"RLlib PPO, {r} env runner{'s' if r != 1 else ''}", rate,
                             rate / ref))  # fmt: skip
    finally:
        ray.shutdown()
    lines = [
        f"RLlib vs SB3 PPO training, env-steps/s ({args.iterations} iterations after a warm-up; "
        "ratio to SB3 of the same mode, same run)",
        "",
        "| mode | trainer | env-steps/s | ratio to SB3 |",
        "|---|---|---:|---:|",
    ]
    lines += [f"| {m} | {t} | {rate:,.0f} | {ratio:.2f}x |" for m, t, rate, ratio in rows]
    return publish("rllib_training", "\n".join(lines), args.out, argv)


if __name__ == "__main__":
    main()
