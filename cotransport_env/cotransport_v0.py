"""The previous PettingZoo version, kept so that v0 results can be reproduced: v1's env with
``tracking_tolerance=0`` (v0's lost-contact rule: every step without contact counts). Use
:mod:`cotransport_env.cotransport_v1` for new work; see the Version History of
:class:`~cotransport_env.pettingzoo_env.CoTransportParallelEnv`."""

import warnings

from pettingzoo.utils import OrderEnforcingWrapper

from cotransport_env import pettingzoo_env
from cotransport_env.config import V0_OVERRIDES

__all__ = ["env", "parallel_env", "raw_env"]


def _v0(kwargs: dict) -> dict:
    warnings.warn(
        "cotransport_v0 is out of date (its lost-contact rule ends episodes that track well); "
        "use cotransport_v1",
        UserWarning,
        stacklevel=4,
    )
    if kwargs.get("config") is not None:
        raise TypeError(
            "cotransport_v0 takes keywords only; for a config object use cotransport_v1 with "
            "config=TransportConfig(..., tracking_tolerance=0.0)"
        )
    return {**V0_OVERRIDES, **kwargs}


class ParallelEnvV0(pettingzoo_env.CoTransportParallelEnv):
    """v0's parallel env (see the module docstring)."""

    metadata = {**pettingzoo_env.CoTransportParallelEnv.metadata, "name": "cotransport_v0"}

    def __init__(self, **kwargs):
        super().__init__(**_v0(kwargs))


def parallel_env(**kwargs) -> ParallelEnvV0:
    """v0's parallel env (see the module docstring)."""
    return ParallelEnvV0(**kwargs)


class raw_env(pettingzoo_env.raw_env):
    """v0's AEC env, unwrapped (see the module docstring)."""

    _parallel_class = ParallelEnvV0


def env(**kwargs) -> OrderEnforcingWrapper:
    """v0's AEC env (see the module docstring)."""
    return OrderEnforcingWrapper(raw_env(**kwargs))
