"""CoTransportTorchRLEnv: the batched core as a native TorchRL environment (``batch_size=[K]``).

Needs the ``torchrl`` extra (``torchrl`` and ``tensordict``). One multi-agent group,
``"robots"``, laid out as TorchRL's own batched multi-agent envs (``VmasEnv``) are, so that
TorchRL's MARL modules and BenchMARL use it as is (no ``SerialEnv``/``ParallelEnv`` loop):

| key                                   | shape              | spec                                   |
|---------------------------------------|--------------------|----------------------------------------|
| ``("robots", "observation")``         | ``[K, N, obs]``    | ``Bounded``: the PettingZoo observation |
| ``"state"``                           | ``[K, S]``         | ``Bounded``: the global (team) observation |
| ``("robots", "action")``              | ``[K, N, dim]``    | ``Bounded(-1, 1)`` float32              |
| ``("robots", "reward")``              | ``[K, N, 1]``      | the shared team reward, for every robot |
| ``"done"``/``"terminated"``/``"truncated"`` | ``[K, 1]``   | bool, at the root (all robots end together) |
| ``("info", "tracking_error")``        | ``[K, 1]``         | ``|v_o - v_c|``                         |
| ``("info", "termination_code")``      | ``[K, 1]`` int64   | 0 none, ``k``: ``TERMINATION_REASONS[k - 1]`` |

The numbers are those of :class:`~cotransport_env.vector_env.CoTransportVectorEnv` (which
this env drives, with autoreset disabled): per-agent observations from
:func:`~cotransport_env.pettingzoo_env.agent_observations`, rewards, termination and
truncation as the vector env's, sub-envs that ended reset through TorchRL's ``"_reset"``
mask (``vector_env.reset(options={"reset_mask": mask})``).

Seeding: ``env.set_seed(s)`` makes the next reset seed sub-env ``k`` with ``s + k``, exactly
as the vector env's ``reset(seed=s)``, so sub-env ``k`` reproduces ``CoTransport-v1`` reset
with seed ``s + k``. Later resets of single sub-envs draw from their own generators.

>>> from cotransport_env.torchrl import CoTransportTorchRLEnv
>>> env = CoTransportTorchRLEnv(num_envs=64, n_robots=4, dim=3)
>>> _ = env.set_seed(0)  # the next reset seeds sub-env k with 0 + k
>>> td = env.rollout(100, break_when_any_done=False)
>>> td["next", "robots", "reward"].shape
torch.Size([64, 100, 4, 1])
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from cotransport_env.config import TransportConfig
from cotransport_env.pettingzoo_env import agent_observations
from cotransport_env.vector_env import CoTransportVectorEnv

__all__ = ["CoTransportTorchRLEnv"]

GROUP = "robots"


class CoTransportTorchRLEnv(EnvBase):
    """``num_envs`` copies of ``CoTransport-v1`` as one batched TorchRL env, one agent per robot.

    Keywords: every field of :class:`~cotransport_env.config.TransportConfig` (or
    ``config=TransportConfig(...)``; an unknown keyword raises ``TypeError``), plus

    - ``observe_others`` (bool): add the other robots' ``p_j - p_o`` to each robot's
      observation, as the PettingZoo env;
    - ``backend``: ``"numba"``, ``"numpy"`` or ``None``, as ``CoTransport-v1``;
    - ``device``: where the tensors live (the core runs on the CPU; ``"cpu"`` by default);
    - ``dtype``: the float dtype of observations, state, reward and tracking error
      (``torch.float32`` by default; ``torch.float64`` gives the core's numbers bit for bit).

    Actions are read as float64 for the core, clipped to ``[-1, 1]``; NaN/inf raise
    ``ValueError`` before any sub-env moves (the vector env's rule).
    """

    def __init__(
        self,
        num_envs: int = 1,
        *,
        config: TransportConfig | None = None,
        observe_others: bool = False,
        backend: str | None = None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        **kwargs,
    ):
        if not isinstance(observe_others, bool | np.bool_):
            raise TypeError(f"observe_others must be a bool, got {type(observe_others).__name__}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype!r}")
        # The vector env parses and validates num_envs and the config (TypeError on a bad key).
        vec = CoTransportVectorEnv(
            num_envs=num_envs,
            config=config,
            autoreset_mode="Disabled",
            backend=backend,
            **kwargs,
        )
        super().__init__(device=device, batch_size=torch.Size([vec.num_envs]))
        self.vector_env = vec
        self.config = cfg = vec.config
        self.observe_others = bool(observe_others)
        self.num_envs = k = vec.num_envs
        self.n_robots = n = cfg.n_robots
        self.dim = d = cfg.dim
        self._dtype = dtype
        self._np_dtype = np.float32 if dtype == torch.float32 else np.float64
        self._directions = cfg.direction_matrix
        self._seed: int | None = None
        # The rules' names as this sim reports them (TERMINATION_REASONS for the built-in task).
        self._reasons = tuple(vec.sim.declaration.reasons)
        self._make_specs(k, n, d)
        self._on_cpu = self.device.type == "cpu"
        self._group_shape = torch.Size([k, n])
        self._action_key = (GROUP, "action")
        self._mergeable_keys = frozenset(
            [*self.observation_spec.keys(True, True), *self.full_done_spec.keys(True, True)]
        ) | {self._action_key, "_reset"}

    # ------------------------------------------------------------------ specs
    def _make_specs(self, k: int, n: int, d: int) -> None:
        dev, dt = self.device, self._dtype
        state_high = np.asarray(self.vector_env.single_observation_space.high, dtype=np.float64)
        # Per-agent bounds as the PettingZoo env's: the global bounds gathered like an
        # observation, |l_i| <= max(1, max |l|); the largest over agents, for every agent.
        dir_bound = max(1.0, float(np.abs(self._directions).max()))
        agent_high = agent_observations(
            state_high[None], np.full_like(self._directions, dir_bound), self.observe_others
        )[0].max(axis=0)
        obs_size = agent_high.shape[0]
        self.agent_observation_size = obs_size

        def bounded(high: np.ndarray, shape) -> Bounded:
            high = torch.as_tensor(high, dtype=dt).expand(shape).clone()
            return Bounded(low=-high, high=high, shape=shape, dtype=dt, device=dev)

        self.observation_spec = Composite(
            {
                GROUP: Composite(
                    {"observation": bounded(agent_high, (k, n, obs_size))},
                    shape=(k, n),
                ),
                "state": bounded(state_high, (k, state_high.shape[0])),
                "info": Composite(
                    {
                        "tracking_error": Unbounded(shape=(k, 1), dtype=dt, device=dev),
                        "termination_code": Categorical(
                            n=len(self._reasons) + 1,
                            shape=(k, 1),
                            dtype=torch.int64,
                            device=dev,
                        ),
                    },
                    shape=(k,),
                ),
            },
            shape=(k,),
            device=dev,
        )
        self.action_spec = Composite(
            {
                GROUP: Composite(
                    {
                        "action": Bounded(
                            low=-1.0, high=1.0, shape=(k, n, d), dtype=torch.float32, device=dev
                        )
                    },
                    shape=(k, n),
                )
            },
            shape=(k,),
            device=dev,
        )
        self.reward_spec = Composite(
            {
                GROUP: Composite(
                    {"reward": Unbounded(shape=(k, n, 1), dtype=dt, device=dev)},
                    shape=(k, n),
                )
            },
            shape=(k,),
            device=dev,
        )
        self.done_spec = Composite(
            {
                key: Categorical(n=2, shape=(k, 1), dtype=torch.bool, device=dev)
                for key in ("done", "terminated", "truncated")
            },
            shape=(k,),
            device=dev,
        )

    # ------------------------------------------------------------------ helpers
    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(array)
        return t if self._on_cpu else t.to(self.device)

    def _floats(self, array: np.ndarray) -> torch.Tensor:
        return self._tensor(array.astype(self._np_dtype))  # a copy: no tensor shares the core's

    def _output(self, state, tracking_error, code, reward, terminated, truncated) -> TensorDict:
        """The env's output tensordict from the vector env's arrays (fresh tensors)."""
        k, n = self.num_envs, self.n_robots
        dev, new = self.device, TensorDict._new_unsafe
        per_agent = agent_observations(state, self._directions, self.observe_others)
        group = {"observation": self._floats(per_agent)}
        if reward is not None:
            team = np.broadcast_to(reward.reshape(k, 1, 1), (k, n, 1))
            group["reward"] = self._floats(team)
        info = {
            "tracking_error": self._floats(tracking_error.reshape(k, 1)),
            "termination_code": self._tensor(code.reshape(k, 1)),
        }
        flags = np.empty((3, k, 1), dtype=bool)
        flags[1, :, 0], flags[2, :, 0] = terminated, truncated
        np.logical_or(flags[1], flags[2], out=flags[0])
        done, terminated, truncated = self._tensor(flags).unbind(0)
        return new(
            {
                GROUP: new(group, batch_size=self._group_shape, device=dev),
                "state": self._floats(state),
                "info": new(info, batch_size=self.batch_size, device=dev),
                "done": done,
                "terminated": terminated,
                "truncated": truncated,
            },
            batch_size=self.batch_size,
            device=dev,
        )

    def _reset_proc_data(self, tensordict, tensordict_reset):
        # A partial reset returns every sub-env's current data (the rows not reset are what the
        # last step returned), so TorchRL's masked merge (a torch.where per entry, zero-padding
        # the entries the reset does not return) reduces to an update plus zeroing the action
        # of the reset rows. When the input holds other entries (a policy's, say) TorchRL's
        # own merge runs.
        if tensordict is None or "_reset" not in tensordict.keys():
            return super()._reset_proc_data(tensordict, tensordict_reset)
        keys = set(tensordict.keys(True, True))
        if not keys <= self._mergeable_keys:
            return super()._reset_proc_data(tensordict, tensordict_reset)
        reset = tensordict.pop("_reset").reshape(self.num_envs, 1, 1)
        action = tensordict.get(self._action_key, None)
        if action is not None:
            tensordict.set(self._action_key, action.masked_fill(reset, 0))
        return tensordict.update(tensordict_reset)

    # ------------------------------------------------------------------ EnvBase API
    def _set_seed(self, seed: int | None) -> None:
        if seed is not None and (isinstance(seed, bool) or int(seed) != seed or seed < 0):
            raise ValueError(f"seed must be a non-negative int or None, got {seed!r}")
        # Used by the next reset: sub-env k gets seed + k (the vector env's reset(seed=...)).
        self._seed = None if seed is None else int(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        vec = self.vector_env
        mask = None
        if tensordict is not None and not vec._needs_reset:
            reset = tensordict.get("_reset", None)
            if reset is not None:
                mask = reset.reshape(self.num_envs).cpu().numpy()
                if mask.all():
                    mask = None
        options = None if mask is None else {"reset_mask": mask}
        seed, self._seed = self._seed, None
        state, info = vec.reset(seed=seed, options=options)
        k = self.num_envs
        false = np.zeros(k, dtype=bool)
        codes = np.zeros(k, dtype=np.int64)
        return self._output(state, info["tracking_error"], codes, None, false, false)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action"), None)
        if action is None:
            raise KeyError(
                f"the tensordict has no {(GROUP, 'action')!r} entry: set the robots' actions "
                f"(shape {tuple(self.full_action_spec[self._action_key].shape)}, float) before step()"
            )
        if not isinstance(action, torch.Tensor) or not action.dtype.is_floating_point:
            kind = action.dtype if isinstance(action, torch.Tensor) else type(action).__name__
            raise TypeError(
                f"{(GROUP, 'action')!r} must be a real floating-point tensor, got {kind} (a bool, "
                "integer or complex action is not cast silently)"
            )
        actions = action.detach().cpu().numpy().astype(np.float64).reshape(self.num_envs, -1)
        state, reward, terminated, truncated, info = self.vector_env.step(actions)
        code = info["termination_code"]
        return self._output(state, info["tracking_error"], code, reward, terminated, truncated)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.vector_env.close()
        super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return (
            f"CoTransportTorchRLEnv(num_envs={self.num_envs}, observe_others="
            f"{self.observe_others}, {self.config!r})"
        )
