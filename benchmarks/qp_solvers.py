"""Solve time of the allocation QP: piqp (single) and the exact solver (single, batched).

    python -m benchmarks.qp_solvers [--batch 1024] [--seconds 0.5] [--out FILE]

scipy's NNLS on the same problems is the reference measured in the same run (these machines
are noisy: compare ratios). piqp's time includes the linear-term update and the active-set
polish (see baselines/qp.py); "piqp, no polish" is the bare update + solve.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from baselines.qp import AllocationQP
from benchmarks.report import add_out_argument, publish
from cotransport_env.geometry import default_contact_directions


def _us_per_solve(fn, count: int, seconds: float) -> float:
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += count
    return (time.perf_counter() - t0) / n * 1e6


def case_rows(n: int, dim: int, batch: int, seconds: float) -> list[dict]:
    from scipy.optimize import nnls

    dirs = default_contact_directions(n, dim)
    rng = np.random.default_rng(0)
    e = rng.normal(scale=0.5, size=(batch, dim))
    dv = rng.normal(scale=0.3, size=(batch, dim))
    exact = AllocationQP(dirs, 30.0, 0.5, 0.01, solver="exact")
    piqp = AllocationQP(dirs, 30.0, 0.5, 0.01, solver="piqp")
    _, raw = piqp._piqp_solver()
    g = piqp.linear_term(e, dv)
    a = np.vstack([30.0 * dirs.T, 0.1 * np.eye(n)])
    ys = np.concatenate([0.5 * e - dv, np.zeros((batch, n))], axis=1)
    k = [0]

    def nxt() -> int:
        k[0] = (k[0] + 1) % batch
        return k[0]

    def bare():
        raw.update(c=-2.0 * g[nxt()])
        raw.solve()

    def piqp_one():
        i = nxt()
        piqp.solve(e[i], dv[i])

    def exact_one():
        i = nxt()
        exact.solve(e[i], dv[i])

    t = {
        "scipy nnls (single)": _us_per_solve(lambda: nnls(a, ys[nxt()]), 1, seconds),
        "piqp (single)": _us_per_solve(piqp_one, 1, seconds),
        "piqp, no polish (single)": _us_per_solve(bare, 1, seconds),
        "exact (single)": _us_per_solve(exact_one, 1, seconds),
        f"exact (batched x{batch})": _us_per_solve(lambda: exact.solve(e, dv), batch, seconds),
    }
    ref = t["scipy nnls (single)"]
    return [
        {"N": n, "dim": dim, "solver": name, "us": us, "vs_nnls": ref / us}
        for name, us in t.items()
    ]


def rows(batch: int, seconds: float, cases=((3, 2), (4, 3), (8, 2))) -> list[dict]:
    return [r for n, dim in cases for r in case_rows(n, dim, batch, seconds)]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--seconds", type=float, default=0.5)
    add_out_argument(parser, "qp_solvers")
    args = parser.parse_args(argv)
    lines = [
        "| N | dim | solver | us per solve | solves/s | speed vs scipy nnls |",
        "|---:|---:|---|---:|---:|---:|",
    ]
    lines += [
        f"| {r['N']} | {r['dim']} | {r['solver']} | {r['us']:.2f} | {1e6 / r['us']:,.0f} "
        f"| {r['vs_nnls']:.2f}x |"
        for r in rows(args.batch, args.seconds)
    ]
    publish("qp_solvers", "\n".join(lines), args.out, argv)


if __name__ == "__main__":
    main()
