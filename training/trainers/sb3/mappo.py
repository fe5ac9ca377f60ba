"""MAPPO: shared decentralised actors with a centralised critic, on stable-baselines3's PPO.

``train_ppo --mode mappo`` trains one actor shared by all robots that sees only its own
agent observation (the PettingZoo observation, exactly as in ``--mode multi``), and a critic
that also sees the global state (the PettingZoo ``state()``, which is the single-agent
observation). This is MAPPO in the sense of Yu et al., *The Surprising Effectiveness of PPO in
Cooperative Multi-Agent Games* (NeurIPS 2022 Datasets and Benchmarks): PPO with parameter
sharing and a value function of the global state, used only during training; at execution
each robot acts on its own observation.

How it is built. Each batch row of the multi-agent adapter
(:class:`cotransport_env.sb3.CoTransportMultiAgentSB3VecEnv` with ``global_state=True``) is
``concat(agent_obs, state)``, and :class:`MappoPolicy` is an ``ActorCriticPolicy`` whose actor
reads only the first ``actor_obs_size`` entries of a row while its critic reads the row
(``critic_input="agent_specific"``) or only the state part (``"state"``). Everything else is
SB3's and this package's as in the other modes: ``PPO``, ``VecNormalize`` (its statistics of
the agent columns are exactly those ``--mode multi`` keeps), the callbacks, checkpoints,
``--resume`` and its checks, SIGINT/SIGTERM, ``train_summary.json``. The exported policy
(``training.runs.export_policy``) is the actor alone with the agent columns' statistics: a run
folder of this mode loads with ``training.policies.load_run`` like a multi-mode run (plain
``.npz``, no pickle), and acts on the single-agent observation.

The critic's input. The MAPPO paper compares an environment-provided global state (``EP``:
the same state for every agent) with an agent-specific one (``AS``: the state concatenated
with the agent's own features, agent id included), and finds ``AS`` better in most SMAC maps.
Here a row already is the ``AS`` input: the agent observation holds the robot's own position
relative to the object and its contact direction ``l_i``, which identifies the robot (the
role one shared network must know), so ``critic_input="agent_specific"`` (the default) reads
the whole row; ``"state"`` gives the ``EP`` critic, whose value is the same for all robots of a
copy (hyperparameter ``critic_input`` in ``training/configs/mappo.json``).

Why SB3 and not the alternatives:

- BenchMARL / TorchRL's MAPPO (another issue wires ``cotransport_env.torchrl`` into it) is the
  reference MAPPO implementation, but it is another training stack: its own PPO loss and
  defaults, normalisation, checkpoints and configuration (Hydra). Comparing its MAPPO with this
  package's SB3 single-agent and parameter-sharing runs would compare two PPO implementations
  as much as two critics, and none of the run-folder machinery (the run record, resume checks,
  safe ``.npz`` export, ``load_run``, ``compare``) would cover it.
- PPO written from scratch would give full control (a per-copy value instead of per-row
  duplicates, PopArt value normalisation as in the paper) but is a second PPO to test and
  maintain, with the same confound against the SB3 runs.
- With SB3, the only new code is the adapter's ``global_state`` option and the policy below;
  the difference from ``--mode multi`` is exactly the critic's input.

What this costs or leaves out: the state is stored once per robot in the rollout buffer (rows of
``agent_obs_size + state_size`` floats instead of ``agent_obs_size``), the ``EP`` critic
evaluates the same value ``N`` times, and the paper's PopArt value normalisation and value
clipping are not used (``VecNormalize``'s return scaling instead, as in the other modes).
All robots of a copy end together, so no death masking is needed.
"""

from __future__ import annotations

import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

__all__ = ["CRITIC_INPUTS", "MappoExtractor", "MappoPolicy", "policy_kwargs"]

#: What the critic reads: the whole row (the agent observation and the global state, the
#: paper's agent-specific state) or the global state alone (the environment-provided state).
CRITIC_INPUTS = ("agent_specific", "state")


def _mlp(in_size: int, sizes: list[int], activation_fn: type[nn.Module]) -> tuple[nn.Module, int]:
    layers: list[nn.Module] = []
    for size in sizes:
        layers += [nn.Linear(in_size, size), activation_fn()]
        in_size = size
    return nn.Sequential(*layers), in_size


class MappoExtractor(nn.Module):
    """SB3's ``MlpExtractor`` with the actor on the first ``actor_obs_size`` features and the
    critic on the features from ``critic_start`` on (``net_arch`` as there: a list for both,
    or ``{"pi": [...], "vf": [...]}``)."""

    def __init__(
        self,
        feature_dim: int,
        actor_obs_size: int,
        critic_start: int,
        net_arch: list[int] | dict[str, list[int]],
        activation_fn: type[nn.Module],
        device: torch.device | str = "cpu",
    ):
        super().__init__()
        if isinstance(net_arch, dict):
            pi_sizes, vf_sizes = net_arch.get("pi", []), net_arch.get("vf", [])
        else:
            pi_sizes = vf_sizes = net_arch
        self.actor_obs_size, self.critic_start = actor_obs_size, critic_start
        self.policy_net, self.latent_dim_pi = _mlp(actor_obs_size, pi_sizes, activation_fn)
        self.value_net, self.latent_dim_vf = _mlp(feature_dim - critic_start, vf_sizes,
                                                  activation_fn)  # fmt: skip
        self.to(device)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        return self.policy_net(features[..., : self.actor_obs_size])

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        return self.value_net(features[..., self.critic_start :])


class MappoPolicy(ActorCriticPolicy):
    """``ActorCriticPolicy`` on rows ``concat(agent_obs, state)``: the actor (and so
    ``predict``) reads ``agent_obs`` (the first ``actor_obs_size`` entries), the critic the
    whole row (``critic_input="agent_specific"``) or the state (``"state"``). Every other
    keyword is ``ActorCriticPolicy``'s (``net_arch``, ``log_std_init``, ...).

    >>> from gymnasium import spaces
    >>> p = MappoPolicy(spaces.Box(-1, 1, (26,)), spaces.Box(-1, 1, (2,)), lambda _: 3e-4,
    ...                 actor_obs_size=12, net_arch=[8])
    >>> p.mlp_extractor.policy_net[0].in_features, p.mlp_extractor.value_net[0].in_features
    (12, 26)
    """

    def __init__(self, observation_space, action_space, lr_schedule, *args,
                 actor_obs_size: int, critic_input: str = "agent_specific", **kwargs):  # fmt: skip
        if critic_input not in CRITIC_INPUTS:
            raise ValueError(f"critic_input must be one of {CRITIC_INPUTS}, got {critic_input!r}")
        size = observation_space.shape[0]
        if not (isinstance(actor_obs_size, int) and 1 <= actor_obs_size < size):
            raise ValueError(
                f"actor_obs_size must be an int in [1, {size}) (rows are agent observation + "
                f"state), got {actor_obs_size!r}"
            )
        # Read by _build_mlp_extractor, which ActorCriticPolicy.__init__ calls.
        self.actor_obs_size, self.critic_input = actor_obs_size, critic_input
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)

    def _build_mlp_extractor(self) -> None:
        self.mlp_extractor = MappoExtractor(
            self.features_dim,
            self.actor_obs_size,
            0 if self.critic_input == "agent_specific" else self.actor_obs_size,
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            device=self.device,
        )

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data.update(actor_obs_size=self.actor_obs_size, critic_input=self.critic_input)
        return data


def policy_kwargs(config, observe_others: bool = False, critic_input: str = "agent_specific"):
    """The keywords :class:`MappoPolicy` needs beyond SB3's for ``config`` (a
    ``TransportConfig``): the agent observation's size and the critic's input.

    >>> from cotransport_env import TransportConfig
    >>> policy_kwargs(TransportConfig())
    {'actor_obs_size': 12, 'critic_input': 'agent_specific'}
    """
    from training.runs import expected_sizes

    return {
        "actor_obs_size": expected_sizes(config, "multi", observe_others)[0],
        "critic_input": critic_input,
    }
