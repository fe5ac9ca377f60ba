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

Every policy is played on the suite's env config and scored with the suite's reward, whatever
a run was trained with. A run's recorded config (``args.json``) is compared with the suite's
field by field (:func:`config_differences`): a field that gives an action, an observation or
the physics its meaning (:data:`MUST_MATCH`, and the physics substep) must be the same, or the
run is refused naming the field and both values; a field of the training task that the suite
sets for everyone (:data:`SUITE_SETS`: control period, command, start, noise, episode length,
termination and penalty settings) may differ, and then the run's row label says so (``PPO
single, trained at dt=0.05, trained with tracking_tolerance=0 (here 0.1)``). Two runs whose
labels would be the same are told apart by the path given; one folder given twice is refused.

Every argument is checked and every run loaded before anything is evaluated or written: a bad
option, a run folder that cannot be loaded (missing, corrupted or old-format files) or missing
tuned gains is an error naming it (exit status 2), never a silently smaller table. Without
``--runs`` the table has exactly the shipped runs (:data:`SHIPPED_RUNS` in
``training/models/``); one that is missing or incomplete is an error naming the missing file.
Without tuned gains for the control period, pass ``--gains FILE`` (e.g. from
``training.gain_search``) or ``--no-tuned``.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from pathlib import Path

import numpy as np

from baselines.qp_controller import PAPER_GAINS, QPController
from baselines.tables import markdown_table, write_csv
from training.cli import positive_int
from training.evaluation import (
    STEADY_FROM_SECONDS,
    evaluate_policy_on,
    evaluation_suite,
    summarize_episodes,
)
from training.gains import read_gains
from training.policies import RandomPolicy, ZeroPolicy, load_run
from training.runs import check_output_folder, current_env_id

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


def _tuned_gains(control_dt: float, path: Path | None = None) -> dict:
    """:func:`training.gains.read_gains` of ``path`` (or of the checked-in gains for
    ``control_dt``, then its error also says how to leave the tuned baseline out)."""
    try:
        return read_gains(path, control_dt)
    except ValueError as exc:
        if path is not None:
            raise
        raise ValueError(f"{exc}; or leave the tuned baseline out with --no-tuned") from None


_UNSET = object()

#: ``TransportConfig.to_record()`` fields that give an action (``max_robot_speed`` scales it),
#: an observation (its layout) or the physics (contact geometry and stiffness, the directions
#: ``l_i`` that multi-agent observations and the residual's QP base use) their meaning: a run
#: is evaluated only on a suite with the same values. Any field in neither tuple (a field a
#: later version adds) must match too. ``physics_dt``/``n_substeps``: see
#: :func:`config_differences`.
MUST_MATCH = ("n_robots", "dim", "robot_radius", "object_radius", "contact_gain",
              "contact_directions", "max_robot_speed")  # fmt: skip
#: Fields of the training task that the suite sets for every policy: a run trained with other
#: values is played with the suite's (e.g. the 0.01 s table plays the 0.05 s runs at 0.01 s)
#: and its row label names each difference.
SUITE_SETS = ("control_dt", "episode_seconds", "command", "start", "start_position_noise",
              "start_velocity_noise", "max_separation", "max_object_speed",
              "lost_contact_seconds", "tracking_tolerance", "action_penalty",
              "penetration_penalty", "termination_penalty")  # fmt: skip
_PHYSICS_STEP = ("physics_dt", "n_substeps")
#: The runs of the default table, in this order, in ``training/models/`` (:func:`shipped_runs`).
SHIPPED_RUNS = ("single", "multi", "residual")
#: What a shipped run folder must hold (what ``load_run`` reads).
SHIPPED_FILES = ("args.json", "policy_best.npz", "normalization_best.npz")
MODELS_DIR = Path(__file__).resolve().parent / "models"


def _same(a, b) -> bool:
    """Record values equal (numbers to 1e-9 relative: a recomputed default may differ in the
    last bit)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if _number(a) and _number(b):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    return type(a) is type(b) and a == b


def _number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _fmt(value) -> str:
    """A record value, short: ``0.05``, ``circle(speed=[0.5, 1], radius=[1.5, 5])``."""
    if isinstance(value, dict):
        args = ", ".join(f"{k}={_fmt(v)}" for k, v in value.items() if k != "name")
        name = str(value.get("name", ""))
        return f"{name}({args})" if args else name
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:.10g}"
    return str(value)


def config_differences(trained, suite) -> dict[str, tuple]:
    """How a run's recorded config ``trained`` differs from the suite's ``suite`` (both
    ``TransportConfig``), compared field by field on their ``to_record()`` dicts:
    ``{field: (trained value, suite value)}`` for the fields the suite sets for everyone
    (:data:`SUITE_SETS`), in record order.

    ``ValueError`` naming the field and both values for any other difference
    (:data:`MUST_MATCH`, unknown fields, a key one record lacks) and for another physics
    substep: at the same ``control_dt`` both must integrate with the same ``n_substeps``; at
    another ``control_dt`` (whose default substep differs with it) ``physics_dt`` must be the
    same (``None`` in both: each period's default substep, chosen by the same accuracy rule).

    >>> from cotransport_env import TransportConfig
    >>> config_differences(TransportConfig(tracking_tolerance=0.0), TransportConfig())
    {'tracking_tolerance': (0.0, 0.1)}
    >>> config_differences(TransportConfig(n_robots=4), TransportConfig())  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ValueError: trained with n_robots=4, the suite has n_robots=3: n_robots changes what ...
    """
    a, b = trained.to_record(), suite.to_record()
    differences = {}
    for name in dict.fromkeys([*a, *b]):
        if name in _PHYSICS_STEP:
            continue
        if name not in a or name not in b:
            raise ValueError(
                f"the run's config record {'lacks' if name not in a else 'has'} the field "
                f"{name!r} (the suite's {'has' if name in b else 'lacks'} it)"
            )
        if _same(a[name], b[name]):
            continue
        if name not in SUITE_SETS:
            raise ValueError(
                f"trained with {name}={_fmt(a[name])}, the suite has {name}={_fmt(b[name])}: "
                f"{name} changes what the policy's actions, observations or physics mean, so "
                "its numbers on this suite would be wrong (evaluate it on a suite with its "
                f"{name})"
            )
        differences[name] = (a[name], b[name])
    if "control_dt" not in differences:
        if trained.n_substeps != suite.n_substeps:
            raise ValueError(
                f"trained with n_substeps={trained.n_substeps} (physics_dt="
                f"{_fmt(trained.physics_dt)}), the suite has n_substeps={suite.n_substeps} "
                f"(physics_dt={_fmt(suite.physics_dt)}) at control_dt={_fmt(suite.control_dt)}: "
                "another physics substep is other physics"
            )
    elif not _same(a.get("physics_dt"), b.get("physics_dt")):
        raise ValueError(
            f"trained with physics_dt={_fmt(a.get('physics_dt'))}, the suite has physics_dt="
            f"{_fmt(b.get('physics_dt'))}: another physics substep is other physics"
        )
    return differences


def _run_label(run: Path, policy, differences: dict, by_path: bool) -> str:
    name = Path(run).name
    if by_path:
        label = f"PPO {policy.mode} ({run})"
    else:
        label = f"PPO {policy.mode}" + ("" if name == policy.mode else f" ({name})")
    if "control_dt" in differences:
        label += f", trained at dt={_fmt(differences['control_dt'][0])}"
    if policy.env_id != current_env_id():
        label += f", trained on {policy.env_id}"
    others = [f"{k}={_fmt(a)} (here {_fmt(b)})" for k, (a, b) in differences.items()
              if k != "control_dt"]  # fmt: skip
    if others:
        label += ", trained with " + ", ".join(others)
    return label


def build_policies(config, runs, control_dt: float, include_random: bool, gains=_UNSET,
                   allow_env_id=()) -> dict:  # fmt: skip
    """The policies of the table, in order, all to be played on ``config`` (the suite's) and
    scored with its reward. ``gains``: the tuned QP gains, ``None`` to leave the tuned
    baseline out (default: the checked-in tuned gains, :func:`training.gains.read_gains`). ``allow_env_id`` as in
    :func:`training.policies.load_run`.

    A run is compared with ``config`` by :func:`config_differences`; its row label says how it
    was trained where that differs (``, trained at dt=0.05``, ``, trained with
    tracking_tolerance=0 (here 0.1)``, ``, trained on CoTransport-v0``). Runs whose labels
    would be the same get the path given instead of the folder name (``PPO single (a/single)``,
    ``PPO single (b/single)``). ``ValueError`` naming the run for a run that cannot be loaded,
    one whose config must match and does not, and one folder given twice."""
    policies = {"QP, paper gains (set 1)": QPController(config, **PAPER_GAINS[1])}
    if gains is _UNSET:
        gains = _tuned_gains(control_dt)
    if gains is not None:
        label = f"QP, tuned gains (k_v={gains['velocity_gain']:g}, k_p={gains['position_gain']:g})"
        policies[label] = QPController(config, **gains)
    loaded, seen = [], {}
    for run in runs:
        run = Path(run)
        key = run.resolve()
        if key in seen:
            raise ValueError(f"run {run}: the same folder as run {seen[key]}, given twice")
        seen[key] = run
        try:
            policy = load_run(run, allow_env_id=allow_env_id)
        except (OSError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"run {run}: {exc}") from None
        try:
            differences = config_differences(policy.config, config)
        except ValueError as exc:
            raise ValueError(f"run {run}: {exc}") from None
        loaded.append((run, policy, differences))
    labels = [_run_label(run, p, d, by_path=False) for run, p, d in loaded]
    clash = {label for label in labels if labels.count(label) > 1}
    labels = [
        _run_label(run, p, d, by_path=True) if label in clash else label
        for (run, p, d), label in zip(loaded, labels, strict=True)
    ]
    for (run, policy, _), label in zip(loaded, labels, strict=True):
        if label in policies:  # not reached by paths that differ; never overwrite a row
            raise ValueError(f"run {run}: two rows would be labelled {label!r}")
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
        rows.append({"policy": name, **summarize_episodes(merged)})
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


#: The markdown table's columns: the policy, then the metrics with their 95% CIs.
MARKDOWN_HEADER = (
    "policy",
    "mean \\|v_o - v_c\\| (m/s)",  # \| : a bare | would split the markdown cell
    f"steady (t >= {STEADY_FROM_SECONDS:g} s)",
    "95th pct",
    "mean return",
    "lost",
)


def write_tables(rows, out: Path, title: str) -> None:
    """``out/results.csv`` (:data:`COLUMNS` of each row) and ``out/results.md`` (means with
    their 95% CIs, under ``<!-- title -->``), with :mod:`baselines.tables`."""
    write_csv(rows, out / "results.csv", COLUMNS)

    def pm(mean, ci, fmt):
        if not np.isfinite(mean):
            return "n/a"  # e.g. no episode reached the steady-state window
        return f"{mean:{fmt}} ± {ci:{fmt}}" if np.isfinite(ci) else f"{mean:{fmt}}"

    cells = [
        [
            r["policy"],
            pm(r["mean_tracking_error"], r["mean_tracking_error_ci95"], ".4f"),
            pm(r["steady_tracking_error"], r["steady_tracking_error_ci95"], ".4f"),
            f"{r['p95_tracking_error']:.4f}",
            pm(r["mean_return"], r["mean_return_ci95"], ".1f"),
            f"{r['episodes_lost']}/{r['episodes']}",
        ]
        for r in rows
    ]
    table = markdown_table(title, MARKDOWN_HEADER, cells, align="l" + "r" * 5)
    (out / "results.md").write_text(table)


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


def shipped_runs(models: Path | None = None) -> list[Path]:
    """The runs of the default table: exactly :data:`SHIPPED_RUNS` in ``models`` (default
    :data:`MODELS_DIR`, ``training/models/``), in that order. ``ValueError`` naming the first
    missing file (:data:`SHIPPED_FILES`) of a missing or incomplete one: the table never
    shrinks silently."""
    models = MODELS_DIR if models is None else Path(models)
    found = [models / name for name in SHIPPED_RUNS]
    for run in found:
        for name in SHIPPED_FILES:
            if not (run / name).is_file():
                raise ValueError(
                    f"the shipped run {run} is incomplete: {run / name} is missing (the default "
                    f"table has exactly the runs {list(SHIPPED_RUNS)} of {models}); reinstall "
                    "the package or restore the file, or name runs with --runs (--runs alone "
                    "for none)"
                )
    return found


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, nargs="*", default=None,
                        help="training run folders (default: the shipped training/models/"
                        "{single,multi,residual}; none after --runs: no trained policy)")  # fmt: skip
    parser.add_argument("--control-dt", type=float, default=0.05, help="control period (s)")
    parser.add_argument("--episodes", type=positive_int, default=24,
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
        try:
            runs = shipped_runs()
        except ValueError as exc:
            parser.error(str(exc))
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
        gains = None if args.no_tuned else _tuned_gains(args.control_dt, args.gains)
        policies = build_policies(config, runs, args.control_dt, args.random, gains=gains,
                                  allow_env_id=args.allow_env_id)  # fmt: skip
    except ValueError as exc:
        parser.error(str(exc))
    try:  # tried, not guessed: a folder that cannot be written fails now, not after the suite
        check_output_folder(args.out, "--out")
        args.out.mkdir(parents=True, exist_ok=True)
    except (OSError, ValueError) as exc:
        parser.error(str(exc) if isinstance(exc, ValueError) else f"--out {args.out}: {exc}")

    rows, paper_runs = run_comparison(runs, args.control_dt, args.episodes, args.random, policies)
    given = sys.argv[1:] if argv is None else list(argv)
    title = (
        f"python -m training.compare {shlex.join(str(a) for a in given)}".rstrip()
        + f" (control_dt {args.control_dt:g}): paper scenario + {args.episodes} seeded random "
        "episodes"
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
