"""Reproduce Section V of the paper: both parameter sets, the five figures, summary metrics,
and how the baseline degrades with the control period (zero-order hold on the robots).

    python -m baselines.reproduce_paper [--out outputs/paper] [--control-dt 0.001]
    cotransport-reproduce --quick        # coarser sweeps for a fast look (about 20 s)

Writes into ``--out``: ``fig1_trajectories_set1.png``, ``fig2_errors.png``,
``fig3_object_velocity.png``, ``fig4_robot_velocities.png``, ``fig5_trajectories_set2.png``,
``metrics.json`` / ``metrics.csv`` (per parameter set), ``control_dt.csv`` / ``.md`` (steady-state
error against the control period), and ``regularization.csv`` / ``.md`` (the eps sweep).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from baselines.qp_controller import PAPER_GAINS, QPController
from baselines.tables import write_table
from cotransport_env import CoTransportEnv, TransportConfig

__all__ = [
    "PAPER_STEADY_FROM_SECONDS",
    "Metrics",
    "cli",
    "main",
    "paper_config",
    "simulate",
    "summarize_paper_run",
]

#: The paper run's steady-state window: t >= 40 s of the 60 s run (3 laps of the circle).
PAPER_STEADY_FROM_SECONDS = 40.0


def paper_config(control_dt: float = 0.001, seconds: float = 60.0, **changes) -> TransportConfig:
    """Section V: n=2, N=3, k_f=30, D=0.2, D_o=0.6, the paper's command and initial state.

    Termination is relaxed (no contact timeout, 20 m separation) so that parameter set 2's
    irregular motion runs to the end, as in the paper.

    >>> config = paper_config()
    >>> config.n_robots, config.dim, config.contact_gain, config.episode_steps
    (3, 2, 30.0, 60000)
    """
    kw = dict(
        n_robots=3,
        dim=2,
        robot_radius=0.2,
        object_radius=0.6,
        contact_gain=30.0,
        command="paper",
        start="paper",
        control_dt=control_dt,
        episode_seconds=seconds,
        lost_contact_seconds=None,
        max_separation=20.0,
        max_robot_speed=10.0,
    )
    kw.update(changes)
    return TransportConfig(**kw)


def simulate(config: TransportConfig, controller: QPController, seed: int = 0) -> dict:
    """Run one episode; return time series (``t`` first, every control step including t=0)."""
    env = CoTransportEnv(config=config)
    obs, info = env.reset(seed=seed)
    rec = {k: [] for k in ("t", "p_o", "v_o", "v_c", "p_r", "p_star", "v_r", "err", "pos_err")}
    rec["contacts"] = []
    while True:
        action, _ = controller.predict(obs)
        st = env.world_state()
        rel = st["robot_pos"] - st["object_pos"]
        p_star = st["object_pos"] + controller.last_ideal_offsets[0]
        rec["t"].append(st["time"])
        rec["p_o"].append(st["object_pos"])
        rec["v_o"].append(st["object_vel"])
        rec["v_c"].append(info["command_velocity"])
        rec["p_r"].append(st["robot_pos"])
        rec["p_star"].append(p_star)
        rec["v_r"].append(action.astype(float).reshape(rel.shape) * config.max_robot_speed)
        rec["err"].append(info["tracking_error"])
        rec["pos_err"].append(np.linalg.norm(st["robot_pos"] - p_star, axis=1).max())
        rec["contacts"].append(int((info["penetration"] > 0).sum()))
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    return {k: np.asarray(v) for k, v in rec.items()}


@dataclass
class Metrics:
    """Summary of one run (errors in m/s and m; steady state is t >= PAPER_STEADY_FROM_SECONDS)."""

    control_dt: float
    velocity_gain: float
    position_gain: float
    steady_mean_tracking_error: float
    steady_max_tracking_error: float
    peak_tracking_error: float
    peak_tracking_error_after_5s: float
    steady_max_position_error: float
    steady_min_contacts: int
    steady_mean_contacts: float


def summarize_paper_run(run: dict, config: TransportConfig, controller: QPController) -> Metrics:
    """The :class:`Metrics` of one :func:`simulate` run: its steady state is
    t >= :data:`PAPER_STEADY_FROM_SECONDS` (the second half of a shorter run).

    Ten seconds of the paper's scenario at a coarse control period: the object starts at rest
    (error ``|v_c|`` = 1 m/s), and in the steady half all three robots are in contact.

    >>> config = paper_config(control_dt=0.05, seconds=10.0)
    >>> controller = QPController(config, **PAPER_GAINS[1])
    >>> run = simulate(config, controller)
    >>> run["t"].shape, run["p_r"].shape  # every control step: time, robot positions
    ((200,), (200, 3, 2))
    >>> m = summarize_paper_run(run, config, controller)
    >>> m.peak_tracking_error, m.steady_min_contacts, round(m.steady_mean_tracking_error, 2)
    (1.0, 3, 0.4)
    """
    t = run["t"]
    ss = t >= PAPER_STEADY_FROM_SECONDS - 1e-9
    if not ss.any():
        ss = t >= 0.5 * t[-1]
    return Metrics(
        control_dt=config.control_dt,
        velocity_gain=controller.velocity_gain,
        position_gain=controller.position_gain,
        steady_mean_tracking_error=float(run["err"][ss].mean()),
        steady_max_tracking_error=float(run["err"][ss].max()),
        peak_tracking_error=float(run["err"].max()),
        peak_tracking_error_after_5s=float(run["err"][t >= min(5.0, t[-1])].max()),
        steady_max_position_error=float(run["pos_err"][ss].max()),
        steady_min_contacts=int(run["contacts"][ss].min()),
        steady_mean_contacts=float(run["contacts"][ss].mean()),
    )


def run_set(param_set: int, control_dt: float, seconds: float, regularization: float = 0.01):
    config = paper_config(control_dt, seconds)
    ctrl = QPController(config, regularization=regularization, **PAPER_GAINS[param_set])
    run = simulate(config, ctrl)
    return run, summarize_paper_run(run, config, ctrl)


# ---------------------------------------------------------------------------------- figures
def _trajectory_figure(run, config, title, path, plt):
    from matplotlib.patches import Circle

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(run["p_o"][:, 0], run["p_o"][:, 1], color="c", lw=1.5, label="object")
    for i in range(config.n_robots):
        ax.plot(run["p_r"][:, i, 0], run["p_r"][:, i, 1], color="k", lw=0.6, alpha=0.6)
    t = run["t"]
    for tk in np.arange(0.0, t[-1] + 1e-9, 5.0):
        k = int(np.argmin(np.abs(t - tk)))
        ax.add_patch(Circle(run["p_o"][k], config.object_radius, color="c", alpha=0.35))
        for i in range(config.n_robots):
            ax.add_patch(Circle(run["p_r"][k, i], config.robot_radius, color="k", alpha=0.8))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_figures(out: Path, runs: dict, config: TransportConfig) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r1, r2 = runs[1], runs[2]
    paths = []
    p = out / "fig1_trajectories_set1.png"
    _trajectory_figure(r1, config, "Parameter set 1 (k_v = 0.5, k_p = 1.0)", p, plt)
    paths.append(p)

    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for run, name, style in ((r1, "set 1", "-"), (r2, "set 2", "--")):
        axes[0].plot(run["t"], run["pos_err"], style, label=name)
        axes[1].plot(run["t"], run["err"], style, label=name)
    axes[0].set_ylabel("max_i |p_i - p_i*| (m)")
    axes[1].set_ylabel("|v_o - v_c| (m/s)")
    axes[1].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    p = out / "fig2_errors.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    def components(curves, ylabel, title, name):
        """One panel per x/y component; ``curves`` are ``(series (T, 2), style, label)``."""
        fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        for k, ax in enumerate(axes):
            for series, style, label in curves:
                ax.plot(r1["t"], series[:, k], style, label=label)
            ax.set_ylabel(ylabel.format("xy"[k]))
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right")
        axes[1].set_xlabel("t (s)")
        fig.suptitle(title)
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    components(
        [(r1["v_c"], "k--", "v_c"), (r1["v_o"], "c", "v_o")],
        "{} velocity (m/s)",
        "Object velocity and command (set 1)",
        "fig3_object_velocity.png",
    )
    components(
        [(r1["v_r"][:, i], "-", f"robot {i + 1}") for i in range(config.n_robots)],
        "v_i,{} (m/s)",
        "Robot velocities, the control inputs (set 1)",
        "fig4_robot_velocities.png",
    )

    p = out / "fig5_trajectories_set2.png"
    _trajectory_figure(r2, config, "Parameter set 2 (k_v = 0.5, k_p = 0.1)", p, plt)
    paths.append(p)
    return paths


# ---------------------------------------------------------------------------------- tables
def control_dt_sweep(dts, seconds: float) -> list[dict]:
    rows = []
    for dt in dts:
        row = {"control_dt": dt}
        for ps in (1, 2):
            _, m = run_set(ps, dt, seconds)
            row[f"set{ps}_steady_mean_err"] = m.steady_mean_tracking_error
            row[f"set{ps}_steady_max_err"] = m.steady_max_tracking_error
        rows.append(row)
    return rows


def regularization_sweep(eps_values, control_dt: float, seconds: float) -> list[dict]:
    rows = []
    for eps in eps_values:
        _, m = run_set(1, control_dt, seconds, regularization=eps)
        rows.append(
            {
                "regularization": eps,
                "set1_steady_mean_err": m.steady_mean_tracking_error,
                "set1_steady_max_position_err": m.steady_max_position_error,
            }
        )
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/paper"))
    parser.add_argument("--control-dt", type=float, default=0.001, help="for the figures")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument(
        "--quick", action="store_true", help="coarser control_dt and eps sweeps (about 20 s)"
    )
    parser.add_argument("--no-figures", action="store_true")
    args = parser.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    runs, metrics = {}, {}
    for ps in (1, 2):
        runs[ps], metrics[ps] = run_set(ps, args.control_dt, args.seconds)
    (out / "metrics.json").write_text(
        json.dumps({f"set{k}": asdict(v) for k, v in metrics.items()}, indent=2) + "\n"
    )
    write_table([{"set": k, **asdict(v)} for k, v in metrics.items()], out / "metrics", "Section V")
    if not args.no_figures:
        write_figures(out, runs, paper_config(args.control_dt, args.seconds))

    if args.quick:
        dts, eps_values, eps_dt = [0.005, 0.02, 0.05, 0.2], [1e-4, 1e-2, 1.0], 0.01
    else:
        dts = [0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2]
        eps_values, eps_dt = [1e-4, 1e-3, 1e-2, 1e-1, 1.0], 0.002
    dt_rows = control_dt_sweep(dts, args.seconds)
    write_table(dt_rows, out / "control_dt", "steady-state |v_o - v_c| vs control_dt")
    eps_rows = regularization_sweep(eps_values, eps_dt, args.seconds)
    write_table(eps_rows, out / "regularization", f"eps sweep at control_dt={eps_dt}")

    for k, m in metrics.items():
        print(
            f"set {k}: steady |v_o - v_c| mean {m.steady_mean_tracking_error:.4f} max "
            f"{m.steady_max_tracking_error:.4f}, peak after 5 s {m.peak_tracking_error_after_5s:.4f}"
            f", steady max |p_i - p_i*| {m.steady_max_position_error:.4f}, "
            f"min contacts {m.steady_min_contacts}"
        )
    print((out / "control_dt.md").read_text())
    print((out / "regularization.md").read_text())
    print(f"wrote {out}/")
    return {"metrics": metrics, "control_dt": dt_rows, "regularization": eps_rows}


def cli() -> None:
    """Console-script entry point (``cotransport-reproduce``)."""
    main()


if __name__ == "__main__":
    cli()
