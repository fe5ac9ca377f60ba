"""The versioned PettingZoo module, as PettingZoo/MPE2 name theirs: ``cotransport_v1.env()``
(AEC, wrapped), ``cotransport_v1.raw_env`` (AEC, unwrapped), ``cotransport_v1.parallel_env()``.
A new version gets a new module."""

from cotransport_env.pettingzoo_env import env, parallel_env, raw_env

__all__ = ["env", "parallel_env", "raw_env"]
