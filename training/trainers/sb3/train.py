"""Train PPO (stable-baselines3) on the cooperative-transport task.

    python -m training.train_ppo --mode single --seed 0 --out runs/single-0
    cotransport-train --mode residual --total-timesteps 200000
    cotransport-train --mode multi --resume runs/multi-0/checkpoints/rl_model_100000_steps.zip

Modes: ``single`` (one policy moves all robots, the Gymnasium env ``cotransport_env.ENV_ID``,
CoTransport-v1), ``multi`` (parameter-sharing PPO: every robot of every copy is one row of the
batch, through the agent-flattening adapter; actor and critic see the robot's own
observation), ``mappo`` (the same shared actor with a centralised critic that also sees the
global state, ``training.mappo``), ``residual`` (the action is the tuned QP baseline's action
plus a learned residual that starts at zero), ``recurrent`` (sb3-contrib's ``RecurrentPPO`` with
``MlpLstmPolicy`` on the env of ``single``: an LSTM whose state is carried within an episode
and reset at its start; exported, actor LSTM and head, as data like the others), ``sac``
(off-policy: soft actor-critic on the single mode's env, stable-baselines3's ``SAC``; its actor
is exported as a ``SquashedGaussianMlp`` policy file, its run recorded as mode ``single`` with
``"algorithm": "sac"``; a resumed SAC run starts with an empty replay buffer (the model zips do
not hold it: a million transitions are about 150 MB) and trains on what it collects from then
on). Hyperparameters come from
``training/configs/<mode>.json``; command-line values override them. ``--scenario`` (a name
of ``cotransport_env.task.SCENARIO_NAMES``, default ``nominal``) sets the task of training
and of the training-time evaluation, and in residual mode which tuned gains the base
controller uses (``training.gains.tuned_gains_path``).

The training-time evaluation (every ``eval_freq`` env-steps) plays the policy that
``training.policies.load_run`` would load from the run at that moment (the exported actor
and statistics, in numpy) on one episode per seed ``EVAL_ENV_SEED + seed + k``,
``k < n_eval_episodes``; the highest mean return is the best model. ``evaluations.npz`` and
``eval_log.csv`` record each evaluation's returns, lengths, mean tracking errors and the
training wall time.

Run folders. ``--out`` belongs to one run: a non-empty folder is refused unless
``--overwrite``, which empties it once every argument has been checked, and only a folder
``train_ppo`` wrote: its ``args.json`` is a run record (``training.runs.read_record``, or the
old format) and it holds nothing a run does not write (anything else is listed in the error);
nor is it emptied when ``--config`` or ``--gains`` lies inside it. Nothing is written before
every argument, file and optional package has been checked, and ``--out`` has been tried
(a folder that cannot be created is a usage error). A run writes ``args.json`` (the run
record: arguments, hyperparameters, the env config as data, gains, a ``run_id``), the policy
as safe files for ``training.policies.load_run`` (``best`` and ``final``), ``final_model.zip``
/ ``best_model.zip`` with ``vecnormalize.pkl`` / ``vecnormalize_best.pkl`` (stable-baselines3's
zips and pickles, kept only for ``--resume``: they execute code when loaded, so resume only your
own runs), ``evaluations.npz`` and ``eval_log.csv`` (the seeded evaluations), ``checkpoints/``,
``tb/`` (``--tensorboard``) and ``train_summary.json``. Every file is written atomically
(temporary file, then rename).

Resume. ``--resume <run>/checkpoints/rl_model_<n>_steps.zip`` (or ``<run>/final_model.zip``,
``<run>/best_model.zip``) continues in that run's own folder (``--out`` omitted or the same
folder; ``--overwrite`` is refused). The new invocation must match the run record: mode, seed,
observe_others, the env config (``--scenario`` included), the gains and every hyperparameter;
only
``--total-timesteps`` (the run's total, not an increment: it must exceed the steps already
done), ``--eval-freq``, ``--checkpoint-freq``, ``--progress-bar``, ``--tensorboard`` and
``--verbose`` may differ (``--config`` and ``--gains`` may name other files holding the same
values). The checkpoint itself must be one of that run's: its JSON ``data`` member (read
without unpickling anything) must hold the run's hyperparameters, seed, network and
observation/action sizes, and the run's ``run_id``, which every model zip of the run carries.
A mismatch is refused naming the field. Evaluations and checkpoints recorded after the
checkpoint's step belong to the abandoned continuation and are dropped (a best model found
there is chosen again among the new evaluations). ``args.json`` gets a ``resumed_from`` entry.

Ctrl-C (SIGINT) and SIGTERM (``timeout``, a scheduler) stop training cleanly: the final model
and statistics are saved (a second signal during the save is held), ``train_summary.json``
says ``"interrupted": true`` and ``"signal": "SIGINT"`` or ``"SIGTERM"``, and the exit status
is 128 + the signal number (130, 143). A signal before the run folder is written ends the
command with that status and writes nothing.

Code layout: this file holds the command line (:class:`Args`, :func:`cli`, :func:`main`) and
the training loop (:func:`train`); the checks run before anything is written (:func:`prepare`,
which returns a :class:`Plan`) are in ``training.train_checks``, the signal handling in
``training.stop_signals``.
"""

from __future__ import annotations

import argparse
import io
import json
import pickle
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from training import runs
from training.cli import add_dataclass_options, positive_int
from training.evaluation.episodes import EVAL_ENV_SEED
from training.runs.overwrite import CHECKPOINT_FILE_RE
from training.runs.stop_signals import (
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    STOP_SIGNALS,
    Stopped,
    StopSignals,
)
from training.trainers.common import MAX_SEED, env_config
from training.trainers.sb3.args import POSITIVE_INT_OPTIONS, Args
from training.trainers.sb3.checks import (
    CONFIG_DIR,
    MODES,
    OPTIONAL_HP,
    REQUIRED_HP,
    RESUME_MAY_CHANGE,
    RESUME_MAY_CHANGE_OPTIONS,
    RUN_ID_ATTRIBUTE,
    Plan,
    Resume,
    load_hyperparameters,
    policy_kwargs,
    prepare,
)
from training.trainers.sb3.export import export_policy, exported_policy

# The public names, some defined in training.trainers.sb3.checks and training.runs.
__all__ = [
    "CONFIG_DIR",
    "EVAL_ENV_SEED",
    "EXIT_INTERRUPTED",
    "EXIT_TERMINATED",
    "MAX_SEED",
    "MODES",
    "OPTIONAL_HP",
    "REQUIRED_HP",
    "RESUME_MAY_CHANGE",
    "RESUME_MAY_CHANGE_OPTIONS",
    "RUN_ID_ATTRIBUTE",
    "STOP_SIGNALS",
    "Args",
    "Outcome",
    "Plan",
    "Resume",
    "Stopped",
    "build_parser",
    "cli",
    "env_config",
    "load_hyperparameters",
    "main",
    "make_venv",
    "parse_args",
    "prepare",
    "train",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="Run folders, resuming and Ctrl-C: see the module docstring "
        "(python -c 'import training.train_ppo as t; help(t)').",
    )

    def convert(f):
        if f.name in POSITIVE_INT_OPTIONS:
            return positive_int
        # Annotations are strings here (postponed evaluation): "Path | None", "int", ...
        annotation = str(f.type)
        for name, t in (("Path", Path), ("int", int), ("float", float)):
            if name in annotation:
                return t
        return str

    add_dataclass_options(parser, Args, convert)
    return parser


def parse_args(argv=None) -> Args:
    return Args(**vars(build_parser().parse_args(argv)))


# --------------------------------------------------------------------------------- training


def make_venv(args: Args, hp: dict, config, n_envs: int, gains: dict | None):
    """The raw (un-normalised) SB3 VecEnv for ``args.mode``."""
    from cotransport_env.sb3 import CoTransportMultiAgentSB3VecEnv, CoTransportSB3VecEnv
    from training.policies import residual_base
    from training.trainers.sb3.action_rate import ActionRateVecEnv
    from training.trainers.sb3.residual import ResidualVecEnv

    if args.mode in runs.PER_AGENT_MODES:

        def make(copies, cfg):
            return CoTransportMultiAgentSB3VecEnv(
                num_copies=copies,
                config=cfg,
                observe_others=args.observe_others,
                global_state=args.mode == "mappo",  # the centralised critic's input
            )
    else:

        def make(copies, cfg):
            return CoTransportSB3VecEnv(num_envs=copies, config=cfg)  # single, residual, sac

    if "short_episode_copies" in hp:  # the last copies play shorter episodes
        from training.trainers.sb3.short_episodes import short_episode_venv

        venv = short_episode_venv(
            config, n_envs, hp["short_episode_copies"], hp["short_episode_seconds"], make
        )
    else:
        venv = make(n_envs, config)
    if args.mode in runs.PER_AGENT_MODES:
        return venv
    if "action_rate_penalty" in hp:  # on the action the env applies (the residual's sum)
        venv = ActionRateVecEnv(venv, hp["action_rate_penalty"])
    if args.mode == "residual":
        venv = ResidualVecEnv(venv, residual_base(config, gains), scale=hp["residual_scale"])
    return venv


@dataclass
class Outcome:
    out: Path
    interrupted: bool
    summary: dict
    signal: int | None = None  # the signal that stopped training (SIGINT, SIGTERM)


def _model_bytes(model) -> bytes:
    buf = io.BytesIO()
    model.save(buf)
    return buf.getvalue()


def _save_sb3(model, venv, out: Path, model_name: str, stats_name: str) -> None:
    """SB3's zip and the VecNormalize pickle (what ``VecNormalize.save`` writes), atomically;
    the statistics first, so a model file always has its statistics beside it."""
    runs.atomic_write_bytes(out / stats_name, pickle.dumps(venv))
    runs.atomic_write_bytes(out / model_name, _model_bytes(model))


def _drop_later_checkpoints(out: Path, sb3_steps: int) -> None:
    folder = out / "checkpoints"
    if not folder.is_dir():
        return
    for path in folder.iterdir():
        m = CHECKPOINT_FILE_RE.fullmatch(path.name)
        if m and int(m.group(1)) > sb3_steps:
            path.unlink()


def train(plan: Plan) -> Outcome:
    """Run a prepared plan: build everything, then write the run folder and train. SIGINT
    and SIGTERM end training cleanly (module docstring); before the run folder is written
    they raise :class:`Stopped` and nothing is written."""
    with StopSignals() as stops:
        return _train(plan, stops)


def _train(plan: Plan, stops: StopSignals) -> Outcome:
    # Until the run folder is written a signal ends the command at once (nothing to save).
    stops.raising = True
    if stops.caught:
        raise Stopped(stops.caught[0])
    import numpy as np
    import torch

    torch.set_num_threads(1)  # two threads on two cores oversubscribe them, up to 10x slower
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from training.evaluation import evaluate_policy_on
    from training.policies import RunPolicy
    from training.trainers.sb3.callbacks import FreezeNormalization
    from training.trainers.sb3.residual import (
        CriticWarmup,
        LogStdFloor,
        clamp_log_std,
        zero_init_policy,
    )

    args, hp, config, out, gains = plan.args, plan.hp, plan.config, plan.out, plan.gains
    resume, rows = plan.resume, plan.rows_per_step
    tb_log = str(out / "tb") if args.tensorboard else None

    # Everything that can fail is built before the first byte is written.
    venv = VecMonitor(make_venv(args, hp, config, hp["n_envs"], gains))
    if resume is not None:
        venv = VecNormalize.load(str(resume.stats), venv)
    else:
        venv = VecNormalize(venv, gamma=hp["gamma"])
    venv.seed(args.seed)
    # The training-time evaluation plays the policy load_run would load (the exported actor
    # and statistics, in numpy) on one episode per seed, side by side.
    eval_seeds = [EVAL_ENV_SEED + args.seed + k for k in range(hp["n_eval_episodes"])]
    eval_policy = RunPolicy(None, None, args.mode, config, gains=gains,
                            residual_scale=hp.get("residual_scale"),
                            observe_others=args.observe_others)  # fmt: skip
    algorithm = PPO
    if args.mode == "recurrent":
        from sb3_contrib import RecurrentPPO

        algorithm = RecurrentPPO
    if resume is not None:
        # A SAC checkpoint holds no replay buffer: the resumed run refills it (module docstring).
        load = SAC.load if args.mode == "sac" else algorithm.load
        model = load(str(resume.checkpoint), env=venv, verbose=args.verbose,
                     tensorboard_log=tb_log, device="cpu")  # fmt: skip
    elif args.mode == "sac":
        from training.trainers.sb3.sac import make_sac

        model = make_sac(venv, hp, args.seed, args.verbose, tb_log)
    else:
        if args.mode == "mappo":
            from training.trainers.sb3.mappo import MappoPolicy

            policy = MappoPolicy
        elif args.mode == "recurrent":
            policy = "MlpLstmPolicy"
        else:
            policy = "MlpPolicy"
        model = algorithm(
            policy,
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
            target_kl=hp.get("target_kl"),
            policy_kwargs=policy_kwargs(args.mode, hp, config, args.observe_others),
            seed=args.seed,
            device="cpu",
            verbose=args.verbose,
            tensorboard_log=tb_log,
        )
        if args.mode == "residual":
            zero_init_policy(model)
    if "run_id" in plan.record:  # saved in every model zip's JSON data (see --resume)
        setattr(model, RUN_ID_ATTRIBUTE, plan.record["run_id"])

    # The run folder (a signal here is held until it is set up, then ends the run).
    stops.raising = False
    with stops.held():
        if plan.empty_out:
            runs.empty_folder(out)
        out.mkdir(parents=True, exist_ok=True)
        record = dict(plan.record)
        history = runs.History(out, rows)
        best_score, best_valid = -np.inf, False
        if resume is not None:
            history.load(hp["n_eval_episodes"])
            best_dropped, best_score = history.truncate(resume.sb3_steps)
            best_valid = bool(history.timesteps) and not best_dropped
            _drop_later_checkpoints(out, resume.sb3_steps)
            record["resumed_from"] = [
                *resume.record.get("resumed_from", []),
                {
                    "checkpoint": str(resume.checkpoint),
                    "env_steps": resume.sb3_steps // rows,
                    "best_chosen_again": bool(best_dropped),
                },
            ]
        runs.write_record(out, record)
        if resume is not None:
            history.write()

    def save_best(model):
        with stops.held():
            _save_sb3(model, venv, out, "best_model.zip", "vecnormalize_best.pkl")
            export_policy(model, venv, out, "best")

    # Budgets and frequencies are in env-steps (steps of the team). In multi and mappo modes
    # SB3 counts one step per batch row (copies x robots), so they are scaled by the number of
    # robots.
    # Evaluations and checkpoints fall on multiples of their period in the run's step count
    # (the same steps whether or not the run was resumed in between).
    class Periodic(BaseCallback):
        def __init__(self, period: int):
            super().__init__()
            self.period = period

        def _on_training_start(self) -> None:
            self.last = self.model.num_timesteps // self.period

        def _on_step(self) -> bool:
            now = self.num_timesteps // self.period
            if now > self.last:
                self.last = now
                self.fire()
            return True

    class Evaluation(Periodic):
        """Every evaluation plays the same seeded episodes (``EVAL_ENV_SEED + seed + k``),
        deterministically, so that the best-model choice (the highest mean return) compares
        policies, not episodes."""

        def __init__(self, period: int):
            super().__init__(period)
            # valid: best_model.zip is the model of the evaluation scoring self.best
            self.best, self.valid = best_score, best_valid

        def fire(self) -> None:
            eval_policy.actor, eval_policy.normalize = exported_policy(self.model, venv)
            res = evaluate_policy_on(eval_policy, config, eval_seeds)
            returns, lengths = res.returns, np.isfinite(res.tracking_error).sum(axis=1)
            errors = np.nanmean(res.tracking_error, axis=1)
            history.append(self.num_timesteps, returns, lengths, errors, clock())
            with stops.held():
                history.write()
            mean = float(np.mean(returns))
            self.logger.record("eval/mean_reward", mean)
            self.logger.record("eval/mean_ep_length", float(np.mean(lengths)))
            self.logger.record("eval/mean_tracking_error", float(np.mean(errors)))
            self.logger.dump(self.num_timesteps)
            if args.verbose >= 1:
                print(f"Eval num_timesteps={self.num_timesteps}, episode_reward={mean:.2f}")
            if mean > self.best:
                # One held block: a signal between the flag and the save must not leave a run
                # whose "valid" best was never written.
                with stops.held():
                    save_best(self.model)
                    self.best, self.valid = mean, True

    class Checkpoint(Periodic):
        def fire(self) -> None:
            folder = out / "checkpoints"
            folder.mkdir(exist_ok=True)
            n = self.num_timesteps
            with stops.held():
                _save_sb3(self.model, venv, folder, f"rl_model_{n}_steps.zip",
                          f"rl_model_vecnormalize_{n}_steps.pkl")  # fmt: skip

    # The wall time of the training-time evaluations: since training started, continued
    # after a resume from the last evaluation kept.
    wall_before = history.last_wall()

    def clock() -> float:
        return wall_before + time.perf_counter() - t0

    eval_cb = Evaluation(hp["eval_freq"] * rows)
    callbacks: list = [eval_cb]
    if "normalization_freeze_steps" in hp:
        freeze = FreezeNormalization(venv, hp["normalization_freeze_steps"] * rows)
        freeze.apply(model.num_timesteps)  # a resumed run past it: frozen before SB3's reset
        callbacks.append(freeze)  # before the checkpoints: one saved at the point holds it
    callbacks.append(Checkpoint(args.checkpoint_freq * rows))
    if hp.get("critic_warmup_steps"):
        callbacks.append(CriticWarmup(hp["critic_warmup_steps"] * rows))
    if "log_std_min" in hp:
        callbacks.append(LogStdFloor(hp["log_std_min"]))
    budget = hp["total_timesteps"] * rows
    t0 = time.perf_counter()
    interrupted = False
    try:
        stops.raising = True
        if stops.caught:  # held while the run folder was set up
            raise Stopped(stops.caught[0])
        model.learn(
            total_timesteps=budget - model.num_timesteps if resume is not None else budget,
            callback=callbacks,
            progress_bar=args.progress_bar,
            reset_num_timesteps=resume is None,
        )
        stops.raising = False
    except KeyboardInterrupt as exc:  # Stopped, or a Ctrl-C through a handler left in place
        interrupted = True
        if not isinstance(exc, Stopped) and not stops.caught:
            stops.caught.append(int(signal.SIGINT))
    finally:
        stops.raising = False
    wall = time.perf_counter() - t0

    # A second signal must not cut the saving short: it is held (and recorded).
    with stops.held():
        if "log_std_min" in hp:  # after the last update, finished or interrupted
            clamp_log_std(model, hp["log_std_min"])
        _save_sb3(model, venv, out, "final_model.zip", "vecnormalize.pkl")
        export_policy(model, venv, out, "final")
        if not eval_cb.valid:  # no evaluation ran (a very short or early-stopped run)
            save_best(model)
        interrupted = interrupted or bool(stops.caught)
        signum = stops.first() if interrupted else None
        summary = {
            "env_steps": int(model.num_timesteps) // rows,
            "sb3_timesteps": int(model.num_timesteps),
            "total_timesteps": hp["total_timesteps"],
            "wall_seconds": wall,
            "interrupted": interrupted,
            "signal": None if signum is None else signal.Signals(signum).name,
        }
        runs.atomic_write_text(out / "train_summary.json", json.dumps(summary, indent=2) + "\n")
    return Outcome(out, interrupted, summary, signum)


def main(args: Args) -> Path:
    """Check ``args`` (``ValueError`` before anything is written), train, return the run
    folder."""
    return train(prepare(args)).out


def _learning_rate(hp: dict):
    """``learning_rate`` constant, or decayed linearly to 0 with ``"lr_schedule": "linear"``
    (SB3 passes the remaining progress, 1 -> 0)."""
    lr, schedule = float(hp["learning_rate"]), hp.get("lr_schedule", "constant")
    if schedule == "constant":
        return lr
    if schedule == "linear":
        return lambda progress_remaining: lr * progress_remaining
    raise ValueError(f"lr_schedule must be 'constant' or 'linear', got {schedule!r}")


def cli(argv=None) -> None:
    """Console-script entry point (``cotransport-train``): exit status 2 on a bad argument
    (nothing written), 128 + the signal number after SIGINT (130) or SIGTERM (143), the run
    saved and marked interrupted."""
    parser = build_parser()
    args = Args(**vars(parser.parse_args(argv)))
    try:
        plan = prepare(args)
    except (ValueError, TypeError) as exc:
        parser.error(str(exc))
    try:
        outcome = train(plan)
    except Stopped as exc:  # before the run folder was written
        print(f"{exc} before training started; nothing was written", file=sys.stderr)
        sys.exit(128 + exc.signum)
    print(outcome.out)
    if outcome.interrupted:
        name = outcome.summary.get("signal") or "a signal"
        print(
            f"interrupted ({name}) after {outcome.summary['env_steps']} env-steps; the final "
            f"model is saved in {outcome.out} (train_summary.json: interrupted)",
            file=sys.stderr,
        )
        sys.exit(128 + (outcome.signal or signal.SIGINT))


if __name__ == "__main__":
    cli()
