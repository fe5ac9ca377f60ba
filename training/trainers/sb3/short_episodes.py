"""Short training episodes for a share of the copies (``train_ppo`` hyperparameters
``short_episode_copies`` and ``short_episode_seconds``): the last ``copies`` of the run's
``n_envs`` training copies play episodes of ``seconds`` instead of the config's
``episode_seconds``; everything else about them (starts, commands, dynamics, reward terms) is
the run's env config. The training-time evaluations and every suite play the config's own
episodes. Not available where robots fail (``robot_failure``): the failing step is drawn over
the episode's length and the observation bounds grow with it, so a short copy would be a
different task.

Why: the tuned QP's error on the nominal task is almost all in the first few control steps (it
settles within about 3 steps, 0.15 s), and PPO single's gap to it was there too: a 20 s episode
has one start in 400 steps, so the policy sees few of the states it must get right first. With
half the copies at 2 s, the starts are about 5.5x as frequent and the long copies still train the
steady state. Measured (seed 0, nominal, ``training/configs/single_short.json``): see
docs/guide/benchmark.md.

A time limit is not observed and SB3 bootstraps a truncated episode from its terminal
observation (``TimeLimit.truncated``), so where nothing is lost a short episode teaches the
values of a long one. Losing the object is cheaper in a short copy: the termination term charges
the steps left in the episode (``cotransport_env.task``), at most ``seconds / control_dt`` of
them there.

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
    next ``n_1`` the second's, and so on. ``copies`` (default: each part's rows) is the number
    of seeded copies of each part: ``seed(s)`` seeds part ``j`` with ``s`` plus the copies
    before it, so copy ``k`` of the whole gets ``s + k``, what one VecEnv of all the copies
    would (SB3's rule; in the per-agent adapters a copy is several rows, its robots)."""

    def __init__(self, parts: list[VecEnv], copies: list[int] | None = None):
        if not parts:
            raise ValueError("ConcatVecEnv needs at least one VecEnv")
        first = parts[0]
        for k, part in enumerate(parts[1:], 1):
            if (part.observation_space, part.action_space) != (
                first.observation_space,
                first.action_space,
            ):
                shapes = [(p.observation_space.shape, p.action_space.shape) for p in (part, first)]
                raise ValueError(
                    f"part {k}'s observation and action spaces (shapes {shapes[0]}) differ from "
                    f"part 0's (shapes {shapes[1]}"
                    + (", equal shapes with other bounds" if shapes[0] == shapes[1] else "")
                    + "): the parts must have equal spaces, bounds included"
                )
        self.parts = list(parts)
        self.sizes = [p.num_envs for p in self.parts]
        if copies is None:
            copies = list(self.sizes)
        if len(copies) != len(self.parts) or any(
            isinstance(c, bool) or not isinstance(c, int) or c < 1 or n % c
            for c, n in zip(copies, self.sizes, strict=False)
        ):
            raise ValueError(
                f"copies must be one positive integer per part dividing its rows {self.sizes}, "
                f"got {copies!r}"
            )
        self.copies = list(copies)
        self._starts = np.cumsum([0, *self.sizes])
        super().__init__(int(self._starts[-1]), first.observation_space, first.action_space)

    def seed(self, seed: int | None = None):
        out, before = [], 0
        for part, copies in zip(self.parts, self.copies, strict=True):
            out += part.seed(None if seed is None else int(seed) + before)
            before += copies
        return out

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

    def _rows(self, indices):
        """``(part, its row)`` for each requested row, in the order asked; a negative index
        counts from the end (as a list's), one outside the rows is an ``IndexError``."""
        for r in self._get_indices(indices):
            row = int(r) + self.num_envs if int(r) < 0 else int(r)
            if not 0 <= row < self.num_envs:
                raise IndexError(f"row {r} is outside the {self.num_envs} rows")
            j = int(np.searchsorted(self._starts, row, side="right")) - 1
            yield self.parts[j], row - int(self._starts[j])

    def get_attr(self, attr_name: str, indices=None) -> list:
        return [part.get_attr(attr_name, [own])[0] for part, own in self._rows(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        for part, own in self._rows(indices):
            part.set_attr(attr_name, value, [own])

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        return [
            part.env_method(method_name, *method_args, indices=[own], **method_kwargs)[0]
            for part, own in self._rows(indices)
        ]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [part.env_is_wrapped(wrapper_class, [own])[0] for part, own in self._rows(indices)]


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
    return ConcatVecEnv([make(n_envs - copies, config), make(copies, short)],
                        copies=[n_envs - copies, copies])  # fmt: skip
