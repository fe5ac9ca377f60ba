"""Every policy the comparison knows, behind SB3's ``predict`` protocol.

- :func:`load_run` turns a training run folder into a policy that applies the run's
  ``VecNormalize`` observation statistics (and, for residual runs, adds the QP baseline's
  action; for multi-agent runs, multi and mappo, splits the observation per agent and stacks
  the actions: a mappo run's centralised critic is needed only in training).
  It reads only JSON and ``.npz`` data (``training.runs``): no pickle, no SB3 zip, and neither
  torch nor stable-baselines3 is imported; the network runs in numpy.
- :class:`ZeroPolicy`, :class:`RandomPolicy`: the reference policies of ``compare``,
  ``demo`` and ``render`` (one implementation for all three); the QP controller is
  :class:`baselines.qp_controller.QPController`.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from cotransport_env import TransportConfig
from training import runs

__all__ = ["RandomPolicy", "RunPolicy", "ZeroPolicy", "compose", "load_run"]


class ZeroPolicy:
    """Robots stand still.

    >>> from cotransport_env import TransportConfig
    >>> ZeroPolicy(TransportConfig()).predict(np.ones(14))[0].tolist()
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    """

    def __init__(self, config: TransportConfig):
        self.size = config.n_robots * config.dim

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        shape = (self.size,) if obs.ndim == 1 else (obs.shape[0], self.size)
        return np.zeros(shape, np.float32), None


class RandomPolicy:
    """Uniform random actions from its own seeded generator.

    >>> from cotransport_env import TransportConfig
    >>> a = RandomPolicy(TransportConfig(), seed=3).predict(np.ones((4, 14)))[0]
    >>> b = RandomPolicy(TransportConfig(), seed=3).predict(np.ones((4, 14)))[0]
    >>> a.shape, bool((a == b).all()), bool((np.abs(a) <= 1).all())
    ((4, 6), True, True)
    """

    def __init__(self, config: TransportConfig, seed: int = 0):
        self.size = config.n_robots * config.dim
        self.rng = np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        shape = (self.size,) if obs.ndim == 1 else (obs.shape[0], self.size)
        return self.rng.uniform(-1, 1, shape).astype(np.float32), None


def compose(base: np.ndarray, residual: np.ndarray, scale: float) -> np.ndarray:
    """``clip(base + scale * residual, -1, 1)`` as float32 (the env's action dtype): the
    residual policy's action (``training.residual`` trains with the same function).

    >>> compose(np.array([0.9, 0.0]), np.array([1.0, 1.0]), 0.5).tolist()
    [1.0, 0.5]
    """
    return np.clip(base + scale * np.asarray(residual, dtype=np.float64), -1.0, 1.0).astype(
        np.float32
    )


def residual_base(config: TransportConfig, gains: dict):
    """The base controller of a residual run: the QP with ``gains``, or with a ``delay`` among
    them (``--predictor``) the QP + predictor (:class:`baselines.predictor.
    PredictorQPController`, which needs ``observe_last_actions >= delay``), or with
    ``"failover": True`` (``--failover``) the QP + failover (:class:`baselines.failover.
    FailoverQPController`, which needs a planar config observing the robots' velocities)."""
    gains = dict(gains)
    if gains.pop("failover", False):
        from baselines.failover import FailoverQPController

        return FailoverQPController(config, **gains)
    if "delay" in gains:
        from baselines.predictor import PredictorQPController

        return PredictorQPController(config, gains.pop("delay"), **gains)
    from baselines.qp_controller import QPController

    return QPController(config, **gains)


class RunPolicy:
    """A trained run (SB3's PPO, RLlib's PPO or a BenchMARL algorithm) as a policy on the
    single-agent observations of its env config (one observation or a batch), with SB3's
    ``predict`` protocol.

    ``predict(obs, deterministic=True)`` is what the trainer's own policy sends to the env for
    the normalised observation: for an ``MlpPolicy`` file (SB3, RLlib) the Gaussian's mean
    clipped to the action bounds, and ``deterministic=False`` samples ``mean + exp(log_std) *
    N(0, 1)`` (then clipped); for a ``TanhNormalMlp`` file (BenchMARL) the tanh of the
    location mapped onto the bounds, or a ``TanhNormal`` sample (:class:`training.runs.MlpActor`).
    Samples come from the policy's own generator (``seed`` here or :meth:`seed`). Attributes: ``mode``, ``config``
    (the recorded ``TransportConfig``), ``record`` (the run record), ``env_id``, ``actor``
    (:class:`training.runs.MlpActor`, or :class:`training.runs.LstmActor` for a recurrent run),
    ``normalize`` (:class:`training.runs.ObsNormalization`).

    A feed-forward policy ignores ``state`` and ``episode_start`` and returns ``None`` as its
    state. A recurrent run's policy (mode ``recurrent``, :attr:`recurrent`) is sb3-contrib's
    ``RecurrentPPO.predict``: ``predict(obs, state, episode_start)`` returns the action and the
    new state ``(h, c)`` (each ``(layers, batch, hidden)``; a single observation is a batch of
    one), ``state=None`` starts from zeros and the rows where ``episode_start`` is true are
    reset to zeros first. Whoever plays it over episodes passes the state back at every step
    and ``episode_start`` true at each episode's first observation
    (:func:`training.evaluation.evaluate_policy_on` does, one state row per env copy).
    """

    def __init__(self, actor: runs.MlpActor, normalize: runs.ObsNormalization, mode: str,
                 config: TransportConfig, gains=None, residual_scale=None,
                 observe_others: bool = False, record: dict | None = None,
                 seed: int | None = None):  # fmt: skip
        self.actor = actor
        self.normalize = normalize
        self.mode = mode
        self.config = config
        self.record = record or {}
        self.env_id = self.record.get("env_id")
        self.observe_others = observe_others
        self.obs_size = runs.expected_sizes(config, "single")[0]
        self.base = None
        self.residual_scale = residual_scale
        if mode == "residual":
            self.base = residual_base(config, gains)
        self.rng = np.random.default_rng(seed)

    @property
    def recurrent(self) -> bool:
        """Whether the policy carries a hidden state from step to step (an LSTM)."""
        return bool(getattr(self.actor, "recurrent", False))

    def seed(self, seed: int | None = None) -> None:
        """Reseed the generator of ``predict(..., deterministic=False)``."""
        self.rng = np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        obs2 = obs[None] if single else obs
        if obs2.ndim != 2 or obs2.shape[1] != self.obs_size:
            raise ValueError(
                f"observation must have shape ({self.obs_size},) or (batch, {self.obs_size}) "
                f"(the run's env: n_robots={self.config.n_robots}, dim={self.config.dim}), got "
                f"{obs.shape}"
            )
        if self.recurrent:
            act, state = self.actor.act(
                self.normalize(obs2), state, episode_start, deterministic, self.rng
            )
            act = act.astype(np.float32)
            return (act[0] if single else act), state
        if self.mode in runs.PER_AGENT_MODES:
            from cotransport_env.pettingzoo_env import agent_observations

            per_agent = agent_observations(obs2, self.config, observe_others=self.observe_others)
            flat = per_agent.reshape(-1, per_agent.shape[-1])
            act = self.actor.act(self.normalize(flat), deterministic, self.rng)
            act = act.reshape(obs2.shape[0], -1)
        else:
            act = self.actor.act(self.normalize(obs2), deterministic, self.rng)
            if self.base is not None:
                base, _ = self.base.predict(obs2)
                act = compose(base, act, self.residual_scale)
        act = act.astype(np.float32)
        return (act[0] if single else act), None


def load_run(
    run_dir: str | Path,
    best: bool = True,
    *,
    allow_env_id: str | Iterable[str] = (),
    seed: int | None = None,
) -> RunPolicy:
    """The policy of a training run folder: ``policy_best.npz`` (or ``policy_final.npz``
    with ``best=False``) with its normalisation statistics, on the env config recorded in
    ``args.json`` (``TransportConfig.from_record``, never today's defaults).

    Reads only JSON and ``.npz`` files (``np.load(..., allow_pickle=False)``); nothing in the
    folder is executed. ``ValueError`` naming the file for a missing, corrupted or old-format
    file (old runs: ``python -m training.convert_run``), and for a run the current package
    cannot reproduce: another env id (unless named in ``allow_env_id``, which then warns),
    an unknown or missing config field, or observation/action sizes of the record, the weights
    or the statistics that differ from what today's env gives for the recorded config, and for
    a policy and statistics file that are not from one export (their export stamps differ
    or are missing: :func:`training.runs.check_same_export`; e.g. a run read while
    training writes it). ``seed`` seeds the generator of stochastic actions.
    """
    run_dir = Path(run_dir)
    record = runs.read_record(run_dir)
    config = runs.record_config(record, run_dir, allow_env_id=allow_env_id)
    tag = "best" if best else "final"
    actor = runs.read_policy(run_dir, tag)
    normalize = runs.read_normalization(run_dir, tag)
    sizes = (record["obs_size"], record["action_size"])
    path = runs.policy_path(run_dir, tag)
    if (actor.obs_size, actor.action_size) != sizes:
        raise ValueError(
            f"{path}: the network maps {actor.obs_size} inputs to {actor.action_size} actions; "
            f"the run's env and mode give {sizes[0]} and {sizes[1]}"
        )
    if normalize.size is not None and normalize.size != sizes[0]:
        raise ValueError(
            f"{runs.normalization_path(run_dir, tag)}: statistics for {normalize.size} "
            f"observation entries, the run's env and mode give {sizes[0]}"
        )
    recurrent = record["mode"] in runs.RECURRENT_MODES
    if actor.recurrent != recurrent:
        raise ValueError(
            f"{path}: a {'recurrent' if actor.recurrent else 'feed-forward'} policy "
            f"({actor.policy}), but the run's mode {record['mode']!r} (args.json) expects a "
            + (f"recurrent one ({runs.LSTM_POLICY})" if recurrent else "feed-forward one")
        )
    # Two files, each atomic: check they come from one export (not a new policy with the
    # statistics of the previous best, as a read during training could see).
    runs.check_same_export(run_dir, tag, actor, normalize)
    policy = RunPolicy(
        actor,
        normalize,
        record["mode"],
        config,
        gains=record["gains"],
        residual_scale=record["residual_scale"],
        observe_others=record["observe_others"],
        record=record,
        seed=seed,
    )
    _probe(policy, path)
    return policy


#: Observations :func:`load_run` probes a loaded policy on (its space's corners and inside).
N_PROBES = 64


def _probe(policy: RunPolicy, path: Path) -> None:
    """``ValueError`` naming the file unless the policy's actions are finite on observations
    spread over its env's observation space (the bounds, the origin and uniform draws): weights
    and statistics that load but overflow (huge weights, a clip of 1e300) are refused here,
    before any episode."""
    from cotransport_env.sim import TransportSim

    bound = TransportSim(policy.config, backend="numpy").observation_bounds()
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1.0, 1.0, (N_PROBES, bound.size)) * bound
    obs[0], obs[1], obs[2] = 0.0, bound, -bound
    with np.errstate(all="ignore"):
        actions, state = policy.predict(obs, deterministic=True)
        if policy.recurrent and np.isfinite(actions).all():
            # a second step, from the state the first left (W_hh is used)
            again, _ = policy.predict(obs[::-1], state, deterministic=True)
            actions = np.concatenate([actions, again])
    bad = ~np.isfinite(actions).all(axis=1)
    if bad.any():
        raise ValueError(
            f"{path}: the policy's actions are not finite on {int(bad.sum())} of {len(actions)} "
            "observations inside its env's observation space (weights or statistics that "
            "overflow); refusing it before any episode"
        )
