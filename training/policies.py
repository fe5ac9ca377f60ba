"""Every policy the comparison knows, behind SB3's ``predict`` protocol.

- :func:`load_run` turns a training run folder into a policy that applies the run's
  ``VecNormalize`` observation statistics (and, for residual runs, adds the QP baseline's
  action; for multi-agent runs, splits the observation per agent and stacks the actions).
- :class:`ZeroPolicy`, :class:`RandomPolicy`; the QP controller is
  :class:`baselines.qp_controller.QPController`.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np

from cotransport_env import TransportConfig

__all__ = ["RandomPolicy", "RunPolicy", "ZeroPolicy", "load_run"]


class ZeroPolicy:
    """Robots stand still."""

    def __init__(self, config: TransportConfig):
        self.size = config.n_robots * config.dim

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        shape = (self.size,) if obs.ndim == 1 else (obs.shape[0], self.size)
        return np.zeros(shape, np.float32), None


class RandomPolicy:
    """Uniform random actions from its own seeded generator."""

    def __init__(self, config: TransportConfig, seed: int = 0):
        self.size = config.n_robots * config.dim
        self.rng = np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        shape = (self.size,) if obs.ndim == 1 else (obs.shape[0], self.size)
        return self.rng.uniform(-1, 1, shape).astype(np.float32), None


class RunPolicy:
    """A trained PPO run as a policy on CoTransport-v0 observations (batched or single)."""

    def __init__(self, model, obs_rms, clip_obs: float, epsilon: float, mode: str, config,
                 gains=None, residual_scale=None, observe_others=False):  # fmt: skip
        self.model = model
        self.obs_rms = obs_rms
        self.clip_obs = clip_obs
        self.epsilon = epsilon
        self.mode = mode
        self.config = config
        self.observe_others = observe_others
        self.base = None
        if mode == "residual":
            from baselines.qp_controller import QPController

            self.base = QPController(config, **gains)
            self.residual_scale = residual_scale

    def _normalize(self, obs: np.ndarray) -> np.ndarray:
        if self.obs_rms is None:
            return obs
        z = (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon)
        return np.clip(z, -self.clip_obs, self.clip_obs)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        obs2 = obs[None] if single else obs
        if self.mode == "multi":
            from cotransport_env.parallel_env import agent_observations

            per_agent = agent_observations(obs2, self.config, observe_others=self.observe_others)
            flat = per_agent.reshape(-1, per_agent.shape[-1])
            act, _ = self.model.predict(self._normalize(flat), deterministic=deterministic)
            act = np.clip(act, -1, 1).reshape(obs2.shape[0], -1)
        else:
            act, _ = self.model.predict(self._normalize(obs2), deterministic=deterministic)
            act = np.clip(act, -1, 1)
            if self.base is not None:
                from training.residual import compose

                base, _ = self.base.predict(obs2)
                act = compose(base, act, self.residual_scale)
        act = act.astype(np.float32)
        return (act[0] if single else act), None


def load_run(run_dir: str | Path, best: bool = True) -> RunPolicy:
    """Load ``best_model.zip`` (or ``final_model.zip``) and its normalisation statistics."""
    from stable_baselines3 import PPO

    run_dir = Path(run_dir)
    record_path = run_dir / "args.json"
    if not record_path.exists():
        raise ValueError(f"{run_dir} is not a training run folder (no args.json)")
    record = json.loads(record_path.read_text())
    args, hp = record["args"], record["hyperparameters"]
    model_path = run_dir / ("best_model.zip" if best else "final_model.zip")
    stats_path = run_dir / ("vecnormalize_best.pkl" if best else "vecnormalize.pkl")
    model = PPO.load(str(model_path), device="cpu")
    obs_rms, clip_obs, eps = None, 10.0, 1e-8
    if stats_path.exists():
        with open(stats_path, "rb") as f:
            vn = pickle.load(f)
        if vn.norm_obs:
            obs_rms, clip_obs, eps = vn.obs_rms, vn.clip_obs, vn.epsilon
    from training.train_ppo import Args, env_config

    config = env_config(
        Args(control_dt=float(args["control_dt"]), env_kwargs=args.get("env_kwargs", "{}"))
    )
    return RunPolicy(
        model,
        obs_rms,
        clip_obs,
        eps,
        args["mode"],
        config,
        gains=record.get("gains"),
        residual_scale=hp.get("residual_scale"),
        observe_others=bool(args.get("observe_others", False)),
    )
