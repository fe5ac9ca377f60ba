"""Start-up time: a fresh process, from ``import`` to the first step, with numba's cache warm
and cold, next to Pendulum-v1.

    python -m benchmarks.startup [--repeats 3] [--out FILE]

Each figure is the median wall time of ``--repeats`` fresh interpreters running ``import
cotransport_env``, making the env, ``reset`` and one ``step``. "Cold" points numba's cache at
an empty directory (``NUMBA_CACHE_DIR``), so the kernels are compiled; "warm" uses a cache the
previous run filled; "numpy backend" never loads numba (``COTRANSPORT_DISABLE_NUMBA=1``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

from benchmarks.report import add_out_argument, publish

SNIPPETS = {
    "single env": (
        "import gymnasium as gym, cotransport_env\n"
        "e = gym.make('CoTransport-v1'); e.reset(seed=0); e.step(e.action_space.sample())"
    ),
    "vector env K=1024": (
        "import gymnasium as gym, cotransport_env\n"
        "e = gym.make_vec('CoTransport-v1', num_envs=1024, vectorization_mode='vector_entry_point')\n"
        "e.reset(seed=0); e.step(e.action_space.sample())"
    ),
    "PettingZoo parallel env": (
        "from cotransport_env import cotransport_v1\n"
        "e = cotransport_v1.parallel_env(); e.reset(seed=0)\n"
        "e.step({a: e.action_space(a).sample() for a in e.agents})"
    ),
}
PENDULUM = (
    "import gymnasium as gym\n"
    "e = gym.make('Pendulum-v1'); e.reset(seed=0); e.step(e.action_space.sample())"
)


WARM_TARGET_ROW = ("single env", "numba, warm cache")
WARM_TARGET_SECONDS = 1.5


def wall(code: str, env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True, env=env)
    return time.perf_counter() - t0


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    add_out_argument(parser, "startup")
    args = parser.parse_args(argv)
    base = {**os.environ}
    base.pop("NUMBA_CACHE_DIR", None)
    rows = [
        (
            "Pendulum-v1 (reference)",
            "",
            statistics.median(wall(PENDULUM, base) for _ in range(args.repeats)),
        )
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for name, code in SNIPPETS.items():
            cold = []
            for k in range(args.repeats):  # a new empty cache each time
                cold.append(
                    wall(code, {**base, "NUMBA_CACHE_DIR": os.path.join(tmp, f"{name}{k}")})
                )
            warm_env = {**base, "NUMBA_CACHE_DIR": os.path.join(tmp, f"{name}0")}
            warm = [wall(code, warm_env) for _ in range(args.repeats)]
            plain = [
                wall(code, {**base, "COTRANSPORT_DISABLE_NUMBA": "1"}) for _ in range(args.repeats)
            ]
            rows += [
                (name, "numba, cold cache", statistics.median(cold)),
                (name, "numba, warm cache", statistics.median(warm)),
                (name, "numpy backend", statistics.median(plain)),
            ]
    lines = [
        f"Median of {args.repeats} fresh processes.",
        "",
        "| import to first step | backend | s | / Pendulum-v1 |",
        "|---|---|---:|---:|",
    ]
    ref = rows[0][2]
    lines += [f"| {name} | {backend} | {s:.2f} | {s / ref:.1f}x |" for name, backend, s in rows]
    # the core issue's target: a warm start of the single env under 1.5 s
    warm = next(s for name, backend, s in rows if (name, backend) == WARM_TARGET_ROW)
    verdict = "met" if warm < WARM_TARGET_SECONDS else "NOT met"
    lines += [
        "",
        f"Target: single env, warm cache, < {WARM_TARGET_SECONDS} s: {warm:.2f} s, {verdict}.",
    ]
    publish("startup", "\n".join(lines), args.out, argv)


if __name__ == "__main__":
    main()
