"""Short training episodes for a share of the copies (``train_ppo`` hyperparameters
``short_episode_copies`` and ``short_episode_seconds``): the last ``copies`` of the run's
``n_envs`` training copies play episodes of ``seconds`` instead of the config's
``episode_seconds``; everything else about them (starts, commands, dynamics, reward) is the run's
env config. The training-time evaluations and every suite play the config's own episodes.

Why: the tuned QP's error on the nominal task is almost all in the first few control steps (it
settles within about 3 steps, 0.15 s), and PPO single's gap to it was there too: a 20 s episode
has one start in 400 steps, so the policy sees few of the states it must get right first. With
half the copies at 2 s, the starts are about 5.5x as frequent and the long copies still train the
steady state. Measured (seed 0, nominal, ``training/configs/single_short.json``): see
docs/guide/benchmark.md.

A time limit is not observed and SB3 bootstraps a truncated episode from its terminal
observation (``TimeLimit.truncated``), so a short episode teaches the same values as a long one;
only the share of start states changes.

Why our own :class:`ConcatVecEnv`: stable-baselines3 has no VecEnv made of other VecEnvs (its
``DummyVecEnv`` and ``SubprocVecEnv`` hold single envs), and the copies of one
:class:`cotransport_env.sb3.CoTransportSB3VecEnv` share one config.
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

__all__ = ["ConcatVecEnv", "short_episode_venv"]


class ConcatVecEnv(VecEnv):
    """Several VecEnvs with equal spaces as one: rows ``[0, n_0)`` are the first part's, the
    next ``n_1`` the second's, and so on. ``seed(s)`` gives row ``r`` the seed ``s + r``, what
    one VecEnv of all the rows would (SB3's rule)."""

    def __init__(self, parts: list[VecEnv]):
        if not parts:
            raise ValueError("ConcatVecEnv needs at least one VecEnv")
        first = parts[0]
        for k, part in enumerate(parts[1:], 1):
            if (part.observation_space, part.action_space) != (
                first.observation_space,
                first.action_space,
            ):
                raise ValueError(
                    f"part {k}'s observation and action spaces (shapes "
                    f"{part.observation_space.shape}, {part.action_space.shape}) differ from "
                    f"part 0's ({first.observation_space.shape}, {first.action_space.shape})"
                )
        self.parts = list(parts)
        self.sizes = [p.num_envs for p in self.parts]
        self._starts = np.cumsum([0, *self.sizes])
        super().__init__(int(self._starts[-1]), first.observation_space, first.action_space)

    def seed(self, seed: int | None = None):
        for part, start in zip(self.parts, self._starts[:-1], strict=True):
            part.seed(None if seed is None else int(seed) + int(start))
        return [None if seed is None else int(seed) + r for r in range(self.num_envs)]

    def reset(self):
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return np.concatenate([p.reset() for p in self.parts])

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        for part, a, b in zip(self.parts, self._starts[:-1], self._starts[1:], strict=True):
            part.step_async(actions[a:b])

    def step_wait(self):
        outs = [p.step_wait() for p in self.parts]
        obs = np.concatenate([o[0] for o in outs])
        rewards = np.concatenate([o[1] for o in outs])
        dones = np.concatenate([o[2] for o in outs])
        return obs, rewards, dones, [info for o in outs for info in o[3]]

    def close(self) -> None:
        for p in self.parts:
            p.close()

    def _by_part(self, indices):
        rows = self._get_indices(indices)
        for part, a, b in zip(self.parts, self._starts[:-1], self._starts[1:], strict=True):
            own = [int(r) - int(a) for r in rows if a <= r < b]
            if own:
                yield part, own

    def get_attr(self, attr_name: str, indices=None) -> list:
        return [v for part, own in self._by_part(indices) for v in part.get_attr(attr_name, own)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        for part, own in self._by_part(indices):
            part.set_attr(attr_name, value, own)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        return [
            v
            for part, own in self._by_part(indices)
            for v in part.env_method(method_name, *method_args, indices=own, **method_kwargs)
        ]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [
            v
            for part, own in self._by_part(indices)
            for v in part.env_is_wrapped(wrapper_class, own)
        ]


def short_episode_venv(config, n_envs: int, copies: int, seconds: float, make=None) -> ConcatVecEnv:
    """``n_envs - copies`` copies of ``config`` then ``copies`` of it with ``episode_seconds =
    seconds``, as one SB3 VecEnv (arguments checked by ``train_ppo``). ``make(copies, config)``
    builds one part (default :class:`cotransport_env.sb3.CoTransportSB3VecEnv`; the per-agent
    modes pass the multi-agent adapter, whose rows are the copies' robots)."""
    if make is None:
        from cotransport_env.sb3 import CoTransportSB3VecEnv

        def make(k, cfg):
            return CoTransportSB3VecEnv(num_envs=k, config=cfg)

    short = config.replace(episode_seconds=float(seconds))
    return ConcatVecEnv([make(n_envs - copies, config), make(copies, short)])
