"""Env-steps/s of the TorchRL env against the vector env it drives, measured in one run.

    python -m benchmarks.torchrl_env [--seconds 1.0] [--repeats 3] [--sizes 64 1024] [--out FILE]

Random actions, drawn in advance from a pool (so the RNG is not timed), for
``CoTransportTorchRLEnv`` (``step_and_maybe_reset``, TorchRL's own rollout loop, with partial
resets), ``CoTransportVectorEnv`` (default NextStep autoreset) and torchrl's ``GymWrapper``
over the vector env with SameStep autoreset (the mode torchrl accepts besides Disabled; it
reads the numeric infos too). Torch threads are set to 1. Each figure is the median of ``--repeats`` measurements, interleaved (every env once per
repeat), and the ratio TorchRL env / vector env is taken from the same run.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable

import numpy as np
import torch
from torchrl.envs import GymWrapper

from benchmarks import timing
from benchmarks.report import add_out_argument, publish
from cotransport_env.torchrl import CoTransportTorchRLEnv
from cotransport_env.vector_env import CoTransportVectorEnv

POOL = 16  # pre-drawn random action batches, cycled


def _vector(k: int) -> Callable[[int], None]:
    env = CoTransportVectorEnv(num_envs=k)
    env.reset(seed=0)
    pool = np.random.default_rng(0).uniform(-1, 1, (POOL, *env.action_space.shape))

    def step(i: int) -> None:
        env.step(pool[i % POOL])

    return step


def _torchrl(k: int) -> Callable[[int], None]:
    env = CoTransportTorchRLEnv(num_envs=k)
    env.set_seed(0)
    state = {"td": env.reset()}
    shape = env.full_action_spec["robots", "action"].shape
    pool = torch.rand((POOL, *shape)) * 2 - 1

    def step(i: int) -> None:
        td = state["td"]
        td.set(("robots", "action"), pool[i % POOL])
        _, state["td"] = env.step_and_maybe_reset(td)

    return step


def _gym_wrapper(k: int) -> Callable[[int], None]:
    env = GymWrapper(CoTransportVectorEnv(num_envs=k, autoreset_mode="SameStep"))
    env.set_seed(0)
    state = {"td": env.reset()}
    shape = env.full_action_spec["action"].shape
    pool = torch.rand((POOL, *shape)) * 2 - 1

    def step(i: int) -> None:
        td = state["td"]
        td.set("action", pool[i % POOL])
        _, state["td"] = env.step_and_maybe_reset(td)

    return step


ENVS = {
    "CoTransportTorchRLEnv": _torchrl,
    "CoTransportVectorEnv": _vector,
    "GymWrapper(vector env, SameStep)": _gym_wrapper,
}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 1024])
    add_out_argument(parser, "torchrl_env")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rates: dict[tuple[str, int], list[float]] = {}
    for k in args.sizes:
        steppers = {name: make(k) for name, make in ENVS.items()}
        for _ in range(args.repeats):
            for name, step in steppers.items():
                rates.setdefault((name, k), []).append(timing.rate(step, k, args.seconds, chunk=1))
    median = {key: statistics.median(v) for key, v in rates.items()}
    vec = "CoTransportVectorEnv"
    lines = [
        f"Median of {args.repeats} interleaved runs of {args.seconds} s each, 1 torch thread.",
        "",
        "| env | K | env-steps/s | / vector env |",
        "|---|---:|---:|---:|",
    ]
    for k in args.sizes:
        for name in ENVS:
            r = median[name, k]
            lines.append(f"| {name} | {k} | {r:,.0f} | {r / median[vec, k]:.2f}x |")
    publish("torchrl_env", "\n".join(lines), args.out, argv)


if __name__ == "__main__":
    main()
