"""Throughput of the environments against peers, all measured in one run.

    python -m benchmarks.throughput [--seconds 1.0] [--repeats 3] [--out FILE]

Table 1: env-steps/s and agent-steps/s (one agent per robot) with random actions (drawn in
advance from a pool, so the RNG is not timed) for CoTransport-v1 through ``gymnasium.make``,
the PettingZoo parallel env, the native vector env at K = 1, 64, 1024, 16384, gymnasium's
``SyncVectorEnv`` over the single env at K = 64, the vector env with the batched QP controller
choosing the actions, the single, PettingZoo and K = 1024 envs again with the numpy backend
(the reference the compiled kernel is tested against, and what runs without numba), and as
references Pendulum-v1 and, when installed (``pip install "cotransport-env[bench]"``), VMAS
``transport`` on CPU (torch threads set to 1) at the same K and PettingZoo MPE2
``simple_spread`` with N = 3. Table 2: allocation-QP solves per second. Each figure is the
median over ``--repeats`` interleaved measurements; quote the ratios, which are taken from the
same run (this machine is noisy).
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import cotransport_env  # noqa: F401  (registers CoTransport-v1)
from baselines.qp_controller import QPController
from benchmarks import timing
from benchmarks.report import add_out_argument, publish
from cotransport_env.vector_env import CoTransportVectorEnv

POOL = 64  # pre-drawn random action batches, cycled


def single_env_case(backend=None, **env_kwargs):
    env = gym.make("CoTransport-v1", backend=backend, **env_kwargs)
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (POOL, *env.action_space.shape))
    acts = acts.astype(np.float32)

    def step(i):
        _, _, term, trunc, _ = env.step(acts[i % POOL])
        if term or trunc:
            env.reset()

    return step, 1, env.unwrapped.config.n_robots


def pendulum_case():
    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-2, 2, (POOL, 1)).astype(np.float32)

    def step(i):
        _, _, term, trunc, _ = env.step(acts[i % POOL])
        if term or trunc:
            env.reset()

    return step, 1, 1


def parallel_case(backend=None):
    from cotransport_env import cotransport_v1

    env = cotransport_v1.parallel_env(backend=backend)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = [
        {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32) for a in env.agents}
        for _ in range(POOL)
    ]

    def step(i):
        env.step(acts[i % POOL])
        if not env.agents:
            env.reset()

    return step, 1, env.config.n_robots


def vector_case(k: int, backend=None):
    env = CoTransportVectorEnv(num_envs=k, backend=backend)
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (POOL, k, env.single_action_space.shape[0]))
    acts = acts.astype(np.float32)
    return (lambda i: env.step(acts[i % POOL])), k, env.config.n_robots


def sync_case(k: int):
    env = gym.make_vec("CoTransport-v1", num_envs=k, vectorization_mode="sync")
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (POOL, *env.action_space.shape))
    acts = acts.astype(np.float32)
    return (lambda i: env.step(acts[i % POOL])), k, 3


def qp_in_loop_case(k: int):
    env = CoTransportVectorEnv(num_envs=k)
    ctrl = QPController.from_env(env)  # batched exact solver for (k, obs_dim)
    obs = [env.reset(seed=0)[0]]

    def step(i):
        act, _ = ctrl.predict(obs[0])
        obs[0] = env.step(act)[0]

    return step, k, env.config.n_robots


def vmas_case(k: int):
    import torch
    import vmas

    torch.set_num_threads(1)
    env = vmas.make_env("transport", num_envs=k, device="cpu", continuous_actions=True, seed=0)
    env.reset()
    n = env.n_agents
    gen = torch.Generator().manual_seed(0)
    acts = [[torch.rand((k, 2), generator=gen) * 2 - 1 for _ in range(n)] for _ in range(POOL // 8)]

    def step(i):
        env.step(acts[i % len(acts)])  # VMAS envs run until reset; no termination here

    return step, k, n


def mpe2_case():
    import importlib

    # mpe2 1.2 renamed simple_spread_v3 to simple_spread_v4 (same task); take whichever is there.
    for version in ("v4", "v3"):
        try:
            simple_spread = importlib.import_module(f"mpe2.simple_spread_{version}")
            break
        except ImportError:
            continue
    else:
        raise ImportError("mpe2 has neither simple_spread_v4 nor simple_spread_v3")
    env = simple_spread.parallel_env(N=3, continuous_actions=True, max_cycles=10**9)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = [
        {a: rng.uniform(0, 1, env.action_space(a).shape).astype(np.float32) for a in env.agents}
        for _ in range(POOL)
    ]

    def step(i):
        env.step(acts[i % POOL])
        if not env.agents:
            env.reset()

    return step, 1, 3


def build_cases(ks) -> list[tuple[str, Callable]]:
    cases = [
        ("CoTransport-v1, gymnasium.make (single env)", single_env_case),
        ("Pendulum-v1, gymnasium.make (reference)", pendulum_case),
        ("cotransport_v1 PettingZoo parallel env", parallel_case),
    ]
    cases += [(f"CoTransportVectorEnv K={k}", lambda k=k: vector_case(k)) for k in ks]
    cases.append(("SyncVectorEnv(CoTransport-v1) K=64", lambda: sync_case(64)))
    cases.append(
        ("CoTransportVectorEnv K=1024 + batched QP controller", lambda: qp_in_loop_case(1024))
    )
    cases += [
        ("numpy backend: CoTransport-v1 (single env)", lambda: single_env_case("numpy")),
        ("numpy backend: cotransport_v1 parallel env", lambda: parallel_case("numpy")),
        ("numpy backend: CoTransportVectorEnv K=1024", lambda: vector_case(1024, "numpy")),
    ]
    try:
        import vmas  # noqa: F401

        cases += [(f"VMAS transport (CPU, 1 thread) K={k}", lambda k=k: vmas_case(k)) for k in ks]
    except ImportError:
        print("VMAS not installed: skipping its rows (pip install 'cotransport-env[bench]')")
    try:
        import mpe2  # noqa: F401

        cases.append(("MPE2 simple_spread N=3 (parallel env)", mpe2_case))
    except ImportError:
        print("mpe2 not installed: skipping its row (pip install 'cotransport-env[bench]')")
    return cases


def main(argv=None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 64, 1024, 16384])
    add_out_argument(parser, "throughput")
    args = parser.parse_args(argv)

    cases = build_cases(args.ks)
    built = {name: make() for name, make in cases}
    rates: dict[str, list[float]] = {name: [] for name in built}
    for _ in range(args.repeats):
        for name, (step, batch, _) in built.items():
            rates[name].append(timing.rate(step, batch, args.seconds))
    med = {name: statistics.median(r) for name, r in rates.items()}

    lines = [
        "| environment | env-steps/s | agent-steps/s |",
        "|---|---:|---:|",
    ]
    for name, (_, _, agents) in built.items():
        lines.append(f"| {name} | {med[name]:,.0f} | {med[name] * agents:,.0f} |")
    ratios = []

    def ratio(a: str, b: str, label: str):
        if a in med and b in med:
            ratios.append(f"- {label}: {med[a] / med[b]:.3g}x")

    ratio("CoTransportVectorEnv K=1024", "VMAS transport (CPU, 1 thread) K=1024",
          "vector env K=1024 / VMAS transport K=1024")  # fmt: skip
    ratio("CoTransportVectorEnv K=64", "SyncVectorEnv(CoTransport-v1) K=64",
          "vector env K=64 / SyncVectorEnv K=64")  # fmt: skip
    ratio("CoTransport-v1, gymnasium.make (single env)", "Pendulum-v1, gymnasium.make (reference)",
          "CoTransport-v1 / Pendulum-v1 (single env)")  # fmt: skip
    ratio("cotransport_v1 PettingZoo parallel env", "Pendulum-v1, gymnasium.make (reference)",
          "PettingZoo parallel env / Pendulum-v1")  # fmt: skip
    ratio("cotransport_v1 PettingZoo parallel env", "MPE2 simple_spread N=3 (parallel env)",
          "PettingZoo parallel env / MPE2 simple_spread (per env-step)")  # fmt: skip
    ratio("CoTransportVectorEnv K=1024 + batched QP controller", "CoTransportVectorEnv K=1024",
          "vector env K=1024 with the QP controller / without")  # fmt: skip
    ratio("numpy backend: CoTransport-v1 (single env)", "Pendulum-v1, gymnasium.make (reference)",
          "numpy backend: CoTransport-v1 / Pendulum-v1")  # fmt: skip
    ratio("numpy backend: cotransport_v1 parallel env", "Pendulum-v1, gymnasium.make (reference)",
          "numpy backend: PettingZoo parallel env / Pendulum-v1")  # fmt: skip
    ratio("numpy backend: CoTransportVectorEnv K=1024", "VMAS transport (CPU, 1 thread) K=1024",
          "numpy backend: vector env K=1024 / VMAS transport K=1024")  # fmt: skip

    # The core issue's speed targets, judged on this run's figures.
    targets = ["| target | this run | |", "|---|---:|---|"]

    def target(label: str, value: float | None, bound: float, unit: str = "x"):
        if value is None:
            targets.append(f"| {label} | not measured (reference not installed) | |")
            return
        shown = f"{value:.3g}x" if unit == "x" else f"{value / 1e6:.2f}M"
        targets.append(f"| {label} | {shown} | {'met' if value >= bound else 'NOT met'} |")

    def over(a: str, b: str) -> float | None:
        return med[a] / med[b] if a in med and b in med else None

    pend = "Pendulum-v1, gymnasium.make (reference)"
    target("single env (gymnasium.make) >= 1.0x Pendulum-v1",
           over("CoTransport-v1, gymnasium.make (single env)", pend), 1.0)  # fmt: skip
    target("PettingZoo parallel env >= 0.5x Pendulum-v1",
           over("cotransport_v1 PettingZoo parallel env", pend), 0.5)  # fmt: skip
    target("vector env K=1024 >= 10x VMAS transport K=1024",
           over("CoTransportVectorEnv K=1024", "VMAS transport (CPU, 1 thread) K=1024"), 10.0)  # fmt: skip
    qp_key = "CoTransportVectorEnv K=1024 + batched QP controller"
    target("QP controller in the loop, K=1024, >= 1.5M env-steps/s", med.get(qp_key), 1.5e6,
           unit="steps")  # fmt: skip

    from benchmarks.qp_solvers import case_rows

    qp_lines = ["| N | dim | solver | us per solve | solves/s |", "|---:|---:|---|---:|---:|"]
    for r in case_rows(3, 2, 1024, args.seconds / 2):
        if r["solver"].startswith(("piqp (single)", "exact")):
            qp_lines.append(
                f"| {r['N']} | {r['dim']} | {r['solver']} | {r['us']:.2f} | {1e6 / r['us']:,.0f} |"
            )
    text = "\n".join(
        [
            f"Median of {args.repeats} interleaved measurements of {args.seconds} s each.",
            "",
            *lines,
            "",
            *ratios,
            "",
            *targets,
            "",
            *qp_lines,
            "",
        ]
    )
    publish("throughput", text, args.out, argv)
    return med


if __name__ == "__main__":
    main()
