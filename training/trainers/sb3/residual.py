"""Residual RL on top of the QP baseline: ``action = clip(qp(obs) + scale * residual, -1, 1)``.

- :class:`ResidualActionWrapper` wraps a single Gymnasium env (usable on its own).
- :class:`ResidualVecEnv` wraps an SB3 ``VecEnv`` over the batched core; the base actions of
  all sub-envs come from one batched controller call.

The learned part starts at zero: :func:`zero_init_policy` zeroes the last layer of an SB3
policy's action mean, so at the start of training the deterministic policy *is* the baseline.
"""

from __future__ import annotations

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnvWrapper

from cotransport_env.config import check_positive
from training.policies import compose  # one definition for training and loading

__all__ = ["ResidualActionWrapper", "ResidualVecEnv", "zero_init_policy"]


def _check_scale(scale: float) -> float:
    return check_positive("residual scale", scale)


class ResidualActionWrapper(gym.Wrapper):
    """The agent's action is a residual on top of ``controller``'s action for the current
    observation. The action space is unchanged (``[-1, 1]^(N*dim)``, scaled by ``scale``)."""

    def __init__(self, env: gym.Env, controller, scale: float = 0.3):
        super().__init__(env)
        self.controller = controller
        self.scale = _check_scale(scale)
        self._obs = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        return obs, info

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        base, _ = self.controller.predict(self._obs)
        obs, reward, term, trunc, info = self.env.step(compose(base, action, self.scale))
        self._obs = obs
        return obs, reward, term, trunc, info


class ResidualVecEnv(VecEnvWrapper):
    """SB3 ``VecEnv`` wrapper: the batched counterpart of :class:`ResidualActionWrapper`."""

    def __init__(self, venv, controller, scale: float = 0.3):
        super().__init__(venv)
        self.controller = controller
        self.scale = _check_scale(scale)
        self._obs = None

    def reset(self):
        self._obs = self.venv.reset()
        return self._obs

    def step_async(self, actions):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        base, _ = self.controller.predict(self._obs)
        self.venv.step_async(compose(base, actions, self.scale))

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self._obs = obs  # after SB3-style autoreset: the next episode's first observation
        return obs, rewards, dones, infos


def zero_init_policy(model, log_std: float | None = None) -> None:
    """Make ``model``'s deterministic action exactly zero at the start (residual starts at the
    baseline), optionally with a smaller initial exploration noise ``exp(log_std)``."""
    import torch

    net = model.policy.action_net
    with torch.no_grad():
        net.weight.zero_()
        net.bias.zero_()
        if log_std is not None and hasattr(model.policy, "log_std"):
            model.policy.log_std.fill_(log_std)


def actor_parameters(model) -> list:
    """The parameters of ``model``'s actor (SB3 ``MlpPolicy``: the policy network, the action
    head and the log std), not the critic's."""
    policy = model.policy
    params = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
    if hasattr(policy, "log_std"):
        params.append(policy.log_std)
    return params


def freeze_actor(model, frozen: bool) -> None:
    """Stop (``frozen=True``) or restart the actor's updates; the critic keeps learning. With
    no gradient, SB3's Adam leaves a frozen parameter (and its moments) as they are."""
    for param in actor_parameters(model):
        param.requires_grad_(not frozen)


class CriticWarmup(BaseCallback):
    """The first ``steps`` SB3 timesteps (``critic_warmup_steps`` of the config, in env-steps,
    times the rows of a step) train the critic only: the actor (a residual's zero correction,
    so its base's actions) is frozen until the value function fits the returns, so the first
    policy updates follow advantages of a fitted critic. Rollouts are collected before each
    update, so the actor learns from the first update after the warm-up; a resumed run past it
    trains both at once."""

    def __init__(self, steps: int):
        super().__init__()
        self.steps = steps

    def _on_training_start(self) -> None:
        freeze_actor(self.model, self.model.num_timesteps < self.steps)

    def _on_rollout_end(self) -> None:
        if self.model.num_timesteps >= self.steps:
            freeze_actor(self.model, False)

    def _on_step(self) -> bool:
        return True


def clamp_log_std(model, floor: float) -> None:
    """Clamp ``model.policy.log_std`` (SB3's state-independent log standard deviation, one
    per action entry) to at least ``floor``, in place."""
    import torch

    with torch.no_grad():
        model.policy.log_std.clamp_(min=float(floor))


class LogStdFloor(BaseCallback):
    """``log_std_min`` of the config: the policy's log standard deviation is clamped to at least
    ``floor`` (:func:`clamp_log_std`) when training starts and before every rollout, so every
    rollout explores with a standard deviation of at least ``exp(floor)`` (a projected gradient
    step: the update itself is SB3's). The trainer clamps once more before it saves the final
    model, finished or interrupted (an interrupted run never reaches ``on_training_end``). Against
    a policy whose noise shrinks until one clipped step moves its mean by many standard
    deviations (MAPPO's collapses at long budgets, docs/guide/training.md)."""

    def __init__(self, floor: float):
        super().__init__()
        self.floor = float(floor)

    def _clamp(self) -> None:
        clamp_log_std(self.model, self.floor)

    def _on_training_start(self) -> None:
        self._clamp()

    def _on_rollout_start(self) -> None:
        self._clamp()

    def _on_step(self) -> bool:
        return True
