"""QPController: the paper's controller (equations (7), (8) and (12)) as a policy on observations.

Given an observation of :class:`cotransport_env.CoTransportEnv` (read through its
:class:`~cotransport_env.sim.ObsLayout`):

1. ``s* = argmin_{s >= 0} eps |s|^2 + |k_f L s - k_v (v_o - v_c) + dv_c|^2`` (equation (8),
   :class:`baselines.qp.AllocationQP`);
2. ideal positions ``p_i* = p_o + l_i (D + D_o - s_i*)`` (equation (7));
3. position tracking ``v_i = -k_p (p_i - p_i*) + v_o`` (equation (12));

and returns ``v_i / max_robot_speed`` clipped to the action box, the env's action units. It
needs nothing but the observation and the env's config, so an evaluation loop treats it like
any trained policy (SB3's ``predict`` protocol).

:class:`DecentralizedQPController` is the same controller run by each robot of the PettingZoo
env ``cotransport_v1`` on its own observation (steps 1-3 with only its own ``s_i*``); both
share :func:`tracking_velocity`, so they give the same actions.

Default regularisation ``eps = 0.01`` (the paper gives none). It only has to make the QP
strictly convex: the allocated force differs from the requested one by a relative amount of
order ``eps / k_f^2`` (at most about 2e-5 for the paper's setup, measured), and the closed loop
is the same to three digits for eps from 1e-4 to 1 (``python -m baselines.reproduce_paper`` prints
the sweep). Smaller eps makes the QP's Hessian worse conditioned for no gain.
"""

from __future__ import annotations

import numpy as np

from baselines.qp import EXACT_FASTER_UP_TO, AllocationQP
from cotransport_env import task
from cotransport_env.config import TransportConfig, check_positive
from cotransport_env.pettingzoo_env import AgentObsLayout
from cotransport_env.sim import ObsLayout

__all__ = [
    "PAPER_GAINS",
    "DecentralizedQPController",
    "QPController",
    "observation_batch",
    "to_action",
    "tracking_velocity",
]

# Section V's two parameter sets.
PAPER_GAINS = {
    1: {"velocity_gain": 0.5, "position_gain": 1.0},
    2: {"velocity_gain": 0.5, "position_gain": 0.1},
}

# An agent observation carries l_i exactly; this only absorbs a float32 round trip.
_DIRECTION_MATCH_TOL = 1e-6


def tracking_velocity(
    rel_pos, directions, allocation, object_vel, contact_radius: float, position_gain: float
):
    """Equations (7) and (12): ``p_i* - p_o = l_i (D + D_o - s_i*)`` and
    ``v_i = -k_p (p_i - p_i*) + v_o``, for any broadcastable leading axes.

    ``rel_pos`` (``p_i - p_o``) and ``directions`` end in ``n``; ``allocation`` (``s_i*``)
    has their shape without the last axis. Returns ``(v_i, p_i* - p_o)``. The centralised and
    the decentralised controllers both call this, so they compute the same floats.
    """
    offsets = directions * (contact_radius - allocation)[..., None]
    return -position_gain * (rel_pos - offsets) + object_vel, offsets


def observation_batch(observation, size: int, expected: str) -> tuple[np.ndarray, bool]:
    """``(B, size)`` float64 observations and whether a single one was given; ``ValueError``
    (``expected`` with ``{size}`` filled in) for a wrong shape, and for NaN/inf."""
    obs = np.asarray(observation, dtype=np.float64)
    if obs.ndim not in (1, 2) or obs.shape[-1] != size:
        raise ValueError(f"{expected.format(size=size)}; got {obs.shape}")
    if not np.all(np.isfinite(obs)):
        raise ValueError("observation must be finite")
    single = obs.ndim == 1
    return (obs[None] if single else obs), single


def to_action(velocity: np.ndarray, max_robot_speed: float) -> np.ndarray:
    """Physical velocities to the env's action units: ``/ max_robot_speed``, clipped, float32."""
    return np.clip(velocity / max_robot_speed, -1.0, 1.0).astype(np.float32)


class QPController:
    """The paper's QP allocation plus position tracking, as an SB3-style policy.

    Parameters
    ----------
    config : the environment's :class:`~cotransport_env.config.TransportConfig`.
    velocity_gain : ``k_v`` (default 0.5, both of the paper's sets).
    position_gain : ``k_p`` (default 1.0, the paper's set 1).
    regularization : ``eps`` (default 0.01, see the module docstring).
    solver : ``"auto"`` (piqp for one observation, the batched exact solver for a batch when
        ``N <= 8``, where it is faster than a loop of piqp solves), ``"piqp"`` or ``"exact"``.
    fallback : answer a failed piqp solve with the exact solver (counted) instead of raising.

    >>> from cotransport_env import CoTransportEnv
    >>> env = CoTransportEnv()
    >>> obs, info = env.reset(seed=0)
    >>> controller = QPController.from_env(env)  # the paper's set 1 gains
    >>> action, _ = controller.predict(obs)
    >>> action.shape, action.dtype.name, bool(np.abs(action).max() <= 1.0)
    ((6,), 'float32', True)
    >>> controller.predict(np.stack([obs, obs]))[0].shape  # a batch of observations
    (2, 6)
    """

    def __init__(
        self,
        config: TransportConfig,
        velocity_gain: float = 0.5,
        position_gain: float = 1.0,
        regularization: float = 0.01,
        solver: str = "auto",
        fallback: bool = False,
    ):
        if not isinstance(config, TransportConfig):
            raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
        position_gain = check_positive("position_gain", position_gain)
        if solver not in ("auto", "piqp", "exact"):
            raise ValueError(f"unknown solver {solver!r}; known solvers: ['auto', 'piqp', 'exact']")
        self.config = config
        # The config's task's layout: a task with fields of its own keeps the named ones.
        self.layout = ObsLayout(config.n_robots, config.dim, task.of(config).observed(config))
        self.directions = config.direction_matrix
        self.velocity_gain = float(velocity_gain)
        self.position_gain = float(position_gain)
        self.regularization = float(regularization)
        self.solver = solver
        kw = dict(
            directions=self.directions,
            contact_gain=config.contact_gain,
            velocity_gain=velocity_gain,
            regularization=regularization,
        )
        can_exact = config.n_robots <= EXACT_FASTER_UP_TO
        self._single_qp = AllocationQP(
            **kw, solver="exact" if solver == "exact" else "piqp", fallback=fallback
        )
        if solver == "piqp" or (solver == "auto" and not can_exact):
            self._batch_qp = self._single_qp
        else:
            self._batch_qp = AllocationQP(**kw, solver="exact")
        self.last_allocation: np.ndarray | None = None
        self.last_ideal_offsets: np.ndarray | None = None

    @classmethod
    def from_env(cls, env, **gains) -> QPController:
        """Build from an env (any wrapper of a cotransport env) and gains as keywords."""
        base = getattr(env, "unwrapped", env)
        config = getattr(base, "config", None)
        if not isinstance(config, TransportConfig):
            raise TypeError(f"{env!r} is not a cotransport_env environment (no TransportConfig)")
        return cls(config, **gains)

    @property
    def qp(self) -> AllocationQP:
        """The allocation QP used for single observations."""
        return self._single_qp

    def robot_velocities(self, observation: np.ndarray) -> np.ndarray:
        """Physical robot velocities ``(B, N, n)`` for observations ``(B, obs_dim)``."""
        parts = self.layout.unpack(observation)
        batch = observation.shape[0]
        qp = self._single_qp if batch == 1 else self._batch_qp
        s = qp.solve(parts["tracking_error"], parts["command_acc"])  # (B, N)
        vel, offsets = tracking_velocity(
            parts["robot_rel_pos"],
            self.directions,
            s,
            parts["object_vel"][:, None, :],
            self.config.contact_radius,
            self.position_gain,
        )
        self.last_allocation = s
        self.last_ideal_offsets = offsets  # p_i* - p_o
        return vel

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """SB3's policy protocol: ``(actions, None)`` in normalised action units.

        ``observation`` is ``(obs_dim,)`` or ``(n_envs, obs_dim)``; the actions have shape
        ``(N*dim,)`` or ``(n_envs, N*dim)`` and lie in ``[-1, 1]``.
        """
        obs, single = observation_batch(
            observation,
            self.layout.size,
            f"observation must have shape ({{size}},) or (n_envs, {{size}}) for n_robots="
            f"{self.config.n_robots}, dim={self.config.dim}",
        )
        vel = self.robot_velocities(obs)
        act = to_action(vel.reshape(vel.shape[0], -1), self.config.max_robot_speed)
        return (act[0] if single else act), None

    def __call__(self, observation):
        return self.predict(observation)[0]

    def __repr__(self) -> str:
        return (
            f"QPController(velocity_gain={self.velocity_gain}, position_gain="
            f"{self.position_gain}, regularization={self.regularization}, solver={self.solver!r})"
        )


class DecentralizedQPController:
    """The paper's controller run by each robot on its own agent observation.

    One shared policy for every agent of ``cotransport_v1`` (:mod:`cotransport_env.pettingzoo_env`):
    ``s*`` depends only on ``v_o - v_c`` and ``dv_c``, which every agent observes, so each
    agent solves the whole allocation QP, keeps its own ``s_i*`` and tracks its own ideal
    position with :func:`tracking_velocity`, the centralised :class:`QPController`'s formula.
    The robot is recognised from the ``l_i`` in the observation (matched against the config's
    directions); robots that share a direction (possible only in 1D) also share ``s_i*``, as
    the QP's minimiser is unique and symmetric in identical columns, so either match is right.

    Parameters are those of :class:`QPController`, plus ``observe_others`` (the env's option:
    it sets the observation length; the other robots' positions are not used).
    """

    def __init__(
        self,
        config: TransportConfig,
        observe_others: bool = False,
        velocity_gain: float = 0.5,
        position_gain: float = 1.0,
        regularization: float = 0.01,
        solver: str = "auto",
        fallback: bool = False,
    ):
        # The centralised controller validates the gains and owns the QPs (one implementation).
        self._central = QPController(
            config, velocity_gain, position_gain, regularization, solver, fallback
        )
        self.config = config
        spec = task.of(config)
        self.layout = AgentObsLayout(
            config.n_robots,
            config.dim,
            bool(observe_others),
            spec.observed(config),
            spec.agent_constants,
        )
        self.directions = config.direction_matrix
        self.last_allocation: np.ndarray | None = None

    @classmethod
    def from_env(cls, env, **gains) -> DecentralizedQPController:
        """Build from a ``cotransport_v1`` env (parallel or AEC) and gains as keywords."""
        base = getattr(env, "unwrapped", env)
        config = getattr(base, "config", None)
        if not isinstance(config, TransportConfig) or not hasattr(base, "agent_layout"):
            raise TypeError(f"{env!r} is not a cotransport_v1 PettingZoo environment")
        return cls(config, observe_others=base.agent_layout.observe_others, **gains)

    @property
    def qp(self) -> AllocationQP:
        return self._central.qp

    def robot_index(self, contact_direction: np.ndarray) -> np.ndarray:
        """Which robot each ``l_i`` ``(B, n)`` belongs to, ``(B,)``; ``ValueError`` if none."""
        d2 = ((contact_direction[:, None, :] - self.directions[None]) ** 2).sum(axis=-1)
        index = d2.argmin(axis=1)
        bad = d2[np.arange(len(index)), index] > _DIRECTION_MATCH_TOL**2
        if bad.any():
            raise ValueError(
                f"contact direction {contact_direction[bad][0]} in the observation matches no "
                f"robot's l_i {self.directions.tolist()}: observation from another config?"
            )
        return index

    def robot_velocities(self, observation: np.ndarray) -> np.ndarray:
        """Physical velocities ``(B, n)`` for agent observations ``(B, agent_obs_dim)``."""
        parts = self.layout.unpack(observation)
        index = self.robot_index(parts["contact_direction"])
        c = self._central
        qp = c._single_qp if observation.shape[0] == 1 else c._batch_qp
        s = qp.solve(parts["tracking_error"], parts["command_acc"])  # (B, N): the whole QP
        self.last_allocation = s
        vel, _ = tracking_velocity(
            parts["robot_rel_pos"],
            self.directions[index],
            s[np.arange(len(index)), index],
            parts["object_vel"],
            self.config.contact_radius,
            c.position_gain,
        )
        return vel

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """SB3's policy protocol: ``(actions, None)``, actions ``(dim,)`` or ``(B, dim)``.

        ``observation`` is one agent's ``(agent_obs_dim,)`` or a batch ``(B, agent_obs_dim)``
        whose rows may come from different agents.
        """
        obs, single = observation_batch(
            observation,
            self.layout.size,
            f"agent observation must have shape ({{size}},) or (batch, {{size}}) for n_robots="
            f"{self.config.n_robots}, dim={self.config.dim}, observe_others="
            f"{self.layout.observe_others}",
        )
        act = to_action(self.robot_velocities(obs), self.config.max_robot_speed)
        return (act[0] if single else act), None

    def act(self, observations: dict) -> dict:
        """``{agent: action}`` for a parallel env's ``{agent: observation}``, one batched call."""
        agents = list(observations)
        actions, _ = self.predict(np.stack([observations[a] for a in agents]))
        return dict(zip(agents, actions, strict=True))

    def __call__(self, observation):
        return self.predict(observation)[0]

    def __repr__(self) -> str:
        c = self._central
        return (
            f"DecentralizedQPController(velocity_gain={c.velocity_gain}, position_gain="
            f"{c.position_gain}, regularization={c.regularization}, solver={c.solver!r})"
        )
