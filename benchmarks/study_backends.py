"""The study's two backends on one small study, measured in one run: the wall time of each job
and of the whole study on the local process pool and as Ray tasks on a local Ray, so Ray's
overhead per job is the difference of the same job's wall times, and the start of Ray the
difference that remains.

    python -m benchmarks.study_backends [--seeds 2] [--budget-scale 0.01] [--jobs 2] [--out FILE]

Each backend runs the same jobs from an empty root in a temporary folder: ``--seeds`` short
training runs of ``single`` on the nominal task and one comparison (2 episodes per scenario,
no plots), the checked-in gains (no gain search).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from benchmarks.report import add_out_argument, publish
from training.evaluation import study


def run_study(root: Path, backend: list[str], seeds: int, scale: float) -> tuple[float, dict]:
    argv = ["--scenarios", "nominal", "--modes", "single", "--seeds", str(seeds),
            "--budget-scale", str(scale), "--skip-gains", "--ablation-seeds", "0",
            "--episodes", "2", "--no-plots", "--out", str(root), *backend]  # fmt: skip
    start = time.perf_counter()
    study.main(argv)
    wall = time.perf_counter() - start
    summary = json.loads((root / "results" / "study_summary.json").read_text())
    return wall, {k: v["wall_seconds"] for k, v in summary["jobs"].items() if "wall_seconds" in v}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--budget-scale", type=float, default=0.01)
    p.add_argument("--jobs", type=int, default=2)
    add_out_argument(p, "study_backends")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        local_wall, local = run_study(Path(tmp) / "local", ["--jobs", str(args.jobs)], args.seeds,
                                      args.budget_scale)  # fmt: skip
        ray_wall, ray = run_study(Path(tmp) / "ray", ["--backend", "ray", "--num-cpus",
                                                      str(args.jobs)], args.seeds,
                                  args.budget_scale)  # fmt: skip
    lines = [
        f"{args.seeds} training runs (budget x{args.budget_scale:g}) and one comparison, "
        f"{args.jobs} CPUs.",
        "",
        "| job | local pool (s) | Ray task (s) | Ray - local (s) |",
        "|---|---:|---:|---:|",
    ]
    lines += [
        f"| {key} | {local[key]:.1f} | {ray[key]:.1f} | {ray[key] - local[key]:+.1f} |"
        for key in local
    ]
    per_job = [ray[k] - local[k] for k in local]
    lines += [
        f"| **whole study** | {local_wall:.1f} | {ray_wall:.1f} | {ray_wall - local_wall:+.1f} |",
        "",
        f"Per job, Ray - local: {min(per_job):+.1f} .. {max(per_job):+.1f} s (mean "
        f"{sum(per_job) / len(per_job):+.1f} s); the whole study's difference holds Ray's start "
        "and shutdown too.",
    ]
    publish("study_backends", "\n".join(lines), args.out, argv)


if __name__ == "__main__":
    main()
