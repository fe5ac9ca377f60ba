"""The cooperative-transport task for BenchMARL (needs the ``benchmarl`` extra).

:class:`CoTransportTask` is a BenchMARL ``TaskClass`` whose ``get_env_fun`` returns the
native batched :class:`~cotransport_env.torchrl.CoTransportTorchRLEnv` (``batch_size=[K]``):
BenchMARL uses it as it is, with no ``SerialEnv``/``ParallelEnv`` loop over sub-envs. One
agent group, ``"robots"`` (agents ``robot_0 .. robot_{N-1}``), with per-agent observation,
action and reward (the team reward for every robot); ``done``/``terminated``/``truncated`` at
the root, which BenchMARL's algorithms expand to the group (as for VMAS); the global ``state``
(the single-agent observation) for centralised critics (MAPPO's, MASAC's). Continuous actions
only. Episodes last ``episode_steps`` (``max_steps``).

The task config is every :class:`~cotransport_env.config.TransportConfig` keyword plus
``observe_others``, ``backend`` and ``reward_scale`` (the learner's reward is the env's
times this, a ``RewardScaling`` transform; BenchMARL normalises neither rewards nor
advantages, and the termination penalty is hundreds of times a step's reward); its defaults ship as ``conf/transport.yaml`` beside this
module (:data:`CONFIG_PATH`)::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig
    from cotransport_env.benchmarl import CoTransportTaskEnum

    task = CoTransportTaskEnum.TRANSPORT.get_task()  # the YAML defaults
    task = CoTransportTaskEnum.TRANSPORT.get_task({"scenario": "hard"})  # or your own
    Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(), seed=0,
               model_config=MlpConfig.get_from_yaml(), critic_model_config=MlpConfig.get_from_yaml(),
               config=ExperimentConfig.get_from_yaml()).run()

A config is checked when the task is made (``TypeError`` for an unknown key, ``ValueError``
for a bad value), not when BenchMARL first builds an env.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

from benchmarl.environments.common import Task, TaskClass
from benchmarl.utils import _read_yaml_config
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase

from cotransport_env.config import TransportConfig
from cotransport_env.torchrl import GROUP, CoTransportTorchRLEnv

__all__ = ["CONFIG_PATH", "ENV_NAME", "CoTransportTask", "CoTransportTaskEnum", "task_config"]

#: The environment name (BenchMARL's ``env_name``).
ENV_NAME = "cotransport"
#: The shipped task config: every keyword at its default.
CONFIG_PATH = Path(__file__).parent / "conf" / "transport.yaml"
_EXTRA_KEYS = ("observe_others", "backend", "reward_scale")


def _plain(value):
    # OmegaConf/hydra containers and YAML lists -> plain Python (tuples for sequences).
    if hasattr(value, "items"):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple) or type(value).__name__ == "ListConfig":
        return tuple(_plain(v) for v in value)
    return value


def _split(config: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(TransportConfig keywords, env keywords), the command record turned into a command."""
    from cotransport_env.commands import VelocityCommand

    if not hasattr(config, "items"):
        raise TypeError(f"the task config must be a mapping, got {type(config).__name__}")
    config = _plain(config)
    extra = {k: config.pop(k) for k in _EXTRA_KEYS if k in config}
    if isinstance(config.get("command"), dict):
        config["command"] = VelocityCommand.from_record(config["command"])
    return config, extra


def task_config(config: dict[str, Any]) -> tuple[TransportConfig, dict[str, Any]]:
    """The ``TransportConfig`` and the env keywords (``observe_others``, ``backend``) of a
    task config; ``TypeError`` names an unknown key, ``ValueError`` a bad value."""
    kwargs, extra = _split(config)
    cfg = TransportConfig.from_kwargs(**kwargs)
    observe = extra.get("observe_others", False)
    if not isinstance(observe, bool):
        raise TypeError(f"observe_others must be a bool, got {observe!r}")
    backend = extra.get("backend")
    if backend not in (None, "numba", "numpy"):
        raise ValueError(f"backend must be 'numba', 'numpy' or null, got {backend!r}")
    scale = extra.get("reward_scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not 0 < scale < math.inf:
        raise ValueError(f"reward_scale must be a finite number > 0, got {scale!r}")
    return cfg, extra


class CoTransportTask(TaskClass):
    """BenchMARL's task class for the transport task (module docstring)."""

    def __init__(self, name: str, config: dict[str, Any] | None):
        super().__init__(name, config)
        # Checked now (and the env would refuse the same things later).
        self.transport_config, self.env_kwargs = task_config(self.config)

    @classmethod
    def from_config(
        cls,
        config: TransportConfig,
        observe_others: bool = False,
        backend: str | None = None,
        reward_scale: float = 1.0,
    ) -> CoTransportTask:
        """The task on an existing ``TransportConfig`` (its ``config`` attribute holds the
        config's record, ``TransportConfig.to_record()``, plus the env keywords)."""
        if not isinstance(config, TransportConfig):
            raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
        task = cls.__new__(cls)
        TaskClass.__init__(
            task,
            "transport",
            {
                # the config's fields (to_record adds derived keys, n_substeps, that the
                # task's own constructor refuses)
                **{k: v for k, v in config.to_record().items() if k in config.field_names()},
                "observe_others": observe_others,
                "backend": backend,
                "reward_scale": reward_scale,
            },
        )
        task.transport_config = config
        extra = {"observe_others": observe_others, "backend": backend, "reward_scale": reward_scale}
        _, task.env_kwargs = task_config(extra)
        return task

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device):
        if not continuous_actions:
            raise ValueError(
                "the transport task has continuous actions only (robot velocities); use an "
                "algorithm with continuous actions (e.g. MAPPO, IPPO, MASAC)"
            )
        config = copy.deepcopy(self.transport_config)
        kwargs = {k: v for k, v in self.env_kwargs.items() if k != "reward_scale"}

        def make_env() -> CoTransportTorchRLEnv:
            env = CoTransportTorchRLEnv(num_envs, config=config, device=device, **kwargs)
            if seed is not None:
                env.set_seed(seed)  # sub-env k gets seed + k at the first reset
            return env

        return make_env

    def get_env_transforms(self, env: EnvBase) -> list:
        """A ``RewardScaling`` of the robots' reward by ``reward_scale`` when it is not 1
        (what the learner sees; the env's own reward, and every evaluation through our
        envs, stay unscaled)."""
        scale = float(self.env_kwargs.get("reward_scale", 1.0))
        if scale == 1.0:
            return []
        from torchrl.envs import RewardScaling

        return [RewardScaling(loc=0.0, scale=scale, in_keys=[(GROUP, "reward")])]

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return self.transport_config.episode_steps

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return {GROUP: [f"robot_{i}" for i in range(self.transport_config.n_robots)]}

    def observation_spec(self, env: EnvBase) -> Composite:
        spec = env.full_observation_spec_unbatched
        return Composite({GROUP: spec[GROUP].clone()})

    def info_spec(self, env: EnvBase) -> Composite | None:
        return None  # the env's info is team-wide (at the root), not per agent

    def state_spec(self, env: EnvBase) -> Composite | None:
        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    @staticmethod
    def env_name() -> str:
        return ENV_NAME

    @staticmethod
    def log_info(batch: TensorDictBase) -> dict[str, float]:
        err = batch.get(("next", "info", "tracking_error"), None)
        return {} if err is None else {"tracking_error": float(err.float().mean())}


class CoTransportTaskEnum(Task):
    """BenchMARL's enum of this environment's tasks: ``TRANSPORT`` (config :data:`CONFIG_PATH`)."""

    TRANSPORT = None

    @staticmethod
    def associated_class():
        return CoTransportTask

    def get_from_yaml(self, path: str | None = None) -> CoTransportTask:
        """The task with the shipped config (or the YAML file at ``path``)."""
        config = _read_yaml_config(str(CONFIG_PATH if path is None else path))
        return self.get_task(config=config)
