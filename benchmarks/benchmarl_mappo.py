"""Env-steps/s of BenchMARL MAPPO training on the TorchRL env against our SB3 MAPPO, one run.

    python -m benchmarks.benchmarl_mappo [--frames 40960] [--repeats 2] [--out FILE]

Both train the nominal task from scratch through their own command's ``main`` (so each
figure includes what a user's run pays: collection, updates and the run's seeded
evaluations, one each here), one torch thread, at a comparable batch: ``training/configs/
mappo.json``'s 64 env copies x 64 steps = 4096 env-steps per rollout, [64, 64] tanh
networks, 10 epochs; SB3 takes minibatches of 2048 agent-rows (683 env-steps), BenchMARL
``--minibatch-size 683`` frames (2049 agent-rows), so both make 60 gradient steps per
rollout. The rows alternate (each trainer once per repeat) and the table gives the medians,
and the ratio to SB3 from the same run. Run folders go to a temporary folder, removed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

import torch

from benchmarks.report import add_out_argument, publish
from training import train_benchmarl, train_ppo


def _sb3(frames: int, folder: Path, k: int) -> float:
    out = folder / f"sb3-{k}"
    train_ppo.main(
        train_ppo.Args(mode="mappo", total_timesteps=frames, out=out, progress_bar=False,
                       eval_freq=frames, n_eval_episodes=1, checkpoint_freq=10 * frames)
    )  # fmt: skip
    summary = json.loads((out / "train_summary.json").read_text())
    return summary["env_steps"] / summary["wall_seconds"]


def _benchmarl(frames: int, folder: Path, k: int) -> float:
    out = folder / f"benchmarl-{k}"
    outcome = train_benchmarl.train(
        train_benchmarl.prepare(
            train_benchmarl.Args(algorithm="mappo", frames=frames, out=out, num_envs=64,
                                 frames_per_batch=4096, minibatch_size=683, epochs=10,
                                 hidden="64,64", eval_every=10 * frames, eval_episodes=1)
        )
    )  # fmt: skip
    return outcome.summary["env_steps_per_second"]


TRAINERS = {
    "SB3 PPO, mode mappo (training.train_ppo)": _sb3,
    "BenchMARL MAPPO (training.train_benchmarl)": _benchmarl,
}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40960, help="env-steps per measurement")
    parser.add_argument("--repeats", type=int, default=2)
    add_out_argument(parser, "benchmarl_mappo")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rates: dict[str, list[float]] = {name: [] for name in TRAINERS}
    with tempfile.TemporaryDirectory(prefix="bench-benchmarl-") as tmp:
        for k in range(args.repeats):
            for name, run in TRAINERS.items():
                rates[name].append(run(args.frames, Path(tmp), k))
    median = {name: statistics.median(v) for name, v in rates.items()}
    sb3 = median[next(iter(TRAINERS))]
    lines = [
        f"{args.frames} env-steps per run, median of {args.repeats} interleaved runs, "
        "1 torch thread.",
        "",
        "| trainer | env-steps/s (training) | / SB3 |",
        "|---|---:|---:|",
    ]
    lines += [f"| {name} | {median[name]:,.0f} | {median[name] / sb3:.2f}x |" for name in TRAINERS]
    publish("benchmarl_mappo", "\n".join(lines), args.out, argv)


if __name__ == "__main__":
    main()
