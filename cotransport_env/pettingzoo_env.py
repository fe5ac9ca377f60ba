"""The PettingZoo environments, one agent per robot, on the same core.

Laid out as PettingZoo's own environments (MPE2) are: :func:`parallel_env` gives the parallel
env (:class:`CoTransportParallelEnv`), :class:`raw_env` is the unwrapped AEC env and
:func:`env` the AEC env wrapped in PettingZoo's ``OrderEnforcingWrapper``. Import them from the
versioned module, ``from cotransport_env import cotransport_v1``.

The team is the single-agent :class:`~cotransport_env.gym_env.CoTransportEnv` (itself
:class:`~cotransport_env.sim.TransportSim` with batch 1): this module only splits its action
and observation per robot. Reward, info, termination and seeding are the single env's by
construction, so the two cannot drift apart.

Per-agent observations come from one batched function of the single-agent (global)
observation, :func:`agent_observations`, which the SB3 adapter also uses to flatten
``copies x agents`` into one batch. Their layout, :class:`AgentObsLayout`, is derived from
the task declaration (:mod:`cotransport_env.task`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils import OrderEnforcingWrapper
from pettingzoo.utils.conversions import parallel_to_aec_wrapper

from cotransport_env import task as _task  # as _task: agent_observations has a task keyword
from cotransport_env.checks import as_action, check_render_mode, validate_action
from cotransport_env.config import TransportConfig
from cotransport_env.gym_env import CoTransportEnv
from cotransport_env.rendering import RENDER_MODES
from cotransport_env.sim import ObsLayout
from cotransport_env.task import AgentObsLayout

__all__ = [
    "AgentObsLayout",
    "CoTransportParallelEnv",
    "agent_observations",
    "env",
    "parallel_env",
    "raw_env",
]


def agent_observations(
    global_obs: np.ndarray,
    directions: np.ndarray | TransportConfig,
    observe_others: bool = False,
    task: _task.TaskSpec | None = None,
) -> np.ndarray:
    """Every agent's observation from batched single-agent observations.

    ``global_obs`` is ``(B, N*n + 4*n)`` in :class:`~cotransport_env.sim.ObsLayout` order (what
    ``CoTransport-v1`` or the vector env returns), ``directions`` the ``(N, n)`` contact
    directions ``l_i`` (``config.direction_matrix``) or the :class:`TransportConfig` itself.
    Returns a new ``(B, N, size)`` array whose row ``[b, i]`` is robot ``i``'s observation in
    :class:`AgentObsLayout` order: one fancy-indexing gather plus one broadcast write, no
    Python loop over the batch or the agents. ``task``: the task whose layouts to use
    (default the config's, or with bare directions the built-in one).
    """
    decl, cfg = task, None
    if isinstance(directions, TransportConfig):
        cfg = directions
        if decl is None:
            decl = _task.of(directions)
        directions = directions.direction_matrix
    if decl is None:
        decl = _task.current()
    # The fields the config observes (its observation options); bare directions: none on.
    fields = decl.observed(cfg)
    dirs = np.asarray(directions, dtype=np.float64)
    if dirs.ndim != 2:
        raise ValueError(f"directions must have shape (n_robots, dim), got {dirs.shape}")
    n_robots, dim = dirs.shape
    obs = np.asarray(global_obs, dtype=np.float64)
    size, gather, const = _agent_gather(
        n_robots, dim, bool(observe_others), fields, decl.agent_constants
    )
    if obs.ndim != 2 or obs.shape[1] != size:
        raise ValueError(
            f"global_obs must have shape (batch, {size}) for n_robots={n_robots}, dim={dim} "
            f"(directions {dirs.shape}), got {obs.shape}"
        )
    out = obs[:, gather]
    out[:, :, const] = dirs
    return out


@functools.lru_cache(maxsize=64)
def _agent_gather(n_robots: int, dim: int, observe_others: bool, observation, constants):
    # (global size, gather index, slice of the directions): layouts cost more to build than
    # the gather itself. Keyed by the declaration too (a changed one gets its own).
    lay = AgentObsLayout(n_robots, dim, observe_others, observation, constants)
    size = ObsLayout(n_robots, dim, observation).size
    return size, lay.gather_index, lay.contact_direction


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
    | Observation shape  | ``({{AGENT_OBS_SIZE}},)``; ``({{AGENT_OBS_SIZE_OTHERS}},)`` with ``observe_others=True`` |
    | Observation values | finite bounds from ``TransportSim.observation_bounds()``         |
    | State shape        | ``({{OBS_SIZE}},)``, the single-agent observation               |

    ## Description

    ``CoTransport-v1`` (see :class:`~cotransport_env.gym_env.CoTransportEnv` for the physics)
    with one agent per robot: agent ``robot_i`` sets robot ``i``'s velocity and observes the
    task from its own position. Every agent observes its contact direction ``l_i``, so one
    shared policy knows which role it plays. The paper's controller needs only this
    observation (``baselines.qp_controller.DecentralizedQPController``).

    ``parallel_env(**config)`` gives this class, ``raw_env(**config)`` the AEC version
    (PettingZoo's ``parallel_to_aec_wrapper`` of it, checking each agent's action) and
    ``env(**config)`` that in PettingZoo's ``OrderEnforcingWrapper``.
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

    {{AGENT_OBSERVATION_TABLE}}

    The last row only with ``observe_others=True``. ``state()`` is the single-agent
    observation (``state_space`` its Box); :func:`agent_observations` maps it to these.

    ## Rewards

    One shared team reward, the single env's (``-|v_o - v_c|`` plus the optional action and
    penetration penalties plus the termination term), given to every agent. Each agent's
    info holds the single env's info keys (the reward terms, ``tracking_error``,
    ``object_position``, ...) except the string ``termination_reason``; the arrays in them
    are shared between agents (do not modify). The infos are numeric, with the same keys at
    reset and at every step (:func:`cotransport_env.task.numeric_info_keys`; the reward terms
    are 0.0 at reset), so that ``torchrl.envs.libs.pettingzoo.PettingZooWrapper(env,
    use_mask=False)`` runs on this env.

    ## Episode End

    As in ``CoTransport-v1``, for all agents at once (see its "Episode End" for the rules):
    termination by one of the rules of ``cotransport_env.TERMINATION_REASONS``, coded in every
    agent's ``info["termination_code"]`` (``k`` for ``TERMINATION_REASONS[k - 1]``, 0 on
    other steps); truncation after
    ``round(episode_seconds / control_dt)`` steps (PettingZoo's ``max_cycles``). After that
    step ``agents`` is empty until ``reset``. Stepping a done agent of the AEC env with an
    action other than ``None`` raises ``ValueError`` (and changes nothing).

    ## Arguments

    >>> from cotransport_env import cotransport_v1
    >>> env = cotransport_v1.parallel_env(n_robots=4, dim=3, observe_others=True)
    >>> observations, infos = env.reset(seed=0)
    >>> observations["robot_0"].shape, env.state().shape
    ((27,), (24,))
    >>> aec = cotransport_v1.env(command="paper", start="paper")
    >>> aec.reset(seed=0)
    >>> aec.agent_selection
    'robot_0'

    Every keyword of :class:`~cotransport_env.config.TransportConfig` (``task`` too) is one, as in
    ``gymnasium.make("CoTransport-v1", ...)`` (or ``config=TransportConfig(...)``); an unknown
    keyword raises ``TypeError``. In addition:

    | Parameter          | Type        | Default | Description                                   |
    |--------------------|-------------|---------|-----------------------------------------------|
    | ``observe_others`` | bool        | False   | add the other robots' ``p_j - p_o``           |
    | ``render_mode``    | str or None | None    | "rgb_array" or "human", as ``CoTransport-v1`` |
    | ``backend``        | str or None | None    | "numba", "numpy" or None, as ``CoTransport-v1`` |

    ## Version History

    - v1 (package 0.5.0, infos only; dynamics, rewards and episode ends unchanged): the infos are
      numeric and the same at reset and step (``termination_code`` in place of the string
      ``termination_reason``; the reward terms at reset as 0.0).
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
        check_render_mode(render_mode, self.metadata["render_modes"])
        # The team env parses and validates the config exactly as gymnasium.make does.
        self._team = CoTransportEnv(render_mode=render_mode, config=config, **kwargs)
        self.render_mode = render_mode
        self.config = cfg = self._team.config
        self.observe_others = bool(observe_others)
        self.layout: ObsLayout = self._team.layout
        decl = self._team.sim.declaration
        self.agent_layout = AgentObsLayout(
            cfg.n_robots, cfg.dim, self.observe_others, decl.observed(cfg), decl.agent_constants
        )
        self.directions = cfg.direction_matrix
        self.directions.flags.writeable = False
        self.metadata = {**self.metadata, "render_fps": 1.0 / cfg.control_dt}
        self.possible_agents = [f"robot_{i}" for i in range(cfg.n_robots)]
        self.agents: list[str] = []  # no episode before reset()
        self._action_shape = (cfg.dim,)
        self._team_shape = (cfg.n_robots, cfg.dim)

        self.state_space = self._team.observation_space
        # Per-agent bounds: the global bounds gathered like an observation, |l_i| <= 1.
        dir_bound = max(1.0, float(np.abs(self.directions).max()))
        bound = agent_observations(
            self.state_space.high[None],
            np.full_like(self.directions, dir_bound),
            self.observe_others,
            decl.replace(observation=decl.observed(cfg)),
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
        decl = self._team.sim.declaration
        self._string_keys = frozenset(f.name for f in decl.info_fields if f.kind == "str")
        self._reward_names = tuple(t.name for t in decl.reward_terms)
        _, self._gather, self._dir_slice = _agent_gather(
            cfg.n_robots, cfg.dim, self.observe_others, decl.observed(cfg), decl.agent_constants
        )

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
        obs, reward, terminated, truncated, info = self._team_step(flat)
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
        if len(actions) == len(self.agents):
            # The common case, in one array call: every agent once, each action well shaped.
            try:
                flat = np.array([actions[a] for a in self.agents], dtype=np.float64)
            except (KeyError, TypeError, ValueError):
                flat = None
            if flat is not None and flat.shape == self._team_shape:
                return flat.reshape(-1)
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
                flat[i] = as_action(actions[agent], self._action_shape)
            except (TypeError, ValueError) as exc:
                raise type(exc)(f"invalid action for agent {agent!r}: {exc}") from None
        return flat.reshape(-1)

    def _team_step(self, flat: np.ndarray):
        try:
            return self._team.step(flat)
        except ValueError:
            # the team checked finiteness in one go; name the agent
            bad = np.flatnonzero(~np.isfinite(flat.reshape(len(self.possible_agents), -1)).all(1))
            if bad.size == 0:
                raise
            agent = self.possible_agents[int(bad[0])]
            raise ValueError(
                f"invalid action for agent {agent!r}: action must be finite, got "
                f"{flat.reshape(len(self.possible_agents), -1)[bad[0]]}"
            ) from None

    def _per_agent(self, obs: np.ndarray, info: dict[str, Any]):
        self._state = obs
        # agent_observations for one copy, without its checks (obs is the team env's own)
        per = obs[self._gather]
        per[:, self._dir_slice] = self.directions
        observations = dict(zip(self.possible_agents, per, strict=True))
        # Numeric, the same keys at reset and step (what TorchRL's PettingZooWrapper needs:
        # it builds its info specs from the reset's infos and tensors from every value).
        info = {k: v for k, v in info.items() if k not in self._string_keys}
        for name in self._reward_names:
            info.setdefault(name, 0.0)
        infos = {a: info.copy() for a in self.possible_agents}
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


def parallel_env(**kwargs) -> CoTransportParallelEnv:
    """The parallel env (PettingZoo's ``parallel_env``); keywords as
    :class:`CoTransportParallelEnv`."""
    return CoTransportParallelEnv(**kwargs)


class raw_env(parallel_to_aec_wrapper):
    """The AEC env, unwrapped (PettingZoo's ``raw_env``): PettingZoo's
    ``parallel_to_aec_wrapper`` of :class:`CoTransportParallelEnv` (keywords as that class),
    checking each agent's action when that agent steps.

    ``parallel_to_aec_wrapper`` hands the stored actions to the parallel env only when the
    last agent of a cycle steps; a bad action stored by an earlier agent would then fail
    every later attempt to finish the cycle. Rejecting it at once keeps the cycle
    recoverable: the same agent can simply step again with a good action.
    """

    _parallel_class = CoTransportParallelEnv

    def __init__(self, **kwargs):
        super().__init__(self._parallel_class(**kwargs))

    def step(self, action) -> None:
        agent = self.agent_selection
        done = self.terminations.get(agent, False) or self.truncations.get(agent, False)
        if done and action is not None:
            # parallel_to_aec_wrapper would fail a bare assert here and leave the cycle broken.
            raise ValueError(
                f"agent {agent!r} is done (terminated or truncated): step it with None, "
                f"got {action!r}"
            )
        if not done:
            try:
                validate_action(action, self.action_space(agent).shape)
            except (TypeError, ValueError) as exc:
                raise type(exc)(f"invalid action for agent {agent!r}: {exc}") from None
        super().step(action)


def env(**kwargs) -> OrderEnforcingWrapper:
    """The AEC env (PettingZoo's ``env``): :class:`raw_env` in PettingZoo's
    ``OrderEnforcingWrapper``; keywords as :class:`CoTransportParallelEnv`."""
    return OrderEnforcingWrapper(raw_env(**kwargs))


CoTransportParallelEnv.__doc__ = _task.fill_docstring(CoTransportParallelEnv.__doc__)
