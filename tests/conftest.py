import os

# Rendering tests and check_env's render checks run headless.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(params=["numba", "numpy"])
def both_backends(request):
    """The test on both backends (a module opts in with ``pytestmark =
    pytest.mark.usefixtures("both_backends")``): the env-level numbers hold the numpy rules to
    independent values too, not only through the kernel comparison (where a wrong rule in both
    would agree)."""
    from cotransport_env import compiled

    if request.param == "numba" and not compiled.AVAILABLE:
        pytest.skip("numba is not installed")
    previous = compiled.set_default_backend(request.param)
    yield request.param
    compiled.set_default_backend(previous)


@pytest.fixture
def tiny_ppo_hp() -> dict:
    """A PPO config file's keys at a size that trains in seconds (a fresh dict each test)."""
    return {
        "n_envs": 4, "n_steps": 32, "batch_size": 64, "n_epochs": 1, "learning_rate": 3e-4,
        "gamma": 0.98, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0,
        "max_grad_norm": 0.5, "net_arch": [16, 16], "log_std_init": -1.0,
        "total_timesteps": 256, "residual_scale": 0.3, "eval_freq": 128, "n_eval_episodes": 2,
    }  # fmt: skip


@pytest.fixture
def train_tiny(tmp_path):
    """``train_tiny(hp, mode="single", **args)``: ``train_ppo`` with the config ``hp`` (written
    to ``tmp_path/hp.json``) on 1-second episodes, 4 copies, seed 1, into ``tmp_path/run``;
    returns the run folder."""
    import json

    def train(hp: dict, mode: str = "single", **kwargs):
        from training.train_ppo import Args, main

        cfg = tmp_path / "hp.json"
        cfg.write_text(json.dumps(hp))
        kwargs.setdefault("env_kwargs", json.dumps({"episode_seconds": 1.0}))
        return main(Args(mode=mode, seed=1, out=tmp_path / "run", config=cfg, n_envs=4,
                         progress_bar=False, checkpoint_freq=128, **kwargs))  # fmt: skip

    return train
