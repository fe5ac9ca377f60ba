"""`make demo`: a seeded rollout summary, then the comparison of the checked-in policies.

    python -m training.demo [--seed 0] [--episodes 3] [--out outputs/compare]

First rolls out the paper's QP controller (parameter set 1), the zero policy (robots stand
still) and a random policy on the default task through ``gymnasium.make``, same seeds for all,
and prints per policy the mean tracking error |v_o - v_c|, the return and how episodes ended.
Then runs ``training.compare`` on the evaluation suite with the trained models checked in under
``training/models/`` (no training needed) and writes its tables and plots to ``--out``.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import cotransport_env  # noqa: F401  (registers CoTransport-v1)
from baselines.qp_controller import QPController
from training.policies import RandomPolicy, ZeroPolicy


def run_episode(env, policy, seed):
    """One episode of ``policy`` (SB3's ``predict`` protocol) on ``env`` from ``seed``: the
    per-step tracking errors, the return and how it ended (``"terminated"``/``"truncated"``)."""
    obs, info = env.reset(seed=seed)
    errors, ret = [], 0.0
    state, start = None, True  # a recurrent policy's state, carried within the episode
    while True:
        action, state = policy.predict(obs, state, np.array([start]))
        start = False
        obs, r, term, trunc, info = env.step(action)
        errors.append(info["tracking_error"])
        ret += r
        if term or trunc:
            return np.array(errors), ret, "terminated" if term else "truncated"


def main(argv=None) -> dict[str, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--out", default="outputs/compare")
    parser.add_argument("--no-compare", action="store_true", help="only the rollout summary")
    args = parser.parse_args(argv)

    env = gym.make("CoTransport-v1")
    config = env.unwrapped.config
    policies = {
        "qp (paper set 1)": QPController(config),
        "zero": ZeroPolicy(config),
        "random": RandomPolicy(config, seed=args.seed),
    }
    summary = {}
    print("| policy | mean \\|v_o - v_c\\| (m/s) | mean return | episodes lost |")
    print("|---|---:|---:|---:|")
    for name, policy in policies.items():
        errs, rets, lost = [], [], 0
        for ep in range(args.episodes):
            e, ret, end = run_episode(env, policy, args.seed + ep)
            errs.append(e.mean())
            rets.append(ret)
            lost += end == "terminated"
        summary[name] = {"tracking_error": float(np.mean(errs)), "return": float(np.mean(rets))}
        print(f"| {name} | {np.mean(errs):.3f} | {np.mean(rets):.1f} | {lost}/{args.episodes} |")
    if not args.no_compare:
        from training.evaluation.compare import main as compare

        print("\nComparison on the evaluation suite (python -m training.compare):\n")
        compare(["--out", args.out])
        print(f"tables and plots in {args.out}/")
    return summary


if __name__ == "__main__":
    main()
