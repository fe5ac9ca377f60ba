"""Helpers of the tests that load exported policies (``test_sac``, ``test_recurrent``,
``test_safe_loading``): observations to feed them and edits of their policy files."""

from __future__ import annotations

import json

import numpy as np


def random_step_observations(config, n: int = 64, seed: int = 0) -> np.ndarray:
    """``n`` observations of the vector env after 5 steps of uniform random actions."""
    from cotransport_env.vector_env import CoTransportVectorEnv

    env = CoTransportVectorEnv(num_envs=n, config=config)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(5):
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape))
    return obs


def edit_architecture(**changes):
    """An edit of a policy file's arrays: its ``architecture`` JSON with ``changes``."""

    def edit(arrays):
        arch = json.loads(str(arrays["architecture"]))
        arch.update(changes)
        arrays["architecture"] = np.array(json.dumps(arch))

    return edit
