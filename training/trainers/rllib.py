"""Train PPO on Ray RLlib: from the cores of one machine to a Ray cluster.

    python -m training.train_rllib --mode single --iterations 40 --out runs/rllib-single-0
    python -m training.train_rllib --mode multi --num-env-runners 2 --out runs/rllib-multi-0
    ray start --head            # then, on every other machine: ray start --address=<head>:6379
    python -m training.train_rllib --address auto --num-env-runners 16 --out runs/rllib-big

Modes (RLlib's new API stack, PPO, one learner in the driver):

- ``single``: one policy moves all robots, on the native batched vector env. RLlib builds its
  envs with ``gymnasium.make_vec``; with ``gym_env_vectorize_mode="vector_entry_point"`` the
  registered creator (:func:`make_vector_env`) receives ``num_envs`` and returns
  ``CoTransportVectorEnv`` as it is: each env runner steps ``--num-envs-per-env-runner``
  copies in one call (NEXT_STEP autoreset, which RLlib expects; RLlib seeds only the first
  reset, and sub-env ``k`` of a reset with seed ``s`` is seeded ``s + k``, so every copy's
  stream follows from that one seed).
- ``multi``: one policy shared by every robot (``policy_mapping_fn`` maps each agent to it),
  on the PettingZoo parallel env through RLlib's ``ParallelPettingZooEnv``
  (:func:`make_multi_agent_env`). RLlib vectorises multi-agent envs only as Python copies, so
  this mode rides on the single env's speed (docs/guide/training.md, "Scaling out").

Hyperparameters come from ``training/configs/rllib_<mode>.json`` (``--config`` another file;
``--iterations`` and ``--num-envs-per-env-runner`` override it). ``--num-env-runners 0``
samples in the driver (RLlib's ``local_mode`` no longer exists); ``N >= 1`` starts N
env-runner processes. Ray: ``--address`` (or ``RAY_ADDRESS``) joins a running cluster
(``auto``, ``host:port``, ``ray://host:port``); without it a local Ray starts with
``--num-cpus`` logical CPUs (default: this machine's cores, raised to the env runners plus
the driver so that no request waits forever for CPUs that do not exist, ray issue 16425;
a cluster with fewer CPUs than the run asks for is refused before anything starts).

The run folder (``--out``) follows ``train_ppo``'s rules: one run per folder, a non-empty
one refused unless ``--overwrite`` (and then only a folder this command wrote), every
argument checked before anything is written. It holds ``args.json`` (the run record, with
``"trainer": "rllib"``), the policy as plain arrays (``policy_best.npz``,
``policy_final.npz``, ``normalization_*.npz``: the actor network read out of RLlib's module,
in the format ``training.policies.load_run`` reads, so ``training.compare --runs`` evaluates
the run without Ray and without unpickling anything), ``evaluations.npz`` and
``eval_log.csv`` (the seeded training-time evaluations, as train_ppo's: ``timesteps`` counts
agent-steps, N per env-step, in multi mode, ``env_steps`` env-steps), ``train_summary.json``
(env-steps, wall time, env-steps/s) and ``rllib_checkpoint/``: RLlib's own checkpoint, for
continuing in RLlib (``Algorithm.from_checkpoint``). That checkpoint is code: its state files
are pickles and it rebuilds the algorithm's classes from their pickled specs, so load only
your own. Nothing of this package reads it.

The exported actor is RLlib's: its pi encoder (``fcnet_hiddens``, tanh) then the pi head
(a linear mean and a free ``log_std``, ``free_log_std=True``), clipped to the action bounds
(``clip_actions=True``, no action normalisation), which is what RLlib's env runner sends to
the env with ``explore=False``; the export checks itself against the module's own forward
pass. There is no observation normalisation (``normalization_*.npz`` say so).

Ctrl-C or SIGTERM ends training after the current iteration: the final policy is exported,
``train_summary.json`` says ``"interrupted": true``, exit status 128 + the signal number.
Weights that go non-finite (NaN or infinity after an update, or an iteration failing with
them) stop training with :class:`~training.trainers.common.TrainingDiverged`, exit status 1:
``train_summary.json`` says ``"diverged": true``, the run keeps its best evaluated policy, no
final one and no checkpoint. ``training.compare`` marks interrupted and diverged runs in their
row's label.
"""

from __future__ import annotations

import argparse
import json
import math
import secrets
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cotransport_env.task import SCENARIO_NAMES
from training import CONFIG_DIR, runs
from training.cli import positive_int
from training.cluster import CONNECT_TIMEOUT_S, ClusterError, init_ray, ray_address  # noqa: F401
from training.evaluation.episodes import EVAL_ENV_SEED
from training.runs.record import is_finite_number as finite
from training.runs.stop_signals import StopSignals
from training.trainers.common import (
    EXIT_DIVERGED,
    MAX_SEED,
    TrainingDiverged,
    env_config,
    have_module,
)

__all__ = [
    "ENV_NAMES",
    "HP_KEYS",
    "MODES",
    "RUN_FILES",
    "Args",
    "Plan",
    "TrainingDiverged",
    "build_parser",
    "cli",
    "export_module",
    "main",
    "make_multi_agent_env",
    "make_vector_env",
    "module_arrays",
    "prepare",
    "train",
]

MODES = ("single", "multi")
#: The names the env creators are registered under (``ray.tune.registry.register_env``).
ENV_NAMES = {"single": "cotransport_vector", "multi": "cotransport_parallel"}
#: The one policy of multi mode, shared by every robot.
SHARED_POLICY = "robot"

#: Every key of ``training/configs/rllib_<mode>.json`` (``_comment`` aside), all required.
HP_KEYS = (
    "iterations", "num_envs_per_env_runner", "rollout_fragment_length",
    "train_batch_size_per_learner", "minibatch_size", "num_epochs", "lr", "gamma", "lambda",
    "clip_param", "vf_clip_param", "vf_loss_coeff", "entropy_coeff", "grad_clip", "net_arch",
    "log_std_init", "reward_scale", "eval_every", "n_eval_episodes",
)  # fmt: skip
#: What an RLlib run writes at the top of its folder (and ``rllib_checkpoint/``).
RUN_FILES = frozenset({
    "args.json", "train_summary.json", "evaluations.npz", "eval_log.csv", "policy_best.npz",
    "policy_final.npz", "normalization_best.npz", "normalization_final.npz",
})  # fmt: skip
CHECKPOINT_DIR = "rllib_checkpoint"
#: RLlib's clip of the free log_std (``DefaultModelConfig.log_std_clip_param``).
LOG_STD_CLIP = 20.0


@dataclass
class Args:
    """Options of ``train_rllib`` (``--help`` lists them with their help)."""

    mode: str = "single"
    seed: int = 0
    out: Path | None = None
    overwrite: bool = False
    config: Path | None = None
    iterations: int | None = None
    num_env_runners: int = 0
    num_envs_per_env_runner: int | None = None
    control_dt: float = 0.05
    scenario: str = "nominal"
    env_kwargs: str = "{}"
    address: str | None = None
    num_cpus: int | None = None
    verbose: int = 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="Run folders, the exported policy and the checkpoint: see the module docstring "
        "(python -c 'import training.train_rllib as t; help(t)').",
    )
    p.add_argument("--mode", choices=MODES, default="single",
                   help="single (one policy, the vector env) or multi (one shared policy, "
                   "the PettingZoo env) (default: single)")  # fmt: skip
    p.add_argument(
        "--seed", type=int, default=0, help=f"seed of RLlib and the envs (0..{MAX_SEED})"
    )
    p.add_argument("--out", type=Path, default=None,
                   help="run folder (default runs/rllib-<mode>-<seed>)")  # fmt: skip
    p.add_argument("--overwrite", action="store_true",
                   help="empty a non-empty run folder --out (one this command wrote) first")  # fmt: skip
    p.add_argument("--config", type=Path, default=None,
                   help="hyperparameter JSON (default training/configs/rllib_<mode>.json)")  # fmt: skip
    p.add_argument("--iterations", type=positive_int, default=None,
                   help="training iterations (override the config)")  # fmt: skip
    p.add_argument("--num-env-runners", type=int, default=0,
                   help="env-runner processes; 0 samples in the driver (default: 0)")  # fmt: skip
    p.add_argument("--num-envs-per-env-runner", type=positive_int, default=None,
                   help="env copies per env runner (override the config)")  # fmt: skip
    p.add_argument("--control-dt", type=float, default=0.05, help="env control period (s)")
    p.add_argument("--scenario", choices=SCENARIO_NAMES, default="nominal",
                   help="the task's scenario (cotransport_env.task.SCENARIOS)")  # fmt: skip
    p.add_argument("--env-kwargs", default="{}",
                   help="JSON object of further TransportConfig fields (not control_dt, scenario)")  # fmt: skip
    p.add_argument("--address", default=None,
                   help="a running Ray cluster to join (auto, host:port, ray://host:port; "
                   "default: $RAY_ADDRESS, else a local Ray)")  # fmt: skip
    p.add_argument("--num-cpus", type=positive_int, default=None,
                   help="logical CPUs of the local Ray (default: the cores, at least the env "
                   "runners + 1)")  # fmt: skip
    p.add_argument("--verbose", type=int, choices=(0, 1), default=0,
                   help="1: print each iteration")  # fmt: skip
    return p


def parse_args(argv=None) -> Args:
    return Args(**vars(build_parser().parse_args(argv)))


# ------------------------------------------------------------------------------ env creators


def _config_from(ctx):
    from cotransport_env import TransportConfig

    return TransportConfig.from_record(dict(ctx)["config"])


def _reward_scale(ctx) -> float:
    return float(dict(ctx).get("reward_scale", 1.0))


def _worker_index(ctx) -> int:
    """The env runner's index (0: the driver's), from RLlib's ``EnvContext``."""
    return int(getattr(ctx, "worker_index", None) or dict(ctx).get("worker_index", 0) or 0)


def worker_seeds(seed: int, worker_index: int, n: int) -> list[int]:
    """The seeds of ``n`` env copies of env runner ``worker_index`` whose first reset RLlib
    seeds with ``seed``: drawn from ``SeedSequence([seed, worker_index])``. RLlib seeds runner
    ``w`` with ``config.seed + w`` and its copies ``+ k`` (our vector env too), so runner 2's
    copies would replay runner 1's shifted by one; these streams differ between runners and
    copies and still follow from the one seed.

    >>> worker_seeds(0, 1, 3) == worker_seeds(0, 1, 3), worker_seeds(1, 0, 2) == worker_seeds(0, 1, 2)
    (True, False)
    """
    return [
        int(s) for s in np.random.SeedSequence([int(seed), int(worker_index)]).generate_state(n)
    ]


def make_vector_env(ctx):
    """RLlib's creator of the single-agent env: ``CoTransportVectorEnv`` with
    ``ctx["num_envs"]`` copies (what RLlib passes through ``vector_entry_point``) on the
    config record ``ctx["config"]``, its rewards times ``ctx["reward_scale"]`` (default 1;
    gymnasium's ``TransformReward`` vector wrapper), a seeded reset seeding its copies with
    :func:`worker_seeds` of the env runner."""
    from gymnasium.vector import VectorWrapper
    from gymnasium.wrappers.vector import TransformReward

    from cotransport_env.vector_env import CoTransportVectorEnv

    class WorkerSeeds(VectorWrapper):
        def __init__(self, env, worker_index: int):
            super().__init__(env)
            self.worker_index = worker_index

        def reset(self, *, seed=None, options=None):
            if isinstance(seed, int | np.integer) and not isinstance(seed, bool):
                seed = worker_seeds(seed, self.worker_index, self.num_envs)
            return self.env.reset(seed=seed, options=options)

    env = CoTransportVectorEnv(num_envs=int(dict(ctx).get("num_envs", 1)), config=_config_from(ctx))
    env = WorkerSeeds(env, _worker_index(ctx))
    scale = _reward_scale(ctx)
    return env if scale == 1.0 else TransformReward(env, lambda r: r * scale)


def make_multi_agent_env(ctx):
    """RLlib's creator of the multi-agent env: the PettingZoo parallel env on the config
    record ``ctx["config"]``, in RLlib's ``ParallelPettingZooEnv``, its rewards times
    ``ctx["reward_scale"]`` (default 1); a seeded reset (RLlib gives copy ``k`` of runner
    ``w`` the seed ``config.seed + w + k``) is seeded ``worker_seeds(seed, w, 1)[0]``, so no
    two copies of a run share a stream."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    from cotransport_env.pettingzoo_env import CoTransportParallelEnv

    class RLlibParallelEnv(ParallelPettingZooEnv):
        def __init__(self, env, scale: float, worker_index: int):
            super().__init__(env)
            self.reward_scale = scale
            self.worker_index = worker_index

        def reset(self, *, seed=None, options=None):
            if isinstance(seed, int | np.integer) and not isinstance(seed, bool):
                seed = worker_seeds(seed, self.worker_index, 1)[0]
            return super().reset(seed=seed, options=options)

        def step(self, action_dict):
            obs, rew, term, trunc, info = super().step(action_dict)
            if self.reward_scale != 1.0:
                rew = {a: r * self.reward_scale for a, r in rew.items()}
            return obs, rew, term, trunc, info

    env = CoTransportParallelEnv(config=_config_from(ctx))
    return RLlibParallelEnv(env, _reward_scale(ctx), _worker_index(ctx))


# ------------------------------------------------------------------------------------ checks


@dataclass
class Plan:
    args: Args
    hp: dict
    config: Any  # TransportConfig
    record: dict
    out: Path
    empty_out: bool
    address: str | None


def _load_hp(args: Args) -> dict:
    path = Path(args.config) if args.config is not None else CONFIG_DIR / f"rllib_{args.mode}.json"
    try:
        hp = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"hyperparameter file {path}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"hyperparameter file {path} is not JSON: {exc}") from None
    if not isinstance(hp, dict):
        raise ValueError(f"hyperparameter file {path} must hold a JSON object")
    hp.pop("_comment", None)
    unknown, missing = sorted(set(hp) - set(HP_KEYS)), [k for k in HP_KEYS if k not in hp]
    if unknown or missing:
        raise ValueError(
            f"hyperparameter file {path}: unknown keys {unknown}, missing keys {missing} "
            f"(the keys are {list(HP_KEYS)})"
        )
    if args.iterations is not None:
        hp["iterations"] = args.iterations
    if args.num_envs_per_env_runner is not None:
        hp["num_envs_per_env_runner"] = args.num_envs_per_env_runner
    if hp["rollout_fragment_length"] == "auto":
        pass  # RLlib: train_batch_size_per_learner / (env runners x envs per runner)
    elif (
        isinstance(hp["rollout_fragment_length"], bool)
        or not isinstance(hp["rollout_fragment_length"], int)
        or hp["rollout_fragment_length"] < 1
    ):
        raise ValueError(
            f"{path}: rollout_fragment_length must be 'auto' or an int >= 1, got "
            f"{hp['rollout_fragment_length']!r}"
        )
    for key in ("iterations", "num_envs_per_env_runner",
                "train_batch_size_per_learner", "minibatch_size", "num_epochs", "eval_every",
                "n_eval_episodes"):  # fmt: skip
        v = hp[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{path}: {key} must be an int >= 1, got {v!r}")
    for key in ("lr", "gamma", "lambda", "clip_param", "vf_clip_param", "vf_loss_coeff"):
        v = hp[key]
        if not (finite(v) and v > 0):
            raise ValueError(f"{path}: {key} must be a number > 0, got {v!r}")
    if not (finite(hp["entropy_coeff"]) and hp["entropy_coeff"] >= 0):
        raise ValueError(
            f"{path}: entropy_coeff must be a number >= 0, got {hp['entropy_coeff']!r}"
        )
    if hp["grad_clip"] is not None and not (finite(hp["grad_clip"]) and hp["grad_clip"] > 0):
        raise ValueError(f"{path}: grad_clip must be null or a number > 0, got {hp['grad_clip']!r}")
    if not (finite(hp["reward_scale"]) and hp["reward_scale"] > 0):
        raise ValueError(f"{path}: reward_scale must be a number > 0, got {hp['reward_scale']!r}")
    if not finite(hp["log_std_init"]):
        raise ValueError(
            f"{path}: log_std_init must be a finite number, got {hp['log_std_init']!r}"
        )
    if not (hp["gamma"] <= 1 and hp["lambda"] <= 1):
        raise ValueError(f"{path}: gamma and lambda must be in (0, 1]")
    if hp["lr"] > 1:
        raise ValueError(f"{path}: lr must be in (0, 1], got {hp['lr']!r}")
    if hp["clip_param"] >= 1:  # the ratio is clipped to [1 - clip_param, 1 + clip_param]
        raise ValueError(f"{path}: clip_param must be in (0, 1), got {hp['clip_param']!r}")
    if abs(hp["log_std_init"]) > LOG_STD_CLIP:
        raise ValueError(
            f"{path}: log_std_init must be in [-{LOG_STD_CLIP:g}, {LOG_STD_CLIP:g}] (RLlib clips "
            f"the log_std there, and a value beyond never moves), got {hp['log_std_init']!r}"
        )
    net = hp["net_arch"]
    if not (
        isinstance(net, list)
        and net
        and all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in net)
    ):
        raise ValueError(f"{path}: net_arch must be a non-empty list of ints >= 1, got {net!r}")
    if hp["minibatch_size"] > hp["train_batch_size_per_learner"]:
        raise ValueError(
            f"{path}: minibatch_size {hp['minibatch_size']} exceeds train_batch_size_per_learner "
            f"{hp['train_batch_size_per_learner']}"
        )
    return hp


def prepare(args: Args) -> Plan:
    """Check every argument and read every input; write nothing, start nothing.
    ``ValueError`` says what is wrong."""

    if args.mode not in MODES:
        raise ValueError(f"--mode must be one of {MODES}, got {args.mode!r}")
    for name in ("seed", "num_env_runners"):
        v = getattr(args, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be an int >= 0, got {v!r}")
    if args.seed > MAX_SEED:
        raise ValueError(f"--seed must be <= {MAX_SEED}, got {args.seed}")
    if args.verbose not in (0, 1):
        raise ValueError(f"--verbose must be 0 or 1, got {args.verbose!r}")
    if not (have_module("ray") and have_module("ray.rllib") and have_module("torch")):
        raise ValueError(
            "train_rllib needs Ray RLlib and torch: pip install 'cotransport-env[rllib]' "
            "(beside a pinned torch, as the README says)"
        )
    hp = _load_hp(args)
    config = env_config(args)
    address = ray_address(args.address)
    if args.num_cpus is not None:
        if address is not None:
            raise ValueError("--num-cpus sets up a local Ray; it cannot be combined with --address")
        if isinstance(args.num_cpus, bool) or not isinstance(args.num_cpus, int):
            raise ValueError(f"--num-cpus must be an int, got {args.num_cpus!r}")
        if args.num_cpus < args.num_env_runners + 1:
            raise ValueError(
                f"--num-cpus {args.num_cpus}: the run needs {args.num_env_runners + 1} CPUs "
                f"({args.num_env_runners} env runners and the driver); RLlib would wait for "
                "them forever"
            )
    import ray

    record = runs.make_record(
        mode=args.mode,
        config=config,
        args={**vars(args), "address": address},
        hyperparameters=hp,
        label=f"RLlib PPO {args.mode}",
        group_name=f"rllib_{args.mode}",
        seeds_used=[[EVAL_ENV_SEED + args.seed, EVAL_ENV_SEED + args.seed + hp["n_eval_episodes"]]],
        trainer="rllib",
        algorithm="ppo",
        ray_version=ray.__version__,
    )
    record["run_id"] = secrets.token_hex(8)
    out = Path(args.out) if args.out is not None else Path(f"runs/rllib-{args.mode}-{args.seed}")
    runs.check_output_folder(out, "--out")
    empty_out = False
    if out.is_dir() and any(out.iterdir()):
        if not args.overwrite:
            raise ValueError(
                f"--out {out} is not empty; a run folder holds one run: pick another folder or "
                "pass --overwrite to replace the RLlib run in it"
            )
        config_file = (
            Path(args.config) if args.config is not None else CONFIG_DIR / f"rllib_{args.mode}.json"
        )
        runs.check_overwritable(
            out, [("the hyperparameter file", config_file)], trainer="rllib",
            own_dirs=(CHECKPOINT_DIR,),
        )  # fmt: skip
        empty_out = True
    return Plan(args, hp, config, record, out, empty_out, address)


# ------------------------------------------------------------------------------------ export


def _actor_layers(module) -> tuple[list, Any, Any, float]:
    """The actor of an RLlib ``DefaultPPOTorchRLModule``: its Linear layers in order (all but
    the last followed by Tanh), the free ``log_std`` and the value it is clipped to;
    ``ValueError`` naming what is not that architecture."""
    import torch

    encoder = getattr(module, "encoder", None)
    # TorchActorCriticEncoder: one shared encoder (vf_share_layers) or actor + critic encoders
    actor_encoder = getattr(encoder, "actor_encoder", None) or getattr(encoder, "encoder", None)
    pi = getattr(module, "pi", None)
    if actor_encoder is None or pi is None:
        raise ValueError(
            f"unsupported RLlib module {type(module).__name__}: no actor encoder and pi head "
            "(only RLlib's default PPO module is exported)"
        )
    if type(pi).__name__ != "TorchFreeLogStdMLPHead":
        raise ValueError(
            f"unsupported pi head {type(pi).__name__}: only a free log_std head "
            "(DefaultModelConfig(free_log_std=True))"
        )
    seqs = []
    for part, what in ((actor_encoder, "actor encoder"), (pi, "pi head")):
        mlp = getattr(getattr(part, "net", None), "mlp", None)
        if not isinstance(mlp, torch.nn.Sequential):
            raise ValueError(f"unsupported {what} {type(part).__name__}: no MLP")
        seqs.append((what, list(mlp)))
    layers = []
    for what, seq in seqs:
        for k, m in enumerate(seq):
            last_of_pi = what == "pi head" and k == len(seq) - 1
            if isinstance(m, torch.nn.Linear):
                layers.append(m)
                follows = seq[k + 1] if k + 1 < len(seq) else None
                if not last_of_pi and not isinstance(follows, torch.nn.Tanh):
                    raise ValueError(
                        f"unsupported {what}: a Linear layer followed by "
                        f"{type(follows).__name__ if follows is not None else 'nothing'} (only "
                        "tanh hidden layers, fcnet_activation='tanh')"
                    )
            elif not isinstance(m, torch.nn.Tanh):
                raise ValueError(f"unsupported layer {type(m).__name__} in the {what}")
        if what == "pi head" and not (seq and isinstance(seq[-1], torch.nn.Linear)):
            raise ValueError("unsupported pi head: it must end in a Linear layer")
    clip = getattr(pi, "log_std_clip_param_const", None)
    clip = float(clip.item()) if clip is not None else math.inf
    return layers, pi.log_std, clip


def module_arrays(module, observation_space, action_space, num_timesteps: int) -> dict:
    """The arrays of ``policy_<tag>.npz`` (``training.runs.MlpActor``'s format) for RLlib's
    PPO ``module``, stamped with ``num_timesteps`` (the run's steps, agent-steps in multi
    mode, as train_ppo's stamps); checked against the module's own forward
    pass on random observations (``ValueError`` if the two differ by more than 1e-5)."""
    import gymnasium as gym
    import ray
    import torch

    for space, what in ((observation_space, "observation"), (action_space, "action")):
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"unsupported {what} space {space}: only a 1-D Box")
    if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
        raise ValueError(f"unsupported action space {action_space}: unbounded")
    layers, log_std, clip = _actor_layers(module)

    def tensor(t):
        return t.detach().cpu().numpy().astype(np.float32, copy=True)

    arrays: dict[str, np.ndarray] = {}
    *hidden, last = layers
    for k, layer in enumerate(hidden):
        arrays[f"hidden_{k}_weight"] = tensor(layer.weight)
        arrays[f"hidden_{k}_bias"] = tensor(layer.bias)
    arrays["action_weight"], arrays["action_bias"] = tensor(last.weight), tensor(last.bias)
    # RLlib clips the free log_std to +-log_std_clip_param in its forward pass.
    arrays["log_std"] = np.clip(tensor(log_std), -clip, clip)
    arrays["action_low"] = np.asarray(action_space.low, np.float32)
    arrays["action_high"] = np.asarray(action_space.high, np.float32)
    obs_size, action_size = int(observation_space.shape[0]), int(action_space.shape[0])
    architecture = {
        "format_version": runs.FORMAT_VERSION,
        "policy": "MlpPolicy",
        "net_arch_pi": [int(layer.out_features) for layer in hidden],
        "activation": "tanh",
        "obs_size": obs_size,
        "action_size": action_size,
        "distribution": "diag_gaussian",
        "output": "clip",
        "trained_with": f"ray[rllib] {ray.__version__} PPO (DefaultPPOTorchRLModule, actor)",
    }
    arrays["architecture"] = np.array(json.dumps(architecture))
    arrays, _ = runs.stamped_export(arrays, None, num_timesteps, "RLlib export")
    actor = runs.MlpActor.from_arrays(arrays, "RLlib export")
    # The export must compute what the module computes.
    from ray.rllib.core.columns import Columns

    rng = np.random.default_rng(0)
    obs = rng.uniform(-3.0, 3.0, size=(64, obs_size)).astype(np.float32)
    with torch.no_grad():
        out = module.forward_inference({Columns.OBS: torch.from_numpy(obs)})
    inputs = out[Columns.ACTION_DIST_INPUTS].cpu().numpy()
    mean, ls = inputs[:, :action_size], inputs[:, action_size:]
    if not (
        np.allclose(actor.mean(obs), mean, atol=1e-5) and np.allclose(ls, actor.log_std, atol=1e-5)
    ):
        raise ValueError(
            "the exported actor does not compute what the RLlib module computes (an "
            "architecture this exporter misreads)"
        )
    return arrays


def export_module(
    module, observation_space, action_space, out: Path | None, tag: str, num_timesteps: int
):
    """Write ``policy_<tag>.npz`` and ``normalization_<tag>.npz`` (no observation
    normalisation, the same export stamp) for RLlib's ``module``; returns the actor
    (``training.runs.MlpActor``) and the normalisation."""
    arrays = module_arrays(module, observation_space, action_space, num_timesteps)
    norm = {**runs.NO_NORMALIZATION, runs.STAMP_KEY: arrays[runs.STAMP_KEY]}
    if out is not None:
        runs.write_export(out, tag, arrays, norm)
    return (runs.MlpActor.from_arrays(arrays, "RLlib export"),
            runs.ObsNormalization.from_arrays(norm, "RLlib export"))  # fmt: skip


# ---------------------------------------------------------------------------------- training


def algorithm_config(plan: Plan):
    """RLlib's ``PPOConfig`` for ``plan`` (new API stack, one local learner)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    args, hp = plan.args, plan.hp
    # Initialised as SB3's PPO is (orthogonal, gain sqrt(2), zero biases; the pi head's last
    # layer gain 0.01 and log_std_init are set after the build, _init_policy_head): RLlib's
    # defaults start from large random mean actions at std 1, and learned several times
    # slower here.
    model = DefaultModelConfig(
        fcnet_hiddens=list(hp["net_arch"]),
        fcnet_activation="tanh",
        fcnet_kernel_initializer="orthogonal_",
        fcnet_kernel_initializer_kwargs={"gain": math.sqrt(2.0)},
        fcnet_bias_initializer="zeros_",
        head_fcnet_kernel_initializer="orthogonal_",
        head_fcnet_bias_initializer="zeros_",
        free_log_std=True,
        vf_share_layers=False,
    )
    cfg = (
        PPOConfig()
        .environment(
            ENV_NAMES[args.mode],
            env_config={"config": plan.config.to_record(), "reward_scale": hp["reward_scale"]},
            normalize_actions=False,
            clip_actions=True,
        )
        .env_runners(
            num_env_runners=args.num_env_runners,
            num_envs_per_env_runner=hp["num_envs_per_env_runner"],
            rollout_fragment_length=hp["rollout_fragment_length"],
        )
        .training(
            train_batch_size_per_learner=hp["train_batch_size_per_learner"],
            minibatch_size=hp["minibatch_size"],
            num_epochs=hp["num_epochs"],
            lr=hp["lr"],
            gamma=hp["gamma"],
            lambda_=hp["lambda"],
            clip_param=hp["clip_param"],
            vf_clip_param=hp["vf_clip_param"],
            vf_loss_coeff=hp["vf_loss_coeff"],
            entropy_coeff=hp["entropy_coeff"],
            grad_clip=hp["grad_clip"],
            use_kl_loss=False,  # as SB3's PPO: the clipped objective only
        )
        .learners(num_learners=0)
        .debugging(seed=args.seed, log_level="ERROR")
    )
    if args.mode == "single":
        cfg = cfg.env_runners(gym_env_vectorize_mode="vector_entry_point")
        cfg = cfg.rl_module(model_config=model)
    else:
        cfg = cfg.multi_agent(
            policies={SHARED_POLICY},
            policy_mapping_fn=_shared_policy,
        ).rl_module(
            rl_module_spec=MultiRLModuleSpec(
                rl_module_specs={SHARED_POLICY: RLModuleSpec(model_config=model)}
            )
        )
    return cfg


def _shared_policy(agent_id, episode, **kwargs) -> str:
    return SHARED_POLICY


def _spaces(plan: Plan):
    if plan.args.mode == "single":
        from cotransport_env.gym_env import CoTransportEnv

        env = CoTransportEnv(config=plan.config)
        return env.observation_space, env.action_space
    from cotransport_env.pettingzoo_env import CoTransportParallelEnv

    env = CoTransportParallelEnv(config=plan.config)
    agent = env.possible_agents[0]
    return env.observation_space(agent), env.action_space(agent)


def _init_ray(plan: Plan) -> None:
    needed = plan.args.num_env_runners + 1  # one CPU per env runner, one for the driver
    what = f"the run ({plan.args.num_env_runners} env runners and the driver)"
    init_ray(plan.address, needed, what, num_cpus=plan.args.num_cpus,
             log_to_driver=plan.args.verbose >= 1)  # fmt: skip
    register_envs()


def register_envs() -> None:
    """Register the env creators with Ray's registry (``ENV_NAMES``), in a running Ray."""
    from ray.tune.registry import register_env

    register_env(ENV_NAMES["single"], make_vector_env)
    register_env(ENV_NAMES["multi"], make_multi_agent_env)


def _module_id(mode: str) -> str:
    from ray.rllib.core import DEFAULT_MODULE_ID

    return DEFAULT_MODULE_ID if mode == "single" else SHARED_POLICY


def _init_policy_head(algo, mode: str, log_std: float) -> None:
    """Start the free ``log_std`` at ``log_std`` (SB3's ``log_std_init``; RLlib starts it at
    0) and the mean's layer orthogonal with gain 0.01 (SB3's policy-output init: mean actions
    near 0), in the learner, then in every env runner."""
    import torch

    module_id = _module_id(mode)

    def fill(learner):
        pi = learner.module[module_id].pi
        with torch.no_grad():
            pi.log_std.fill_(float(log_std))
            torch.nn.init.orthogonal_(pi.net.mlp[-1].weight, gain=0.01)
            pi.net.mlp[-1].bias.zero_()

    algo.learner_group.foreach_learner(fill)
    algo.env_runner_group.sync_weights(
        from_worker_or_learner_group=algo.learner_group, inference_only=True
    )


def _module(algo, mode: str):
    return algo.get_module() if mode == "single" else algo.get_module(SHARED_POLICY)


def train(plan: Plan) -> dict:
    """Run a prepared plan; returns the summary written to ``train_summary.json``."""
    import torch

    torch.set_num_threads(1)  # two threads on two cores oversubscribe them
    import ray
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME

    from training.evaluation import evaluate_policy_on
    from training.policies import RunPolicy

    args, hp, config, out = plan.args, plan.hp, plan.config, plan.out
    obs_space, act_space = _spaces(plan)
    eval_seeds = [EVAL_ENV_SEED + args.seed + k for k in range(hp["n_eval_episodes"])]
    eval_policy = RunPolicy(None, None, args.mode, config)
    _init_ray(plan)
    try:
        algo = algorithm_config(plan).build_algo()
        _init_policy_head(algo, args.mode, hp["log_std_init"])
        # ray.init installed a SIGTERM handler that ends the driver at once: taken over.
        with StopSignals(replace_any=True) as stops:
            if plan.empty_out:
                runs.empty_folder(out)
            out.mkdir(parents=True, exist_ok=True)
            runs.write_record(out, plan.record)
            # timesteps in agent-steps (N per env-step in multi mode), as train_ppo's logs
            rows = config.n_robots if args.mode == "multi" else 1
            history = runs.History(out, rows)
            best = -np.inf
            steps, t0 = 0, time.perf_counter()
            iterations_done = 0
            diverged = None  # the error of the iteration whose weights went non-finite
            for it in range(hp["iterations"]):
                try:
                    result = algo.train()
                except Exception as exc:  # an env refusing NaN actions, a NaN loss, ...
                    if _weights_finite(algo, args.mode):
                        raise
                    diverged = exc
                    break
                if not _weights_finite(algo, args.mode):
                    diverged = "non-finite weights after an update"
                    break
                iterations_done = it + 1
                steps = int(result[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME])
                last = it + 1 == hp["iterations"] or bool(stops.caught)
                if (it + 1) % hp["eval_every"] == 0 or last:
                    module = _module(algo, args.mode)
                    eval_policy.actor, eval_policy.normalize = export_module(
                        module, obs_space, act_space, None, "best", steps * rows
                    )
                    res = evaluate_policy_on(eval_policy, config, eval_seeds)
                    returns = res.returns
                    lengths = np.isfinite(res.tracking_error).sum(axis=1)
                    errors = np.nanmean(res.tracking_error, axis=1)
                    history.append(steps * rows, returns, lengths, errors, time.perf_counter() - t0)
                    with stops.held():
                        history.write()
                        if float(np.mean(returns)) > best:
                            best = float(np.mean(returns))
                            export_module(module, obs_space, act_space, out, "best", steps * rows)
                    if args.verbose:
                        print(f"iteration {it + 1}: {steps} env-steps, eval return "
                              f"{np.mean(returns):.2f}, error {np.mean(errors):.4f} m/s",
                              flush=True)  # fmt: skip
                elif args.verbose:
                    print(f"iteration {it + 1}: {steps} env-steps", flush=True)
                if stops.caught:
                    break
            wall = time.perf_counter() - t0
            if diverged is not None:
                _diverged(plan, algo, diverged, iterations_done, steps * rows, best, wall)
            with stops.held():
                module = _module(algo, args.mode)
                export_module(module, obs_space, act_space, out, "final", steps * rows)
                algo.save_to_path(str((out / CHECKPOINT_DIR).resolve()))
                signum = stops.first() if stops.caught else None
                summary = {
                    "trainer": "rllib",
                    "mode": args.mode,
                    "iterations": iterations_done,
                    "env_steps": steps,
                    "timesteps": steps * rows,  # agent-steps in multi mode
                    "wall_seconds": wall,
                    "env_steps_per_second": steps / wall if wall > 0 else None,
                    "num_env_runners": args.num_env_runners,
                    "num_envs_per_env_runner": hp["num_envs_per_env_runner"],
                    "best_eval_mean_return": best,
                    "interrupted": signum is not None,
                    "signal": None if signum is None else signal.Signals(signum).name,
                    "diverged": False,
                }
                runs.atomic_write_text(out / "train_summary.json",
                                       json.dumps(summary, indent=2) + "\n")  # fmt: skip
            algo.stop()
            return summary
    finally:
        ray.shutdown()


def _weights_finite(algo, mode: str) -> bool:
    """Whether the learner's module and the one the export reads hold finite weights only."""
    import torch

    module_id = _module_id(mode)

    def finite(module) -> bool:
        return all(bool(torch.isfinite(p).all()) for p in module.parameters())

    learners = algo.learner_group.foreach_learner(lambda learner: finite(learner.module[module_id]))
    return all(r.get() for r in learners) and finite(_module(algo, mode))


def _diverged(plan: Plan, algo, error, iterations: int, timesteps: int, best: float, wall):
    """Write the summary of a run whose weights went non-finite, stop RLlib and raise
    :class:`TrainingDiverged`: the run keeps what its evaluations exported (best), no final
    policy and no checkpoint (both would hold the NaN weights)."""
    args, out = plan.args, plan.out
    summary = {
        "trainer": "rllib",
        "mode": args.mode,
        "iterations": iterations,  # the iterations completed with finite weights
        "timesteps": timesteps,
        "wall_seconds": wall,
        "best_eval_mean_return": best if math.isfinite(best) else None,
        "interrupted": False,
        "signal": None,
        "diverged": True,
        "error": str(error) or type(error).__name__,
    }
    runs.atomic_write_json(out / "train_summary.json", summary)
    algo.stop()
    kept = "the best policy of its evaluations" if math.isfinite(best) else "no policy"
    raise TrainingDiverged(
        f"RLlib PPO {args.mode} diverged after {iterations} iterations (non-finite weights); "
        f"{out} keeps {kept}, no final one (try a smaller lr)"
    ) from None


def main(args: Args) -> Path:
    """Check ``args`` (``ValueError`` before anything is written), train, return the run
    folder."""
    plan = prepare(args)
    train(plan)
    return plan.out


def cli(argv=None) -> None:
    """Console-script entry point (``cotransport-train-rllib``): exit status 2 on a bad
    argument (nothing written), 128 + the signal number after SIGINT or SIGTERM, 1
    (``EXIT_DIVERGED``) when training diverged."""
    parser = build_parser()
    args = Args(**vars(parser.parse_args(argv)))
    try:
        plan = prepare(args)
    except (ValueError, TypeError) as exc:
        parser.error(str(exc))
    try:
        summary = train(plan)
    except ClusterError as exc:  # the cluster refused the run (CPUs, address): nothing written
        parser.error(str(exc))
    except TrainingDiverged as exc:
        print(exc, file=sys.stderr)
        sys.exit(EXIT_DIVERGED)
    except KeyboardInterrupt:
        print("interrupted before training started; nothing was written", file=sys.stderr)
        sys.exit(130)
    print(plan.out)
    if summary["interrupted"]:
        print(f"interrupted ({summary['signal']}) after {summary['env_steps']} env-steps; the "
              f"final policy is saved in {plan.out}", file=sys.stderr)  # fmt: skip
        sys.exit(128 + signal.Signals[summary["signal"]].value)


if __name__ == "__main__":
    cli()
