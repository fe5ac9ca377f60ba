"""Throughput of every scenario of ``cotransport_env.task.SCENARIOS``, compiled and numpy.

    python -m benchmarks.scenarios [--seconds 1.0] [--repeats 3] [--ks 1 256 1024] [--out FILE]

Env-steps/s with uniformly random actions (drawn in advance from a pool, so the RNG is not
timed) of each scenario (``scenario=`` of the config, default everything else) with the
numba backend (the compiled kernel) and the numpy reference: at K = 1 the single env through
``gymnasium.make`` (resetting at episode ends), at larger K the native vector env
(``CoTransportVectorEnv``, which resets ended sub-envs itself). Each figure is the median over
``--repeats`` interleaved measurements, and each is also given as a ratio to the nominal
task's numba figure at the same K, measured in the same run (quote the ratios: this machine
is noisy).
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np

import cotransport_env  # noqa: F401  (registers CoTransport-v1)
from benchmarks import timing
from benchmarks.report import add_out_argument, publish
from benchmarks.throughput import single_env_case as throughput_single_env_case
from cotransport_env.task import SCENARIO_NAMES
from cotransport_env.vector_env import CoTransportVectorEnv

POOL = 64  # pre-drawn random action batches, cycled
BACKENDS = ("numba", "numpy")


def single_env_case(scenario: str, backend: str):
    step, _, _ = throughput_single_env_case(backend, scenario=scenario)
    return step


def vector_case(k: int, scenario: str, backend: str):
    env = CoTransportVectorEnv(num_envs=k, scenario=scenario, backend=backend)
    env.reset(seed=0)
    assert env.sim.backend == backend
    acts = np.random.default_rng(0).uniform(-1, 1, (POOL, k, env.single_action_space.shape[0]))
    acts = acts.astype(np.float32)
    return lambda i: env.step(acts[i % POOL])


def main(argv=None) -> dict[tuple[str, str, int], float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 256, 1024])
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIO_NAMES))
    add_out_argument(parser, "scenarios")
    args = parser.parse_args(argv)
    if "nominal" not in args.scenarios:
        args.scenarios.insert(0, "nominal")  # the reference of the ratios

    built = {}
    for scenario in args.scenarios:
        for backend in BACKENDS:
            for k in args.ks:
                make = single_env_case if k == 1 else lambda s, b, k=k: vector_case(k, s, b)
                built[scenario, backend, k] = make(scenario, backend)
    rates: dict[tuple, list[float]] = {key: [] for key in built}
    for _ in range(args.repeats):
        for key, step in built.items():
            rates[key].append(timing.rate(step, key[2], args.seconds))
    med = {key: statistics.median(r) for key, r in rates.items()}

    def cell(k: int) -> str:
        return "single env (gymnasium.make)" if k == 1 else f"vector env K={k}"

    header = ["scenario", "backend"]
    for k in args.ks:
        header += [f"{cell(k)} env-steps/s", "vs nominal numba"]
    lines = ["| " + " | ".join(header) + " |", "|---|---|" + "---:|---:|" * len(args.ks)]
    for scenario in args.scenarios:
        for backend in BACKENDS:
            row = [scenario, backend]
            for k in args.ks:
                rate = med[scenario, backend, k]
                row += [f"{rate:,.0f}", f"{rate / med['nominal', 'numba', k]:.3f}x"]
            lines.append("| " + " | ".join(row) + " |")
    speedups = []
    for scenario in args.scenarios:
        parts = [
            f"{cell(k)} {med[scenario, 'numba', k] / med[scenario, 'numpy', k]:.3g}x"
            for k in args.ks
        ]
        speedups.append(f"- {scenario}: numba / numpy backend: " + ", ".join(parts))
    text = "\n".join(
        [
            f"Median of {args.repeats} interleaved measurements of {args.seconds} s each.",
            "",
            *lines,
            "",
            *speedups,
            "",
        ]
    )
    publish("scenarios", text, args.out, argv)
    return med


if __name__ == "__main__":
    main()
