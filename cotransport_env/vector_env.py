"""CoTransportVectorEnv: the simulation core with batch K, as a native Gymnasium vector env."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cotransport_env.checks import as_action, check_render_mode, is_int
from cotransport_env.config import TransportConfig
from cotransport_env.rendering import RENDER_MODES, Renderer, tile_frames
from cotransport_env.sim import NonFiniteActionError, ObsLayout, TransportSim

__all__ = ["CoTransportVectorEnv"]


class CoTransportVectorEnv(VectorEnv):
    """``num_envs`` copies of ``CoTransport-v1`` stepped together by one batched core.

    >>> import gymnasium as gym
    >>> envs = gym.make_vec("cotransport_env:CoTransport-v1", num_envs=1024,
    ...                     vectorization_mode="vector_entry_point", n_robots=4, dim=3)
    >>> obs, infos = envs.reset(seed=0)
    >>> obs.shape, infos["tracking_error"].shape
    ((1024, 24), (1024,))

    Spaces, reward, termination and truncation are those of
    :class:`~cotransport_env.gym_env.CoTransportEnv`, batched: observations ``(K, obs_dim)``,
    actions ``(K, N*dim)``, each info key an array with a leading ``K`` axis plus Gymnasium's
    ``"_key"`` mask saying which sub-envs carry it.

    Infos are numeric, with the same keys at reset and at every step
    (:func:`cotransport_env.task.numeric_info_keys`), so that TorchRL's ``GymWrapper`` can
    hold them: the single env's keys without its string ``termination_reason``, whose int
    ``termination_code`` says the same (0 none, ``k``: ``TERMINATION_REASONS[k - 1]``), and
    the reward terms already at reset, as 0.0 with their ``"_key"`` masks False (as for a
    sub-env NextStep just reset). ``torchrl.envs.GymWrapper(env)`` runs with
    ``autoreset_mode="SameStep"`` or ``"Disabled"`` (torchrl refuses NextStep).

    Seeding: ``reset(seed=s)`` seeds sub-env ``k`` with ``s + k`` (a list gives one seed per
    sub-env), exactly as :class:`gymnasium.vector.SyncVectorEnv` seeds its copies, so sub-env
    ``k`` reproduces a single ``CoTransport-v1`` reset with seed ``s + k``, step for step and
    across episode boundaries (each sub-env draws from its own generator).

    Autoreset (``autoreset_mode``, also in ``metadata["autoreset_mode"]``):

    - ``AutoresetMode.NEXT_STEP`` (default, Gymnasium's default): a sub-env that ended is reset
      on the next ``step``, whose action for it is ignored; that step returns its first
      observation with reward 0, not terminated, not truncated, and no reward terms in info.
    - ``AutoresetMode.SAME_STEP``: a sub-env that ends is reset within the same step; the step
      returns the new episode's first observation and puts the last one in
      ``info["final_obs"]`` (and its info in ``info["final_info"]``), masked by
      ``info["_final_obs"]``. The SB3 adapter uses this mode.
    - ``AutoresetMode.DISABLED``: no automatic reset; reset ended sub-envs with
      ``reset(options={"reset_mask": mask})``. Stepping an ended sub-env raises ``RuntimeError``.
      (``reset_mask`` works in every mode; the first reset must reset every sub-env.)

    Bad actions (wrong shape, NaN or inf) raise ``ValueError`` before any sub-env moves.

    ``backend`` as in ``CoTransport-v1`` (``"numba"``, ``"numpy"`` or ``None``).

    Rendering: ``render_mode="rgb_array"`` or ``"human"`` draws the sub-envs listed in
    ``render_indices`` (default ``(0,)``): one index gives that sub-env's frame, several a tiled
    grid (``cotransport_env.rendering.tile_frames``). Each rendered sub-env keeps its own trail.
    """

    # Class-level default: gymnasium's VectorEnv.__del__ calls close(), also on an instance
    # whose __init__ raised before setting this.
    _renderers: tuple = ()

    metadata = {
        "render_modes": list(RENDER_MODES),
        "render_fps": 20,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        render_mode: str | None = None,
        config: TransportConfig | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_indices=(0,),
        backend: str | None = None,
        **kwargs,
    ):
        config = TransportConfig.resolve(config, kwargs)
        if not is_int(num_envs) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        try:
            autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(
                f"autoreset_mode must be one of {[m.value for m in AutoresetMode]}, "
                f"got {autoreset_mode!r}"
            ) from None
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.config = config
        self.sim = TransportSim(config, batch_size=num_envs, backend=backend)
        self.num_envs = self.sim.batch_size
        self.layout: ObsLayout = self.sim.layout
        self.render_mode = render_mode
        self.autoreset_mode = autoreset_mode
        self.metadata = {
            **self.metadata,
            "render_fps": 1.0 / config.control_dt,
            "autoreset_mode": autoreset_mode,
        }
        n, d = config.n_robots, config.dim
        bound = self.sim.observation_bounds()
        self.single_observation_space = spaces.Box(-bound, bound, dtype=np.float64)
        self.single_action_space = spaces.Box(-1.0, 1.0, (n * d,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._action_shape = (self.num_envs, n * d)
        self._reward_keys = frozenset(t.name for t in self.sim.declaration.reward_terms)
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self._no_rows = np.zeros(self.num_envs, dtype=bool)
        self._no_rows.flags.writeable = False
        self._needs_reset = True
        self.render_indices = self._check_render_indices(render_indices)
        self._renderers: list[Renderer] = []
        if render_mode is not None:
            # Frames are composed here; only the tiled result goes to a window.
            self._renderers = [
                Renderer(config, "rgb_array", caption=f"CoTransport-v1 [{k}]")
                for k in self.render_indices
            ]
            self._window = Renderer(config, "human", fps=self.metadata["render_fps"])

    def _check_render_indices(self, indices) -> tuple[int, ...]:
        try:
            out = tuple(int(k) for k in np.atleast_1d(indices))
        except (TypeError, ValueError) as exc:
            raise TypeError(f"render_indices must be integers, got {indices!r}") from exc
        if not out or any(not 0 <= k < self.num_envs for k in out):
            raise ValueError(
                f"render_indices must be sub-env indices in [0, {self.num_envs}), got {indices!r}"
            )
        return out

    # ------------------------------------------------------------------ seeding / reset
    def _seeds(self, seed) -> list[int | None]:
        """One seed (a non-negative int or None) per sub-env, all checked before any is used."""
        k = self.num_envs
        if seed is None:
            return [None] * k
        if is_int(seed):
            return [int(seed) + i for i in range(k)]
        try:
            seeds = list(seed)
        except TypeError:
            raise TypeError(
                f"seed must be None, an int or a list of num_envs={k} ints/None, got {seed!r}"
            ) from None
        if len(seeds) != k:
            raise ValueError(f"seed list must have num_envs={k} entries, got {len(seeds)}")
        bad = [s for s in seeds if not (s is None or is_int(s))]
        if bad:
            raise TypeError(f"seeds must be ints or None, got {bad[:5]}")
        seeds = [None if s is None else int(s) for s in seeds]
        negative = [s for s in seeds if s is not None and s < 0]
        if negative:
            raise ValueError(f"seeds must be >= 0, got {negative[:5]}")
        return seeds

    def _reset_rows(self, indices, seeds=None):
        # Same rule as gymnasium.Env.reset: a seed makes a fresh generator, no seed keeps the
        # current one (or starts an unseeded one), so sub-env k follows a single env exactly.
        indices = [int(k) for k in indices]
        for j, k in enumerate(indices):
            seed = None if seeds is None else seeds[j]
            if seed is not None or self._rngs[k] is None:
                self._rngs[k], _ = seeding.np_random(seed)
        fresh = self.sim.reset_many(indices, [self._rngs[k] for k in indices])
        if self._renderers:
            for renderer, k in zip(self._renderers, self.render_indices, strict=True):
                if k in indices:
                    renderer.reset(self.sim.object_pos[k])
        return fresh

    def reset(self, *, seed=None, options: dict[str, Any] | None = None):
        # Everything checked before anything changes (the generators included).
        seeds = self._seeds(seed)
        if is_int(seed) and seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        mask = None if options is None else options.get("reset_mask")
        if mask is None:
            indices = np.arange(self.num_envs)
        else:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({self.num_envs},), "
                    f"got {mask.dtype} {mask.shape}"
                )
            indices = np.flatnonzero(mask)
            if self._needs_reset and not mask.all():
                raise ValueError(
                    "the first reset must reset every sub-env (reset_mask all True, or none): "
                    f"sub-envs {np.flatnonzero(~mask)[:10].tolist()} would start with no episode"
                )
        if is_int(seed):
            self._np_random, self._np_random_seed = seeding.np_random(int(seed))
        self._reset_rows(indices, [seeds[k] for k in indices])
        self._ended[indices] = False
        self._needs_reset = False
        # The reward terms are there (0.0) but no sub-env carries one: their masks are False.
        info = self._masked(self._info(None), rows=self._no_rows, only_rewards=True)
        return self.sim.observation(), info

    # ------------------------------------------------------------------ step
    def step(self, actions):
        out = self._step(actions)
        if self._renderers:
            self._after_step()
        return out

    def _step(self, actions):
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        a = as_action(actions, self._action_shape, "actions")
        mode = self.autoreset_mode
        pending = self._ended.copy()
        if mode == AutoresetMode.DISABLED and pending.any():
            raise RuntimeError(
                f"sub-envs {np.flatnonzero(pending)[:10].tolist()} ended; with autoreset "
                "disabled, reset them with reset(options={'reset_mask': mask}) first"
            )
        try:
            res = self.sim.act(a)
        except NonFiniteActionError as exc:
            raise ValueError(f"actions must be finite; sub-envs {exc.rows[:10]} are not") from None
        reward = res.reward
        terminated, truncated = res.terminated, res.truncated

        if mode == AutoresetMode.NEXT_STEP and pending.any():
            # Sub-envs that ended last step start their next episode now; this step's
            # motion of theirs is discarded (their action is ignored).
            fresh = self._reset_rows(np.flatnonzero(pending))
            reward = np.where(pending, 0.0, reward)
            terminated = terminated & ~pending
            truncated = truncated & ~pending
            info = self._merge(res, pending, fresh)
            self._ended = terminated | truncated
            obs = self._observation_after_reset(res, pending, fresh)
            return obs, reward, terminated, truncated, info

        ended = terminated | truncated
        if mode == AutoresetMode.SAME_STEP and ended.any():
            step_info = self._info(res)
            obs = res.observation
            final_obs = np.empty(self.num_envs, dtype=object)
            for k in np.flatnonzero(ended):
                final_obs[k] = obs[k].copy()
            final_info = self._masked(step_info, rows=ended)
            fresh = self._reset_rows(np.flatnonzero(ended))
            info = self._merge(res, ended, fresh)
            info["final_obs"], info["_final_obs"] = final_obs, ended.copy()
            info["final_info"], info["_final_info"] = final_info, ended.copy()
            self._ended = np.zeros_like(ended)
            obs = self._observation_after_reset(res, ended, fresh)
            return obs, reward, terminated, truncated, info
        self._ended = ended
        return (
            res.observation,
            reward,
            terminated,
            truncated,
            self._masked(self._info(res)),
        )

    def _after_step(self) -> None:
        for renderer, k in zip(self._renderers, self.render_indices, strict=True):
            renderer.record(self.sim.object_pos[k])
        if self.render_mode == "human":
            self.render()

    def render(self):
        """``rgb_array``: the frame of the one rendered sub-env, or the tiled frames of
        several; ``human``: shows it and returns ``None``."""
        if not self._renderers:
            return None
        sim = self.sim
        frames = [
            r.render(
                sim.robot_pos[k],
                sim.object_pos[k],
                sim.object_vel[k],
                sim.command_vel[k],
                sim.time[k],
            )
            for r, k in zip(self._renderers, self.render_indices, strict=True)
        ]
        frame = frames[0] if len(frames) == 1 else tile_frames(frames)
        if self.render_mode == "human":
            self._window.show(frame)
            return None
        return frame

    def close_extras(self, **kwargs) -> None:
        if self._renderers:
            self._window.close()

    def _merge(self, res, reset_rows: np.ndarray, fresh) -> dict:
        """Info after resetting ``reset_rows``: their rows describe the new episode's start
        (as ``reset`` would) and carry no reward terms; the other rows are the step's.

        Entries read from the world are right for every row already (the reset rows' world is
        the new start); the ones the step computed are recomputed for the reset rows only."""
        info = self._info(res)
        idx = np.flatnonzero(reset_rows)
        start = fresh.info(None, numeric=True)
        for f in self.sim.declaration.info_fields:
            if f.from_step and f.name in info:
                value = np.array(info[f.name])  # a copy: the step's arrays may be shared
                value[idx] = start[f.name]
                info[f.name] = value
        return self._masked(info, rows=~reset_rows, only_rewards=True)

    def _observation_after_reset(self, res, reset_rows: np.ndarray, fresh) -> np.ndarray:
        idx = np.flatnonzero(reset_rows)
        obs = res.observation  # the step's own array: nothing else holds it
        obs[idx] = fresh.observation()
        return obs

    def _info(self, res) -> dict:
        return self.sim.info(res, numeric=True)

    def _masked(self, info: dict, rows: np.ndarray | None = None, only_rewards=False) -> dict:
        """Add Gymnasium's ``"_key"`` masks (which sub-envs carry ``key``): ``rows`` for every
        key (or, with ``only_rewards``, for the reward terms only), all sub-envs otherwise.
        Values outside the mask are zeroed so that nothing stale is reported."""
        everyone = np.ones(self.num_envs, dtype=bool)
        out = {}
        for key, value in info.items():
            mask = everyone
            if rows is not None and (not only_rewards or key in self._reward_keys):
                mask = rows
                value = np.where(mask.reshape((-1,) + (1,) * (value.ndim - 1)), value, 0)
            out[key] = value
            out["_" + key] = mask
        return out

    # ------------------------------------------------------------------ helpers
    def world_state(self, index: int) -> dict[str, np.ndarray]:
        """A copy of sub-env ``index``'s world (see ``CoTransportEnv.world_state``)."""
        return self.sim.world_state(index)

    def __repr__(self) -> str:
        return f"CoTransportVectorEnv(num_envs={self.num_envs}, {self.config!r})"
