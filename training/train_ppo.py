"""Train PPO (stable-baselines3) on the cooperative-transport task.

    python -m training.train_ppo --mode single --seed 0 --out runs/single-0
    cotransport-train --mode residual --total-timesteps 200000
    cotransport-train --mode multi --resume runs/multi-0/checkpoints/rl_model_100000_steps.zip

Modes: ``single`` (one policy moves all robots, CoTransport-v0), ``multi`` (parameter-sharing
PPO: every robot of every copy is one row of the batch, through the agent-flattening adapter),
``residual`` (the action is the tuned QP baseline's action plus a learned residual that starts
at zero). Hyperparameters come from ``training/configs/<mode>.json``; command-line values
override them. Each run writes into ``--out``: ``args.json``, ``final_model.zip``,
``best_model.zip``, ``vecnormalize.pkl`` (final) and ``vecnormalize_best.pkl`` (with the best
model), ``evaluations.npz`` and ``eval_log.csv`` (EvalCallback's log), ``checkpoints/``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
# The training-time evaluation env's seeds (EVAL_ENV_SEED + seed + k): disjoint from the
# training envs' (seed + k) and from the comparison suite's (training.evaluation).
EVAL_ENV_SEED = 10_000
MODES = ("single", "multi", "residual")


@dataclass
class Args:
    """Options of ``train_ppo``; each field's ``help`` is its ``--help`` text."""

    mode: str = field(default="single", metadata={"help": f"one of {MODES}"})
    seed: int = field(default=0, metadata={"help": "seed of PPO and of the training envs"})
    out: Path | None = field(
        default=None, metadata={"help": "run folder (default runs/<mode>-<seed>)"}
    )
    config: Path | None = field(
        default=None,
        metadata={"help": "hyperparameter JSON (default training/configs/<mode>.json)"},
    )
    total_timesteps: int | None = field(
        default=None, metadata={"help": "env-steps to train (override the config)"}
    )
    n_envs: int | None = field(
        default=None, metadata={"help": "parallel env copies (override the config)"}
    )
    control_dt: float = field(default=0.05, metadata={"help": "env control period (s)"})
    env_kwargs: str = field(
        default="{}", metadata={"help": "JSON of further TransportConfig keywords"}
    )
    observe_others: bool = field(
        default=False, metadata={"help": "multi mode: agents also see the other robots"}
    )
    gains: Path | None = field(
        default=None,
        metadata={
            "help": "residual mode: QP gains JSON (default training/configs/tuned_gains.json)"
        },
    )
    resume: Path | None = field(
        default=None, metadata={"help": "checkpoint .zip to continue from (stats beside it)"}
    )
    progress_bar: bool = field(default=True, metadata={"help": "SB3's progress bar"})
    tensorboard: bool = field(default=False, metadata={"help": "log to <out>/tb"})
    eval_freq: int | None = field(default=None, metadata={"help": "env-steps between evals"})
    checkpoint_freq: int = field(
        default=100_000, metadata={"help": "env-steps between checkpoints"}
    )
    verbose: int = field(default=0, metadata={"help": "SB3 verbosity"})


def parse_args(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if isinstance(f.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default,
                                help=f.metadata["help"])  # fmt: skip
            continue
        # Annotations are strings here (postponed evaluation): "Path | None", "int", ...
        annotation = str(f.type)
        conv = next(
            (
                t
                for name, t in (("Path", Path), ("int", int), ("float", float))
                if name in annotation
            ),
            str,
        )
        parser.add_argument(flag, type=conv, default=f.default,
                            help=f"{f.metadata['help']} (default: {f.default})")  # fmt: skip
    ns = parser.parse_args(argv)
    return Args(**vars(ns))


def load_hyperparameters(args: Args) -> dict[str, Any]:
    path = args.config or CONFIG_DIR / f"{args.mode}.json"
    hp = {k: v for k, v in json.loads(Path(path).read_text()).items() if not k.startswith("_")}
    if args.total_timesteps is not None:
        hp["total_timesteps"] = args.total_timesteps
    if args.n_envs is not None:
        hp["n_envs"] = args.n_envs
    if args.eval_freq is not None:
        hp["eval_freq"] = args.eval_freq
    return hp


def env_config(args: Args):
    from cotransport_env import TransportConfig

    try:
        extra = json.loads(args.env_kwargs)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--env-kwargs must be a JSON object, got {args.env_kwargs!r}") from exc
    if not isinstance(extra, dict):
        raise ValueError(f"--env-kwargs must be a JSON object, got {args.env_kwargs!r}")
    return TransportConfig.from_kwargs(control_dt=args.control_dt, **extra)


def load_gains(path: Path | None) -> dict[str, float]:
    path = path or CONFIG_DIR / "tuned_gains.json"
    data = json.loads(Path(path).read_text())
    return {k: float(data[k]) for k in ("velocity_gain", "position_gain")}


def make_venv(args: Args, hp: dict, config, n_envs: int, gains: dict | None):
    """The raw (un-normalised) SB3 VecEnv for ``args.mode``."""
    from baselines.qp_controller import QPController
    from cotransport_env.sb3 import CoTransportMultiAgentSB3VecEnv, CoTransportSB3VecEnv
    from training.residual import ResidualVecEnv

    if args.mode == "multi":
        return CoTransportMultiAgentSB3VecEnv(
            num_copies=n_envs, config=config, observe_others=args.observe_others
        )
    venv = CoTransportSB3VecEnv(num_envs=n_envs, config=config)
    if args.mode == "residual":
        venv = ResidualVecEnv(venv, QPController(config, **gains), scale=hp["residual_scale"])
    return venv


def main(args: Args) -> Path:
    import torch

    torch.set_num_threads(1)  # two threads on two cores oversubscribe them, up to 10x slower
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from training.residual import zero_init_policy

    if args.mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {args.mode!r}")
    hp = load_hyperparameters(args)
    config = env_config(args)
    gains = load_gains(args.gains) if args.mode == "residual" else None
    out = Path(args.out or f"runs/{args.mode}-{args.seed}")
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "hyperparameters": hp,
        "env_config": {k: repr(v) for k, v in config.to_kwargs().items()},
        "gains": gains,
    }
    (out / "args.json").write_text(json.dumps(record, indent=2) + "\n")

    venv = VecMonitor(make_venv(args, hp, config, hp["n_envs"], gains))
    eval_venv = VecMonitor(make_venv(args, hp, config, min(hp["n_eval_episodes"], 8), gains))
    if args.resume is not None:
        stats = _stats_beside(Path(args.resume))
        venv = VecNormalize.load(str(stats), venv)
        eval_venv = VecNormalize.load(str(stats), eval_venv)
    else:
        venv = VecNormalize(venv, gamma=hp["gamma"])
        eval_venv = VecNormalize(eval_venv, gamma=hp["gamma"])
    eval_venv.training = False
    eval_venv.norm_reward = False
    venv.seed(args.seed)

    if args.resume is not None:
        model = PPO.load(str(args.resume), env=venv, device="cpu")
    else:
        model = PPO(
            "MlpPolicy",
            venv,
            n_steps=hp["n_steps"],
            batch_size=hp["batch_size"],
            n_epochs=hp["n_epochs"],
            learning_rate=_learning_rate(hp),
            gamma=hp["gamma"],
            gae_lambda=hp["gae_lambda"],
            clip_range=hp["clip_range"],
            ent_coef=hp["ent_coef"],
            max_grad_norm=hp["max_grad_norm"],
            policy_kwargs={"net_arch": hp["net_arch"], "log_std_init": hp["log_std_init"]},
            seed=args.seed,
            device="cpu",
            verbose=args.verbose,
            tensorboard_log=str(out / "tb") if args.tensorboard else None,
        )
        if args.mode == "residual":
            zero_init_policy(model)

    class SaveStatsOnBest(BaseCallback):
        def _on_step(self) -> bool:
            venv.save(str(out / "vecnormalize_best.pkl"))
            return True

    class SeededEvalCallback(EvalCallback):
        """Every evaluation plays the same seeded episodes, so that the best-model choice
        compares policies, not episodes."""

        def _on_step(self) -> bool:
            if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
                self.eval_env.seed(EVAL_ENV_SEED + args.seed)
            return super()._on_step()

    # Budgets and frequencies are in env-steps (steps of the team). In multi mode SB3 counts
    # one step per batch row (copies x robots), so they are scaled by the number of robots,
    # and every evaluation row (agent of a copy) plays exactly one episode.
    rows_per_step = config.n_robots if args.mode == "multi" else 1
    batch = venv.num_envs // rows_per_step
    n_eval = eval_venv.num_envs if args.mode == "multi" else hp["n_eval_episodes"]
    eval_cb = SeededEvalCallback(
        eval_venv,
        callback_on_new_best=SaveStatsOnBest(),
        n_eval_episodes=n_eval,
        eval_freq=max(1, hp["eval_freq"] // batch),
        log_path=str(out),
        best_model_save_path=str(out),
        deterministic=True,
        verbose=args.verbose,
    )
    ckpt_cb = CheckpointCallback(
        save_freq=max(1, args.checkpoint_freq // batch),
        save_path=str(out / "checkpoints"),
        save_vecnormalize=True,
    )
    t0 = time.perf_counter()
    model.learn(
        total_timesteps=hp["total_timesteps"] * rows_per_step,
        callback=[eval_cb, ckpt_cb],
        progress_bar=args.progress_bar,
        reset_num_timesteps=args.resume is None,
    )
    wall = time.perf_counter() - t0
    model.save(str(out / "final_model.zip"))
    venv.save(str(out / "vecnormalize.pkl"))
    if not (out / "best_model.zip").exists():  # no evaluation ran (very short run)
        model.save(str(out / "best_model.zip"))
        venv.save(str(out / "vecnormalize_best.pkl"))
    _write_eval_log(out)
    summary = {
        "env_steps": int(model.num_timesteps) // rows_per_step,
        "sb3_timesteps": int(model.num_timesteps),
        "wall_seconds": wall,
    }
    (out / "train_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return out


def _learning_rate(hp: dict):
    """``learning_rate`` constant, or decayed linearly to 0 with ``"lr_schedule": "linear"``
    (SB3 passes the remaining progress, 1 -> 0)."""
    lr, schedule = float(hp["learning_rate"]), hp.get("lr_schedule", "constant")
    if schedule == "constant":
        return lr
    if schedule == "linear":
        return lambda progress_remaining: lr * progress_remaining
    raise ValueError(f"lr_schedule must be 'constant' or 'linear', got {schedule!r}")


def _stats_beside(checkpoint: Path) -> Path:
    """CheckpointCallback saves ``rl_model_<n>_steps.zip`` next to
    ``rl_model_vecnormalize_<n>_steps.pkl``."""
    if not checkpoint.exists():
        raise ValueError(f"--resume: no such checkpoint {checkpoint}")
    name = checkpoint.name.replace("rl_model_", "rl_model_vecnormalize_").replace(".zip", ".pkl")
    stats = checkpoint.with_name(name)
    if not stats.exists():
        raise ValueError(f"--resume: normalisation statistics {stats} not found")
    return stats


def _write_eval_log(out: Path) -> None:
    import numpy as np

    path = out / "evaluations.npz"
    if not path.exists():
        return
    data = np.load(path)
    with open(out / "eval_log.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["timesteps", "mean_return", "std_return", "mean_length"])
        for t, r, n in zip(data["timesteps"], data["results"], data["ep_lengths"], strict=True):
            w.writerow([int(t), float(np.mean(r)), float(np.std(r)), float(np.mean(n))])


def cli() -> None:
    """Console-script entry point (``cotransport-train``)."""
    print(main(parse_args()))


if __name__ == "__main__":
    cli()
