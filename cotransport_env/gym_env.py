"""CoTransport-v1: the single-agent Gymnasium environment (one policy moves all robots)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cotransport_env import task
from cotransport_env.checks import as_action, check_render_mode
from cotransport_env.config import TransportConfig
from cotransport_env.rendering import RENDER_MODES, Renderer
from cotransport_env.sim import NonFiniteActionError, ObsLayout, TransportSim

__all__ = ["CoTransportEnv"]


class CoTransportEnv(gym.Env):
    """
    ## Description

    ``N`` spherical robots push one spherical object so that its velocity tracks a velocity
    command, the setting of Wu, Qin, Liu and Jiang, "Quadratic-Programming-based Control of
    Multi-Robot Systems for Cooperative Object Transport". Robots are single integrators
    ``dp_i/dt = v_i``; the object is a double integrator driven by one-sided springs,
    ``dv_o/dt = -k_f sum_i max(D + D_o - |p_i - p_o|, 0) (p_i - p_o)/|p_i - p_o|``. There is no
    friction and no rotation. One policy chooses the velocities of all robots; they are held
    for ``control_dt`` seconds (zero-order hold) while the object is integrated with RK4
    substeps. Works in 1D, 2D and 3D with any ``N >= dim + 1``.

    ## Action Space

    ``Box(-1, 1, (N * dim,), float32)``: robot velocities divided by ``max_robot_speed``,
    row-major (robot 0's components first). Actions outside ``[-1, 1]`` are clipped; a wrong
    shape or a NaN/inf raises ``ValueError`` and leaves the state untouched.

    | Index                  | Action                                  | Unit                 |
    |------------------------|-----------------------------------------|----------------------|
    | ``i*dim + k``          | component ``k`` of robot ``i``'s velocity | ``max_robot_speed`` |

    ## Observation Space

    ``Box(-B, B, ({{OBS_SIZE}},), float64)``, translation-invariant, world frame, SI units.
    The bounds ``B`` are derived from the termination thresholds so that every returned
    observation lies inside the space. Read it through ``env.unwrapped.layout``
    (an :class:`~cotransport_env.sim.ObsLayout`), never through hard-coded indices.

    {{OBSERVATION_TABLE}}

    ## Rewards

    At the end of each control step the reward is the sum of these terms (each one an
    ``info`` key):

    {{REWARD_TERMS}}

    ``info`` holds every term and (batched over sub-envs in the vector env):

    {{INFO_KEYS}}.

    ## Starting State

    A command is drawn from the ``command`` family and the start from ``start``:

    {{STARTS}}

    ## Episode End

    Termination, checked after each control step; ``info["termination_reason"]`` names the
    rule that fired (the first of this list if several did; ``""`` on every other step and at
    reset):

    {{TERMINATION_TABLE}}

    No rule ends an episode that tracks the command within ``tracking_tolerance`` while the
    robots stay in the workspace: an object coasting at a constant command needs no contact,
    and ``max_object_speed`` must exceed the command's speed bound plus ``tracking_tolerance``
    (checked at construction). Truncation: after ``episode_seconds`` (``round(episode_seconds
    / control_dt)`` steps).

    ## Scenarios

    ``scenario`` names a set of knobs where the model-based baseline's assumptions fail
    (:data:`cotransport_env.task.SCENARIOS`, or a scenario of the ``task``; the knobs and their
    validators: :mod:`cotransport_env.knobs`); every knob is also a keyword of its own, which
    wins over the scenario's value. Hidden parameters are drawn per episode after the start
    and the command (so a seed gives every scenario the same start and command) and are not
    observed; ``env.unwrapped.world_state()`` lists them (``episode_contact_gain``, ...: the
    episode's draws, named apart from the config's ``contact_gain``). Controllers built from the config
    (the QP baseline) are given the nominal model.

    {{SCENARIO_TABLE}}

    {{KNOB_TABLE}}

    ## Arguments

    >>> import gymnasium as gym
    >>> env = gym.make("cotransport_env:CoTransport-v1", n_robots=4, dim=3, control_dt=0.01)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, info["termination_reason"]
    ((24,), '')
    >>> env = gym.make("cotransport_env:CoTransport-v1", command="paper", start="paper")
    >>> env.unwrapped.world_state()["object_pos"]  # before reset: zeros
    array([0., 0.])

    Every keyword of :class:`~cotransport_env.config.TransportConfig` (its fields and
    ``task``) is a keyword (or pass ``config=TransportConfig(...)``); an unknown keyword
    raises ``TypeError``.

    | Parameter              | Type           | Default  | Description                                       |
    |------------------------|----------------|----------|---------------------------------------------------|
    | ``n_robots``           | int            | 3        | ``N``, at least ``dim + 1``                       |
    | ``dim``                | int            | 2        | ``n``: 1, 2 or 3                                  |
    | ``robot_radius``       | float          | 0.2      | ``D`` (m)                                         |
    | ``object_radius``      | float          | 0.6      | ``D_o`` (m)                                       |
    | ``contact_gain``       | float          | 30.0     | ``k_f`` (1/s^2)                                   |
    | ``contact_directions`` | (N, dim) array | spread   | ``l_i``; checked against Theorem 1                |
    | ``control_dt``         | float          | 0.05     | action hold period (s)                            |
    | ``physics_dt``         | float or None  | None     | RK4 substep; None: h*sqrt(k_f N) <= 0.3 (0.025 s) |
    | ``max_robot_speed``    | float          | 3.0      | action scale (m/s)                                |
    | ``episode_seconds``    | float          | 20.0     | truncation time (s)                               |
    | ``command``            | str or object  | "circle" | paper, constant, circle, lissajous, random_smooth |
    | ``start``              | str            | "random" | "random" or "paper"                               |
    | ``start_position_noise`` | float        | 0.1      | bound on ``|p_i(0) - p_o(0) - l_i (D + D_o)|`` (m) |
    | ``start_velocity_noise`` | float        | 0.1      | bound on ``|v_o(0)|`` (m/s)                       |
    | ``max_separation``     | float          | 3.0      | termination distance robot-object (m)             |
    | ``max_object_speed``   | float          | 10.0     | termination speed (m/s)                           |
    | ``lost_contact_seconds`` | float or None | 5.0     | termination after this long with no contact while tracking badly (s) |
    | ``tracking_tolerance`` | float        | 0.1      | ``|v_o - v_c|`` below which an episode is tracking well (m/s) |
    | ``action_penalty``     | float          | 0.0      | weight of ``mean(a^2)``                           |
    | ``penetration_penalty``| float          | 0.0      | weight of ``sum_i pen_i``                         |
    | ``termination_penalty``| float          | 1.0      | weight of the termination term                    |
    | ``observe_last_actions`` | int          | 0        | observe the last k actions as commanded (``last_action_<j>``) |
    | ``observe_robot_velocity`` | bool       | False    | observe the robots' velocities as they moved (``robot_vel``) |
    | ``scenario``           | str            | "nominal" | a name of the Scenarios table; its knobs are keywords too |
    | ``task``               | TaskSpec or None | None   | what is observed, rewarded, reported and ends an episode (``cotransport_env.task.BUILTIN``) |
    | ``render_mode``        | str or None    | None     | "rgb_array": (600, 600, 3) uint8 frames; "human": a pygame window |
    | ``backend``            | str or None    | None     | "numba" (compiled), "numpy" (reference) or None: numba where it covers the config |

    ``backend`` does not change what an episode returns (the two agree to 1e-12, the step
    bitwise, a reset within an ulp: ``tests/test_compiled.py``, ``tests/test_compiled_envs.py``);
    numba runs the
    built-in command families, the built-in task and every built-in scenario, numpy everything
    (user command classes, another ``task``). ``env.unwrapped.sim.backend`` says which one
    runs.

    ``task`` is a :class:`cotransport_env.task.TaskSpec`: ``task.BUILTIN`` (the default) with
    entries added or replaced (``task.BUILTIN.extend(observation=(field,))``); the spaces,
    layouts, bounds, info keys and termination reasons follow it. A config with another task
    is not recorded (a task is code; ``TransportConfig.to_record`` says so).

    ## Version History

    - v1: an episode ends only when it does not track the command: the lost-contact rule
      counts only steps with no robot in contact *and* ``|v_o - v_c| >= tracking_tolerance``
      (v0 counted every step without contact, so an object coasting at a constant command
      with the robots 2 mm behind it was "lost" after 5 s with the full termination penalty);
      ``info["termination_reason"]`` names the rule; ``max_object_speed`` must exceed the
      command's speed bound plus ``tracking_tolerance``. ``CoTransport-v0`` is still
      registered (``tracking_tolerance=0`` gives v0's rule exactly). Package 0.4.0 added the
      ``scenario`` keyword and its knobs; the default ``"nominal"`` returns the same episodes
      as before, so the version stays v1. Package 0.5.0 added ``info["termination_code"]``
      (the reason as an int) beside ``termination_reason``; the batched envs report the code
      only (episodes unchanged, still v1). Package 0.7.0 added the observation options
      ``observe_last_actions`` and ``observe_robot_velocity`` (off by default: the
      observation and the episodes are unchanged, still v1).
    - v0: initial release.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 20}

    def __init__(
        self,
        render_mode: str | None = None,
        config: TransportConfig | None = None,
        backend: str | None = None,
        **kwargs,
    ):
        config = TransportConfig.resolve(config, kwargs)
        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self.config = config
        self.sim = TransportSim(config, batch_size=1, backend=backend)
        # The compiled path writes into buffers reused every step (and reads info from them)
        # when the info keys are the built-in ones; anything else takes the generic path.
        self._out = None
        if (
            self.sim.backend == "numba"
            and self.sim.declaration.info_fields is task.builtin().info_fields
        ):
            self._out = self.sim.step_buffers()
        self.layout: ObsLayout = self.sim.layout
        self.metadata = {**self.metadata, "render_fps": 1.0 / config.control_dt}
        n, d = config.n_robots, config.dim
        self._action_shape = (n * d,)
        self._batch_shape = (1, n * d)
        # float32: SB3 warns on float64 action spaces (cast errors in its buffers).
        self.action_space = spaces.Box(-1.0, 1.0, self._action_shape, dtype=np.float32)
        bound = self.sim.observation_bounds()
        self.observation_space = spaces.Box(-bound, bound, dtype=np.float64)
        self._needs_reset = True
        # Renderer imports pygame; with render_mode=None nothing rendering-related is built.
        self.renderer: Renderer | None = None
        if render_mode is not None:
            self.renderer = Renderer(config, render_mode, fps=self.metadata["render_fps"])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        start = self.sim.reset(0, self.np_random)
        self._needs_reset = False
        if self.renderer is not None:
            self.renderer.reset(self.sim.object_pos[0])
            if self.render_mode == "human":
                self.render()
        return start.observation()[0], start.info_row(0, None)

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (and after an episode ends)")
        a = as_action(action, self._action_shape)
        out = self._out
        try:
            if out is not None:
                self.sim.act_into(a.reshape(self._batch_shape), out)
            else:
                res = self.sim.act(a.reshape(self._batch_shape))
        except NonFiniteActionError:
            raise ValueError(f"action must be finite, got {a}") from None
        if out is not None:
            terminated, truncated = bool(out.terminated[0]), bool(out.truncated[0])
            obs, reward, info = (
                out.obs[0].copy(),
                float(out.reward[0]),
                self.sim.info_row_from(0, out),
            )
        else:
            terminated, truncated = bool(res.terminated[0]), bool(res.truncated[0])
            obs, reward, info = res.observation[0], float(res.reward[0]), self.sim.info_row(0, res)
        self._needs_reset = terminated or truncated
        if self.renderer is not None:
            self.renderer.record(self.sim.object_pos[0])
            if self.render_mode == "human":
                self.render()
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The current scene: an ``(H, W, 3)`` uint8 frame for ``"rgb_array"``, ``None`` for
        ``"human"`` (shown in a pygame window). See :mod:`cotransport_env.rendering`."""
        if self.renderer is None:
            gym.logger.warn(
                "render() called without a render_mode; make the env with "
                'render_mode="rgb_array" or "human"'
            )
            return None
        sim = self.sim
        return self.renderer.render(
            sim.robot_pos[0], sim.object_pos[0], sim.object_vel[0], sim.command_vel[0], sim.time[0]
        )

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()

    def world_state(self) -> dict[str, np.ndarray]:
        """A copy of the world (absolute positions, velocities, time, steps, command
        parameters; see :meth:`TransportSim.world_state`), for plots and tests."""
        return self.sim.world_state(0)


CoTransportEnv.__doc__ = task.fill_docstring(CoTransportEnv.__doc__)
