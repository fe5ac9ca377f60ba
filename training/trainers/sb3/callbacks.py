"""Callbacks of the SB3 trainer that act on the training env rather than on the policy."""

from __future__ import annotations

from stable_baselines3.common.callbacks import BaseCallback

__all__ = ["FreezeNormalization"]


class FreezeNormalization(BaseCallback):
    """``normalization_freeze_steps`` of the config: the training env's ``VecNormalize``
    statistics (the observations' running mean and variance, the returns' variance) are
    updated by the first reset and by a vector step only while the SB3 timesteps taken, that
    step's included, stay below ``steps`` (the trainer passes the config's env-steps times the
    rows of an env-step). From then on they are fixed, so a policy that fine-tunes late in a
    run sees inputs that no longer shift under it. The flag is set in ``_on_step`` of the
    vector step before (SB3 calls it after each step); the trainer calls :meth:`apply` before
    ``learn`` too, so a run resumed past the point is frozen before SB3's first reset, and
    registers this callback before its checkpoints, so a checkpoint saved at the point holds
    the flag. Exported runs hold the frozen statistics, as they hold whatever statistics they
    trained with."""

    def __init__(self, normalize, steps: int):
        super().__init__()
        self.normalize, self.steps = normalize, steps

    def apply(self, num_timesteps: int) -> None:
        """Freeze the statistics if the next vector step would reach ``steps``."""
        if num_timesteps + self.normalize.num_envs >= self.steps:
            self.normalize.training = False

    def _on_step(self) -> bool:
        self.apply(self.model.num_timesteps)
        return True
