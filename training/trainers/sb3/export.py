"""SB3's side of the run-folder export: a ``PPO`` (or ``SAC``) model and its ``VecNormalize`` as the
data files of :mod:`training.runs.export` (imports torch and SB3 when called)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from training.runs.export import (
    LstmActor,
    MlpActor,
    ObsNormalization,
    actor_from_arrays,
    check_tag,
    stamped_export,
    write_export,
)
from training.runs.record import FORMAT_VERSION, LSTM_POLICY, SUPPORTED_ACTIVATIONS


def export_policy(model, vecnormalize, out_dir: str | Path, tag: str) -> tuple[Path, Path]:
    """Write ``policy_<tag>.npz`` and ``normalization_<tag>.npz`` (atomically) for an SB3
    ``PPO`` ``model`` and its ``VecNormalize`` (or ``None``: no normalisation).

    Both files get the same ``export_stamp`` (``model.num_timesteps`` and a random
    ``export_id``; see :func:`training.runs.check_same_export`). Only what this package trains is
    supported: ``MlpPolicy`` (``ActorCriticPolicy`` with the flatten feature extractor) or
    ``training.trainers.sb3.mappo.MappoPolicy`` on a 1-D ``Box`` observation, ``Box`` actions with a
    diagonal Gaussian (no gSDE, no squashing), a policy network of ``Linear`` layers with
    ``Tanh`` activations (shared or separate ``net_arch``); anything else is a ``ValueError``
    naming it. Of a ``MappoPolicy`` only the actor is exported, with the statistics of the
    observation entries it reads (the agent observation, the first ``actor_obs_size`` of a
    row): the files are those of a multi-mode run. A stable-baselines3 ``SAC`` model
    (``--mode sac``) is written as a ``SquashedGaussianMlp`` actor
    (:mod:`training.trainers.sb3.sac`). sb3-contrib's ``RecurrentPPO`` with
    ``MlpLstmPolicy`` (``RecurrentActorCriticPolicy``, the same head on a one-direction LSTM with
    biases and no projection) exports its actor LSTM and head
    (:class:`training.runs.LstmActor`); the critic and its LSTM are not exported. Returns the
    two paths. Imports torch and SB3 (the writer needs them; readers do not).
    """
    check_tag(tag)  # before the model is read
    arrays, norm = export_arrays(model, vecnormalize)
    return write_export(out_dir, tag, arrays, norm)


def export_arrays(model, vecnormalize) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The arrays :func:`export_policy` writes into ``policy_<tag>.npz`` and
    ``normalization_<tag>.npz`` (one new ``export_stamp`` in both), checked by reading the
    policy's back; ``ValueError`` as there."""
    from training.trainers.sb3.sac import is_sac, sac_actor_arrays

    # SAC (mode sac): a SquashedGaussianMlp file; PPO: an MlpPolicy file.
    arrays = sac_actor_arrays(model) if is_sac(model) else _actor_arrays(model)
    norm = _normalization_arrays(vecnormalize, arrays.pop("_row_size"), arrays["_obs_size"])
    del arrays["_obs_size"]
    return stamped_export(arrays, norm, getattr(model, "num_timesteps", 0), "export")


def exported_policy(model, vecnormalize) -> tuple[MlpActor | LstmActor, ObsNormalization]:
    """The actor and normalisation that :func:`read_policy` and :func:`read_normalization`
    would return after :func:`export_policy`, built in memory (no file is written): what
    ``train_ppo`` evaluates during training, so that the evaluated policy is the one
    ``load_run`` loads."""
    arrays, norm = export_arrays(model, vecnormalize)
    return actor_from_arrays(arrays, "export"), ObsNormalization.from_arrays(norm, "export")


def _actor_arrays(model) -> dict:
    import gymnasium as gym
    import torch
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor

    from training.trainers.sb3.mappo import MappoPolicy

    policy = getattr(model, "policy", None)
    recurrent = _is_recurrent(policy)
    if type(policy) not in (ActorCriticPolicy, MappoPolicy) and not recurrent:
        raise ValueError(
            f"unsupported policy {type(policy).__name__}: only MlpPolicy (ActorCriticPolicy), "
            "MappoPolicy and sb3-contrib's MlpLstmPolicy (RecurrentActorCriticPolicy) can be "
            "exported"
        )
    obs_space, act_space = policy.observation_space, policy.action_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise ValueError(f"unsupported observation space {obs_space}: only a 1-D Box")
    if not isinstance(act_space, gym.spaces.Box) or len(act_space.shape) != 1:
        raise ValueError(f"unsupported action space {act_space}: only a 1-D Box")
    if policy.use_sde or policy.squash_output:
        raise ValueError("unsupported policy: gSDE and squashed outputs (only a plain Gaussian)")
    if not isinstance(policy.action_dist, DiagGaussianDistribution):
        raise ValueError(f"unsupported action distribution {type(policy.action_dist).__name__}")
    extractor = policy.pi_features_extractor
    if type(extractor) is not FlattenExtractor:
        raise ValueError(
            f"unsupported features extractor {type(extractor).__name__} (only FlattenExtractor)"
        )
    if not (np.all(np.isfinite(act_space.low)) and np.all(np.isfinite(act_space.high))):
        raise ValueError(f"unsupported action space {act_space}: unbounded")

    def tensor(t) -> np.ndarray:
        return t.detach().cpu().numpy().astype(np.float32, copy=True)

    arrays: dict[str, Any] = {}
    hidden, activation, prev = [], None, None
    for module in policy.mlp_extractor.policy_net:
        if isinstance(module, torch.nn.Linear):
            if prev == "linear":
                raise ValueError("unsupported policy network: two Linear layers in a row")
            arrays[f"hidden_{len(hidden)}_weight"] = tensor(module.weight)
            arrays[f"hidden_{len(hidden)}_bias"] = tensor(module.bias)
            hidden.append(int(module.out_features))
            prev = "linear"
            continue
        name = type(module).__name__
        if name not in SUPPORTED_ACTIVATIONS or prev != "linear":
            raise ValueError(
                f"unsupported layer {name} in the policy network (only Linear followed by "
                f"{sorted(SUPPORTED_ACTIVATIONS)})"
            )
        if activation not in (None, name):
            raise ValueError(f"unsupported policy network: mixed activations {activation}, {name}")
        activation, prev = name, "activation"
    if prev == "linear":
        raise ValueError("unsupported policy network: a Linear layer without activation")
    action_net = policy.action_net
    if not isinstance(action_net, torch.nn.Linear):
        raise ValueError(f"unsupported action net {type(action_net).__name__} (only Linear)")
    arrays["action_weight"] = tensor(action_net.weight)
    arrays["action_bias"] = tensor(action_net.bias)
    arrays["log_std"] = tensor(policy.log_std)
    arrays["action_low"] = np.asarray(act_space.low, np.float32)
    arrays["action_high"] = np.asarray(act_space.high, np.float32)
    import stable_baselines3

    row_size = int(obs_space.shape[0])
    # A MappoPolicy's actor reads the first actor_obs_size entries of a row (the rest is the
    # critic's global state).
    obs_size = policy.actor_obs_size if isinstance(policy, MappoPolicy) else row_size

    architecture = {
        "format_version": FORMAT_VERSION,
        "policy": "MlpPolicy",
        "net_arch_pi": hidden,
        "activation": SUPPORTED_ACTIVATIONS.get(activation or "Tanh"),
        "obs_size": obs_size,
        "action_size": int(act_space.shape[0]),
        "distribution": "diag_gaussian",
        # SB3's predict for a Box space without squashing: clip to [low, high].
        "output": "clip",
        "sb3_version": stable_baselines3.__version__,
    }
    if isinstance(policy, MappoPolicy):
        architecture["trained_as"] = "MappoPolicy (the actor only; the critic is not exported)"
    if recurrent:
        arrays.update(_lstm_arrays(policy.lstm_actor, obs_size))
        import sb3_contrib

        architecture.update(
            policy=LSTM_POLICY,
            lstm_hidden_size=int(policy.lstm_actor.hidden_size),
            lstm_layers=int(policy.lstm_actor.num_layers),
            # sb3-contrib's predict: zero (h, c) where episode_start is true
            state_reset="zeros",
            sb3_contrib_version=sb3_contrib.__version__,
            trained_as="RecurrentPPO MlpLstmPolicy (the actor's LSTM and head; the critic is "
            "not exported)",
        )
    arrays["architecture"] = np.array(json.dumps(architecture))
    arrays["_obs_size"], arrays["_row_size"] = obs_size, row_size
    return arrays


def _is_recurrent(policy) -> bool:
    """Whether ``policy`` is exactly sb3-contrib's ``RecurrentActorCriticPolicy`` (what
    ``MlpLstmPolicy`` names); sb3-contrib is imported only when it is installed."""
    from training.trainers.common import have_module

    if not have_module("sb3_contrib"):
        return False
    from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy

    return type(policy) is RecurrentActorCriticPolicy


def _lstm_arrays(lstm, obs_size: int) -> dict[str, np.ndarray]:
    """The arrays of a ``torch.nn.LSTM`` (``lstm_<k>_weight_ih`` ... of
    :class:`training.runs.LstmActor`); ``ValueError`` for what its numpy version does not run."""
    import torch

    if not isinstance(lstm, torch.nn.LSTM):
        raise ValueError(f"unsupported recurrent layer {type(lstm).__name__} (only torch.nn.LSTM)")
    if lstm.bidirectional or lstm.proj_size or not lstm.bias or lstm.batch_first:
        raise ValueError(
            "unsupported LSTM: only one direction, with biases, no projection, sequence-first "
            f"(got bidirectional={lstm.bidirectional}, proj_size={lstm.proj_size}, "
            f"bias={lstm.bias}, batch_first={lstm.batch_first})"
        )
    if lstm.input_size != obs_size:
        raise ValueError(f"the LSTM reads {lstm.input_size} features, observations have {obs_size}")
    out = {}
    for k in range(lstm.num_layers):
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            tensor = getattr(lstm, f"{name}_l{k}")
            out[f"lstm_{k}_{name}"] = tensor.detach().cpu().numpy().astype(np.float32, copy=True)
    return out


def _normalization_arrays(vecnormalize, row_size: int, obs_size: int) -> dict:
    """The statistics of ``vecnormalize`` (rows of ``row_size``) for the first ``obs_size``
    entries of a row (the actor's input)."""
    if vecnormalize is None:
        return {"norm_obs": np.array(False), "norm_reward": np.array(False)}
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecNormalize

    if not isinstance(vecnormalize, VecNormalize):
        raise ValueError(
            f"vecnormalize must be a VecNormalize or None, got {type(vecnormalize).__name__}"
        )
    out = {
        "norm_obs": np.array(bool(vecnormalize.norm_obs)),
        "norm_reward": np.array(bool(vecnormalize.norm_reward)),
        "clip_obs": np.array(float(vecnormalize.clip_obs)),
        "clip_reward": np.array(float(vecnormalize.clip_reward)),
        "epsilon": np.array(float(vecnormalize.epsilon)),
        "gamma": np.array(float(vecnormalize.gamma)),
    }
    rms = vecnormalize.obs_rms
    if not isinstance(rms, RunningMeanStd):
        raise ValueError("unsupported VecNormalize: dict observations")
    if np.shape(rms.mean) != (row_size,):
        raise ValueError(
            f"VecNormalize statistics of shape {np.shape(rms.mean)} for observations of size "
            f"{row_size}"
        )
    out.update(obs_mean=rms.mean[:obs_size], obs_var=rms.var[:obs_size],
               obs_count=np.array(float(rms.count)))  # fmt: skip
    ret = vecnormalize.ret_rms
    out.update(ret_mean=ret.mean, ret_var=ret.var, ret_count=np.array(float(ret.count)))
    # copies: the statistics of this moment, not views of VecNormalize's running arrays
    return {k: np.array(v, dtype=bool if v.dtype == bool else np.float64) for k, v in out.items()}
