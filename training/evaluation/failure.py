"""Where the tracking error of a robot failure comes from: before and after the failing step.

On a config with ``robot_failure`` (the ``failure`` and ``hard`` presets) each episode has one
robot that holds still from a hidden step on (``sim.episode_failure``). :func:`failure_results`
plays a policy on the comparison suite's episodes (:func:`~training.evaluation.episodes.
evaluate_policy_on`, the same episodes as ``training.compare``) and :func:`split_at` splits
each episode's tracking error at that step: the mean error before it, the mean after it, and the whole
episode's. :class:`StopAtFailure` is an oracle that knows the step: the policy's commands until then,
zero commands to every robot from it on (under an action delay the robots still move on the
commands sent before). The command prints the tuned QP, that oracle on
the tuned QP, and the given runs::

    python -m training.evaluation.failure --runs training/models/failure/residual \\
        training/models/failure/single

Nothing here is in the study's tables; it is a diagnostic for the ``failure`` goal
(docs/guide/benchmark.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from gymnasium.vector import AutoresetMode

from cotransport_env import TransportConfig
from cotransport_env.vector_env import CoTransportVectorEnv
from training.evaluation.episodes import EpisodeResults, evaluate_policy_on, evaluation_suite

__all__ = [
    "StopAtFailure",
    "check_steps",
    "failure_results",
    "failure_steps",
    "main",
    "split_at",
]


def failure_steps(config: TransportConfig, seeds: list[int]) -> np.ndarray:
    """The step from which each seed's failing robot holds still (the episodes' hidden draw,
    ``sim.episode_failure[:, 1]``: what a reset with these seeds gives, as in every
    evaluation). ``ValueError`` for a config without ``robot_failure``."""
    if not isinstance(config, TransportConfig):
        raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
    if not config.robot_failure:
        raise ValueError(
            f"config of scenario {config.scenario!r} has robot_failure=False: no robot fails; "
            "expected a config with robot_failure=True (scenario 'failure' or 'hard')"
        )
    env = CoTransportVectorEnv(num_envs=len(seeds), config=config,
                               autoreset_mode=AutoresetMode.NEXT_STEP)  # fmt: skip
    env.reset(seed=list(seeds))
    steps = env.sim.episode_failure[:, 1].astype(np.int64).copy()
    env.close()
    return steps


def check_steps(steps, episodes: int | None = None) -> np.ndarray:
    """``steps`` as a 1-D int64 array of non-negative step indices (``episodes`` long when
    given); ``TypeError`` for anything but integers, ``ValueError`` for another shape or a
    negative step."""
    arr = np.asarray(steps)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"failing steps must be integers, got an array of {arr.dtype}")
    if arr.ndim != 1:
        raise ValueError(f"failing steps must be one per episode (1-D), got shape {arr.shape}")
    if episodes is not None and arr.shape[0] != episodes:
        raise ValueError(f"{arr.shape[0]} failing steps for {episodes} episodes; expected one "
                         "per episode")  # fmt: skip
    if (arr < 0).any():
        raise ValueError(f"failing steps must be >= 0, got {arr.min()}")
    return arr.astype(np.int64)


class StopAtFailure:
    """An oracle: ``policy``'s actions until each episode's failing step, zero commands to
    every robot from it on (it is given the steps, which no observation shows). It counts the
    calls of one evaluation: its ``t``-th call acts at step ``t`` of every row, as
    :func:`evaluate_policy_on` calls it; a call with every ``episode_start`` set (an
    evaluation's first) begins again at step 0. ``steps``: one non-negative integer per
    episode."""

    def __init__(self, policy, steps):
        self.policy = policy
        self.config = getattr(policy, "config", None)
        self.steps = check_steps(steps)
        self.t = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if episode_start is not None and np.all(episode_start):
            self.t = 0
        action, state = self.policy.predict(observation, state, episode_start, deterministic)
        if len(action) != len(self.steps):
            raise ValueError(
                f"StopAtFailure was given {len(self.steps)} failing steps, the evaluation "
                f"plays {len(action)} episodes"
            )
        action = np.where((self.t >= self.steps)[:, None], 0.0, action).astype(action.dtype)
        self.t += 1
        return action, state


def split_at(res: EpisodeResults, steps: np.ndarray) -> dict[str, float]:
    """Each episode's mean tracking error over all its steps, over the steps before
    ``steps`` (one per episode, :func:`check_steps`) and over those from it on, averaged over
    the episodes (``after``: over the ``reached`` episodes that played their failing step; a
    lost episode's error covers the steps before it ended), and the episodes lost.

    >>> err = np.array([[1.0, 1.0, 3.0, 3.0], [2.0, 4.0, 6.0, np.nan]])
    >>> res = EpisodeResults(err, np.zeros(2), np.array([False, True]), np.zeros((2, 5, 2)), 0.05)
    >>> split_at(res, np.array([2, 1]))
    {'mean': 3.0, 'before': 1.5, 'after': 4.0, 'lost': 1, 'reached': 2}

    An episode lost before its failing step has no part after it (``reached`` counts those
    that have one):

    >>> split_at(res, np.array([2, 3]))
    {'mean': 3.0, 'before': 2.5, 'after': 3.0, 'lost': 1, 'reached': 1}
    """
    err = res.tracking_error
    steps = check_steps(steps, err.shape[0])
    t = np.arange(err.shape[1])[None, :]
    before = np.where(t < steps[:, None], err, np.nan)
    after = np.where(t >= steps[:, None], err, np.nan)

    def mean_of_episodes(x):
        reached = np.isfinite(x).any(axis=1)
        return float(np.nanmean(x[reached], axis=1).mean()) if reached.any() else float("nan")

    return {"mean": mean_of_episodes(err), "before": mean_of_episodes(before),
            "after": mean_of_episodes(after), "lost": int(res.lost.sum()),
            "reached": int(np.isfinite(after).any(axis=1).sum())}  # fmt: skip


def failure_results(policy, config: TransportConfig, seeds: list[int],
                    stop_at_failure: bool = False) -> tuple[EpisodeResults, np.ndarray]:  # fmt: skip
    """``policy`` (wrapped in :class:`StopAtFailure` with ``stop_at_failure``) on the episodes
    ``seeds`` of ``config``: its results and the episodes' failing steps."""
    steps = failure_steps(config, seeds)
    if stop_at_failure:
        policy = StopAtFailure(policy, steps)
    return evaluate_policy_on(policy, config, seeds), steps


def _pooled(played: list[tuple[EpisodeResults, np.ndarray]]) -> dict:
    """:func:`split_at` over the episodes of several evaluations of one length together."""
    res = EpisodeResults(
        np.concatenate([r.tracking_error for r, _ in played]),
        np.concatenate([r.returns for r, _ in played]),
        np.concatenate([r.lost for r, _ in played]),
        np.concatenate([r.object_pos for r, _ in played]),
        played[0][0].control_dt,
    )
    steps = np.concatenate([s for _, s in played])
    return {**split_at(res, steps), "episodes": len(steps)}


def main(argv=None) -> list[dict]:
    """Print the split of the tuned QP, of the oracle on it, of the QP + failover (on a planar
    scenario) and of each ``--runs`` row (a run or a folder of seed runs, pooled) on the
    comparison suite of ``--scenario``."""
    from baselines.qp_controller import QPController
    from training.evaluation.compare import failover_policy, has_failover, run_group
    from training.evaluation.gains import read_gains
    from training.policies import load_run

    p = argparse.ArgumentParser(prog="python -m training.evaluation.failure",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--scenario", default="failure", help="a preset with robot_failure")
    p.add_argument("--runs", nargs="*", default=[], type=Path,
                   help="run folders or folders of seed runs, each one row")  # fmt: skip
    args = p.parse_args(argv)
    try:
        suite = evaluation_suite(scenario=args.scenario)
    except ValueError as exc:
        p.error(str(exc))
    if not suite.groups["random"][0].robot_failure:
        p.error(f"--scenario {args.scenario}: no robot fails there (robot_failure=False); "
                "expected a scenario with robot_failure, e.g. failure or hard")  # fmt: skip
    gains = read_gains(None, suite.groups["random"][0].control_dt, scenario=args.scenario)
    rows = [("QP, tuned gains", [lambda c: QPController(c, **gains)], False),
            ("QP, tuned gains, zero from the failing step (oracle)",
             [lambda c: QPController(c, **gains)], True)]  # fmt: skip
    if has_failover(suite.groups["random"][0]):  # the QP + failover, with its own gains
        try:
            fo = read_gains(None, suite.groups["random"][0].control_dt, scenario=args.scenario,
                            failover=True)  # fmt: skip
        except ValueError as exc:
            p.error(str(exc))
        rows.append(("QP + failover, tuned gains", [lambda c: failover_policy(c, fo)], False))
    for path in args.runs:
        try:
            policies = [load_run(run) for run in run_group(path).runs]
        except (OSError, KeyError, TypeError, ValueError) as exc:
            p.error(f"--runs {path}: {exc}")
        rows.append((str(path), [lambda c, q=q: q for q in policies], False))
    table = []
    print("| policy | mean | before the failure | after | lost | episodes | reached the failure |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for label, makers, stop in rows:
        played = [failure_results(make(config), config, seeds, stop)
                  for make in makers for config, seeds in suite.groups.values()]  # fmt: skip
        row = {"policy": label, **_pooled(played)}
        table.append(row)
        print(f"| {label} | {row['mean']:.4f} | {row['before']:.4f} | {row['after']:.4f} | "
              f"{row['lost']} | {row['episodes']} | {row['reached']} |")  # fmt: skip
    return table


if __name__ == "__main__":
    main()
