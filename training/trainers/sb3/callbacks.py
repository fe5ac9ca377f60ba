"""Callbacks of the SB3 trainer that act on the training env rather than on the policy."""

from __future__ import annotations

from stable_baselines3.common.callbacks import BaseCallback

__all__ = ["FreezeNormalization"]


class FreezeNormalization(BaseCallback):
    """``normalization_freeze_steps`` of the config: the training env's ``VecNormalize``
    statistics (the observations' running mean and variance, the returns' variance) are
    updated by a vector step only while the env-steps taken, that step's included, stay below
    ``steps`` (SB3 timesteps: the config's env-steps times the rows of a step). From then on
    they are fixed, so a policy that fine-tunes late in a run sees inputs that no longer shift
    under it. Before a vector step runs, SB3 calls ``_on_step`` for the one before it, which
    is where the flag is set; a resumed run past the point starts frozen. Exported runs hold
    the frozen statistics, as they hold whatever statistics they trained with."""

    def __init__(self, normalize, steps: int):
        super().__init__()
        self.normalize, self.steps = normalize, steps

    def _freeze_if_due(self) -> None:
        if self.model.num_timesteps + self.normalize.num_envs >= self.steps:
            self.normalize.training = False

    def _on_training_start(self) -> None:
        self._freeze_if_due()

    def _on_step(self) -> bool:
        self._freeze_if_due()
        return True
