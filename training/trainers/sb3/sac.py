"""SAC for ``train_ppo --mode sac``: the model (stable-baselines3's ``SAC``, torch on the CPU)
and its actor as the arrays of a ``SquashedGaussianMlp`` policy file
(:data:`training.runs.SQUASHED_GAUSSIAN_POLICY`).

SB3's actor: ``net_arch`` hidden layers (ReLU by default), two linear heads ``mu`` and
``log_std``, ``log_std`` clipped to ``[-20, 2]``, a tanh on the Gaussian, and ``predict`` maps
``tanh(mu)`` (deterministic) onto the action bounds (``unscale_action``). The export reads the
weights out of the torch modules.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from training.runs.record import FORMAT_VERSION, SQUASHED_GAUSSIAN_POLICY

#: SB3's clip of the actor's log-std (stable_baselines3.sac.policies LOG_STD_MIN/MAX).
LOG_STD_BOUNDS = (-20.0, 2.0)


def sac_policy_kwargs(hp: dict) -> dict:
    """The ``policy_kwargs`` of a run's SAC (what its model zips record)."""
    return {"net_arch": list(hp["net_arch"])}


def make_sac(venv, hp: dict, seed: int, verbose: int, tensorboard_log):
    """A new stable-baselines3 SAC model (on the CPU) on ``venv`` with the run's
    hyperparameters."""
    from stable_baselines3 import SAC

    kwargs: dict[str, Any] = {
        "learning_rate": float(hp["learning_rate"]),
        "buffer_size": hp["buffer_size"],
        "learning_starts": hp["learning_starts"],
        "batch_size": hp["batch_size"],
        "tau": float(hp["tau"]),
        "gamma": float(hp["gamma"]),
        "train_freq": hp["train_freq"],
        "gradient_steps": hp["gradient_steps"],
        "ent_coef": hp["ent_coef"],
        "policy_kwargs": sac_policy_kwargs(hp),
        "seed": seed,
        "verbose": verbose,
        "tensorboard_log": tensorboard_log,
        "device": "cpu",
    }
    return SAC("MlpPolicy", venv, **kwargs)


def is_sac(model) -> bool:
    """Whether ``model`` is a stable-baselines3 SAC model."""
    from stable_baselines3 import SAC

    return isinstance(model, SAC)


def _check_spaces(policy) -> tuple[int, int, np.ndarray, np.ndarray]:
    import gymnasium as gym

    obs_space, act_space = policy.observation_space, policy.action_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise ValueError(f"unsupported observation space {obs_space}: only a 1-D Box")
    if not isinstance(act_space, gym.spaces.Box) or len(act_space.shape) != 1:
        raise ValueError(f"unsupported action space {act_space}: only a 1-D Box")
    low, high = np.asarray(act_space.low), np.asarray(act_space.high)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError(f"unsupported action space {act_space}: unbounded")
    if getattr(policy, "use_sde", False):
        raise ValueError("unsupported SAC policy: gSDE (only the plain squashed Gaussian)")
    return int(obs_space.shape[0]), int(act_space.shape[0]), low, high


def _f32(a) -> np.ndarray:
    """A float32 copy of a numpy or (detached) torch array."""
    a = a.numpy() if hasattr(a, "numpy") else np.asarray(a)
    return a.astype(np.float32, copy=True)


def sac_actor_arrays(model) -> dict:
    """The arrays of ``policy_<tag>.npz`` for a stable-baselines3 SAC model (``MlpPolicy``);
    ``ValueError`` naming what is not supported. Adds ``_obs_size`` and ``_row_size`` (the
    export's bookkeeping, removed before writing)."""
    import stable_baselines3

    policy = getattr(model, "policy", None)
    if policy is None:
        raise ValueError("a SAC model without a policy")
    obs_size, m, low, high = _check_spaces(policy)
    hidden, mu, log_std, activation, library = _sb3_layers(policy)
    arrays: dict[str, Any] = {}
    for k, (w, b) in enumerate(hidden):
        arrays[f"hidden_{k}_weight"], arrays[f"hidden_{k}_bias"] = w, b
    arrays["output_weight"] = np.concatenate([mu[0], log_std[0]], axis=0)
    arrays["output_bias"] = np.concatenate([mu[1], log_std[1]], axis=0)
    if arrays["output_weight"].shape[0] != 2 * m:
        raise ValueError(f"the actor's heads give {arrays['output_weight'].shape[0] // 2} "
                         f"actions, its action space {m}")  # fmt: skip
    arrays["action_low"], arrays["action_high"] = _f32(low), _f32(high)
    architecture = {
        "format_version": FORMAT_VERSION,
        "policy": SQUASHED_GAUSSIAN_POLICY,
        "net_arch_pi": [int(w.shape[0]) for w, _ in hidden],
        "activation": activation,
        "obs_size": obs_size,
        "action_size": m,
        "distribution": "squashed_gaussian",
        "output": "tanh_affine",
        "log_std_min": LOG_STD_BOUNDS[0],
        "log_std_max": LOG_STD_BOUNDS[1],
        "trained_as": library,
        "sb3_version": stable_baselines3.__version__,
    }
    arrays["architecture"] = np.array(json.dumps(architecture))
    arrays["_obs_size"] = arrays["_row_size"] = obs_size
    return arrays


def _sb3_layers(policy):
    import torch
    from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN, SACPolicy

    if type(policy) is not SACPolicy:
        raise ValueError(f"unsupported policy {type(policy).__name__}: only SAC's MlpPolicy")
    actor = policy.actor
    if (LOG_STD_MIN, LOG_STD_MAX) != LOG_STD_BOUNDS:
        raise ValueError(f"SB3 clips SAC's log-std to {(LOG_STD_MIN, LOG_STD_MAX)}, this "
                         f"export writes {LOG_STD_BOUNDS}")  # fmt: skip
    if not isinstance(actor.action_dist, SquashedDiagGaussianDistribution):
        raise ValueError(f"unsupported action distribution {type(actor.action_dist).__name__}")
    if type(actor.features_extractor) is not FlattenExtractor:
        raise ValueError(f"unsupported features extractor {type(actor.features_extractor).__name__}")  # fmt: skip
    names = {torch.nn.ReLU: "relu", torch.nn.Tanh: "tanh"}
    hidden, activation, prev = [], None, None
    for module in actor.latent_pi:
        if isinstance(module, torch.nn.Linear) and prev != "linear":
            hidden.append((_f32(module.weight.detach()), _f32(module.bias.detach())))
            prev = "linear"
            continue
        name = names.get(type(module))
        if name is None or prev != "linear" or activation not in (None, name):
            raise ValueError(
                f"unsupported layer {type(module).__name__} in SAC's actor (only Linear "
                "layers each followed by one activation, ReLU or Tanh, the same for all)"
            )
        activation, prev = name, "activation"
    if prev == "linear":
        raise ValueError("unsupported SAC actor: a Linear layer without activation")
    heads = []
    for head in (actor.mu, actor.log_std):
        if not isinstance(head, torch.nn.Linear):
            raise ValueError(f"unsupported SAC head {type(head).__name__} (only Linear)")
        heads.append((_f32(head.weight.detach()), _f32(head.bias.detach())))
    return hidden, heads[0], heads[1], activation or "relu", "stable-baselines3 SAC"
