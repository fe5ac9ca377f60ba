"""Tune the QP baseline's gains (k_v, k_p) for a control period, on the training distribution.

    python -m training.gain_search [--scenario nominal] [--control-dt 0.05] [--episodes 64]
                                   [--predictor] [--out PATH | --write-configs]

The paper's gains (k_v = 0.5, k_p = 1) are conservative for a sampled-data loop. This grid
search evaluates the controller on ``--episodes`` episodes of the default task under
``--scenario`` (a name of :data:`cotransport_env.task.SCENARIO_NAMES`, default the nominal
task) with seeds ``GAIN_SEARCH_SEED + k``, the training seeds of every preset (never the
evaluation suite's seeds), and picks the pair with the highest mean return, the env's reward
that the learners are trained on (where no pair loses an episode, the lowest mean tracking
error; where every pair loses some, as in the hard scenarios, each loss weighs what it costs
in the reward); a finer grid around the winner follows. The result (and the whole table,
with the control period and the scenario) is written as JSON, atomically, to ``--out``
(default ``outputs/gain_search/`` and the checked-in file's name,
``tuned_gains[_<scenario>][_dt<control_dt>].json``). The checked-in files that
``training.compare`` and residual training read (with :func:`training.gains.read_gains`),
``training/configs/tuned_gains*.json`` (:func:`training.gains.tuned_gains_path`), are written
only when asked: ``--write-configs`` (or that path given as ``--out``). Every argument is
checked before the search starts.

``--predictor`` tunes the delay-compensating controller instead
(:class:`baselines.predictor.PredictorQPController`, a scenario with an action delay): the
same grids for each delay it may assume (the scenario's ``action_delay`` range), the winner's
delay with its gains, into ``tuned_gains_predictor_<scenario>*.json``. ``--failover`` tunes
the failover controller (:class:`baselines.failover.FailoverQPController`, a planar scenario
with robot failures, observing the robots' velocities) on the same grids, into
``tuned_gains_failover_<scenario>*.json``. Every file's ``paper_gains_mean_tracking_error``
is the plain QP's at the paper's gains (k_v = 0.5, k_p = 1), the same reference for each kind.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
from pathlib import Path

import numpy as np

from baselines.failover import FailoverQPController, failover_config
from baselines.predictor import PredictorQPController
from baselines.predictor import predictor_config as predictor_config_of
from baselines.qp_controller import QPController
from cotransport_env import TransportConfig
from cotransport_env.task import SCENARIO_NAMES
from training.cli import positive_int
from training.evaluation import GAIN_SEARCH_SEED, evaluate_policy_on, summarize_episodes
from training.evaluation.gains import tuned_gains_path

COARSE_KV = [0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0]
DEFAULT_OUT_DIR = Path("outputs/gain_search")


def coarse_kp(control_dt: float) -> list[float]:
    # The robot loop p_i(t+dt) - p_i* = (1 - k_p dt)(p_i - p_i*) is stable for k_p dt < 2 and
    # deadbeat at k_p dt = 1: search up to just below 2 / dt.
    top = 1.9 / control_dt
    return [float(x) for x in np.unique(np.round(np.geomspace(1.0, top, 9), 3))]


def score(config: TransportConfig, seeds, kv: float, kp: float, delay: int | None = None,
          failover: bool = False) -> dict:  # fmt: skip
    """The controller's summary on ``seeds``: the plain QP, with ``delay`` the predictor,
    with ``failover`` the failover QP."""
    gains = {"velocity_gain": kv, "position_gain": kp}
    if failover:
        ctrl = FailoverQPController(config, **gains)
    elif delay is None:
        ctrl = QPController(config, **gains)
    else:
        ctrl = PredictorQPController(config, delay, **gains)
        gains["delay"] = delay
    m = summarize_episodes(evaluate_policy_on(ctrl, config, seeds))
    return {**gains, **m}


def predictor_config(control_dt: float, scenario: str) -> TransportConfig:
    """The predictor's config: the scenario's, observing the pending actions of its longest
    delay. ``ValueError`` for a scenario without a delay."""
    return predictor_config_of(TransportConfig(control_dt=control_dt, scenario=scenario))


def search(
    control_dt: float, episodes: int, scenario: str = "nominal", predictor: bool = False,
    failover: bool = False,
) -> dict:  # fmt: skip
    if predictor and failover:
        raise ValueError("search one controller: predictor or failover, not both")
    config = TransportConfig(control_dt=control_dt, scenario=scenario)
    delays = [None]
    if failover:
        config = failover_config(config)
    if predictor:
        config = predictor_config(control_dt, scenario)
        delays = list(range(config.action_delay[0], config.action_delay[1] + 1))
    seeds = [GAIN_SEARCH_SEED + k for k in range(episodes)]
    table = [
        score(config, seeds, kv, kp, delay, failover)
        for delay in delays
        for kv, kp in itertools.product(COARSE_KV, coarse_kp(control_dt))
    ]

    def best_of(rows):
        # The learners' objective: the mean return of the env's reward (tracking error plus
        # the termination penalty). Without lost episodes this is the lowest mean tracking
        # error; where every pair loses some (the hard scenarios), it weighs each loss by
        # what it costs in the reward, as training does.
        return max(rows, key=lambda r: r["mean_return"])

    b = best_of(table)
    fine = [
        (b["velocity_gain"] * a, b["position_gain"] * c)
        for a, c in itertools.product([0.7, 0.85, 1.0, 1.2, 1.4], [0.8, 0.9, 1.0, 1.1, 1.2])
    ]
    fine = [(kv, kp) for kv, kp in fine if kp * control_dt < 1.95]
    delay = b.get("delay")
    table += [score(config, seeds, round(kv, 4), round(kp, 4), delay, failover)
              for kv, kp in fine]  # fmt: skip
    b = best_of(table)
    paper = score(config, seeds, 0.5, 1.0)
    from training.runs import current_env_id

    out = {
        "env_id": current_env_id(),  # the study redoes a search of another env version
        "control_dt": control_dt,
        "scenario": scenario,
        "episodes": episodes,
        "seed_base": GAIN_SEARCH_SEED,
        "velocity_gain": b["velocity_gain"],
        "position_gain": b["position_gain"],
        "mean_tracking_error": b["mean_tracking_error"],
        "paper_gains_mean_tracking_error": paper["mean_tracking_error"],
        "table": table,
    }
    if predictor:
        out.update(predictor=True, delay=b["delay"])
    if failover:
        out.update(failover=True)
    return out


def _output_path(parser, args) -> Path:
    """Where the result goes; ``parser.error`` for a place it cannot go (checked before the
    search, so that a long search never ends in a failed write)."""
    checked_in = tuned_gains_path(args.control_dt, args.scenario, args.predictor, args.failover)
    if args.write_configs:
        out = checked_in
    elif args.out is not None:
        out = args.out
        if not out.parent.is_dir():
            parser.error(f"--out {out}: folder {out.parent} does not exist")
    else:
        out = DEFAULT_OUT_DIR / checked_in.name
    if out.is_dir():
        parser.error(f"--out {out} is a folder; give a file name")
    folder = out.parent
    while not folder.exists():  # the default folder is created after the search
        folder = folder.parent
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        parser.error(f"--out {out}: {folder} is not a writable folder")
    if out.exists() and not os.access(out, os.W_OK):
        parser.error(f"--out {out} is not writable")
    return out


def _strict_json(value):
    """NaN and infinity (a CI over one episode, a steady window no episode reached) as
    ``null``: the file stays standard JSON."""
    if isinstance(value, dict):
        return {k: _strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_strict_json(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--control-dt", type=float, default=0.05, help="control period (s)")
    parser.add_argument("--scenario", choices=SCENARIO_NAMES, default="nominal",
                        help="the task's scenario (cotransport_env.task.SCENARIOS)")  # fmt: skip
    parser.add_argument("--episodes", type=positive_int, default=64,
                        help="episodes per gain pair, from the training distribution")  # fmt: skip
    parser.add_argument("--predictor", action="store_true",
                        help="tune the delay-compensating QP (baselines.predictor; a scenario "
                        "with an action delay) and its assumed delay")  # fmt: skip
    parser.add_argument("--failover", action="store_true",
                        help="tune the failover QP (baselines.failover; a planar scenario with "
                        "robot failures)")  # fmt: skip
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--out", type=Path, default=None,
                       help=f"result JSON (default {DEFAULT_OUT_DIR}/tuned_gains*.json)")  # fmt: skip
    where.add_argument("--write-configs", action="store_true",
                       help="write the checked-in training/configs/tuned_gains*.json that compare "
                       "and residual training read")  # fmt: skip
    args = parser.parse_args(argv)
    try:
        TransportConfig(control_dt=args.control_dt, scenario=args.scenario)
    except (TypeError, ValueError) as exc:
        parser.error(f"--control-dt: {exc}")
    if args.predictor and args.failover:
        parser.error("--predictor and --failover: tune one controller at a time")
    if args.predictor:
        try:
            predictor_config(args.control_dt, args.scenario)
        except ValueError as exc:
            parser.error(f"--predictor: {exc}")
    if args.failover:
        try:
            failover_config(TransportConfig(control_dt=args.control_dt, scenario=args.scenario))
        except ValueError as exc:
            parser.error(f"--failover: {exc}")
    out = _output_path(parser, args)

    result = search(args.control_dt, args.episodes, args.scenario, args.predictor, args.failover)
    from training.runs import atomic_write_json

    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, _strict_json(result))
    delay = f" delay={result['delay']}" if args.predictor else ""
    print(
        f"scenario {args.scenario}, control_dt={args.control_dt}{delay}: k_v={result['velocity_gain']}, "
        f"k_p={result['position_gain']} mean |v_o - v_c| {result['mean_tracking_error']:.4f} "
        f"(paper gains {result['paper_gains_mean_tracking_error']:.4f}) -> {out}"
    )
    checked_in = tuned_gains_path(args.control_dt, args.scenario, args.predictor, args.failover)
    if out.resolve() != checked_in.resolve():
        print(
            f"(compare and residual training read the checked-in {checked_in}; use these gains "
            f"with --gains {out}, or write that file with --write-configs)"
        )
    return result


if __name__ == "__main__":
    main()
