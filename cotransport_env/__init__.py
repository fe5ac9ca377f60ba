"""cotransport_env: Gymnasium and PettingZoo environments for cooperative object transport.

Importing the package registers ``CoTransport-v0`` with Gymnasium.
"""

from gymnasium.envs.registration import register, registry

from cotransport_env import cotransport_v0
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
from cotransport_env.config import TransportConfig
from cotransport_env.gym_env import CoTransportEnv
from cotransport_env.parallel_env import (
    AgentObsLayout,
    CoTransportParallelEnv,
    agent_observations,
    env,
    parallel_env,
    raw_env,
)
from cotransport_env.sim import ObsLayout, TransportSim

__version__ = "0.1.0"

__all__ = [
    "COMMANDS",
    "AgentObsLayout",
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
    "env",
    "parallel_env",
    "raw_env",
]

if "CoTransport-v0" not in registry:
    register(
        id="CoTransport-v0",
        entry_point="cotransport_env.gym_env:CoTransportEnv",
        vector_entry_point="cotransport_env.vector_env:CoTransportVectorEnv",
    )
