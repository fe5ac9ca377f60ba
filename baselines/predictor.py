"""PredictorQPController: the paper's controller with a predictor for delayed actions.

Under an action delay of ``d`` control steps (scenario ``"delayed"``), the action sent now is
held by the robots ``d`` steps later, while the ``d`` actions sent before it are still on
their way. The plain controller acts on the state it observes; this one acts on the state
the world will be in when its action arrives (the classical predictor for an input delay,
Smith 1957): it rolls the nominal model (:func:`cotransport_env.dynamics.step_zoh`, the
paper's contact model with the config's ``contact_gain``, no drag, no force) forward ``d``
steps over the pending actions, which the observation carries with ``observe_last_actions
>= d`` (``last_action_d`` is held next, ``last_action_1`` last), moves the command to the
same time to first order (``v_c + d dt dv_c/dt``), and applies the paper's law
(:class:`baselines.qp_controller.QPController`) to that predicted observation.

The delay of an episode is hidden (drawn in ``action_delay``); ``delay`` is the one assumed,
chosen with the gains by ``training.gain_search --predictor``. With ``delay=0`` it is the
plain controller, action for action.
"""

from __future__ import annotations

import numpy as np

from baselines.qp_controller import QPController, observation_batch
from cotransport_env import task
from cotransport_env.config import TransportConfig
from cotransport_env.dynamics import step_zoh
from cotransport_env.sim import ObsLayout

__all__ = ["PredictorQPController", "predictor_config"]


def predictor_config(config: TransportConfig) -> TransportConfig:
    """``config`` observing the pending actions of its longest delay (what the predictor needs,
    whatever delay it assumes); ``ValueError`` for a config without an action delay."""
    if config.action_delay[1] == 0:
        raise ValueError(
            f"the predictor compensates an action delay; scenario {config.scenario!r} has none "
            "(action_delay=(0, 0))"
        )
    return config.replace(
        observe_last_actions=max(config.observe_last_actions, config.action_delay[1])
    )


class PredictorQPController:
    """The paper's controller on the state predicted ``delay`` steps ahead over the pending
    actions (see the module docstring). ``config`` must observe at least ``delay`` past
    actions (``observe_last_actions``); the gains are :class:`QPController`'s. SB3's
    ``predict`` protocol, like every policy here.

    >>> cfg = TransportConfig(scenario="delayed", observe_last_actions=2)
    >>> ctrl = PredictorQPController(cfg, delay=2, velocity_gain=8.0, position_gain=16.0)
    >>> ctrl.predict(np.zeros(ObsLayout(3, 2, task.BUILTIN.observed(cfg)).size))[0].shape
    (6,)
    """

    def __init__(self, config: TransportConfig, delay: int, **gains):
        if not isinstance(config, TransportConfig):
            raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
        if isinstance(delay, bool) or not isinstance(delay, int | np.integer):
            raise TypeError(f"delay must be an int (control steps), got {type(delay).__name__}")
        if not 0 <= delay <= config.observe_last_actions:
            raise ValueError(
                f"delay must be in [0, observe_last_actions={config.observe_last_actions}] "
                f"(the predictor rolls over the pending actions, which the observation must "
                f"carry: config.replace(observe_last_actions={max(int(delay), 0)})), got {delay}"
            )
        self.config = config
        self.delay = int(delay)
        self.law = QPController(config, **gains)
        self.velocity_gain, self.position_gain = self.law.velocity_gain, self.law.position_gain
        self.layout = ObsLayout(config.n_robots, config.dim, task.of(config).observed(config))

    def predicted_observation(self, obs: np.ndarray) -> np.ndarray:
        """The observations ``(B, size)`` as the nominal model predicts them ``delay`` steps
        ahead (the fixed fields; the options' fields are copied unchanged)."""
        cfg, lay = self.config, self.layout
        parts = lay.unpack(obs)
        rel = parts["robot_rel_pos"]
        robot = rel.copy()
        origin = np.zeros((obs.shape[0], cfg.dim))
        vel = parts["object_vel"].copy()
        for j in range(self.delay, 0, -1):  # the oldest pending action is held first
            held = parts[f"last_action_{j}"] * cfg.max_robot_speed
            robot, origin, vel = step_zoh(
                robot, origin, vel, held, cfg.control_dt, cfg.n_substeps, cfg.contact_radius,
                cfg.contact_gain,
            )  # fmt: skip
        out = obs.copy()
        command = parts["command_vel"] + self.delay * cfg.control_dt * parts["command_acc"]
        out[:, lay.robot_rel_pos] = (robot - origin[:, None, :]).reshape(obs.shape[0], -1)
        out[:, lay.object_vel] = vel
        out[:, lay.command_vel] = command
        out[:, lay.tracking_error] = vel - command
        return out

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """``(actions, None)``: the law's actions on :meth:`predicted_observation`."""
        obs, single = observation_batch(
            observation,
            self.layout.size,
            f"observation must have shape ({{size}},) or (n_envs, {{size}}) for n_robots="
            f"{self.config.n_robots}, dim={self.config.dim}, observe_last_actions="
            f"{self.config.observe_last_actions}",
        )
        act, _ = self.law.predict(self.predicted_observation(obs) if self.delay else obs)
        return (act[0] if single else act), None

    def __repr__(self) -> str:
        return (
            f"PredictorQPController(delay={self.delay}, velocity_gain={self.velocity_gain}, "
            f"position_gain={self.position_gain})"
        )
