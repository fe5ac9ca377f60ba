"""FailoverQPController: the paper's controller, with a new formation once a robot stops.

Under ``robot_failure`` (scenario ``"failure"``) one robot holds still from a hidden step on.
The paper's controller keeps every robot on its constant direction ``l_i``: the robots left
can then only push the object inside the cone of their own two directions (in 2D, 120 degrees
of the circle), while the force a circling command needs turns all the way round, so the
object drifts off the command about two thirds of the time (the tuned QP's tracking error
after the failing step is about 0.30 m/s on the study's episodes).

This controller sees which robot stopped from the robots' measured velocities
(``observe_robot_velocity``): a robot whose measured speed is at most ``still_speed`` while
another one moves faster than ``moving_speed`` has failed (at reset every robot is still, so
none is taken for failed). Under velocity noise the observation must also carry the last
``action_delay[1] + 1`` actions (``observe_last_actions``; :func:`failover_config` adds them),
and the robot must also have been sent faster than
``commanded_speed`` by every action the robots can have held over the last step (under a delay
of ``d`` steps the one sent ``d + 1`` steps ago): under velocity noise a healthy robot sent
slowly can read as still, one sent that fast cannot; and a robot taken for failed is then sent
at least that fast (it does not move if it has failed; if it has not, the next observation
shows it moving). Until a robot is taken for failed it is
:class:`baselines.qp_controller.QPController`, action for action. The detection holds no
state: it is decided on each observation (``tests/test_failover.py`` counts its misses under
noise and a delay, scenario ``"hard"``). From then on the ``m = N - 1`` robots left drop their fixed directions and
form a fan behind the object, centred on the acceleration the paper's law asks for,
``a* = dv_c - k_v (v_o - v_c)`` (the force equation (8) allocates): robot ``r`` (in order of
angle around the object) takes the direction ``l_r = -R(delta_r) a*/|a*|`` with ``delta_r``
evenly spaced in ``[-half_angle, half_angle]``, and the penetration ``s = |a*| / (k_f sum_r
cos delta_r)``, so that the contact force ``k_f s sum_r R(delta_r) a*/|a*|`` is ``a*`` (a
robot's push is ``-k_f s l_r``, equation (3)). Each robot tracks its place ``p_o + l_r (D +
D_o - s)`` with equation (12) (``s`` at most ``max_push`` of the contact distance, so that a
place never crosses the object's centre), but a robot more than ``step_angle`` away from it goes round the
object instead of through it: it tracks a point ``step_angle`` further along its way at
``clearance`` outside the contact distance (without pushing), on the side it is on, never
across the front of the object (the side ``a*`` points to).

Not in the paper: Section III keeps the directions fixed, and its Theorem 1 needs ``N >= n +
1`` robots pushing. This is the baseline of the ``failure`` preset with the information the
learners there observe (the study's learners see the robots' velocities too). Planar (``dim
== 2``) only; the detection needs ``observe_robot_velocity`` (``ValueError`` otherwise).
"""

from __future__ import annotations

import math

import numpy as np

from baselines.qp_controller import QPController, observation_batch
from cotransport_env.config import TransportConfig

__all__ = ["FailoverQPController", "failover_config"]


def failover_config(config: TransportConfig) -> TransportConfig:
    """``config`` observing the robots' velocities (what the failover needs) and, under
    velocity noise, the last ``action_delay[1] + 1`` actions (every one the robots can have
    held over the last step: what tells a robot sent slowly from a stopped one there);
    ``ValueError`` for a config without robot failures or not planar."""
    if not isinstance(config, TransportConfig):
        raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
    if not config.robot_failure:
        raise ValueError(
            f"the failover answers a robot failure; scenario {config.scenario!r} has none "
            "(robot_failure=False)"
        )
    if config.dim != 2:
        raise ValueError(f"the failover's formation is planar: dim must be 2, got {config.dim}")
    return config.replace(
        observe_robot_velocity=True,
        observe_last_actions=max(config.observe_last_actions, config.action_delay[1] + 1)
        if config.velocity_noise > 0
        else config.observe_last_actions,
    )


def _angle(name: str, value, upper: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise TypeError(f"{name} must be a number (radians), got {type(value).__name__}")
    value = float(value)
    if not 0.0 < value < upper:
        raise ValueError(f"{name} must be in (0, {upper:.6g}) radians, got {value}")
    return value


def _share(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise TypeError(f"{name} must be a number (a share of the contact distance), got "
                        f"{type(value).__name__}")  # fmt: skip
    value = float(value)
    if not 0.0 < value < 1.0:
        raise ValueError(f"{name} must be in (0, 1) (a share of the contact distance), got {value}")
    return value


def _nonnegative(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value}")
    return value


class FailoverQPController(QPController):
    """The paper's controller with a fan formation of the robots left after one stops (see the
    module docstring). ``config`` must be planar and observe the robots' velocities
    (:func:`failover_config`); the gains and ``regularization``/``solver`` are
    :class:`QPController`'s, whose ``predict`` it keeps (it changes ``robot_velocities``). ``still_speed`` defaults to ``1e-6`` plus the largest measured
    speed of a robot at rest under the config's velocity noise (``3 sqrt(2) velocity_noise``,
    the noise is truncated at 3 sigma); ``moving_speed`` to twice that plus 0.05 m/s;
    ``commanded_speed`` (used under velocity noise) to ``moving_speed`` over the
    lowest speed scale of the config's ``speed_limit_scale``: a healthy robot sent faster moves
    faster than ``moving_speed``, and reads above ``still_speed`` whatever the noise.
    ``max_push`` (default 0.5) bounds each robot's penetration, as a share of the contact
    distance ``D + D_o``. SB3's ``predict`` protocol, like every policy here.

    >>> cfg = TransportConfig(scenario="failure", observe_robot_velocity=True)
    >>> ctrl = FailoverQPController(cfg, velocity_gain=2.0, position_gain=20.0)
    >>> obs = np.zeros(ctrl.layout.size)
    >>> ctrl.predict(obs)[0].shape, int(ctrl.failed_robot(obs[None])[0])  # all still: none
    ((6,), -1)
    """

    def __init__(
        self,
        config: TransportConfig,
        velocity_gain: float = 0.5,
        position_gain: float = 1.0,
        half_angle: float = math.pi / 4,
        step_angle: float = 0.3,
        clearance: float = 0.1,
        still_speed: float | None = None,
        moving_speed: float | None = None,
        commanded_speed: float | None = None,
        max_push: float = 0.5,
        regularization: float = 0.01,
        solver: str = "auto",
    ):
        if not isinstance(config, TransportConfig):
            raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
        if config.dim != 2:
            raise ValueError(f"the failover's formation is planar: dim must be 2, got {config.dim}")
        if not config.observe_robot_velocity:
            raise ValueError(
                "the failover tells a failed robot from the robots' measured velocities: the "
                "config must observe them (failover_config(config), or "
                "config.replace(observe_robot_velocity=True))"
            )
        super().__init__(
            config, velocity_gain, position_gain, regularization=regularization, solver=solver
        )
        self.half_angle = _angle("half_angle", half_angle, math.pi / 2)
        self.step_angle = _angle("step_angle", step_angle, math.pi)
        self.clearance = _nonnegative("clearance", clearance)
        rest = 1e-6 + 3.0 * math.sqrt(2.0) * config.velocity_noise
        self.still_speed = rest if still_speed is None else _nonnegative("still_speed", still_speed)
        moving = 2.0 * self.still_speed + 0.05 if moving_speed is None else moving_speed
        self.moving_speed = _nonnegative("moving_speed", moving)
        if self.moving_speed <= self.still_speed:
            raise ValueError(
                f"moving_speed ({self.moving_speed}) must exceed still_speed ({self.still_speed})"
            )
        if commanded_speed is None:
            commanded_speed = self.moving_speed / config.speed_limit_scale[0]
        self.commanded_speed = _nonnegative("commanded_speed", commanded_speed)
        if self.commanded_speed >= config.max_robot_speed:
            raise ValueError(
                f"commanded_speed ({self.commanded_speed}) must be below max_robot_speed "
                f"({config.max_robot_speed}): no robot could be sent faster"
            )
        low, high = config.action_delay
        if config.velocity_noise > 0 and config.observe_last_actions < high + 1:
            raise ValueError(
                f"under velocity noise the failover tells a robot sent slowly from a stopped one "
                f"by every action it can have held over the last step: observe_last_actions must "
                f"be >= action_delay[1] + 1 = {high + 1}, got {config.observe_last_actions} "
                "(failover_config(config) sets it)"
            )
        # The last actions the robots can have held over the last step (under a delay d,
        # last_action_{d + 1}), checked under velocity noise only (without noise a robot at
        # rest reads exactly zero).
        self.held = tuple(range(low + 1, high + 2)) if config.velocity_noise > 0 else ()
        self.max_push = _share("max_push", max_push)
        # The fan's angles around -a*/|a*|, in order of angle (a planar config has N >= 3
        # robots, so at least two are left).
        self.fan = self.half_angle * np.linspace(-1.0, 1.0, config.n_robots - 1)

    def failed_robot(self, observation) -> np.ndarray:
        """The robot each observation ``(size,)`` or ``(B, size)`` shows stopped, ``(B,)``
        (-1 for none): the one robot at most ``still_speed`` (and, under velocity noise, sent
        faster than ``commanded_speed`` by every action it can have held over the last step)
        while another moves faster than ``moving_speed``."""
        obs, _ = observation_batch(
            observation,
            self.layout.size,
            f"observation must have shape ({{size}},) or (n_envs, {{size}}) for n_robots="
            f"{self.config.n_robots}, dim=2, observe_robot_velocity=True, observe_last_actions="
            f"{self.config.observe_last_actions}",
        )
        return self._failed(self.layout.unpack(obs))

    def _failed(self, parts: dict) -> np.ndarray:
        """:meth:`failed_robot` of unpacked, checked observations."""
        speed = np.linalg.norm(parts["robot_vel"], axis=-1)
        still = speed <= self.still_speed
        for j in self.held:
            sent = parts[f"last_action_{j}"] * self.config.max_robot_speed
            still &= np.linalg.norm(sent, axis=-1) > self.commanded_speed
        one = (still.sum(axis=1) == 1) & (speed.max(axis=1) > self.moving_speed)
        return np.where(one, still.argmax(axis=1), -1)

    def robot_velocities(self, observation: np.ndarray) -> np.ndarray:
        """Physical robot velocities ``(B, N, 2)`` for observations ``(B, size)``: the law's,
        with the fan formation on the rows that show a failed robot."""
        vel = super().robot_velocities(observation)
        parts = self.layout.unpack(observation)
        failed = self._failed(parts)
        rows = np.flatnonzero(failed >= 0)
        if rows.size == 0:
            return vel
        cfg = self.config
        parts = {name: part[rows] for name, part in parts.items()}
        k, n_rows = failed[rows], rows.size
        accel = parts["command_acc"] - self.velocity_gain * parts["tracking_error"]
        size = np.linalg.norm(accel, axis=1)
        # With no acceleration asked for, the fan faces the way the command goes.
        command = parts["command_vel"]
        fallback = np.where(
            (np.linalg.norm(command, axis=1) > 0)[:, None], command, np.array([1.0, 0.0])
        )
        facing = np.where((size > 0)[:, None], accel, fallback)
        facing = facing / np.linalg.norm(facing, axis=1, keepdims=True)
        behind = np.arctan2(-facing[:, 1], -facing[:, 0])  # the fan's centre direction
        # The robots left, then their angles around the object relative to the centre, kept
        # in (-pi, pi] so that none is sent across the front (angle pi).
        others = np.argsort(np.arange(cfg.n_robots)[None] == k[:, None], axis=1, kind="stable")
        left = others[:, :-1]  # (F, m)
        every = np.arange(n_rows)[:, None]
        rel = parts["robot_rel_pos"][every, left]  # (F, m, 2)
        relative = np.angle(np.exp(1j * (np.arctan2(rel[..., 1], rel[..., 0]) - behind[:, None])))
        rank = np.argsort(np.argsort(relative, axis=1, kind="stable"), axis=1)
        offset = self.fan[rank]  # each robot's place in the fan, in its order of angle
        push = size / (cfg.contact_gain * np.cos(self.fan).sum())  # s of every robot left
        push = np.minimum(push, self.max_push * cfg.contact_radius)
        way = offset - relative
        far = np.abs(way) > self.step_angle
        angle = behind[:, None] + np.where(far, relative + np.sign(way) * self.step_angle, offset)
        radius = np.where(far, cfg.contact_radius + self.clearance,
                          cfg.contact_radius - push[:, None])  # fmt: skip
        place = radius[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
        new = -self.position_gain * (rel - place) + parts["object_vel"][:, None, :]
        vel[rows[:, None], left] = new
        if self.held:  # send the robot taken for failed fast enough to be told apart next time
            mine = vel[rows, k]
            fast = np.linalg.norm(mine, axis=1, keepdims=True)
            way = np.where(fast > 0, mine / np.where(fast > 0, fast, 1.0), [1.0, 0.0])
            probe = 2.0 * self.commanded_speed
            vel[rows, k] = np.where(fast < probe, probe * way, mine)
        return vel

    def __repr__(self) -> str:
        return (
            f"FailoverQPController(velocity_gain={self.velocity_gain}, position_gain="
            f"{self.position_gain}, half_angle={self.half_angle:.6g}, step_angle="
            f"{self.step_angle:.6g}, clearance={self.clearance:g})"
        )
