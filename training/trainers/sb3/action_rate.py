"""The action-rate penalty of ``train_ppo`` (hyperparameter ``action_rate_penalty``): a term of
the training reward only, ``-w * mean_j (a_j(t) - a_j(t - 1))^2`` over the components of the
normalised action as the env applies it (clipped to ``[-1, 1]``), with ``a(-1) = 0`` at each
episode's start, the value the env's last-action observation holds there.

Why: PPO single's deterministic policy learns a period-2 cycle on the nominal task. Its
commands swing by about 2.7 m/s per robot from one control step to the next in the steady
state (the shipped row's mean; the tuned QP's change by about 0.01 m/s; ``training.compare``'s
``steady |Δv_i| per step`` column),
which the object's contact springs average out and the tracking reward does not see. The
env's reward and its episodes are unchanged (``CoTransport-v1``): the term is added between
the env and the learner, and the training-time evaluations score the env's own reward.

The penalty reads the previous action, so the policy must observe it: the run's env config
needs ``observe_last_actions >= 1`` (``train_ppo`` refuses it otherwise). Without that option
(one run, seed 0, weight 0.01 on nominal) training was about 3x slower to 2M env-steps.
Measured with it, and its tracking cost: docs/guide/training.md.
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper


class ActionRateVecEnv(VecEnvWrapper):
    """Adds ``-weight * mean((clip(a(t)) - clip(a(t - 1)))^2)`` to each row's reward of a
    single-agent VecEnv whose rows are whole copies (one action row moves all robots); the
    previous action of a row is zero after its episode ended (SB3's VecEnvs reset a row
    in the step that ends it) and after :meth:`reset`."""

    def __init__(self, venv, weight: float):
        super().__init__(venv)
        self.weight = float(weight)
        low, high = venv.action_space.low, venv.action_space.high
        self._low, self._high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        self._previous = np.zeros((venv.num_envs, venv.action_space.shape[0]))
        self._actions: np.ndarray | None = None

    def reset(self):
        self._previous[:] = 0.0
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.clip(np.asarray(actions, dtype=np.float64), self._low, self._high)
        self.venv.step_async(actions)

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        actions, self._actions = self._actions, None
        if actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        penalty = self.weight * np.mean((actions - self._previous) ** 2, axis=1)
        self._previous = np.where(np.asarray(dones)[:, None], 0.0, actions)
        return obs, (rewards - penalty).astype(rewards.dtype), dones, infos
