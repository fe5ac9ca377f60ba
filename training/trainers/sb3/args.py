"""The options of SB3's trainer (``python -m training.train_ppo``): one typed dataclass whose
fields' ``help`` become ``--help`` (read by :mod:`~.checks` and :mod:`~.train`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from cotransport_env.task import SCENARIO_NAMES
from training.runs.record import MODES as RECORD_MODES
from training.trainers.common import MAX_SEED

#: The modes of ``train_ppo``: PPO's (each a run-record mode) and ``sac``, SAC on the
#: single-agent env (its runs are recorded as mode ``single`` with ``"algorithm": "sac"``).
MODES = (*RECORD_MODES, "sac")


@dataclass
class Args:
    """Options of ``train_ppo``; each field's ``help`` is its ``--help`` text."""

    mode: str = field(default="single", metadata={"help": "what is trained", "choices": MODES})
    seed: int = field(
        default=0,
        metadata={"help": f"seed of the learner and of the training envs (0..{MAX_SEED})"},
    )
    out: Path | None = field(
        default=None,
        metadata={"help": "run folder (default runs/<mode>-<seed>; with --resume: its run)"},
    )
    overwrite: bool = field(
        default=False, metadata={"help": "empty a non-empty run folder --out before training"}
    )
    config: Path | None = field(
        default=None,
        metadata={"help": "hyperparameter JSON (default training/configs/<mode>.json)"},
    )
    total_timesteps: int | None = field(
        default=None,
        metadata={"help": "env-steps to train, the run's total (override the config)"},
    )
    n_envs: int | None = field(
        default=None, metadata={"help": "parallel env copies (override the config)"}
    )
    control_dt: float = field(default=0.05, metadata={"help": "env control period (s)"})
    scenario: str = field(
        default="nominal",
        metadata={
            "help": "the task's scenario, of training and of the training-time evaluation "
            "(cotransport_env.task.SCENARIOS); residual mode: its tuned gains",
            "choices": SCENARIO_NAMES,
        },
    )
    env_kwargs: str = field(
        default="{}",
        metadata={
            "help": "JSON object of further TransportConfig fields (not control_dt, scenario)"
        },
    )
    observe_others: bool = field(
        default=False,
        metadata={"help": "multi and mappo modes: agents also see the other robots"},
    )
    gains: Path | None = field(
        default=None,
        metadata={
            "help": "residual mode: QP gains JSON (default: the tuned gains for --control-dt "
            "and --scenario, training/configs/tuned_gains*.json)"
        },
    )
    predictor: bool = field(
        default=False,
        metadata={
            "help": "residual mode: the base controller is the QP + predictor "
            "(baselines.predictor) with its tuned gains and delay (default file "
            "training/configs/tuned_gains_predictor_<scenario>.json); needs --env-kwargs "
            "observe_last_actions >= its delay"
        },
    )
    failover: bool = field(
        default=False,
        metadata={
            "help": "residual mode: the base controller is the QP + failover "
            "(baselines.failover) with its tuned gains (default file "
            "training/configs/tuned_gains_failover_<scenario>.json); needs a planar scenario "
            "with robot failures and --env-kwargs observe_robot_velocity"
        },
    )
    resume: Path | None = field(
        default=None,
        metadata={
            "help": "checkpoint .zip of one of your own runs to continue (stats beside it; "
            "trusted input: it is unpickled)"
        },
    )
    progress_bar: bool = field(default=True, metadata={"help": "SB3's progress bar"})
    tensorboard: bool = field(default=False, metadata={"help": "log to <out>/tb"})
    eval_freq: int | None = field(
        default=None, metadata={"help": "env-steps between evals (override the config)"}
    )
    n_eval_episodes: int | None = field(
        default=None, metadata={"help": "episodes per evaluation (override the config)"}
    )
    checkpoint_freq: int = field(
        default=100_000, metadata={"help": "env-steps between checkpoints"}
    )
    critic_warmup_steps: int | None = field(
        default=None,
        metadata={
            "help": "env-steps of critic-only training (override the config's, which must set it)"
        },
    )
    normalization_freeze_steps: int | None = field(
        default=None,
        metadata={
            "help": "env-steps after which the VecNormalize statistics are fixed "
            "(override the config's, which must set it)"
        },
    )
    verbose: int = field(default=0, metadata={"help": "SB3 verbosity", "choices": (0, 1, 2)})


# Options that must be whole numbers >= 1 when given.
POSITIVE_INT_OPTIONS = (
    "total_timesteps", "n_envs", "eval_freq", "n_eval_episodes", "checkpoint_freq",
)  # fmt: skip
