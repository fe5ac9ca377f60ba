"""Roll out a policy in CoTransport-v1 and write the rendered episode as a GIF (or MP4).

    python -m training.render --policy qp --out rollout.gif [--seed 0] [--steps N] [--fps F]
        [--command paper --start paper --control-dt 0.02 ...]

``--policy`` is ``qp`` (the paper's controller, parameter set 1), ``zero`` (robots stand
still), ``random`` (uniform actions) or a training run folder (``training.policies.load_run``:
data files only, played on the run's recorded env config). A bare stable-baselines3 ``.zip``
is not accepted: it is code (cloudpickle) and carries no normalisation statistics; convert
its run folder with ``python -m training.convert_run`` (trusted input). Every scalar field of
``TransportConfig`` is an option (``--n-robots 4 --dim 3``). A run is played on its recorded
config: with a run folder only the scenario options (:data:`SCENARIO_FIELDS`: ``--command``,
``--start``, ``--episode-seconds``, ``--start-position-noise``, ``--start-velocity-noise``)
may change it, and any other config option that contradicts the record is refused naming
the field (robots, physics, timing and episode-end rules are what the policy was trained
on). The rollout runs one episode (or ``--steps`` control steps, whichever ends first) and
keeps every k-th frame so that the video plays in real time at about ``--fps``. GIFs are
written with Pillow (no ffmpeg); ``.mp4`` needs imageio with its ffmpeg plugin.

On the command line (:func:`cli`, ``python -m training.render``) every bad argument is a
usage error: exit status 2 and a message naming the option, never a traceback, and nothing
is rolled out or written. :func:`main` raises ``ValueError`` (or gymnasium's
``DependencyNotInstalled``) instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np

from baselines.qp_controller import QPController
from cotransport_env.config import ENV_ID, TransportConfig
from training.policies import RandomPolicy, ZeroPolicy, load_run

POLICIES = ("qp", "zero", "random")
# The config fields that pick the episodes shown, not the robots, physics, timing or rules: the
# only ones that may differ from a run's recorded config.
SCENARIO_FIELDS = (
    "command", "start", "episode_seconds", "start_position_noise", "start_velocity_noise",
)  # fmt: skip
VIDEO_SUFFIXES = (".gif", ".mp4")
DEFAULT_FPS = 25.0


def make_policy(
    name_or_path: str, env: gym.Env, seed: int = 0, allow_env_id: str | tuple = ()
) -> Callable[[np.ndarray], np.ndarray]:
    """An ``observation -> action`` function for ``env`` from a policy name or a run folder.

    Names: ``qp``, ``zero``, ``random`` (seeded with ``seed``); a training run folder (with
    ``args.json``, from ``training.train_ppo``) is loaded with ``training.policies.load_run``
    (data files only; ``allow_env_id`` as there), which applies its observation normalisation
    (and the baseline, for residual runs). Raises ``ValueError`` for anything else, a
    stable-baselines3 ``.zip`` included (it is code, see the module docstring).
    """
    if name_or_path not in POLICIES:
        return _run_action_fn(_load_run_arg(name_or_path, allow_env_id), env, name_or_path)
    config = env.unwrapped.config
    if name_or_path == "qp":
        policy = QPController(config)
    elif name_or_path == "zero":
        policy = ZeroPolicy(config)
    else:
        policy = RandomPolicy(config, seed=seed)
    return lambda obs: policy.predict(obs)[0]


def _run_action_fn(run, env: gym.Env, name: str) -> Callable[[np.ndarray], np.ndarray]:
    expected = env.observation_space.shape
    if expected != (run.obs_size,):
        raise ValueError(
            f"--policy {name}: the run takes observations of shape ({run.obs_size},), the env "
            f"gives {expected} (n_robots, dim: keep the run's own config)"
        )
    # One rollout from the env's reset: a recurrent run's state is carried from step to step,
    # starting from zeros at the first observation (a feed-forward run's is None).
    memory = {"state": None, "start": True}

    def act(obs):
        action, memory["state"] = run.predict(obs, memory["state"], np.array([memory["start"]]))
        memory["start"] = False
        return action

    return act


def _load_run_arg(name_or_path: str, allow_env_id=()):
    """``load_run`` of a ``--policy`` path, or ``ValueError`` saying what is accepted."""
    path = Path(name_or_path)
    if path.is_dir() and (path / "args.json").is_file():
        return load_run(path, allow_env_id=allow_env_id)
    if path.suffix in (".zip", ".pkl") or path.with_name(path.name + ".zip").is_file():
        raise ValueError(
            f"--policy must be one of {POLICIES} or a training run folder; {name_or_path!r} is "
            "a stable-baselines3 zip or pickle, which is code and is not loaded here (it runs "
            "whatever it holds). Pass its run folder; an old run folder is converted, if you "
            "trust its files, with: python -m training.convert_run RUN_DIR"
        )
    raise ValueError(
        f"--policy must be one of {POLICIES} or a training run folder (with args.json); "
        f"{name_or_path!r} is neither"
    )


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> None:
    """Write ``(H, W, 3)`` uint8 frames to ``path`` (.gif with Pillow, .mp4 with imageio)."""
    if not frames:
        raise ValueError("no frames to write")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        # GIF delays are in hundredths of a second.
        duration = max(20, 10 * round(100 / fps))
        images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0)
    else:
        import imageio.v2 as imageio

        with imageio.get_writer(path, fps=fps) as writer:
            for f in frames:
                writer.append_data(f)


def _check_writer(path: Path) -> None:
    """Fail before the rollout, not after it, when the video cannot be written."""
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"--out must end in one of {VIDEO_SUFFIXES}, got {str(path)!r}")
    if suffix == ".gif":
        try:
            import PIL  # noqa: F401
        except ImportError as exc:
            raise gym.error.DependencyNotInstalled(
                'writing a GIF needs Pillow: pip install "cotransport-env[render]"'
            ) from exc
        return
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg  # noqa: F401
    except ImportError as exc:
        raise gym.error.DependencyNotInstalled(
            "writing .mp4 needs imageio and imageio-ffmpeg (pip install imageio imageio-ffmpeg); "
            "or write a GIF: --out rollout.gif"
        ) from exc


def _float_or_none(text: str) -> float | None:
    return None if text.lower() == "none" else float(text)


def _config_options(parser: argparse.ArgumentParser) -> list[str]:
    """One ``--name`` option per scalar TransportConfig field; returns the field names."""
    group = parser.add_argument_group("environment (TransportConfig fields, see its docstring)")
    names = []
    for f in dataclasses.fields(TransportConfig):
        if not f.init or f.name == "contact_directions":  # an array: not a command-line value
            continue
        default = f.default
        # Annotations are strings here (postponed evaluation): "float | None" and the like.
        nullable = "None" in str(f.type)
        if isinstance(default, int) and not nullable:
            kind, metavar = int, "INT"
        elif isinstance(default, str):
            kind, metavar = str, "NAME"
        else:
            kind, metavar = (_float_or_none if nullable else float), "FLOAT"
        group.add_argument(
            "--" + f.name.replace("_", "-"),
            dest=f.name,
            type=kind,
            default=argparse.SUPPRESS,  # unset options keep the config's own default
            metavar=metavar,
            help=f"default: {default}" + (" ('none' for None)" if nullable else ""),
        )
        names.append(f.name)
    return names


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument(
        "--policy",
        default="qp",
        help=f"one of {', '.join(POLICIES)} or a training run folder (played on its recorded "
        "env config). Bare stable-baselines3 .zip files are refused: they are code; convert a "
        "run with python -m training.convert_run",
    )
    parser.add_argument(
        "--allow-env-id",
        action="append",
        default=[],
        metavar="ENV_ID",
        help="accept a run trained on this older env id (e.g. CoTransport-v0), with a warning",
    )
    parser.add_argument(
        "--out", type=Path, default=Path("rollout.gif"), help="video file (.gif or .mp4)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of env.reset (and of --policy random)"
    )
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="at most this many control steps (None: one episode)",
    )
    parser.add_argument(
        "--fps",
        type=float,
        default=DEFAULT_FPS,
        help="target frame rate of the video; frames are subsampled so that it plays in real time",
    )
    return parser


def _option(name: str) -> str:
    return "--" + name.replace("_", "-")


def _run_config(run, env_kwargs: dict, policy: str) -> TransportConfig:
    """The run's recorded config with the scenario options applied; ``ValueError`` naming
    the first other option that contradicts the record."""
    path = Path(policy) / "args.json"
    for name, value in env_kwargs.items():
        recorded = getattr(run.config, name)
        if name not in SCENARIO_FIELDS and value != recorded:
            raise ValueError(
                f"{_option(name)} {value}: the run {policy} was trained with {name}={recorded!r} "
                f"({path}); a run is played on its recorded config, and only the scenario "
                f"options {', '.join(map(_option, SCENARIO_FIELDS))} may differ from it"
            )
    scenario = {k: v for k, v in env_kwargs.items() if k in SCENARIO_FIELDS}
    try:
        return run.config.replace(**scenario)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"environment options on the run's config: {exc}") from None


@dataclasses.dataclass
class _Rollout:
    env: gym.Env
    policy: Callable[[np.ndarray], np.ndarray]


def _parse(argv) -> tuple[argparse.ArgumentParser, argparse.Namespace, list[str]]:
    parser = build_parser()
    config_names = _config_options(parser)
    args = parser.parse_args(argv)
    if args.steps is not None and args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    if not (math.isfinite(args.fps) and args.fps > 0):
        parser.error(f"--fps must be a finite number > 0, got {args.fps}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    return parser, args, config_names


def _prepare(args: argparse.Namespace, config_names: list[str]) -> _Rollout:
    """Check every argument and build the env and the policy; ``ValueError`` (or
    ``DependencyNotInstalled``) says what is wrong. Nothing is written."""
    from training.runs import check_output_folder

    _check_writer(args.out)
    if args.out.is_dir():
        raise ValueError(f"--out {args.out} is a folder; name the video file")
    check_output_folder(args.out.parent, "--out")
    env_kwargs = {name: getattr(args, name) for name in config_names if hasattr(args, name)}
    run = None
    if args.policy in POLICIES:
        try:
            config = TransportConfig.from_kwargs(**env_kwargs)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"environment options: {exc}") from None
    else:  # a run: its recorded config, only the scenario changed
        run = _load_run_arg(args.policy, args.allow_env_id)
        config = _run_config(run, env_kwargs, args.policy)
    env = gym.make(f"cotransport_env:{ENV_ID}", render_mode="rgb_array", config=config)
    try:
        if run is None:
            policy = make_policy(args.policy, env, seed=args.seed)
        else:
            policy = _run_action_fn(run, env, args.policy)
    except BaseException:
        env.close()
        raise
    return _Rollout(env, policy)


def _roll_out(rollout: _Rollout, args: argparse.Namespace) -> dict:
    env, policy = rollout.env, rollout.policy
    try:
        env_fps = env.metadata["render_fps"]
        stride = max(1, round(env_fps / args.fps))
        fps = env_fps / stride
        steps = env.unwrapped.config.episode_steps if args.steps is None else args.steps
        obs, _ = env.reset(seed=args.seed)
        frames, errors = [env.render()], []
        for k in range(1, steps + 1):
            obs, _, terminated, truncated, info = env.step(policy(obs))
            errors.append(info["tracking_error"])
            done = terminated or truncated
            if k % stride == 0 or done or k == steps:
                frames.append(env.render())
            if done:
                break
    finally:
        env.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_video(frames, args.out, fps)
    summary = {
        "path": str(args.out),
        "frames": len(frames),
        "fps": fps,
        "steps": len(errors),
        "end": "terminated" if terminated else "truncated" if truncated else "steps",
        "mean_tracking_error": float(np.mean(errors)),
    }
    print(
        f"wrote {summary['path']}: {summary['frames']} frames at {fps:g} fps, "
        f"{summary['steps']} steps ({summary['end']}), "
        f"mean |v_o - v_c| = {summary['mean_tracking_error']:.3f} m/s"
    )
    return summary


def main(argv: list[str] | None = None) -> dict:
    """Run the script; returns a summary (path, frames, fps, steps, mean tracking error).
    A bad argument raises ``ValueError`` (``DependencyNotInstalled`` for a missing writer);
    :func:`cli` turns them into usage errors."""
    _, args, config_names = _parse(argv)
    return _roll_out(_prepare(args, config_names), args)


def cli(argv: list[str] | None = None) -> dict:
    """Command-line entry point (``python -m training.render``): every bad argument exits with
    status 2 and a message naming the option, before anything is rolled out or written."""
    parser, args, config_names = _parse(argv)
    try:
        rollout = _prepare(args, config_names)
    except (ValueError, TypeError, gym.error.DependencyNotInstalled) as exc:
        parser.error(str(exc))
    return _roll_out(rollout, args)


if __name__ == "__main__":
    cli()
