"""Train BenchMARL's MAPPO, IPPO or MASAC on the transport task and export the actor as a run.

    python -m training.train_benchmarl --algorithm mappo --frames 2000000 --out runs/bm-mappo-0
    cotransport-train-benchmarl --algorithm masac --iterations 20 --num-envs 64

The experiment runs on the native batched TorchRL env (:mod:`cotransport_env.benchmarl`:
``batch_size=[num_envs]``, no Python loop over sub-envs), with one shared actor for all robots
(BenchMARL's ``share_policy_params``) and, for MAPPO and MASAC, a centralised critic on the
global ``state``. Torch runs on one thread (two threads on two cores oversubscribe them).

Two defaults differ from BenchMARL's own, because BenchMARL normalises neither rewards nor
advantages and starts its actor at a standard deviation of 1: ``--reward-scale 0.05`` (the
learner's reward is the env's times this, a TorchRL ``RewardScaling`` on the training env;
the termination penalty is hundreds of times a step's reward, and unscaled MAPPO collapsed to
losing the object within a dozen steps, then its weights went NaN) and ``--init-scale 0.37``
(SB3 MAPPO's ``log_std_init`` of -1). The seeded evaluations and everything that loads the
run use the env's own reward. Weights that go non-finite stop training with
:class:`TrainingDiverged` (exit status 1); ``train_summary.json`` then says
``"diverged": true`` and the run keeps its best evaluated policy, no final one.

Ctrl-C (SIGINT) and SIGTERM end training after the current iteration (and its evaluation, if
one is due): the final policy is exported, ``train_summary.json`` says ``"interrupted": true``
and ``"signal"``, BenchMARL's temporary folder is removed, and the exit status is 128 + the
signal number (130, 143). A signal before the run folder is written ends the command with that
status and writes nothing. ``training.compare`` marks interrupted and diverged runs in their
row's label.

Run folder (``--out``): the rules of ``training.train_ppo``. It belongs to one run: a
non-empty folder is refused unless ``--overwrite``, which empties it only when it is a run
folder holding nothing a run does not write (``training.train_checks``); every argument is
checked and ``--out`` tried before the first byte is written. A run writes data files only,
what ``training.policies.load_run`` and ``training.compare`` read without unpickling
anything:

- ``args.json``: the run record (``training.runs.make_record``; ``trainer`` ``"benchmarl"``,
  ``algorithm`` the algorithm's name, ``mode`` ``"mappo"`` for MAPPO and ``"multi"`` for
  IPPO and MASAC: one shared actor on each robot's own observation);
- ``policy_best.npz`` / ``policy_final.npz``: the actor as plain arrays, architecture
  ``TanhNormalMlp`` (``training.runs.MlpActor``): its deterministic action is BenchMARL's
  (the ``TanhNormal``'s deterministic sample on the action bounds), its stochastic one samples
  like it; ``normalization_*.npz`` with ``norm_obs`` false (BenchMARL does not normalise);
- ``evaluations.npz`` / ``eval_log.csv``: the seeded evaluations (``--eval-every`` frames,
  ``--eval-episodes`` episodes with seeds ``EVAL_ENV_SEED + seed + k``, played by the
  exported numpy actor exactly as ``load_run`` would load it; the highest mean return is
  ``best``); ``timesteps`` count agent-steps (``N`` per env-step) as in multi and mappo runs;
- ``train_summary.json``: frames (env-steps), iterations, wall time, env-steps/s.

BenchMARL's own experiment folder is a temporary folder, removed at the end. This command
runs it with no loggers and no checkpoints, so it holds BenchMARL's ``config.pkl`` (a pickle,
i.e. code) and nothing this package writes into a run folder or reads back; BenchMARL
checkpoints, were they turned on, are ``torch.save`` pickles too. ``--benchmarl-dir`` keeps
that folder for you (trusted input only).
"""

from __future__ import annotations

import argparse
import json
import math
import secrets
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cotransport_env.task import SCENARIO_NAMES
from training import runs
from training.cli import add_dataclass_options, positive_int
from training.evaluation.episodes import EVAL_ENV_SEED
from training.runs.stop_signals import Stopped, StopSignals
from training.trainers.common import EXIT_DIVERGED, MAX_SEED, TrainingDiverged, env_config

__all__ = [
    "ALGORITHMS",
    "Args",
    "Outcome",
    "Plan",
    "TrainingDiverged",
    "build_parser",
    "cli",
    "export_actor",
    "main",
    "prepare",
    "train",
]

try:  # the callback's base class (prepare() names the missing extra)
    from benchmarl.experiment import Callback as _Callback
except ImportError:  # pragma: no cover
    _Callback = object

#: Algorithm name -> (BenchMARL config class name, run mode, label).
ALGORITHMS = {
    "mappo": ("MappoConfig", "mappo", "MAPPO"),
    "ippo": ("IppoConfig", "multi", "IPPO"),
    "masac": ("MasacConfig", "multi", "MASAC"),
}
GROUP = "robots"


@dataclass
class Args:
    """Options of ``train_benchmarl``; each field's ``help`` is its ``--help`` text."""

    algorithm: str = field(
        default="mappo", metadata={"help": "BenchMARL algorithm", "choices": tuple(ALGORITHMS)}
    )
    seed: int = field(
        default=0, metadata={"help": f"seed of BenchMARL and the envs (0..{MAX_SEED})"}
    )
    out: Path | None = field(
        default=None, metadata={"help": "run folder (default runs/benchmarl-<algorithm>-<seed>)"}
    )
    overwrite: bool = field(
        default=False, metadata={"help": "empty a non-empty run folder --out before training"}
    )
    frames: int | None = field(
        default=None,
        metadata={"help": "env-steps (frames) to train; default 1500000 unless --iterations"},
    )
    iterations: int | None = field(
        default=None, metadata={"help": "collection/training iterations (instead of --frames)"}
    )
    num_envs: int = field(default=64, metadata={"help": "batched env copies (K)"})
    frames_per_batch: int = field(
        default=4096, metadata={"help": "env-steps collected per iteration"}
    )
    minibatch_size: int = field(
        default=1024, metadata={"help": "on-policy: env-steps (frames) per minibatch"}
    )
    epochs: int = field(
        default=10, metadata={"help": "on-policy: passes over each batch (n_minibatch_iters)"}
    )
    optimizer_steps: int = field(
        default=64, metadata={"help": "off-policy (MASAC): gradient steps per iteration"}
    )
    train_batch_size: int = field(
        default=512, metadata={"help": "off-policy (MASAC): frames per gradient step"}
    )
    memory_size: int = field(
        default=200_000, metadata={"help": "off-policy (MASAC): replay buffer frames"}
    )
    lr: float = field(default=3e-4, metadata={"help": "learning rate"})
    reward_scale: float = field(
        default=0.05,
        metadata={
            "help": "the learner's reward is the env's times this (BenchMARL normalises "
            "neither rewards nor advantages; our evaluations use the env's reward)"
        },
    )
    init_scale: float = field(
        default=0.37,
        metadata={
            "help": "the actor's initial standard deviation before the tanh (BenchMARL's "
            "biased_softplus scale mapping; 0.37 = exp(-1), SB3 MAPPO's log_std_init -1; "
            "BenchMARL's default 1.0 flings the robots off the object at random)"
        },
    )
    gamma: float = field(default=0.98, metadata={"help": "discount"})
    lmbda: float = field(default=0.95, metadata={"help": "on-policy: GAE lambda"})
    max_grad_norm: float = field(default=0.5, metadata={"help": "gradient norm clip"})
    hidden: str = field(
        default="64,64", metadata={"help": "hidden layer sizes of actor and critic, e.g. 64,64"}
    )
    control_dt: float = field(default=0.05, metadata={"help": "env control period (s)"})
    scenario: str = field(
        default="nominal",
        metadata={"help": "the task's scenario (cotransport_env.task.SCENARIOS)",
                  "choices": SCENARIO_NAMES},
    )  # fmt: skip
    env_kwargs: str = field(
        default="{}",
        metadata={
            "help": "JSON object of further TransportConfig fields (not control_dt, scenario)"
        },
    )
    eval_every: int = field(
        default=100_000, metadata={"help": "env-steps between the seeded evaluations"}
    )
    eval_episodes: int = field(default=8, metadata={"help": "episodes per evaluation"})
    benchmarl_dir: Path | None = field(
        default=None,
        metadata={
            "help": "keep BenchMARL's experiment folder (its config.pkl, a pickle) here; "
            "default: a temporary folder, removed"
        },
    )


POSITIVE_INT_OPTIONS = (
    "frames", "iterations", "num_envs", "frames_per_batch", "minibatch_size", "epochs",
    "optimizer_steps", "train_batch_size", "memory_size", "eval_every", "eval_episodes",
)  # fmt: skip
FLOAT_OPTIONS = (
    "lr",
    "reward_scale",
    "init_scale",
    "gamma",
    "lmbda",
    "max_grad_norm",
    "control_dt",
)
DEFAULT_FRAMES = 1_500_000


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="Run folders: see the module docstring "
        "(python -c 'import training.train_benchmarl as t; help(t)').",
    )

    def convert(f):
        if f.name in POSITIVE_INT_OPTIONS:
            return positive_int
        if f.name in FLOAT_OPTIONS:
            return float
        if f.name == "seed":
            return int
        if f.name in ("out", "benchmarl_dir"):
            return Path
        return str

    add_dataclass_options(parser, Args, convert)
    return parser


@dataclass
class Plan:
    """What :func:`prepare` checked: the arguments, hyperparameters, env config, the run
    record and the folder."""

    args: Args
    hp: dict
    config: object  # TransportConfig
    record: dict
    out: Path
    empty_out: bool
    hidden: list[int]


def _positive(name: str, value, kind=int):
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        return int(value)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if value <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return float(value)


def _hidden(text) -> list[int]:
    try:
        sizes = [int(s) for s in str(text).split(",")]
    except ValueError:
        sizes = []
    if not sizes or any(s < 1 for s in sizes):
        raise ValueError(f"--hidden must be comma-separated layer sizes >= 1, got {text!r}")
    return sizes


def prepare(args: Args) -> Plan:
    """Check every argument; write nothing. ``ValueError`` says what is wrong."""
    if not isinstance(args, Args):
        raise TypeError(f"args must be a train_benchmarl.Args, got {type(args).__name__}")
    if args.algorithm not in ALGORITHMS:
        raise ValueError(f"--algorithm must be one of {sorted(ALGORITHMS)}, got {args.algorithm!r}")
    if (
        isinstance(args.seed, bool)
        or not isinstance(args.seed, int)
        or not 0 <= args.seed <= MAX_SEED
    ):
        raise ValueError(f"--seed must be an int in [0, {MAX_SEED}], got {args.seed!r}")
    if args.scenario not in SCENARIO_NAMES:
        raise ValueError(f"--scenario must be one of {list(SCENARIO_NAMES)}, got {args.scenario!r}")
    if args.frames is not None and args.iterations is not None:
        raise ValueError("give --frames or --iterations, not both")
    for name in POSITIVE_INT_OPTIONS:
        value = getattr(args, name)
        if value is not None:
            _positive("--" + name.replace("_", "-"), value)
    for name in ("lr", "max_grad_norm", "init_scale", "reward_scale"):
        _positive("--" + name.replace("_", "-"), getattr(args, name), float)
    if args.lr > 1:
        raise ValueError(f"--lr must be in (0, 1], got {args.lr!r} (a learning rate, not a step)")
    if args.init_scale <= 0.01:
        # biased_softplus_X adds a minimum scale of 0.01: a smaller X would start at 0.01
        raise ValueError(
            f"--init-scale must exceed 0.01 (BenchMARL's scale mapping adds a minimum of 0.01), "
            f"got {args.init_scale}"
        )
    for name in ("gamma", "lmbda"):
        value = getattr(args, name)
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value <= 1:
            raise ValueError(f"--{name} must be in (0, 1], got {value!r}")
    if args.minibatch_size > args.frames_per_batch:
        raise ValueError(
            f"--minibatch-size {args.minibatch_size} exceeds --frames-per-batch "
            f"{args.frames_per_batch}"
        )
    if args.frames is not None and args.frames < args.frames_per_batch:
        raise ValueError(
            f"--frames {args.frames} is below one iteration (--frames-per-batch "
            f"{args.frames_per_batch}): BenchMARL would train {args.frames_per_batch} frames"
        )
    if ALGORITHMS[args.algorithm][0] == "MasacConfig":  # off-policy: a replay memory
        needs = {"train_batch_size": "a gradient step's batch",
                 "frames_per_batch": "one iteration's frames"}  # fmt: skip
        for name, what in needs.items():
            if args.memory_size < getattr(args, name):
                raise ValueError(
                    f"--memory-size {args.memory_size} is smaller than "
                    f"--{name.replace('_', '-')} {getattr(args, name)}: the replay memory "
                    f"must hold {what}"
                )
    if args.frames_per_batch % args.num_envs:
        raise ValueError(
            f"--frames-per-batch {args.frames_per_batch} must be a multiple of --num-envs "
            f"{args.num_envs} (every copy steps the same number of times)"
        )
    hidden = _hidden(args.hidden)
    for module, what in (("benchmarl", "benchmarl"), ("torchrl", "torchrl")):
        import importlib.util

        if importlib.util.find_spec(module) is None:
            raise ValueError(
                f"missing package {what}: install the benchmarl extra, "
                "pip install 'cotransport-env[benchmarl]'"
            )
    config = env_config(args)  # ValueError naming the field
    mode = ALGORITHMS[args.algorithm][1]
    frames = args.frames
    if frames is None and args.iterations is None:
        frames = DEFAULT_FRAMES
    hp = {
        "frames": frames,
        "iterations": args.iterations,
        **{
            name: getattr(args, name)
            for name in (
                "num_envs",
                "frames_per_batch",
                "minibatch_size",
                "epochs",
                "optimizer_steps",
                "train_batch_size",
                "memory_size",
                "lr",
                "gamma",
                "lmbda",
                "max_grad_norm",
                "init_scale",
                "reward_scale",
                "eval_every",
                "eval_episodes",
            )
        },
        "hidden": hidden,
        "activation": "tanh",
        "share_policy_params": True,
    }
    import benchmarl

    try:
        record = runs.make_record(
            mode=mode,
            config=config,
            args=vars(args),
            hyperparameters=hp,
            label=f"BenchMARL {args.algorithm.upper()}",
            group_name=f"benchmarl_{args.algorithm}",
            seeds_used=[
                [EVAL_ENV_SEED + args.seed, EVAL_ENV_SEED + args.seed + hp["eval_episodes"]]
            ],
            trainer="benchmarl",
            algorithm=args.algorithm,
            benchmarl_version=benchmarl.__version__,
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"the run cannot be recorded: {exc}") from None
    record["run_id"] = secrets.token_hex(8)
    out = (
        Path(args.out)
        if args.out is not None
        else Path(f"runs/benchmarl-{args.algorithm}-{args.seed}")
    )
    runs.check_output_folder(out, "--out")
    if args.benchmarl_dir is not None:
        runs.check_output_folder(Path(args.benchmarl_dir), "--benchmarl-dir")
        if Path(args.benchmarl_dir).resolve().is_relative_to(out.resolve()):
            raise ValueError(
                "--benchmarl-dir must lie outside --out (a run folder holds data only)"
            )
    empty_out = False
    if out.is_dir() and any(out.iterdir()):
        if not args.overwrite:
            raise ValueError(
                f"--out {out} is not empty; a run folder holds one run: pick another folder or "
                "pass --overwrite to replace the run in it"
            )
        runs.check_overwritable(out, [], trainer="benchmarl")
        empty_out = True
    return Plan(args, hp, config, record, out, empty_out, hidden)


# ---------------------------------------------------------------------------------- export
def export_actor(policy, num_timesteps: int) -> dict[str, np.ndarray]:
    """The arrays of ``policy_<tag>.npz`` (``training.runs.MlpActor``, architecture
    ``TanhNormalMlp``) for BenchMARL's shared continuous actor ``policy`` (a
    ``ProbabilisticActor``: its ``Mlp`` model with shared parameters, ``NormalParamExtractor``
    with a biased softplus, ``TanhNormal`` on bounded actions), stamped with ``num_timesteps`` (agent-steps).
    Checked against the torch actor's deterministic action on random observations (1e-5):
    ``ValueError`` naming what this exporter does not support, or a mismatch."""
    import benchmarl
    import torch
    from benchmarl.models.mlp import Mlp
    from tensordict import TensorDict
    from tensordict.nn import NormalParamExtractor
    from tensordict.nn.utils import biased_softplus
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import ProbabilisticActor, TanhNormal
    from torchrl.modules.models.multiagent import MultiAgentMLP

    def fail(msg):
        raise ValueError(f"unsupported BenchMARL actor: {msg}")

    if not isinstance(policy, ProbabilisticActor):
        fail(f"{type(policy).__name__}, not a ProbabilisticActor")
    seq, prob = policy.module[0], policy.module[1]
    if len(getattr(seq, "module", ())) != 2:
        fail("expected the model followed by a NormalParamExtractor")
    model, extractor = seq.module[0], seq.module[1].module
    if not isinstance(model, Mlp) or not isinstance(model.mlp, MultiAgentMLP):
        fail(f"model {type(model).__name__} (only benchmarl's Mlp over agents)")
    mlp = model.mlp
    if not mlp.share_params or mlp.centralized:
        fail("the actor must share its parameters and be decentralised (share_policy_params)")
    if not isinstance(extractor, NormalParamExtractor) or not isinstance(
        extractor.scale_mapping, biased_softplus
    ):
        fail("only NormalParamExtractor with a biased_softplus scale mapping")
    if prob.distribution_class is not TanhNormal:
        fail(f"distribution {prob.distribution_class.__name__} (only TanhNormal)")
    dist_kwargs = dict(prob.distribution_kwargs)
    extra = set(dist_kwargs) - {"low", "high"}
    if extra:
        fail(f"TanhNormal options {sorted(extra)}")
    low = np.asarray(dist_kwargs["low"], np.float32).reshape(-1, dist_kwargs["low"].shape[-1])
    high = np.asarray(dist_kwargs["high"], np.float32).reshape(low.shape)
    if not (np.all(low == low[0]) and np.all(high == high[0])):
        fail("per-agent action bounds differ")
    low, high = low[0], high[0]
    params = mlp.params.flatten_keys(".")

    def tensor(t) -> np.ndarray:
        return t.detach().cpu().numpy().astype(np.float32, copy=True)

    activations = {torch.nn.Tanh: "tanh", torch.nn.ReLU: "relu"}
    linears, activation, prev = [], None, None
    for index, module in enumerate(mlp._empty_net):
        if isinstance(module, torch.nn.Linear):
            if prev == "linear":
                fail("two Linear layers in a row")
            linears.append((tensor(params[f"{index}.weight"]), tensor(params[f"{index}.bias"])))
            prev = "linear"
        elif type(module) in activations and prev == "linear":
            name = activations[type(module)]
            if activation not in (None, name):
                fail(f"mixed activations {activation}, {name}")
            activation, prev = name, "activation"
        else:
            fail(f"layer {type(module).__name__} (only Linear, Tanh, ReLU)")
    if prev != "linear" or len(linears) < 2:
        fail("the network must end with a Linear output layer after hidden layers")
    *hidden, (w_out, b_out) = linears
    m = low.shape[0]
    if w_out.shape[0] != 2 * m:
        fail(f"output layer of {w_out.shape[0]} units for {m} actions (expected {2 * m})")
    obs_size = int(hidden[0][0].shape[1])
    arrays: dict[str, np.ndarray] = {}
    for k, (w, b) in enumerate(hidden):
        arrays[f"hidden_{k}_weight"], arrays[f"hidden_{k}_bias"] = w, b
    arrays["output_weight"], arrays["output_bias"] = w_out, b_out
    arrays["action_low"], arrays["action_high"] = low, high
    architecture = {
        "format_version": runs.FORMAT_VERSION,
        "policy": runs.TANH_NORMAL_POLICY,
        "net_arch_pi": [int(w.shape[0]) for w, _ in hidden],
        "activation": activation,
        "obs_size": obs_size,
        "action_size": int(m),
        "distribution": "tanh_normal",
        "output": "tanh_affine",
        "scale_shift": float(extractor.scale_mapping.bias),
        "scale_min": float(extractor.scale_mapping.min_val),
        "scale_lb": float(extractor.scale_lb),
        # TorchRL's SafeTanhTransform clamps tanh to +-(1 - resolution of float32)
        "tanh_eps": float(torch.finfo(torch.float32).resolution),
        "trained_with": f"benchmarl {benchmarl.__version__} (shared actor of group {GROUP!r})",
    }
    arrays["architecture"] = np.array(json.dumps(architecture))
    arrays, _ = runs.stamped_export(arrays, None, num_timesteps, "BenchMARL export")
    actor = runs.MlpActor.from_arrays(arrays, "BenchMARL export")
    # The export must compute what the torch actor computes.
    n_agents = int(mlp.n_agents)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-3.0, 3.0, size=(16, n_agents, obs_size)).astype(np.float32)
    td = TensorDict(
        {GROUP: TensorDict({"observation": torch.from_numpy(obs)}, [16, n_agents])}, [16]
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        want = policy(td)[GROUP, "action"].cpu().numpy()
    got = actor.act(obs.reshape(-1, obs_size)).reshape(want.shape)
    if not np.allclose(got, want, atol=1e-5, rtol=0):
        fail(f"the export differs from the torch actor by {np.abs(got - want).max():.3g}")
    return arrays


def _normalization(arrays) -> dict[str, np.ndarray]:
    return {**runs.NO_NORMALIZATION, runs.STAMP_KEY: arrays[runs.STAMP_KEY]}


def _write_export(out: Path, tag: str, arrays) -> None:
    runs.write_export(out, tag, arrays, _normalization(arrays))


# --------------------------------------------------------------------------------- training
def _experiment(plan: Plan, folder: Path, callbacks):
    import benchmarl.algorithms as algorithms
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig

    from cotransport_env.benchmarl import CoTransportTask

    args, hp = plan.args, plan.hp
    cfg = ExperimentConfig.get_from_yaml()
    cfg.sampling_device = cfg.train_device = cfg.buffer_device = "cpu"
    cfg.share_policy_params = True
    cfg.max_n_frames, cfg.max_n_iters = hp["frames"], hp["iterations"]
    cfg.lr, cfg.gamma = hp["lr"], hp["gamma"]
    cfg.clip_grad_norm, cfg.clip_grad_val = True, hp["max_grad_norm"]
    cfg.on_policy_collected_frames_per_batch = hp["frames_per_batch"]
    cfg.on_policy_n_envs_per_worker = hp["num_envs"]
    cfg.on_policy_n_minibatch_iters = hp["epochs"]
    cfg.on_policy_minibatch_size = hp["minibatch_size"]
    cfg.off_policy_collected_frames_per_batch = hp["frames_per_batch"]
    cfg.off_policy_n_envs_per_worker = hp["num_envs"]
    cfg.off_policy_n_optimizer_steps = hp["optimizer_steps"]
    cfg.off_policy_train_batch_size = hp["train_batch_size"]
    cfg.off_policy_memory_size = hp["memory_size"]
    # Our own seeded evaluation replaces BenchMARL's; no loggers, no checkpoints (pickles).
    cfg.evaluation, cfg.render, cfg.loggers, cfg.create_json = False, False, [], False
    cfg.checkpoint_interval, cfg.checkpoint_at_end = 0, False
    cfg.save_folder = str(folder)
    algorithm = getattr(algorithms, ALGORITHMS[args.algorithm][0]).get_from_yaml()
    if hasattr(algorithm, "lmbda"):
        algorithm.lmbda = hp["lmbda"]
    # softplus(x + bias) + 0.01 with softplus(bias) + 0.01 = init_scale at x = 0
    algorithm.scale_mapping = f"biased_softplus_{hp['init_scale']}"
    model = MlpConfig.get_from_yaml()
    model.num_cells = list(plan.hidden)
    critic = MlpConfig.get_from_yaml()
    critic.num_cells = list(plan.hidden)
    task = CoTransportTask.from_config(plan.config, reward_scale=hp["reward_scale"])
    return Experiment(task=task, algorithm_config=algorithm, model_config=model,
                      critic_model_config=critic, seed=args.seed, config=cfg,
                      callbacks=callbacks)  # fmt: skip


class _SeededEvaluation(_Callback):
    """Calls ``hook(experiment)`` after each iteration's training. BenchMARL pickles its
    callbacks into its own folder: only the class is pickled (the hook is not state)."""

    def __init__(self, hook):
        super().__init__()
        self.hook = hook

    def __getstate__(self):
        return {}

    def __setstate__(self, state):
        self.hook = None

    def on_train_end(self, training_td, group):
        if self.hook is not None:
            self.hook(self.experiment)


class _NonFinite(Exception):
    """The actor's weights hold NaN or infinity (found before an evaluation)."""


@dataclass
class Outcome:
    out: Path
    summary: dict  # train_summary.json
    experiment: object  # the BenchMARL Experiment (in memory; its policy in torch)
    signal: int | None = None  # the signal that stopped training (SIGINT, SIGTERM)

    @property
    def interrupted(self) -> bool:
        return bool(self.summary.get("interrupted"))


def train(plan: Plan) -> Outcome:
    """Run a prepared plan: build the experiment, then write the run folder, train, export.
    SIGINT and SIGTERM end training after the current iteration (its evaluation included):
    the final policy is exported, ``train_summary.json`` says ``"interrupted": true``; before
    the run folder is written they raise :class:`~training.runs.stop_signals.Stopped` and
    nothing is written. Non-finite weights raise :class:`TrainingDiverged`. BenchMARL's own
    temporary folder is removed in every case."""
    with StopSignals() as stops:
        return _train(plan, stops)


def _train(plan: Plan, stops: StopSignals) -> Outcome:
    # Until the run folder is written a signal ends the command at once (nothing to save).
    stops.raising = True
    if stops.caught:
        raise Stopped(stops.caught[0])
    import torch

    from training.evaluation import evaluate_policy_on
    from training.policies import RunPolicy

    torch.set_num_threads(1)  # two threads on two cores oversubscribe them
    args, hp, config, out = plan.args, plan.hp, plan.config, plan.out
    n = config.n_robots
    eval_seeds = [EVAL_ENV_SEED + args.seed + k for k in range(hp["eval_episodes"])]
    mode = plan.record["mode"]
    state = {"best": -math.inf, "best_arrays": None, "next_eval": 0, "frames": 0, "iterations": 0}
    start = [time.perf_counter()]
    history = runs.History(out, n)

    def weights_finite(experiment) -> bool:
        policy = experiment.group_policies[GROUP]
        return all(bool(torch.isfinite(p).all()) for p in policy.parameters())

    def evaluate(experiment, frames: int) -> None:
        if not weights_finite(experiment):
            raise _NonFinite
        # stamped in agent-steps, as the history (and train_ppo's multi-agent runs)
        arrays = export_actor(experiment.group_policies[GROUP], frames * n)
        actor = runs.MlpActor.from_arrays(arrays, "BenchMARL export")
        norm = runs.ObsNormalization.from_arrays(_normalization(arrays), "BenchMARL export")
        policy = RunPolicy(actor, norm, mode, config)
        res = evaluate_policy_on(policy, config, eval_seeds)
        lengths = np.sum(np.isfinite(res.tracking_error), axis=1)
        errors = np.nanmean(res.tracking_error, axis=1)
        history.append(frames * n, res.returns, lengths, errors, time.perf_counter() - start[0])
        history.write()
        mean = float(np.mean(res.returns))
        if mean > state["best"]:
            state["best"], state["best_arrays"] = mean, arrays
            _write_export(out, "best", arrays)

    def on_train_end(exp) -> None:  # once per iteration (one group)
        state["frames"] = frames = int(exp.total_frames)
        state["iterations"] += 1  # n_iters_performed counts it after this callback
        if frames >= state["next_eval"]:
            state["next_eval"] = frames + hp["eval_every"]
            evaluate(exp, frames)
        if stops.caught:  # the iteration is complete: end BenchMARL's loop here
            raise Stopped(stops.caught[0])

    own_folder, folder = args.benchmarl_dir is None, None
    try:
        # made inside the try: a signal right after mkdtemp must not leave the folder behind
        folder = Path(tempfile.mkdtemp(prefix="benchmarl-")) if own_folder else None
        folder = folder or Path(args.benchmarl_dir)
        folder.mkdir(parents=True, exist_ok=True)
        experiment = _experiment(plan, folder, [_SeededEvaluation(on_train_end)])
        # Built: now the run folder is written. From here a signal is recorded, never
        # raised in the middle of a write: training stops at the end of an iteration.
        stops.raising = False
        if plan.empty_out:
            runs.empty_folder(out)
        out.mkdir(parents=True, exist_ok=True)
        runs.write_record(out, plan.record)
        start[0] = time.perf_counter()
        interrupted = bool(stops.caught)  # caught while the folder was set up: no training
        try:
            if interrupted:
                experiment.close()  # what run() does at its end
            else:
                experiment.run()  # closes the experiment, however it ends
        except KeyboardInterrupt as exc:  # Stopped, or a Ctrl-C through a handler left in place
            interrupted = True
            if not isinstance(exc, Stopped) and not stops.caught:
                stops.caught.append(int(signal.SIGINT))
        except (ValueError, _NonFinite) as exc:
            if weights_finite(experiment):
                raise
            _diverged(plan, experiment, state, time.perf_counter() - start[0], exc)
        if not weights_finite(experiment):  # stopped by a signal with weights gone NaN
            _diverged(plan, experiment, state, time.perf_counter() - start[0], None)
        wall = time.perf_counter() - start[0]
        frames = int(experiment.total_frames)
        final = export_actor(experiment.group_policies[GROUP], frames * n)
        _write_export(out, "final", final)
        if state["best_arrays"] is None:  # no evaluation ran: the final one is the best
            _write_export(out, "best", final)
        interrupted = interrupted or bool(stops.caught)
        signum = stops.first() if interrupted else None
        summary = {
            "trainer": "benchmarl",
            "algorithm": args.algorithm,
            "env_steps": frames,
            "agent_steps": frames * n,
            "iterations": state["iterations"],
            "wall_seconds": wall,
            "env_steps_per_second": frames / wall if wall > 0 else None,
            "best_mean_return": state["best"] if math.isfinite(state["best"]) else None,
            "interrupted": interrupted,
            "signal": None if signum is None else signal.Signals(signum).name,
            "diverged": False,
        }
        runs.atomic_write_json(out / "train_summary.json", summary)
        return Outcome(out, summary, experiment, signum)
    finally:
        if own_folder and folder is not None:
            shutil.rmtree(folder, ignore_errors=True)


def _diverged(plan: Plan, experiment, state: dict, wall: float, exc) -> None:
    """Write the summary of a run whose actor's weights went NaN/inf (the env refuses its
    actions, or an evaluation found them) and raise :class:`TrainingDiverged`. The run keeps
    what its evaluations exported (best); no final policy."""
    args, out = plan.args, plan.out
    frames = int(experiment.total_frames)
    summary = {
        "trainer": "benchmarl",
        "algorithm": args.algorithm,
        "env_steps": frames,
        "wall_seconds": wall,
        "interrupted": False,
        "signal": None,
        "diverged": True,
        "error": (str(exc) if exc is not None else "") or "non-finite actor weights",
        "best_mean_return": state["best"] if math.isfinite(state["best"]) else None,
    }
    runs.atomic_write_json(out / "train_summary.json", summary)
    kept = "the best policy of its evaluations" if state["best_arrays"] is not None else "no policy"
    raise TrainingDiverged(
        f"BenchMARL {args.algorithm} diverged after {frames} env-steps (non-finite "
        f"weights); {out} keeps {kept}, no final one (try a smaller --lr)"
    ) from None


def main(args: Args) -> Path:
    """Check ``args`` (``ValueError`` before anything is written), train, return the run
    folder."""
    return train(prepare(args)).out


def cli(argv=None) -> None:
    """Console-script entry point (``cotransport-train-benchmarl``): exit status 2 on a bad
    argument (nothing written), 128 + the signal number after SIGINT (130) or SIGTERM (143),
    the run saved and marked interrupted, 1 (``EXIT_DIVERGED``) when training diverged."""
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
    except TrainingDiverged as exc:
        print(exc, file=sys.stderr)
        sys.exit(EXIT_DIVERGED)
    summary = outcome.summary
    print(plan.out)
    if outcome.interrupted:
        print(
            f"interrupted ({summary['signal']}) after {summary['env_steps']} env-steps; the "
            f"final policy is saved in {plan.out} (train_summary.json: interrupted)",
            file=sys.stderr,
        )
        sys.exit(128 + (outcome.signal or signal.SIGINT))
    print(
        f"{summary['env_steps']} env-steps in {summary['wall_seconds']:.1f} s "
        f"({summary['env_steps_per_second']:.0f} env-steps/s)",
        file=sys.stderr,
    )


if __name__ == "__main__":
    cli()
