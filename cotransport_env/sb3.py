"""Stable-Baselines3 ``VecEnv`` adapters over the batched core (import needs SB3 installed).

- :class:`CoTransportSB3VecEnv`: ``CoTransport-v1`` copies as one SB3 ``VecEnv``.
- :class:`CoTransportMultiAgentSB3VecEnv`: the PettingZoo env's agents of ``K`` copies flattened
  into a batch of ``K * N`` for parameter-sharing PPO (row ``k * N + i`` is robot ``i`` of copy
  ``k``); with ``global_state=True`` each row also carries the PettingZoo ``state()`` (the
  centralised critic's input of ``training.mappo``).

Why our own adapters rather than SuperSuit's: with SuperSuit 3.11 and SB3 2.9, ``PPO(seed=...)``
crashes (its vector env has no ``seed``), and truncations reach SB3 without
``TimeLimit.truncated``, so time-limit ends are not bootstrapped. Both adapters set
``terminal_observation`` and ``TimeLimit.truncated`` in the infos of ended sub-envs, implement
``seed()`` through SB3's reset-time seeding, and step all copies in one batched call.

The copies share one simulator, so ``get_attr``/``set_attr``/``env_method`` act on the batched
env (:attr:`vector_env`) and return one entry per requested index.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from cotransport_env.config import TransportConfig
from cotransport_env.vector_env import CoTransportVectorEnv

__all__ = ["CoTransportMultiAgentSB3VecEnv", "CoTransportSB3VecEnv"]


class _BatchedSB3VecEnv(VecEnv):
    """Shared machinery: a SAME_STEP :class:`CoTransportVectorEnv` of ``copies`` sub-envs."""

    def __init__(self, copies: int, config: TransportConfig | None, kwargs: dict, batch: int):
        self.vector_env = CoTransportVectorEnv(
            num_envs=copies, config=config, autoreset_mode=AutoresetMode.SAME_STEP, **kwargs
        )
        self.config = self.vector_env.config
        self.copies = copies
        self.render_mode = None
        self._actions: np.ndarray | None = None
        obs_space, act_space = self._spaces()
        super().__init__(batch, obs_space, act_space)

    # -- to be provided by subclasses
    def _spaces(self) -> tuple[spaces.Box, spaces.Box]:
        raise NotImplementedError

    def _to_batch_obs(self, global_obs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _to_copy_actions(self, actions: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _per_copy_to_batch(self, values: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    # -- SB3 VecEnv API
    def reset(self):
        # SB3's seed(s) asks for seeds s + row at the next reset; copy k gets s + k, as in the
        # vector env (for the single-agent adapter that is the same thing).
        first = self._seeds[0]
        seed = None if first is None else [int(first) + k for k in range(self.copies)]
        obs, _ = self.vector_env.reset(seed=seed)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._to_batch_obs(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        copy_actions = self._to_copy_actions(self._actions)
        self._actions = None
        obs, rew, term, trunc, info = self.vector_env.step(copy_actions)
        ended = term | trunc
        batch_obs = self._to_batch_obs(obs)
        dones = self._per_copy_to_batch(ended)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if ended.any():
            final = np.stack(list(info["final_obs"][ended]))
            final_batch = self._to_batch_obs(final)
            codes = info["final_info"]["termination_code"]
            names = ("", *self.vector_env.sim.declaration.reasons)
            per = self.num_envs // self.copies
            for j, k in enumerate(np.flatnonzero(ended)):
                time_limit = bool(trunc[k] and not term[k])
                for i in range(per):
                    infos[k * per + i] = {
                        "terminal_observation": final_batch[j * per + i],
                        "TimeLimit.truncated": time_limit,
                        "termination_reason": names[int(codes[k])],
                    }
        return batch_obs, self._per_copy_to_batch(rew), dones, infos

    def close(self) -> None:
        self.vector_env.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        if attr_name == "render_mode":
            value = self.render_mode
        else:
            value = getattr(self.vector_env, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self.vector_env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        method = getattr(self.vector_env, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


class CoTransportSB3VecEnv(_BatchedSB3VecEnv):
    """``num_envs`` copies of ``CoTransport-v1`` as a Stable-Baselines3 ``VecEnv``.

    >>> from stable_baselines3 import PPO
    >>> from cotransport_env.sb3 import CoTransportSB3VecEnv
    >>> venv = CoTransportSB3VecEnv(num_envs=4, command="circle")
    >>> model = PPO("MlpPolicy", venv, n_steps=16, batch_size=64, seed=0).learn(64)
    >>> model.num_timesteps
    64
    """

    def __init__(self, num_envs: int = 1, config: TransportConfig | None = None, **kwargs):
        super().__init__(num_envs, config, kwargs, batch=num_envs)

    def _spaces(self):
        return self.vector_env.single_observation_space, self.vector_env.single_action_space

    def _to_batch_obs(self, global_obs):
        return global_obs

    def _to_copy_actions(self, actions):
        return actions

    def _per_copy_to_batch(self, values):
        return values


class CoTransportMultiAgentSB3VecEnv(_BatchedSB3VecEnv):
    """The PettingZoo env's agents, ``num_copies`` copies, flattened into one SB3 ``VecEnv``.

    Batch row ``k * N + i`` is robot ``i`` of copy ``k``: its observation is the per-agent
    observation of :mod:`cotransport_env.pettingzoo_env` (``observe_others`` as there), its action
    that robot's normalised velocity, its reward the shared team reward, and all agents of a
    copy end together. One policy trained on it is the parameter-sharing policy.

    ``global_state=True`` appends the copy's global state (the PettingZoo ``state()``, i.e. the
    single-agent observation) to every row: ``concat(agent_obs, state)``, of size
    :attr:`agent_obs_size` + :attr:`state_size`, for a centralised critic (MAPPO,
    ``training.mappo``) whose actor reads only the first :attr:`agent_obs_size` entries.
    The ``terminal_observation`` of ended rows has the same layout.

    >>> venv = CoTransportMultiAgentSB3VecEnv(num_copies=2, global_state=True)
    >>> venv.num_envs, venv.agent_obs_size, venv.state_size, venv.observation_space.shape
    (6, 12, 14, (26,))
    """

    def __init__(
        self,
        num_copies: int = 1,
        config: TransportConfig | None = None,
        observe_others: bool = False,
        backend: str | None = None,
        global_state: bool = False,
        **kwargs,
    ):
        from cotransport_env.pettingzoo_env import CoTransportParallelEnv, agent_observations

        self._agent_observations, self._parallel_class = agent_observations, CoTransportParallelEnv
        self.observe_others = bool(observe_others)
        self.global_state = bool(global_state)
        cfg = TransportConfig.resolve(config, kwargs)
        self._n_agents = cfg.n_robots
        super().__init__(num_copies, cfg, {"backend": backend}, batch=num_copies * cfg.n_robots)

    def _spaces(self):
        # numpy: the probe only reads its spaces, nothing to compile
        probe = self._parallel_class(
            config=self.config, observe_others=self.observe_others, backend="numpy"
        )
        agent = probe.possible_agents[0]
        obs_space, state_space = probe.observation_space(agent), probe.state_space
        self.agent_obs_size = int(obs_space.shape[0])
        self.state_size = int(state_space.shape[0]) if self.global_state else 0
        if self.global_state:
            obs_space = spaces.Box(
                np.concatenate([obs_space.low, state_space.low]),
                np.concatenate([obs_space.high, state_space.high]),
                dtype=obs_space.dtype,
            )
        return obs_space, probe.action_space(agent)

    def _to_batch_obs(self, global_obs):
        per_agent = self._agent_observations(
            global_obs, self.config, observe_others=self.observe_others
        )
        if not self.global_state:
            return per_agent.reshape(-1, per_agent.shape[-1])
        # Two block writes into one new array: no concatenate of N copies of the state.
        rows = np.empty((*per_agent.shape[:2], self.agent_obs_size + self.state_size))
        rows[..., : self.agent_obs_size] = per_agent
        rows[..., self.agent_obs_size :] = global_obs[:, None, :]
        return rows.reshape(-1, rows.shape[-1])

    def _to_copy_actions(self, actions):
        actions = np.asarray(actions)
        # Exactly one action row per (copy, robot) row: any other array with the right number
        # of elements would be silently reshaped into other robots' actions.
        expected = (self.num_envs, *self.action_space.shape)
        if actions.shape != expected:
            raise ValueError(
                f"actions must have shape {expected} (copies x robots, dim), got {actions.shape}"
            )
        return actions.reshape(self.copies, -1)

    def _per_copy_to_batch(self, values):
        return np.repeat(values, self._n_agents)
