"""cotransport_env: Gymnasium and PettingZoo environments for cooperative object transport.

Importing the package registers ``CoTransport-v1`` (and the previous ``CoTransport-v0``,
kept for reproducing old results) with Gymnasium.
"""

from gymnasium.envs.registration import register, registry

from cotransport_env import cotransport_v0, cotransport_v1
from cotransport_env.commands import (
    COMMANDS,
    CircleCommand,
    CommandBounds,
    ConstantCommand,
    LissajousCommand,
    PaperCommand,
    RandomSmoothCommand,
    VelocityCommand,
)
from cotransport_env.compiled import BackendFallbackWarning
from cotransport_env.config import ENV_ID, V0_OVERRIDES, TransportConfig
from cotransport_env.gym_env import CoTransportEnv
from cotransport_env.pettingzoo_env import (
    CoTransportParallelEnv,
    agent_observations,
    env,
    parallel_env,
    raw_env,
)
from cotransport_env.sim import TransportSim
from cotransport_env.task import TERMINATION_REASONS, AgentObsLayout, ObsLayout

__version__ = "0.7.0"

__all__ = [
    "COMMANDS",
    "ENV_ID",
    "TERMINATION_REASONS",
    "AgentObsLayout",
    "BackendFallbackWarning",
    "CircleCommand",
    "CoTransportEnv",
    "CoTransportParallelEnv",
    "CommandBounds",
    "ConstantCommand",
    "LissajousCommand",
    "ObsLayout",
    "PaperCommand",
    "RandomSmoothCommand",
    "TransportConfig",
    "TransportSim",
    "VelocityCommand",
    "agent_observations",
    "cotransport_v0",
    "cotransport_v1",
    "env",
    "parallel_env",
    "raw_env",
]

for _id, _kwargs in ((ENV_ID, {}), ("CoTransport-v0", V0_OVERRIDES)):
    if _id not in registry:
        register(
            id=_id,
            entry_point="cotransport_env.gym_env:CoTransportEnv",
            vector_entry_point="cotransport_env.vector_env:CoTransportVectorEnv",
            kwargs=dict(_kwargs),
        )
