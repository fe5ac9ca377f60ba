"""One fixed, seeded evaluation suite and one loop that evaluates any policy on it.

The suite (:func:`evaluation_suite`): the paper's scenario (``command="paper"``,
``start="paper"``, seed ``seed_base``) plus ``n_random`` episodes from the default task (random
start near the formation, command drawn from the default ``circle`` family), seeds
``seed_base + 1 + k``; ``seed_base`` is :data:`EVAL_SEED` unless given. Training and gain
tuning use other seeds (training seeds are small integers, the gain search uses
``GAIN_SEARCH_SEED + k``), never these. ``scenario=`` (a name in
:data:`cotransport_env.task.SCENARIO_NAMES`, default ``"nominal"``) is set in the config of
every group, the paper's included: the same episodes (starts, commands) under that scenario's
knobs (their per-episode draws come from the same seeds).

Every policy is anything with SB3's ``predict(obs, state, episode_start, deterministic)``
taking a batch ``(B, obs_dim)``; the state it returns is passed back at the next step, and
``episode_start`` is true for a sub-env's first observation of an episode (a recurrent
policy's hidden state is carried within an episode and reset at its start, one state row per
sub-env). All episodes of a suite run side by side in the batched
vector env; each sub-env's first episode is recorded, whatever it does after is masked out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from gymnasium.vector import AutoresetMode

from cotransport_env import TransportConfig
from cotransport_env.vector_env import CoTransportVectorEnv

__all__ = [
    "EVAL_ENV_SEED",
    "EVAL_SEED",
    "GAIN_SEARCH_SEED",
    "STEADY_FROM_SECONDS",
    "EpisodeResults",
    "evaluate_policy_on",
    "evaluation_suite",
    "summarize_episodes",
]

#: The comparison suite's first episode seed (``training.compare``).
EVAL_SEED = 1_000_000
#: The gain search's first episode seed (``training.gain_search``).
GAIN_SEARCH_SEED = 2_000_000
#: Every trainer's training-time evaluation plays the episodes ``EVAL_ENV_SEED + seed + k``
#: (``seed`` the training seed): disjoint from the training envs' (``seed + k``) and from the
#: comparison suite's.
EVAL_ENV_SEED = 10_000
#: The steady-state window of every evaluated episode: t >= 5 s (steps from ``5 / control_dt``).
STEADY_FROM_SECONDS = 5.0


@dataclass
class Suite:
    """Named groups of episodes: each group is one config and a list of seeds."""

    groups: dict[str, tuple[TransportConfig, list[int]]]


def evaluation_suite(
    control_dt: float = 0.05,
    n_random: int = 24,
    episode_seconds: float = 20.0,
    scenario: str = "nominal",
    seed_base: int = EVAL_SEED,
    **env_kwargs,
) -> Suite:
    """The suite's groups ``{"paper": (config, [seed_base]), "random": (config, [seed_base + 1,
    ..., seed_base + n_random])}``, every config with ``scenario``; ``ValueError`` for a bad
    config (e.g. an unknown scenario, naming the valid ones).

    >>> suite = evaluation_suite(n_random=2, scenario="noisy", seed_base=10)
    >>> [(name, cfg.scenario, cfg.start, seeds) for name, (cfg, seeds) in suite.groups.items()]
    [('paper', 'noisy', 'paper', [10]), ('random', 'noisy', 'random', [11, 12])]
    """
    base = TransportConfig.from_kwargs(
        control_dt=control_dt, episode_seconds=episode_seconds, scenario=scenario, **env_kwargs
    )
    paper = base.replace(command="paper", start="paper", lost_contact_seconds=None)
    return Suite(
        {
            "paper": (paper, [seed_base]),
            "random": (base, [seed_base + 1 + k for k in range(n_random)]),
        }
    )


@dataclass
class EpisodeResults:
    """Per-episode arrays of one policy on one group (errors in m/s)."""

    tracking_error: np.ndarray  # (episodes, steps), NaN after an episode ended
    returns: np.ndarray  # (episodes,)
    lost: np.ndarray  # (episodes,) bool: terminated early
    object_pos: np.ndarray  # (episodes, steps + 1, dim)
    control_dt: float
    #: ``(episodes, steps)``: how much the commanded robot velocities changed from the step
    #: before, ``mean_i |v_i(t) - v_i(t - 1)|`` (m/s; the action as the env applies it,
    #: clipped to ``[-1, 1]`` and times ``max_robot_speed``, before a scenario's speed limits,
    #: delay or failure); NaN at t = 0 and after the episode ended. ``None``: not recorded.
    command_change: np.ndarray | None = None


def evaluate_policy_on(policy, config: TransportConfig, seeds: list[int]) -> EpisodeResults:
    """Play one episode per seed, all in one batched env; return the per-step records. A
    policy with a ``config`` (a run, the QP baseline) observes with that config's
    observation options (``TransportConfig.observation_options``).

    >>> from training.policies import ZeroPolicy
    >>> config, seeds = evaluation_suite(n_random=2, episode_seconds=1.0).groups["random"]
    >>> seeds
    [1000001, 1000002]
    >>> res = evaluate_policy_on(ZeroPolicy(config), config, seeds)
    >>> res.tracking_error.shape, res.object_pos.shape  # (episodes, steps[ + 1], ...)
    ((2, 20), (2, 21, 2))
    >>> m = summarize_episodes(res)
    >>> m["episodes"], m["episodes_lost"], bool(m["mean_tracking_error"] > 0.1)
    (2, 0, True)
    """
    k = len(seeds)
    # A policy observes what it was trained on: its config's observation options (they change
    # what is observed, never an episode, so every policy still plays the same episodes).
    own = getattr(policy, "config", None)
    if isinstance(own, TransportConfig):
        config = config.replace(**own.observation_options())
    # Sub-envs that ended are reset by the next step; their later results are masked out.
    env = CoTransportVectorEnv(num_envs=k, config=config, autoreset_mode=AutoresetMode.NEXT_STEP)
    obs, info = env.reset(seed=list(seeds))
    steps = config.episode_steps
    errors = np.full((k, steps), np.nan)
    positions = np.full((k, steps + 1, config.dim), np.nan)
    positions[:, 0] = info["object_position"]
    returns = np.zeros(k)
    alive = np.ones(k, dtype=bool)
    lost = np.zeros(k, dtype=bool)
    # A recurrent policy's state (one row per sub-env) is carried from step to step and reset
    # where a sub-env's episode starts (feed-forward policies return None and ignore it).
    state, episode_start = None, np.ones(k, dtype=bool)
    ended = np.zeros(k, dtype=bool)
    change = np.full((k, steps), np.nan)
    robots = (k, config.n_robots, config.dim)
    previous = None
    for t in range(steps):
        action, state = policy.predict(obs, state, episode_start, True)
        obs, reward, term, trunc, info = env.step(action)  # checks the action's shape first
        # The commands as the env applied them.
        command = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        command = command.reshape(robots) * config.max_robot_speed
        if previous is not None:
            step_change = np.linalg.norm(command - previous, axis=2).mean(axis=1)
            change[alive, t] = step_change[alive]
        previous = command
        # next-step autoreset: a sub-env that ended at the previous step was reset by this one,
        # so obs is its next episode's first observation (masked out below, but played right)
        episode_start, ended = ended, term | trunc
        errors[alive, t] = info["tracking_error"][alive]
        positions[alive, t + 1] = info["object_position"][alive]
        returns[alive] += reward[alive]
        lost |= term & alive
        alive &= ~(term | trunc)
        if not alive.any():
            break
    return EpisodeResults(errors, returns, lost, positions, config.control_dt, change)


def _ci95(x: np.ndarray) -> float:
    """Half-width of a normal-approximation 95% confidence interval of the mean."""
    x = x[np.isfinite(x)]
    if x.size < 2:
        return float("nan")
    return float(1.96 * x.std(ddof=1) / math.sqrt(x.size))


def _nanmean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def summarize_episodes(res: EpisodeResults) -> dict[str, float]:
    """Per-policy metrics over the episodes of ``res``: means with 95% CIs over episodes;
    ``steady_*`` over t >= :data:`STEADY_FROM_SECONDS` (NaN for an episode lost before):
    the tracking error and, where ``res`` records it, the command change per step
    (``EpisodeResults.command_change``; NaN where not recorded)."""
    err = res.tracking_error
    settle = round(STEADY_FROM_SECONDS / res.control_dt)
    per_ep_mean = np.nanmean(err, axis=1)
    per_ep_steady = _steady_means(err, settle)
    per_ep_change = (
        np.full(err.shape[0], np.nan)
        if res.command_change is None
        else _steady_means(res.command_change, settle)
    )
    return {
        "episodes": int(err.shape[0]),
        "mean_return": float(res.returns.mean()),
        "mean_return_ci95": _ci95(res.returns),
        "mean_tracking_error": float(per_ep_mean.mean()),
        "mean_tracking_error_ci95": _ci95(per_ep_mean),
        "steady_tracking_error": _nanmean(per_ep_steady),
        "steady_tracking_error_ci95": _ci95(per_ep_steady),
        "p95_tracking_error": float(np.nanpercentile(err, 95)),
        "steady_command_change": _nanmean(per_ep_change),
        "steady_command_change_ci95": _ci95(per_ep_change),
        "episodes_lost": int(res.lost.sum()),
    }


def _steady_means(x: np.ndarray, settle: int) -> np.ndarray:
    """Each episode's mean of ``x`` (``(episodes, steps)``, NaN where not recorded) over the
    steps from ``settle`` on (all steps for a shorter episode); NaN where it has none."""
    steady = x[:, settle:] if x.shape[1] > settle else x
    reached = np.isfinite(steady).any(axis=1)  # episodes lost before the window have none
    out = np.full(x.shape[0], np.nan)
    out[reached] = np.nanmean(steady[reached], axis=1)
    return out
