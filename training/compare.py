"""Compare policies on one fixed, seeded evaluation suite under the same reward.

    python -m training.compare [--runs training/models/*] [--control-dt 0.05] [--out outputs/compare]
    cotransport-compare --episodes 8 --no-plots   # a quicker look

Policies: the QP baseline with the paper's gains, the QP baseline with gains tuned for the
control period (``training/configs/tuned_gains*.json``, from ``training.gain_search``), every
trained run given with ``--runs`` (folders written by ``training.train_ppo``), the zero policy
and (with ``--random``) a random policy. Writes ``results.md`` and ``results.csv`` (one row per
policy: mean return, mean / steady-state / 95th-percentile tracking error with 95% CIs over
episodes, episodes lost), ``tracking_error_paper.png`` (error over time per policy on the
paper's scenario) and ``trajectories_paper.png`` (object paths side by side).

Every argument is checked and every run loaded before anything is evaluated or written: a bad
option, a run folder that cannot be loaded (missing, corrupted or old-format files) or missing
tuned gains is an error naming it (exit status 2), never a silently smaller table. Without
tuned gains for the control period, pass ``--gains FILE`` (e.g. from ``training.gain_search``)
or ``--no-tuned``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from baselines.qp_controller import PAPER_GAINS, QPController
from training.evaluation import evaluate_policy_on, evaluation_suite, summarize
from training.policies import RandomPolicy, ZeroPolicy, load_run
from training.runs import current_env_id

COLUMNS = [
    "policy",
    "mean_tracking_error",
    "mean_tracking_error_ci95",
    "steady_tracking_error",
    "steady_tracking_error_ci95",
    "p95_tracking_error",
    "mean_return",
    "mean_return_ci95",
    "episodes_lost",
    "episodes",
]


def tuned_gains(control_dt: float, path: Path | None = None) -> dict:
    """The tuned QP gains for ``control_dt``: ``path``, or the checked-in
    ``training/configs/tuned_gains*.json``; ``ValueError`` naming the file if it is missing,
    unreadable or tuned for another control period."""
    from training.train_ppo import load_gains

    try:
        return load_gains(path, control_dt)
    except ValueError as exc:
        if path is not None:
            raise
        raise ValueError(f"{exc}; or leave the tuned baseline out with --no-tuned") from None


_UNSET = object()


def build_policies(config, runs, control_dt: float, include_random: bool, gains=_UNSET,
                   allow_env_id=()) -> dict:  # fmt: skip
    """The policies of the table, in order. ``gains``: the tuned QP gains, ``None`` to leave
    the tuned baseline out (default: :func:`tuned_gains`). A run that cannot be loaded raises
    ``ValueError`` naming it; ``allow_env_id`` as in :func:`training.policies.load_run`."""
    policies = {"QP, paper gains (set 1)": QPController(config, **PAPER_GAINS[1])}
    if gains is _UNSET:
        gains = tuned_gains(control_dt)
    if gains is not None:
        label = f"QP, tuned gains (k_v={gains['velocity_gain']:g}, k_p={gains['position_gain']:g})"
        policies[label] = QPController(config, **gains)
    for run in runs:
        try:
            policy = load_run(run, allow_env_id=allow_env_id)
        except (OSError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"run {run}: {exc}") from None
        shape = (policy.config.n_robots, policy.config.dim)
        if shape != (config.n_robots, config.dim):
            raise ValueError(
                f"run {run}: trained with n_robots={shape[0]}, dim={shape[1]}; the suite has "
                f"n_robots={config.n_robots}, dim={config.dim}"
            )
        name = Path(run).name
        label = f"PPO {policy.mode}" + ("" if name == policy.mode else f" ({name})")
        if abs(policy.config.control_dt - control_dt) > 1e-12:
            label += f", trained at dt={policy.config.control_dt:g}"
        if policy.env_id != current_env_id():
            label += f", trained on {policy.env_id}"
        policies[label] = policy
    policies["zero"] = ZeroPolicy(config)
    if include_random:
        policies["random"] = RandomPolicy(config, seed=0)
    return policies


def run_comparison(runs, control_dt: float, n_random: int, include_random: bool, policies=None):
    suite = evaluation_suite(control_dt=control_dt, n_random=n_random)
    config = suite.groups["random"][0]
    if policies is None:
        policies = build_policies(config, runs, control_dt, include_random)
    rows, paper_runs = [], {}
    for name, policy in policies.items():
        results = [evaluate_policy_on(policy, cfg, seeds) for cfg, seeds in suite.groups.values()]
        paper_runs[name] = results[0]
        merged = _concat(results)
        rows.append({"policy": name, **summarize(merged)})
    return rows, paper_runs


def _concat(results):
    from training.evaluation import EpisodeResults

    steps = max(r.tracking_error.shape[1] for r in results)

    def pad(a, width):
        out = np.full((a.shape[0], width, *a.shape[2:]), np.nan)
        out[:, : a.shape[1]] = a
        return out

    return EpisodeResults(
        tracking_error=np.concatenate([pad(r.tracking_error, steps) for r in results]),
        returns=np.concatenate([r.returns for r in results]),
        lost=np.concatenate([r.lost for r in results]),
        object_pos=np.concatenate([pad(r.object_pos, steps + 1) for r in results]),
        control_dt=results[0].control_dt,
    )


def write_tables(rows, out: Path, title: str) -> None:
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in COLUMNS})
    lines = [
        f"<!-- {title} -->",
        "| policy | mean |v_o - v_c| (m/s) | steady (t >= 5 s) | 95th pct | mean return | lost |",
        "|---|---:|---:|---:|---:|---:|",
    ]

    def pm(mean, ci, fmt):
        if not np.isfinite(mean):
            return "n/a"  # e.g. no episode reached the steady-state window
        return f"{mean:{fmt}} ± {ci:{fmt}}" if np.isfinite(ci) else f"{mean:{fmt}}"

    for r in rows:
        lines.append(
            f"| {r['policy']} | {pm(r['mean_tracking_error'], r['mean_tracking_error_ci95'], '.4f')}"
            f" | {pm(r['steady_tracking_error'], r['steady_tracking_error_ci95'], '.4f')}"
            f" | {r['p95_tracking_error']:.4f} | {pm(r['mean_return'], r['mean_return_ci95'], '.1f')}"
            f" | {r['episodes_lost']}/{r['episodes']} |"
        )
    (out / "results.md").write_text("\n".join(lines) + "\n")


def write_plots(paper_runs, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10.5, 4.5))
    for name, res in paper_runs.items():
        t = np.arange(1, res.tracking_error.shape[1] + 1) * res.control_dt
        ax.semilogy(t, res.tracking_error[0], label=name, lw=1.2)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|v_o - v_c| (m/s)")
    ax.set_title("Tracking error on the paper's scenario")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, bbox_to_anchor=(1.01, 1.0), loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "tracking_error_paper.png", dpi=110)
    plt.close(fig)

    n = len(paper_runs)
    cols = min(n, 3)
    fig, axes = plt.subplots(
        (n + cols - 1) // cols,
        cols,
        figsize=(4 * cols, 4 * ((n + cols - 1) // cols)),
        sharex=True,
        sharey=True,  # one scale for all, so paths compare at a glance
    )
    axes = np.atleast_1d(axes).ravel()
    for ax, (name, res) in zip(axes, paper_runs.items(), strict=False):
        p = res.object_pos[0]
        ax.plot(p[:, 0], p[:, 1], lw=1.2)
        ax.set_title(name, fontsize=8)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    for ax in axes[n:]:
        ax.axis("off")
    fig.suptitle("Object paths on the paper's scenario")
    fig.tight_layout()
    fig.savefig(out / "trajectories_paper.png", dpi=100)
    plt.close(fig)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value


_positive_int.__name__ = "integer >= 1"


def shipped_runs() -> list[Path]:
    """The checked-in runs (``training/models/*``), single, multi, residual first."""
    models = Path(__file__).resolve().parent / "models"
    order = {"single": 0, "multi": 1, "residual": 2}
    return sorted(
        (p for p in models.glob("*") if (p / "args.json").exists()),
        key=lambda p: (order.get(p.name, 3), p.name),
    )


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, nargs="*", default=None,
                        help="training run folders (default: the checked-in training/models/*; "
                        "none after --runs: no trained policy)")  # fmt: skip
    parser.add_argument("--control-dt", type=float, default=0.05, help="control period (s)")
    parser.add_argument("--episodes", type=_positive_int, default=24,
                        help="random episodes in the suite")  # fmt: skip
    tuned = parser.add_mutually_exclusive_group()
    tuned.add_argument("--gains", type=Path, default=None,
                       help="tuned QP gains JSON (default: the checked-in "
                       "training/configs/tuned_gains*.json for --control-dt)")  # fmt: skip
    tuned.add_argument("--no-tuned", action="store_true", help="leave the tuned QP baseline out")
    parser.add_argument("--random", action="store_true", help="also evaluate a random policy")
    parser.add_argument("--allow-env-id", action="append", default=[], metavar="ENV_ID",
                        help="also evaluate runs trained on this older env id (their rows say "
                        "so; repeatable)")  # fmt: skip
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("outputs/compare"),
                        help="folder for the tables and plots (default: outputs/compare)")  # fmt: skip
    args = parser.parse_args(argv)

    # Everything is checked and loaded before the first episode runs or a file is written.
    try:
        suite = evaluation_suite(control_dt=args.control_dt, n_random=args.episodes)
    except (TypeError, ValueError) as exc:
        parser.error(f"--control-dt {args.control_dt}: {exc}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a folder")
    runs = args.runs
    if runs is None:
        runs = shipped_runs()
        if not runs:
            parser.error(
                f"no trained runs in {Path(__file__).resolve().parent / 'models'} (the shipped "
                "models are missing); name runs with --runs, or pass --runs alone for none"
            )
    for run in runs:
        if not run.is_dir():
            parser.error(f"--runs {run}: no such folder")
    if not args.no_plots:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            parser.error(
                "the plots need matplotlib: pip install 'cotransport-env[plot]', or pass --no-plots"
            )
    config = suite.groups["random"][0]
    try:
        gains = None if args.no_tuned else tuned_gains(args.control_dt, args.gains)
        policies = build_policies(config, runs, args.control_dt, args.random, gains=gains,
                                  allow_env_id=args.allow_env_id)  # fmt: skip
    except ValueError as exc:
        parser.error(str(exc))
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        parser.error(f"--out {args.out}: {exc}")

    rows, paper_runs = run_comparison(runs, args.control_dt, args.episodes, args.random, policies)
    title = (
        f"python -m training.compare --control-dt {args.control_dt} --episodes {args.episodes}: "
        f"paper scenario + {args.episodes} seeded random episodes"
    )
    write_tables(rows, args.out, title)
    if not args.no_plots:
        write_plots(paper_runs, args.out)
    print((args.out / "results.md").read_text())
    return rows


def cli() -> None:
    """Console-script entry point (``cotransport-compare``)."""
    main()


if __name__ == "__main__":
    cli()
