"""cotransport_v1: the PettingZoo environment, one agent per robot, on the same core.

The team is the single-agent :class:`~cotransport_env.gym_env.CoTransportEnv` (itself
:class:`~cotransport_env.sim.TransportSim` with batch 1): this module only splits its action
and observation per robot. Reward, info, termination and seeding are the single env's by
construction, so the two cannot drift apart.

Per-agent observations come from one batched function of the single-agent (global)
observation, :func:`agent_observations`, which the SB3 adapter also uses to flatten
``copies x agents`` into one batch.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils import BaseWrapper
from pettingzoo.utils.conversions import parallel_to_aec

from cotransport_env.config import TransportConfig
from cotransport_env.gym_env import CoTransportEnv, validate_action
from cotransport_env.rendering import RENDER_MODES
from cotransport_env.sim import ObsLayout

__all__ = ["AgentObsLayout", "CoTransportParallelEnv", "agent_observations", "env", "parallel_env"]


@dataclass(frozen=True)
class AgentObsLayout:
    """Named slices of one agent's observation (robot ``i``; world frame, SI units).

    ================= =============== ===================================================
    name              size            content
    ================= =============== ===================================================
    robot_rel_pos     n               ``p_i - p_o``, its own position (m)
    contact_direction n               ``l_i``, its own (constant) contact direction
    object_vel        n               ``v_o`` (m/s)
    command_vel       n               ``v_c(t)`` (m/s)
    command_acc       n               ``dv_c/dt(t)`` (m/s^2)
    tracking_error    n               ``v_o - v_c`` (m/s)
    others_rel_pos    (N - 1) * n     only with ``observe_others``: ``p_j - p_o`` for
                                      ``j = i+1, i+2, ..., i+N-1`` (mod N), row-major (m)
    ================= =============== ===================================================
    """

    n_robots: int
    dim: int
    observe_others: bool = False

    def _block(self, k: int) -> slice:
        return slice(k * self.dim, (k + 1) * self.dim)

    @property
    def robot_rel_pos(self) -> slice:
        return self._block(0)

    @property
    def contact_direction(self) -> slice:
        return self._block(1)

    @property
    def object_vel(self) -> slice:
        return self._block(2)

    @property
    def command_vel(self) -> slice:
        return self._block(3)

    @property
    def command_acc(self) -> slice:
        return self._block(4)

    @property
    def tracking_error(self) -> slice:
        return self._block(5)

    @property
    def others_rel_pos(self) -> slice:
        """Empty when ``observe_others`` is off."""
        return slice(6 * self.dim, self.size)

    @property
    def size(self) -> int:
        others = (self.n_robots - 1) * self.dim if self.observe_others else 0
        return 6 * self.dim + others

    @property
    def names(self) -> tuple[str, ...]:
        base = (
            "robot_rel_pos",
            "contact_direction",
            "object_vel",
            "command_vel",
            "command_acc",
            "tracking_error",
        )
        return (*base, "others_rel_pos") if self.observe_others else base

    @property
    def gather_index(self) -> np.ndarray:
        """``(N, size)`` read-only column indices into the global observation (row ``i`` for
        robot ``i``; the ``contact_direction`` columns hold 0 and are overwritten)."""
        return _gather_index(self.n_robots, self.dim, self.observe_others)

    def unpack(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Split agent observations ``(..., size)`` into named views.

        ``others_rel_pos`` comes back as ``(..., N - 1, n)``, the others as ``(..., n)``.
        Raises ``ValueError`` if the last axis is not ``size``.
        """
        obs = np.asarray(obs)
        if obs.ndim == 0 or obs.shape[-1] != self.size:
            raise ValueError(
                f"agent observation must have last axis of length {self.size} (n_robots="
                f"{self.n_robots}, dim={self.dim}, observe_others={self.observe_others}), "
                f"got shape {obs.shape}"
            )
        out = {name: obs[..., getattr(self, name)] for name in self.names}
        if self.observe_others:
            lead = obs.shape[:-1]
            out["others_rel_pos"] = out["others_rel_pos"].reshape(
                *lead, self.n_robots - 1, self.dim
            )
        return out


@functools.lru_cache(maxsize=64)
def _gather_index(n_robots: int, dim: int, observe_others: bool) -> np.ndarray:
    glob = ObsLayout(n_robots, dim)
    lay = AgentObsLayout(n_robots, dim, observe_others)
    rows = np.arange(n_robots)[:, None]
    comp = np.arange(dim)
    idx = np.zeros((n_robots, lay.size), dtype=np.intp)
    idx[:, lay.robot_rel_pos] = glob.robot_rel_pos.start + rows * dim + comp
    for name in ("object_vel", "command_vel", "command_acc", "tracking_error"):
        idx[:, getattr(lay, name)] = np.arange(getattr(glob, name).start, getattr(glob, name).stop)
    if observe_others:
        # Robot i sees i+1, i+2, ... cyclically: "the k-th other" means the same relative
        # neighbour for every agent, which a shared policy needs.
        others = (rows + np.arange(1, n_robots)) % n_robots  # (N, N-1)
        idx[:, lay.others_rel_pos] = (others[:, :, None] * dim + comp).reshape(n_robots, -1)
    idx.flags.writeable = False
    return idx


def agent_observations(
    global_obs: np.ndarray,
    directions: np.ndarray | TransportConfig,
    observe_others: bool = False,
) -> np.ndarray:
    """Every agent's observation from batched single-agent observations.

    ``global_obs`` is ``(B, N*n + 4*n)`` in :class:`~cotransport_env.sim.ObsLayout` order (what
    ``CoTransport-v1`` or the vector env returns), ``directions`` the ``(N, n)`` contact
    directions ``l_i`` (``config.direction_matrix``) or the :class:`TransportConfig` itself.
    Returns a new ``(B, N, size)`` array whose row ``[b, i]`` is robot ``i``'s observation in
    :class:`AgentObsLayout` order: one fancy-indexing gather plus one broadcast write, no
    Python loop over the batch or the agents.
    """
    if isinstance(directions, TransportConfig):
        directions = directions.direction_matrix
    dirs = np.asarray(directions, dtype=np.float64)
    if dirs.ndim != 2:
        raise ValueError(f"directions must have shape (n_robots, dim), got {dirs.shape}")
    n_robots, dim = dirs.shape
    obs = np.asarray(global_obs, dtype=np.float64)
    size = ObsLayout(n_robots, dim).size
    if obs.ndim != 2 or obs.shape[1] != size:
        raise ValueError(
            f"global_obs must have shape (batch, {size}) for n_robots={n_robots}, dim={dim} "
            f"(directions {dirs.shape}), got {obs.shape}"
        )
    lay = AgentObsLayout(n_robots, dim, bool(observe_others))
    out = obs[:, lay.gather_index]
    out[:, :, lay.contact_direction] = dirs
    return out


class CoTransportParallelEnv(ParallelEnv):
    """
    | Import             | ``from cotransport_env import cotransport_v1``                   |
    |--------------------|------------------------------------------------------------------|
    | Actions            | Continuous                                                       |
    | Parallel API       | Yes                                                              |
    | Agents             | ``agents = ['robot_0', 'robot_1', 'robot_2']`` (``N = 3``)       |
    | Agents count       | ``N = n_robots`` (default 3), all leave together                 |
    | Action shape       | ``(dim,)``                                                       |
    | Action values      | ``[-1, 1]`` (times ``max_robot_speed``), clipped                 |
    | Observation shape  | ``(6*dim,)``; ``((N+5)*dim,)`` with ``observe_others=True``      |
    | Observation values | finite bounds from ``TransportSim.observation_bounds()``         |
    | State shape        | ``(N*dim + 4*dim,)``, the single-agent observation               |

    ## Description

    ``CoTransport-v1`` (see :class:`~cotransport_env.gym_env.CoTransportEnv` for the physics)
    with one agent per robot: agent ``robot_i`` sets robot ``i``'s velocity and observes the
    task from its own position. Every agent observes its contact direction ``l_i``, so one
    shared policy knows which role it plays. The paper's controller needs only this
    observation (``baselines.qp_controller.DecentralizedQPController``).

    ``parallel_env(**config)`` gives this class, ``env(**config)`` the AEC version
    (``pettingzoo.utils.conversions.parallel_to_aec``, which adds ``OrderEnforcingWrapper``).
    PettingZoo's ``ClipOutOfBoundsWrapper`` and ``AssertOutOfBoundsWrapper`` are not applied:
    they warn or assert on out-of-range actions, whereas this env clips them silently and
    raises ``ValueError`` for a wrong shape or NaN/inf. In the AEC env each agent's action is
    checked when that agent steps (a bad one raises, naming the agent, and is not stored, so
    the agent can step again with a good action); the team moves when the last agent steps.

    ## Actions

    ``Box(-1, 1, (dim,), float32)`` per agent: robot ``i``'s velocity over
    ``max_robot_speed``, held for ``control_dt``. ``step`` needs a dict with exactly one
    action per live agent. All actions are checked before the team moves: a missing or
    unknown agent, a wrong shape or a NaN/inf raises ``ValueError`` naming the agent and leaves
    the state untouched; out-of-range values are clipped.

    ## Observations

    ``Box(-B, B, (size,), float64)``, translation-invariant, in
    :class:`AgentObsLayout` order (``env.agent_layout``):

    | Slice (layout name)   | Size          | Observation                                  | Unit  |
    |-----------------------|---------------|----------------------------------------------|-------|
    | ``robot_rel_pos``     | ``dim``       | ``p_i - p_o``                                | m     |
    | ``contact_direction`` | ``dim``       | ``l_i`` (constant)                           | -     |
    | ``object_vel``        | ``dim``       | ``v_o``                                      | m/s   |
    | ``command_vel``       | ``dim``       | ``v_c(t)``                                   | m/s   |
    | ``command_acc``       | ``dim``       | ``dv_c/dt(t)``                               | m/s^2 |
    | ``tracking_error``    | ``dim``       | ``v_o - v_c``                                | m/s   |
    | ``others_rel_pos``    | ``(N-1)*dim`` | ``p_j - p_o``, ``j = i+1, ..., i+N-1 mod N`` | m     |

    The last row only with ``observe_others=True``. ``state()`` is the single-agent
    observation (``state_space`` its Box); :func:`agent_observations` maps it to these.

    ## Rewards

    One shared team reward, the single env's (``-|v_o - v_c|`` plus the optional action and
    penetration penalties plus the termination term), given to every agent. Each agent's
    info holds the single env's info keys (the reward terms, ``tracking_error``,
    ``object_position``, ...); the arrays in them are shared between agents (do not modify).

    ## Episode End

    As in ``CoTransport-v1``, for all agents at once (see its "Episode End" for the rules):
    termination by ``"separation"``, ``"object_speed"`` or ``"lost_contact"``, named in every
    agent's ``info["termination_reason"]`` (``""`` on other steps); truncation after
    ``round(episode_seconds / control_dt)`` steps (PettingZoo's ``max_cycles``). After that
    step ``agents`` is empty until ``reset``. Stepping a done agent of the AEC env with an
    action other than ``None`` raises ``ValueError`` (and changes nothing).

    ## Arguments

    ```python
    from cotransport_env import cotransport_v1
    env = cotransport_v1.parallel_env(n_robots=4, dim=3, observe_others=True)
    env = cotransport_v1.env(command="paper", start="paper")  # AEC
    ```

    Every field of :class:`~cotransport_env.config.TransportConfig` is a keyword, as in
    ``gymnasium.make("CoTransport-v1", ...)`` (or ``config=TransportConfig(...)``); an unknown
    keyword raises ``TypeError``. In addition:

    | Parameter          | Type        | Default | Description                                   |
    |--------------------|-------------|---------|-----------------------------------------------|
    | ``observe_others`` | bool        | False   | add the other robots' ``p_j - p_o``           |
    | ``render_mode``    | str or None | None    | "rgb_array" or "human", as ``CoTransport-v1`` |

    ## Version History

    - v1: an episode ends only when it does not track the command: the lost-contact rule
      counts only steps with no robot in contact *and* ``|v_o - v_c| >= tracking_tolerance``
      (v0 counted every step without contact, so an object coasting at a constant command
      with the robots 2 mm behind it was "lost" after 5 s with the full termination penalty);
      ``info["termination_reason"]`` names the rule; ``max_object_speed`` must exceed the
      command's speed bound plus ``tracking_tolerance``. ``cotransport_v0`` is still
      importable (``tracking_tolerance=0`` gives v0's rule exactly).
    - v0: initial release.
    """

    # Rendering is the team env's (cotransport_env/rendering.py): render_mode is passed through.
    metadata = {
        "name": "cotransport_v1",
        "is_parallelizable": True,
        "render_modes": list(RENDER_MODES),
        "render_fps": 20,
    }

    def __init__(
        self,
        render_mode: str | None = None,
        observe_others: bool = False,
        config: TransportConfig | None = None,
        **kwargs,
    ):
        if not isinstance(observe_others, bool | np.bool_):
            raise TypeError(f"observe_others must be a bool, got {type(observe_others).__name__}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        # The team env parses and validates the config exactly as gymnasium.make does.
        self._team = CoTransportEnv(render_mode=render_mode, config=config, **kwargs)
        self.render_mode = render_mode
        self.config = cfg = self._team.config
        self.observe_others = bool(observe_others)
        self.layout: ObsLayout = self._team.layout
        self.agent_layout = AgentObsLayout(cfg.n_robots, cfg.dim, self.observe_others)
        self.directions = cfg.direction_matrix
        self.directions.flags.writeable = False
        self.metadata = {**self.metadata, "render_fps": 1.0 / cfg.control_dt}
        self.possible_agents = [f"robot_{i}" for i in range(cfg.n_robots)]
        self.agents: list[str] = []  # no episode before reset()
        self._action_shape = (cfg.dim,)

        self.state_space = self._team.observation_space
        # Per-agent bounds: the global bounds gathered like an observation, |l_i| <= 1.
        dir_bound = max(1.0, float(np.abs(self.directions).max()))
        bound = agent_observations(
            self.state_space.high[None],
            np.full_like(self.directions, dir_bound),
            self.observe_others,
        )[0].max(axis=0)
        # One space object per agent, created once: seeding one must not reseed another.
        self.observation_spaces = {
            a: spaces.Box(-bound, bound, dtype=np.float64) for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, self._action_shape, dtype=np.float32)
            for a in self.possible_agents
        }
        self._state: np.ndarray | None = None

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[self._check_agent(agent)]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[self._check_agent(agent)]

    def _check_agent(self, agent) -> str:
        if agent not in self.observation_spaces:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")
        return agent

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self._team.reset(seed=seed, options=options)
        self.agents = self.possible_agents[:]
        return self._per_agent(obs, info)

    def step(self, actions: Mapping[str, Any]):
        if not self.agents:
            raise RuntimeError("call reset() before step() (and after an episode ends)")
        flat = self._validate(actions)
        obs, reward, terminated, truncated, info = self._team.step(flat)
        observations, infos = self._per_agent(obs, info)
        agents = self.possible_agents
        rewards = dict.fromkeys(agents, reward)
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        if terminated or truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def _validate(self, actions) -> np.ndarray:
        """All actions checked (and clipped) before anything moves: ``(N * dim,)``."""
        if not isinstance(actions, Mapping):
            raise TypeError(
                f"actions must be a dict mapping each agent in env.agents to its action, "
                f"got {type(actions).__name__}"
            )
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(
                f"no action for agent(s) {missing}; step() needs one action for every agent "
                f"in env.agents = {self.agents}"
            )
        unknown = [a for a in actions if a not in self.observation_spaces]
        if unknown:
            raise ValueError(f"unknown agent(s) {unknown} in actions; agents are {self.agents}")
        flat = np.empty((len(self.possible_agents), self._action_shape[0]))
        for i, agent in enumerate(self.possible_agents):
            try:
                flat[i] = validate_action(actions[agent], self._action_shape)
            except ValueError as exc:
                raise ValueError(f"invalid action for agent {agent!r}: {exc}") from None
            except TypeError as exc:
                raise TypeError(f"invalid action for agent {agent!r}: {exc}") from None
        return flat.reshape(-1)

    def _per_agent(self, obs: np.ndarray, info: dict[str, Any]):
        self._state = obs
        per = agent_observations(obs[None], self.directions, self.observe_others)[0]
        observations = {a: per[i] for i, a in enumerate(self.possible_agents)}
        infos = {a: dict(info) for a in self.possible_agents}
        return observations, infos

    def state(self) -> np.ndarray:
        """The global (single-agent) observation, in :class:`ObsLayout` order."""
        if self._state is None:
            raise RuntimeError("call reset() before state()")
        return self._state.copy()

    def render(self) -> np.ndarray | None:
        """The team env's frame: ``(H, W, 3)`` uint8 for ``"rgb_array"``, ``None`` for
        ``"human"`` (and a warning without a render mode)."""
        return self._team.render()

    def close(self) -> None:
        self._team.close()


raw_env = CoTransportParallelEnv


def parallel_env(**kwargs) -> CoTransportParallelEnv:
    """The parallel env (PettingZoo's ``parallel_env``); keywords as :class:`raw_env`."""
    return CoTransportParallelEnv(**kwargs)


class _ValidateEachAgent(BaseWrapper):
    """Checks each agent's action when that agent steps, before the AEC conversion stores it.

    ``parallel_to_aec`` only hands the stored actions to the parallel env when the last agent
    of a cycle steps; a bad action stored by an earlier agent would then fail every later
    attempt to finish the cycle. Rejecting it at once keeps the cycle recoverable: the same
    agent can simply step again with a good action.
    """

    def step(self, action) -> None:
        agent = self.agent_selection
        done = self.terminations.get(agent, False) or self.truncations.get(agent, False)
        if done and action is not None:
            # parallel_to_aec would fail a bare assert here and leave the cycle broken.
            raise ValueError(
                f"agent {agent!r} is done (terminated or truncated): step it with None, "
                f"got {action!r}"
            )
        if not done:
            space = self.action_space(agent)
            try:
                validate_action(action, space.shape)
            except ValueError as exc:
                raise ValueError(f"invalid action for agent {agent!r}: {exc}") from None
            except TypeError as exc:
                raise TypeError(f"invalid action for agent {agent!r}: {exc}") from None
        self.env.step(action)


def env(**kwargs):
    """The AEC env: ``parallel_to_aec(raw_env(**kwargs))`` (with its ``OrderEnforcingWrapper``),
    wrapped so that each agent's action is checked when that agent steps."""
    return _ValidateEachAgent(parallel_to_aec(CoTransportParallelEnv(**kwargs)))
