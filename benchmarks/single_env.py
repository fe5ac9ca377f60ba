"""Single-env throughput of CoTransport-v1 next to Pendulum-v1, measured in the same run.

    python -m benchmarks.single_env [--seconds 1.0] [--repeats 5] [--out FILE]

Both envs are created with ``gymnasium.make`` (so both carry the same wrappers) and stepped
with a fixed action, resetting at episode ends. Measurements are interleaved and the median
of the repeats is reported, since this machine is noisy; the ratio is the number to quote.
A second table splits CoTransport-v1's step into its parts (the compiled path, then the
numpy reference's).
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import cotransport_env  # noqa: F401  (registers CoTransport-v1)
from benchmarks.report import add_out_argument, publish
from cotransport_env.checks import as_action
from cotransport_env.dynamics import step_zoh
from cotransport_env.sim import TransportSim


def steps_per_second(env, action, seconds: float) -> float:
    env.reset(seed=0)
    n, t0 = 0, time.perf_counter()
    deadline = t0 + seconds
    while True:
        for _ in range(200):
            _, _, term, trunc, _ = env.step(action)
            if term or trunc:
                env.reset()
        n += 200
        now = time.perf_counter()
        if now >= deadline:
            return n / (now - t0)


def per_call_us(fn, seconds: float) -> float:
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(200):
            fn()
        n += 200
    return (time.perf_counter() - t0) / n * 1e6


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="per measurement")
    parser.add_argument("--repeats", type=int, default=5)
    add_out_argument(parser, "single_env")
    args = parser.parse_args(argv)

    pend = gym.make("Pendulum-v1")
    ours = gym.make("CoTransport-v1")
    # A steady controller-like action that keeps the object in contact (no early ends).
    act = np.zeros(ours.action_space.shape, dtype=np.float32)
    pend_act = np.zeros(pend.action_space.shape, dtype=np.float32)
    rates = {"Pendulum-v1": [], "CoTransport-v1": []}
    for _ in range(args.repeats):
        rates["Pendulum-v1"].append(steps_per_second(pend, pend_act, args.seconds))
        rates["CoTransport-v1"].append(steps_per_second(ours, act, args.seconds))
    ratios = [o / p for o, p in zip(rates["CoTransport-v1"], rates["Pendulum-v1"], strict=True)]

    lines = [
        f"Median of {args.repeats} interleaved measurements of {args.seconds} s each.",
        "",
        "| env (gymnasium.make, default config) | steps/s (median) | us/step |",
        "|---|---:|---:|",
    ]
    for name, r in rates.items():
        med = statistics.median(r)
        lines.append(f"| {name} | {med:,.0f} | {1e6 / med:.1f} |")
    lines += [
        "",
        f"CoTransport-v1 / Pendulum-v1 = {statistics.median(ratios):.3f} (median of ratios)",
        "",
    ]

    env = ours.unwrapped
    env.reset(seed=0)
    sim = env.sim
    cfg = env.config
    a2 = act.astype(np.float64).reshape(1, -1)
    s = args.seconds / 2

    def full_step():
        _, _, term, trunc, _ = ours.step(act)
        if term or trunc:
            ours.reset()

    parts = [
        (f"gymnasium.make(...).step, total ({sim.backend} backend)", per_call_us(full_step, s)),
        ("  unwrapped env.step", per_call_us(lambda: _unwrapped_step(env, act), s)),
        (
            "    as_action (shape and dtype check)",
            per_call_us(lambda: as_action(act, act.shape), s),
        ),
    ]
    if sim.backend == "numba":
        out = sim.step_buffers()
        parts += [
            (
                "    TransportSim.act_into (the compiled step)",
                per_call_us(lambda: _act_into(env, a2, out), s),
            ),
            ("    TransportSim.info_row_from", per_call_us(lambda: sim.info_row_from(0, out), s)),
        ]
    # The numpy reference's parts, on a sim of its own.
    ref = TransportSim(cfg, batch_size=1, backend="numpy")
    ref.reset(0, np.random.default_rng(0))
    rv = np.zeros((1, cfg.n_robots, cfg.dim))

    def physics():
        step_zoh(
            ref.robot_pos, ref.object_pos, ref.object_vel, rv, cfg.control_dt,
            cfg.n_substeps, cfg.contact_radius, cfg.contact_gain,
        )  # fmt: skip

    parts += [
        ("numpy backend: TransportSim.step", per_call_us(lambda: ref.step(rv), s)),
        (f"  dynamics.step_zoh ({cfg.n_substeps} RK4 substeps)", per_call_us(physics, s)),
        (
            "  command.evaluate",
            per_call_us(lambda: ref.command.evaluate(ref.time, ref.command_params, cfg.dim), s),
        ),
        ("numpy backend: TransportSim.observation", per_call_us(ref.observation, s)),
    ]
    lines += ["| part of one CoTransport-v1 step | us |", "|---|---:|"]
    # leading spaces mark the nesting; markdown would drop them, so they become a prefix
    lines += [f"| {_nested(name)} | {us:.1f} |" for name, us in parts]
    publish("single_env", "\n".join(lines), args.out, argv)


def _nested(name: str) -> str:
    depth = (len(name) - len(name.lstrip(" "))) // 2
    return "&nbsp;&nbsp;" * depth + ("└ " if depth else "") + name.lstrip(" ")


def _act_into(env, a2, out):
    env.sim.act_into(a2, out)
    if out.terminated[0] or out.truncated[0]:
        env.reset()


def _unwrapped_step(env, act):
    _, _, term, trunc, _ = env.step(act)
    if term or trunc:
        env.reset()


if __name__ == "__main__":
    main()
